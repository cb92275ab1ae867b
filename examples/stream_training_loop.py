"""Stream a cola-etl build into your own training loop, with an exact resume.

    python examples/stream_training_loop.py BUILD [--steps 20] [--workers 2] [--ckpt run.pt]

A per-point linear classifier on (x, y, z, intensity) stands in for your model. The loader's position
goes into the checkpoint beside the model's weights: a run restarted with the same ``--ckpt`` continues
with exactly the batches an uninterrupted run would have seen next, whatever ``--workers`` is.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from cola_etl.training import ColaDataset, Compose, GridSample, RandomRotateZ


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("build")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--workers", type=int, default=0)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--ckpt", type=Path, default=None)
    args = parser.parse_args(argv)

    dataset = ColaDataset(args.build, label_set="cola7", batch_size=args.batch_size, seed=0,
                          transforms=Compose([RandomRotateZ(), GridSample(0.2)]))
    loader = dataset.loader(num_workers=args.workers)  # a DataLoader that records what you took
    model = torch.nn.Linear(4, dataset.num_classes)
    optimiser = torch.optim.SGD(model.parameters(), lr=0.1)
    loss_fn = torch.nn.CrossEntropyLoss(ignore_index=255)
    step = 0
    if args.ckpt is not None and args.ckpt.is_file():
        state = torch.load(args.ckpt, weights_only=True)
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        loader.load_state_dict(json.loads(state["loader"]))
        step = state["step"]
    seen = []
    while step < args.steps:
        for batch in loader:  # continues the epoch where the last run stopped, then the next epoch
            logits = model(batch["feat"])
            loss = loss_fn(logits, batch["segment"])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            seen.append([[c, s, int(f)] for c, s, f in zip(batch["condition"], batch["sequence"],
                                                           batch["frame"], strict=True)])
            step += 1
            if step >= args.steps:
                break
    if args.ckpt is not None:
        torch.save({"model": model.state_dict(), "optimiser": optimiser.state_dict(), "step": step,
                    "loader": json.dumps(loader.state_dict())}, args.ckpt)
    report = {"steps": step, "loss": loss.item(), "batches": seen}
    print(json.dumps({"steps": step, "loss": round(loss.item(), 4), "epoch": loader.state_dict()["epoch"]}))
    return report


if __name__ == "__main__":
    main()
