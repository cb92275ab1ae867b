"""Acceptance: Waymo Open Dataset v2 component files written from formats.md's column names alone.

``<split root>/<component>/<segment>.parquet`` for lidar, lidar_segmentation, lidar_calibration,
lidar_pose and vehicle_pose, keyed by ``key.segment_context_name`` / ``key.frame_timestamp_micros`` /
``key.laser_name``; range images as flat ``list`` values plus a ``[H, W, C]`` shape. The expected
points are computed here with formats.md's "Range image -> points" recipe (TOP rolling-shutter pose
included), in the devkit's order: return 1 of each laser by name, then return 2.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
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
    rigid,
)

SEGMENT = "10023947602400723454_1120_000_1140_000"
# labels.md, Waymo segmentation.proto Type.
COARSE = {1: VEHICLE, 2: VEHICLE, 3: VEHICLE, 4: VEHICLE, 12: VEHICLE, 13: VEHICLE, 5: LIVING, 6: LIVING,
          7: LIVING, 8: OBJECT, 9: OBJECT, 10: OBJECT, 11: OBJECT, 14: STRUCTURE, 15: NATURE, 16: NATURE,
          17: OTHER_GROUND, 20: OTHER_GROUND, 21: OTHER_GROUND, 22: OTHER_GROUND, 18: DRIVEABLE,
          19: DRIVEABLE, 0: IGNORE}
TOP, FRONT = 1, 2
SHAPES = {TOP: (6, 12), FRONT: (3, 8)}
EXTRINSICS = {TOP: rigid((0.0, 0.0, 0.0205), (1.43, 0.0, 2.184)),
              FRONT: rigid((0.0, 0.35, 0.01), (4.07, 0.0, 0.69))}
TOP_INCLINATIONS = np.radians(np.array([-17.6, -12.0, -7.5, -4.0, -1.0, 2.4]))  # ascending, as stored
FRONT_MIN_MAX = (np.radians(-90.0), np.radians(30.0))
STAMPS = [1557540000204000, 1557540000104000, 1557540000304000]  # rows NOT in time order


def rotation_rpy(roll, pitch, yaw):
    """Rz(yaw) Ry(pitch) Rx(roll), per element."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
                     np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
                     np.stack([-sp, cp * sr, cp * cr], -1)], -2)


def expected_points(image, name, frame_pose, pixel_pose):
    """formats.md "Range image -> points" for one return of one laser: (rows, xyz vehicle frame)."""
    h, w = image.shape[:2]
    if name == TOP:
        incl = TOP_INCLINATIONS
    else:
        lo, hi = FRONT_MIN_MAX
        incl = lo + (np.arange(h) + 0.5) / h * (hi - lo)
    incl = incl[::-1]  # stored ascending; row 0 is the top beam
    e = EXTRINSICS[name]
    az = ((w - np.arange(w) - 0.5) / w * 2 - 1) * np.pi - np.arctan2(e[1, 0], e[0, 0])
    rows, cols = np.nonzero(image[..., 0] > 0)  # row-major
    r = image[rows, cols, 0].astype(np.float64)
    p = np.column_stack([r * np.cos(az[cols]) * np.cos(incl[rows]), r * np.sin(az[cols]) * np.cos(incl[rows]),
                         r * np.sin(incl[rows])])
    p = p @ e[:3, :3].T + e[:3, 3]
    if name == TOP:
        pix = pixel_pose[rows, cols].astype(np.float64)
        world = np.einsum("nij,nj->ni", rotation_rpy(pix[:, 0], pix[:, 1], pix[:, 2]), p) + pix[:, 3:]
        inv = np.linalg.inv(frame_pose)
        p = world @ inv[:3, :3].T + inv[:3, 3]
    return rows, p


def list_column(arrays, kind):
    flat = np.concatenate([a.reshape(-1) for a in arrays])
    offsets = np.r_[0, np.cumsum([a.size for a in arrays])].astype(np.int32)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat, type=kind))


