"""Reused shared-memory batch slots (training/slots.py): a batch the training loop holds is never
overwritten, whatever the workers build after it; the slots are really reused; the map-style dataset
and a plain DataLoader get the same batches as without workers."""

from __future__ import annotations

import pickle
from multiprocessing.reduction import ForkingPickler
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from torch.utils.data import DataLoader  # noqa: E402

from cola_etl.training import ColaDataset, ColaLoader, ColaMapDataset, RandomJitter, slots  # noqa: E402
from cola_etl.training.collate import batch_buffer  # noqa: E402
from tests.loader_builds import build_two_sources  # noqa: E402

POINT_KEYS = ("feat", "coord", "strength", "segment", "offset", "index", "frame", "head")


@pytest.fixture(scope="module")
def build(tmp_path_factory) -> Path:
    return build_two_sources(tmp_path_factory.mktemp("slots"))


def frozen(batch: dict) -> dict:
    return {k: batch[k].clone() for k in POINT_KEYS}


def same(batch: dict, want: dict) -> bool:
    return all(torch.equal(batch[k], want[k]) for k in POINT_KEYS)


@pytest.mark.parametrize("transforms", [None, RandomJitter()], ids=["read-into-slot", "collate-into-slot"])
def test_held_batches_never_change_while_the_workers_reuse_slots(build, transforms):
    # 40 batches an epoch over 2 x 8 slots: slots are reused many times while every 5th batch is held (as
    # a loop keeps a batch for logging); each held batch must still be exactly what it was.
    kwargs = dict(batch_size=2, samples_per_epoch=80, transforms=transforms)
    reference = [frozen(b) for b in ColaDataset(build, **kwargs)]
    ds = ColaDataset(build, **kwargs)
    loader = ColaLoader(ds, num_workers=2, persistent_workers=True, prefetch_factor=2)
    held, storages, seen = {}, set(), 0
    for epoch in range(2):
        ds.set_epoch(0)
        for j, batch in enumerate(loader):
            assert same(batch, reference[j]), f"epoch {epoch} batch {j} differs on arrival"
            storages.add(batch["feat"].untyped_storage().data_ptr())
            if j % 5 == 0:
                held[epoch, j] = batch
            seen += 1
            del batch
    assert seen == 80
    for (epoch, j), batch in held.items():
        assert same(batch, reference[j]), f"held batch {j} of epoch {epoch} was overwritten"
    # The fast path was taken: far fewer distinct batch memories than batches (each slot mapped once).
    assert len(storages) <= 2 * slots.MAX_SLOTS + len(held)
    assert len(storages) < seen // 2


def test_every_batch_held_falls_back_to_fresh_memory(build):
    ds = ColaDataset(build, batch_size=2, samples_per_epoch=60)
    reference = [frozen(b) for b in ColaDataset(build, batch_size=2, samples_per_epoch=60)]
    batches = list(ColaLoader(ds, num_workers=2, prefetch_factor=2))  # 30 held > 16 slots
    assert len(batches) == len(reference) == 30
    assert all(same(b, r) for b, r in zip(batches, reference, strict=True))


def test_map_style_dataloader_batches_with_workers(build):
    ds = ColaMapDataset(build)
    want = [frozen(b) for b in DataLoader(ds, batch_size=3, collate_fn=ds.collate_fn)]
    loader = DataLoader(ds, batch_size=3, collate_fn=ds.collate_fn, num_workers=2, persistent_workers=True)
    for _ in range(3):  # 7 batches an epoch: slots reused from the second epoch on
        held = list(loader)
        assert type(held[0]) is dict
        assert all(same(b, w) for b, w in zip(held, want, strict=True))


class _Worker:
    id, num_workers = 0, 1


