"""Reused shared-memory batch buffers ("slots") for DataLoader workers.

Why: a worker's batch used to be built in NEW shared memory every time (shm_open, ftruncate, mmap and a
page fault per 4 KiB written: ~8 ms of a ~10 ms batch of four 120k-point scans), then sent by file
descriptor, one socket connection per tensor (six a batch), and mapped (and faulted in again) by the
main process (5.7 ms to unpickle a batch there, against 0.2 ms now). One worker delivered a third to a
sixth of what the main process reads alone; now about as much (measured in the bench's loader case).

Memory: at most MAX_SLOTS slots per worker, each 1.25x the largest batch seen (14 MiB for four 120k-point
scans), allocated only when that many batches are in flight at once (prefetch_factor + 2 for a loop that
keeps one batch); they live in /dev/shm as long as the worker, and the main process keeps the slots of
live workers mapped.

How: each worker process keeps a ring of at most :data:`MAX_SLOTS` shared-memory slots, allocated on first
need and reused. A batch built inside :func:`batch_arena` takes its buffers from one free slot (see
``collate.batch_buffer``) and is returned as a :class:`SlotBatch`; pickled by the DataLoader's
ForkingPickler it carries, for tensors in the slot, only (offset, dtype, shape, stride), and the slot's
storage itself only the first time that slot (or a regrown one) is sent. The main process keeps the slot
mapped and rebuilds the batch's tensors as views of it: no copy, no new mapping, no page faults.

Lifetime rule (the reason this is safe): a slot is written only while its header byte says FREE. The
worker sets it BUSY before writing; the main process sets it FREE again only when the last tensor of the
batch built from that slot is freed (every tensor of the batch shares one storage made for that batch,
whose owner object carries a ``weakref.finalize``). A batch the training loop keeps (for logging, in a
StatefulDataLoader's buffer, in a list) therefore keeps its slot: the worker uses another slot, or, when
all are held, builds the batch in fresh shared memory as before, so it never waits and never overwrites.
A batch the DataLoader drops unread (a reset of persistent workers) is rebuilt and freed, so its slot
comes back too. Only ForkingPickler (multiprocessing) uses this reduction: ``pickle``/``torch.save`` of a
batch in a worker see an ordinary dict. A batch pickled a second time carries copies of its tensors.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import threading
import weakref
from collections.abc import Callable, Iterator
from multiprocessing.reduction import ForkingPickler

import numpy as np
import torch
from torch.utils.data import get_worker_info

MAX_SLOTS = 8  # per worker: prefetch_factor batches queued + one held by the loop + one being built, with room
HEADER = 64  # bytes before a slot's data: byte 0 is the FREE / BUSY flag (one writer per transition)
ALIGN = 64
FREE, BUSY = 0, 1
GROW = 1.25  # a regrown slot gets this much more than the largest batch seen


class _Ring:
    """One worker process's slots."""

    def __init__(self) -> None:
        self.pid = os.getpid()
        self.token = f"{self.pid}:{secrets.token_hex(6)}"
        self.storages: list[torch.UntypedStorage | None] = [None] * MAX_SLOTS
        self.flags: list[np.ndarray | None] = [None] * MAX_SLOTS
        self.generation = [0] * MAX_SLOTS  # bumped when a slot is regrown: the main process must map it anew
        self.sent = [-1] * MAX_SLOTS  # the generation the main process has been sent
        self.want = 0  # bytes the largest batch so far needed

    def acquire(self, need: int) -> int | None:
        """A free slot of at least ``need`` bytes of data, marked BUSY; None when every slot is held."""
        need = max(need, self.want)
        free = [k for k in range(MAX_SLOTS) if self.flags[k] is not None and self.flags[k][0] == FREE]
        for k in free:
            if self.storages[k].nbytes() - HEADER >= need:
                self.flags[k][0] = BUSY
                return k
        empty = [k for k in range(MAX_SLOTS) if self.storages[k] is None]
        k = empty[0] if empty else (free[0] if free else None)
        if k is None:
            return None
        # A new slot, or a free one too small for this batch (its old mapping in the main process is
        # replaced when the new generation arrives; no batch holds it, it is FREE).
        storage = torch.UntypedStorage._new_shared(HEADER + int(need * GROW) + ALIGN)
        self.storages[k] = storage
        self.flags[k] = torch.empty(0, dtype=torch.uint8).set_(storage, 0, (HEADER,)).numpy()
        self.generation[k] += 1
        self.flags[k][0] = BUSY
        return k


    def retire(self, k: int) -> None:
        """Give slot ``k`` up to a batch that holds it without a link (the next one is a new slot)."""
        self.storages[k], self.flags[k] = None, None