def shape_column(arrays):
    return pa.FixedSizeListArray.from_arrays(
        pa.array(np.concatenate([a.shape for a in arrays]).astype(np.int32)), 3)


def keys(n, laser=None, stamps=None):
    cols = {"key.segment_context_name": pa.array([SEGMENT] * n)}
    if stamps is not None:
        cols["key.frame_timestamp_micros"] = pa.array(stamps, type=pa.int64())
    if laser is not None:
        cols["key.laser_name"] = pa.array(laser, type=pa.int8())
    return cols


def simulate_frames(rng: np.random.Generator) -> list[dict]:
    """Three frames of range images, in the (unsorted) row order of STAMPS; the middle one unlabelled."""
    frames = []
    for ts in STAMPS:
        frame = sorted(STAMPS).index(ts)
        frame_pose = rigid((0.01, -0.02, 0.4 + 0.1 * frame), (830.0 + 5 * frame, -1215.0, 14.2))
        frame_pose = frame_pose.astype(np.float32).astype(np.float64)  # world_from_vehicle is float32 on disk
        h, w = SHAPES[TOP]
        # per-column vehicle pose (rolling shutter), roll/pitch/yaw/x/y/z near the frame pose
        column_pose = np.zeros((w, 6))
        column_pose[:, :3] = [0.01, -0.02, 0.4 + 0.1 * frame]
        column_pose[:, 2] += np.linspace(-0.01, 0.01, w)
        column_pose[:, 3:] = frame_pose[:3, 3]
        column_pose[:, 3] += np.linspace(-0.3, 0.3, w)
        images, labels = {}, {}
        for name in (TOP, FRONT):
            h, w = SHAPES[name]
            images[name], labels[name] = [], []
            for ret in (1, 2):
                image = np.zeros((h, w, 4), np.float32)
                image[..., 0] = np.where(rng.random((h, w)) < (0.8 if ret == 1 else 0.3),
                                         rng.uniform(2.0, 75.0, (h, w)), 0.0)
                image[..., 1] = rng.uniform(0.0, 30000.0, (h, w))
                image[..., 2] = rng.uniform(0.0, 1.5, (h, w))
                image[0, 0] = [-1.0, 0.0, 0.0, 0.0]  # no return (range -1): not a point
                images[name].append(image)
                labels[name].append(np.stack([rng.integers(0, 9, (h, w)), rng.integers(0, 23, (h, w))],
                                             -1).astype(np.int32))
        frames.append({"ts": ts, "frame": frame, "labelled": frame != 1, "frame_pose": frame_pose,
                       "pixel_pose": np.broadcast_to(column_pose, (*SHAPES[TOP], 6)).astype(np.float32).copy(),
                       "images": images, "labels": labels})
    return frames


def expected_of(frames: list[dict]) -> dict:
    expected = {}
    for f in frames:
        if not f["labelled"]:
            continue
        points = {k: [] for k in ("xyz", "ring", "laser", "label", "intensity", "instance")}
        for ret in (0, 1):  # the devkit's order: return 1 of every laser by name, then return 2
            for name in (TOP, FRONT):
                image = f["images"][name][ret]
                rows, xyz = expected_points(image, name, f["frame_pose"], f["pixel_pose"])
                kept = image[..., 0] > 0
                label = f["labels"][name][ret][kept]
                points["xyz"].append(xyz)
                points["ring"].append(rows)
                points["laser"].append(np.full(rows.size, name))
                points["intensity"].append(np.tanh(image[kept][:, 1]))
                points["label"].append(label[:, 1] if name == TOP else np.zeros(rows.size, int))
                points["instance"].append(label[:, 0] if name == TOP else np.zeros(rows.size, int))
        expected[(SEGMENT, f["frame"])] = {k: np.concatenate(v) for k, v in points.items()} | {
            "pose": f["frame_pose"], "timestamp_us": f["ts"]}
    return expected


