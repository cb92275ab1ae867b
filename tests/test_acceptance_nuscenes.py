"""Acceptance: a nuScenes-lidarseg v1.0-mini tree written from the devkit's schema and formats.md alone.

The JSON tables follow the devkit's schema (scene, sample, sample_data with ``is_key_frame``, calibrated
sensor, sensor, ego_pose, log, category with ``index``, lidarseg, and the annotation tables), with
camera records beside the lidar ones and every table's records in shuffled order, so the converter must
walk the ``first_sample_token`` / ``next`` chain. ``.pcd.bin`` is float32 x5 with the ring counted 0-31
from the BOTTOM beam, as the real files (fixture: ring 0 at -30.7 deg), ``_lidarseg.bin`` uint8.
"""

from __future__ import annotations

import hashlib
import json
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
    firing_order_sweep,
    pose_of,
    quaternion_wxyz_matrix,
)

# category.json ``index`` as released (formats.md; devkit PR #440), not as the lidarseg docs list them.
CATEGORIES = [
    "noise", "animal", "human.pedestrian.adult", "human.pedestrian.child",
    "human.pedestrian.construction_worker", "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer", "human.pedestrian.stroller", "human.pedestrian.wheelchair",
    "movable_object.barrier", "movable_object.debris", "movable_object.pushable_pullable",
    "movable_object.trafficcone", "static_object.bicycle_rack", "vehicle.bicycle", "vehicle.bus.bendy",
    "vehicle.bus.rigid", "vehicle.car", "vehicle.construction", "vehicle.emergency.ambulance",
    "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer", "vehicle.truck",
    "flat.driveable_surface", "flat.other", "flat.sidewalk", "flat.terrain", "static.manmade",
    "static.other", "static.vegetation", "vehicle.ego",
]
# labels.md, nuScenes-lidarseg (paper + extension + ignore).
COARSE = {24: DRIVEABLE, 25: OTHER_GROUND, 26: OTHER_GROUND, 28: STRUCTURE, 9: STRUCTURE, 15: VEHICLE,
          16: VEHICLE, 17: VEHICLE, 18: VEHICLE, 22: VEHICLE, 23: VEHICLE, 14: VEHICLE, 21: VEHICLE,
          27: NATURE, 30: NATURE, 2: LIVING, 3: LIVING, 4: LIVING, 6: LIVING, 12: OBJECT,
          1: LIVING, 5: LIVING, 7: LIVING, 8: LIVING, 10: OBJECT, 11: OBJECT, 13: OBJECT, 19: VEHICLE,
          20: VEHICLE, 0: IGNORE, 29: IGNORE, 31: IGNORE}
# HDL-32E: 32 even beams from -30.67 (stored ring 0, the bottom) to +10.67 deg.
STORED_ELEVATIONS = -30.67 + 1.33 * np.arange(32)
SCENES = {"scene-0061": 3, "scene-0103": 2}  # mini_train and mini_val (formats.md)
LIDAR_CALIB = {"translation": [0.985793, 0.0, 1.84019],
               "rotation": [0.706749235646644, -0.0153009937885, 0.0173974518125, -0.707084666905]}


def token(*parts: object) -> str:
    return hashlib.md5(":".join(map(str, parts)).encode()).hexdigest()


def transform(record: dict) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quaternion_wxyz_matrix(*record["rotation"])
    m[:3, 3] = record["translation"]
    return m


