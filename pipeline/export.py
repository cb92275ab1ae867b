"""Export shards to LAS 1.4 / LAZ (CloudCompare, QGIS) and to an MCAP recording (Foxglove, ROS 2 tools).

Both read the shards by the contract alone (the scan index under ``scans/``, then each scan's row group
of its point file) and stream one scan at a time through the native writers.

- LAS: point format 7 (format 6 plus RGB, so the colour by COLA-7 class shows), one file per scan
  (``DIR/DATASET/SEQUENCE_FRAME.las``) or per sequence (scans in frame order, a ``frame`` extra dimension).
  Extra dimensions ``label`` (fine id, int32), ``coarse`` (uint8), ``ring``, ``time``, ``instance``,
  ``laser``; ``classification`` stays ASPRS-compliant (``ASPRS_OF_COARSE``); intensity * 65535. A
  ``cola-etl`` VLR keeps each scan's dataset, sequence, frame, timestamp and pose.
- MCAP: one topic per dataset (``/cola/DATASET``), each scan a sensor_msgs/PointCloud2 (x, y, z,
  intensity f32, ring i16, time f32, label i32, coarse u8, laser u8) in ``frame_id``
  ``DATASET/SEQUENCE``, with its pose on ``/tf`` (``world -> frame_id``). The stamp is the scan's
  ``timestamp_us``; the log time equals it unless that would go backwards on the topic (several
  sequences), then it steps 0.1 s.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from cola_etl.pipeline.native import NativeScan
from cola_etl.schema.errors import BadInputError, ConfigError

# COLA-7 id -> ASPRS class: road surface, ground, building, then the user-definable range (64-255) for
# what ASPRS has no class for; ignore -> 1 unclassified. The packaged las map reads 11/2/6/5 back.
ASPRS_OF_COARSE = {0: 11, 1: 2, 2: 6, 3: 64, 4: 5, 5: 65, 6: 66, 255: 1}
# COLA-7 colours (8-bit RGB; LAS stores 16-bit)
COARSE_RGB = {0: (128, 64, 128), 1: (244, 35, 232), 2: (70, 70, 70), 3: (0, 0, 142), 4: (107, 142, 35),
              5: (220, 20, 60), 6: (250, 170, 30), 255: (0, 0, 0)}
POINT_COLUMNS = ["x", "y", "z", "intensity", "ring", "time", "laser", "label", "instance", "coarse"]
SCAN_COLUMNS = ["dataset", "sequence", "frame", "split", "timestamp_us", "pose", "file", "row_group", "sensor"]
SYNTHETIC_STEP_NS = 100_000_000

_ASPRS_LUT = np.full(256, 1, dtype=np.uint8)
_RGB_LUT = np.zeros((256, 3), dtype=np.uint16)
for _coarse, _cls in ASPRS_OF_COARSE.items():
    _ASPRS_LUT[_coarse] = _cls
    _RGB_LUT[_coarse] = np.array(COARSE_RGB[_coarse], dtype=np.uint16) * 257


def scan_index(shards: Path, datasets: list[str] | None = None) -> list[dict]:
    """The scan index rows (contract columns), sorted by dataset, sequence, frame."""
    root = Path(shards) / "scans"
    if not root.is_dir():
        raise BadInputError(shards, "not a cola-etl build: no scans/ folder")
    table = pads.dataset(root, format="parquet", partitioning="hive").to_table(columns=SCAN_COLUMNS)
    if datasets:
        table = table.filter(pc.is_in(table["dataset"], value_set=pa.array(datasets)))
        missing = sorted(set(datasets) - set(table["dataset"].to_pylist()))
        if missing:
            raise BadInputError(shards, f"no scans of dataset(s) {', '.join(missing)} in this build")
    rows = table.to_pylist()
    rows.sort(key=lambda r: (r["dataset"], r["sequence"], r["frame"]))
    if not rows:
        raise BadInputError(shards, "the build holds no scans")
    return rows


def select_rows(rows: list[dict], sequences: list[str] | None = None, frames: list[int] | None = None,
                splits: list[str] | None = None, limit: int | None = None) -> list[dict]:
    """The index rows of the chosen sequences, frames and splits (None = all), the first ``limit`` of
    them; a selection that matches nothing is an error naming what was asked for."""
    chosen = [r for r in rows
              if (sequences is None or r["sequence"] in sequences)
              and (frames is None or int(r["frame"]) in frames)
              and (splits is None or r["split"] in splits)]
    if not chosen:
        asked = ", ".join(f"{k} {v}" for k, v in (("sequence", sequences), ("frame", frames), ("split", splits))
                          if v is not None)
        names = sorted({r["dataset"] for r in rows})
        sample = ", ".join(sorted({f"{r['sequence']}/{r['frame']}" for r in rows})[:8])
        raise ConfigError(f"no scan of {', '.join(names)} matches {asked}; it holds e.g. {sample}")
    if limit is not None:
        if limit < 1:
            raise ConfigError(f"--limit must be at least 1, not {limit}")
        chosen = chosen[:limit]
    return chosen


def iter_scans(shards: Path, rows: list[dict]) -> Iterator[tuple[dict, NativeScan]]:
    """(index row, scan) one at a time; each scan is one row-group read."""
    files: dict[str, pq.ParquetFile] = {}
    for row in rows:
        name = row["file"]
        if name not in files:
            files.clear()  # rows are grouped by dataset and sequence: keep one file open at a time
            files[name] = pq.ParquetFile(Path(shards) / name)
        table = files[name].read_row_group(row["row_group"], columns=POINT_COLUMNS)
        col = {c: table[c].to_numpy(zero_copy_only=False) for c in POINT_COLUMNS}
        intensity = np.nan_to_num(col["intensity"].astype(np.float32), nan=0.0)
        time = None if table["time"].null_count == table.num_rows else col["time"].astype(np.float32)
        pose = np.eye(4) if row["pose"] is None else np.asarray(row["pose"], dtype=np.float64).reshape(4, 4)
        yield row, NativeScan(
            sequence=row["sequence"], frame=int(row["frame"]),
            xyz=np.stack([col["x"], col["y"], col["z"]], axis=1).astype(np.float32),
            intensity=intensity, label=col["label"].astype(np.int32),
            instance=col["instance"].astype(np.int32),
            ring=col["ring"].astype(np.int16), time=time, laser=col["laser"].astype(np.uint8), pose=pose,
            timestamp_us=int(row["timestamp_us"] or 0),
            extras={"coarse": col["coarse"].astype(np.uint8)},
        )


def _for_las(scan: NativeScan) -> NativeScan:
    coarse = scan.extras["coarse"]
    return NativeScan(
        sequence=scan.sequence, frame=scan.frame, xyz=scan.xyz,
        intensity=np.rint(np.clip(scan.intensity, 0, 1) * 65535.0).astype(np.float32),
        label=_ASPRS_LUT[coarse], instance=scan.instance, ring=scan.ring, time=scan.time, laser=scan.laser,
        pose=scan.pose, timestamp_us=scan.timestamp_us,
        extras={"label": scan.label, "coarse": coarse, "rgb": _RGB_LUT[coarse]},
    )


def export_las(shards: Path, out: Path, datasets: list[str] | None = None, per: str = "scan",
               compress: bool = False) -> list[Path]:
    """Write LAS (or LAZ) files under ``out/DATASET/``; returns the files written."""
    from cola_etl.pipeline.native import las as native_las

    if per not in ("scan", "sequence"):
        raise ValueError(f"per must be 'scan' or 'sequence', not {per!r}")
    rows = scan_index(shards, datasets)
    suffix = ".laz" if compress else ".las"
    groups: dict[tuple[str, str], list[dict]] = {}
    for row in rows:
        key = (row["dataset"], row["sequence"] if per == "sequence" else f"{row['sequence']}\0{row['frame']}")
        groups.setdefault(key, []).append(row)
    written = []
    for (dataset, _), members in groups.items():
        first = members[0]
        stem = native_las.safe_name(first["sequence"])
        if per == "scan":
            stem = f"{stem}_{int(first['frame']):06d}"
        path = Path(out) / native_las.safe_name(dataset) / f"{stem}{suffix}"
        facts = [{"dataset": dataset, "sequence": r["sequence"], "frame": int(r["frame"]),
                  "timestamp_us": r["timestamp_us"], "pose": r["pose"], "sensor": r["sensor"]}
                 for r in members]
        native_las.write_file(path, (_for_las(s) for _, s in iter_scans(shards, members)), facts, compress)
        written.append(path)
    return written


def export_mcap(shards: Path, out: Path, datasets: list[str] | None = None, profile: str = "ros2") -> Path:
    """Write one MCAP recording with a PointCloud2 topic per dataset and the poses on /tf."""
    from cola_etl.pipeline.native import mcap as native_mcap

    rows = scan_index(shards, datasets)
    out = Path(out)
    last_log: dict[str, int] = {}
    with native_mcap.RecordingWriter(out, profile) as recording:
        for row, scan in iter_scans(shards, rows):
            topic = f"/cola/{native_mcap_safe(row['dataset'])}"
            previous = last_log.get(topic)
            stamp = scan.timestamp_us * 1000 if row["timestamp_us"] is not None else None
            if stamp is None or (previous is not None and stamp <= previous):
                log_time = (previous + SYNTHETIC_STEP_NS) if previous is not None else (stamp or 0)
            else:
                log_time = stamp
            last_log[topic] = log_time
            stamp = log_time if stamp is None else stamp
            frame_id = f"{row['dataset']}/{native_mcap_safe(row['sequence'])}"
            scan.timestamp_us = stamp // 1000
            if row["pose"] is not None:
                recording.tf(stamp, "world", frame_id, scan.pose, log_time)
            scan.extras = {"coarse": scan.extras["coarse"], "laser": scan.laser}
            message = native_mcap.encode_pointcloud2(
                scan, profile=profile, layout="packed", label_field="label", frame_id=frame_id,
                seq=int(row["frame"]))
            recording.cloud(topic, message, log_time, metadata={"ring_order": "top_first",
                                                                "cola_dataset": row["dataset"]})
    return out


def native_mcap_safe(text: str) -> str:
    """A ROS-name-safe spelling (letters, digits, underscores) of a dataset or sequence name."""
    import re

    return re.sub(r"[^A-Za-z0-9_]+", "_", text).strip("_") or "x"
