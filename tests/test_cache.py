"""The memory-mapped training cache (training/cache.py): the same samples as the Parquet read, for the
iterable and the map-style dataset, every label set's column; invalidated by a changed shard; atomic."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from cola_etl.training import ColaDataset, ColaMapDataset  # noqa: E402
from cola_etl.training.cache import CACHE_FOLDER, TrainingCache, build_dataset_cache  # noqa: E402
from tests.loader_builds import build_two_sources  # noqa: E402


@pytest.fixture()
def build(tmp_path_factory) -> Path:
    # A private copy per test: tests write caches into it and rewrite shards.
    base = build_two_sources(tmp_path_factory.mktemp("cache-src"))
    copy = tmp_path_factory.mktemp("cache") / "build"
    shutil.copytree(base, copy)
    return copy


def assert_same(a: dict, b: dict) -> None:
    for key in ("coord", "strength", "segment"):
        np.testing.assert_array_equal(a[key], b[key])
    for key in ("condition", "sequence", "frame", "head", "index"):
        assert a[key] == b[key]


@pytest.mark.parametrize("label_set", ["cola7", "fine", "cola9"])
def test_cached_samples_equal_the_shards(build, label_set):
    plain = ColaDataset(build, label_set=label_set, shuffle=False)
    cached = ColaDataset(build, label_set=label_set, shuffle=False, cache=True)
    assert cached.cache is not None
    for i in range(len(plain.index)):
        assert_same(cached.read(i), plain.read(i))
    column = plain.labels.column
    folders = list((build / CACHE_FOLDER).glob(f"*/*/{column}.npy"))
    assert len(folders) == 2  # one per dataset


def test_cached_batches_and_map_dataset_equal_the_shards(build):
    plain = ColaDataset(build, batch_size=3, seed=4)
    cached = ColaDataset(build, batch_size=3, seed=4, cache=True)
    for a, b in zip(cached, plain, strict=True):
        for key in ("feat", "coord", "segment", "offset"):
            assert torch.equal(a[key], b[key])
    mapped, mapped_plain = ColaMapDataset(build, cache=True), ColaMapDataset(build)
    for i in np.random.default_rng(0).permutation(len(mapped)):
        assert_same(mapped[int(i)], mapped_plain[int(i)])


def test_split_selection_maps_to_the_right_scans(build):
    ColaDataset(build, cache=True)  # cache written for all scans
    for split in ("train", "val"):
        plain = ColaDataset(build, datasets=["semantickitti"], splits=[split], shuffle=False)
        cached = ColaDataset(build, datasets=["semantickitti"], splits=[split], shuffle=False, cache=True)
        for i in range(len(plain.index)):
            assert_same(cached.read(i), plain.read(i))


def test_a_changed_shard_invalidates_the_cache(build):
    ds = ColaDataset(build, datasets=["semantickitti"], shuffle=False, cache=True)
    first = ds.read(0)  # maps opened
    late = ColaDataset(build, datasets=["semantickitti"], shuffle=False, cache=True)  # maps not yet opened
    old = {p.parent.name for p in (build / CACHE_FOLDER / "semantickitti").glob("*/meta.json")}
    manifest = build / "manifests" / "semantickitti.json"
    record = json.loads(manifest.read_text())
    record["rebuilt"] = True  # a new build of the shards writes a new manifest
    manifest.write_text(json.dumps(record))
    again = ColaDataset(build, datasets=["semantickitti"], shuffle=False, cache=True)
    new = {p.parent.name for p in (build / CACHE_FOLDER / "semantickitti").glob("*/meta.json")}
    assert new and new != old and not (new & old)  # written afresh, the stale one deleted
    assert_same(again.read(0), first)
    assert_same(ds.read(0), first)  # an open map keeps reading the (deleted) cache of its own index
    from cola_etl.schema.errors import ConfigError

    with pytest.raises(ConfigError, match="is gone: the shards changed"):
        late.read(0)


def test_an_interrupted_write_is_never_read(build):
    store = ColaDataset(build, datasets=["semantickitti"]).store
    folder = build_dataset_cache(store, "semantickitti", ["xyzi", "coarse"], build / CACHE_FOLDER)
    (folder / "meta.json").unlink()  # as if killed before the last rename
    (folder / "xyzi.npy").write_bytes(b"torn")
    ds = ColaDataset(build, datasets=["semantickitti"], shuffle=False, cache=True)
    assert_same(ds.read(0), ColaDataset(build, datasets=["semantickitti"], shuffle=False).read(0))
    assert not list(folder.glob(".*tmp*"))


def test_missing_cache_without_build_is_a_clear_error(build):
    from cola_etl.schema.errors import ConfigError

    ds = ColaDataset(build)
    with pytest.raises(ConfigError, match="no current training cache"):
        TrainingCache(ds.store, ds.index, "coarse", build / CACHE_FOLDER, build=False)


def test_one_command_writes_the_cache(build):
    result = subprocess.run([sys.executable, "-m", "cola_etl.training.cache", str(build)], capture_output=True,
                            text=True, check=True)
    assert "B/point" in result.stdout and "semanticposs" in result.stdout
    ds = ColaDataset(build, shuffle=False)
    cache = TrainingCache(ds.store, ds.index, "coarse", build / CACHE_FOLDER, build=False)
    xyzi, values = cache.read(0, 0, int(ds.index.n_points[0]))
    np.testing.assert_array_equal(xyzi[:, :3], ds.read(0)["coord"])


def test_workers_read_the_cache(build):
    ds = ColaDataset(build, batch_size=2, seed=1, cache=True)
    plain = ColaDataset(build, batch_size=2, seed=1)
    got = list(ds.loader(num_workers=2))
    want = list(plain)
    assert len(got) == len(want)
    for a, b in zip(got, want, strict=True):
        assert torch.equal(a["feat"], b["feat"]) and torch.equal(a["segment"], b["segment"])


def test_checked_reads_go_to_the_shards(build):
    from cola_etl.schema.errors import BadInputError

    ds = ColaDataset(build, datasets=["semantickitti"], shuffle=False, cache=True, verify=True)
    assert_same(ds.read(0), ColaDataset(build, datasets=["semantickitti"], shuffle=False).read(0))
    shard = build / str(ds.index.file[0])
    data = bytearray(shard.read_bytes())
    middle = len(data) // 3
    data[middle:middle + 64] = bytes(64)  # damage the shard; the cache still holds the good points
    shard.unlink()  # a new inode: the open memory map of the old file is not what is read
    shard.write_bytes(bytes(data))
    fresh = ColaDataset(build, datasets=["semantickitti"], shuffle=False, verify=True)
    fresh.cache = ds.cache  # the cache written before the damage
    with pytest.raises(BadInputError):
        for i in range(len(fresh.index)):
            fresh.read(i)
