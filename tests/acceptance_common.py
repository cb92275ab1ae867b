"""The outsider's toolkit for the acceptance tests: run the installed CLI, read a build by contract.md alone.

Nothing here imports the project's own modules (no ``cola_etl.*``): the trees are written from the public
format descriptions in each test file, and the shards are read with pyarrow by the contract's layout
(hive partitions under ``points/`` and ``scans/``, the ``cola`` key-value metadata, the scan index's
``file`` / ``row_group`` columns). Expected coarse ids are written out from labels.md in each test.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads
import pyarrow.parquet as pq

CLI = shutil.which("cola-etl") or str(Path(sys.executable).with_name("cola-etl"))

# contract.md "Point columns" / "Scan columns", written out (not imported).
POINT_TYPES = {
    "dataset": pa.string(), "sequence": pa.string(), "frame": pa.int32(), "x": pa.float32(),
    "y": pa.float32(), "z": pa.float32(), "intensity": pa.float32(), "ring": pa.int16(),
    "time": pa.float32(), "laser": pa.uint8(), "label": pa.int32(), "instance": pa.int32(),
    "coarse": pa.uint8(),
}
SCAN_TYPES = {
    "dataset": pa.string(), "sequence": pa.string(), "frame": pa.int32(), "split": pa.string(),
    "sensor": pa.string(), "n_points": pa.int64(), "timestamp_us": pa.int64(),
    "pose": pa.list_(pa.float64(), 16), "ring_method": pa.string(), "file": pa.string(),
    "row_group": pa.int32(), "source_path": pa.string(),
}
COARSE_KEYS = [str(k) for k in range(7)] + ["255"]
# COLA-7 ids (contract.md) and the COLA-9 -> COLA-7 merge (labels.md).
DRIVEABLE, OTHER_GROUND, STRUCTURE, VEHICLE, NATURE, LIVING, OBJECT, IGNORE = 0, 1, 2, 3, 4, 5, 6, 255
COLA9_TO_7 = {"driveable_ground": DRIVEABLE, "other_ground": OTHER_GROUND, "structure": STRUCTURE,
              "vehicle_4w": VEHICLE, "vehicle_2w": VEHICLE, "nature": NATURE, "pedestrian": LIVING,
              "pole_sign": OBJECT, "object": OBJECT, "ignore": IGNORE}


def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run ``cola-etl ARGS`` as a user does (the installed console script, in a subprocess)."""
    return subprocess.run([CLI, *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "COLUMNS": "200"})


def convert(dataset: str, src: Path, out: Path, *options: str) -> subprocess.CompletedProcess:
    result = cli("convert", dataset, "--src", src, "--out", out, *options)
    assert result.returncode == 0, f"convert {dataset} failed:\n{result.stdout}\n{result.stderr}"
    return result


def assert_refused(result: subprocess.CompletedProcess, *named: str, out: Path | None = None) -> None:
    """A bad-input run: non-zero exit, a message naming ``named`` (the file), no traceback, no parquet."""
    assert result.returncode != 0, result.stdout
    message = result.stderr + result.stdout
    for part in named:
        assert part in message, f"{part!r} not in the message:\n{message}"
    assert "Traceback" not in message, message
    if out is not None:
        assert not list(Path(out).rglob("*.parquet")), sorted(Path(out).rglob("*.parquet"))


