"""Image encoder: a small hierarchical backbone and an FPN-style neck (paper Sec. 4.1, supp. A).

SAM4D embeds each camera frame with SAM2's image encoder: a Hiera backbone (Hiera-S by
default) and an FPN neck. The stride-16 features feed memory attention and the mask decoder;
strides 8 and 4 (projected to D/4 and D/8 channels) help the decoder's upsampling recover
detail. The encoder runs once per frame, whatever the number of prompts (Sec. 4.1).

Lite choice: a conv/ViT hybrid instead of Hiera.
- Hiera's early stages use *local* (windowed) attention on many tokens; on a 2-core CPU and a
  small synthetic data set, 3x3 convolutions do that job faster and with a stronger inductive
  bias (locality, translation equivariance) that needs less data. So strides 4, 8 and 16 are
  residual conv stages.
- Hiera's last stages use *global* attention, which is what lets a click on one part of an
  object inform the rest. We keep that: ``num_global_blocks`` transformer blocks over the
  stride-16 tokens (64 tokens at 128x128, so attention is cheap), with a learned absolute
  position embedding as Hiera has (interpolated if the image size changes).
- The neck follows SAM2's ``FpnNeck``: 1x1 lateral convs to ``d_model``, a top-down path only into
  the coarse levels (SAM2's ``fpn_top_down_levels``; here: s16 upsampled into s8), and the
  stride-4 level lateral only. The outputs already have the decoder's widths (SAM2 projects with
  ``conv_s0``/``conv_s1``; we do it here so both modalities' encoders return D, D/4, D/8).
- LayerNorm over channels instead of BatchNorm: batch size is one frame at tracking time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "ImageEncoder", "ImageFeatures", "normalize_image"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class ImageFeatures:
    """Output of ``ImageEncoder`` for a batch of B images of size S.

    Attributes:
      s16: (B, D, S/16, S/16) tokens for memory attention and the mask decoder.
      s8: (B, D/4, S/8, S/8) high-resolution features for mask upsampling.
      s4: (B, D/8, S/4, S/4) likewise, finest.
    """

    s16: torch.Tensor
    s8: torch.Tensor
    s4: torch.Tensor


def normalize_image(image, image_size: int) -> torch.Tensor:
    """An (H,W,3) RGB image (uint8, or float in [0,1]) -> (1,3,S,S) float, ImageNet-normalised.

    Resized to a square like SAM2 (the aspect ratio is not kept) with antialiased bilinear
    interpolation, so that downscaling does not alias thin structures such as poles.
    """
    img = torch.as_tensor(np.asarray(image)) if not isinstance(image, torch.Tensor) else image
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"`image` must be an (H,W,3) RGB array, got shape {tuple(img.shape)}")
    x = img.permute(2, 0, 1)[None].float()
    if img.dtype == torch.uint8:
        x = x / 255.0
    if tuple(x.shape[-2:]) != (image_size, image_size):
        x = F.interpolate(
            x, size=(image_size, image_size), mode="bilinear", align_corners=False, antialias=True
        )
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


class LayerNorm2d(nn.Module):
    """LayerNorm over the channels of each pixel of a (B,C,H,W) map (as in SAM's neck)."""

    def __init__(self, channels: int, eps: float = 1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(x.permute(0, 2, 3, 1), x.shape[1:2], self.weight, self.bias, self.eps).permute(
            0, 3, 1, 2
        )


def conv_norm_act(in_ch: int, out_ch: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False), LayerNorm2d(out_ch), nn.GELU())


class ResidualBlock(nn.Module):
    """ResNet basic block with LayerNorm: gelu(x + norm(conv(gelu(norm(conv(x))))))."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = conv_norm_act(channels, channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, 1, 1, bias=False)
        self.norm2 = LayerNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.gelu(x + self.norm2(self.conv2(self.conv1(x))))


class GlobalBlock(nn.Module):
    """Pre-norm transformer block with global self-attention over all tokens (Hiera's last stages)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.norm2(x))


class ImageEncoder(nn.Module):
    """Conv stages at strides 4/8/16, global attention at 16, FPN neck -> s16, s8, s4 (supp. A).

    Arguments:
      d_model: width of the stride-16 output; stride 8 gets ``d_model // 4``, stride 4 ``d_model // 8``.
      image_size: the side S of the square input the position embedding is made for.
      channels: backbone widths at strides 4, 8, 16 and of the global-attention stage (stride 16).
      num_global_blocks: global self-attention blocks on the stride-16 tokens (0 = pure conv).
      depths: residual conv blocks at strides 4, 8, 16.
      num_heads: attention heads of the global blocks.
    """

    def __init__(
        self,
        *,
        d_model: int = 64,
        image_size: int = 128,
        channels: tuple[int, int, int, int] = (24, 48, 96, 128),
        num_global_blocks: int = 1,
        depths: tuple[int, int, int] = (1, 1, 2),
        num_heads: int = 4,
    ):
        super().__init__()
        if len(channels) != 4 or len(depths) != 3:
            raise ValueError(f"`channels` needs 4 entries and `depths` 3, got {channels}, {depths}")
        if d_model % 8 != 0:
            raise ValueError(f"`d_model` must be a multiple of 8, got {d_model}")
        if image_size % 16 != 0:
            raise ValueError(f"`image_size` must be a multiple of 16, got {image_size}")
        self.d_model, self.image_size = d_model, image_size
        c4, c8, c16, cg = channels
        # Patch-embedding stem to stride 4 (two stride-2 3x3 convs: cheaper than one 4x4 patchify at
        # equal receptive field, and smoother).
        self.stem = nn.Sequential(conv_norm_act(3, c4 // 2, 2), conv_norm_act(c4 // 2, c4, 2))
        self.stage4 = nn.Sequential(*[ResidualBlock(c4) for _ in range(depths[0])])
        self.stage8 = nn.Sequential(conv_norm_act(c4, c8, 2), *[ResidualBlock(c8) for _ in range(depths[1])])
        self.stage16 = nn.Sequential(
            conv_norm_act(c8, c16, 2), *[ResidualBlock(c16) for _ in range(depths[2])]
        )
        self.to_tokens = nn.Conv2d(c16, cg, 1)
        side = image_size // 16
        self.pos_embed = nn.Parameter(torch.zeros(1, cg, side, side))
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        self.global_blocks = nn.ModuleList(GlobalBlock(cg, num_heads) for _ in range(num_global_blocks))
        self.global_norm = nn.LayerNorm(cg)
        # FPN neck.
        self.lateral16 = nn.Conv2d(cg, d_model, 1)
        self.lateral8 = nn.Conv2d(c8, d_model, 1)
        self.out8 = nn.Conv2d(d_model, d_model // 4, 1)
        self.out4 = nn.Conv2d(c4, d_model // 8, 1)

    def forward(self, image: torch.Tensor) -> ImageFeatures:
        """Encode normalised images (B,3,S,S), S a multiple of 16 (see ``normalize_image``)."""
        if image.ndim != 4 or image.shape[1] != 3 or image.shape[2] % 16 or image.shape[3] % 16:
            raise ValueError(f"`image` must be (B,3,H,W) with H, W multiples of 16, got {tuple(image.shape)}")
        f4 = self.stage4(self.stem(image))
        f8 = self.stage8(f4)
        f16 = self.stage16(f8)
        t = self.to_tokens(f16)
        pos = self.pos_embed
        if pos.shape[-2:] != t.shape[-2:]:
            pos = F.interpolate(pos, size=t.shape[-2:], mode="bicubic", align_corners=False)
        t = t + pos
        b, c, h, w = t.shape
        tokens = t.flatten(2).transpose(1, 2)  # (B, h*w, C)
        for blk in self.global_blocks:
            tokens = blk(tokens)
        t = self.global_norm(tokens).transpose(1, 2).reshape(b, c, h, w)

        s16 = self.lateral16(t)
        # Top-down into stride 8 only (SAM2's fpn_top_down_levels); nearest like SAM2's neck.
        s8 = self.out8(self.lateral8(f8) + F.interpolate(s16, scale_factor=2.0, mode="nearest"))
        s4 = self.out4(f4)
        return ImageFeatures(s16=s16, s8=s8, s4=s4)
