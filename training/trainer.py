"""A plain training loop over a ColaLoader with checkpoints that resume mid-epoch exactly (a minimal
example of the loader's resume; ``cola-etl train`` runs training/train.py).

A checkpoint holds the model, the optimiser, the step and the loader's consumed position, so a run
killed between checkpoints restarts from the last one and sees exactly the batches it had not seen.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from cola_etl.schema.errors import ConfigError

from .dataset import ColaLoader
from .metrics import ConfusionMatrix


@dataclass
class TrainReport:
    steps: int = 0
    epochs_done: int = 0
    losses: list[float] = field(default_factory=list)
    resumed_from_step: int | None = None
    miou: float = float("nan")


def _save(path: Path, payload: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, path)  # a killed run never leaves a half checkpoint


def train(loader: ColaLoader, model: nn.Module, *, epochs: int = 1, lr: float = 1e-3,
          max_steps: int | None = None, checkpoint: str | Path | None = None, checkpoint_every: int = 50,
          device: str = "cpu") -> TrainReport:
    """Train ``model`` with AdamW and cross-entropy (ignoring the loader's ignore_index).

    With ``checkpoint``, resumes from it when it exists and writes it every ``checkpoint_every``
    steps and at the end.
    """
    dataset = loader.dataset
    model.to(device)
    optimiser = torch.optim.AdamW(model.parameters(), lr=lr)
    criterion = nn.CrossEntropyLoss(ignore_index=dataset.labels.ignore_index)
    report = TrainReport()
    path = Path(checkpoint) if checkpoint is not None else None
    if path is not None and path.is_file():
        state = torch.load(path, map_location=device, weights_only=True)  # a checkpoint runs no code
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        loader.load_state_dict(state["loader"])
        report.steps = report.resumed_from_step = int(state["step"])

    def save() -> None:
        if path is not None:
            _save(path, {"model": model.state_dict(), "optimiser": optimiser.state_dict(),
                         "loader": loader.state_dict(), "step": report.steps})

    classes = dataset.num_classes if isinstance(dataset.num_classes, int) else max(dataset.num_classes)
    confusion = ConfusionMatrix(classes, dataset.labels.ignore_index)
    model.train()
    if len(dataset) == 0:
        raise ConfigError("the loader yields no batches for this rank (too few scans for pad='drop'?)")
    while dataset.epoch < epochs and (max_steps is None or report.steps < max_steps):
        for batch in loader:
            batch = {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v
                     for k, v in batch.items()}
            logits = model(batch)
            loss = criterion(logits, batch["segment"])
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            confusion.update(logits.argmax(1).detach(), batch["segment"])
            report.steps += 1
            report.losses.append(float(loss.detach()))
            if report.steps % checkpoint_every == 0:
                save()
            if max_steps is not None and report.steps >= max_steps:
                break
    report.epochs_done = dataset.epoch
    report.miou = confusion.miou()
    save()
    return report
