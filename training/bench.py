"""The loader's benchmark case for ``cola-etl bench`` (pipeline/bench.py calls :func:`case_loader`).

Contender: ColaDataset reading every scan of a SemanticKITTI build in shuffled order on one core
(no worker processes), each as a Pointcept batch of torch tensors with COLA-7 labels. Baseline: the
same scans read from the raw ``.bin`` / ``.label`` files with numpy (``np.fromfile``, the lower 16
bits, a lookup table into COLA-7, the same tensors), the way a per-dataset loader does it.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from cola_etl.schema.labels import load_label_map

from .dataset import ColaDataset, ColaLoader
from .transforms import Compose, RandomFlip, RandomJitter, RandomRotateZ, RandomScale


def raw_numpy_reader(src: Path, keys: list[tuple[str, int]]) -> Callable[[], int]:
    """One pass over ``keys`` read from the SemanticKITTI tree at ``src`` with numpy."""
    offset, lut, _ = load_label_map("semantickitti").table("cola7")
    lut64 = lut.astype(np.int64)

    def run() -> int:
        n = 0
        for sequence, frame in keys:
            folder = src / "sequences" / sequence
            points = np.fromfile(folder / "velodyne" / f"{frame:06d}.bin", dtype="<f4").reshape(-1, 4)
            label = np.fromfile(folder / "labels" / f"{frame:06d}.label", dtype="<u4") & 0xFFFF
            coord = torch.from_numpy(np.ascontiguousarray(points[:, :3]))
            strength = torch.from_numpy(np.ascontiguousarray(points[:, 3:]))
            segment = torch.from_numpy(np.take(lut64, label.astype(np.int64) - offset))
            n += coord.shape[0] + strength.shape[0] + segment.shape[0]
        return n

    return run


def loader_modes(build: Path, samples: int, interleaved: Callable) -> dict[str, float]:
    """Scans/s of batches of 4 (untransformed, and rotate + scale + flip + jitter) with 0, 1 and 2
    workers. Workers are persistent and warmed by one epoch first: start-up is paid once per job, the
    steady rate is what a training run sees. ``samples`` scans an epoch."""
    augment = Compose([RandomRotateZ(), RandomScale(), RandomFlip(), RandomJitter()])
    cases, loaders = {}, []
    for name, transforms in (("plain", None), ("augmented", augment)):
        for workers in (0, 1, 2):
            dataset = ColaDataset(build, batch_size=4, samples_per_epoch=samples, transforms=transforms)
            extra = {"persistent_workers": True, "prefetch_factor": 4} if workers else {}
            loader = ColaLoader(dataset, num_workers=workers, **extra)
            loaders.append(loader)

            def run(dataset=dataset, loader=loader) -> None:
                dataset.set_epoch(0)
                for batch in loader:
                    batch["feat"].sum()  # touch the batch as a training step would

            run()  # warm: workers started, files opened
            cases[f"{name}, {workers} workers"] = run
    try:
        return {name: samples / seconds for name, seconds in interleaved(cases).items()}
    finally:
        for loader in loaders:  # shut persistent workers down
            del loader.loader


def case_loader(work: Path, n_scans: int, interleaved: Callable, result_type: type):
    """Scans per second of ColaDataset vs raw numpy reads, one core, medians of interleaved runs."""
    from cola_etl.pipeline.convert import convert

    src = Path(work) / "kitti"
    out = Path(work) / "loader-build"
    if not (out / "manifests" / "semantickitti.json").is_file():
        convert("semantickitti", src, out)
    dataset = ColaDataset(out, batch_size=1, seed=0)
    order = dataset.order.plan(0).indices
    keys = [(str(dataset.index.sequence[i]), int(dataset.index.frame[i])) for i in order]
    raw = raw_numpy_reader(src, keys)

    def contender() -> None:
        dataset.set_epoch(0)
        for _ in dataset:
            pass

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        medians = interleaved({"ColaDataset": contender, "raw numpy": raw})
        modes = loader_modes(out, samples=max(80, 4 * n_scans), interleaved=interleaved)
    finally:
        torch.set_num_threads(threads)
    scans = len(keys)
    rate = {name: scans / seconds for name, seconds in medians.items()}
    ratio = rate["ColaDataset"] / rate["raw numpy"]
    points = float(dataset.index.n_points.mean())
    workers = modes["plain, 2 workers"] / modes["plain, 1 workers"]
    return result_type(
        "loader", f"scans/s on one core ({points:,.0f}-point scans, COLA-7, shuffled)",
        rate["ColaDataset"], {"raw numpy .bin/.label": rate["raw numpy"]},
        {"vs_raw_numpy": ratio, "2_vs_1_workers": workers},
        ">= 1.0x raw numpy and > 300 scans/s a core; 2 workers >= 1.7x one",
        ratio >= 1.0 and rate["ColaDataset"] > 300 and workers >= 1.7,
        notes="the Parquet read decodes LZ4 pages; the raw baseline reads uncompressed files from the "
              "page cache, so on one core it is bounded by memory copies only",
        details={"scans": scans, "median_s": medians, "batch_4_scans_per_s": modes})
