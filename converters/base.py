"""What every converter module provides, and the options they all receive.

A converter only READS a dataset's native layout. It is a module with:

- ``NAME``: the dataset name (as in ``cola_etl.schema.contract.DATASET_NAMES``);
- ``SENSOR``: the lidar model, for the scan index;
- ``discover(root: Path, options: ConvertOptions) -> list[ref]``: cheap, sorted, picklable references,
  one per scan (any frozen dataclass with ``sequence``, ``frame``, ``split`` and ``source_path``);
  raises ``BadInputError`` for tree-level problems (missing folder, missing table);
- ``read(ref) -> Scan``: one scan; raises ``BadInputError`` naming the file for scan-level problems;
- optionally ``label_map(root: Path, options: ConvertOptions) -> LabelMap`` when the map is not simply the
  packaged one named ``NAME`` (ParisLuco3D binds its release's ids; MCAP and LAS take user maps).

The pipeline remaps labels, resolves rings, emulates sensors and writes; converters never do.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from cola_etl.schema.labels import LabelMap, load_label_map, load_user_label_map
from cola_etl.schema.scan import Scan


@dataclass(frozen=True)
class ConvertOptions:
    """Options of ``cola-etl convert``; dataset-specific ones are ignored by the other converters."""

    on_bad_scan: str = "error"  # error | skip
    label_policy: str = "default"  # default | paper
    include_unlabelled: bool = False  # also convert scans without labels (coarse 255 throughout)
    splits: tuple[str, ...] = ()  # restrict to these splits; empty = every split
    version: str | None = None  # nuScenes: v1.0-trainval / v1.0-mini / v1.0-test
    format: str | None = None  # Waymo: parquet (v2) / tfrecord (v1); None = detect
    top_only: bool = False  # Waymo: keep only the TOP laser
    topic: str | None = None  # MCAP: the PointCloud2 topic
    labels: str | None = None  # MCAP / LAS: a user label map file
    label_field: str | None = None  # MCAP / LAS: the per-point field holding the user label
    intensity_scale: float | None = None  # MCAP: user-given intensity scale
    extra: dict[str, str] = field(default_factory=dict)  # anything else, KEY=VALUE


class ScanRef(Protocol):
    sequence: str
    frame: int
    split: str
    source_path: str


class Converter(Protocol):
    NAME: str
    SENSOR: str

    def discover(self, root: Path, options: ConvertOptions) -> list[ScanRef]: ...

    def read(self, ref: ScanRef) -> Scan: ...


def default_label_map(converter: object, root: Path, options: ConvertOptions) -> LabelMap:
    """The converter's own ``label_map`` if it has one, else the packaged map named after it."""
    custom = getattr(converter, "label_map", None)
    if custom is not None:
        return custom(root, options)
    if options.labels:
        return load_user_label_map(options.labels, options.label_policy)
    return load_label_map(converter.NAME, options.label_policy)  # type: ignore[attr-defined]
