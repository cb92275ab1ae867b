"""Acceptance: user recordings, MCAP (ROS 2 PointCloud2 via ``mcap_ros2``'s writer) and ASPRS LAS (laspy).

MCAP: a Velodyne-driver layout (x, y, z, intensity f32, ring u16 @16 counted from the BOTTOM beam, time
f32 @18, point_step 22) with ``/tf``, and an organized Ouster-style cloud (point_step 48, padded
``row_step``, NaN returns, a user label field); sequence = the topic, frame = the message's index on it.
LAS: point format 6 with ring/time extra bytes, geo-referenced coordinates (scaled int32 + offset), and a
local LAZ file; sequence = the file name without extension.
"""

from __future__ import annotations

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

TIME_MSG = "int32 sec\nuint32 nanosec\n"
HEADER_MSG = "builtin_interfaces/Time stamp\nstring frame_id\n"
SEPARATOR = "=" * 80 + "\n"
POINTCLOUD2_MSGDEF = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nsensor_msgs/PointField[] fields\n"
    "bool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n"
    + SEPARATOR + "MSG: std_msgs/Header\n" + HEADER_MSG
    + SEPARATOR + "MSG: builtin_interfaces/Time\n" + TIME_MSG
    + SEPARATOR + "MSG: sensor_msgs/PointField\nuint8 INT8 = 1\nuint8 UINT8 = 2\nuint8 INT16 = 3\n"
    "uint8 UINT16 = 4\nuint8 INT32 = 5\nuint8 UINT32 = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\n"
    "string name\nuint32 offset\nuint8 datatype\nuint32 count\n")
TF_MSGDEF = (
    "geometry_msgs/TransformStamped[] transforms\n"
    + SEPARATOR + "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
    "geometry_msgs/Transform transform\n"
    + SEPARATOR + "MSG: std_msgs/Header\n" + HEADER_MSG
    + SEPARATOR + "MSG: builtin_interfaces/Time\n" + TIME_MSG
    + SEPARATOR + "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\n"
    "geometry_msgs/Quaternion rotation\n"
    + SEPARATOR + "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
    + SEPARATOR + "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n")
FLOAT32, UINT8, UINT16, UINT32 = 7, 2, 4, 6
VLP16_BOTTOM_UP = np.linspace(-15.0, 15.0, 16)  # Velodyne drivers number rings from the bottom beam


def spin(rng, elevations_deg, columns):
    ring = np.repeat(np.arange(len(elevations_deg)), columns)
    az = np.tile(np.linspace(0, 2 * np.pi, columns, endpoint=False), len(elevations_deg))
    el = np.radians(np.asarray(elevations_deg))[ring]
    r = rng.uniform(2.0, 50.0, ring.size)
    xyz = np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)])
    return xyz.astype(np.float32), ring


