"""The paper's networks on the loader's batches: SRU-Net (sparse voxels) and a range-view CNN (the ring).

Both take a Pointcept batch (``feat`` (N, 4) x, y, z, intensity, ``coord``, ``offset``; ``ring`` for the
range view; ``head`` for the multihead label set) and return logits for every original point: SRU-Net
voxelises inside ``forward`` and reads each point's voxel logits through the voxelisation's inverse
index; the range view reads each point's pixel. Evaluation is therefore always on points, never voxels.

SRU-Net is a MinkUNet-style sparse residual U-Net as the COLA authors train it (spvnas'
``minkunet.py``): channels ``[32, 32, 64, 128, 256, 256, 128, 96, 96] x cr``, a stem of two
submanifold 3x3x3 convolutions, 4 encoder stages (2x2x2 stride-2 convolution, then ``blocks`` residual
blocks), 4 decoder stages (2x2x2 transposed convolution, concatenation with the encoder skip, then
``blocks`` residual blocks) and a linear head.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields

import torch
from torch import nn

from cola_etl.schema.errors import ConfigError

from .sparse import Level, SparseConv3d, SparseTensor, check_extent

# Logits of classes a head does not have (multihead with heads of different sizes).
MISSING_CLASS_LOGIT = -1e4
SRUNET_CHANNELS = (32, 32, 64, 128, 256, 256, 128, 96, 96)


def batch_ids(offset: torch.Tensor) -> torch.Tensor:
    """The scan id of every point from cumulative ``offset``."""
    counts = torch.diff(offset, prepend=offset.new_zeros(1))
    return torch.repeat_interleave(torch.arange(offset.numel(), device=offset.device), counts)


@dataclass(frozen=True)
class ModelSpec:
    """What builds a model (stored in every checkpoint). ``name``: srunet or rangeview."""

    name: str = "srunet"
    cr: float = 0.5  # SRU-Net width multiplier
    voxel_size: float = 0.10  # SRU-Net voxel edge, m
    blocks: int = 1  # SRU-Net residual blocks per stage
    channels: int = 16  # range view: base channels (c, 2c, 4c, 8c)
    height: int = 64  # range view: rows (rings above are folded in)
    width: int = 1024  # range view: azimuth columns
    in_channels: int = 4  # x, y, z, intensity (0 with drop_intensity)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping) -> ModelSpec:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"[model] keys {unknown} unknown; known: {', '.join(sorted(known))}")
        return cls(**dict(data))


PRESETS: dict[str, ModelSpec] = {
    "paper": ModelSpec("srunet", cr=1.0, voxel_size=0.05, blocks=2),  # the COLA paper's SRU-Net
    "small": ModelSpec("srunet", cr=0.5, voxel_size=0.10, blocks=1),  # a CPU-sized SRU-Net
    "tiny": ModelSpec("srunet", cr=0.25, voxel_size=0.20, blocks=1),  # tests and smoke runs
    "rangeview": ModelSpec("rangeview", channels=16, height=64, width=1024),
    "rangeview-small": ModelSpec("rangeview", channels=8, height=64, width=512),
}


class MultiHead(nn.Module):
    """One linear classifier, or one per source (multihead label set: each scan scored by its head;
    the classes a smaller head lacks get a very low logit so that argmax and cross-entropy ignore them)."""

    def __init__(self, width: int, num_classes: int | Sequence[int]) -> None:
        super().__init__()
        self.classes = (int(num_classes),) if isinstance(num_classes, int) else tuple(int(n) for n in num_classes)
        self.heads = nn.ModuleList(nn.Linear(width, n) for n in self.classes)

    def forward(self, z: torch.Tensor, point_head: torch.Tensor | None) -> torch.Tensor:
        if len(self.heads) == 1:
            return self.heads[0](z)
        logits = z.new_full((z.shape[0], max(self.classes)), MISSING_CLASS_LOGIT)
        for k, head in enumerate(self.heads):
            rows = torch.nonzero(point_head == k).squeeze(1)
            # every head takes part in every step's graph (DDP needs each parameter used)
            logits[rows, : self.classes[k]] = head(z[rows])
        return logits


def _point_heads(batch: Mapping, scan: torch.Tensor) -> torch.Tensor | None:
    head = batch.get("head")
    return None if head is None else head.to(scan.device)[scan]


# ---------------------------------------------------------------------------------------- SRU-Net


class _ConvBNReLU(nn.Module):
    def __init__(self, cin: int, cout: int, kind: str = "sub", kernel: int = 3, relu: bool = True) -> None:
        super().__init__()
        self.conv = SparseConv3d(cin, cout, kind, kernel)
        self.bn = nn.BatchNorm1d(cout)
        self.relu = relu

    def forward(self, x: SparseTensor, target: Level | None = None) -> SparseTensor:
        y = self.conv(x, target)
        f = self.bn(y.feats)
        return y.replace(torch.relu(f) if self.relu else f)


class _Residual(nn.Module):
    """Two submanifold 3x3x3 convolutions plus a shortcut (1x1 + BN where the width changes)."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.a = _ConvBNReLU(cin, cout)
        self.b = _ConvBNReLU(cout, cout, relu=False)
        self.short = None if cin == cout else _ConvBNReLU(cin, cout, kernel=1, relu=False)

    def forward(self, x: SparseTensor) -> SparseTensor:
        skip = x.feats if self.short is None else self.short(x).feats
        return x.replace(torch.relu(self.b(self.a(x)).feats + skip))


