"""LiDAR encoder: a MinkUNet-style sparse U-Net on binary voxel occupancy (paper Sec. 4.1, supp. A).

SAM4D encodes each LiDAR scan with MinkUNet (Mink34, TorchSparse) into voxel tokens: the encoder
goes down to stride 32 with widths [32, 32, 64, 128, 256], the decoder comes back up to stride 4,
and features at strides 16, 8 and 4 are kept. Stride 16 feeds the memory attention and the mask
decoder's transformer; strides 8 and 4 help the mask decoder recover detail, like SAM2's
high-resolution image features (supp. A). The input feature is a constant 1 per occupied voxel:
no xyz, intensity or elongation, so the encoder is dataset-agnostic (supp. A).

Lite differences, for a 2-core CPU:
- the encoder stops at stride 16 (the paper: 32); the stride-16 level *is* the bottleneck;
- one residual block per level from stride 4 down (MinkUNet-style conv-norm-relu-conv-norm + skip),
  none at strides 1 and 2, where voxels are many and a 3x3x3 conv costs most;
- the decoder is one transposed conv + skip + one 3x3x3 conv per level (MinkUNet: two blocks),
  and skips are added (FPN-style) rather than concatenated, halving the decoder convs' width;
- LayerNorm over channels instead of BatchNorm (no statistics shared across scans or objects).

On a ~64k-point scan (17k voxels at 0.25 m) the default forward takes ~60 ms without grad on
2 shared CPU cores, ~155 ms forward+backward; the 3x3x3 matmuls dominate (measure with bench/).

Per-point features (devoxelization): each in-range point takes the stride-4 decoder feature of its
voxel, plus a linear projection of the stride-1 stem feature of its own 0.25 m voxel. The stem term
varies inside a stride-4 voxel (1 m), so per-point masks can have sharper boundaries than the
stride-4 grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .geometry import voxelize
from .sparse import (
    SparseConv3d,
    SparseConvTranspose3d,
    SparseLayerNorm,
    SparseLinear,
    SparseTensor,
    sparse_gather_parent,
)

__all__ = ["LidarEncoder", "LidarFeatures"]


@dataclass
class LidarFeatures:
    """Output of ``LidarEncoder`` for one scan of N points.

    Attributes:
      s16: SparseTensor at stride 16, ``d_model`` channels (memory attention / decoder tokens).
      s8: SparseTensor at stride 8, ``d_model // 4`` channels.
      s4: SparseTensor at stride 4, ``d_model // 8`` channels.
      point_feats: (N, d_model // 8) per-point features, zeros where ``point_valid`` is False.
      point_valid: (N,) bool, the point lies inside ``point_range``.
      point_to_s16: (N,) long, row of each point's voxel in ``s16``, -1 where invalid.
      point_to_s4: (N,) long, likewise for ``s4``.
    """

    s16: SparseTensor
    s8: SparseTensor
    s4: SparseTensor
    point_feats: torch.Tensor
    point_valid: torch.Tensor
    point_to_s16: torch.Tensor
    point_to_s4: torch.Tensor


class ConvNormAct(nn.Module):
    """Sparse conv -> LayerNorm -> ReLU."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int = 3, stride: int = 1):
        super().__init__()
        self.conv = SparseConv3d(in_ch, out_ch, kernel_size, stride, bias=False)  # LN follows
        self.norm = SparseLayerNorm(out_ch)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.norm(self.conv(x))
        return y.replace(torch.relu(y.feats))


class ResidualBlock(nn.Module):
    """MinkUNet basic block: relu(x + norm(conv(relu(norm(conv(x))))))."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = ConvNormAct(channels, channels)
        self.conv2 = SparseConv3d(channels, channels, 3, bias=False)
        self.norm2 = SparseLayerNorm(channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.norm2(self.conv2(self.conv1(x)))
        return x.replace(torch.relu(x.feats + y.feats))


class LidarEncoder(nn.Module):
    """Sparse U-Net from a point cloud to voxel features at strides 16, 8 and 4 (supp. A).

    Arguments:
      d_model: width of the stride-16 output; stride 8 gets ``d_model // 4``, stride 4 ``d_model // 8``
        (the same ratios as SAM2's image features, so one mask decoder serves both modalities).
      voxel_size: base voxel edge in metres (paper: 0.15 m; lite: 0.25 m).
      point_range: ((x0,x1),(y0,y1),(z0,z1)) metres in the LiDAR frame; points outside are invalid.
      channels: encoder widths at strides 1, 2, 4, 8, 16 (paper's Mink34: [32, 32, 64, 128, 256]
        down to stride 32).
      blocks: residual blocks at strides 1, 2, 4, 8, 16.
    """

    def __init__(
        self,
        *,
        d_model: int = 64,
        voxel_size: float = 0.25,
        point_range=((-40.0, 40.0), (-40.0, 40.0), (-3.0, 5.0)),
        channels: tuple[int, ...] = (16, 32, 48, 64, 96),
        blocks: tuple[int, ...] = (0, 0, 1, 1, 1),
    ):
        super().__init__()
        if len(channels) != 5 or len(blocks) != 5:
            raise ValueError(
                f"`channels` and `blocks` need 5 entries (strides 1..16), got {channels}, {blocks}"
            )
        if d_model % 8 != 0:
            raise ValueError(f"`d_model` must be a multiple of 8, got {d_model}")
        self.d_model = d_model
        self.voxel_size = float(voxel_size)
        self.point_range = tuple(tuple(float(v) for v in r) for r in point_range)
        c = channels

        self.stem = ConvNormAct(1, c[0], 3)
        self.stem_blocks = nn.Sequential(*[ResidualBlock(c[0]) for _ in range(blocks[0])])
        # Each stage: 2x2x2 stride-2 conv (every voxel has one parent) then residual blocks.
        self.down = nn.ModuleList(ConvNormAct(c[i], c[i + 1], 2, 2) for i in range(4))
        self.enc_blocks = nn.ModuleList(
            nn.Sequential(*[ResidualBlock(c[i + 1]) for _ in range(blocks[i + 1])]) for i in range(4)
        )
        # Decoder 16 -> 8 -> 4: transposed conv onto the encoder coords, add the skip, one conv.
        self.up8 = SparseConvTranspose3d(c[4], c[3], 2, 2, bias=False)
        self.fuse8 = ConvNormAct(c[3], c[3])
        self.up4 = SparseConvTranspose3d(c[3], c[2], 2, 2, bias=False)
        self.fuse4 = ConvNormAct(c[2], c[2])
        self.out16 = SparseLinear(c[4], d_model)
        self.out8 = SparseLinear(c[3], d_model // 4)
        self.out4 = SparseLinear(c[2], d_model // 8)
        self.point_fine = nn.Linear(c[0], d_model // 8)

    def _check_points(self, points) -> torch.Tensor:
        p = torch.as_tensor(np.asarray(points)) if not isinstance(points, torch.Tensor) else points
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
            raise ValueError(f"`points` must be a non-empty (N,3) array, got shape {tuple(p.shape)}")
        return p.to(device=self.point_fine.weight.device, dtype=torch.float32)

    def forward(self, points) -> LidarFeatures:
        """Encode one scan ``points`` (N,3) metres in the LiDAR frame (numpy or torch)."""
        p = self._check_points(points)
        vox = voxelize(p, self.voxel_size, self.point_range)
        if vox.num_voxels == 0:
            raise ValueError(f"no point of `points` lies inside `point_range` {self.point_range}")
        ones = torch.ones(vox.num_voxels, 1, device=p.device)  # binary occupancy (supp. A)
        x = SparseTensor(vox.coords, ones, 1, vox.voxel_size, vox.origin.to(p.device))

        s1 = self.stem_blocks(self.stem(x))
        skips = [s1]
        h = s1
        for down, blocks in zip(self.down, self.enc_blocks):
            h = blocks(down(h))
            skips.append(h)
        e4, e8, e16 = skips[2], skips[3], skips[4]

        d8 = self.up8(e16, e8)
        d8 = self.fuse8(d8.replace(d8.feats + e8.feats))
        d4 = self.up4(d8, e4)
        d4 = self.fuse4(d4.replace(d4.feats + e4.feats))
        s16, s8, s4 = self.out16(e16), self.out8(d8), self.out4(d4)

        # Devoxelization: each base voxel's feature (its stride-4 ancestor + its own stem term),
        # then one gather from voxels to points.
        to4 = sparse_gather_parent(s1, s4)
        to16 = sparse_gather_parent(s1, s16)
        voxel_feats = s4.feats[to4] + self.point_fine(s1.feats)
        valid = vox.point_to_voxel >= 0
        v = vox.point_to_voxel.clamp(min=0)
        point_feats = voxel_feats[v] * valid[:, None]
        minus_one = torch.full_like(v, -1)
        point_to_s4 = torch.where(valid, to4[v], minus_one)
        point_to_s16 = torch.where(valid, to16[v], minus_one)
        return LidarFeatures(
            s16=s16,
            s8=s8,
            s4=s4,
            point_feats=point_feats,
            point_valid=valid,
            point_to_s16=point_to_s16,
            point_to_s4=point_to_s4,
        )
