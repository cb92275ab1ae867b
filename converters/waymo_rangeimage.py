"""Waymo range images -> points, the devkit's math (formats.md "Range image -> points"), vectorised.

Shared by the v1 (TFRecord) and v2 (Parquet) readers, which only differ in how they get the arrays
here, so both formats give bit-identical scans. Pure: arrays in, arrays out, no I/O.

The math (waymo-open-dataset : utils/range_image_utils.py, utils/frame_utils.py):
inclinations stored ascending are reversed so row 0 is the top beam; column ``c`` looks along
``az = ((W - c - 0.5) / W * 2 - 1) * pi - atan2(E[1,0], E[0,0])`` in the laser frame; a pixel of range
``r`` is ``r * (cos az cos incl, sin az cos incl, sin incl)``, moved to the vehicle frame by the extrinsic
``E``; TOP pixels also carry the vehicle pose at their own firing time (rolling shutter):
``p = inv(frame_pose) @ (Rz(yaw) Ry(pitch) Rx(roll) p_vehicle + t)``. Pixels with ``r > 0`` are points,
in row-major order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TOP = 1
LASER_NAMES = {1: "TOP", 2: "FRONT", 3: "SIDE_LEFT", 4: "SIDE_RIGHT", 5: "REAR"}


def row_inclinations(height: int, values: np.ndarray | None, minimum: float, maximum: float) -> np.ndarray:
    """(H,) float64 inclination per range-image row, row 0 = top beam.

    ``values`` are the calibration's beam inclinations (stored ascending, bottom beam first); empty or
    None means the laser has none and the rows are spread uniformly over [min, max] (pixel centres).
    """
    if values is not None and len(values):
        incl = np.asarray(values, dtype=np.float64)
    else:
        incl = minimum + (np.arange(height, dtype=np.float64) + 0.5) / height * (maximum - minimum)
    return incl[::-1].copy()


def azimuth_correction(extrinsic: np.ndarray) -> float:
    return float(np.arctan2(extrinsic[1, 0], extrinsic[0, 0]))


def column_azimuths(width: int, extrinsic: np.ndarray) -> np.ndarray:
    """(W,) float64 azimuth of each column's centre, in the laser frame."""
    ratios = (width - np.arange(width, dtype=np.float64) - 0.5) / width
    return (ratios * 2.0 - 1.0) * np.pi - azimuth_correction(extrinsic)