_ring: _Ring | None = None
_arena: _Arena | None = None


def _worker_ring() -> _Ring | None:
    global _ring
    if get_worker_info() is None or not hasattr(torch.UntypedStorage, "_new_shared"):
        return None
    if _ring is None or _ring.pid != os.getpid():
        _ring = _Ring()
    return _ring


class _Arena:
    """The slot one batch is being built in: buffers are cut from it one after another."""

    def __init__(self, ring: _Ring, slot: int) -> None:
        self.ring, self.slot = ring, slot
        self.storage = ring.storages[slot]
        self.used = HEADER
        self.overflow = 0  # bytes asked for that did not fit (built in fresh shared memory instead)

    def take(self, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor | None:
        itemsize = torch.empty(0, dtype=dtype).element_size()
        n = int(np.prod(shape))
        nbytes = n * itemsize
        start = -(-self.used // ALIGN) * ALIGN
        if start + nbytes > self.storage.nbytes():
            self.overflow += nbytes
            return None
        self.used = start + nbytes
        return torch.empty(0, dtype=dtype).set_(self.storage, start // itemsize, shape)


def take(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor | None:
    """A buffer in the current batch's slot, or None outside :func:`batch_arena` or when it is full."""
    return None if _arena is None else _arena.take(shape, dtype)


@contextlib.contextmanager
def batch_arena(need: int) -> Iterator[Callable[[dict], dict]]:
    """Build one batch in a slot of this worker's ring (``need``: the bytes it is expected to take).

    Yields ``seal``: call it on the finished batch dict to get the :class:`SlotBatch` to hand on. Outside
    a worker, or when every slot is held, batch buffers are allocated as before and ``seal`` is identity.
    """
    global _arena
    ring = _worker_ring()
    slot = ring.acquire(need) if ring is not None else None
    if slot is None:
        yield lambda batch: batch
        return
    outer, arena = _arena, _Arena(ring, slot)
    _arena = arena
    sealed = False

    def seal(batch: dict) -> dict:
        nonlocal sealed
        if arena.used == HEADER or type(batch) is not dict:  # nothing in the slot, or not ours to describe
            return batch
        sealed = True
        out = SlotBatch(batch)
        out._cola_link = _Link(ring, slot)
        return out

    try:
        yield seal
    except BaseException:  # the batch is never handed on: nothing holds the slot
        ring.flags[slot][0] = FREE
        raise
    else:
        if not sealed and arena.used == HEADER:
            ring.flags[slot][0] = FREE
        elif not sealed:  # tensors in the slot travel as ordinary shared memory: the slot is never reused
            ring.retire(slot)
    finally:
        _arena = outer
        ring.want = max(ring.want, arena.used - HEADER + arena.overflow)


class _Link:
    """A batch's slot, shared by the batch's shallow copies (DataLoader's default_convert copies it)."""

    __slots__ = ("ring", "slot", "sent")

    def __init__(self, ring: _Ring, slot: int) -> None:
        self.ring, self.slot, self.sent = ring, slot, False


class SlotBatch(dict):
    """A batch dict whose tensors (some of them) live in a worker's slot (see the module docstring)."""

    _cola_link: _Link

    def __copy__(self) -> SlotBatch:
        out = SlotBatch(self)
        out._cola_link = self._cola_link
        return out

    def __reduce_ex__(self, protocol):  # pickle, torch.save, deepcopy: an ordinary dict, no link to the slot
        return dict, (dict(self),)


class _InSlot:
    """A tensor's place in a slot: what the main process needs to rebuild it as a view."""

    __slots__ = ("offset", "dtype", "shape", "stride")

    def __init__(self, offset: int, dtype: torch.dtype, shape: tuple, stride: tuple) -> None:
        self.offset, self.dtype, self.shape, self.stride = offset, dtype, shape, stride

    def __reduce__(self):
        return _InSlot, (self.offset, self.dtype, self.shape, self.stride)


def _walk(obj, fn):
    """``obj`` with every leaf replaced by ``fn(leaf)``, through dicts, lists and tuples."""
    if type(obj) in (dict, SlotBatch):
        return {k: _walk(v, fn) for k, v in obj.items()}
    if type(obj) in (list, tuple):
        return type(obj)(_walk(v, fn) for v in obj)
    return fn(obj)


def _reduce(batch: SlotBatch):
    link = batch._cola_link
    ring, slot = link.ring, link.slot
    storage = ring.storages[slot]
    base, end = storage.data_ptr(), storage.data_ptr() + storage.nbytes()
    if link.sent:  # a second pickle of the same batch: copies, never a second owner of the slot
        return dict, (_walk(batch, lambda t: t.clone() if torch.is_tensor(t) and
                            base <= t.untyped_storage().data_ptr() < end else t),)
    link.sent = True

    def place(t):
        if not torch.is_tensor(t):
            return t
        ptr = t.untyped_storage().data_ptr()
        if not base <= ptr < end:
            return t
        return _InSlot(ptr - base + t.storage_offset() * t.element_size(), t.dtype, tuple(t.shape), t.stride())

    skeleton = _walk(batch, place)
    generation = ring.generation[slot]
    first = ring.sent[slot] != generation
    ring.sent[slot] = generation
    return _rebuild, (ring.token, slot, generation, storage if first else None, skeleton)


ForkingPickler.register(SlotBatch, _reduce)

# main process: (ring token, slot) -> (generation, the slot's storage as a uint8 array). Batches are
# unpickled in the main thread or in a DataLoader's pin-memory thread: two loaders may do it at once.
_mapped: dict[tuple[str, int], tuple[int, np.ndarray]] = {}
_mapped_lock = threading.Lock()


def _free(flags: np.ndarray) -> None:
    flags[0] = FREE


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _rebuild(token: str, slot: int, generation: int, storage: torch.UntypedStorage | None, skeleton) -> dict:
    with _mapped_lock:
        if storage is not None:
            if not any(t == token for t, _ in _mapped):  # a new worker: forget the slots of dead ones
                for key in [key for key in _mapped if not _alive(int(key[0].split(":")[0]))]:
                    del _mapped[key]
            _mapped[token, slot] = (generation, torch.empty(0, dtype=torch.uint8).set_(storage).numpy())
        known, memory = _mapped.get((token, slot), (None, None))
    if known != generation:  # the worker sends a slot's storage before any batch that only names it
        raise RuntimeError(f"a batch from DataLoader worker ring {token} names slot {slot} (generation "
                           f"{generation}) that this process was never sent (it has {known}): batches built in "
                           "worker slots must be unpickled by the process that receives all of that worker's")
    # One storage for this batch alone, over the slot's memory: its owner ``mine`` dies with the batch's
    # last tensor, and only then is the slot handed back to the worker.
    mine = memory[:]
    weakref.finalize(mine, _free, memory)
    owner = torch.from_numpy(mine).untyped_storage()

    def tensor(leaf):
        if not isinstance(leaf, _InSlot):
            return leaf
        out = torch.empty(0, dtype=leaf.dtype)
        return out.set_(owner, leaf.offset // out.element_size(), leaf.shape, leaf.stride)

    return _walk(skeleton, tensor)