def _slot_batch(monkeypatch) -> tuple[dict, int]:
    """A batch built in a slot as a worker builds it (get_worker_info faked in this process)."""
    monkeypatch.setattr(slots, "get_worker_info", lambda: _Worker())
    monkeypatch.setattr("cola_etl.training.collate.get_worker_info", lambda: _Worker())
    monkeypatch.setattr(slots, "_ring", None)
    monkeypatch.setattr(slots, "_mapped", {})  # this process plays the main process too: its own registry
    with slots.batch_arena(1000) as seal:
        feat = batch_buffer((10, 4), torch.float32)
        feat.copy_(torch.arange(40, dtype=torch.float32).reshape(10, 4))
        batch = seal({"feat": feat, "coord": feat[:, :3], "offset": torch.tensor([10]), "name": ["a"]})
    return batch, slots._ring


def test_the_slot_is_handed_back_only_when_the_last_tensor_of_its_batch_dies(monkeypatch):
    batch, ring = _slot_batch(monkeypatch)
    (slot,) = [k for k in range(slots.MAX_SLOTS) if ring.flags[k] is not None]
    assert ring.flags[slot][0] == slots.BUSY
    got = ForkingPickler.loads(ForkingPickler.dumps(batch))  # as the main process receives it
    base = ring.storages[slot].data_ptr()
    assert got["feat"].untyped_storage().data_ptr() == base  # a view of the slot, not a copy
    assert torch.equal(got["coord"], torch.arange(40, dtype=torch.float32).reshape(10, 4)[:, :3])
    assert got["name"] == ["a"] and torch.equal(got["offset"], torch.tensor([10]))
    coord = got["coord"][2:]
    del got
    assert ring.flags[slot][0] == slots.BUSY  # a view of the batch still holds the slot
    assert ring.acquire(100) != slot
    del coord
    assert ring.flags[slot][0] == slots.FREE
    assert ring.acquire(100) == slot


def test_a_second_pickle_copies_and_plain_pickle_sees_a_dict(monkeypatch):
    batch, ring = _slot_batch(monkeypatch)
    first = ForkingPickler.loads(ForkingPickler.dumps(batch))
    second = ForkingPickler.loads(ForkingPickler.dumps(batch))
    assert torch.equal(first["feat"], second["feat"])
    assert second["feat"].untyped_storage().data_ptr() != first["feat"].untyped_storage().data_ptr()
    plain = pickle.loads(pickle.dumps(batch))  # torch.save / pickle: the ordinary batch, no slot link
    assert torch.equal(plain["feat"], batch["feat"]) and isinstance(plain, dict)


def test_the_main_process_maps_the_slots_of_live_workers_only(build):
    # Without persistent workers every epoch starts new workers with new rings: the slots of the
    # finished ones are forgotten, so what the main process keeps mapped does not grow epoch by epoch.
    ds = ColaDataset(build, batch_size=2, samples_per_epoch=40)
    loader = ColaLoader(ds, num_workers=2, prefetch_factor=2)
    sizes = []
    for _ in range(4):
        for _batch in loader:
            pass
        sizes.append(len(slots._mapped))
    assert max(sizes) <= 2 * slots.MAX_SLOTS
    assert len({token for token, _ in slots._mapped}) <= 2


def test_a_batch_the_slot_cannot_describe_keeps_its_slot_for_good(monkeypatch):
    monkeypatch.setattr(slots, "get_worker_info", lambda: _Worker())
    monkeypatch.setattr("cola_etl.training.collate.get_worker_info", lambda: _Worker())
    monkeypatch.setattr(slots, "_ring", None)
    with slots.batch_arena(1000) as seal:
        feat = batch_buffer((10, 4), torch.float32).fill_(7)
        out = seal((feat,))  # not a dict: sent as ordinary shared memory, with no way to hand it back
    assert out == (feat,)
    ring = slots._ring
    assert all(storage is None for storage in ring.storages)  # retired: never written again
    with slots.batch_arena(1000) as seal:
        batch_buffer((10, 4), torch.float32).fill_(1)
    assert torch.equal(feat, torch.full((10, 4), 7.0))
