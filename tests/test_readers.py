"""One schema for the whole build: four readers, given only the file glob, agree on a multi-source build.

The build holds SemanticKITTI (and its two beam variants), nuScenes and Waymo, whose points have the
source-specific columns ``return_index`` / ``elongation``: every points file has the same columns in
the same order, with a plain-string ``dataset`` column beside its ``dataset=NAME`` folder.
"""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter

import numpy as np
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import pytest

from cola_etl.schema.contract import METADATA_KEY, SCHEMA_VERSION, point_schema, scan_schema
from cola_etl.schema.errors import SchemaVersionError
from cola_etl.training.index import Store, read_index
from tests.demo_build import build_demo

# Coarse histogram bins (COLA-7 ids 0-6 and 255 folded to 7) of the elevation above the sensor: a
# coarse spatial histogram besides the class counts, so readers must agree on the values, not just rows.
Z_EDGES = np.array([-3.0, -1.5, -0.5, 0.5, 2.0, 5.0])


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    return build_demo(tmp_path_factory.mktemp("readers"))


def summary(dataset: np.ndarray, coarse: np.ndarray, z: np.ndarray, return_index: np.ndarray) -> dict:
    """{dataset: (points, coarse histogram, z histogram, non-null return_index count)}, vectorised."""
    out = {}
    names, inverse = np.unique(dataset.astype(str), return_inverse=True)
    coarse = np.asarray(coarse).astype(np.int64)
    coarse = np.where(coarse == 255, 7, coarse)
    zbin = np.searchsorted(Z_EDGES, z)
    for k, name in enumerate(names):
        take = inverse == k
        out[str(name)] = (int(take.sum()), np.bincount(coarse[take], minlength=8).tolist(),
                          np.bincount(zbin[take], minlength=len(Z_EDGES) + 1).tolist(),
                          int(return_index[take].sum()))
    return out


def test_every_points_file_has_one_schema_and_its_dataset_column(build):
    files = sorted((build / "points").rglob("*.parquet"))
    assert {f.parent.name for f in files} >= {"dataset=semantickitti", "dataset=nuscenes", "dataset=waymo",
                                              "dataset=semantickitti@beams16"}
    for path in files:
        schema = pq.read_schema(path)
        assert schema.names == point_schema().names, path
        assert [f.type for f in schema] == [f.type for f in point_schema()], path
        assert json.loads(schema.metadata[METADATA_KEY])["schema_version"] == SCHEMA_VERSION
        names = pq.read_table(path, columns=["dataset"]).column("dataset").unique().to_pylist()
        assert names == [path.parent.name.removeprefix("dataset=")], path
    for path in sorted((build / "scans").rglob("*.parquet")):
        assert pq.read_schema(path).names == scan_schema().names, path
    waymo = pq.read_table(next((build / "points" / "dataset=waymo").glob("*.parquet")))
    kitti = pq.read_table(next((build / "points" / "dataset=semantickitti").glob("*.parquet")))
    assert waymo.column("return_index").null_count == 0 and set(waymo["return_index"].to_pylist()) <= {1, 2}
    assert kitti.column("return_index").null_count == kitti.num_rows  # null where the source has none
    assert kitti.column("elongation").null_count == kitti.num_rows