class SRUNet(nn.Module):
    """SRU-Net (see the module docstring); ``voxel_size`` m, width ``cr``, ``blocks`` per stage."""

    def __init__(self, num_classes: int | Sequence[int], spec: ModelSpec) -> None:
        super().__init__()
        self.spec = spec
        cs = [max(1, int(round(c * spec.cr))) for c in SRUNET_CHANNELS]
        self.stem = nn.ModuleList([_ConvBNReLU(spec.in_channels, cs[0]), _ConvBNReLU(cs[0], cs[0])])

        def blocks(cin: int, cout: int) -> nn.ModuleList:
            return nn.ModuleList([_Residual(cin, cout)] + [_Residual(cout, cout) for _ in range(spec.blocks - 1)])

        self.down = nn.ModuleList(_ConvBNReLU(cs[i], cs[i], "down") for i in range(4))
        self.enc = nn.ModuleList(blocks(cs[i], cs[i + 1]) for i in range(4))
        self.up = nn.ModuleList(_ConvBNReLU(cs[4 + i], cs[5 + i], "up") for i in range(4))
        self.dec = nn.ModuleList(blocks(cs[5 + i] + cs[3 - i], cs[5 + i]) for i in range(4))
        self.head = MultiHead(cs[8], num_classes)

    def voxelise(self, batch: Mapping) -> tuple[SparseTensor, torch.Tensor, torch.Tensor]:
        """(voxel features: the mean of their points' features, point -> voxel inverse, point scan ids)."""
        feat, coord, offset = batch["feat"], batch["coord"], batch["offset"]
        scan = batch_ids(offset.to(coord.device))
        cell = torch.floor(coord / self.spec.voxel_size).long()
        if cell.numel():
            cell = cell - cell.min(0).values
        rows = torch.cat([scan[:, None], cell], 1)
        check_extent(rows, f"SRU-Net at {self.spec.voxel_size} m voxels")
        from .sparse import pack

        unique, inverse = torch.unique(pack(rows), return_inverse=True)
        coords = torch.empty((unique.numel(), 4), dtype=torch.long, device=coord.device)
        coords[inverse] = rows
        sums = feat.new_zeros((unique.numel(), feat.shape[1])).index_add_(0, inverse, feat.contiguous())
        count = torch.bincount(inverse, minlength=unique.numel()).clamp(min=1).unsqueeze(1).to(feat.dtype)
        return SparseTensor(sums / count, Level(coords, 1)), inverse, scan

    def forward(self, batch: Mapping) -> torch.Tensor:
        x, inverse, scan = self.voxelise(batch)
        for layer in self.stem:
            x = layer(x)
        skips = [x]
        for down, stage in zip(self.down, self.enc, strict=True):
            x = down(x)
            for block in stage:
                x = block(x)
            skips.append(x)
        for i, (up, stage) in enumerate(zip(self.up, self.dec, strict=True)):
            skip = skips[3 - i]
            x = up(x, target=skip.level)
            x = skip.replace(torch.cat([x.feats, skip.feats], 1))
            for block in stage:
                x = block(x)
        return self.head(x.feats[inverse], _point_heads(batch, scan))


# ------------------------------------------------------------------------------------- range view


class RingError(ConfigError):
    """A range-view model was given a source whose scans carry no ring (``ring_method none``)."""

    def __init__(self, sources: Sequence[str]) -> None:
        self.sources = list(sources)
        super().__init__(f"the range-view model projects scans by their ring, and {', '.join(sources)} "
                         "stores none (ring_method none): leave it out, or train SRU-Net (model srunet)")