def stamp(ns: int) -> dict:
    return {"sec": ns // 10**9, "nanosec": ns % 10**9}


def write_velodyne(path: Path, rng) -> dict:
    from mcap_ros2.writer import Writer

    expected = {}
    tf_q = (np.cos(0.2), 0.0, 0.0, np.sin(0.2))  # w, x, y, z
    tf_t = (12.0, -3.5, 1.9)
    with open(path, "wb") as handle:
        writer = Writer(handle)
        cloud = writer.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2_MSGDEF)
        tf = writer.register_msgdef("tf2_msgs/msg/TFMessage", TF_MSGDEF)
        t0 = 1_700_000_000_000_000_000
        writer.write_message("/tf", tf, {"transforms": [{
            "header": {"stamp": stamp(t0 - 1000), "frame_id": "map"}, "child_frame_id": "velodyne",
            "transform": {"translation": dict(zip("xyz", tf_t, strict=True)),
                          "rotation": {"x": tf_q[1], "y": tf_q[2], "z": tf_q[3], "w": tf_q[0]}}}]},
            log_time=t0 - 1000, publish_time=t0 - 1000)
        for frame in range(2):
            xyz, ring = spin(rng, VLP16_BOTTOM_UP, 60)
            n = len(xyz)
            packed = np.zeros(n, dtype=np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                                                 "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                                                 "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22}))
            packed["x"], packed["y"], packed["z"] = xyz.T
            packed["intensity"] = np.round(rng.uniform(0, 255, n))
            packed["ring"] = ring
            packed["time"] = np.linspace(0, 0.099, n)
            ns = t0 + frame * 100_000_000
            fields = [{"name": name, "offset": off, "datatype": kind, "count": 1} for name, off, kind in
                      (("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 12, FLOAT32),
                       ("ring", 16, UINT16), ("time", 18, FLOAT32))]
            writer.write_message("/velodyne_points", cloud, {
                "header": {"stamp": stamp(ns), "frame_id": "velodyne"}, "height": 1, "width": n,
                "fields": fields, "is_bigendian": False, "point_step": 22, "row_step": 22 * n,
                "data": packed.tobytes(), "is_dense": True}, log_time=ns, publish_time=ns)
            pose = np.eye(4)
            pose[:3, :3] = quaternion_wxyz_matrix(*tf_q)
            pose[:3, 3] = tf_t
            expected[("/velodyne_points", frame)] = {
                "xyz": xyz, "ring": (15 - ring).astype(np.int16), "intensity": packed["intensity"] / 255,
                "time": packed["time"], "timestamp_us": ns // 1000, "pose": pose}
        writer.finish()
    return expected


OUSTER_ROWS, OUSTER_COLUMNS = 8, 32
USER_MAP = """dataset = "fleet"
version = "1"
[[class]]
id = 0
name = "unlabeled"
cola9 = "ignore"
[[class]]
id = 1
name = "road"
cola9 = "driveable_ground"
[[class]]
id = 2
name = "car"
cola9 = "vehicle_4w"
[[class]]
id = 3
name = "person"
cola9 = "pedestrian"
[[class]]
id = 4
name = "tree"
cola9 = "nature"
"""
USER_COARSE = np.array([IGNORE, DRIVEABLE, VEHICLE, LIVING, NATURE], dtype=np.uint8)


def write_ouster(path: Path, rng) -> dict:
    """One organized 8 x 32 cloud, Ouster layout (point_step 48), rows padded to row_step, NaN returns."""
    from mcap_ros2.writer import Writer

    xyz, ring = spin(rng, np.linspace(16.0, -16.0, OUSTER_ROWS), OUSTER_COLUMNS)  # ring 0 = top beam
    dtype = np.dtype({"names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "label"],
                      "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "u1"],
                      "offsets": [0, 4, 8, 16, 20, 24, 26, 28], "itemsize": 48})
    packed = np.zeros(len(xyz), dtype=dtype)
    packed["x"], packed["y"], packed["z"] = xyz.T
    missing = rng.random(len(xyz)) < 0.1
    for axis in "xyz":
        packed[axis][missing] = np.nan
    packed["intensity"] = rng.uniform(0, 1, len(xyz))
    packed["t"] = np.tile(np.arange(OUSTER_COLUMNS) * 1_562_500, OUSTER_ROWS)  # ns since the stamp
    packed["ring"] = ring
    packed["label"] = rng.integers(0, 5, len(xyz))
    row_step = OUSTER_COLUMNS * 48 + 16
    rows = np.zeros((OUSTER_ROWS, row_step), np.uint8)
    rows[:, :OUSTER_COLUMNS * 48] = packed.view(np.uint8).reshape(OUSTER_ROWS, -1)
    fields = [{"name": name, "offset": dtype.fields[name][1], "datatype": kind, "count": 1}
              for name, kind in (("x", FLOAT32), ("y", FLOAT32), ("z", FLOAT32), ("intensity", FLOAT32),
                                 ("t", UINT32), ("reflectivity", UINT16), ("ring", UINT16), ("label", UINT8))]
    ns = 1_700_000_100_000_000_000
    with open(path, "wb") as handle:
        writer = Writer(handle)
        cloud = writer.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2_MSGDEF)
        writer.write_message("/ouster/points", cloud, {
            "header": {"stamp": stamp(ns), "frame_id": "os_sensor"}, "height": OUSTER_ROWS,
            "width": OUSTER_COLUMNS, "fields": fields, "is_bigendian": False, "point_step": 48,
            "row_step": row_step, "data": rows.tobytes(), "is_dense": False}, log_time=ns, publish_time=ns)
        writer.finish()
    keep = ~missing
    return {("/ouster/points", 0): {
        "xyz": xyz[keep], "ring": ring[keep].astype(np.int16), "intensity": packed["intensity"][keep],
        "time": packed["t"][keep] * 1e-9, "timestamp_us": ns // 1000, "label": packed["label"][keep]}}


def check(build: Build, expected: dict) -> None:
    rows = build.scan_rows("mcap")
    assert set(rows) == set(expected)
    for key, want in expected.items():
        row = rows[key]
        got = build.scan_points(row)
        np.testing.assert_array_equal(np.column_stack([got["x"], got["y"], got["z"]]), want["xyz"])
        np.testing.assert_array_equal(got["ring"], want["ring"], err_msg=f"{key}: ring 0 must be the top beam")
        np.testing.assert_allclose(got["intensity"], want["intensity"], atol=1e-6)
        np.testing.assert_allclose(got["time"], want["time"], atol=1e-6)
        assert row["timestamp_us"] == want["timestamp_us"]
        assert row["ring_method"] == "exact"
        if "pose" in want:
            np.testing.assert_allclose(pose_of(row), want["pose"], atol=1e-12)
        if "label" in want:
            np.testing.assert_array_equal(got["label"], want["label"])
            np.testing.assert_array_equal(got["coarse"], USER_COARSE[want["label"]])
        else:
            assert (got["coarse"] == IGNORE).all()  # fleet recordings carry no labels


@pytest.fixture(scope="module")
def mcap_built(tmp_path_factory):
    pytest.importorskip("mcap_ros2")
    root = tmp_path_factory.mktemp("acceptance_mcap")
    rng = np.random.default_rng(2)
    velodyne = write_velodyne(root / "velodyne.mcap", rng)
    ouster = write_ouster(root / "ouster.mcap", rng)
    (root / "fleet.toml").write_text(USER_MAP)
    convert("mcap", root / "velodyne.mcap", root / "velodyne_build", "--intensity-scale", "255")
    convert("mcap", root / "ouster.mcap", root / "ouster_build", "--label-field", "label",
            "--labels", root / "fleet.toml")
    return root, velodyne, ouster


def test_mcap_velodyne_layout(mcap_built):
    root, velodyne, _ = mcap_built
    build = Build(root / "velodyne_build")
    build.check_layout()
    check(build, velodyne)
    assert_inspect_and_validate(build.out, {"mcap"})


def test_mcap_organized_padded_cloud_with_user_labels(mcap_built):
    root, _, ouster = mcap_built
    build = Build(root / "ouster_build")
    build.check_layout()
    check(build, ouster)
    assert_inspect_and_validate(build.out, {"mcap"})


def test_mcap_truncated_file(mcap_built, tmp_path):
    root = mcap_built[0]
    bad = tmp_path / "cut.mcap"
    data = (root / "velodyne.mcap").read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    out = tmp_path / "out"
    assert_refused(cli("convert", "mcap", "--src", bad, "--out", out), "cut.mcap", out=out)


# ----------------------------------------------------------------------------------------------------- LAS

# labels.md "User data": the optional default map of ASPRS classes.
ASPRS_COARSE = {11: DRIVEABLE, 2: OTHER_GROUND, 10: OTHER_GROUND, 3: NATURE, 4: NATURE, 5: NATURE,
                6: STRUCTURE, 17: STRUCTURE, 19: STRUCTURE, 15: OBJECT}


def write_las(path: Path, rng, origin: tuple[float, float, float], n: int) -> dict:
    import laspy

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_extra_dims([laspy.ExtraBytesParams(name="ring", type=np.uint16),
                           laspy.ExtraBytesParams(name="time", type=np.float32)])
    header.offsets = np.array(origin)
    header.scales = np.array([0.001, 0.001, 0.001])
    las = laspy.LasData(header)
    local = rng.uniform(-40, 40, (n, 3))
    las.x, las.y, las.z = (local + origin).T
    las.intensity = rng.integers(0, 65536, n).astype(np.uint16)
    classes = np.array([0, 1, 2, 3, 4, 5, 6, 7, 9, 10, 11, 13, 15, 17, 18, 19, 64, 200])
    las.classification = classes[rng.integers(0, classes.size, n)].astype(np.uint8)
    las.ring = rng.integers(0, 32, n).astype(np.uint16)
    las.time = rng.uniform(0, 0.1, n).astype(np.float32)
    las.write(str(path))
    back = laspy.read(str(path))  # what the file holds: the scaled integers
    return {"xyz": np.column_stack([back.x, back.y, back.z]), "intensity": las.intensity / 65535,
            "label": np.asarray(las.classification).astype(np.int32), "ring": np.asarray(las.ring),
            "time": np.asarray(las.time)}


def test_las(tmp_path):
    pytest.importorskip("laspy")
    rng = np.random.default_rng(3)
    src = tmp_path / "las"
    src.mkdir()
    expected = {("survey_utm31", 0): write_las(src / "survey_utm31.las", rng, (448262.0, 5411932.0, 35.0), 3000),
                ("local", 0): write_las(src / "local.laz", rng, (0.0, 0.0, 0.0), 500)}
    out = tmp_path / "build"
    convert("las", src, out)
    build = Build(out)
    build.check_layout()
    rows = build.scan_rows("las")
    assert set(rows) == set(expected)
    for key, want in expected.items():
        row = rows[key]
        got = build.scan_points(row)
        xyz = np.column_stack([got["x"], got["y"], got["z"]]).astype(np.float64)
        pose = pose_of(row)
        world = xyz if pose is None else xyz @ pose[:3, :3].T + pose[:3, 3]
        np.testing.assert_allclose(world, want["xyz"], atol=1e-3, rtol=0,
                                   err_msg=f"{key}: x, y, z with the pose must give the file's coordinates")
        assert np.abs(xyz).max() < 1000  # float32 keeps millimetres only near the origin
        np.testing.assert_allclose(got["intensity"], want["intensity"], atol=1e-6)
        np.testing.assert_array_equal(got["label"], want["label"])
        coarse = np.array([ASPRS_COARSE.get(int(c), IGNORE) for c in range(256)], dtype=np.uint8)
        np.testing.assert_array_equal(got["coarse"], coarse[want["label"]])
        np.testing.assert_array_equal(got["ring"], want["ring"])
        np.testing.assert_allclose(got["time"], want["time"])
        assert row["ring_method"] == "exact"
    assert_inspect_and_validate(out, {"las"})

    bad = src / "survey_utm31.las"
    bad.write_bytes(bad.read_bytes()[:-1000])
    out = tmp_path / "bad_build"
    assert_refused(cli("convert", "las", "--src", src, "--out", out), "survey_utm31.las", out=out)