def write_nuscenes(root: Path, rng: np.random.Generator) -> tuple[dict, dict]:
    """(keyframe expectations, sweep keys) of a two-scene mini tree."""
    version = "v1.0-mini"
    for folder in (version, "samples/LIDAR_TOP", "sweeps/LIDAR_TOP", "samples/CAM_FRONT",
                   f"lidarseg/{version}"):
        (root / folder).mkdir(parents=True)
    tables: dict[str, list] = {name: [] for name in (
        "scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "log", "category",
        "lidarseg", "attribute", "visibility", "instance", "sample_annotation", "map")}
    lidar, cam = token("sensor", "LIDAR_TOP"), token("sensor", "CAM_FRONT")
    tables["sensor"] = [{"token": cam, "channel": "CAM_FRONT", "modality": "camera"},
                        {"token": lidar, "channel": "LIDAR_TOP", "modality": "lidar"}]
    tables["category"] = [{"token": token("cat", i), "name": n, "description": "", "index": i}
                          for i, n in enumerate(CATEGORIES)]
    tables["visibility"] = [{"token": str(i), "level": v, "description": ""}
                            for i, v in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"), 1)]
    expected, sweeps = {}, {}
    for s, (scene, n_keys) in enumerate(SCENES.items()):
        log = f"n015-2018-07-2{s}-11-07-28+0800"
        tables["log"].append({"token": token("log", scene), "logfile": log, "vehicle": "n015",
                              "date_captured": "2018-07-24", "location": "singapore-onenorth"})
        tables["map"].append({"token": token("map", scene), "log_tokens": [token("log", scene)],
                              "category": "semantic_prior", "filename": f"maps/{token('png', s)}.png"})
        lidar_cs, cam_cs = token("cs", scene, "lidar"), token("cs", scene, "cam")
        tables["calibrated_sensor"] += [
            {"token": lidar_cs, "sensor_token": lidar, **LIDAR_CALIB, "camera_intrinsic": []},
            {"token": cam_cs, "sensor_token": cam, "translation": [1.7, 0.0, 1.5],
             "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": [[1266.4, 0, 816.3], [0, 1266.4, 491.5],
                                                                    [0, 0, 1]]}]
        samples = [token("sample", scene, k) for k in range(n_keys)]
        base_us = 1532402927647951 + s * 10**9
        lidar_records = []  # (timestamp, keyframe index or None)
        for k in range(n_keys):
            lidar_records.append((base_us + k * 500_000, k))
            if k + 1 < n_keys:
                lidar_records += [(base_us + k * 500_000 + j * 50_000, None) for j in (1, 2)]
        sd_tokens = [token("sd", scene, t) for t, _ in lidar_records]
        for i, (stamp, key) in enumerate(lidar_records):
            folder = "samples" if key is not None else "sweeps"
            filename = f"{folder}/LIDAR_TOP/{log}__LIDAR_TOP__{stamp}.pcd.bin"
            xyz, ring = firing_order_sweep(rng, STORED_ELEVATIONS[::-1], 90)
            intensity = np.round(rng.uniform(0, 255, len(xyz))).astype(np.float32)
            intensity[:2] = [0, 255]
            stored_ring = (31 - ring).astype(np.float32)  # the files count from the bottom
            np.column_stack([xyz, intensity, stored_ring]).astype("<f4").tofile(root / filename)
            ego = {"token": token("ego", scene, stamp), "timestamp": stamp,
                   "rotation": list(np.r_[np.cos(0.1 * i + s), 0, 0, np.sin(0.1 * i + s)]),
                   "translation": [400.0 + 3 * i, 1100.0 - s * 50, 0.0]}
            tables["ego_pose"].append(ego)
            # a sweep belongs to the sample that follows it (as nuScenes links them)
            sample_index = key if key is not None else next(
                k for k in range(n_keys) if base_us + k * 500_000 > stamp)
            tables["sample_data"].append({
                "token": sd_tokens[i], "sample_token": samples[sample_index], "ego_pose_token": ego["token"],
                "calibrated_sensor_token": lidar_cs, "timestamp": stamp, "fileformat": "pcd",
                "is_key_frame": key is not None, "height": 0, "width": 0, "filename": filename,
                "prev": sd_tokens[i - 1] if i else "",
                "next": sd_tokens[i + 1] if i + 1 < len(sd_tokens) else ""})
            if key is None:
                sweeps[(scene, stamp)] = len(xyz)
                continue
            labels = rng.integers(0, 32, len(xyz)).astype(np.uint8)
            seg = {"token": token("seg", scene, key), "sample_data_token": sd_tokens[i],
                   "filename": f"lidarseg/{version}/{token('seg', scene, key)}_lidarseg.bin"}
            labels.tofile(root / seg["filename"])
            tables["lidarseg"].append(seg)
            cam_file = f"samples/CAM_FRONT/{log}__CAM_FRONT__{stamp + 12}.jpg"
            tables["sample_data"].append({
                "token": token("cam", scene, key), "sample_token": samples[key],
                "ego_pose_token": ego["token"], "calibrated_sensor_token": cam_cs, "timestamp": stamp + 12,
                "fileformat": "jpg", "is_key_frame": True, "height": 900, "width": 1600, "filename": cam_file,
                "prev": "", "next": ""})
            expected[(scene, key)] = {
                "xyz": xyz, "intensity": intensity / np.float32(255), "ring": ring,
                "label": labels.astype(np.int32),
                "split": "train" if scene == "scene-0061" else "val", "timestamp_us": stamp,
                "pose": transform(ego) @ transform(LIDAR_CALIB), "source_path": filename}
        for k in range(n_keys):
            tables["sample"].append({"token": samples[k], "timestamp": base_us + k * 500_000,
                                     "prev": samples[k - 1] if k else "",
                                     "next": samples[k + 1] if k + 1 < n_keys else "",
                                     "scene_token": token("scene", scene)})
        tables["scene"].append({"token": token("scene", scene), "log_token": token("log", scene),
                                "nbr_samples": n_keys, "first_sample_token": samples[0],
                                "last_sample_token": samples[-1], "name": scene, "description": "acceptance"})
    for name, records in tables.items():
        order = rng.permutation(len(records))  # the devkit indexes by token: record order means nothing
        (root / version / f"{name}.json").write_text(json.dumps([records[i] for i in order], indent=0))
    return expected, sweeps


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("acceptance_nuscenes")
    expected, sweeps = write_nuscenes(root / "nuscenes", np.random.default_rng(61))
    convert("nuscenes", root / "nuscenes", root / "build")
    return root, Build(root / "build"), expected, sweeps


def test_layout_inspect_validate(built):
    _, build, _, _ = built
    build.check_layout()
    assert_inspect_and_validate(build.out, {"nuscenes"})


def test_keyframes(built):
    _, build, expected, _ = built
    rows = build.scan_rows("nuscenes")
    assert set(rows) == set(expected)  # keyframes only, numbered along the sample chain from 0
    ids = np.array(sorted(COARSE))
    lut = np.array([COARSE[i] for i in ids], dtype=np.uint8)
    for key, want in expected.items():
        row = rows[key]
        got = build.scan_points(row)
        np.testing.assert_array_equal(np.column_stack([got["x"], got["y"], got["z"]]), want["xyz"])
        np.testing.assert_array_equal(got["ring"], want["ring"], err_msg="ring 0 must be the top beam")
        np.testing.assert_allclose(got["intensity"], want["intensity"], atol=1e-6)
        np.testing.assert_array_equal(got["label"], want["label"])
        np.testing.assert_array_equal(got["coarse"], lut[np.searchsorted(ids, want["label"])])
        np.testing.assert_allclose(pose_of(row), want["pose"], atol=1e-6)
        assert row["timestamp_us"] == want["timestamp_us"]
        assert row["split"] == want["split"]
        assert row["ring_method"] == "exact"
        assert row["source_path"] == want["source_path"]
        assert (got["laser"] == 0).all()


def test_sweeps_only_on_request(built, tmp_path):
    root, _, expected, sweeps = built
    out = tmp_path / "all"
    convert("nuscenes", root / "nuscenes", out, "--unlabelled")
    rows = Build(out).scan_rows("nuscenes")
    assert set(expected) <= set(rows)  # keyframe numbers do not move
    assert len(rows) == len(expected) + len(sweeps)
    for key, row in rows.items():
        if key in expected:
            assert row["timestamp_us"] == expected[key]["timestamp_us"]
        else:
            assert row["n_points"] == sweeps[(key[0], row["timestamp_us"])]
            coarse = Build(out).scan_points(row)["coarse"]
            assert (coarse == IGNORE).all()  # unlabelled scans carry coarse 255 throughout (contract)


def _copy(root: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(root / "nuscenes", tmp_path / "nuscenes"))


def test_lidarseg_length_mismatch(built, tmp_path):
    src = _copy(built[0], tmp_path)
    seg = json.loads((src / "v1.0-mini" / "lidarseg.json").read_text())[0]["filename"]
    path = src / seg
    path.write_bytes(path.read_bytes() + b"\x00")
    out = tmp_path / "out"
    assert_refused(cli("convert", "nuscenes", "--src", src, "--out", out), Path(seg).name, out=out)


def test_category_table_as_the_docs_list_it_is_refused(built, tmp_path):
    """The lidarseg docs' ids for 25-30 are wrong (formats.md): a table that uses them is not mapped."""
    src = _copy(built[0], tmp_path)
    path = src / "v1.0-mini" / "category.json"
    table = json.loads(path.read_text())
    swap = {"flat.other": 28, "static.manmade": 25}
    for record in table:
        record["index"] = swap.get(record["name"], record["index"])
    path.write_text(json.dumps(table))
    out = tmp_path / "out"
    assert_refused(cli("convert", "nuscenes", "--src", src, "--out", out), "category.json", out=out)
