"""A small pure-torch point/voxel segmentation net: per-point MLP + voxel-pooled context.

Enough to check that a build trains end to end (and a baseline), not a research model. It takes a
Pointcept-style batch (``feat``, ``coord``, ``offset``; ``head`` for multihead) and returns per-point
logits. Voxels are formed per scan from ``coord`` at ``voxel_size`` (no grid sampling needed).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

# Logits of classes a head does not have (multihead with heads of different sizes).
MISSING_CLASS_LOGIT = -1e4


def _mlp(*widths: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:], strict=True):
        layers += [nn.Linear(a, b), nn.LayerNorm(b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


def batch_ids(offset: torch.Tensor) -> torch.Tensor:
    """The scan id of every point from cumulative ``offset``."""
    counts = torch.diff(offset, prepend=offset.new_zeros(1))
    return torch.repeat_interleave(torch.arange(offset.numel(), device=offset.device), counts)


class PointVoxelNet(nn.Module):
    """Point MLP -> mean-pool per voxel -> voxel MLP -> back to points -> classifier.

    ``num_classes`` is an int, or one int per head for the multihead label set (each scan is scored
    by its own head; classes a head lacks get a very low logit).
    """

    def __init__(self, num_classes: int | Sequence[int], in_channels: int = 4, width: int = 64,
                 voxel_size: float = 0.5) -> None:
        super().__init__()
        self.voxel_size = voxel_size
        self.point = _mlp(in_channels, width, width)
        self.voxel = _mlp(width, width, width)
        self.fuse = _mlp(2 * width, width)
        self.heads_classes = (num_classes,) if isinstance(num_classes, int) else tuple(num_classes)
        self.heads = nn.ModuleList(nn.Linear(width, n) for n in self.heads_classes)

    def forward(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        feat, coord, offset = batch["feat"], batch["coord"], batch["offset"]
        scan = batch_ids(offset)
        cell = torch.floor(coord / self.voxel_size).long()
        cell = cell - cell.min(0).values if cell.numel() else cell
        dims = cell.max(0).values + 1 if cell.numel() else torch.ones(3, dtype=torch.long)
        # One int64 key per (scan, cell): a 1-D unique is much faster than unique(dim=0).
        key = ((scan * dims[0] + cell[:, 0]) * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
        _, inverse = torch.unique(key, return_inverse=True)
        n_voxels = int(inverse.max()) + 1 if inverse.numel() else 0
        h = self.point(feat)
        pooled = h.new_zeros(n_voxels, h.shape[1]).index_add_(0, inverse, h)
        count = torch.bincount(inverse, minlength=n_voxels).clamp(min=1).unsqueeze(1)
        context = self.voxel(pooled / count)[inverse]
        z = self.fuse(torch.cat([h, context], dim=1))
        if len(self.heads) == 1:
            return self.heads[0](z)
        width = max(self.heads_classes)
        logits = z.new_full((z.shape[0], width), MISSING_CLASS_LOGIT)
        point_head = batch["head"].to(z.device)[scan]
        for k, head in enumerate(self.heads):
            rows = point_head == k
            if rows.any():
                logits[rows, : self.heads_classes[k]] = head(z[rows])
        return logits
