"""Prompt encoder of SAM4D (Sec. 4.2 "Prompt Encoder and Mask Decoder", Sec. 4.3 last paragraph).

Sparse prompts (clicks and boxes) of either modality are encoded with the *same* UMPE as the
dense features (Eq. 1-5), summed with a learned embedding per prompt type and per modality:

- an image click at pixel (u, v) gets ``SinPE2D(u, v) + sum_k w_k MLP(lift(u, v, d_k))``, where
  ``w`` is the frame's predicted depth distribution sampled at that pixel;
- a LiDAR click at (x, y, z) gets ``SinPE3D(x, y, z) + MLP(x, y, z)``;
- a box is its two corners (SAM's labels 2 and 3). A LiDAR box is given as two bird's-eye-view
  corners (x, y); we place both corners at the median height of the LiDAR points inside the box
  (the ground-plane height where the box is empty), so that a BEV box has a 3D position.

The encoded prompts of both modalities are concatenated; a modality without prompts contributes
one learned placeholder token (the paper's "empty placeholder"). Objects with different prompt
counts are padded with SAM's "not a point" token, which carries no position.

Dense mask prompts are embedded by convolution for images and by sparse convolution for LiDAR,
down to the stride-16 token grids, and are added to the tokens by the mask decoder; without a
mask a learned "no mask" embedding is added instead.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from .common import LayerNorm2d
from .prompts import LABEL_PAD, ObjectPrompt
from .sparse import SparseConv3d, SparseTensor, pool_to_voxels
from .umpe import UMPE

if TYPE_CHECKING:  # pragma: no cover
    from .frame import FrameFeatures


class ImageMaskDownsampler(nn.Module):
    """(B, S, S) mask (any resolution, resized to S) -> (B, (S/16)^2, D) tokens, by four stride-2
    convolutions.

    No bias and no normalisation: an empty mask gives exactly zero, so what the embedding carries is
    the mask alone. With SAM's LayerNorm after each convolution an empty region still maps to a
    large constant vector (the normalised bias), and a small object changed its token by a fifth of
    that: too little contrast for a decoder trained from scratch to find it (docs/OPTIONS.md)."""

    def __init__(self, *, out_dim: int, hidden: tuple[int, ...] = (4, 8, 16, 32)):
        super().__init__()
        layers, c_in = [], 1
        for c in hidden:
            layers += [_he(nn.Conv2d(c_in, c, kernel_size=2, stride=2, bias=False)), nn.GELU()]
            c_in = c
        layers.append(_he(nn.Conv2d(c_in, out_dim, kernel_size=1, bias=False)))
        self.net = nn.Sequential(*layers)

    def forward(self, mask: torch.Tensor, frame: "FrameFeatures") -> torch.Tensor:
        x = mask.unsqueeze(1).float()
        S = frame.camera.image_size
        if x.shape[-2:] != (S, S):  # e.g. stride-4 logits of the decoder, for the memory encoder
            x = F.interpolate(x, size=(S, S), mode="bilinear", align_corners=False)
        x = self.net(x)
        return x.flatten(2).transpose(1, 2)


class LidarMaskDownsampler(nn.Module):
    """(B, N) per-point mask -> (B, V16, D) tokens: pooled to stride-4 voxels, then two strided
    sparse convolutions down to the stride-16 voxels of the LiDAR encoder (no bias, no
    normalisation: an empty mask gives zero, as in ``ImageMaskDownsampler``)."""

    def __init__(self, *, out_dim: int, hidden: tuple[int, int] = (8, 16)):
        super().__init__()
        self.conv1 = SparseConv3d(1, hidden[0], kernel_size=2, stride=2, bias=False)
        self.conv2 = SparseConv3d(hidden[0], hidden[1], kernel_size=2, stride=2, bias=False)
        self.proj = _he(nn.Linear(hidden[1], out_dim, bias=False))

    def forward(self, mask: torch.Tensor, frame: "FrameFeatures") -> torch.Tensor:
        lid = frame.lidar
        valid = lid.point_valid
        # (V4, B, 1): the fraction of each stride-4 voxel's points inside the mask.
        pooled = pool_to_voxels(mask[:, valid].float().T.contiguous(), lid.point_to_s4[valid], lid.s4.coords.shape[0])
        x = lid.s4.replace(pooled.unsqueeze(-1))
        x = self.conv1(x)
        x = x.replace(F.gelu(x.feats))
        x = self.conv2(x)
        check_same_coords(x, lid.s16, "LidarMaskDownsampler")
        out = self.proj(F.gelu(x.feats))  # (V16, B, D)
        return out.transpose(0, 1)


def _he(layer: nn.Module) -> nn.Module:
    """He initialisation: the mask's magnitude survives the layers (there is no norm to restore it)."""
    nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")
    return layer


def check_same_coords(a: SparseTensor, b: SparseTensor, where: str) -> None:
    """Strided sparse convs reproduce the encoder's coarser coordinates; fail loudly if not."""
    if a.coords.shape != b.coords.shape or not torch.equal(a.coords, b.coords):
        raise RuntimeError(f"{where}: downsampled voxels do not match the encoder's stride-{b.stride} voxels")