def write_waymo(split_root: Path, frames: list[dict]) -> None:
    for comp in ("lidar", "lidar_segmentation", "lidar_calibration", "lidar_pose", "vehicle_pose"):
        (split_root / comp).mkdir(parents=True)
    lidar = [(f["ts"], name, f["images"][name]) for f in frames for name in (TOP, FRONT)]
    seg = [(f["ts"], TOP, f["labels"][TOP]) for f in frames if f["labelled"]]  # TOP only, labelled only
    lidar_pose = [(f["ts"], f["pixel_pose"]) for f in frames]
    vehicle = [(f["ts"], f["frame_pose"]) for f in frames]

    def ri(prefix, arrays, kind, k):
        return {f"{prefix}.range_image_return{k}.values": list_column([a[k - 1] for a in arrays], kind),
                f"{prefix}.range_image_return{k}.shape": shape_column([a[k - 1] for a in arrays])}

    images = [r for _, _, r in lidar]
    pq.write_table(pa.table({**keys(len(lidar), [n for _, n, _ in lidar], [t for t, _, _ in lidar]),
                             **ri("[LiDARComponent]", images, pa.float32(), 1),
                             **ri("[LiDARComponent]", images, pa.float32(), 2)}),
                   split_root / "lidar" / f"{SEGMENT}.parquet")
    labels = [r for _, _, r in seg]
    pq.write_table(pa.table({**keys(len(seg), [n for _, n, _ in seg], [t for t, _, _ in seg]),
                             **ri("[LiDARSegmentationLabelComponent]", labels, pa.int32(), 1),
                             **ri("[LiDARSegmentationLabelComponent]", labels, pa.int32(), 2)}),
                   split_root / "lidar_segmentation" / f"{SEGMENT}.parquet")
    poses = [[p] for _, p in lidar_pose]
    pq.write_table(pa.table({**keys(len(poses), [TOP] * len(poses), [t for t, _ in lidar_pose]),
                             **ri("[LiDARPoseComponent]", poses, pa.float32(), 1)}),
                   split_root / "lidar_pose" / f"{SEGMENT}.parquet")
    pq.write_table(pa.table({**keys(len(vehicle), None, [t for t, _ in vehicle]),
                             "[VehiclePoseComponent].world_from_vehicle.transform": pa.FixedSizeListArray.from_arrays(
                                 pa.array(np.concatenate([p.reshape(-1) for _, p in vehicle]), pa.float32()), 16)}),
                   split_root / "vehicle_pose" / f"{SEGMENT}.parquet")
    cal = "[LiDARCalibrationComponent]"
    pq.write_table(pa.table({
        **keys(2, [FRONT, TOP]),
        f"{cal}.extrinsic.transform": pa.array([EXTRINSICS[FRONT].reshape(-1), EXTRINSICS[TOP].reshape(-1)],
                                               type=pa.list_(pa.float64())),
        f"{cal}.beam_inclination.min": pa.array([FRONT_MIN_MAX[0], TOP_INCLINATIONS[0]]),
        f"{cal}.beam_inclination.max": pa.array([FRONT_MIN_MAX[1], TOP_INCLINATIONS[-1]]),
        f"{cal}.beam_inclination.values": pa.array([None, TOP_INCLINATIONS], type=pa.list_(pa.float64())),
    }), split_root / "lidar_calibration" / f"{SEGMENT}.parquet")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("acceptance_waymo")
    frames = simulate_frames(np.random.default_rng(1))
    write_waymo(root / "waymo" / "training", frames)
    convert("waymo", root / "waymo", root / "build")
    return root, Build(root / "build"), expected_of(frames), frames


def test_layout_inspect_validate(built):
    _, build, _, _ = built
    build.check_layout()
    assert_inspect_and_validate(build.out, {"waymo"})


def test_frames_in_the_vehicle_frame(built):
    _, build, expected, _ = built
    check_frames(build, expected)


