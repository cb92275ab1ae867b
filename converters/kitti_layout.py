"""Reading the SemanticKITTI folder layout, shared by SemanticKITTI, SemanticPOSS and ParisLuco3D.

``sequences/SS/velodyne/NNNNNN.bin`` (float32 x, y, z, remission), ``labels/NNNNNN.label`` (uint32:
semantic = low 16 bits, instance = high 16), ``calib.txt`` (``Tr``: velodyne -> cam0), ``poses.txt``
(cam0-frame poses, one 3x4 row per scan), ``times.txt`` (seconds). Sources: PRBonn/semantic-kitti-api
README.md, auxiliary/laserscan.py, generate_sequential.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cola_etl.schema.errors import BadInputError

POINT_BYTES = 16  # float32 x, y, z, remission
MAX_FRAME = 2**31 - 1  # frame numbers are int32 in the scan index


@dataclass(frozen=True)
class KittiScanRef:
    """One scan of a SemanticKITTI-style tree (picklable; paths relative to ``root``)."""

    root: str
    sequence: str
    frame: int
    split: str
    source_path: str
    label_path: str | None
    pose: tuple[float, ...] | None  # 16 values, LiDAR frame -> world
    timestamp_us: int | None
    tag_path: str | None = None


def sequences_folder(root: Path) -> Path:
    """``root/sequences`` (a ``dataset/`` folder as released), or ``root`` itself if it holds sequences."""
    if (root / "sequences").is_dir():
        return root / "sequences"
    if root.name == "sequences" and root.is_dir():
        return root
    raise BadInputError(root, "expected a 'sequences/' folder (SemanticKITTI layout: "
                              "sequences/SS/velodyne/NNNNNN.bin) and found none")


def read_calib_tr(path: Path) -> np.ndarray | None:
    """The 4x4 velodyne -> cam0 transform ``Tr`` of a calib.txt, or None where the file is absent."""
    if not path.is_file():
        return None
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise BadInputError(path, f"not a text file (byte {exc.start} is not UTF-8)") from exc
    for line in text.splitlines():
        key, _, values = line.partition(":")
        if key.strip() == "Tr":
            try:
                numbers = np.array(values.split(), dtype=np.float64)
            except ValueError as exc:
                raise BadInputError(path, f"Tr holds a value that is not a number: {exc}") from exc
            if numbers.size != 12:
                raise BadInputError(path, f"Tr has {numbers.size} values, expected 12")
            tr = np.eye(4)
            tr[:3, :4] = numbers.reshape(3, 4)
            if not np.isfinite(tr).all() or abs(np.linalg.det(tr)) < 1e-9:
                raise BadInputError(path, "Tr is not an invertible finite transform (determinant "
                                          f"{np.linalg.det(tr):.3g})")
            return tr
    raise BadInputError(path, "no 'Tr:' line (velodyne -> cam0 calibration)")


def read_pose_table(path: Path, leading: int = 0, what: str = "a 3x4 pose") -> tuple[np.ndarray, np.ndarray]:
    """(the ``leading`` columns, (S, 4, 4) poses) of a text table of ``leading`` + 12 numbers per line."""
    width = leading + 12
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2, encoding="utf-8")
    except ValueError as exc:  # UnicodeDecodeError (a binary file) is a ValueError too
        raise BadInputError(path, f"not a table of {width} numbers per line: {str(exc)[:200]}") from exc
    if rows.shape[1] != width:
        raise BadInputError(path, f"{rows.shape[1]} values per line, expected {width} ({what})")
    poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
    poses[:, :3, :4] = rows[:, leading:].reshape(-1, 3, 4)
    return rows[:, :leading], poses


def read_poses(path: Path, tr: np.ndarray | None) -> np.ndarray | None:
    """(S, 4, 4) LiDAR-frame poses ``inv(Tr) @ P @ Tr`` from a cam0-frame poses.txt, or None."""
    if not path.is_file():
        return None
    _, poses = read_pose_table(path)
    if tr is not None:
        poses = np.linalg.inv(tr) @ poses @ tr  # tr is checked invertible by read_calib_tr
    return poses


def read_times(path: Path) -> np.ndarray | None:
    if not path.is_file():
        return None
    try:
        return np.loadtxt(path, dtype=np.float64, ndmin=1, encoding="utf-8")
    except ValueError as exc:  # UnicodeDecodeError (a binary file) is a ValueError too
        raise BadInputError(path, f"not one number of seconds per line: {str(exc)[:200]}") from exc


def discover_sequence(root: Path, seq_dir: Path, split: str, include_unlabelled: bool,
                      label_folder: str = "labels", tag_folder: str | None = None) -> list[KittiScanRef]:
    """References to every scan of one sequence folder (labelled scans only unless asked)."""
    velodyne = seq_dir / "velodyne"
    if not velodyne.is_dir():
        raise BadInputError(seq_dir, "missing the 'velodyne/' folder of point files")
    bins = sorted(velodyne.glob("*.bin"))
    labels_dir = seq_dir / label_folder
    labelled = labels_dir.is_dir()
    if not labelled and not include_unlabelled:
        return []
    tr = read_calib_tr(seq_dir / "calib.txt")
    poses = read_poses(seq_dir / "poses.txt", tr)
    times = read_times(seq_dir / "times.txt")
    refs = []
    for path in bins:
        if not (path.stem.isascii() and path.stem.isdigit()):
            raise BadInputError(path, "point file name is not a scan number (expected NNNNNN.bin)")
        frame = int(path.stem)
        if frame > MAX_FRAME:
            raise BadInputError(path, f"scan number {path.stem} is above {MAX_FRAME} (frame numbers are int32)")
        pose = None
        if poses is not None:
            if frame >= len(poses):
                raise BadInputError(seq_dir / "poses.txt",
                                    f"has {len(poses)} poses, no pose for scan {frame}")
            pose = tuple(poses[frame].reshape(16).tolist())
        stamp = None
        if times is not None and frame < len(times):
            if not np.isfinite(times[frame]) or abs(times[frame]) > 1e11:
                raise BadInputError(seq_dir / "times.txt", f"time {times[frame]} of scan {frame} is not a "
                                                           "plausible number of seconds")
            stamp = int(round(float(times[frame]) * 1e6))
        label = labels_dir / f"{path.stem}.label" if labelled else None
        tag = seq_dir / tag_folder / f"{path.stem}.tag" if tag_folder else None
        refs.append(KittiScanRef(
            root=str(root), sequence=seq_dir.name, frame=frame, split=split,
            source_path=path.relative_to(root).as_posix(),
            label_path=label.relative_to(root).as_posix() if label is not None else None,
            pose=pose, timestamp_us=stamp,
            tag_path=tag.relative_to(root).as_posix() if tag is not None else None))
    return refs


def read_float32_records(path: Path, fields: tuple[str, ...], missing: str) -> np.ndarray:
    """(N, len(fields)) little-endian float32 records of a headerless point file (KITTI ``.bin``,
    nuScenes ``.pcd.bin``); a size that is not a whole number of records is corrupt."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise BadInputError(path, missing) from None
    record = 4 * len(fields)
    if size % record:
        raise BadInputError(path, f"{size} bytes is not a whole number of {record}-byte float32 "
                                  f"{', '.join(fields)} points")
    return np.fromfile(path, dtype="<f4").reshape(-1, len(fields))


def read_points(path: Path) -> np.ndarray:
    """(N, 4) float32 of a KITTI ``.bin`` (x, y, z, remission)."""
    return read_float32_records(path, ("x", "y", "z", "remission"), "point file does not exist")


def read_labels(path: Path, n_points: int, points_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(semantic, instance) int32 of a ``.label`` file with exactly ``n_points`` entries."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise BadInputError(path, f"label file missing for {points_path.name}") from None
    if size % 4 or size // 4 != n_points:
        raise BadInputError(path, f"{size} bytes = {size / 4:g} uint32 labels for the {n_points} points "
                                  f"of {points_path.name}")
    raw = np.fromfile(path, dtype="<u4")
    return (raw & 0xFFFF).astype(np.int32), (raw >> 16).astype(np.int32)


def split_of(sequence: str, splits: dict[str, tuple[str, ...]]) -> str:
    for split, members in splits.items():
        if sequence in members:
            return split
    return "none"