def lidar_box_corners(box_xy: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Two BEV corners (2, 2) -> (2, 3), at the median height of the points inside the box."""
    lo, hi = box_xy.min(0).values, box_xy.max(0).values
    inside = ((points[:, :2] >= lo) & (points[:, :2] <= hi)).all(1)
    z = points[inside, 2].median() if inside.any() else points[:, 2].new_tensor(0.0)
    return torch.cat([box_xy, z.expand(2, 1)], dim=1)


class PromptEncoder(nn.Module):
    """Encodes the prompts of B objects on one frame into sparse tokens and dense embeddings.

    Arguments:
      d_model: token width D.
      umpe: the model's UMPE module (shared with the features, so prompts and features live in one
        positional space).
      modalities: the modalities this model handles, e.g. ("img", "pts").
    """

    num_labels = 4  # negative, positive, box corner A, box corner B

    def __init__(self, *, d_model: int, umpe: UMPE, modalities: tuple[str, ...]):
        super().__init__()
        self.d_model = d_model
        self.modalities = tuple(modalities)
        self.umpe = umpe
        self.label_embed = nn.Embedding(self.num_labels, d_model)
        self.not_a_point = nn.Parameter(torch.randn(d_model) * 0.02)
        self.modality_embed = nn.ParameterDict({m: nn.Parameter(torch.randn(d_model) * 0.02) for m in modalities})
        self.placeholder = nn.ParameterDict({m: nn.Parameter(torch.randn(d_model) * 0.02) for m in modalities})
        self.no_mask = nn.ParameterDict({m: nn.Parameter(torch.zeros(d_model)) for m in modalities})
        downsamplers = {"img": lambda: ImageMaskDownsampler(out_dim=d_model), "pts": lambda: LidarMaskDownsampler(out_dim=d_model)}
        self.mask_downsample = nn.ModuleDict({m: downsamplers[m]() for m in modalities})
        # Box corners -> click coordinates: image corners are pixels already; LiDAR BEV corners get a height.
        self.box_lifters = {"img": lambda frame: None,
                            "pts": lambda frame: (lambda box: lidar_box_corners(box, frame.points))}

    # -- sparse prompts -------------------------------------------------------------------------
    def position_encoding(self, modality: str, coords: torch.Tensor, frame: "FrameFeatures") -> torch.Tensor:
        """UMPE of prompt coordinates: (P, 2) model pixels for img, (P, 3) metres for pts -> (P, D)."""
        if modality == "pts":
            return self.umpe.encode_pts(coords)
        cam = frame.camera
        uv_norm = (coords + 0.5) / cam.image_size  # integer pixel centres -> [0, 1] like the token grid
        xyz_bins = self.umpe.lift_pixels(coords, cam.K, cam.camera_to_lidar)
        weights = frame.depth_weights_at(coords)
        return self.umpe.encode_img(uv_norm, xyz_bins, weights)

    def encode_sparse(self, prompts: list[ObjectPrompt | None], frame: "FrameFeatures") -> torch.Tensor:
        """(B, P, D): each object's prompt tokens of every modality, padded to a common length."""
        per_object = []
        for prompt in prompts:
            toks = []
            for m in self.modalities:
                mp = prompt.by_modality.get(m) if prompt is not None else None
                sp = mp.sparse_points(self.box_lifters[m](frame)) if mp is not None else None
                if sp is None:
                    toks.append(self.placeholder[m][None])
                    continue
                coords, labels = sp
                pe = self.position_encoding(m, coords.to(self.not_a_point.device), frame)
                toks.append(pe + self.label_embed(labels.to(pe.device)) + self.modality_embed[m])
            per_object.append(torch.cat(toks))
        length = max(t.shape[0] for t in per_object)
        pad = self.not_a_point[None]
        return torch.stack([torch.cat([t, pad.expand(length - t.shape[0], -1)]) for t in per_object])

    # -- dense prompts --------------------------------------------------------------------------
    def encode_dense(self, prompts: list[ObjectPrompt | None], frame: "FrameFeatures") -> dict[str, torch.Tensor]:
        """Per modality, (B, T_m, D): the embedded mask prompt, or the learned "no mask" embedding."""
        out = {}
        for m in self.modalities:
            T = frame.tokens[m].shape[1]
            has = [p is not None and m in p.by_modality and p.by_modality[m].mask is not None for p in prompts]
            dense = self.no_mask[m].expand(len(prompts), T, -1)
            if any(has):
                idx = [i for i, h in enumerate(has) if h]
                masks = torch.stack([prompts[i].by_modality[m].mask for i in idx]).to(dense.device)
                emb = self.mask_downsample[m](masks, frame)
                dense = dense.clone()
                dense[idx] = emb
            out[m] = dense
        return out

    def forward(self, prompts: list[ObjectPrompt | None], frame: "FrameFeatures"):
        """Sparse tokens (B, P, D) and dense embeddings per modality (B, T_m, D)."""
        return self.encode_sparse(prompts, frame), self.encode_dense(prompts, frame)


__all__ = ["PromptEncoder", "LABEL_PAD", "lidar_box_corners", "LayerNorm2d"]
