"""The in-memory scan that converters produce and the pipeline consumes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Scan:
    """One LiDAR scan as read from its native layout, before remap, ring estimation and writing.

    Converters fill what the file has: ``ring`` when the source stores it (then ``ring_method`` is
    ``exact``), otherwise ``ring`` is None and ``ring_method`` says how the pipeline should estimate
    it (``azimuth_wrap`` for firing-order scans, ``beam_table`` with ``beam_table`` naming the sensor
    profile, or ``none``). ``label`` is the fine id per point (``None`` for an unlabelled scan, written
    as -1). ``intensity`` is already normalised to [0, 1] by ``intensity_rule``.
    """

    dataset: str
    sequence: str
    frame: int
    xyz: np.ndarray  # (N, 3) float32
    source_path: str
    sensor: str
    split: str = "none"
    intensity: np.ndarray | None = None  # (N,) float32 in [0, 1]
    intensity_rule: str = "none"
    label: np.ndarray | None = None  # (N,) int32 fine ids
    instance: np.ndarray | None = None  # (N,) int32
    ring: np.ndarray | None = None  # (N,) int16, 0 = top beam
    ring_method: str = "none"
    beam_table: str | None = None  # sensor profile used by ring_method == "beam_table"
    time: np.ndarray | None = None  # (N,) float32 seconds relative to timestamp_us
    laser: np.ndarray | None = None  # (N,) uint8
    timestamp_us: int | None = None
    pose: np.ndarray | None = None  # (4, 4) float64, points' frame -> world
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # extra point columns
    facts: dict[str, object] = field(default_factory=dict)  # extra scan facts (JSON-able)
    label_file: str | None = None  # the file the labels came from, for error messages

    @property
    def n_points(self) -> int:
        return int(self.xyz.shape[0])
