"""Acceptance: SemanticKITTI, SemanticPOSS, ParisLuco3D and KITTI-360 trees written from formats.md alone.

Each tree is written here with plain numpy (no project writer), converted with the installed CLI into ONE
build folder (the contract lets a folder hold several datasets), and read back by contract.md alone.
Expected coarse ids are labels.md's, written out below.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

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
    rigid,
)

# top beam first (the real table is uneven; the azimuth-wrap rule does not care)
HDL64_ELEVATIONS = np.linspace(2.0, -24.8, 64)
HDL32_ELEVATIONS = -30.67 + 1.33 * np.arange(32)[::-1]  # formats.md: 32 even beams, listed top first

# labels.md, SemanticKITTI (default policy); the paper policy ignores the two extension classes 52, 99.
SK_COARSE = {0: IGNORE, 1: IGNORE, 10: VEHICLE, 11: VEHICLE, 13: VEHICLE, 15: VEHICLE, 16: VEHICLE,
             18: VEHICLE, 20: VEHICLE, 30: LIVING, 31: LIVING, 32: LIVING, 40: DRIVEABLE, 44: DRIVEABLE,
             48: OTHER_GROUND, 49: OTHER_GROUND, 50: STRUCTURE, 51: STRUCTURE, 52: STRUCTURE, 60: DRIVEABLE,
             70: NATURE, 71: NATURE, 72: NATURE, 80: OBJECT, 81: OBJECT, 99: OBJECT, 252: VEHICLE,
             253: LIVING, 254: LIVING, 255: LIVING, 256: VEHICLE, 257: VEHICLE, 258: VEHICLE, 259: VEHICLE}
SK_EXTENSION = (52, 99)
# labels.md, SemanticPOSS.
POSS_COARSE = {0: IGNORE, 1: IGNORE, 2: IGNORE, 3: IGNORE, 18: IGNORE, 19: IGNORE, 20: IGNORE, 4: LIVING,
               5: LIVING, 6: LIVING, 7: VEHICLE, 21: VEHICLE, 8: NATURE, 9: NATURE, 10: OBJECT, 11: OBJECT,
               12: OBJECT, 13: OBJECT, 14: OBJECT, 16: OBJECT, 15: STRUCTURE, 17: STRUCTURE, 22: DRIVEABLE}
# labels.md, ParisLuco3D: the 45 names by COLA-7 class (the release supplies the ids).
LUCO_BY_CLASS = {
    DRIVEABLE: ["Road", "Zebra-crosswalk", "Road-marking", "Parking", "Bus-lane"],
    OTHER_GROUND: ["Sidewalk", "Roundabout", "Bike-lane", "Central-median"],
    STRUCTURE: ["Building", "Fence", "Restaurant-terrace", "Temporary-barrier", "Bus-stop", "Metro-entrance",
                "Parking-entrance"],
    VEHICLE: ["Car", "Bus", "Truck", "Construction-vehicle", "Trailer", "Bicycle", "Motorcycle", "Scooter"],
    NATURE: ["Vegetation", "Trunk", "Terrain", "Vegetation-fence"],
    LIVING: ["Person", "Bicyclist", "Motorcyclist"],
    OBJECT: ["Pole", "Traffic-light", "Traffic-sign", "Light-pole", "Ad-spot", "Garbage-container",
             "Garbage-can", "Other-object", "Pedestrian-post", "Road-post", "Bike-rack", "Bench", "Bike-post",
             "Traffic-cone"],
}
# labels.md, KITTI-360 (paper + extension + ignore); -1 = a raw point the transfer could not label.
K360_COARSE = {
    7: DRIVEABLE, 8: OTHER_GROUND, 11: STRUCTURE, 12: STRUCTURE, 13: STRUCTURE, 17: OBJECT, 19: OBJECT,
    20: OBJECT, 21: NATURE, 22: NATURE, 24: LIVING, 25: LIVING, 26: VEHICLE, 27: VEHICLE, 28: VEHICLE,
    31: VEHICLE, 32: VEHICLE, 33: VEHICLE,  # paper
    4: OBJECT, 5: OBJECT, 39: OBJECT, 40: OBJECT, 41: OBJECT, 6: OTHER_GROUND, 10: OTHER_GROUND, 9: DRIVEABLE,
    14: STRUCTURE, 15: STRUCTURE, 16: STRUCTURE, 34: STRUCTURE, 35: STRUCTURE, 36: STRUCTURE, 18: OBJECT,
    37: OBJECT, 38: OBJECT, 29: VEHICLE, 30: VEHICLE, 43: VEHICLE,  # extension
    0: IGNORE, 1: IGNORE, 2: IGNORE, 3: IGNORE, 23: IGNORE, 42: IGNORE, 44: IGNORE, -1: IGNORE}


def coarse_of(table: dict[int, int], fine: np.ndarray) -> np.ndarray:
    ids = np.array(sorted(table))
    lut = np.array([table[i] for i in ids], dtype=np.uint8)
    return lut[np.searchsorted(ids, fine)]


def write_matrix_lines(path: Path, keyed: dict[str, np.ndarray]) -> None:
    path.write_text("".join(f"{k}: {' '.join(f'{v:.12e}' for v in m[:3, :4].reshape(-1))}\n"
                            for k, m in keyed.items()))


# ------------------------------------------------------------------------------------------ SemanticKITTI

# velodyne -> cam0 as on the KITTI cars: x forward -> z, y left -> -x, z up -> -y, a few cm apart.
TR = np.array([[0.0004, -0.99997, -0.0072, -0.0123], [-0.0072, 0.0081, -0.99994, -0.0546],
               [0.99997, 0.0005, -0.0081, -0.2921], [0, 0, 0, 1]])


def write_semantickitti(root: Path, rng: np.random.Generator) -> dict:
    """sequences/{00,08,11}: 00 scans 0, 1, 3 (train), 08 scan 0 (val), 11 scan 0 (test, no labels)."""
    expected = {}
    layout = {"00": [0, 1, 3], "08": [0], "11": [0]}
    ids = np.array(sorted(SK_COARSE))
    for seq, frames in layout.items():
        folder = root / "sequences" / seq
        (folder / "velodyne").mkdir(parents=True)
        n_poses = max(frames) + 1
        cam_poses = [rigid((0, 0.05 * f, 0), (0.1 * f, 0.0, 1.3 * f)) for f in range(n_poses)]
        write_matrix_lines(folder / "calib.txt", {"P0": np.eye(4), "P1": np.eye(4), "P2": np.eye(4),
                                                 "P3": np.eye(4), "Tr": TR})
        (folder / "poses.txt").write_text("".join(" ".join(f"{v:.12e}" for v in p[:3, :4].reshape(-1)) + "\n"
                                                  for p in cam_poses))
        times = 0.1036 * np.arange(n_poses)
        (folder / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
        for frame in frames:
            xyz, ring = firing_order_sweep(rng, HDL64_ELEVATIONS, 150)
            remission = rng.uniform(0.0, 1.0, len(xyz)).astype(np.float32)
            remission[:3] = [0.0, 1.0, 1.25]  # 1.25: out of range, clipped (formats.md)
            np.column_stack([xyz, remission]).astype("<f4").tofile(folder / "velodyne" / f"{frame:06d}.bin")
            semantic = ids[rng.integers(0, ids.size, len(xyz))]
            instance = np.where(np.isin(semantic, [10, 30, 252, 253]), rng.integers(1, 1 << 16, len(xyz)), 0)
            if seq != "11":
                (folder / "labels").mkdir(exist_ok=True)
                packed = (instance.astype(np.uint32) << 16) | semantic.astype(np.uint32)
                packed.astype("<u4").tofile(folder / "labels" / f"{frame:06d}.label")
                expected[(seq, frame)] = {
                    "xyz": xyz, "intensity": np.clip(remission, 0, 1), "ring": ring, "label": semantic,
                    "instance": instance, "split": "train" if seq == "00" else "val",
                    "pose": np.linalg.inv(TR) @ cam_poses[frame] @ TR,
                    "timestamp_us": int(round(times[frame] * 1e6)),
                    "source_path": f"sequences/{seq}/velodyne/{frame:06d}.bin"}
    return expected


# ------------------------------------------------------------------------------------------- SemanticPOSS

def write_semanticposs(root: Path, rng: np.random.Generator) -> dict:
    """sequences/00 scan 0 (intensity 0-255) and sequences/01 scan 0 (intensity already in [0, 1])."""
    expected = {}
    elevations = np.linspace(7.0, -16.0, 40)
    ids = np.array(sorted(POSS_COARSE))
    for seq, scale in (("00", 255.0), ("01", 1.0)):
        folder = root / "sequences" / seq
        for sub in ("velodyne", "labels", "tag"):
            (folder / sub).mkdir(parents=True)
        tag = rng.random((40, 1800)) < 0.05
        cells = np.flatnonzero(tag)  # row-major True cells = the points, in order (formats.md)
        ring, column = cells // 1800, cells % 1800
        azimuth = -(column + 0.5) / 1800 * 2 * np.pi
        elevation = np.radians(elevations[ring])
        distance = rng.uniform(3.0, 30.0, cells.size)
        xyz = np.column_stack([distance * np.cos(elevation) * np.cos(azimuth),
                               distance * np.cos(elevation) * np.sin(azimuth),
                               distance * np.sin(elevation)]).astype(np.float32)
        raw = np.round(rng.uniform(0, 255, cells.size)).astype(np.float32)
        raw[:2] = [0, 255]
        stored = raw / np.float32(255.0) if scale == 1.0 else raw
        np.column_stack([xyz, stored]).astype("<f4").tofile(folder / "velodyne" / "000000.bin")
        semantic = ids[rng.integers(0, ids.size, cells.size)]
        semantic.astype("<u4").tofile(folder / "labels" / "000000.label")
        tag.astype(np.bool_).tofile(folder / "tag" / "000000.tag")
        expected[(seq, 0)] = {"xyz": xyz, "intensity": raw / np.float32(255.0), "ring": ring.astype(np.int16),
                              "label": semantic, "split": "none"}
    return expected


# -------------------------------------------------------------------------------------------- ParisLuco3D

def write_parisluco3d(root: Path, rng: np.random.Generator) -> dict:
    """A SemanticKITTI-style release with its YAML id -> name table; points SHUFFLED (not firing order)."""
    names = [n for group in LUCO_BY_CLASS.values() for n in group]
    release = {0: "unlabeled", **{i + 1: n for i, n in enumerate(names)}}
    coarse = {0: IGNORE, **{i: c for c, group in LUCO_BY_CLASS.items() for n in group
                            for i, m in release.items() if m == n}}
    root.mkdir(parents=True)
    (root / "parisluco3d.yaml").write_text(
        "# ParisLuco3D class table\nlabels:\n" + "".join(f"  {i}: \"{n}\"\n" for i, n in release.items()))
    folder = root / "sequences" / "00"
    (folder / "velodyne").mkdir(parents=True)
    (folder / "labels").mkdir()
    expected = {}
    for frame in (0, 1):
        xyz, ring = firing_order_sweep(rng, HDL32_ELEVATIONS, 120)
        order = rng.permutation(len(xyz))
        xyz, ring = xyz[order], ring[order]
        raw = np.round(rng.uniform(0, 255, len(xyz))).astype(np.float32)
        np.column_stack([xyz, raw]).astype("<f4").tofile(folder / "velodyne" / f"{frame:06d}.bin")
        semantic = rng.integers(0, len(release), len(xyz))
        semantic.astype("<u4").tofile(folder / "labels" / f"{frame:06d}.label")
        expected[("00", frame)] = {"xyz": xyz, "intensity": raw / np.float32(255.0), "ring": ring,
                                   "label": semantic, "split": "none", "coarse_table": coarse}
    return expected


# ---------------------------------------------------------------------------------------------- KITTI-360

DRIVE = "2013_05_28_drive_0000_sync"
CAM_TO_POSE = rigid((-1.47, 0.03, -1.5), (1.57, 0.0, -0.65))  # image_00 -> IMU/GPS pose frame
CAM_TO_VELO = rigid((1.2, -1.2, 1.2), (0.80, 0.30, -0.18))  # cam0 -> velodyne
IMU_POSE = rigid((0.01, -0.02, 0.7), (1234.5, 987.6, 115.2))  # the vehicle stands still: one pose


def _ply(path: Path, fields: list[tuple[str, str, str]], columns: dict[str, np.ndarray]) -> None:
    """A binary_little_endian PLY with one vertex element (the header as kitti360Scripts' files)."""
    n = len(columns["x"])
    data = np.zeros(n, dtype=[(name, code) for _, name, code in fields])
    for _, name, _ in fields:
        data[name] = columns[name]
    header = ["ply", "format binary_little_endian 1.0", "comment written from formats.md",
              f"element vertex {n}", *[f"property {kind} {name}" for kind, name, _ in fields], "end_header"]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(("\n".join(header) + "\n").encode() + data.tobytes())


STATIC_FIELDS = [("float", "x", "<f4"), ("float", "y", "<f4"), ("float", "z", "<f4"), ("uchar", "red", "u1"),
                 ("uchar", "green", "u1"), ("uchar", "blue", "u1"), ("int", "semantic", "<i4"),
                 ("int", "instance", "<i4"), ("uchar", "visible", "u1"), ("float", "confidence", "<f4")]
DYNAMIC_FIELDS = STATIC_FIELDS[:-1] + [("int", "timestamp", "<i4"), ("float", "confidence", "<f4")]


def write_kitti360(root: Path, rng: np.random.Generator) -> dict:
    """Frames 0-5 of one drive, windows 0-2 (train) and 3-5 (val); frame 4 has no pose (skipped)."""
    velo_to_pose = CAM_TO_POSE @ np.linalg.inv(CAM_TO_VELO)  # formats.md: TrCamToPose @ inv(TrCam0ToVelo)
    to_world = IMU_POSE @ velo_to_pose
    base, ring = firing_order_sweep(rng, HDL64_ELEVATIONS, 120, keep=1.0)
    azimuth = np.degrees(np.arctan2(base[:, 1], base[:, 0])) % 360
    sector = (azimuth // 30).astype(int)
    semantic = np.array([7, 8, 11, 21, 26, 17, 9, 23, 44, 41, 22, 13])[sector]
    hole = (azimuth > 100) & (azimuth < 140)  # no static vertex here: unmatched raw points
    car = (azimuth > 200) & (azimuth < 215) & (ring > 30)  # a moving car: dynamic vertices only
    world = base.astype(np.float64) @ to_world[:3, :3].T + to_world[:3, 3]
    static = ~hole & ~car

    calib = root / "calibration"
    calib.mkdir(parents=True)
    write_matrix_lines(calib / "calib_cam_to_pose.txt", {f"image_0{i}": CAM_TO_POSE for i in range(4)})
    (calib / "calib_cam_to_velo.txt").write_text(" ".join(f"{v:.12e}" for v in CAM_TO_VELO[:3].reshape(-1)))
    poses = root / "data_poses" / DRIVE / "poses.txt"
    poses.parent.mkdir(parents=True)
    poses.write_text("".join(f"{f} " + " ".join(f"{v:.12e}" for v in IMU_POSE[:3].reshape(-1)) + "\n"
                             for f in (0, 1, 2, 3, 5)))
    raw_dir = root / "data_3d_raw" / DRIVE / "velodyne_points"
    (raw_dir / "data").mkdir(parents=True)
    start = np.datetime64("2013-05-28T08:46:02.904474469", "ns")
    stamps_ns = start + np.arange(6) * np.timedelta64(103_000_000, "ns")
    (raw_dir / "timestamps.txt").write_text("".join(str(s).replace("T", " ") + "\n" for s in stamps_ns))

    semantics = root / "data_3d_semantics" / "train"
    windows = {(0, 2): "train", (3, 5): "val"}
    for split in ("train", "val"):
        listed = [f"data_3d_semantics/train/{DRIVE}/static/{a:010d}_{b:010d}.ply\n"
                  for (a, b), s in windows.items() if s == split]
        if split == "train":
            listed.append(f"data_3d_semantics/train/{MOVING}/static/0000000000_0000000003.ply\n")
        semantics.mkdir(parents=True, exist_ok=True)
        (semantics / f"2013_05_28_drive_{split}.txt").write_text("".join(listed))
    dyn_frames = {0: 0, 1: 7, 2: 2, 3: 3, 4: 4, 5: 5}  # frame 1's car vertices carry another frame's stamp
    for (first, last) in windows:
        stem = f"{first:010d}_{last:010d}.ply"
        cols = {"x": world[static, 0], "y": world[static, 1], "z": world[static, 2],
                "red": sector[static] * 20, "green": 0, "blue": 0, "semantic": semantic[static],
                "instance": semantic[static] * 1000 + (sector[static] == 4) * 7, "visible": 1,
                "confidence": 0.9}
        _ply(semantics / DRIVE / "static" / stem, STATIC_FIELDS, cols)
        frames = np.repeat(np.arange(first, last + 1), car.sum())
        car_world = np.tile(world[car], (last - first + 1, 1))
        _ply(semantics / DRIVE / "dynamic" / stem, DYNAMIC_FIELDS, {
            "x": car_world[:, 0], "y": car_world[:, 1], "z": car_world[:, 2], "red": 0, "green": 0, "blue": 0,
            "semantic": 26, "instance": 26003, "visible": 1,
            "timestamp": np.array([dyn_frames[f] for f in range(6)])[frames], "confidence": 0.8})

    # the transfer sees the vertices as the files store them (float32)
    static_tree = cKDTree(world[static].astype(np.float32).astype(np.float64))
    car_tree = cKDTree(world[car].astype(np.float32).astype(np.float64))
    expected = {}
    for frame in range(6):
        keep = rng.random(len(base)) < 0.9
        remission = rng.uniform(0, 1, keep.sum()).astype(np.float32)
        np.column_stack([base[keep], remission]).astype("<f4").tofile(raw_dir / "data" / f"{frame:010d}.bin")
        if frame == 4:
            continue  # no pose: skipped (formats.md)
        points = world[keep]
        fine = np.full(len(points), -1)
        dist, idx = static_tree.query(points, distance_upper_bound=0.5)
        hit = np.isfinite(dist)
        fine[hit] = semantic[static][idx[hit]]
        if dyn_frames[frame] == frame:  # dynamic vertices of the same frame only
            d_dyn, _ = car_tree.query(points, distance_upper_bound=0.5)
            fine[d_dyn < dist] = 26
        expected[(DRIVE, frame)] = {
            "xyz": base[keep], "intensity": remission, "ring": ring[keep], "label": fine,
            "split": "train" if frame <= 2 else "val", "pose": to_world,
            "timestamp_us": int(stamps_ns[frame].astype("datetime64[us]").astype(np.int64)),
            "source_path": f"data_3d_raw/{DRIVE}/velodyne_points/data/{frame:010d}.bin"}
    expected |= write_moving_drive(root, rng, velo_to_pose)
    return expected


MOVING = "2013_05_28_drive_0002_sync"


def official_curl(raw: np.ndarray, poses: list[np.ndarray], frame: int, velo_to_pose: np.ndarray) -> np.ndarray:
    """formats.md's de-skew with accumuLaser's CurlParametersFromPoses (motion to the previous pose, to
    the next one for frame 0, in the velodyne frame): rotate by Rodrigues(s r), move by s t."""
    from scipy.spatial.transform import Rotation

    if frame == 0:
        relative = np.linalg.inv(poses[1]) @ poses[0]
    else:
        relative = np.linalg.inv(poses[frame]) @ poses[frame - 1]
    delta = np.linalg.inv(velo_to_pose) @ relative @ velo_to_pose
    r, t = Rotation.from_matrix(delta[:3, :3]).as_rotvec(), delta[:3, 3]
    v = raw.astype(np.float64)
    s = 0.5 * np.arctan2(v[:, 1], v[:, 0]) / np.pi
    return Rotation.from_rotvec(s[:, None] * r).apply(v) + s[:, None] * t


def write_moving_drive(root: Path, rng: np.random.Generator, velo_to_pose: np.ndarray) -> dict:
    """A second drive at about 15 m/s, turning: the de-skew matters; one window 0-3 (train)."""
    poses = [IMU_POSE @ rigid((0, 0, 0.03 * f), (1.5 * f, 0.1 * f, 0)) for f in range(4)]
    path = root / "data_poses" / MOVING / "poses.txt"
    path.parent.mkdir(parents=True)
    path.write_text("".join(f"{f} " + " ".join(f"{v:.15e}" for v in p[:3].reshape(-1)) + "\n"
                            for f, p in enumerate(poses)))
    data = root / "data_3d_raw" / MOVING / "velodyne_points" / "data"
    data.mkdir(parents=True)
    expected, world_all, labels_all = {}, [], []
    for frame in range(4):
        raw, ring = firing_order_sweep(rng, HDL64_ELEVATIONS, 100)
        remission = rng.uniform(0, 1, len(raw)).astype(np.float32)
        np.column_stack([raw, remission]).astype("<f4").tofile(data / f"{frame:010d}.bin")
        curled = official_curl(raw, poses, frame, velo_to_pose)
        to_world = poses[frame] @ velo_to_pose
        semantic = np.array([7, 8, 11, 21, 26, 17])[(np.degrees(np.arctan2(raw[:, 1], raw[:, 0])) % 360 // 60)
                                                     .astype(int)]
        world_all.append(curled @ to_world[:3, :3].T + to_world[:3, 3])
        labels_all.append(semantic)
        expected[(MOVING, frame)] = {"xyz": curled, "intensity": remission, "ring": ring, "label": semantic,
                                     "split": "train", "pose": to_world}
    world = np.concatenate(world_all)
    semantic = np.concatenate(labels_all)
    _ply(root / "data_3d_semantics" / "train" / MOVING / "static" / "0000000000_0000000003.ply", STATIC_FIELDS,
         {"x": world[:, 0], "y": world[:, 1], "z": world[:, 2], "red": 0, "green": 0, "blue": 0,
          "semantic": semantic, "instance": semantic * 1000, "visible": 1, "confidence": 1.0})
    return expected


# ------------------------------------------------------------------------------------------------ the build

@pytest.fixture(scope="module")
def built(tmp_path_factory):
    rng = np.random.default_rng(20240607)
    root = tmp_path_factory.mktemp("acceptance_kitti")
    out = root / "build"
    expected = {}
    writers = {"semantickitti": write_semantickitti, "semanticposs": write_semanticposs,
               "parisluco3d": write_parisluco3d, "kitti360": write_kitti360}
    for name, writer in writers.items():
        expected[name] = writer(root / name, rng)
        convert(name, root / name, out)
    return root, Build(out), expected


def check_points(build: Build, dataset: str, expected: dict, coarse_table: dict[int, int] | None,
                 ring_method: str, atol: float = 0.0) -> None:
    rows = build.scan_rows(dataset)
    assert set(rows) == set(expected), sorted(set(rows) ^ set(expected))
    for key, want in expected.items():
        row = rows[key]
        got = build.scan_points(row)
        assert row["n_points"] == len(want["xyz"]), key
        np.testing.assert_allclose(np.column_stack([got["x"], got["y"], got["z"]]), want["xyz"], atol=atol,
                                   rtol=0, err_msg=f"{dataset} {key} xyz (original order)")
        np.testing.assert_allclose(got["intensity"], want["intensity"], atol=1e-6, err_msg=f"{key} intensity")
        np.testing.assert_array_equal(got["label"], want["label"], err_msg=f"{dataset} {key} fine label")
        table = want.get("coarse_table", coarse_table)
        np.testing.assert_array_equal(got["coarse"], coarse_of(table, want["label"]), err_msg=f"{key} coarse")
        np.testing.assert_array_equal(got["ring"], want["ring"], err_msg=f"{dataset} {key} ring (0 = top)")
        assert row["ring_method"] == ring_method, (key, row["ring_method"])
        assert (got["laser"] == 0).all()
        assert row["split"] == want["split"], (key, row["split"])
        if "instance" in want:
            np.testing.assert_array_equal(got["instance"], want["instance"])
        if "pose" in want:
            np.testing.assert_allclose(pose_of(row), want["pose"], atol=1e-6, err_msg=f"{key} pose")
        if "timestamp_us" in want:
            assert abs(row["timestamp_us"] - want["timestamp_us"]) <= 1, (key, row["timestamp_us"])
        if "source_path" in want:
            assert row["source_path"] == want["source_path"]
        # the contract's own reader, pyarrow.dataset with hive partitioning, gives the same rows in order
        same = build.dataset_points(dataset, key[0], key[1], ["x", "label"])
        np.testing.assert_array_equal(same["x"].to_numpy(), got["x"])
        np.testing.assert_array_equal(same["label"].to_numpy(), got["label"])


def test_build_layout_inspect_validate(built):
    _, build, expected = built
    build.check_layout()
    assert_inspect_and_validate(build.out, set(expected))


def test_semantickitti(built):
    _, build, expected = built
    check_points(build, "semantickitti", expected["semantickitti"], SK_COARSE, "azimuth_wrap")
    rows = build.scan_rows("semantickitti")
    assert ("11", 0) not in rows  # the test sequence has no labels: not converted by default
    assert all(r["sensor"] for r in rows.values())


def test_semanticposs(built):
    _, build, expected = built
    check_points(build, "semanticposs", expected["semanticposs"], POSS_COARSE, "exact")


def test_parisluco3d(built):
    _, build, expected = built
    check_points(build, "parisluco3d", expected["parisluco3d"], None, "beam_table")


def test_kitti360(built):
    _, build, expected = built
    want = expected["kitti360"]
    labels = np.concatenate([w["label"] for w in want.values()])
    assert (labels == -1).any() and (labels == 26).any() and (labels == 7).any()  # the tree covers each case
    # the stationary vehicle makes the official de-skew the identity: xyz = the raw points (float64 math)
    check_points(build, "kitti360", want, K360_COARSE, "azimuth_wrap", atol=1e-5)


def test_semantickitti_paper_policy(built, tmp_path):
    root, _, expected = built
    out = tmp_path / "paper"
    convert("semantickitti", root / "semantickitti", out, "--label-policy", "paper")
    build = Build(out)
    paper = {**SK_COARSE, **{i: IGNORE for i in SK_EXTENSION}}
    for key, row in build.scan_rows("semantickitti").items():
        got = build.scan_points(row)
        fine = expected["semantickitti"][key]["label"]
        np.testing.assert_array_equal(got["coarse"], coarse_of(paper, fine))


def _copy_tree(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_semantickitti_bad_label_file(built, tmp_path):
    root, _, expected = built
    src = _copy_tree(root / "semantickitti", tmp_path / "sk")
    bad = src / "sequences" / "00" / "labels" / "000001.label"
    bad.write_bytes(bad.read_bytes()[:-8])  # two labels short of the points
    out = tmp_path / "out"
    assert_refused(cli("convert", "semantickitti", "--src", src, "--out", out), "000001.label", out=out)

    skipped = cli("convert", "semantickitti", "--src", src, "--out", out, "--on-bad-scan", "skip")
    assert skipped.returncode == 0, skipped.stderr
    assert "000001" in skipped.stdout + skipped.stderr
    assert set(Build(out).scan_rows("semantickitti")) == set(expected["semantickitti"]) - {("00", 1)}
    assert cli("validate", out).returncode == 0


def test_semantickitti_unknown_label_id(built, tmp_path):
    root, _, _ = built
    src = _copy_tree(root / "semantickitti", tmp_path / "sk")
    bad = src / "sequences" / "08" / "labels" / "000000.label"
    values = np.fromfile(bad, dtype="<u4")
    values[5] = (3 << 16) | 77  # 77 is no SemanticKITTI class: an error, never a silent 0 (labels.md)
    values.tofile(bad)
    out = tmp_path / "out"
    assert_refused(cli("convert", "semantickitti", "--src", src, "--out", out), "000000.label", "77", out=out)


def test_semanticposs_bad_tag(built, tmp_path):
    root, _, _ = built
    src = _copy_tree(root / "semanticposs", tmp_path / "poss")
    tag = src / "sequences" / "01" / "tag" / "000000.tag"
    cells = np.fromfile(tag, dtype=np.bool_)
    cells[np.flatnonzero(~cells)[0]] = True  # one more occupied cell than points
    cells.tofile(tag)
    out = tmp_path / "out"
    assert_refused(cli("convert", "semanticposs", "--src", src, "--out", out), "000000.tag", out=out)


def test_parisluco3d_unknown_class_name(built, tmp_path):
    root, _, _ = built
    src = _copy_tree(root / "parisluco3d", tmp_path / "luco")
    table = src / "parisluco3d.yaml"
    table.write_text(table.read_text() + "  46: \"Flying-saucer\"\n")
    out = tmp_path / "out"
    assert_refused(cli("convert", "parisluco3d", "--src", src, "--out", out), "Flying-saucer", out=out)


def test_kitti360_truncated_window(built, tmp_path):
    root, _, _ = built
    src = _copy_tree(root / "kitti360", tmp_path / "k360")
    ply = src / "data_3d_semantics" / "train" / DRIVE / "static" / "0000000003_0000000005.ply"
    ply.write_bytes(ply.read_bytes()[:-100])
    out = tmp_path / "out"
    result = cli("convert", "kitti360", "--src", src, "--out", out)
    assert_refused(result, "0000000003_0000000005.ply", out=out)
