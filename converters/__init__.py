"""Dataset converters: one module per dataset, each only READS its native layout (see base.py)."""

from __future__ import annotations

import importlib
from types import ModuleType

from cola_etl.schema.errors import ConfigError

# name -> module; adding a dataset is one module, one label map file and one line here.
REGISTRY: dict[str, str] = {
    "semantickitti": "cola_etl.converters.semantickitti",
    "semanticposs": "cola_etl.converters.semanticposs",
    "nuscenes": "cola_etl.converters.nuscenes",
    "kitti360": "cola_etl.converters.kitti360",
    "parisluco3d": "cola_etl.converters.parisluco3d",
    "pandaset": "cola_etl.converters.pandaset",
    "mcap": "cola_etl.converters.mcap",
    "las": "cola_etl.converters.las",
    "waymo": "cola_etl.converters.waymo",
}


def available() -> list[str]:
    return sorted(REGISTRY)


def get_converter(name: str) -> ModuleType:
    if name not in REGISTRY:
        raise ConfigError(f"no converter named {name!r}; available: {', '.join(available())}")
    return importlib.import_module(REGISTRY[name])
