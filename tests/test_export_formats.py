"""Exports that other tools accept: LAS read by laspy, MCAP by the mcap readers (ROS 2 decoding), PLY by
plyfile, from a multi-source demo build (SemanticKITTI, nuScenes, Waymo with its two returns)."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cola_etl.pipeline.cli import app
from cola_etl.pipeline.export import COARSE_RGB, export_las, export_mcap, export_ply, scan_index
from cola_etl.pipeline.native.las import DESCRIPTIONS, adjusted_gps_time
from cola_etl.schema.errors import ConfigError
from tests.demo_build import build_demo

laspy = pytest.importorskip("laspy")

WKT = ('PROJCS["WGS 84 / UTM zone 32N",GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563]],'
       'PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],PROJECTION["Transverse_Mercator"],'
       'PARAMETER["central_meridian",9],UNIT["metre",1]]')


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    return build_demo(tmp_path_factory.mktemp("exports"))


def stored(build, dataset: str, k: int = 0) -> tuple[dict, dict]:
    row = scan_index(build, [dataset])[k]
    table = pq.ParquetFile(build / row["file"]).read_row_group(row["row_group"])
    return row, {c: table[c].to_numpy(zero_copy_only=False) for c in table.column_names}


def test_las_return_numbers_gps_time_descriptions_wkt_and_crs(build, tmp_path):
    files = export_las(build, tmp_path / "las", ["waymo", "nuscenes"], frames=[0], crs=WKT)
    assert len(files) == 2
    for dataset in ("waymo", "nuscenes"):
        row, points = stored(build, dataset)
        path = next(f for f in files if f.parent.name == dataset)
        las = laspy.read(path)
        assert las.header.global_encoding.wkt  # required for point format 6+
        assert las.header.point_format.id == 7 and len(las.points) == row_count(points)
        returns = np.asarray(las.return_number)
        assert returns.min() >= 1 and (np.asarray(las.number_of_returns) >= returns).all()
        if dataset == "waymo":  # return_index (1 first, 2 second) -> the return number
            np.testing.assert_array_equal(returns, points["return_index"])
            assert set(np.unique(las.number_of_returns)) == {int(points["return_index"].max())}
        else:
            assert (returns == 1).all() and (np.asarray(las.number_of_returns) == 1).all()
        expected = adjusted_gps_time(row["timestamp_us"] / 1e6) + np.nan_to_num(points["time"].astype(np.float64))
        np.testing.assert_allclose(las.gps_time, expected, atol=1e-6)
        assert las.header.global_encoding.gps_time_type == laspy.header.GpsTimeType.STANDARD
        extra = {d.name: d.description for d in las.point_format.extra_dimensions}
        assert {"label", "coarse", "ring"} <= set(extra)
        assert all(extra[name] == DESCRIPTIONS[name] for name in extra)
        np.testing.assert_array_equal(las["label"], points["label"])
        wkt = [v for v in las.header.vlrs if type(v).__name__ == "WktCoordinateSystemVlr"]
        assert len(wkt) == 1 and wkt[0].string == WKT
    # gps_time is GPS: nuScenes 2018-08-02 (Unix 1533201470) is GPS week 2012
    assert (adjusted_gps_time(1533201470.0) + 1e9) // 604800 == 2012


def test_las_second_returns(tmp_path):
    from cola_etl.pipeline.native import NativeScan
    from cola_etl.pipeline.native.las import write_file

    n = 6
    scan = NativeScan("s", 0, np.zeros((n, 3), np.float32), np.zeros(n, np.float32), np.zeros(n, np.int32),
                      time=np.linspace(0, 0.1, n).astype(np.float32), timestamp_us=None,
                      extras={"return_index": np.array([1, 2, 1, 1, 2, 1], np.uint8)})
    write_file(tmp_path / "r.las", [scan], [{"sequence": "s", "frame": 0}])
    las = laspy.read(tmp_path / "r.las")
    assert np.asarray(las.return_number).tolist() == [1, 2, 1, 1, 2, 1]
    assert set(np.asarray(las.number_of_returns).tolist()) == {2}
    np.testing.assert_allclose(las.gps_time, scan.time, atol=1e-7)  # no timestamp: seconds since the start
    assert "return_index" not in {d.name for d in las.point_format.extra_dimensions}


def row_count(points: dict) -> int:
    return int(points["x"].shape[0])


def test_las_without_a_timestamp_and_a_bad_crs(build, tmp_path):
    with pytest.raises(ConfigError, match="not OGC WKT"):
        export_las(build, tmp_path / "x", ["nuscenes"], crs="utm 32")


def test_selection_and_overwrite(build, tmp_path):
    one = export_las(build, tmp_path / "sel", ["semantickitti"], frames=[1])
    assert [p.name for p in one] == ["00_000001.las"]
    assert len(export_las(build, tmp_path / "lim", limit=3)) == 3
    assert len(export_ply(build, tmp_path / "split", splits=["train"], datasets=["nuscenes"])) == 2
    with pytest.raises(ConfigError, match="no scan of semantickitti matches frame"):
        export_las(build, tmp_path / "none", ["semantickitti"], frames=[99])
    with pytest.raises(ConfigError, match="00_000001.las already exist"):
        export_las(build, tmp_path / "sel", ["semantickitti"], frames=[1])
    before = one[0].stat().st_mtime_ns
    export_las(build, tmp_path / "sel", ["semantickitti"], frames=[1], overwrite=True)
    assert one[0].stat().st_mtime_ns >= before
    with pytest.raises(ConfigError, match="already exist"):
        export_mcap(build, one[0], ["nuscenes"])  # an existing file, even of another kind
    result = CliRunner().invoke(app, ["export", "ply", str(build), "--out", str(tmp_path / "cli"),
                                      "--dataset", "waymo", "--frame", "0,1", "--limit", "1"])
    assert result.exit_code == 0, result.output
    assert len(list((tmp_path / "cli").rglob("*.ply"))) == 1
    again = CliRunner().invoke(app, ["export", "ply", str(build), "--out", str(tmp_path / "cli"), "--dataset",
                                     "waymo", "--frame", "0", "--limit", "1"])
    assert again.exit_code == 1 and "--overwrite" in str(again.exception)


def test_mcap_rebase_time_puts_every_dataset_on_one_timeline(build, tmp_path):
    pytest.importorskip("mcap")
    pytest.importorskip("mcap_ros2")
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    def read(path):
        clouds = {}
        with open(path, "rb") as handle:
            for _, channel, message, decoded in make_reader(handle, decoder_factories=[DecoderFactory()]) \
                    .iter_decoded_messages():
                if channel.topic.startswith("/cola/"):
                    stamp = decoded.header.stamp.sec * 10**9 + decoded.header.stamp.nanosec
                    clouds.setdefault(channel.topic, []).append((message.log_time, stamp, channel.metadata))
        return clouds

    plain = read(export_mcap(build, tmp_path / "plain.mcap"))
    rebased = read(export_mcap(build, tmp_path / "rebased.mcap", rebase_time=True))
    span = lambda c: max(t for v in c.values() for t, _, _ in v) - min(t for v in c.values() for t, _, _ in v)  # noqa: E731
    assert span(plain) > 40 * 365 * 86400 * 10**9  # SemanticKITTI at 1970, nuScenes 2018, Waymo 2019
    assert span(rebased) < 60 * 10**9  # one short timeline
    starts = {topic: min(t for t, _, _ in v) for topic, v in rebased.items()}
    assert len(set(starts.values())) == 1  # every dataset starts together
    for topic, messages in rebased.items():
        for (log_a, stamp_a, meta), (_, stamp_p, _) in zip(messages, plain[topic], strict=True):
            assert stamp_a == stamp_p  # the header keeps the original time
            assert stamp_a - log_a == int(meta["log_time_shift_ns"]) or stamp_a == 0
    nuscenes = rebased["/cola/nuscenes"][0]
    assert nuscenes[1] == scan_index(build, ["nuscenes"])[0]["timestamp_us"] * 1000


def drop_timestamps(monkeypatch, keep) -> None:
    """The export sees the scan index with ``timestamp_us`` null where ``keep(row)`` is false (no demo
    source lacks timestamps; LAS files and MCAP recordings without a time do)."""
    from cola_etl.pipeline import export

    real = export.scan_index
    monkeypatch.setattr(export, "scan_index", lambda shards, datasets=None: [
        r if keep(r) else {**r, "timestamp_us": None} for r in real(shards, datasets)])


def test_a_scan_without_a_timestamp_goes_on_a_frame_clock_never_at_zero(build, tmp_path, monkeypatch):
    from cola_etl.converters.las import cola_vlr
    from cola_etl.pipeline.native.las import NO_TIMESTAMP_CLOCK

    nuscenes = scan_index(build, ["nuscenes"])
    last = (nuscenes[-1]["sequence"], nuscenes[-1]["frame"])
    drop_timestamps(monkeypatch, lambda r: r["dataset"] != "semantickitti" and (r["sequence"], r["frame"]) != last)
    # LAS, one scan a file: GPS week time, the scan on the 10 Hz frame clock, the VLR says so
    (path,) = export_las(build, tmp_path / "las", ["semantickitti"], frames=[1])
    las = laspy.read(path)
    _, points = stored(build, "semantickitti", 1)
    assert las.header.global_encoding.gps_time_type == laspy.header.GpsTimeType.WEEK_TIME
    np.testing.assert_allclose(las.gps_time, 0.1 + np.nan_to_num(points["time"].astype(np.float64)), atol=1e-6)
    assert cola_vlr(las.header)["scans"][0]["gps_time"] == NO_TIMESTAMP_CLOCK
    # LAS, a sequence whose last scan has no timestamp: one clock for the file (week time, whatever the
    # first scan has), the stamped scan at its seconds into the GPS week, the other on the frame clock
    (path,) = export_las(build, tmp_path / "seq", ["nuscenes"], per="sequence")
    las = laspy.read(path)
    assert las.header.global_encoding.gps_time_type == laspy.header.GpsTimeType.WEEK_TIME
    facts = cola_vlr(las.header)["scans"]
    assert facts[0]["gps_time"].startswith("GPS week time") and facts[-1]["gps_time"] == NO_TIMESTAMP_CLOCK
    frame = np.asarray(las["frame"])
    for k, row in enumerate(nuscenes):
        _, points = stored(build, "nuscenes", k)
        unstamped = k == len(nuscenes) - 1
        start = row["frame"] * 0.1 if unstamped else (adjusted_gps_time(row["timestamp_us"] / 1e6) + 1e9) % 604800
        np.testing.assert_allclose(las.gps_time[frame == k], start + np.nan_to_num(points["time"].astype(np.float64)),
                                   atol=1e-5)
    # MCAP: the unstamped topic's header stamps and log times are the frame clock from the export's first
    # timestamp (not 1970), the same in both, and its channel says so
    pytest.importorskip("mcap_ros2")
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    export_mcap(build, tmp_path / "r.mcap", ["semantickitti", "waymo"])
    origin = min(r["timestamp_us"] for r in scan_index(build, ["waymo"])) * 1000
    with open(tmp_path / "r.mcap", "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        kitti = [(m.log_time, d.header.stamp.sec * 10**9 + d.header.stamp.nanosec, c.metadata)
                 for _, c, m, d in reader.iter_decoded_messages(topics=["/cola/semantickitti"])]
    clock = [origin + r["frame"] * 100_000_000 for r in scan_index(build, ["semantickitti"])]
    assert [t for t, _, _ in kitti] == [s for _, s, _ in kitti] == clock
    assert "2 without a timestamp" in kitti[0][2]["unstamped_scans"]
    # PLY: the timestamp comment is null, never 0
    plyfile = pytest.importorskip("plyfile")
    (path,) = export_ply(build, tmp_path / "ply", ["semantickitti"], frames=[0])
    comments = {c.split(" ", 2)[1]: c.split(" ", 2)[2] for c in plyfile.PlyData.read(str(path)).comments
                if c.startswith("cola ")}
    assert comments["timestamp_us"] == "null"


def test_ply_writes_an_unknown_point_time_as_nan(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    from cola_etl.pipeline.native import ply

    n = 3
    columns = {"x": np.zeros(n), "y": np.zeros(n), "z": np.zeros(n), "intensity": None, "label": np.zeros(n),
               "coarse": np.zeros(n), "ring": np.zeros(n), "time": None, "instance": np.zeros(n), "laser": np.zeros(n)}
    vertex = plyfile.PlyData.read(str(ply.write_scan(tmp_path / "t.ply", columns, np.zeros((n, 3), np.uint8),
                                                     {"timestamp_us": None})))["vertex"]
    assert np.isnan(vertex["time"]).all() and (vertex["intensity"] == 0).all()


def test_ply_read_by_plyfile(build, tmp_path):
    plyfile = pytest.importorskip("plyfile", reason="plyfile not installed (pip install plyfile==1.1.5)")
    files = export_ply(build, tmp_path / "ply", ["waymo"], frames=[0])
    row, points = stored(build, "waymo")
    data = plyfile.PlyData.read(str(files[0]))
    vertex = data["vertex"]
    assert vertex.count == row_count(points)
    for name in ("x", "y", "z", "label", "coarse", "ring", "instance", "laser"):
        np.testing.assert_array_equal(vertex[name], points[name], err_msg=name)
    lut = np.array([COARSE_RGB.get(k, (0, 0, 0)) for k in range(256)])
    rgb = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1)
    np.testing.assert_array_equal(rgb, lut[points["coarse"]])
    facts = {c.split(" ", 2)[1]: json.loads(c.split(" ", 2)[2]) for c in data.comments if c.startswith("cola ")}
    assert facts["dataset"] == "waymo" and facts["frame"] == 0 and facts["sequence"] == row["sequence"]
