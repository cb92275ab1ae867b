"""ColaDataset(verify=...): a flipped byte in a committed shard is an error naming the file, never
silently changed coordinates (issue 15 item 8); each scan checked on its first read per epoch."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from cola_etl.pipeline.convert import convert
from cola_etl.schema.errors import BadInputError, ConfigError
from cola_etl.training.dataset import ColaDataset
from tests.test_commit import sk


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    root = tmp_path_factory.mktemp("verify")
    sk(root / "raw", {"00": range(3)}, n_azimuth=400)
    convert("semantickitti", root / "raw", root / "out")
    return root / "out"


def _coords(out, verify):
    ds = ColaDataset(out, shuffle=False, verify=verify)
    return [ds.read(i)["coord"].copy() for i in range(len(ds.index))]


def test_one_byte_flips_raise_or_read_back_unchanged(pristine, tmp_path):
    reference = _coords(pristine, False)
    part = "points/dataset=semantickitti/part-00-00000.parquet"
    size = (pristine / part).stat().st_size
    rng = np.random.default_rng(15)
    raised = silent = 0
    for n, position in enumerate(rng.integers(4, size // 2, 12)):  # the data pages (the footer is last)
        out = tmp_path / f"flip{n}"
        shutil.copytree(pristine, out)
        data = bytearray((out / part).read_bytes())
        data[position] ^= 0x10
        (out / part).write_bytes(bytes(data))
        try:
            got = _coords(out, "first")
        except BadInputError as exc:
            assert "part-00-00000.parquet" in str(exc)
            raised += 1
            continue
        assert all(np.array_equal(a, b) for a, b in zip(got, reference, strict=True)), \
            f"a flip at byte {position} returned changed coordinates with verify='first'"
        silent += 1
        try:  # without verification the same flip may go unseen (why verify exists)
            _coords(out, False)
        except BadInputError:
            pass
    assert raised >= 6, (raised, silent)


def test_verify_first_checks_each_scan_once_per_epoch(pristine, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(pristine, out)
    ds = ColaDataset(out, shuffle=False, verify="first")
    ds.sample(0, epoch=0)
    assert ds._verified == {0}
    ds.sample(0, epoch=0)
    ds.sample(1, epoch=1)  # a new epoch: everything is checked again
    assert ds._verified == {1}
    with pytest.raises(ConfigError, match="verify must be"):
        ColaDataset(out, verify="sometimes")


def test_a_scan_whose_checksum_differs_is_refused(pristine, tmp_path):
    """The scan index's checksum of scan 1 altered: the points read back do not match it."""
    import pyarrow.parquet as pq

    out = tmp_path / "out"
    shutil.copytree(pristine, out)
    index = out / "scans/dataset=semantickitti/part-00-00000.parquet"
    table = pq.read_table(index)
    checksums = table.column("checksum").to_pylist()
    checksums[1] = "crc32:00000000"
    table = table.set_column(table.schema.get_field_index("checksum"), "checksum", [checksums])
    pq.write_table(table.replace_schema_metadata(pq.read_schema(index).metadata), index)
    ds = ColaDataset(out, shuffle=False, verify="first")
    ds.read(0)
    with pytest.raises(BadInputError, match=r"part-00-00000.parquet: row group 1 \(00/1\).*checksum"):
        ds.read(1)
    assert ColaDataset(out, shuffle=False).read(1)["coord"].shape[0] > 0  # verify off: not checked
