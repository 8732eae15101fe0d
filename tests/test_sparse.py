"""Sparse conv against dense torch conv3d (micrograd style: build twice, compare values and grads)."""

import pytest
import torch
import torch.nn.functional as F

from sam4d_lite.modeling import sparse
from sam4d_lite.modeling.sparse import (
    SparseConv3d,
    SparseConvTranspose3d,
    SparseLayerNorm,
    SparseTensor,
    pool_to_voxels,
    sparse_gather_parent,
)

GRID = (8, 6, 6)  # even sizes: dense strided outputs cover every coarse coord


@pytest.fixture(params=["scatter", "implicit"], autouse=True)
def dataflow(request, monkeypatch):
    """Run every test with both dataflows, and the sorted-key lookup with the scatter one."""
    if request.param == "scatter":
        monkeypatch.setattr(sparse, "IMPLICIT_GEMM_MAX", -1)
        monkeypatch.setattr(sparse, "DENSE_TABLE_MAX", -1)
    else:
        monkeypatch.setattr(sparse, "IMPLICIT_GEMM_MAX", 1 << 40)
    return request.param


def random_sparse(seed: int, channels: int, occupancy: float = 0.3, grid=GRID, mid=()):
    g = torch.Generator().manual_seed(seed)
    occ = torch.rand(grid, generator=g) < occupancy
    coords = torch.nonzero(occ)
    coords = coords[torch.randperm(coords.shape[0], generator=g)]  # order must not matter
    feats = torch.randn((coords.shape[0], *mid, channels), generator=g)
    return SparseTensor(coords, feats, stride=1, voxel_size=0.5, origin=torch.zeros(3))


def dense_weight(w: torch.Tensor, k: int) -> torch.Tensor:
    """(k^3, Cin, Cout) sparse weight -> (Cout, Cin, k, k, k) conv3d weight."""
    return w.reshape(k, k, k, w.shape[1], w.shape[2]).permute(4, 3, 0, 1, 2)


