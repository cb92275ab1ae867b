"""Acceptance: a PandaSet tree written the devkit's way (pandas gzip pickles, poses/timestamps/classes JSON).

Per formats.md: ``lidar/NN.pkl.gz`` holds x, y, z in the WORLD frame, i (0-255), t (absolute seconds), d
(0 Pandar64, 1 PandarGT); ``annotations/semseg/NN.pkl.gz`` a ``class`` column (an integer in the real
files, a string in the devkit's docstring); the contract wants x, y, z in the Pandar64 frame of that frame
for both sensors, ``pose`` that frame -> world, ``time`` relative to ``timestamp_us``, ``laser`` = d.
"""

from __future__ import annotations

import gzip
import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.acceptance_common import (
    DRIVEABLE,
    IGNORE,
    LIVING,
    NATURE,
    OBJECT,
    OTHER_GROUND,
    STRUCTURE,
    VEHICLE,
    Build,
    assert_inspect_and_validate,
    assert_refused,
    cli,
    convert,
    pose_of,
    quaternion_wxyz_matrix,
)

pd = pytest.importorskip("pandas")

# labels.md, PandaSet (paper + extension 31 + ignore).
COARSE = {7: DRIVEABLE, 8: DRIVEABLE, 9: DRIVEABLE, 10: DRIVEABLE, 12: DRIVEABLE, 6: OTHER_GROUND,
          11: OTHER_GROUND, 34: STRUCTURE, 35: STRUCTURE, 39: STRUCTURE, 41: STRUCTURE, 42: STRUCTURE,
          13: VEHICLE, 14: VEHICLE, 15: VEHICLE, 16: VEHICLE, 17: VEHICLE, 19: VEHICLE, 20: VEHICLE,
          22: VEHICLE, 23: VEHICLE, 27: VEHICLE, 28: VEHICLE, 29: VEHICLE, 18: VEHICLE, 21: VEHICLE,
          24: VEHICLE, 25: VEHICLE, 26: VEHICLE, 5: NATURE, 30: LIVING, 32: LIVING, 33: LIVING, 36: OBJECT,
          38: OBJECT, 37: OBJECT, 40: OBJECT, 31: LIVING,
          0: IGNORE, 1: IGNORE, 2: IGNORE, 3: IGNORE, 4: IGNORE}
NAMES = {1: "Smoke", 2: "Exhaust", 3: "Spray or rain", 4: "Reflection", 5: "Vegetation", 6: "Ground",
         7: "Road", 8: "Lane Line Marking", 9: "Stop Line Marking", 10: "Other Road Marking", 11: "Sidewalk",
         12: "Driveway", 13: "Car", 14: "Pickup Truck", 15: "Medium-sized Truck", 16: "Semi-truck",
         17: "Towed Object", 18: "Motorcycle", 19: "Other Vehicle - Construction Vehicle",
         20: "Other Vehicle - Uncommon", 21: "Other Vehicle - Pedicab", 22: "Emergency Vehicle", 23: "Bus",
         24: "Personal Mobility Device", 25: "Motorized Scooter", 26: "Bicycle", 27: "Train", 28: "Trolley",
         29: "Tram / Subway", 30: "Pedestrian", 31: "Pedestrian with Object", 32: "Animals - Bird",
         33: "Animals - Other", 34: "Pylons", 35: "Road Barriers", 36: "Signs", 37: "Cones",
         38: "Construction Signs", 39: "Temporary Construction Barriers", 40: "Rolling Containers",
         41: "Building", 42: "Other Static Object"}