def _conv2d(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _Residual2d(nn.Module):
    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.a = _conv2d(cin, cout)
        self.b = nn.Sequential(nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout))
        self.short = nn.Identity() if cin == cout else nn.Conv2d(cin, cout, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.b(self.a(x)) + self.short(x))


class RangeNet(nn.Module):
    """A RangeNet++-style model: each scan projected to a ``height`` x ``width`` image (rows = the stored
    ring, top beam first; columns = azimuth), input channels (range, x, y, z, intensity, valid), a small
    2D U-Net (stem, 3 x (2x2 pooling + residual block), channels c, 2c, 4c, 8c; bilinear up-sampling with
    skips); every point reads the logits of its pixel (the nearest point of a pixel wins the pixel)."""

    def __init__(self, num_classes: int | Sequence[int], spec: ModelSpec) -> None:
        super().__init__()
        self.spec = spec
        c = spec.channels
        widths = [c, 2 * c, 4 * c, 8 * c]
        self.stem = nn.Sequential(_conv2d(spec.in_channels + 2, c), _Residual2d(c, c))
        self.enc = nn.ModuleList(_Residual2d(widths[i], widths[i + 1]) for i in range(3))
        self.dec = nn.ModuleList(_Residual2d(widths[3 - i] + widths[2 - i], widths[2 - i]) for i in range(3))
        self.head = MultiHead(c, num_classes)

    def project(self, batch: Mapping) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(images (B, C, H, W), each point's flat pixel index over the batch, point scan ids)."""
        if "ring" not in batch:
            raise ConfigError("the range-view model needs the ring column: ColaDataset(columns=['ring'])")
        feat, coord, offset = batch["feat"], batch["coord"], batch["offset"]
        device = coord.device
        scan = batch_ids(offset.to(device))
        n_scans, h, w = offset.numel(), self.spec.height, self.spec.width
        ring = batch["ring"].to(device).long().clamp(min=0)  # -1 (unknown) reads the top row
        # rows: the ring; a sensor with more rings than rows (multi-lidar rigs) is folded in proportionally
        rings = torch.zeros(n_scans, dtype=torch.long, device=device).scatter_reduce(
            0, scan, ring + 1, reduce="amax")
        per_scan = rings.clamp(min=h)[scan]
        row = torch.div(ring * h, per_scan, rounding_mode="floor").clamp_(0, h - 1)
        azimuth = torch.atan2(coord[:, 1], coord[:, 0])  # counter-clockwise from +x
        col = ((0.5 * (1.0 - azimuth / torch.pi)) * w).long().clamp_(0, w - 1)
        pixel = (scan * h + row) * w + col
        distance = coord.norm(dim=1)
        # the nearest point of a pixel fills it: min distance per pixel, then the first point that has it
        nearest = torch.full((n_scans * h * w,), float("inf"), device=device, dtype=distance.dtype)
        nearest.scatter_reduce_(0, pixel, distance, reduce="amin")
        winner = torch.nonzero(distance == nearest[pixel]).squeeze(1)
        channels = torch.cat([distance[:, None], feat, torch.ones_like(distance)[:, None]], 1)
        image = feat.new_zeros((n_scans * h * w, channels.shape[1]))
        image[pixel[winner]] = channels[winner]
        image = image.view(n_scans, h, w, -1).permute(0, 3, 1, 2).contiguous()
        return image, pixel, scan

    def forward(self, batch: Mapping) -> torch.Tensor:
        image, pixel, scan = self.project(batch)
        x = self.stem(image)
        skips = [x]
        for stage in self.enc:
            x = stage(nn.functional.max_pool2d(x, 2, ceil_mode=True))
            skips.append(x)
        for i, stage in enumerate(self.dec):
            skip = skips[2 - i]
            x = nn.functional.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = stage(torch.cat([x, skip], 1))
        z = x.permute(0, 2, 3, 1).reshape(-1, x.shape[1])[pixel]
        return self.head(z, _point_heads(batch, scan))


def build_model(spec: ModelSpec, num_classes: int | Sequence[int]) -> nn.Module:
    if spec.name == "srunet":
        return SRUNet(num_classes, spec)
    if spec.name == "rangeview":
        return RangeNet(num_classes, spec)
    raise ConfigError(f"model {spec.name!r} is not srunet or rangeview")


def resolve_spec(preset: str | None, overrides: Mapping | None = None) -> ModelSpec:
    """A preset's spec with ``overrides`` (any ModelSpec field) applied."""
    base = PRESETS.get(preset or "small")
    if base is None:
        raise ConfigError(f"model preset {preset!r} is not one of {', '.join(PRESETS)}")
    return ModelSpec.from_dict({**base.to_dict(), **dict(overrides or {})})


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
