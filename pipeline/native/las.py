"""Write scans as ASPRS LAS 1.4 / LAZ (laspy + lazrs), the inverse of converters.las.

Input ``NativeScan``s: ``xyz`` metres (scan frame), ``intensity`` 16-bit units (0-65535), ``label`` the
ASPRS ``classification`` (0-255), optional ``ring`` / ``time`` / ``instance`` / ``laser`` and any
``extras`` (e.g. ``label`` fine ids, ``coarse``): each becomes an extra dimension (ExtraBytes VLR) of its
own dtype. ``per="sequence"`` (default) writes ``SEQUENCE.las`` holding the sequence's scans in frame order
with a ``frame`` extra dimension when there are several; ``per="scan"`` writes ``SEQUENCE_FRAME.las``.
``rgb`` (N, 3 uint16) per scan via ``extras["rgb"]`` selects point format 7 (6 plus colour).
A ``cola-etl`` JSON VLR records each scan's keys, timestamp and pose. Files are written point by point
chunk (one scan at a time), so a sequence never sits in memory whole.
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from cola_etl.converters.las import COLA_VLR_RECORD_ID, COLA_VLR_USER_ID
from cola_etl.pipeline.native import NativeScan, Recorded, record
from cola_etl.schema.errors import MissingDependencyError

SCALE = 1e-4  # 0.1 mm: int32 then spans +-214 km around the offset
OPTIONAL = (("ring", np.int16), ("time", np.float32), ("instance", np.int32), ("laser", np.uint8))


def safe_name(text: str) -> str:
    """A file-name-safe spelling of a sequence name (MCAP topics hold slashes)."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_")
    return cleaned or "scan"


def _laspy():
    try:
        import laspy
    except ImportError as exc:
        raise MissingDependencyError("laspy", "las", "writing LAS/LAZ files") from exc
    return laspy


def _extra_dims(scan: NativeScan, with_frame: bool) -> list[tuple[str, np.dtype]]:
    dims = [(name, np.dtype(t)) for name, t in OPTIONAL if getattr(scan, name) is not None]
    dims += [(name, np.asarray(v).dtype) for name, v in scan.extras.items() if name != "rgb"]
    if with_frame:
        dims.append(("frame", np.dtype(np.int32)))
    return dims


def _header(first: NativeScan, dims, facts: list[dict], point_format: int):  # noqa: ANN001
    laspy = _laspy()
    header = laspy.LasHeader(point_format=point_format, version="1.4")
    header.add_extra_dims([laspy.ExtraBytesParams(name=name, type=dtype) for name, dtype in dims])
    header.scales = np.array([SCALE] * 3)
    mins = first.xyz.min(axis=0) if first.xyz.size else np.zeros(3)
    far = np.abs(mins).max() > 100_000.0
    header.offsets = np.floor(mins) if far else np.zeros(3)
    header.vlrs.append(laspy.VLR(user_id=COLA_VLR_USER_ID, record_id=COLA_VLR_RECORD_ID,
                                 description="cola-etl scan keys",
                                 record_data=json.dumps({"scans": facts}).encode()))
    return header


def _points(header, scan: NativeScan, index: int | None):  # noqa: ANN001
    laspy = _laspy()
    n = scan.xyz.shape[0]
    points = laspy.ScaleAwarePointRecord.zeros(n, header=header)
    points.x, points.y, points.z = (scan.xyz[:, i].astype(np.float64) for i in range(3))
    points.intensity = np.clip(np.rint(scan.intensity), 0, 65535).astype(np.uint16)
    points.classification = np.asarray(scan.label).astype(np.uint8)
    for name, _ in OPTIONAL:
        if getattr(scan, name) is not None:
            points[name] = getattr(scan, name)
    for name, values in scan.extras.items():
        if name == "rgb":
            rgb = np.asarray(values, dtype=np.uint16)
            points.red, points.green, points.blue = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        else:
            points[name] = values
    if index is not None:
        points["frame"] = np.full(n, index, dtype=np.int32)
    return points


def _facts(scan: NativeScan, dataset: str | None) -> dict:
    stamp = None if scan.timestamp_us is None else int(scan.timestamp_us)
    out = {"sequence": scan.sequence, "frame": int(scan.frame), "timestamp_us": stamp,
           "pose": np.asarray(scan.pose, dtype=np.float64).reshape(-1).tolist()}
    if dataset:
        out["dataset"] = dataset
    return out


def scan_facts(scan: NativeScan, dataset: str | None = None) -> dict:
    """What the ``cola-etl`` VLR records of one scan (its original keys, timestamp and pose)."""
    return _facts(scan, dataset)


def write_file(path: Path, scans: Iterable[NativeScan], facts: list[dict], compress: bool = False) -> None:
    """One LAS/LAZ file holding ``scans`` in order, streamed one scan at a time.

    ``facts`` (one dict per scan, see ``scan_facts``) is known before the points, because the VLR sits in
    the header; a ``frame`` dimension is added when there are several scans.
    """
    laspy = _laspy()
    iterator = iter(scans)
    first = next(iterator)
    with_frame = len(facts) > 1
    point_format = 7 if "rgb" in first.extras else 6
    header = _header(first, _extra_dims(first, with_frame), facts, point_format)
    path.parent.mkdir(parents=True, exist_ok=True)
    kwargs = {"laz_backend": laspy.LazBackend.Lazrs} if compress else {}
    with laspy.open(str(path), mode="w", header=header, do_compress=compress, **kwargs) as writer:
        writer.write_points(_points(header, first, 0 if with_frame else None))
        for index, scan in enumerate(iterator, start=1):
            writer.write_points(_points(header, scan, index if with_frame else None))


def write(root: Path, scans: Iterable[NativeScan], per: str = "sequence", compress: bool = False,
          dataset: str | None = None) -> Recorded:
    """Write ``scans`` under ``root``; see the module docstring. Returns what converters.las finds."""
    if per not in ("sequence", "scan"):
        raise ValueError(f"per must be 'sequence' or 'scan', not {per!r}")
    root = Path(root)
    suffix = ".laz" if compress else ".las"
    groups: dict[str, list[NativeScan]] = defaultdict(list)
    for scan in scans:
        key = safe_name(scan.sequence)
        key = key if per == "sequence" else f"{key}_{scan.frame:06d}"
        groups[key].append(scan)
    fine: dict[tuple[str, int], np.ndarray] = {}
    for stem, items in groups.items():
        items.sort(key=lambda s: s.frame)
        write_file(root / f"{stem}{suffix}", items, [_facts(s, dataset) for s in items], compress=compress)
        for index, scan in enumerate(items):
            fine[(stem, index)] = np.asarray(scan.label, dtype=np.int32)
    return record(fine)