def sensor_points(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(xyz in the Pandar64 frame, d): a 360 deg Pandar64 sweep and a forward PandarGT raster."""
    elev64 = np.radians(rng.uniform(-24.0, 14.0, 3000))
    az64 = rng.uniform(-np.pi, np.pi, 3000)
    elev_gt = np.radians(rng.uniform(-9.5, 9.5, 800))
    az_gt = rng.uniform(-0.5, 0.5, 800)
    elev, az = np.r_[elev64, elev_gt], np.r_[az64, az_gt]
    r = rng.uniform(4.0, 60.0, elev.size)
    xyz = np.column_stack([r * np.cos(elev) * np.cos(az), r * np.cos(elev) * np.sin(az), r * np.sin(elev)])
    d = np.r_[np.zeros(3000, np.int64), np.ones(800, np.int64)]
    order = rng.permutation(elev.size)  # the released frames interleave the two sensors
    return xyz[order], d[order]


def write_sequence(root: Path, rng: np.random.Generator, sequence: str, frames: int, labelled: bool,
                   release_style: bool) -> dict:
    seq = root / sequence
    (seq / "lidar").mkdir(parents=True)
    (seq / "annotations" / "semseg").mkdir(parents=True)
    poses, stamps, expected = [], [], {}
    ids = np.array(sorted(COARSE))
    for frame in range(frames):
        angle = 0.3 + 0.05 * frame
        heading = {"w": float(np.cos(angle / 2)), "x": 0.0, "y": 0.01, "z": float(np.sin(angle / 2))}
        position = {"x": -120.5 + 2 * frame, "y": 43.2 + frame, "z": 1.8}
        poses.append({"position": position, "heading": heading})
        stamp = 1557540000.104 + 0.1 * frame
        stamps.append(stamp)
        pose = np.eye(4)
        pose[:3, :3] = quaternion_wxyz_matrix(heading["w"], heading["x"], heading["y"], heading["z"])
        pose[:3, 3] = [position["x"], position["y"], position["z"]]
        xyz, d = sensor_points(rng)
        world = xyz @ pose[:3, :3].T + pose[:3, 3]
        time = rng.uniform(0.0, 0.1, len(xyz))
        intensity = np.round(rng.uniform(0, 255, len(xyz)))
        columns = ["x", "y", "z", "i", "t", "d"]
        data = {"x": world[:, 0], "y": world[:, 1], "z": world[:, 2], "i": intensity, "t": stamp + time,
                "d": d}
        # The released files were pickled by pandas 0.25-1.x (object column names); today's pandas pickles
        # its defaults. Both must read.
        lidar = pd.DataFrame(data, columns=pd.Index(columns, dtype=object) if release_style else columns)
        lidar.to_pickle(seq / "lidar" / f"{frame:02d}.pkl.gz", compression="gzip")
        label = ids[rng.integers(0, ids.size, len(xyz))]
        if labelled:
            # class: an integer in the real files, a string in the devkit's docstring; accept both
            column = label if frame % 2 == 0 else label.astype(str).astype(object)
            pd.DataFrame({"class": column}).to_pickle(seq / "annotations" / "semseg" / f"{frame:02d}.pkl.gz",
                                                      compression="gzip")
        expected[(sequence, frame)] = {"xyz": xyz, "laser": d, "time": time, "intensity": intensity / 255,
                                       "label": label, "pose": pose, "timestamp_us": round(stamp * 1e6)}
    (seq / "lidar" / "poses.json").write_text(json.dumps(poses))
    (seq / "lidar" / "timestamps.json").write_text(json.dumps(stamps))
    if labelled:
        classes = {str(k): v for k, v in NAMES.items()}
        (seq / "annotations" / "semseg" / "classes.json").write_text(json.dumps(classes))
    else:
        shutil.rmtree(seq / "annotations")
    return expected


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("acceptance_pandaset")
    rng = np.random.default_rng(64)
    expected = write_sequence(root / "pandaset", rng, "001", 2, labelled=True, release_style=True)
    expected |= write_sequence(root / "pandaset", rng, "002", 1, labelled=True, release_style=False)
    write_sequence(root / "pandaset", rng, "003", 1, labelled=False, release_style=True)
    convert("pandaset", root / "pandaset", root / "build")
    return root, Build(root / "build"), expected


def test_layout_inspect_validate(built):
    _, build, _ = built
    build.check_layout()
    assert_inspect_and_validate(build.out, {"pandaset"})


def test_frames_in_the_pandar64_frame(built):
    _, build, expected = built
    rows = build.scan_rows("pandaset")
    assert set(rows) == set(expected)  # sequence 003 has no semseg: not converted by default
    ids = np.array(sorted(COARSE))
    lut = np.array([COARSE[i] for i in ids], dtype=np.uint8)
    for key, want in expected.items():
        row = rows[key]
        got = build.scan_points(row)
        xyz = np.column_stack([got["x"], got["y"], got["z"]])
        np.testing.assert_allclose(xyz, want["xyz"], atol=2e-5, err_msg=f"{key}: not the Pandar64 frame")
        np.testing.assert_allclose(pose_of(row), want["pose"], atol=1e-9)
        np.testing.assert_array_equal(got["laser"], want["laser"])
        np.testing.assert_allclose(got["time"], want["time"], atol=2e-6)
        assert row["timestamp_us"] == want["timestamp_us"]
        np.testing.assert_allclose(got["intensity"], want["intensity"], atol=1e-6)
        np.testing.assert_array_equal(got["label"], want["label"])
        np.testing.assert_array_equal(got["coarse"], lut[np.searchsorted(ids, want["label"])])
        assert row["source_path"] == f"{key[0]}/lidar/{key[1]:02d}.pkl.gz"
        # ring 0 = the top beam: along falling elevation the Pandar64's ring never decreases
        top = want["laser"] == 0
        elevation = np.arctan2(want["xyz"][top, 2], np.hypot(want["xyz"][top, 0], want["xyz"][top, 1]))
        ring = got["ring"][top][np.argsort(-elevation)]
        assert (np.diff(ring) >= 0).all() and ring[0] < ring[-1]
        assert (got["ring"] >= 0).all()


class _Shell:
    """A pickle that would run a shell command when loaded."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_a_pickle_that_runs_code_is_refused(built, tmp_path):
    src = Path(shutil.copytree(built[0] / "pandaset", tmp_path / "pandaset"))
    marker = tmp_path / "pwned"
    bad = src / "001" / "lidar" / "01.pkl.gz"
    bad.write_bytes(gzip.compress(pickle.dumps(_Shell(marker))))
    out = tmp_path / "out"
    assert_refused(cli("convert", "pandaset", "--src", src, "--out", out), "01.pkl.gz", out=out)
    assert not marker.exists()

    skipped = cli("convert", "pandaset", "--src", src, "--out", out, "--on-bad-scan", "skip")
    assert skipped.returncode == 0, skipped.stderr
    assert not marker.exists()
    assert set(Build(out).scan_rows("pandaset")) == set(built[2]) - {("001", 1)}