def rotation_from_rpy(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(..., 3, 3) Rz(yaw) @ Ry(pitch) @ Rx(roll), as the devkit's transform_utils.get_rotation_matrix."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rot = np.empty(np.shape(roll) + (3, 3), dtype=np.float64)
    rot[..., 0, 0] = cy * cp
    rot[..., 0, 1] = cy * sp * sr - sy * cr
    rot[..., 0, 2] = cy * sp * cr + sy * sr
    rot[..., 1, 0] = sy * cp
    rot[..., 1, 1] = sy * sp * sr + cy * cr
    rot[..., 1, 2] = sy * sp * cr - cy * sr
    rot[..., 2, 0] = -sp
    rot[..., 2, 1] = cp * sr
    rot[..., 2, 2] = cp * cr
    return rot


def rpy_from_rotation(rot: np.ndarray) -> np.ndarray:
    """(..., 3) roll, pitch, yaw of rotation matrices (the inverse of ``rotation_from_rpy``)."""
    roll = np.arctan2(rot[..., 2, 1], rot[..., 2, 2])
    pitch = np.arctan2(-rot[..., 2, 0], np.hypot(rot[..., 2, 1], rot[..., 2, 2]))
    yaw = np.arctan2(rot[..., 1, 0], rot[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def range_image_points(
    range_image: np.ndarray,
    extrinsic: np.ndarray,
    inclinations: np.ndarray,
    pixel_pose: np.ndarray | None = None,
    frame_pose: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(rows, cols, xyz)`` of the pixels with range > 0, row-major; xyz (M, 3) float64 vehicle frame.

    ``range_image`` (H, W, >=1) with range in channel 0; ``inclinations`` (H,) from ``row_inclinations``;
    ``pixel_pose`` (H, W, 6) roll, pitch, yaw, x, y, z (TOP only) with ``frame_pose`` world_from_vehicle.
    Only the kept pixels are computed.
    """
    height, width = range_image.shape[:2]
    flat = np.flatnonzero(range_image[..., 0] > 0)
    rows, cols = np.divmod(flat, width)
    r = range_image.reshape(-1, range_image.shape[2])[flat, 0].astype(np.float64)
    # Trigonometry once per column and per row, gathered per point.
    az = column_azimuths(width, extrinsic)
    cos_az, sin_az = np.cos(az)[cols], np.sin(az)[cols]
    cos_incl, sin_incl = np.cos(inclinations)[rows], np.sin(inclinations)[rows]
    sensor = (r * cos_az * cos_incl, r * sin_az * cos_incl, r * sin_incl)
    xyz = _affine(np.asarray(extrinsic, dtype=np.float64), sensor)
    if pixel_pose is not None:
        vehicle_from_world = np.linalg.inv(np.asarray(frame_pose, dtype=np.float64))
        if pixel_pose.shape[0] > 1 and bool((pixel_pose == pixel_pose[:1]).all()):
            # One pose per column (a spinning laser fires a column's beams together): compose
            # inv(frame_pose) @ pixel_pose once per column, then one 3x4 transform per point.
            column = pixel_pose[0].astype(np.float64)
            pose_w = np.zeros((width, 4, 4))
            pose_w[:, :3, :3] = rotation_from_rpy(column[:, 0], column[:, 1], column[:, 2])
            pose_w[:, :3, 3] = column[:, 3:6]
            pose_w[:, 3, 3] = 1.0
            composed = vehicle_from_world @ pose_w
            # Gathered per point as separate 3x3 and 3-vector tables (24 MB of 4x4s per 190k points
            # otherwise): the same einsum over the same values, bit for bit, a third faster.
            rotation = np.ascontiguousarray(composed[:, :3, :3])
            shift = np.ascontiguousarray(composed[:, :3, 3])
            xyz = np.einsum("nij,nj->ni", rotation[cols], xyz) + shift[cols]
        else:
            pose = pixel_pose.reshape(-1, 6)[flat].astype(np.float64)
            rot = rotation_from_rpy(pose[:, 0], pose[:, 1], pose[:, 2])
            world = np.einsum("nij,nj->ni", rot, xyz) + pose[:, 3:6]
            xyz = _affine(vehicle_from_world, (world[:, 0], world[:, 1], world[:, 2]))
    return rows, cols, xyz


def _affine(transform: np.ndarray, xyz: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """(N, 3) ``transform[:3, :3] @ p + transform[:3, 3]`` by coordinates: an (N, 3) @ (3, 3) matmul
    goes to a multi-threaded BLAS that costs more than it saves at this size."""
    x, y, z = xyz
    out = np.empty((x.size, 3), dtype=np.float64)
    for i in range(3):
        out[:, i] = transform[i, 0] * x + transform[i, 1] * y + transform[i, 2] * z + transform[i, 3]
    return out


@dataclass
class LaserData:
    """One laser of one frame, however it was stored: what ``frame_points`` needs."""

    name: int
    extrinsic: np.ndarray  # (4, 4) laser -> vehicle
    inclinations: np.ndarray  # (H,) row 0 = top, from row_inclinations
    returns: list[np.ndarray]  # per return (1, 2): (H, W, 4) float32 range, intensity, elongation, nlz
    segmentation: list[np.ndarray | None]  # per return: (H, W, 2) int32 instance, semantic; None = none
    pixel_pose: np.ndarray | None = None  # (H, W, 6) float32, TOP only


@dataclass
class FramePoints:
    xyz: np.ndarray  # (N, 3) float32, vehicle frame
    intensity: np.ndarray  # (N,) float32 tanh(raw)
    elongation: np.ndarray  # (N,) float32 as stored
    ring: np.ndarray  # (N,) int16 range-image row
    laser: np.ndarray  # (N,) uint8 laser name
    return_index: np.ndarray  # (N,) uint8 1 or 2
    label: np.ndarray  # (N,) int32 semantic class, 0 where the laser has no labels
    instance: np.ndarray  # (N,) int32


def frame_points(lasers: list[LaserData], frame_pose: np.ndarray, top_only: bool) -> FramePoints:
    """Every laser and both returns of a frame, in the devkit's order: return 1 of each laser by name,
    then return 2 of each laser by name; within one, row-major pixels with range > 0."""
    chosen = sorted((las for las in lasers if not top_only or las.name == TOP), key=lambda las: las.name)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in FramePoints.__dataclass_fields__}
    for ret in (0, 1):
        for las in chosen:
            if ret >= len(las.returns) or las.returns[ret] is None:
                continue
            image = las.returns[ret]
            pixel_pose = las.pixel_pose if las.name == TOP else None
            rows, cols, xyz = range_image_points(image, las.extrinsic, las.inclinations,
                                                 pixel_pose, frame_pose if pixel_pose is not None else None)
            n = rows.size
            flat = rows * image.shape[1] + cols
            pixels = image.reshape(-1, image.shape[2])[flat]
            seg = las.segmentation[ret] if ret < len(las.segmentation) else None
            parts["xyz"].append(xyz.astype(np.float32))
            parts["intensity"].append(np.tanh(pixels[:, 1].astype(np.float32)))
            parts["elongation"].append(pixels[:, 2].astype(np.float32))
            parts["ring"].append(rows.astype(np.int16))
            parts["laser"].append(np.full(n, las.name, dtype=np.uint8))
            parts["return_index"].append(np.full(n, ret + 1, dtype=np.uint8))
            if seg is not None:
                labels = seg.reshape(-1, seg.shape[2])[flat]
                parts["instance"].append(labels[:, 0].astype(np.int32))
                parts["label"].append(labels[:, 1].astype(np.int32))
            else:
                parts["instance"].append(np.zeros(n, dtype=np.int32))
                parts["label"].append(np.zeros(n, dtype=np.int32))
    empty = {"xyz": np.zeros((0, 3), np.float32), "intensity": np.zeros(0, np.float32),
             "elongation": np.zeros(0, np.float32), "ring": np.zeros(0, np.int16),
             "laser": np.zeros(0, np.uint8), "return_index": np.zeros(0, np.uint8),
             "label": np.zeros(0, np.int32), "instance": np.zeros(0, np.int32)}
    return FramePoints(**{k: np.concatenate(v) if v else empty[k] for k, v in parts.items()})
