"""Shared 2D/3D mask decoder of SAM4D (Sec. 4.2 and supp. A "Mask Decoder").

One two-way transformer decodes both modalities at once: its queries are SAM2's output tokens
(one object-score token per modality, an IoU token, 1 + 3 mask tokens) followed by the sparse
prompt tokens of both modalities; its keys are the memory-conditioned image tokens and LiDAR
voxel tokens concatenated, each with its UMPE encoding. Because prompts and features of both
modalities share one positional space, a click in the image can select LiDAR voxels and the
other way round: that is the cross-modal prompting of Table 1.

After the transformer each modality upsamples its tokens with its own high-resolution
features (image: transposed convs with the stride-8/4 maps, as SAM2; LiDAR: stride-16 voxels
carried to their stride-8 and stride-4 children and on to every point), and the *same* mask token
gives that object's mask in both modalities through a per-modality hypernetwork. Outputs per
modality: mask logits, predicted IoU per candidate and an object-score logit (is the object
visible in this modality at all?), plus the mask token used for the object pointer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
import torch.utils.checkpoint
from torch import nn

from .common import MLP, LayerNorm2d
from .sparse import sparse_gather_parent

if TYPE_CHECKING:  # pragma: no cover
    from .frame import FrameFeatures


class Attention(nn.Module):
    """Multi-head attention with an optional channel downsampling of q/k/v (SAM's cross-attention
    to the image runs at half width: cheaper, and as good)."""

    def __init__(self, dim: int, num_heads: int, downsample: int = 1):
        super().__init__()
        self.inner = dim // downsample
        if self.inner % num_heads:
            raise ValueError(f"dim/downsample={self.inner} must be divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.q, self.k, self.v = nn.Linear(dim, self.inner), nn.Linear(dim, self.inner), nn.Linear(dim, self.inner)
        self.out = nn.Linear(self.inner, dim)

    def forward(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        B, h = q.shape[0], self.num_heads

        def split(x):
            return x.reshape(B, x.shape[1], h, -1).transpose(1, 2)

        o = F.scaled_dot_product_attention(split(self.q(q)), split(self.k(k)), split(self.v(v)))
        return self.out(o.transpose(1, 2).reshape(B, -1, self.inner))


class TwoWayBlock(nn.Module):
    """Tokens self-attend, attend to the features, pass an MLP; then the features attend back."""

    def __init__(self, dim: int, num_heads: int, mlp_dim: int, skip_first_pe: bool):
        super().__init__()
        self.self_attn = Attention(dim, num_heads)
        self.tok_to_feat = Attention(dim, num_heads, downsample=2)
        self.feat_to_tok = Attention(dim, num_heads, downsample=2)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_dim), nn.ReLU(), nn.Linear(mlp_dim, dim))
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(4))
        self.skip_first_pe = skip_first_pe

    def forward(self, tok, feat, tok_pe, feat_pe):
        if self.skip_first_pe:  # the first layer's queries are the tokens themselves
            tok = self.norms[0](self.self_attn(tok, tok, tok))
        else:
            q = tok + tok_pe
            tok = self.norms[0](tok + self.self_attn(q, q, tok))
        tok = self.norms[1](tok + self.tok_to_feat(tok + tok_pe, feat + feat_pe, feat))
        tok = self.norms[2](tok + self.mlp(tok))
        feat = self.norms[3](feat + self.feat_to_tok(feat + feat_pe, tok + tok_pe, tok))
        return tok, feat


class TwoWayTransformer(nn.Module):
    """SAM's two-way transformer, here over the concatenated tokens of both modalities."""

    def __init__(self, *, dim: int, depth: int, num_heads: int, mlp_dim: int):
        super().__init__()
        self.blocks = nn.ModuleList(TwoWayBlock(dim, num_heads, mlp_dim, skip_first_pe=(i == 0)) for i in range(depth))
        self.final_attn = Attention(dim, num_heads, downsample=2)
        self.final_norm = nn.LayerNorm(dim)

    def forward(self, feat, feat_pe, tok):
        tok_pe = tok
        for blk in self.blocks:
            tok, feat = blk(tok, feat, tok_pe, feat_pe)
        tok = self.final_norm(tok + self.final_attn(tok + tok_pe, feat + feat_pe, feat))
        return tok, feat


