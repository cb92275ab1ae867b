"""Per-sample transforms: pure functions of a sample and a seeded numpy Generator (no I/O, no global RNG).

A sample is a dict of numpy arrays. Per-point arrays (the keys in :data:`POINT_KEYS` that are present)
all have the same first dimension and stay aligned: a transform that drops or reorders points applies
the same index to every one of them (:func:`select`). Scalar facts (``condition``, ``index``, ...) pass
through untouched.

The loader gives each sample its own Generator seeded from (seed, epoch, position in the global order),
so augmentations are the same on any number of workers and ranks.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from cola_etl.schema.errors import ConfigError

Sample = dict
POINT_KEYS = ("coord", "strength", "segment", "ring", "time", "instance", "laser", "label", "coarse")


def n_points(sample: Sample) -> int:
    return int(sample["coord"].shape[0])


def select(sample: Sample, index: np.ndarray) -> Sample:
    """The sample restricted to ``index`` (a boolean mask or integer indices) on every per-point key."""
    out = dict(sample)
    for key in POINT_KEYS:
        if key in out and out[key] is not None:
            out[key] = out[key][index]
    return out


class Transform:
    """A sample -> sample step. ``needs`` lists the point columns it reads beyond coord/strength/segment."""

    needs: tuple[str, ...] = ()

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:  # pragma: no cover
        raise NotImplementedError


@dataclass
class Compose(Transform):
    transforms: Sequence[Callable[[Sample, np.random.Generator], Sample]]

    @property
    def needs(self) -> tuple[str, ...]:  # type: ignore[override]
        return tuple(dict.fromkeys(c for t in self.transforms for c in getattr(t, "needs", ())))

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        for t in self.transforms:
            sample = t(sample, rng)
        return sample


def _with_coord(sample: Sample, coord: np.ndarray) -> Sample:
    out = dict(sample)
    out["coord"] = np.ascontiguousarray(coord, dtype=np.float32)
    return out


@dataclass
class RandomRotateZ(Transform):
    """Rotation about the z axis by an angle uniform in ``angle`` (radians)."""

    angle: tuple[float, float] = (-np.pi, np.pi)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        theta = rng.uniform(*self.angle)
        c, s = np.float32(np.cos(theta)), np.float32(np.sin(theta))
        coord = sample["coord"]
        x, y = coord[:, 0], coord[:, 1]
        # Elementwise, not ``coord @ rot``: a (N, 3) x (3, 3) BLAS call spikes to 15-30 ms when OpenBLAS
        # threads contend with DataLoader workers (measured), the elementwise form stays under 1 ms.
        out = np.empty((coord.shape[0], 3), dtype=np.float32)
        np.multiply(x, c, out=out[:, 0])
        out[:, 0] -= y * s
        np.multiply(x, s, out=out[:, 1])
        out[:, 1] += y * c
        out[:, 2] = coord[:, 2]
        out_sample = dict(sample)
        out_sample["coord"] = out
        return out_sample


@dataclass
class RandomScale(Transform):
    """Scaling by a factor uniform in ``scale`` (one per axis when ``anisotropic``)."""

    scale: tuple[float, float] = (0.95, 1.05)
    anisotropic: bool = False

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        factor = rng.uniform(*self.scale, size=3 if self.anisotropic else 1).astype(np.float32)
        return _with_coord(sample, sample["coord"] * factor)


@dataclass
class RandomFlip(Transform):
    """Mirror x and / or y, each with probability ``p``."""

    p: float = 0.5

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        sign = np.where(rng.random(2) < self.p, -1.0, 1.0).astype(np.float32)
        return _with_coord(sample, sample["coord"] * np.array([sign[0], sign[1], 1.0], dtype=np.float32))


@dataclass
class RandomJitter(Transform):
    """Gaussian noise of ``sigma`` metres on every coordinate, clipped to +-``clip``."""

    sigma: float = 0.01
    clip: float = 0.05

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        noise = rng.standard_normal(sample["coord"].shape, dtype=np.float32) * np.float32(self.sigma)
        np.clip(noise, -self.clip, self.clip, out=noise)
        return _with_coord(sample, sample["coord"] + noise)


@dataclass
class RangeCrop(Transform):
    """Keep the points whose horizontal range lies in [min_range, max_range] metres."""

    max_range: float = 50.0
    min_range: float = 0.0

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        xy = sample["coord"][:, :2]
        r2 = np.einsum("ij,ij->i", xy, xy)
        keep = (r2 >= self.min_range ** 2) & (r2 <= self.max_range ** 2)
        return sample if keep.all() else select(sample, keep)


@dataclass
class DropIntensity(Transform):
    """Set ``strength`` to 0 with probability ``p`` (1 = always, the paper's domain generalisation)."""

    p: float = 1.0

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        if self.p >= 1.0 or rng.random() < self.p:
            out = dict(sample)
            out["strength"] = np.zeros_like(sample["strength"])
            return out
        return sample


@dataclass
class SensorEmulation(Transform):
    """On-the-fly sensor emulation (pipeline.emulate): a random beam subset or a random target sensor.

    ``min_beams``/``max_beams`` keep a random number of the scan's ``n_source`` beams (DGLSS); ``targets``
    (sensor profile names, e.g. ``["HDL-32E", "VLP-16"]``) resample to one of them chosen at random.
    ``p`` is the probability of emulating at all. Scans without a usable ring are refused by emulate.
    """

    n_source: int = 64
    min_beams: int | None = None
    max_beams: int | None = None
    targets: Sequence[str] = ()
    p: float = 1.0
    needs: tuple[str, ...] = ("ring",)
    _targets: list = field(default_factory=list, init=False, repr=False)

    def __post_init__(self) -> None:
        if (self.min_beams is None) == (not self.targets):
            raise ConfigError("SensorEmulation takes either min_beams (a random beam subset) or targets")

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        from cola_etl.pipeline import emulate

        if rng.random() >= self.p:
            return sample
        what = f"{sample.get('condition', 'scan')} {sample.get('sequence', '')}/{sample.get('frame', '')}"
        if self.min_beams is not None:
            selection = emulate.random_beam_subset(sample["ring"], rng, n_source=self.n_source,
                                                   min_beams=self.min_beams, max_beams=self.max_beams,
                                                   what=what)
        else:
            if not self._targets:
                from cola_etl.pipeline.sensors import load_profile

                self._targets.extend(emulate.target_from_profile(load_profile(n)) for n in self.targets)
            selection, _ = emulate.random_target(sample["coord"], sample["ring"], self._targets, rng,
                                                 what=what)
        out = select(sample, selection.keep)
        out["ring"] = selection.ring
        return out


@dataclass
class GridSample(Transform):
    """Voxel / grid sampling: one point per ``grid_size`` cell, with the inverse map back to every point.

    Adds ``grid_coord`` (M, 3) int64 cell coordinates (``floor(coord / grid_size)`` less its minimum,
    as Pointcept's GridSample, int64 as Pointcept's), ``inverse`` (N,)
    int64 (the kept row of each original point's cell), ``origin_segment`` (N,) and ``origin_coord``
    (N, 3), so predictions on the M kept points can be scored on all N. In ``train`` mode the kept
    point of a cell is random (from the sample's Generator); in ``test`` mode it is the first in scan
    order.
    """

    grid_size: float = 0.05
    mode: str = "train"

    def __post_init__(self) -> None:
        if self.mode not in ("train", "test"):
            raise ConfigError(f"GridSample mode must be 'train' or 'test', not {self.mode!r}")
        if not self.grid_size > 0:
            raise ConfigError(f"GridSample grid_size must be positive, not {self.grid_size}")

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        coord = sample["coord"]
        n = coord.shape[0]
        if n == 0:
            out = dict(sample)
            out.update(grid_coord=np.zeros((0, 3), np.int64), inverse=np.zeros(0, np.int64),
                       origin_segment=sample["segment"], origin_coord=coord)
            return out
        # Cells of the lattice through the origin, numbered from the scan's lowest cell (as Pointcept's
        # GridSample numbers grid_coord), so a model sees the same grid_coord from either loader.
        cell = np.floor(coord / np.float32(self.grid_size)).astype(np.int64)
        cell -= cell.min(axis=0)
        dims = cell.max(axis=0) + 1
        key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
        # Sorting a random permutation stably by cell puts a random member first in each cell.
        pre = rng.permutation(n) if self.mode == "train" else np.arange(n)
        order = pre[np.argsort(key[pre], kind="stable")]
        sorted_key = key[order]
        first = np.empty(n, dtype=bool)
        first[0] = True
        np.not_equal(sorted_key[1:], sorted_key[:-1], out=first[1:])
        kept = order[first]
        inverse = np.empty(n, dtype=np.int64)
        inverse[order] = np.cumsum(first) - 1
        out = select(sample, kept)
        out["grid_coord"] = cell[kept]  # int64, Pointcept's dtype (its sparse backends index with it)
        out["inverse"] = inverse
        out["origin_segment"] = sample["segment"]
        out["origin_coord"] = coord
        return out


def default_train_transforms(grid_size: float | None = None, drop_intensity: bool = False) -> Compose:
    """A common training recipe: rotate, scale, flip, jitter (+ drop intensity, + grid sampling)."""
    steps: list[Transform] = [RandomRotateZ(), RandomScale((0.9, 1.1)), RandomFlip(), RandomJitter()]
    if drop_intensity:
        steps.append(DropIntensity())
    if grid_size:
        steps.append(GridSample(grid_size))
    return Compose(steps)
