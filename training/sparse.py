"""A sparse 3D convolution in plain PyTorch (no compiled dependency), fast enough for SRU-Net on a CPU.

Voxels are rows of ``coords`` (N, 4) int64 = (batch, x, y, z) at some stride of the voxel grid and
``feats`` (N, C). Each (batch, x, y, z) is packed into one int64 key (9 + 3 x 18 bits); the keys of a
level are sorted once and every kernel offset's neighbours are found with one ``torch.searchsorted``
(``torch.unique(dim=0)`` on rows is ~25x slower than on a packed key; offset -d's pairs are offset
d's swapped, so only half the offsets are looked up). A kernel map is, per offset,
the pairs (input row, output row); maps are built once per stride and cached on the level, so the
two convolutions of a residual block and the decoder reuse the encoder's maps.

The convolution itself is, per offset, gather (``index_select``: 1.5x faster than ``feats[rows]``,
measured) -> matmul, the products summed into their output rows by one CSR matmul (up to 32
channels) or ``index_add_`` per offset (wider), inside one
``autograd.Function`` that saves only (features, weight) and re-gathers in backward (plain autograd
keeps every gathered copy: twice the memory). The conventions match ``torch.nn.functional.conv3d``
(cross-correlation): a submanifold 3x3x3 convolution is ``conv3d(padding=1)`` read at the active
voxels; the stride-2 2x2x2 convolution is ``conv3d(stride=2)`` at the parents (``floor(c / 2)``), the
child's parity being the kernel offset; the transposed convolution is its inverse map
(``conv_transpose3d(stride=2)`` read at the children). tests/test_sparse.py checks all three against
the dense functions and with gradcheck.
"""

from __future__ import annotations

import itertools
import math
import warnings
from dataclasses import dataclass, field

import torch
from torch import nn

from cola_etl.schema.errors import ConfigError

COORD_BITS = 18  # per axis: 262,142 cells (13 km at 0.05 m)
BATCH_BITS = 63 - 3 * COORD_BITS  # 9: up to 512 scans a batch
MAX_COORD = (1 << COORD_BITS) - 2  # coordinates are stored +1 so that a neighbour at -1 packs to 0


def pack(coords: torch.Tensor) -> torch.Tensor:
    """(N, 4) (batch, x, y, z) -> (N,) int64 keys, order-preserving in (batch, x, y, z); x, y, z may
    be -1 .. MAX_COORD (a neighbour query one cell outside the grid packs to a key no voxel has)."""
    c = coords.long()
    key = c[:, 0]
    for axis in (1, 2, 3):
        key = (key << COORD_BITS) | (c[:, axis] + 1)
    return key


def check_extent(coords: torch.Tensor, where: str = "voxel grid") -> None:
    if coords.numel() == 0:
        return
    if int(coords[:, 1:].min()) < 0 or int(coords[:, 1:].max()) > MAX_COORD - 1:
        raise ConfigError(f"{where}: voxel coordinates span {int(coords[:, 1:].max())} cells, more than the "
                          f"{MAX_COORD - 1} one key holds per axis (use a larger voxel size or crop the range)")
    if int(coords[:, 0].max()) >= 1 << BATCH_BITS:
        raise ConfigError(f"{where}: {int(coords[:, 0].max()) + 1} scans in one batch, at most {1 << BATCH_BITS}")


