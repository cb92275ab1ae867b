"""A Pointcept-style dataset class that registers itself and reads a cola-etl build.

    python examples/pointcept_dataset.py BUILD

Pointcept builds datasets from configs through its ``DATASETS`` registry
(``dict(type="ColaPointceptDataset", data_root=..., split="train")``) and wraps them in a
``DistributedSampler``: the class is map-style (``len`` = scans), its ``get_data`` returns Pointcept's
keys (``coord``, ``strength``, ``segment``, ``name``) and ``__getitem__`` applies the config's
transform pipeline. Inside Pointcept (``pointcept`` importable) the class goes into Pointcept's own
registry; here, without it, into a stand-in registry of the same ``register_module`` / ``build`` shape.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from cola_etl.training import ColaMapDataset

try:  # inside Pointcept
    from pointcept.datasets.builder import DATASETS  # type: ignore[import-not-found]
except ImportError:
    class _Registry:
        """The part of Pointcept's (mmengine's) registry a dataset class uses."""

        def __init__(self) -> None:
            self.classes: dict[str, type] = {}

        def register_module(self, name: str | None = None) -> Callable[[type], type]:
            def register(cls: type) -> type:
                self.classes[name or cls.__name__] = cls
                return cls
            return register

        def build(self, cfg: dict):
            cfg = dict(cfg)
            return self.classes[cfg.pop("type")](**cfg)

    DATASETS = _Registry()


@DATASETS.register_module()
class ColaPointceptDataset(Dataset):
    """A build's scans of ``split`` (and ``datasets``), COLA-7 ``segment`` by default."""

    def __init__(self, data_root: str, split: str | Sequence[str] = "train", datasets: Sequence[str] | None = None,
                 label_set: str = "cola7", transform: Sequence[Callable[[dict], dict]] = (),
                 ignore_index: int = -1, loop: int = 1) -> None:
        splits = [split] if isinstance(split, str) else list(split)
        self.data = ColaMapDataset(data_root, datasets=datasets, splits=splits, label_set=label_set,
                                   ignore_index=ignore_index)
        self.transform = list(transform)
        self.loop = loop  # Pointcept repeats a dataset `loop` times per epoch

    def get_data_name(self, idx: int) -> str:
        dataset, sequence, frame = self.data.key(idx % len(self.data))
        return f"{dataset}-{sequence}-{frame:06d}"

    def get_data(self, idx: int) -> dict:
        sample = self.data[idx % len(self.data)]
        return {"coord": np.ascontiguousarray(sample["coord"]), "strength": np.ascontiguousarray(sample["strength"]),
                "segment": sample["segment"], "name": self.get_data_name(idx), "condition": sample["condition"]}

    def __getitem__(self, idx: int) -> dict:
        data = self.get_data(idx)
        for t in self.transform:
            data = t(data)
        return data

    def __len__(self) -> int:
        return len(self.data) * self.loop


def centre_shift(data: dict) -> dict:
    """A Pointcept-style transform (a callable on the data dict): centre the scan in x and y."""
    data["coord"] = data["coord"] - np.array([*data["coord"][:, :2].mean(0), 0], np.float32)
    return data


def collate(samples: list[dict]) -> dict:
    """Pointcept's point collate: each point key concatenated, ``offset`` the cumulative counts."""
    batch = {key: torch.from_numpy(np.concatenate([s[key] for s in samples]))
             for key in ("coord", "strength", "segment")}
    batch["offset"] = torch.from_numpy(np.cumsum([s["coord"].shape[0] for s in samples]))
    batch["name"] = [s["name"] for s in samples]
    batch["condition"] = [s["condition"] for s in samples]
    return batch


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("build")
    parser.add_argument("--split", default="train")
    args = parser.parse_args(argv)
    dataset = DATASETS.build(dict(type="ColaPointceptDataset", data_root=args.build, split=args.split,
                                  transform=[centre_shift]))
    loader = DataLoader(dataset, batch_size=2, shuffle=True, collate_fn=collate)
    batch = next(iter(loader))
    report = {"scans": len(dataset), "batch_points": int(batch["offset"][-1]),
              "names": [dataset.get_data_name(i) for i in range(min(3, len(dataset)))],
              "classes": sorted(int(c) for c in np.unique(batch["segment"].numpy()))}
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