def at(dense: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """(1,C,X,Y,Z) dense -> (V,C) read at coords."""
    return dense[0, :, coords[:, 0], coords[:, 1], coords[:, 2]].T


@pytest.mark.parametrize("k", [3, 5])
def test_submanifold_equals_dense_conv3d(k):
    torch.manual_seed(0)
    x = random_sparse(1, 4)
    conv = SparseConv3d(4, 5, kernel_size=k)
    feats = x.feats.clone().requires_grad_(True)
    y = conv(x.replace(feats))
    assert torch.equal(y.coords, x.coords) and y.stride == 1

    w = dense_weight(conv.weight, k).detach().requires_grad_(True)
    featsd = x.feats.clone().requires_grad_(True)
    dense_in = x.replace(featsd).to_dense(GRID)[None]
    yd = at(F.conv3d(dense_in, w, conv.bias, padding=k // 2), x.coords)
    torch.testing.assert_close(y.feats, yd, atol=1e-5, rtol=1e-5)

    g = torch.randn_like(yd)
    (y.feats * g).sum().backward()
    (yd * g).sum().backward()
    torch.testing.assert_close(feats.grad, featsd.grad, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(dense_weight(conv.weight.grad, k), w.grad, atol=1e-4, rtol=1e-5)


@pytest.mark.parametrize("k", [2, 3])
def test_strided_equals_dense_conv3d(k):
    torch.manual_seed(0)
    x = random_sparse(2, 3)
    conv = SparseConv3d(3, 6, kernel_size=k, stride=2)
    feats = x.feats.clone().requires_grad_(True)
    y = conv(x.replace(feats))
    assert y.stride == 2
    expected_coords = torch.unique(x.coords // 2, dim=0)  # lexicographic
    assert torch.equal(y.coords, expected_coords)

    w = dense_weight(conv.weight, k).detach().requires_grad_(True)
    featsd = x.feats.clone().requires_grad_(True)
    out = F.conv3d(x.replace(featsd).to_dense(GRID)[None], w, conv.bias, stride=2, padding=(k - 1) // 2)
    yd = at(out, y.coords)
    torch.testing.assert_close(y.feats, yd, atol=1e-5, rtol=1e-5)
    g = torch.randn_like(yd)
    (y.feats * g).sum().backward()
    (yd * g).sum().backward()
    torch.testing.assert_close(feats.grad, featsd.grad, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(dense_weight(conv.weight.grad, k), w.grad, atol=1e-4, rtol=1e-5)


@pytest.mark.parametrize("k", [2, 3])
def test_transposed_equals_dense_conv_transpose3d(k):
    torch.manual_seed(0)
    fine = random_sparse(3, 2)
    coarse = SparseConv3d(2, 4, kernel_size=2, stride=2)(fine)
    up = SparseConvTranspose3d(4, 3, kernel_size=k, stride=2)
    cf = coarse.feats.detach().clone().requires_grad_(True)
    y = up(coarse.replace(cf), fine)
    assert torch.equal(y.coords, fine.coords) and y.stride == 1

    def to_dense_w(wt):  # conv_transpose3d weight is (Cin, Cout, k, k, k)
        return wt.reshape(k, k, k, 4, 3).permute(3, 4, 0, 1, 2)

    w = to_dense_w(up.weight).detach().requires_grad_(True)
    cfd = coarse.feats.detach().clone().requires_grad_(True)
    cgrid = tuple(s // 2 for s in GRID)
    p = (k - 1) // 2
    dense = F.conv_transpose3d(
        coarse.replace(cfd).to_dense(cgrid)[None],
        w,
        up.bias,
        stride=2,
        padding=p,
        output_padding=2 - k + 2 * p,
    )  # output size = 2 * cgrid
    yd = at(dense, fine.coords)
    torch.testing.assert_close(y.feats, yd, atol=1e-5, rtol=1e-5)
    g = torch.randn_like(yd)
    (y.feats * g).sum().backward()
    (yd * g).sum().backward()
    torch.testing.assert_close(cf.grad, cfd.grad, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(to_dense_w(up.weight.grad), w.grad, atol=1e-4, rtol=1e-5)


def test_transposed_onto_an_independently_built_coarse_set():
    # The coarse input need not come from a conv over `target`: the map is then built fresh.
    torch.manual_seed(0)
    fine = random_sparse(4, 2)
    coarse_coords = torch.unique(fine.coords // 2, dim=0)
    coarse = SparseTensor(coarse_coords, torch.randn(coarse_coords.shape[0], 4), stride=2, voxel_size=0.5)
    up = SparseConvTranspose3d(4, 3)
    a = up(coarse, fine).feats  # before any conv has cached fine's parents
    via_conv = SparseConv3d(2, 4, kernel_size=2, stride=2)(fine)
    b = up(via_conv.replace(coarse.feats), fine).feats
    torch.testing.assert_close(a, b)


def test_batched_feats_equal_per_object_runs():
    torch.manual_seed(0)
    x = random_sparse(5, 3, mid=(4,))  # (V, B=4, C)
    sub, down, up = SparseConv3d(3, 5), SparseConv3d(5, 6, 2, 2), SparseConvTranspose3d(6, 2)
    norm = SparseLayerNorm(5)

    def net(t):
        h = norm(sub(t))
        return up(down(h), h)

    batched = net(x).feats
    assert batched.shape == (x.num_voxels, 4, 2)
    for b in range(4):
        torch.testing.assert_close(batched[:, b], net(x.replace(x.feats[:, b])).feats, atol=1e-5, rtol=1e-5)


def test_deterministic_and_cached():
    torch.manual_seed(0)
    x = random_sparse(6, 3)
    conv = SparseConv3d(3, 3)
    a = conv(x).feats
    n_cached = len(x.cache)
    b = conv(x.replace(x.feats)).feats  # replace shares the cache: no new map
    assert len(x.cache) == n_cached and torch.equal(a, b)
    down = SparseConv3d(3, 3, 2, 2)
    c1, c2 = down(x), down(x)
    assert c1.coords is c2.coords and c1.cache is c2.cache


def test_gather_parent_and_pool_to_voxels():
    x = random_sparse(7, 1)
    coarse = SparseConv3d(1, 1, 2, 2)(x)
    parent = sparse_gather_parent(x, coarse)
    assert (parent >= 0).all()
    assert torch.equal(coarse.coords[parent], x.coords // 2)

    values = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0]])
    index = torch.tensor([0, 2, 0, -1])
    pooled = pool_to_voxels(values, index, 3)
    torch.testing.assert_close(pooled, torch.tensor([[3.0, 4.0], [0.0, 0.0], [3.0, 4.0]]))


def test_centres_in_metres():
    coords = torch.tensor([[0, 0, 0], [2, 1, 3]])
    t = SparseTensor(
        coords, torch.zeros(2, 1), stride=4, voxel_size=0.25, origin=torch.tensor([-40.0, -40.0, -3.0])
    )
    torch.testing.assert_close(t.centres(), torch.tensor([[-39.5, -39.5, -2.5], [-37.5, -38.5, 0.5]]))


def test_bad_input_names_argument():
    with pytest.raises(ValueError, match="coords"):
        SparseTensor(torch.zeros(3, 2, dtype=torch.long), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="feats"):
        SparseTensor(torch.zeros(3, 3, dtype=torch.long), torch.zeros(2, 1))
    with pytest.raises(ValueError, match="channels"):
        SparseConv3d(2, 2)(random_sparse(0, 3))