def _zero(layer: nn.Module) -> nn.Module:
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class ImageUpscaler(nn.Module):
    """(B, h*w, D) tokens -> (B, L=4h*4w, D/8) per-pixel embeddings, with the stride-8/4 maps.

    The stride-8/4 encoder maps enter through 1x1 projections (SAM2's ``conv_s1`` / ``conv_s0``)
    that start at zero: a fresh upscaler is the tokens' own upsampling, so what the tokens carry
    (the prompt's object, memory's "it is here") reaches every pixel from the first step, and the
    high-resolution detail is learned on top. Added at full scale from the start, the encoder's maps
    (several times the tokens' magnitude) drown the tokens in the normalisation and the masks stop
    depending on them (docs/OPTIONS.md)."""

    def __init__(self, d_model: int):
        super().__init__()
        self.up1 = nn.ConvTranspose2d(d_model, d_model // 4, kernel_size=2, stride=2)
        self.norm1 = LayerNorm2d(d_model // 4)
        self.up2 = nn.ConvTranspose2d(d_model // 4, d_model // 8, kernel_size=2, stride=2)
        self.skip8 = _zero(nn.Conv2d(d_model // 4, d_model // 4, 1))
        self.skip4 = _zero(nn.Conv2d(d_model // 8, d_model // 8, 1))

    def forward(self, tokens: torch.Tensor, frame: "FrameFeatures") -> torch.Tensor:
        feats = frame.image
        B, _, D = tokens.shape
        h, w = feats.s16.shape[-2:]
        x = tokens.transpose(1, 2).reshape(B, D, h, w)
        x = F.gelu(self.norm1(self.up1(x) + self.skip8(feats.s8)))
        return F.gelu(self.up2(x) + self.skip4(feats.s4)).flatten(2).transpose(1, 2)

    @staticmethod
    def shape_masks(masks: torch.Tensor, frame: "FrameFeatures") -> torch.Tensor:
        """(B, K, 4h*4w) -> (B, K, 4h, 4w) stride-4 logit maps."""
        return masks.reshape(*masks.shape[:2], *frame.image.s4.shape[-2:])


class LidarUpscaler(nn.Module):
    """(B, V16, D) voxel tokens -> (B, N, D/8) per-point embeddings: each finer voxel takes its
    parent's feature plus its own encoder feature (the sparse analogue of SAM2's upscaling).

    Unlike the image's, the encoder features are added as they are: they are smaller than the
    tokens (std 0.44 against 0.78 at stride 8 on the 0.2.0 checkpoint), so they do not drown them,
    and they carry the geometry that separates an object's points from the ground in the same
    voxel, which a model trained from scratch needs from its first steps."""

    def __init__(self, d_model: int):
        super().__init__()
        self.up1 = nn.Linear(d_model, d_model // 4)
        self.norm1 = nn.LayerNorm(d_model // 4)
        self.up2 = nn.Linear(d_model // 4, d_model // 8)
        self.norm2 = nn.LayerNorm(d_model // 8)

    def forward(self, tokens: torch.Tensor, frame: "FrameFeatures") -> torch.Tensor:
        lid = frame.lidar
        parent8 = sparse_gather_parent(lid.s8, lid.s16)  # cached on the coordinate sets
        parent4 = sparse_gather_parent(lid.s4, lid.s8)
        x = self.up1(tokens)[:, parent8] + lid.s8.feats  # (B, V8, D/4)
        x = F.gelu(self.norm1(x))
        x = self.up2(x)[:, parent4] + lid.s4.feats  # (B, V4, D/8)
        x = F.gelu(self.norm2(x))
        idx = lid.point_to_s4.clamp(min=0)
        return x[:, idx] + lid.point_feats

    @staticmethod
    def shape_masks(masks: torch.Tensor, frame: "FrameFeatures") -> torch.Tensor:
        """Points outside the encoder's range are never in a mask (a fixed low logit, no gradient)."""
        return masks.masked_fill(~frame.lidar.point_valid, -20.0)


@dataclass
class DecoderOutput:
    """Per modality: ``masks`` (B, K, 4h, 4w) stride-4 logits over pixels or (B, K, N) over points,
    ``iou`` (B, K) predicted IoU, ``object_score`` (B,) logit; ``mask_tokens`` (B, K, D) the
    decoder's mask tokens for the K returned candidates."""

    masks: dict[str, torch.Tensor]
    iou: dict[str, torch.Tensor]
    object_score: dict[str, torch.Tensor]
    mask_tokens: torch.Tensor


class MaskDecoder(nn.Module):
    """Predicts masks in every modality from the conditioned tokens and the prompt tokens.

    Arguments:
      d_model: token width D.
      modalities: e.g. ("img", "pts"); each gets an upscaler, hypernetworks and heads.
      num_multimask: candidates returned with ``multimask=True`` (3, as SAM).
      depth, num_heads, mlp_dim: the two-way transformer's size.
    """

    def __init__(self, *, d_model: int, modalities: tuple[str, ...], num_multimask: int = 3,
                 depth: int = 2, num_heads: int = 4, mlp_dim: int = 256):
        super().__init__()
        self.modalities = tuple(modalities)
        self.num_mask_tokens = num_multimask + 1
        self.transformer = TwoWayTransformer(dim=d_model, depth=depth, num_heads=num_heads, mlp_dim=mlp_dim)
        n_mod = len(self.modalities)
        # Output tokens: [object score per modality] [IoU] [mask tokens].
        self.output_tokens = nn.Parameter(torch.randn(n_mod + 1 + self.num_mask_tokens, d_model) * 0.02)
        upscalers = {"img": ImageUpscaler, "pts": LidarUpscaler}
        self.upscale = nn.ModuleDict({m: upscalers[m](d_model) for m in self.modalities})
        self.hyper = nn.ModuleDict({
            m: nn.ModuleList(MLP(d_model, d_model, d_model // 8) for _ in range(self.num_mask_tokens))
            for m in self.modalities
        })
        self.iou_head = nn.ModuleDict({m: MLP(d_model, d_model, self.num_mask_tokens) for m in self.modalities})
        # RetinaNet's prior init: masks start at p = 0.01 everywhere, so that the first steps of a
        # from-scratch training do not spend themselves pushing every logit down under the focal loss.
        self.mask_bias = nn.ParameterDict({m: nn.Parameter(torch.tensor(-4.6)) for m in self.modalities})
        self.score_head = nn.ModuleDict({m: MLP(d_model, d_model, 1) for m in self.modalities})
        # Training: ``mask_logits`` keeps nothing for the backward pass and runs again during it
        # (activation checkpointing). Its per-point tensors are the decoder's largest: B objects x
        # N points x D/8 for every decoder pass of a clip (see ``TrainConfig.recompute_heads``).
        self.recompute_heads = False

    def mask_logits(self, m: str, tokens: torch.Tensor, mask_tok: torch.Tensor, frame: "FrameFeatures",
                    sel: slice) -> torch.Tensor:
        """(B, K, L) logits of modality m: its tokens upscaled to every pixel / point, dotted with
        each mask token's hypernetwork output."""
        emb = self.upscale[m](tokens, frame)  # (B, L, D/8)
        # Only the returned candidates' hypernetworks run: the others' (B, L) logits would be dropped.
        hyper = torch.stack([self.hyper[m][i](mask_tok[:, i]) for i in range(self.num_mask_tokens)[sel]], dim=1)
        return hyper @ emb.transpose(1, 2) + self.mask_bias[m]

    def forward(self, tokens: dict[str, torch.Tensor], pos: dict[str, torch.Tensor],
                dense: dict[str, torch.Tensor], sparse: torch.Tensor, frame: "FrameFeatures",
                multimask: bool) -> DecoderOutput:
        B = sparse.shape[0]
        mods = [m for m in self.modalities if m in tokens]
        lengths = [tokens[m].shape[1] for m in mods]
        feat = torch.cat([tokens[m] + dense[m] for m in mods], dim=1)
        feat_pe = torch.cat([pos[m].expand(B, -1, -1) for m in mods], dim=1)
        queries = torch.cat([self.output_tokens.expand(B, -1, -1), sparse], dim=1)
        tok, feat = self.transformer(feat, feat_pe, queries)

        n_mod = len(self.modalities)
        iou_tok = tok[:, n_mod]
        mask_tok = tok[:, n_mod + 1: n_mod + 1 + self.num_mask_tokens]
        sel = slice(1, None) if multimask else slice(0, 1)
        masks, ious, scores = {}, {}, {}
        for m, part in zip(mods, feat.split(lengths, dim=1)):
            if self.recompute_heads and torch.is_grad_enabled():
                logits = torch.utils.checkpoint.checkpoint(self.mask_logits, m, part, mask_tok, frame, sel,
                                                           use_reentrant=False)
            else:
                logits = self.mask_logits(m, part, mask_tok, frame, sel)
            masks[m] = self.upscale[m].shape_masks(logits, frame)
            ious[m] = self.iou_head[m](iou_tok)[:, sel]
            scores[m] = self.score_head[m](tok[:, self.modalities.index(m)]).squeeze(-1)
        return DecoderOutput(masks=masks, iou=ious, object_score=scores, mask_tokens=mask_tok[:, sel])
