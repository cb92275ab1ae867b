"""LAS / LAZ converter: every real fixture file, trees from the project's own writer, conformance."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cola_etl.converters import las
from cola_etl.converters.base import ConvertOptions
from cola_etl.pipeline.native import NativeScan
from cola_etl.pipeline.native import las as native_las
from cola_etl.schema.errors import BadInputError
from tests.conformance import assert_conforms

laspy = pytest.importorskip("laspy")

ASPRS = np.array([1, 2, 3, 6, 11], dtype=np.int32)


def las_scan(sequence: str, frame: int, rng: np.random.Generator, n: int = 500, **kw) -> NativeScan:
    xyz = rng.uniform(-60, 60, (n, 3)).astype(np.float32)
    return NativeScan(
        sequence=sequence, frame=frame, xyz=xyz, intensity=rng.integers(0, 65536, n).astype(np.float32),
        label=rng.choice(ASPRS, n), ring=rng.integers(0, 64, n).astype(np.int16),
        time=rng.uniform(0, 0.1, n).astype(np.float32), timestamp_us=1_700_000_000_000_000 + frame,
        **kw,
    )


FIXTURES = ["1_4_w_evlr.las", "1_4_w_evlr.laz", "autzen.las", "diamond.las", "extra.laz", "extrabytes.las",
            "simple.las", "simple.laz", "test1_4.las", "testlas_3_ouster.las", "unregistered_extra_bytes.las",
            "vegetation_1_3.las"]


def test_fixture_list_is_complete(shared_fixtures):
    assert sorted(p.name for p in (shared_fixtures / "las").iterdir()) == sorted(FIXTURES)


@pytest.mark.parametrize("name", FIXTURES)
def test_every_real_fixture_is_read(shared_fixtures, name):
    path = shared_fixtures / "las" / name
    whole = laspy.read(str(path))
    refs = las.discover(path, ConvertOptions())
    assert [(r.sequence, r.frame) for r in refs] == [(path.stem, 0)]
    scan = las.read(refs[0])
    assert scan.n_points == whole.header.point_count
    origin = np.zeros(3) if scan.pose is None else scan.pose[:3, 3]
    world = np.stack([np.asarray(whole.x), np.asarray(whole.y), np.asarray(whole.z)], 1)
    # millimetres survive float32 even for the geo-referenced Ouster scan (551 km east)
    np.testing.assert_allclose(scan.xyz.astype(np.float64) + origin, world, atol=1e-3)
    np.testing.assert_allclose(scan.intensity, np.asarray(whole.intensity) / 65535.0, rtol=1e-6)
    np.testing.assert_array_equal(scan.label, np.asarray(whole.classification))
    assert scan.intensity_rule == las.INTENSITY_RULE and scan.ring_method == "none"


def test_a_folder_with_two_files_of_one_stem_is_refused(shared_fixtures):
    with pytest.raises(BadInputError, match="same sequence name 'simple'|same sequence name '1_4_w_evlr'"):
        las.discover(shared_fixtures / "las", ConvertOptions())


def test_round_trip_per_sequence_with_several_scans(tmp_path):
    rng = np.random.default_rng(4)
    scans = [las_scan("drive/a", f, rng, laser=np.ones(500, np.uint8)) for f in (3, 7, 9)]
    recorded = native_las.write(tmp_path, scans, per="sequence", compress=True)
    refs = las.discover(tmp_path, ConvertOptions())
    assert [(r.sequence, r.frame) for r in refs] == sorted(recorded) == [("drive_a", i) for i in range(3)]
    for ref, scan in zip(refs, scans, strict=True):
        got = las.read(ref)
        np.testing.assert_allclose(got.xyz, scan.xyz, atol=6e-5)  # 0.1 mm scale
        np.testing.assert_allclose(got.intensity * 65535.0, scan.intensity, atol=1e-2)
        np.testing.assert_array_equal(got.label, scan.label)
        np.testing.assert_array_equal(got.ring, scan.ring)
        np.testing.assert_array_equal(got.time, scan.time)
        np.testing.assert_array_equal(got.laser, 1)
        assert got.ring_method == "exact"
        assert got.timestamp_us == scan.timestamp_us
        assert got.facts["sequence"] == "drive/a" and got.facts["frame"] == scan.frame


def test_split_of_a_large_file_into_scans(tmp_path):
    scan = las_scan("big", 0, np.random.default_rng(5), n=1000)
    native_las.write(tmp_path, [scan])
    refs = las.discover(tmp_path, ConvertOptions(extra={"las_max_points": "300"}))
    assert [r.count for r in refs] == [300, 300, 300, 100]
    parts = [las.read(r) for r in refs]
    np.testing.assert_array_equal(np.concatenate([p.label for p in parts]), scan.label)
    np.testing.assert_allclose(np.concatenate([p.xyz for p in parts]), scan.xyz, atol=6e-5)


def test_label_field_names_another_dimension(tmp_path):
    rng = np.random.default_rng(6)
    fine = rng.choice([10, 40, 50], 500).astype(np.int32)
    native_las.write(tmp_path, [las_scan("s", 0, rng, extras={"label": fine})])
    got = las.read(las.discover(tmp_path, ConvertOptions(label_field="label"))[0])
    np.testing.assert_array_equal(got.label, fine)
    with pytest.raises(BadInputError, match="no dimension 'semantic'.*classification"):
        las.discover(tmp_path, ConvertOptions(label_field="semantic"))


def test_separated_frame_runs_are_refused(tmp_path):
    rng = np.random.default_rng(7)
    path = tmp_path / "s.las"
    a, b = las_scan("s", 0, rng, n=50), las_scan("s", 1, rng, n=50)
    native_las.write_file(path, [a, b, a], [native_las.scan_facts(s) for s in (a, b, a)])
    data = laspy.read(str(path))
    data["frame"] = np.repeat(np.array([0, 1, 0], np.int32), 50)  # scan 0 split around scan 1
    data.write(str(path))
    with pytest.raises(BadInputError, match=r"s\.las.*contiguous"):
        las.discover(path, ConvertOptions())


def test_truncated_file_names_the_file(tmp_path):
    native_las.write(tmp_path, [las_scan("cut", 0, np.random.default_rng(8))])
    path = tmp_path / "cut.las"
    path.write_bytes(path.read_bytes()[:-2000])
    with pytest.raises(BadInputError, match="cut.las"):
        las.read(las.discover(path, ConvertOptions())[0])


def test_not_a_las_file(tmp_path):
    path = tmp_path / "fake.las"
    path.write_bytes(b"LASF but not really" * 3)
    with pytest.raises(BadInputError, match="fake.las.*not a readable LAS"):
        las.discover(path, ConvertOptions())


def test_conformance(tmp_path):
    rng = np.random.default_rng(9)
    scans = [las_scan(seq, f, rng) for seq in ("a", "b") for f in (0, 1)]
    recorded = native_las.write(tmp_path / "src", scans)
    assert_conforms("las", Path(tmp_path / "src"), tmp_path, recorded)
