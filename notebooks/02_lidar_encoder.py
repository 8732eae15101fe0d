"""02 · The LiDAR encoder: voxelization, kernel maps, sparse convolution against dense.

SAM4D encodes each LiDAR scan with a MinkUNet built on TorchSparse (paper Sec. 4.2, supp. A):
the scan becomes occupied voxels, and 3D convolutions run *only* on those. This kit writes the
same thing in plain PyTorch (`sam4d_lite/modeling/sparse.py`, `sam4d_lite/modeling/lidar_encoder.py`); here we take
it apart: how points become voxels, how a kernel map finds each voxel's neighbours, and why the
sparse convolution equals a dense `conv3d` read at the occupied voxels while costing a fraction.

    python notebooks/02_lidar_encoder.py [--quick] [--save F | --serve | --connect]

With no Rerun flag the recording goes to out/notebooks/02_lidar_encoder.rrd (headless machines):
open it with `rerun out/notebooks/02_lidar_encoder.rrd`.
"""

# %% Setup.
import time

import numpy as np
import rerun as rr
import torch
import torch.nn.functional as F

from data_synth import SceneConfig, generate_sequence
from sam4d_lite import notebook as nb
from sam4d_lite.exercises import check
from sam4d_lite.modeling.geometry import voxelize
from sam4d_lite.modeling.lidar_encoder import LidarEncoder
from sam4d_lite.modeling.sparse import KernelMap, SparseConv3d, SparseTensor, kernel_offsets

args = nb.start("02_lidar_encoder", __doc__)
torch.manual_seed(0)
VOXEL = 0.25  # metres, the lite config (the paper: 0.15)
RANGE = ((-40.0, 40.0), (-40.0, 40.0), (-3.0, 5.0))
CROP = 48 if args.quick else 96  # side of the dense comparison grid, in voxels
fr = generate_sequence(SceneConfig(seed=3, num_frames=1)).frames[0]
points = torch.from_numpy(fr.points)
rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
rr.log("world/points", rr.Points3D(fr.points, radii=0.03, colors=[160, 160, 160]), static=True)

# %% Voxelization. Each point falls in the voxel floor((x - lo) / size) of a regular grid over the
# point range; points outside it are dropped (index -1). The grid is huge and almost empty: that
# emptiness is what sparse convolution exploits. The encoder's input feature is just "occupied"
# (a 1 per voxel, supp. A): no intensity, no xyz, so it does not depend on the sensor.
nb.section("voxelization")
t0 = time.perf_counter()
vox = voxelize(points, VOXEL, RANGE)
dt = time.perf_counter() - t0
cells = int(vox.grid_size.prod())
inside = vox.point_to_voxel >= 0
print(
    f"{len(points)} points -> {vox.num_voxels} occupied voxels of {VOXEL} m in a {vox.grid_size.tolist()} grid "
    f"({cells / 1e6:.1f} M cells): {100 * vox.num_voxels / cells:.3f}% occupied; {dt * 1000:.1f} ms"
)
print(
    f"{int((~inside).sum())} points outside the range; {inside.sum() / vox.num_voxels:.2f} points per voxel on average"
)
near = (vox.centres().norm(dim=1) < 15).numpy()
rr.log(
    "world/voxels",
    rr.Boxes3D(centers=vox.centres()[near].numpy(), half_sizes=[[VOXEL / 2] * 3], colors=[60, 160, 230]),
    static=True,
)

# %% Kernel maps. A 3x3x3 convolution at voxel o reads the voxels o + d for the 27 offsets d. With
# hashed coordinates, "which row holds o + d?" is one batched lookup for all voxels and offsets
# (a direct-address table when the bounding box is small, sorted keys + searchsorted otherwise).
# The result, (V, 27) rows or -1, is the kernel map; it depends only on coordinates, so the
# encoder builds it once per level and every layer there reuses it. TorchSparse stores the same map
# per offset as (input row, output row) pairs: the centre offset pairs every voxel with itself.
nb.section("kernel maps")
x = SparseTensor.from_voxels(vox, torch.ones(vox.num_voxels, 1))
offs = kernel_offsets(3)
t0 = time.perf_counter()
nbr = x.lookup_offsets(offs)
print(f"kernel map {tuple(nbr.shape)} built in {1000 * (time.perf_counter() - t0):.1f} ms")
filled = (nbr >= 0).sum(1).float()
print(
    f"occupied neighbours per voxel: mean {filled.mean():.1f} of 27 (a LiDAR scan is made of surfaces, "
    f"so a voxel sees ~9 of its 27 neighbours, not 27)"
)
pairs = KernelMap(nbr, vox.num_voxels).pairs()
nb.print_table(
    [
        {"offset d": tuple(offs[k].tolist()), "pairs": len(pairs[k][0])}
        for k in (0, 4, 10, 12, 13, 14, 16, 22, 26)
    ]
)
plt = nb.matplotlib()
fig, ax = plt.subplots(figsize=(5, 3))
ax.hist(filled.numpy(), bins=np.arange(1, 29) - 0.5)
ax.set(xlabel="occupied voxels among the 27 of a 3x3x3 kernel", ylabel="voxels", title="kernel map fill")
nb.figure(fig, "kernel_fill")

