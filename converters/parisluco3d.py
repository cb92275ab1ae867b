"""ParisLuco3D: ``cola-etl convert parisluco3d --src /data/ParisLuco3D``.

Expects a SemanticKITTI-style release (the form its benchmark tools take; the layout is not published
in any public code, so this is our stated assumption): ``sequences/SS/velodyne/NNNNNN.bin`` (float32
x, y, z, intensity 0-255), ``sequences/SS/labels/NNNNNN.label`` (uint32, semantic = low 16 bits) and,
at the root, the release's id -> name table as a YAML file with a ``labels:`` mapping, like
semantic-kitti.yaml (``parisluco3d.yaml`` preferred when several YAML files are there). An optional
``split:`` section (``train`` / ``valid`` / ``test`` lists of sequence numbers, as semantic-kitti.yaml)
gives the splits; without it every scan is ``none``. ``calib.txt`` / ``poses.txt`` / ``times.txt``
are used where present, as in SemanticKITTI.

The numeric ids are the release's: they are bound to the packaged map BY NAME
(``LabelMap.with_release_ids``: all 45 names of labels.md; unlabeled / noise names are ignore; any other
name is an error listing the known ones). The YAML is parsed with ``yaml.safe_load`` (no code runs).
Ring: nearest beam of the HDL-32E table (``ring_method = beam_table``); intensity divided by 255.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import yaml

from cola_etl.schema.errors import BadInputError
from cola_etl.schema.labels import LabelMap, load_label_map
from cola_etl.schema.scan import Scan

from .base import ConvertOptions, ScanRefs, scan_reader
from .kitti_layout import KittiScanRef, discover_sequence
from .semantickitti import read_kitti_scan

NAME = "parisluco3d"
SENSOR = "HDL-32E"
INTENSITY_RULE = "x/255"
TABLE_NAME = "parisluco3d.yaml"
EXPECTED = ("a SemanticKITTI-style ParisLuco3D release: sequences/SS/velodyne/NNNNNN.bin, "
            "sequences/SS/labels/NNNNNN.label and a YAML id -> name table with a 'labels:' mapping "
            f"at the root (e.g. {TABLE_NAME})")
SPLIT_NAMES = {"train": "train", "valid": "val", "val": "val", "test": "test"}
MAX_TABLE_BYTES = 1 << 20  # a class table is a few kB; refuse to parse anything huge


def find_table(root: Path) -> Path:
    """The release's id -> name YAML at ``root``; a clear error saying what was expected otherwise."""
    candidates = sorted(p for p in root.iterdir() if p.suffix in (".yaml", ".yml") and p.is_file()) \
        if root.is_dir() else []
    if not candidates:
        raise BadInputError(root, f"no id -> name table (*.yaml) found; expected {EXPECTED}")
    named = [p for p in candidates if p.name == TABLE_NAME]
    return named[0] if named else candidates[0]


def read_table(path: Path) -> dict:
    if path.stat().st_size > MAX_TABLE_BYTES:
        raise BadInputError(path, f"{path.stat().st_size} bytes is too large for a class table")
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise BadInputError(path, f"not a readable YAML file: {exc}") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("labels"), dict) or not doc["labels"]:
        raise BadInputError(path, "expected a 'labels:' mapping of integer id -> class name "
                                  "(as semantic-kitti.yaml)")
    return doc


def release_ids(path: Path) -> dict[int, str]:
    labels = read_table(path)["labels"]
    out: dict[int, str] = {}
    for key, name in labels.items():
        if isinstance(key, bool) or not isinstance(key, int) or not isinstance(name, str):
            raise BadInputError(path, f"labels: entry {key!r}: {name!r} is not an integer id -> a name")
        out[key] = name
    return out


def release_splits(path: Path) -> dict[str, set[int]]:
    """split -> sequence numbers from the table's optional ``split:`` section."""
    section = read_table(path).get("split") or {}
    if not isinstance(section, dict):
        raise BadInputError(path, "'split:' must map train / valid / test to lists of sequence numbers")
    out: dict[str, set[int]] = {}
    for key, members in section.items():
        if key not in SPLIT_NAMES or not isinstance(members, list):
            raise BadInputError(path, f"split {key!r}: expected one of {', '.join(SPLIT_NAMES)} with a list")
        out.setdefault(SPLIT_NAMES[key], set()).update(int(m) for m in members)
    return out


def label_map(root: Path, options: ConvertOptions) -> LabelMap:
    """The packaged name-keyed map, bound to this release's ids by name."""
    table = find_table(Path(root))
    return load_label_map(NAME, options.label_policy).with_release_ids(release_ids(table), table)


def _sequences(root: Path) -> list[Path]:
    folder = root / "sequences"
    if not folder.is_dir():
        found = sorted(p.name for p in root.iterdir())[:8] if root.is_dir() else []
        hint = ""
        if (root / "frames").is_dir():
            hint = " (frames/ looks like the raw CT-ICP ParisLuco recording, which has no labels)"
        raise BadInputError(root / "sequences", f"missing; expected {EXPECTED}; found "
                                                f"{', '.join(found) or 'nothing'}{hint}")
    sequences = sorted(p for p in folder.iterdir() if p.is_dir())
    for seq in sequences:
        if not (seq / "velodyne").is_dir():
            inside = ", ".join(sorted(p.name for p in seq.iterdir())[:8]) or "nothing"
            raise BadInputError(seq, f"no velodyne/ folder (found {inside}); expected {EXPECTED}")
    return sequences


def discover(root: Path, options: ConvertOptions) -> ScanRefs:
    root = Path(root)
    sequences = _sequences(root)
    table = find_table(root)
    label_map(root, options)  # an unknown class name fails before any scan is read
    splits = release_splits(table)
    groups = []
    for seq_dir in sequences:
        number = int(seq_dir.name) if seq_dir.name.isdigit() else None
        split = next((s for s, members in splits.items() if number in members), "none")
        if options.splits and split not in options.splits:
            continue
        groups.append(discover_sequence(root, seq_dir, split, options.include_unlabelled))
    return ScanRefs([g for g in groups if g is not None])


def _by_255(raw: np.ndarray) -> tuple[np.ndarray, str]:
    return np.clip(raw / np.float32(255.0), 0.0, 1.0), INTENSITY_RULE


@scan_reader
def read(ref: KittiScanRef) -> Scan:
    scan = read_kitti_scan(ref, NAME, SENSOR, intensity=_by_255)
    return dataclasses.replace(scan, ring_method="beam_table", beam_table=SENSOR)
