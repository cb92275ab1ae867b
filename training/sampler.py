"""The epoch order: which scans a rank and a worker read, in which order, from (seed, epoch) alone.

Pure numpy, no torch, no I/O. The order is built in three steps, each a pure function of its inputs:

1. the **global order** of an epoch, a sequence of *units* (one scan each, or ``batch_size`` scans of
   one source when batches are drawn from one source at a time), from ``(seed, epoch)``;
2. the **rank order**: the units are padded (by wrapping) or cut to a multiple of ``world_size`` so
   every rank gets the same count (an uneven split hangs data-parallel jobs), and rank ``r`` takes
   units ``r, r + W, r + 2W, ...``;
3. the **worker share**: the rank's samples are cut into batches and worker ``w`` of ``k`` takes batches
   ``w, w + k, ...``. torch's DataLoader returns the workers' outputs round-robin, so the loader yields
   the rank order unchanged for any number of workers.

Resume needs only ``(epoch, consumed)``: the samples of the rank order the consumer has seen. The rank
order from ``consumed`` on is re-split over however many workers the new loader has. Ranks advance in
lockstep, so after each has consumed ``c`` units the global units ``0 .. c * world_size`` are done: a
job resumed with another world size plans the rest of that epoch from that global unit on.

Mixing: with per-source ``weights`` the epoch holds ``round(L * w_s / sum(w))`` samples of source ``s``
(largest remainder, so the shares are exact per epoch) drawn from the source's own endless stream of
permutations (each scan is seen evenly across epochs), interleaved at random.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from cola_etl.schema.errors import ConfigError

PAD_MODES = ("wrap", "drop")
# Stream tags keep the random streams of different purposes apart under one user seed.
_PERMUTE, _SOURCE, _INTERLEAVE = 0, 1, 2


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(k) & 0xFFFFFFFF for k in key]))


def largest_remainder(total: int, weights: np.ndarray) -> np.ndarray:
    """Integer counts summing to ``total`` in the proportions of ``weights`` (Hamilton's method)."""
    share = total * weights / weights.sum()
    counts = np.floor(share).astype(np.int64)
    left = int(total - counts.sum())
    if left:
        # Ties go to the earlier source, so the result is deterministic.
        order = np.argsort(-(share - counts), kind="stable")
        counts[order[:left]] += 1
    return counts


def source_stream(members: np.ndarray, start: int, count: int, seed: int, source: int,
                  shuffle: bool) -> np.ndarray:
    """Elements ``start .. start + count`` of a source's endless stream: pass ``p`` is a permutation
    of ``members`` from ``(seed, source, p)`` (the members in order when not shuffling)."""
    n = members.size
    if count == 0:
        return members[:0]
    if n == 0:
        raise ConfigError(f"source {source} has no scans but a non-zero mixing weight")
    out = np.empty(count, dtype=members.dtype)
    first, last = start // n, (start + count - 1) // n
    filled = 0
    for p in range(first, last + 1):  # one permutation per pass over the source, not per sample
        perm = members[_rng(seed, _SOURCE, source, p).permutation(n)] if shuffle else members
        lo = start - p * n if p == first else 0
        hi = min(n, start + count - p * n)
        out[filled:filled + hi - lo] = perm[lo:hi]
        filled += hi - lo
    return out


@dataclass(frozen=True)
class EpochPlan:
    """The rank's sample order of one epoch and each sample's global position (the transform seed)."""

    epoch: int
    indices: np.ndarray  # (n,) int64 scan indices, in the order this rank yields them
    positions: np.ndarray  # (n,) int64 positions in the global (padded) order: seeds per-sample RNGs
    unit: int  # 1, or batch_size when batches are drawn from one source at a time

    def __len__(self) -> int:
        return int(self.indices.size)


@dataclass(frozen=True)
class EpochOrder:
    """Everything the order depends on; :meth:`plan` gives a rank's order of one epoch.

    ``sources`` holds the source id (0..n_sources-1) of every scan, in the index's sorted order. ``weights``
    (one per source, or None for every scan once per epoch) and ``samples_per_epoch`` set the mixture.
    ``batch_size`` matters only with ``one_source_per_batch``.
    """

    sources: np.ndarray
    n_sources: int
    seed: int = 0
    shuffle: bool = True
    weights: tuple[float, ...] | None = None
    samples_per_epoch: int | None = None
    one_source_per_batch: bool = False
    batch_size: int = 1
    world_size: int = 1
    rank: int = 0
    pad: str = "wrap"

    def __post_init__(self) -> None:
        if self.pad not in PAD_MODES:
            raise ConfigError(f"pad must be one of {PAD_MODES}, not {self.pad!r}")
        if not 0 <= self.rank < self.world_size:
            raise ConfigError(f"rank {self.rank} is not in 0..{self.world_size - 1}")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size must be at least 1, not {self.batch_size}")
        if self.weights is not None:
            w = np.asarray(self.weights, dtype=np.float64)
            if w.size != self.n_sources or (w < 0).any() or w.sum() <= 0 or not np.isfinite(w).all():
                raise ConfigError(f"mixing weights {self.weights} must be {self.n_sources} finite "
                                  "non-negative numbers, not all zero")

    @property
    def unit(self) -> int:
        return self.batch_size if self.one_source_per_batch else 1

    def _source_weights(self) -> np.ndarray:
        if self.weights is not None:
            return np.asarray(self.weights, dtype=np.float64)
        return np.bincount(self.sources, minlength=self.n_sources).astype(np.float64)

    def global_units(self, epoch: int) -> np.ndarray:
        """The epoch's global order as a (U, unit) array of scan indices, before the rank split."""
        n = self.sources.size
        if n == 0:
            return np.zeros((0, self.unit), dtype=np.int64)
        length = n if self.samples_per_epoch is None else int(self.samples_per_epoch)
        if self.weights is None and not self.one_source_per_batch and length == n:
            order = _rng(self.seed, _PERMUTE, epoch).permutation(n) if self.shuffle else np.arange(n)
            return order.astype(np.int64).reshape(-1, 1)
        unit = self.unit
        n_units = self.units_per_epoch()
        counts = largest_remainder(n_units, self._source_weights())
        members = [np.flatnonzero(self.sources == s).astype(np.int64) for s in range(self.n_sources)]
        streams = [source_stream(members[s], epoch * int(counts[s]) * unit, int(counts[s]) * unit,
                                 self.seed, s, self.shuffle).reshape(-1, unit)
                   for s in range(self.n_sources)]
        # Interleave: a random arrangement of the units' source labels, then each source's units in
        # stream order at that source's places.
        labels = np.repeat(np.arange(self.n_sources), counts)
        if self.shuffle:
            labels = labels[_rng(self.seed, _INTERLEAVE, epoch).permutation(labels.size)]
        units = np.empty((labels.size, unit), dtype=np.int64)
        for s in range(self.n_sources):
            units[labels == s] = streams[s]
        return units

    def plan(self, epoch: int, start_unit: int = 0) -> EpochPlan:
        """This rank's order of ``epoch`` from global unit ``start_unit`` on (0 but when resuming with
        another world size): equal counts on every rank, the remainder padded by wrapping or cut."""
        units = self.global_units(epoch)[start_unit:]
        total = units.shape[0]
        positions = (start_unit * self.unit
                     + np.arange(total * self.unit, dtype=np.int64)).reshape(total, self.unit)
        size = self.world_size
        if total % size:
            if self.pad == "drop":
                keep = total - total % size
                units, positions = units[:keep], positions[:keep]
            elif total:
                # Wrapped units repeat earlier scans at new positions, so their augmentation differs.
                want = -(-total // size) * size
                wrap = np.resize(np.arange(total), want)
                units = units[wrap]
                positions = (start_unit * self.unit
                             + np.arange(want * self.unit, dtype=np.int64)).reshape(want, self.unit)
        mine = slice(self.rank, None, size)
        return EpochPlan(epoch, units[mine].reshape(-1), positions[mine].reshape(-1), self.unit)

    def units_per_epoch(self) -> int:
        """Global units in every epoch (before padding): the same for every epoch."""
        n = self.sources.size
        if n == 0:
            return 0
        length = n if self.samples_per_epoch is None else int(self.samples_per_epoch)
        if self.weights is None and not self.one_source_per_batch and length == n:
            return n
        return max(1, length // self.unit) if self.unit > 1 else length

    def samples_per_rank(self, start_unit: int = 0) -> int:
        """Samples each rank gets in an epoch planned from ``start_unit`` (see :meth:`plan`)."""
        left = max(0, self.units_per_epoch() - start_unit)
        per_rank = left // self.world_size if self.pad == "drop" else -(-left // self.world_size)
        return per_rank * self.unit


def worker_batches(n_samples: int, start: int, batch_size: int, worker: int, n_workers: int
                   ) -> list[tuple[int, int]]:
    """The (begin, end) sample ranges of the batches worker ``worker`` of ``n_workers`` produces,
    for the rank order resumed at sample ``start``. The batches tile ``start .. n_samples`` in order;
    worker ``w`` takes batches ``w, w + n_workers, ...``."""
    begins = np.arange(start, n_samples, batch_size)[worker::n_workers]
    return [(int(b), int(min(b + batch_size, n_samples))) for b in begins]


def check_weights(names: Sequence[str], weights: Mapping[str, float] | None) -> tuple[float, ...] | None:
    """Mixing weights keyed by source name -> one weight per source in ``names`` order (missing: 0)."""
    if weights is None:
        return None
    unknown = sorted(set(weights) - set(names))
    if unknown:
        raise ConfigError(f"mixing weights name sources that are not selected: {', '.join(unknown)}; "
                          f"selected: {', '.join(names)}")
    return tuple(float(weights.get(name, 0.0)) for name in names)