def test_four_readers_agree_on_the_whole_build_with_no_options(build, tmp_path, monkeypatch):
    polars = pytest.importorskip("polars")
    duckdb = pytest.importorskip("duckdb", reason="duckdb not installed (pip install duckdb==2.0.1)")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    hf = pytest.importorskip("datasets", reason="HF datasets not installed (pip install datasets==5.2.0)")
    glob = str(build / "points" / "**" / "*.parquet")

    # pyarrow.dataset with hive partitioning: the contract's reader (the partition field merges with
    # the string column of the same name)
    table = pads.dataset(build / "points", partitioning="hive").to_table()
    assert table.schema.field("dataset").type == pa.string()
    got = {"pyarrow": summary(table["dataset"].to_numpy(zero_copy_only=False), table["coarse"].to_numpy(),
                              table["z"].to_numpy(), table["return_index"].is_valid().to_numpy(False))}

    frame = polars.scan_parquet(glob).select(
        "dataset", "coarse", "z", polars.col("return_index").is_not_null().alias("ri")).collect()
    got["polars"] = summary(frame["dataset"].to_numpy(), frame["coarse"].to_numpy(), frame["z"].to_numpy(),
                            frame["ri"].to_numpy())

    rows = duckdb.sql(f"SELECT dataset, coarse, z, return_index IS NOT NULL AS ri FROM read_parquet('{glob}')")
    arrow = rows.to_arrow_table()
    got["duckdb"] = summary(*(arrow[c].to_numpy(zero_copy_only=False) for c in ("dataset", "coarse", "z", "ri")))

    # cache_dir only says where HF keeps its Arrow copy; it changes nothing in how the files are read.
    loaded = hf.load_dataset("parquet", data_files=glob, split="train", cache_dir=str(tmp_path / "hf"))
    cols = loaded.with_format("numpy")[:]  # every row, as numpy arrays (None -> nan / object)
    returns = loaded.with_format("arrow")[:]["return_index"]
    got["hf"] = summary(cols["dataset"], cols["coarse"], cols["z"], returns.is_valid().to_numpy(False))

    manifests = {p.stem: json.loads(p.read_text()) for p in (build / "manifests").glob("*.json")
                 if not p.stem.startswith("_")}
    assert set(got["pyarrow"]) == set(manifests)
    for name, counts in got["pyarrow"].items():
        hist = {str(k if k < 7 else 255): v for k, v in enumerate(counts[1]) if v}
        totals = manifests[name]["totals"]
        assert counts[0] == totals["points"], name
        assert hist == {k: v for k, v in totals["coarse"].items() if v}, name
    assert got["pyarrow"]["waymo"][3] == got["pyarrow"]["waymo"][0] > 0
    for reader in ("polars", "duckdb", "hf"):
        assert got[reader] == got["pyarrow"], reader


def test_the_scan_index_names_its_dataset_for_every_reader(build, tmp_path, monkeypatch):
    polars = pytest.importorskip("polars")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    hf = pytest.importorskip("datasets", reason="HF datasets not installed (pip install datasets==5.2.0)")
    glob = str(build / "scans" / "**" / "*.parquet")
    expected = Counter(pads.dataset(build / "scans", partitioning="hive").to_table()["dataset"].to_pylist())
    assert Counter(polars.scan_parquet(glob).collect()["dataset"].to_list()) == expected
    loaded = hf.load_dataset("parquet", data_files=glob, split="train", cache_dir=str(tmp_path / "hf"))
    assert Counter(loaded["dataset"]) == expected


def _rewrite_metadata(path, **changes) -> None:
    table = pq.read_table(path)
    meta = json.loads(table.schema.metadata[METADATA_KEY])
    meta.update(changes)
    pq.write_table(table.replace_schema_metadata({METADATA_KEY: json.dumps(meta).encode()}), path)


def test_a_version_1_build_loads_and_another_version_is_refused_naming_the_file(build, tmp_path):
    copy = tmp_path / "old"
    shutil.copytree(build, copy)
    scans = sorted((copy / "scans").rglob("*.parquet"))
    for path in scans:
        _rewrite_metadata(path, schema_version=1, schema_fingerprint="b1928103af0e4581")
    assert len(read_index(Store(copy))) == len(read_index(Store(build)))
    _rewrite_metadata(scans[0], schema_version=3, schema_fingerprint="0" * 16)
    with pytest.raises(SchemaVersionError) as err:
        read_index(Store(copy))
    assert os.fspath(scans[0].relative_to(copy)) in str(err.value)