def check_frames(build: Build, expected: dict) -> None:
    rows = build.scan_rows("waymo")
    assert set(rows) == set(expected)  # frames 0 and 2: the unlabelled middle frame keeps its number
    ids = np.array(sorted(COARSE))
    lut = np.array([COARSE[i] for i in ids], dtype=np.uint8)
    for key, want in expected.items():
        row = rows[key]
        got = build.scan_points(row)
        assert row["n_points"] == len(want["xyz"])
        np.testing.assert_allclose(np.column_stack([got["x"], got["y"], got["z"]]), want["xyz"], atol=1e-4,
                                   err_msg=f"{key}: points not as formats.md's recipe puts them")
        np.testing.assert_array_equal(got["ring"], want["ring"])
        np.testing.assert_array_equal(got["laser"], want["laser"])
        np.testing.assert_array_equal(got["label"], want["label"])
        np.testing.assert_array_equal(got["instance"], want["instance"])
        np.testing.assert_array_equal(got["coarse"], lut[np.searchsorted(ids, want["label"])])
        assert (got["coarse"][want["laser"] != TOP] == IGNORE).all()
        np.testing.assert_allclose(got["intensity"], want["intensity"], atol=1e-6)
        np.testing.assert_allclose(pose_of(row), want["pose"], atol=1e-9)
        assert row["timestamp_us"] == want["timestamp_us"]
        assert row["split"] == "train"
        assert row["ring_method"] == "exact"


def test_malformed_range_image_names_the_file(built, tmp_path):
    src = Path(shutil.copytree(built[0] / "waymo", tmp_path / "waymo"))
    path = src / "training" / "lidar" / f"{SEGMENT}.parquet"
    table = pq.read_table(path)
    shape = "[LiDARComponent].range_image_return1.shape"
    bad = np.array(table[shape].to_pylist())
    bad[2] = [7, 7, 4]  # row 2, TOP of frame 0: no longer the number of values the row holds
    table = table.set_column(table.schema.get_field_index(shape), shape,
                             pa.FixedSizeListArray.from_arrays(pa.array(bad.reshape(-1).astype(np.int32)), 3))
    pq.write_table(table, path)
    out = tmp_path / "out"
    assert_refused(cli("convert", "waymo", "--src", src, "--out", out), f"{SEGMENT}.parquet", out=out)
    skipped = cli("convert", "waymo", "--src", src, "--out", out, "--on-bad-scan", "skip")
    assert skipped.returncode == 0, skipped.stderr
    bad_frame = sorted(STAMPS).index(STAMPS[1])
    assert set(Build(out).scan_rows("waymo")) == set(built[2]) - {(SEGMENT, bad_frame)}


# ---------------------------------------------------------------------------- v1: TFRecord of Frame messages

def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _field(number: int, wire: int, payload: bytes) -> bytes:
    key = _varint(number << 3 | wire)
    return key + (_varint(len(payload)) + payload if wire == 2 else payload)


def _doubles(number: int, values) -> bytes:
    """A proto2 ``repeated double`` (not packed): one key + 8 bytes per value."""
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    records = np.zeros(values.size, dtype=[("key", "u1"), ("value", "<f8")])
    records["key"], records["value"] = number << 3 | 1, values
    return records.tobytes()


def _matrix(values: np.ndarray, integer: bool) -> bytes:
    """zlib(MatrixFloat / MatrixInt32): packed data = 1, shape = 2 (MatrixShape dims = 1, not packed)."""
    import zlib

    flat = values.reshape(-1)
    if integer:
        assert flat.min() >= 0 and flat.max() < 128  # one-byte varints, written in one go
        data = flat.astype(np.uint8).tobytes()
    else:
        data = flat.astype("<f4").tobytes()
    shape = b"".join(_field(1, 0, _varint(d)) for d in values.shape)
    return zlib.compress(_field(1, 2, data) + _field(2, 2, shape))


