"""The pure-PyTorch sparse convolution agrees with dense conv3d / conv_transpose3d, forward and backward."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
F = torch.nn.functional

from cola_etl.training.sparse import (  # noqa: E402
    Level,
    SparseConv3d,
    SparseTensor,
    dense_weight,
    pack,
    sparse_conv,
)


def random_voxels(seed: int, batch: int = 2, size: int = 6, share: float = 0.3, channels: int = 3,
                  dtype=torch.float64):
    """Active voxels of a (batch, size^3) grid and their features; also as dense (B, C, X, Y, Z)."""
    g = torch.Generator().manual_seed(seed)
    active = torch.rand((batch, size, size, size), generator=g) < share
    coords = torch.nonzero(active)  # (N, 4) batch, x, y, z
    feats = torch.randn((coords.shape[0], channels), generator=g, dtype=dtype)
    dense = torch.zeros((batch, channels, size, size, size), dtype=dtype)
    dense[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]] = feats
    return coords, feats, dense


def read(dense: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    return dense[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]]


def test_pack_is_order_preserving_and_unique():
    coords, _, _ = random_voxels(0, size=9)
    keys = pack(coords)
    assert torch.unique(keys).numel() == coords.shape[0]
    order = torch.argsort(keys)
    # torch.nonzero lists (b, x, y, z) lexicographically, which the packed key must preserve
    torch.testing.assert_close(order, torch.arange(coords.shape[0]))


def assert_submanifold_conv_matches_dense(seed: int) -> None:
    """A 3x3x3 submanifold conv's output and gradients (features, weight) against dense conv3d."""
    coords, feats, dense = random_voxels(seed, dtype=torch.float32)
    conv = SparseConv3d(3, 5, "sub", kernel=3)
    feats.requires_grad_(True)
    dense.requires_grad_(True)
    out = conv(SparseTensor(feats, Level(coords, 1))).feats
    weight = dense_weight(conv.weight, 3).detach().requires_grad_(True)
    reference = read(F.conv3d(dense, weight, padding=1), coords)
    torch.testing.assert_close(out, reference, atol=1e-6, rtol=1e-5)
    grad = torch.randn_like(out)
    out.backward(grad)
    reference.backward(grad)
    torch.testing.assert_close(feats.grad, read(dense.grad, coords), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(dense_weight(conv.weight.grad, 3), weight.grad, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("seed", [0, 1])
def test_submanifold_conv_matches_dense_conv3d_forward_and_backward(seed):
    assert_submanifold_conv_matches_dense(seed)


def test_stride_two_conv_and_its_transpose_match_dense():
    coords, feats, dense = random_voxels(2, dtype=torch.float32)
    level = Level(coords, 1)
    down = SparseConv3d(3, 4, "down")
    coarse = down(SparseTensor(feats, level))
    reference = F.conv3d(dense, dense_weight(down.weight, 2), stride=2)
    # the coarse level holds exactly the parents of active voxels, all others are 0 in the dense result
    parents = torch.unique(torch.cat([coords[:, :1], coords[:, 1:] // 2], 1), dim=0)
    torch.testing.assert_close(torch.sort(pack(coarse.level.coords)).values, pack(parents))
    torch.testing.assert_close(coarse.feats, read(reference, coarse.level.coords), atol=1e-6, rtol=1e-5)

    up = SparseConv3d(4, 2, "up")
    fine = up(coarse, target=level)
    coarse_dense = torch.zeros_like(reference)
    c = coarse.level.coords
    coarse_dense[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]] = coarse.feats
    reference_up = F.conv_transpose3d(coarse_dense, dense_weight(up.weight, 2, transposed=True), stride=2)
    torch.testing.assert_close(fine.feats, read(reference_up, coords), atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("kind", ["sub", "down", "up"])
def test_gradcheck_in_float64(kind):
    coords, feats, _ = random_voxels(3, batch=1, size=4, share=0.5, channels=2)
    level = Level(coords, 1)
    weight = torch.randn((27 if kind == "sub" else 8, 2, 3), dtype=torch.float64, requires_grad=True)
    if kind == "sub":
        kmap = level.submanifold_map(3)
    elif kind == "down":
        kmap = level.down()[1]
    else:
        coarse, _ = level.down()
        feats = torch.randn((coarse.n, 2), dtype=torch.float64)
        kmap = level.up_map()
    feats.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda f, w: sparse_conv(f, w, kmap), (feats, weight))


def test_kernel_maps_are_built_once_per_level():
    coords, feats, _ = random_voxels(4)
    level = Level(coords, 1)
    assert level.submanifold_map(3) is level.submanifold_map(3)
    assert level.down()[0] is level.down()[0]


@pytest.mark.parametrize("csr_max_width", [0, 1 << 30])
def test_index_add_and_csr_summation_paths_both_match_dense(monkeypatch, csr_max_width):
    """Narrow products are summed by a CSR matmul, wide ones by index_add_: both agree with conv3d."""
    import cola_etl.training.sparse as sparse

    monkeypatch.setattr(sparse, "CSR_MAX_WIDTH", csr_max_width)
    assert_submanifold_conv_matches_dense(5)


def test_submanifold_map_mirrors_opposite_offsets():
    """Offset -d's pairs are offset d's with input and output swapped (half the lookups are built)."""
    coords, _, _ = random_voxels(6)
    kmap = Level(coords, 1).submanifold_map(3)
    keys = pack(coords)
    for k in range(27):
        d = torch.tensor([0, *((k // 9) - 1, (k // 3) % 3 - 1, k % 3 - 1)])
        # every pair is a true neighbour at offset d: coords[input] = coords[output] + d
        torch.testing.assert_close(coords[kmap.inputs[k]], coords[kmap.outputs[k]] + d)
        # and every neighbour at d is a pair
        present = torch.isin(pack(coords + d), keys) & ((coords[:, 1:] + d[1:]) >= 0).all(1)
        assert kmap.outputs[k].numel() == int(present.sum())


@pytest.mark.parametrize("repeated", [False, True])
def test_summation_matrix_sums_every_pair_into_its_row(repeated):
    """The CSR summation equals index_add_, also for a map that repeats a row within one offset (the
    counting fill's premise broken: it falls back to sorting)."""
    from cola_etl.training.sparse import KernelMap

    outputs = [torch.tensor([0, 2, 3]), torch.tensor([1, 1, 3] if repeated else [1, 2, 3])]
    inputs = [torch.tensor([0, 1, 2]), torch.tensor([3, 4, 5])]
    kmap = KernelMap(inputs, outputs, 4)
    products = torch.randn(6, 2, dtype=torch.float64)
    expected = torch.zeros(4, 2, dtype=torch.float64).index_add_(0, torch.cat(outputs), products)
    torch.testing.assert_close(kmap.summation("out", 4, products) @ products, expected)
