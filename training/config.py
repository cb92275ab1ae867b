"""The TOML config of ``cola-etl train`` (docs/training.md lists every key).

```toml
build = "data/cola"            # --data overrides
label_set = "cola7"            # fine, cola9, cola7, cola5, union, intersection, multihead
seed = 0

[train]
datasets = []                  # empty: every source with labelled points
splits = ["train", "none"]
weights = {}                   # mixing shares, e.g. {nuscenes = 2, semantickitti = 1}
one_source_per_batch = false
drop_intensity = false
augment = true
batch_size = 2
workers = 1
threads = 0                    # torch CPU threads per process; 0 = torch's default (OMP_NUM_THREADS)
cache = true                   # read the memory-mapped training cache (BUILD/training_cache, written where
                               # missing); the shards where the model needs other columns (ring) or false
cache_dir = ""                 # the cache's folder; "" = BUILD/training_cache (a URL build needs one)
steps = 1000                   # or epochs = N (steps wins where both are given); --max-steps caps it
log_every = 10
checkpoint_every = 100

[model]
preset = "small"               # paper, small, tiny, rangeview, rangeview-small
# any ModelSpec field overrides the preset: cr, voxel_size, blocks, channels, height, width

[optim]
name = "adamw"                 # adamw or sgd
lr = 0.002
weight_decay = 0.0001
momentum = 0.9                 # sgd
schedule = "cosine"            # cosine, constant or step
warmup_steps = 0
min_lr = 0.0

[val]
datasets = []                  # empty: the training sources
splits = ["val"]
every = 100                    # steps; 0 = only at the end
max_scans = 0                  # 0 = all

[finetune]
checkpoint = ""                # start from these weights
new_head = true                # re-initialise the classifier (another label set or sources)
```

Unknown sections or keys are refused with the file and key named (a typo must not train a default).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from cola_etl.schema.config_file import read_toml
from cola_etl.schema.errors import ConfigError

CONFIG_FORMAT = "cola-etl/train-config/1"


@dataclass
class TrainSection:
    datasets: list[str] = field(default_factory=list)
    splits: list[str] = field(default_factory=lambda: ["train", "none"])
    weights: dict[str, float] = field(default_factory=dict)
    one_source_per_batch: bool = False
    drop_intensity: bool = False
    augment: bool = True
    batch_size: int = 2
    workers: int = 1
    threads: int = 0
    cache: bool = True
    cache_dir: str = ""
    steps: int = 0
    epochs: int = 0
    log_every: int = 10
    checkpoint_every: int = 100


@dataclass
class OptimSection:
    name: str = "adamw"
    lr: float = 2e-3
    weight_decay: float = 1e-4
    momentum: float = 0.9
    schedule: str = "cosine"
    warmup_steps: int = 0
    min_lr: float = 0.0


@dataclass
class ValSection:
    datasets: list[str] = field(default_factory=list)
    splits: list[str] = field(default_factory=lambda: ["val"])
    every: int = 100
    max_scans: int = 0
    batch_size: int = 2


@dataclass
class FinetuneSection:
    checkpoint: str = ""
    new_head: bool = True


@dataclass
class TrainConfig:
    build: str = "data/cola"
    label_set: str = "cola7"
    seed: int = 0
    train: TrainSection = field(default_factory=TrainSection)
    model: dict[str, Any] = field(default_factory=lambda: {"preset": "small"})
    optim: OptimSection = field(default_factory=OptimSection)
    val: ValSection = field(default_factory=ValSection)
    finetune: FinetuneSection = field(default_factory=FinetuneSection)

    def to_dict(self) -> dict:
        return asdict(self)

    def to_toml(self) -> str:
        """The config as run, as TOML (written into RUN_DIR/config.toml; loads back to the same config)."""
        data = self.to_dict()
        lines = [f"# {CONFIG_FORMAT}: the config as run (command-line overrides applied)"]
        for key, value in data.items():
            if not isinstance(value, dict):
                lines.append(f"{key} = {_toml_value(value)}")
        for key, value in data.items():
            if isinstance(value, dict):
                lines += ["", f"[{key}]"] + [f"{k} = {_toml_value(v)}" for k, v in value.items()]
        return "\n".join(lines) + "\n"

    @property
    def spec_overrides(self) -> dict:
        return {k: v for k, v in self.model.items() if k != "preset"}

    @property
    def preset(self) -> str:
        return str(self.model.get("preset", "small"))


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ("nan" if math.isnan(value) else
                                                         ("inf" if value > 0 else "-inf"))
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise ConfigError(f"cannot write {value!r} into a TOML config")


def _toml_key(key: str) -> str:
    return key if key.replace("_", "").replace("-", "").isalnum() else _toml_value(key)


def _section(cls, data: Any, where: str, name: str):
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: [{name}] must be a table")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(f"{where}: [{name}] has unknown keys {unknown}; known: {', '.join(known)}")
    default = cls()
    out = {}
    for key, value in data.items():
        expected = type(getattr(default, key))
        if expected is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, expected) or (expected is int and isinstance(value, bool)):
            raise ConfigError(f"{where}: [{name}] {key} = {value!r} is not a {expected.__name__}")
        if expected is list and not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{where}: [{name}] {key} must be a list of names")
        if expected is dict:
            try:
                value = {str(k): float(v) for k, v in value.items()}
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"{where}: [{name}] {key} must map names to numbers") from exc
        out[key] = value
    return cls(**out)


def parse_config(data: Mapping, where: str = "config") -> TrainConfig:
    """A TrainConfig from parsed TOML, every key checked."""
    top = {f.name: f for f in fields(TrainConfig)}
    unknown = sorted(set(data) - set(top))
    if unknown:
        raise ConfigError(f"{where}: unknown keys or sections {unknown}; known: {', '.join(top)}")
    config = TrainConfig()
    for key in ("build", "label_set"):
        if key in data:
            if not isinstance(data[key], str):
                raise ConfigError(f"{where}: {key} must be a string")
            setattr(config, key, data[key])
    if "seed" in data:
        if not isinstance(data["seed"], int) or isinstance(data["seed"], bool):
            raise ConfigError(f"{where}: seed must be an integer")
        config.seed = data["seed"]
    for name, cls in (("train", TrainSection), ("optim", OptimSection), ("val", ValSection),
                      ("finetune", FinetuneSection)):
        if name in data:
            setattr(config, name, _section(cls, data[name], where, name))
    if "model" in data:
        if not isinstance(data["model"], Mapping):
            raise ConfigError(f"{where}: [model] must be a table")
        config.model = {"preset": "small", **dict(data["model"])}
    check(config, where)
    return config


def check(config: TrainConfig, where: str = "config") -> None:
    """Values that would fail later, refused now with the key named."""
    from .models import resolve_spec

    t, o = config.train, config.optim
    resolve_spec(config.preset, config.spec_overrides)  # unknown preset / key
    if t.batch_size < 1 or t.workers < 0 or t.threads < 0 or t.steps < 0 or t.epochs < 0:
        raise ConfigError(f"{where}: [train] batch_size >= 1, workers >= 0, threads >= 0, steps >= 0 and "
                          "epochs >= 0")
    if t.log_every < 1 or t.checkpoint_every < 1:
        raise ConfigError(f"{where}: [train] log_every and checkpoint_every must be at least 1")
    if o.name not in ("adamw", "sgd"):
        raise ConfigError(f"{where}: [optim] name {o.name!r} is not adamw or sgd")
    if o.schedule not in ("cosine", "constant", "step"):
        raise ConfigError(f"{where}: [optim] schedule {o.schedule!r} is not cosine, constant or step")
    if not o.lr > 0:
        raise ConfigError(f"{where}: [optim] lr must be positive")
    if config.val.every < 0 or config.val.max_scans < 0 or config.val.batch_size < 1:
        raise ConfigError(f"{where}: [val] every >= 0, max_scans >= 0 and batch_size >= 1")
    bad = [k for k, v in t.weights.items() if not v >= 0]
    if bad:
        raise ConfigError(f"{where}: [train] weights of {bad} must be >= 0")


def load_config(path: str | Path) -> TrainConfig:
    return parse_config(read_toml(path, "training config", "configs/train/smoke.toml"), str(path))