def _frame_message(f: dict) -> bytes:
    calibrations = b""
    for name in (FRONT, TOP):
        body = _field(1, 0, _varint(name))
        if name == TOP:
            body += _doubles(2, TOP_INCLINATIONS)
            body += _field(3, 1, np.float64(TOP_INCLINATIONS[0]).tobytes())
            body += _field(4, 1, np.float64(TOP_INCLINATIONS[-1]).tobytes())
        else:
            body += _field(3, 1, np.float64(FRONT_MIN_MAX[0]).tobytes())
            body += _field(4, 1, np.float64(FRONT_MIN_MAX[1]).tobytes())
        body += _field(5, 2, _doubles(1, EXTRINSICS[name]))
        calibrations += _field(3, 2, body)
    context = _field(1, 2, SEGMENT.encode()) + calibrations
    lasers = b""
    for name in (TOP, FRONT):
        body = _field(1, 0, _varint(name))
        for ret in (0, 1):
            image = _field(2, 2, _matrix(f["images"][name][ret], integer=False))
            if name == TOP and ret == 0:
                image += _field(4, 2, _matrix(f["pixel_pose"], integer=False))
            if name == TOP and f["labelled"]:
                image += _field(6, 2, _matrix(f["labels"][name][ret], integer=True))
            body += _field(2 + ret, 2, image)
        lasers += _field(5, 2, body)
    return (_field(1, 2, context) + _field(2, 0, _varint(f["ts"]))
            + _field(3, 2, _doubles(1, f["frame_pose"].astype(np.float32))) + lasers)


def _masked_crc(data: bytes) -> bytes:
    import google_crc32c

    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8 & 0xFFFFFFFF).to_bytes(4, "little")


def write_tfrecord(path: Path, frames: list[dict]) -> None:
    """formats.md's framing: u64 length, masked CRC-32C of it, the Frame, masked CRC-32C of the data."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as handle:
        for f in sorted(frames, key=lambda f: f["ts"]):  # Waymo writes a segment's frames in time order
            data = _frame_message(f)
            length = len(data).to_bytes(8, "little")
            handle.write(length + _masked_crc(length) + data + _masked_crc(data))


def test_v1_tfrecord_gives_the_same_scans(built, tmp_path):
    pytest.importorskip("google_crc32c")
    _, _, expected, frames = built
    path = tmp_path / "v1" / "training" / f"segment-{SEGMENT}_with_camera_labels.tfrecord"
    write_tfrecord(path, frames)
    out = tmp_path / "build"
    convert("waymo", tmp_path / "v1", out)
    build = Build(out)
    build.check_layout()
    check_frames(build, expected)

    # a flipped byte near the end of the first record's data (FRONT's last range image): data CRC mismatch
    data = bytearray(path.read_bytes())
    first_length = int.from_bytes(data[:8], "little")
    data[12 + first_length - 10] ^= 0xFF
    path.write_bytes(bytes(data))
    bad_out = tmp_path / "bad"
    assert_refused(cli("convert", "waymo", "--src", tmp_path / "v1", "--out", bad_out), path.name, out=bad_out)
    skipped = cli("convert", "waymo", "--src", tmp_path / "v1", "--out", bad_out, "--on-bad-scan", "skip")
    assert skipped.returncode == 0, skipped.stderr
    assert set(Build(bad_out).scan_rows("waymo")) == set(expected) - {(SEGMENT, 0)}


def test_v1_corrupt_context_name_is_a_bad_record(built, tmp_path):
    pytest.importorskip("google_crc32c")
    frames = built[3]
    path = tmp_path / "v1" / f"segment-{SEGMENT}_with_camera_labels.tfrecord"
    write_tfrecord(path, frames)
    data = bytearray(path.read_bytes())
    data[12 + 8] ^= 0xFF  # a digit of the first record's context name: invalid UTF-8, bad data CRC
    path.write_bytes(bytes(data))
    out = tmp_path / "out"
    assert_refused(cli("convert", "waymo", "--src", tmp_path / "v1", "--out", out), path.name, out=out)