@dataclass
class KernelMap:
    """Per kernel offset k, input rows ``inputs[k]`` contribute to output rows ``outputs[k]``."""

    inputs: list[torch.Tensor]
    outputs: list[torch.Tensor]
    n_out: int
    identity: int = -1  # the offset whose map is every row onto itself (submanifold centre), -1 if none
    _cache: dict = field(default_factory=dict, repr=False)

    def flat(self) -> tuple[list[tuple[int, int, int]], torch.Tensor, torch.Tensor]:
        """The non-identity offsets' pairs end to end: ([(k, start, end)], input rows, output rows)."""
        if "flat" not in self._cache:
            spans, start, ins, outs = [], 0, [], []
            for k, (rows_in, rows_out) in enumerate(zip(self.inputs, self.outputs, strict=True)):
                if k != self.identity and rows_in.numel():
                    spans.append((k, start, start + rows_in.numel()))
                    start += rows_in.numel()
                    ins.append(rows_in)
                    outs.append(rows_out)
            device = self.inputs[0].device if self.inputs else None
            empty = torch.empty(0, dtype=torch.long, device=device)
            self._cache["flat"] = (spans, torch.cat(ins) if ins else empty, torch.cat(outs) if outs else empty)
        return self._cache["flat"]

    def summation(self, side: str, n: int, like: torch.Tensor) -> torch.Tensor:
        """The (n, pairs) 0/1 CSR matrix that sums the pairs' rows into their ``side`` ("out" or "in")
        row: a scatter-add as a sparse-dense matmul, which writes each row once instead of once a pair
        (3-5x faster than ``index_add_`` at 16-32 channels on one CPU thread, measured; no atomics)."""
        key = (side, n, like.dtype, like.device)
        if key not in self._cache:
            _, rows_in, rows_out = self.flat()
            rows = rows_out if side == "out" else rows_in
            small = rows.numel() < 2**31 and n < 2**31  # int32 indices: 1.7x faster than int64 at 16 channels
            index = torch.int32 if small else torch.long
            crow = torch.zeros(n + 1, dtype=torch.long, device=rows.device)
            crow[1:] = torch.cumsum(torch.bincount(rows, minlength=n), 0)
            # The pairs grouped by row without a sort: an offset's rows are distinct (a voxel has one
            # neighbour per offset), so each offset in turn takes the next free slot of its rows.
            spans, free = self.flat()[0], crow[:-1].clone()
            column = torch.empty_like(rows)
            for _, start, end in spans:
                at = free[rows[start:end]]
                column[at] = torch.arange(start, end, device=rows.device)
                free[rows[start:end]] = at + 1
            if not torch.equal(free, crow[1:]):  # rows repeated within an offset: group them by sorting
                column = torch.argsort(rows, stable=True)
            with warnings.catch_warnings():  # "CSR support is in beta": the matmul here is long-standing
                warnings.filterwarnings("ignore", "Sparse CSR tensor support is in beta", UserWarning)
                self._cache[key] = torch.sparse_csr_tensor(
                    crow.to(index), column.to(index),
                    torch.ones(rows.numel(), dtype=like.dtype, device=like.device), size=(n, rows.numel()),
                    check_invariants=False)
        return self._cache[key]


