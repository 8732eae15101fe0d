"""Notebook 02 (the LiDAR encoder): ``kernel_offsets`` and ``submanifold_conv``, graded against
``modeling.sparse``; ``voxelize``, points to a voxel grid, graded against ``geometry.voxelize``."""

from __future__ import annotations

import numpy as np
import torch

from ..modeling import geometry, sparse
from .checker import Exercise, register


def offsets_inputs(rng, trial):
    """Odd and even kernel sizes: an even kernel's offsets are not symmetric about 0."""
    return ((2, 3, 1, 4, 5)[trial % 5],), {}


def offsets_symmetric(k):
    r = range(-(k // 2), k // 2 + 1)
    return torch.tensor([(a, b, c) for a in r for b in r for c in r])


register(
    Exercise(
        "kernel_offsets",
        sparse.kernel_offsets,
        offsets_inputs,
        notebook="02_lidar_encoder",
        trials=5,
        summary="kernel_offsets(kernel_size) -> (k^3, 3) ints in [-p, k-1-p]^3, p = (k-1)//2, z fastest",
        mistakes=(
            (
                offsets_symmetric,
                (
                    "for an even kernel the range is not symmetric: d in [-p, k-1-p] with "
                    "p = (k-1)//2 (k=2 gives 0 and 1), as dense conv3d's padding p reads it"
                ),
            ),
            (
                lambda k: sparse.kernel_offsets(k).flip(1),
                "the order must follow a dense weight's (kx, ky, kz): x slowest, z fastest",
            ),
        ),
    )
)

# -- voxelize


def voxel_inputs(rng, trial):
    """Points in and around the range, some exactly on its faces (lo is inside, hi is not); on odd
    trials the x range is not a whole number of voxels, and some points lie in its last, partial voxel."""
    n = 6 if trial == 0 else int(rng.integers(20, 400))
    vs = 1.0 if trial == 0 else float(rng.choice([0.25, 0.5, 1.0]))
    point_range = ((-4.0, 4.0 if trial % 2 == 0 else 4.375), (-4.0, 4.0), (-2.0, 2.0))
    lo, hi = np.array(point_range).T
    xyz = rng.uniform(-5, 5, (n, 3))
    xyz[:, 2] /= 2
    k = 2 if trial == 0 else max(2, n // 8)
    face = rng.uniform(lo, hi, (k, 3))
    axis = rng.integers(0, 3, k)
    face[np.arange(k), axis] = np.where(np.arange(k) % 2 == 0, hi[axis], lo[axis])
    xyz[:k] = face  # every value here is exact in float32: the faces stay faces
    if trial % 2 == 1:  # x between the last whole voxel's face and hi: inside
        edge = lo[0] + np.floor((hi[0] - lo[0]) / vs) * vs
        xyz[k : 2 * k] = rng.uniform(lo, hi, (k, 3))
        xyz[k : 2 * k, 0] = rng.uniform(edge, hi[0], k)
    if trial > 0:
        xyz = xyz[rng.permutation(n)]
    return (torch.from_numpy(xyz.astype(np.float32)), vs, point_range), {}


def voxel_reference(xyz, voxel_size, point_range):
    v = geometry.voxelize(xyz, voxel_size, point_range)
    return v.coords, v.point_to_voxel


def voxel_variant(xyz, voxel_size, point_range, index=torch.floor, lo_in=True, hi_in=False, whole=False):
    """Voxelization with one rule changed (the known mistakes below)."""
    lo = torch.tensor([r[0] for r in point_range], dtype=torch.float64)
    hi = torch.tensor([r[1] for r in point_range], dtype=torch.float64)
    x = xyz.double()
    if whole:  # only whole voxels: the range is cut at the last voxel face below hi
        hi = lo + torch.floor((hi - lo) / voxel_size) * voxel_size
    inside = ((x >= lo) if lo_in else (x > lo)) & ((x <= hi) if hi_in else (x < hi))
    inside = inside.all(1)
    idx = index((x - lo) / voxel_size).long()[inside]
    coords, inv = torch.unique(idx, dim=0, return_inverse=True)
    p2v = torch.full((len(xyz),), -1, dtype=torch.long)
    p2v[inside] = inv
    return coords, p2v


def voxel_round(xyz, voxel_size, point_range):
    return voxel_variant(xyz, voxel_size, point_range, index=torch.round)


register(
    Exercise(
        "voxelize",
        voxel_reference,
        voxel_inputs,
        notebook="02_lidar_encoder",
        summary="voxelize(xyz (N,3), voxel_size, point_range) -> (coords (V,3) unique, lexicographic; "
        "point_to_voxel (N,), -1 outside the half-open range)",
        mistakes=(
            (voxel_round, "a voxel index is floor((x - lo) / voxel_size), not round(...)"),
            (
                lambda xyz, vs, pr: voxel_variant(xyz, vs, pr, hi_in=True),
                "the range is half-open, [lo, hi): a point exactly at hi is outside (point_to_voxel -1)",
            ),
            (
                lambda xyz, vs, pr: voxel_variant(xyz, vs, pr, lo_in=False),
                "the range is half-open, [lo, hi): a point exactly at lo is inside, in voxel 0",
            ),
            (
                lambda xyz, vs, pr: voxel_variant(xyz, vs, pr, whole=True),
                (
                    "a point is inside when lo <= x < hi on every axis: when the range is not a whole number "
                    "of voxels, the last voxel reaches past hi and holds the points between its face and hi"
                ),
            ),
        ),
    )
)

# -- submanifold_conv


def conv_inputs(rng, trial):
    """A few occupied voxels of a small grid (so some neighbours are missing), kernels 1, 3 and 5."""
    k = 3 if trial % 2 == 0 else int(rng.choice([1, 3, 5]))
    n_side, V = (3, 5) if trial == 0 else (6, int(rng.integers(10, 120)))
    cells = rng.choice(n_side**3, size=min(V, n_side**3), replace=False)
    coords = np.stack(np.unravel_index(np.sort(cells), (n_side,) * 3), 1)
    cin, cout = (1, 1) if trial == 0 else (int(rng.integers(1, 6)), int(rng.integers(1, 6)))
    feats = torch.from_numpy(rng.normal(size=(len(coords), cin)).astype(np.float32))
    weight = torch.from_numpy(rng.normal(size=(k**3, cin, cout)).astype(np.float32))
    return (torch.from_numpy(coords).long(), feats, weight), {}


def conv_reference(coords, feats, weight):
    k = round(weight.shape[0] ** (1 / 3))
    conv = sparse.SparseConv3d(weight.shape[1], weight.shape[2], kernel_size=k, bias=False)
    with torch.no_grad():
        conv.weight.copy_(weight)
        return conv(sparse.SparseTensor(coords, feats)).feats


def conv_flipped(coords, feats, weight):
    return conv_reference(coords, feats, weight.flip(0))  # reads x[o - d]: a true convolution


def conv_z_slowest(coords, feats, weight):
    k = round(weight.shape[0] ** (1 / 3))
    w = weight.reshape(k, k, k, *weight.shape[1:]).permute(2, 1, 0, 3, 4).reshape(weight.shape)
    return conv_reference(coords, feats, w)  # weight[i] read as the offset with z slowest


register(
    Exercise(
        "submanifold_conv",
        conv_reference,
        conv_inputs,
        notebook="02_lidar_encoder",
        rtol=1e-4,
        atol=1e-4,
        summary="submanifold_conv(coords (V,3), feats (V,C_in), weight (k^3,C_in,C_out)) -> (V,C_out): "
        "out[o] = sum_d feats[row of coords[o]+d] @ weight[d], d in kernel_offsets(k) order",
        mistakes=(
            (
                conv_flipped,
                "out[o] reads the voxel at o + d (cross-correlation, like dense conv3d), not o - d",
            ),
            (
                conv_z_slowest,
                "weight[i] belongs to the i-th offset of kernel_offsets(k): x slowest, z fastest",
            ),
        ),
    )
)