# %% Sparse against dense. Cut a CROP x CROP block of the grid 12 m ahead of the ego (full height), give its voxels random features and
# run the same weights two ways: `SparseConv3d` (gather-matmul-scatter over the kernel map) and
# `F.conv3d` on the dense grid, read at the occupied voxels. Submanifold (stride 1) keeps the
# coordinates; stride 2 outputs unique(coords // 2). Both must match to float precision; the work
# differs by the occupancy: dense multiplies every cell by every offset.
nb.section("sparse conv against dense conv3d")
ahead = int((12.0 - RANGE[0][0]) / VOXEL)  # the voxel column 12 m in front of the ego
lo = torch.tensor([ahead - CROP // 2, int(-RANGE[1][0] / VOXEL) - CROP // 2, 0])
shape = (CROP, CROP, int(vox.grid_size[2]))  # the full height of the grid
keep = ((vox.coords >= lo) & (vox.coords < lo + torch.tensor(shape))).all(1)
coords = vox.coords[keep] - lo
C_IN, C_OUT = 4, 8
feats = torch.randn(len(coords), C_IN)
xs = SparseTensor(coords, feats)
dense_in = xs.to_dense(shape)[None]  # (1, C, X, Y, Z)
rows = []
for k, stride in ((3, 1), (2, 2)):
    conv = SparseConv3d(C_IN, C_OUT, kernel_size=k, stride=stride, bias=False)
    w_dense = (
        conv.weight.detach().reshape(k, k, k, C_IN, C_OUT).permute(4, 3, 0, 1, 2)
    )  # offset order = (kx, ky, kz)
    t0 = time.perf_counter()
    with torch.no_grad():
        ys = conv(xs)
    t_sparse = time.perf_counter() - t0
    t0 = time.perf_counter()
    yd = F.conv3d(dense_in, w_dense, stride=stride, padding=(k - 1) // 2)[0]
    t_dense = time.perf_counter() - t0
    at = yd[:, ys.coords[:, 0], ys.coords[:, 1], ys.coords[:, 2]].T
    rows.append(
        {
            "conv": f"k={k}, stride {stride}",
            "voxels in": len(coords),
            "voxels out": ys.num_voxels,
            "max |sparse - dense|": float((ys.feats - at).abs().max()),
            "ms sparse": 1000 * t_sparse,
            "ms dense": 1000 * t_dense,
            "dense cells": int(np.prod(yd.shape[1:])),
        }
    )
nb.print_table(rows)
print(
    f"occupancy of the crop: {100 * len(coords) / np.prod(shape):.2f}%: the sparse conv touches only those voxels"
)

# %% The encoder. A MinkUNet-style U-Net: a stem at 0.25 m, four 2x2x2 stride-2 stages down to
# stride 16 (4 m voxels), a decoder back up to stride 4 with skip connections. It keeps three
# levels, like SAM2's image features: stride 16 (width D) for attention and the decoder, strides
# 8 and 4 (D/4, D/8) for fine masks, and a feature per point (devoxelization) for per-point masks.
nb.section("the LiDAR encoder")
enc = LidarEncoder(d_model=64, voxel_size=VOXEL, point_range=RANGE)
with torch.no_grad():
    t0 = time.perf_counter()
    out = enc(points)
    dt = time.perf_counter() - t0
levels = [("s16", out.s16), ("s8", out.s8), ("s4", out.s4)]
nb.print_table(
    [
        {
            "level": n,
            "stride": s.stride,
            "voxel m": s.stride * VOXEL,
            "voxels": s.num_voxels,
            "channels": s.num_channels,
        }
        for n, s in levels
    ]
)
print(
    f"per-point features {tuple(out.point_feats.shape)}, {int(out.point_valid.sum())} valid points; "
    f"{sum(p.numel() for p in enc.parameters())} parameters; forward {1000 * dt:.0f} ms (untrained weights)"
)
for (name, s), color in zip(levels, ([230, 80, 60], [240, 180, 40], [90, 200, 90])):
    rr.log(
        f"world/encoder/{name}",
        rr.Points3D(s.centres().numpy(), radii=s.stride * VOXEL / 4, colors=color),
        static=True,
    )

# %% Exercise 1: kernel offsets. Complete `my_kernel_offsets(k)`: the (k^3, 3) integer offsets in
# [-p, k-1-p]^3 with p = (k-1)//2, ordered like a dense weight's (kx, ky, kz) (x slowest, z fastest).
# This is the convention that makes the sparse and dense convolutions above agree.
nb.section("exercises")


def my_kernel_offsets(kernel_size):
    raise NotImplementedError


check("kernel_offsets", my_kernel_offsets)

# %% Exercise 2: voxelization. Complete `my_voxelize(xyz, voxel_size, point_range)` returning
# (coords (V, 3) unique voxel indices sorted lexicographically, point_to_voxel (N,) with -1 for
# points outside the half-open range [lo, hi)). Checked against `sam4d_lite.modeling.geometry.voxelize`.


def my_voxelize(xyz, voxel_size, point_range):
    raise NotImplementedError


check("voxelize", my_voxelize)

# %% Exercise 3: a submanifold convolution, the slow clear way. Complete `my_submanifold_conv`:
# out[o] = sum over offsets d (kernel_offsets order) of feats[row of coords[o] + d] @ weight[d],
# skipping neighbours that are not occupied. A dict from coordinate tuple to row is enough.


def my_submanifold_conv(coords, feats, weight):
    # coords (V, 3) long, feats (V, C_in), weight (k^3, C_in, C_out) -> (V, C_out)
    raise NotImplementedError


check("submanifold_conv", my_submanifold_conv)

nb.finish(args)