@dataclass
class Level:
    """The active voxels at one stride: coordinates, their sorted keys and the cached kernel maps."""

    coords: torch.Tensor  # (N, 4) int64
    stride: int
    maps: dict = field(default_factory=dict)
    coarser: Level | None = None
    _sorted: tuple[torch.Tensor, torch.Tensor] | None = None

    @property
    def n(self) -> int:
        return self.coords.shape[0]

    def sorted_keys(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self._sorted is None:
            keys, order = torch.sort(pack(self.coords))
            self._sorted = (keys, order)
        return self._sorted

    def lookup(self, q: torch.Tensor, at: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows of the packed ``q`` keys present in this level: (query rows, level rows). ``at``: the
        keys' insertion points if known (else one ``searchsorted``); see :meth:`_search`."""
        rows, level_rows, _, _ = self._search(q, at)
        return rows, level_rows

    def _search(self, q: torch.Tensor, at: torch.Tensor | None = None):
        """(query rows, level rows, insertion points, found) of ``q`` in the sorted keys."""
        keys, order = self.sorted_keys()
        if keys.numel() == 0:
            empty = torch.empty(0, dtype=torch.long, device=q.device)
            return empty, empty, torch.zeros_like(q), torch.zeros_like(q, dtype=torch.bool)
        if at is None:
            at = torch.searchsorted(keys, q)
        found = keys[at.clamp(max=keys.numel() - 1)] == q
        rows = torch.nonzero(found).squeeze(1)
        return rows, order[at[rows]], at, found

    def submanifold_map(self, kernel: int = 3) -> KernelMap:
        """Output = input voxels; offset (dx, dy, dz) in -r..r, in conv3d's weight order (x, y, z)."""
        key = ("sub", kernel)
        if key not in self.maps:
            r = kernel // 2
            inputs, outputs, identity = [], [], -1
            everyone = torch.arange(self.n, device=self.coords.device)
            # The stored coordinate + 1 lies in 1..MAX_COORD, so a neighbour's key is the voxel's key plus
            # the offset's packed delta (no field over- or underflows): one add per offset, no re-pack.
            base = pack(self.coords)
            offsets = list(itertools.product(range(-r, r + 1), repeat=3))
            at = found = None  # the previous offset's insertion points in its (dx, dy) column
            for k, (dx, dy, dz) in enumerate(offsets):
                if (dx, dy, dz) == (0, 0, 0):
                    inputs.append(everyone)
                    outputs.append(everyone)
                    identity = k
                    continue
                if k > len(offsets) // 2:
                    # offset k is -offset (K-1-k): the same pairs, input and output swapped (voxel o sees
                    # voxel i at +d exactly when i sees o at -d), so half the lookups are needed
                    inputs.append(outputs[len(offsets) - 1 - k])
                    outputs.append(inputs[len(offsets) - 1 - k])
                    continue
                delta = (dx << (2 * COORD_BITS)) + (dy << COORD_BITS) + dz
                # Along z (the key's lowest field) the keys are consecutive integers and unique, so the
                # insertion point of key + 1 is that of key, plus one where key is present: one
                # searchsorted per (dx, dy) column instead of one per offset.
                at = None if dz == -r else at + found
                out_rows, in_rows, at, found = self._search(base + delta, at)
                inputs.append(in_rows)
                outputs.append(out_rows)
            self.maps[key] = KernelMap(inputs, outputs, self.n, identity)
        return self.maps[key]

    def down(self) -> tuple[Level, KernelMap]:
        """The stride-2 level (parents ``floor(c / 2)``) and the 2x2x2 map children -> parents."""
        if self.coarser is None:
            parents = self.coords.clone()
            parents[:, 1:] = torch.div(parents[:, 1:], 2, rounding_mode="floor")
            unique, inverse = torch.unique(pack(parents), return_inverse=True)
            coarse = torch.empty((unique.numel(), 4), dtype=torch.long, device=self.coords.device)
            coarse[inverse] = parents
            self.coarser = Level(coarse, self.stride * 2)
            parity = self.coords[:, 1:] - 2 * parents[:, 1:]  # 0 or 1 per axis: the kernel offset
            offset = (parity[:, 0] * 2 + parity[:, 1]) * 2 + parity[:, 2]
            order = torch.argsort(offset, stable=True)
            counts = torch.bincount(offset, minlength=8).tolist()
            children = list(torch.split(order, counts))
            self.maps["down"] = KernelMap(children, [inverse[c] for c in children], unique.numel())
        return self.coarser, self.maps["down"]

    def up_map(self) -> KernelMap:
        """The transposed map parents -> children (the coarser level -> this one)."""
        if "up" not in self.maps:
            _, down = self.down()
            self.maps["up"] = KernelMap(down.outputs, down.inputs, self.n)
        return self.maps["up"]


# Up to this many channels the products are summed by CSR matmul, above it by index_add_ per offset:
# measured fwd + bwd of one 3x3x3 conv, small's levels, one thread: CSR 1.1-1.4x faster at 16-32
# channels, 0.75-0.85x at 64-128 (the products buffer outgrows the cache that index_add_ reads it from).
CSR_MAX_WIDTH = 32


class _SparseConv(torch.autograd.Function):
    """out[outputs[k]] += feats[inputs[k]] @ weight[k], saving only (feats, weight) for backward.

    Per offset, gather (``index_select``) and multiply while the gathered rows are in cache, into one
    buffer of every pair's product; one CSR matmul then sums the products into their output rows. The
    identity offset of a submanifold kernel is a plain matmul. Backward re-gathers (saving the gathered
    copies would double the memory) and sums the input gradient into the input rows the same way."""

    @staticmethod
    def forward(ctx, feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
        ctx.save_for_backward(feats, weight)
        ctx.kmap = kmap
        spans, rows_in, _ = kmap.flat()
        _, _, rows_out = kmap.flat()
        if spans and weight.shape[2] <= CSR_MAX_WIDTH:
            products = feats.new_empty((rows_in.numel(), weight.shape[2]))
            for k, start, end in spans:
                torch.mm(feats.index_select(0, rows_in[start:end]), weight[k], out=products[start:end])
            out = kmap.summation("out", kmap.n_out, feats) @ products
        else:
            out = feats.new_zeros((kmap.n_out, weight.shape[2]))
            for k, start, end in spans:
                out.index_add_(0, rows_out[start:end], feats.index_select(0, rows_in[start:end]) @ weight[k])
        if kmap.identity >= 0:
            out = out.addmm_(feats, weight[kmap.identity])  # the centre: no gather, no scatter
        return out

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        feats, weight = ctx.saved_tensors
        kmap: KernelMap = ctx.kmap
        spans, rows_in, rows_out = kmap.flat()
        grad_out = grad_out.contiguous()
        want_feats, want_weight = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_weight = torch.zeros_like(weight) if want_weight else None
        csr = want_feats and spans and feats.shape[1] <= CSR_MAX_WIDTH
        products = feats.new_empty((rows_in.numel(), feats.shape[1])) if csr else None
        grad_feats = torch.zeros_like(feats) if want_feats and not csr else None
        for k, start, end in spans:
            g = grad_out.index_select(0, rows_out[start:end])
            if csr:
                torch.mm(g, weight[k].T, out=products[start:end])
            elif want_feats:
                grad_feats.index_add_(0, rows_in[start:end], g @ weight[k].T)
            if want_weight:
                torch.mm(feats.index_select(0, rows_in[start:end]).T, g, out=grad_weight[k])
        if csr:
            grad_feats = kmap.summation("in", feats.shape[0], feats) @ products
        c = kmap.identity
        if c >= 0:
            if want_feats:
                grad_feats = grad_feats.addmm_(grad_out, weight[c].T)
            if want_weight:
                torch.mm(feats.T, grad_out, out=grad_weight[c])
        return grad_feats, grad_weight, None


def sparse_conv(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    """Apply a (K, C_in, C_out) weight over ``kmap``."""
    return _SparseConv.apply(feats, weight, kmap)


@dataclass
class SparseTensor:
    """Features on the active voxels of a level."""

    feats: torch.Tensor
    level: Level

    def replace(self, feats: torch.Tensor) -> SparseTensor:
        return SparseTensor(feats, self.level)


class SparseConv3d(nn.Module):
    """A sparse 3D convolution: ``kind`` "sub" (submanifold, odd kernel, stride 1), "down" (2x2x2,
    stride 2) or "up" (2x2x2 transposed, stride 2 back to ``skip``'s level). No bias (BN follows)."""

    def __init__(self, in_channels: int, out_channels: int, kind: str = "sub", kernel: int = 3) -> None:
        super().__init__()
        if kind not in ("sub", "down", "up"):
            raise ConfigError(f"sparse convolution kind {kind!r} is not sub, down or up")
        self.kind, self.kernel = kind, (kernel if kind == "sub" else 2)
        volume = self.kernel ** 3
        self.weight = nn.Parameter(torch.empty(volume, in_channels, out_channels))
        # He-uniform over the fan-in of the whole kernel (ReLU follows every convolution)
        bound = math.sqrt(6.0 / (in_channels * volume))
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x: SparseTensor, target: Level | None = None) -> SparseTensor:
        if self.kind == "sub":
            if self.kernel == 1:
                return x.replace(x.feats @ self.weight[0])
            return x.replace(sparse_conv(x.feats, self.weight, x.level.submanifold_map(self.kernel)))
        if self.kind == "down":
            coarse, kmap = x.level.down()
            return SparseTensor(sparse_conv(x.feats, self.weight, kmap), coarse)
        if target is None or target.coarser is not x.level:
            raise ConfigError("a transposed sparse convolution needs the finer level it came down from")
        return SparseTensor(sparse_conv(x.feats, self.weight, target.up_map()), target)


def dense_weight(weight: torch.Tensor, kernel: int, transposed: bool = False) -> torch.Tensor:
    """A (K, C_in, C_out) sparse weight as conv3d's (C_out, C_in, k, k, k), or conv_transpose3d's
    (C_in, C_out, k, k, k) (for checks against the dense functions)."""
    k = kernel
    w = weight.reshape(k, k, k, weight.shape[1], weight.shape[2])
    return w.permute(3, 4, 0, 1, 2) if transposed else w.permute(4, 3, 0, 1, 2)
