"""SemanticKITTI (and KITTI odometry): ``cola-etl convert semantickitti --src .../dataset``.

Points are in firing order, so the ring is estimated by the azimuth-wrap rule (ring_method
``azimuth_wrap``); a scan that is not in firing order gets ``none`` rather than a guess. Splits from
semantic-kitti-api config/semantic-kitti.yaml. Remission is already in [0, 1] and is clipped to it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from cola_etl.schema.scan import Scan

from .base import ConvertOptions, ScanRefs, scan_reader
from .kitti_layout import (
    KittiScanRef,
    discover_sequence,
    read_labels,
    read_points,
    sequences_folder,
    split_of,
)

NAME = "semantickitti"
SENSOR = "HDL-64E"
SPLITS = {
    "train": ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10"),
    "val": ("08",),
    "test": tuple(f"{s:02d}" for s in range(11, 22)),
}
INTENSITY_RULE = "clip(remission, 0, 1)"


def discover(root: Path, options: ConvertOptions) -> ScanRefs:
    """Per-sequence column groups (kitti_layout.KittiSequence), duplicate frames refused in each."""
    sequences = sequences_folder(root)
    groups = []
    for seq_dir in sorted(p for p in sequences.iterdir() if p.is_dir()):
        split = split_of(seq_dir.name, SPLITS)
        if options.splits and split not in options.splits:
            continue
        groups.append(discover_sequence(root, seq_dir, split, options.include_unlabelled))
    return ScanRefs([g for g in groups if g is not None])


def remission_as_stored(raw: np.ndarray) -> tuple[np.ndarray, str]:
    raw = np.ascontiguousarray(raw)  # a strided column view makes min/max several times slower
    inside = raw.size == 0 or (float(raw.min()) >= 0.0 and float(raw.max()) <= 1.0)
    return (raw if inside else np.clip(raw, 0.0, 1.0)), INTENSITY_RULE


def read_kitti_scan(ref: KittiScanRef, dataset: str, sensor: str,
                    intensity: Callable[[np.ndarray], tuple[np.ndarray, str]] = remission_as_stored) -> Scan:
    """The scan of a KITTI-layout reference, labels included when the reference has a label file.

    ``intensity`` turns the stored fourth column into [0, 1] and names the rule it applied.
    """
    root = Path(ref.root)
    points_path = root / ref.source_path
    points = read_points(points_path)
    label = instance = None
    if ref.label_path is not None:
        label, instance = read_labels(root / ref.label_path, points.shape[0], points_path)
    values, rule = intensity(points[:, 3])
    return Scan(
        dataset=dataset, sequence=ref.sequence, frame=ref.frame, xyz=points[:, :3],
        source_path=ref.source_path, sensor=sensor, split=ref.split,
        intensity=values, intensity_rule=rule,
        label=label, instance=instance, ring_method="azimuth_wrap",
        timestamp_us=ref.timestamp_us,
        pose=None if ref.pose is None else np.array(ref.pose).reshape(4, 4),
        label_file=ref.label_path and str(root / ref.label_path),
    )


@scan_reader
def read(ref: KittiScanRef) -> Scan:
    return read_kitti_scan(ref, NAME, SENSOR)
