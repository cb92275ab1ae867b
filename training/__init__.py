"""Training: stream cola-etl shards into PyTorch (needs the ``torch`` extra)."""

from cola_etl.schema.errors import MissingDependencyError

try:
    import torch  # noqa: F401
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise MissingDependencyError("torch", "torch", "cola_etl.training") from exc

from .collate import collate_mmdet3d, collate_pointcept
from .dataset import ColaDataset, ColaLoader, ColaMapDataset
from .sampler import EpochOrder
from .transforms import (
    Compose,
    DropIntensity,
    FusedAugment,
    GridSample,
    RandomFlip,
    RandomJitter,
    RandomRotateZ,
    RandomScale,
    RangeCrop,
    SensorEmulation,
)

__all__ = [
    "ColaDataset", "ColaLoader", "ColaMapDataset", "EpochOrder", "collate_pointcept", "collate_mmdet3d", "Compose",
    "DropIntensity", "FusedAugment", "GridSample", "RandomFlip", "RandomJitter", "RandomRotateZ", "RandomScale",
    "RangeCrop", "SensorEmulation",
]