class Build:
    """A build folder read by contract.md alone."""

    def __init__(self, out: Path) -> None:
        self.out = Path(out)
        self.points = pads.dataset(self.out / "points", format="parquet", partitioning="hive")
        self.scans = pads.dataset(self.out / "scans", format="parquet", partitioning="hive").to_table()

    def check_layout(self) -> None:
        """Column types, the ``cola`` metadata of every file, one row group per scan."""
        for column, kind in POINT_TYPES.items():
            assert self.points.schema.field(column).type == kind, (column, self.points.schema.field(column))
        for column, kind in SCAN_TYPES.items():
            assert self.scans.schema.field(column).type == kind, (column, self.scans.schema.field(column))
        for kind in ("points", "scans"):
            for path in (self.out / kind).rglob("*.parquet"):
                dataset = path.relative_to(self.out / kind).parts[0].removeprefix("dataset=")
                meta = json.loads(pq.read_schema(path).metadata[b"cola"])
                assert {"schema_version", "schema_fingerprint", "label_map_version", "dataset"} <= set(meta)
                assert meta["dataset"] == dataset, (path, meta["dataset"])
        for row in self.scans.to_pylist():
            meta = pq.ParquetFile(self.out / row["file"]).metadata
            assert meta.row_group(row["row_group"]).num_rows == row["n_points"], row

    def scan_rows(self, dataset: str) -> dict[tuple[str, int], dict]:
        table = self.scans.filter(pc.equal(self.scans["dataset"], dataset))
        rows = {(r["sequence"], int(r["frame"])): r for r in table.to_pylist()}
        assert len(rows) == table.num_rows, "a scan key occurs twice"
        return rows

    def scan_points(self, row: dict) -> dict[str, np.ndarray]:
        """The scan's point columns as numpy, read through its ``file`` / ``row_group``."""
        table = pq.ParquetFile(self.out / row["file"]).read_row_group(row["row_group"])
        assert table.num_rows == row["n_points"]
        assert set(table["sequence"].to_pylist()) == {row["sequence"]}
        assert set(table["frame"].to_pylist()) == {row["frame"]}
        return {name: table[name].to_numpy(zero_copy_only=False) for name in table.column_names
                if name not in ("sequence", "frame")}

    def dataset_points(self, dataset: str, sequence: str, frame: int, columns: list[str]) -> pa.Table:
        """The same scan's rows through ``pyarrow.dataset`` with hive partitioning (the contract's reader)."""
        where = (pc.field("dataset") == dataset) & (pc.field("sequence") == sequence) & \
                (pc.field("frame") == frame)
        return self.points.to_table(columns=columns, filter=where)


def pose_of(row: dict) -> np.ndarray | None:
    return None if row["pose"] is None else np.array(row["pose"], dtype=np.float64).reshape(4, 4)


def assert_inspect_and_validate(out: Path, expected_datasets: set[str]) -> dict:
    """``validate`` exits 0; ``inspect --json`` has the contract's shape and agrees with the shards."""
    validated = cli("validate", out)
    assert validated.returncode == 0, validated.stderr
    inspected = cli("inspect", out, "--json")
    assert inspected.returncode == 0, inspected.stderr
    summary = json.loads(inspected.stdout)
    assert list(summary) == ["datasets"]
    assert set(summary["datasets"]) == expected_datasets
    build = Build(out)
    for name, entry in summary["datasets"].items():
        assert {"scans", "points", "coarse"} <= set(entry)
        assert isinstance(entry["scans"], int) and isinstance(entry["points"], int)
        assert list(entry["coarse"]) == COARSE_KEYS
        coarse = build.points.to_table(columns=["coarse"], filter=pc.field("dataset") == name)
        hist = np.bincount(coarse["coarse"].to_numpy(), minlength=256)
        assert entry["coarse"] == {k: int(hist[int(k)]) for k in COARSE_KEYS}
        assert entry["points"] == coarse.num_rows == sum(entry["coarse"].values())
        assert entry["scans"] == len(build.scan_rows(name))
    return summary


def quaternion_wxyz_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """Rotation matrix of a unit quaternion given scalar first (nuScenes, PandaSet)."""
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rigid(rotvec: tuple[float, float, float], translation: tuple[float, float, float]) -> np.ndarray:
    """A 4x4 rigid transform from a rotation vector (Rodrigues) and a translation."""
    from scipy.spatial.transform import Rotation

    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    m[:3, 3] = translation
    return m


def firing_order_sweep(rng: np.random.Generator, elevations_deg: np.ndarray, columns: int,
                       keep: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    """(xyz float32, ring top = 0) of a spinning lidar sweep in firing order: laser by laser from the top
    beam, each over a full counter-clockwise turn starting at the front (+x), as a raw KITTI sweep
    (fixture ``example001.bin``); a share of the returns missing, order kept."""
    beams = len(elevations_deg)
    ring = np.repeat(np.arange(beams), columns)
    azimuth = np.tile((np.arange(columns) + 0.5) / columns * 2 * np.pi, beams)
    elevation = np.radians(np.asarray(elevations_deg))[ring]
    distance = rng.uniform(5.0, 40.0, ring.size)
    xyz = np.column_stack([distance * np.cos(elevation) * np.cos(azimuth),
                           distance * np.cos(elevation) * np.sin(azimuth),
                           distance * np.sin(elevation)]).astype(np.float32)
    kept = rng.random(ring.size) < keep
    kept[np.searchsorted(ring, np.arange(beams))] = True  # every ring keeps its first return
    return xyz[kept], ring[kept].astype(np.int16)
