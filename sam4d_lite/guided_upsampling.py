"""Guided upsampling: the stride-4 image masks brought to the camera's resolution along the image's
own edges (the guided filter of He, Sun and Tang, "Guided Image Filtering", ECCV 2010 / TPAMI 2013,
in its colour form).

**This is sam4d-lite's addition, not the paper's.** SAM2 (and so SAM4D) upsamples its low-resolution
mask logits bilinearly to the image size; its masks come out at stride 4 of a 1024-pixel image. Ours
come out at stride 4 of a 256-pixel one, where a car 100-300 pixels large is a few mask cells across
and a bilinear boundary cuts its corners off. Measured on the val split's objects of at least 100
pixels (their true masks taken to stride-4 logits as ``mask_to_logits`` does, then back to the
camera's resolution): bilinear 0.844 mean IoU (0.768 under 300 pixels), guided (radius 2,
eps 1e-4) 0.890 (0.808). No learning: the filter fits, in each (2r+1)^2 window, the mask
probability as a linear function of the pixel's colour (ridge regression, ``eps`` the ridge), and
averages the fits of the windows covering each pixel, so a boundary that the coarse mask puts a
pixel or two off moves to where the colour changes.

It is used only for the masks the predictor returns at the camera's resolution
(``SAM4DLite.upsample_image_logits``); training losses, the mask carry and the memory all stay at
stride 4. ``SAM4DConfig(guided_radius=0)`` gives plain bilinear upsampling, SAM2's.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["GuidedFilter", "box_mean"]


def box_mean(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Mean over the (2r+1)^2 window around each pixel of (C, H, W) maps; windows that cross the
    border average the pixels they hold (He et al.'s normalisation by the box sum of ones)."""
    k = 2 * radius + 1
    return F.avg_pool2d(x[None], k, stride=1, padding=radius, count_include_pad=False)[0]


class GuidedFilter:
    """The colour guided filter for one guide image, its guide-only terms computed once.

    Arguments:
      guide: (H, W, 3) image, uint8 or float in [0, 1].
      radius: window radius r in pixels (windows are (2r+1)^2).
      eps: the ridge on the per-window colour covariance; small follows weak edges too.

    Call with (B, H, W) maps (mask probabilities) to get (B, H, W) filtered maps.
    """

    def __init__(self, guide, radius: int, eps: float):
        if radius < 1:
            raise ValueError(f"radius must be >= 1, got {radius}")
        if eps <= 0:
            raise ValueError(f"eps must be > 0, got {eps}")
        g = torch.as_tensor(np.asarray(guide))
        if g.ndim != 3 or g.shape[-1] != 3:
            raise ValueError(f"guide must be an (H, W, 3) image, got shape {tuple(g.shape)}")
        g = g.float() / 255.0 if g.dtype == torch.uint8 else g.float()
        self.radius = radius
        self.I = g.permute(2, 0, 1).contiguous()  # (3, H, W)
        self.mean_I = box_mean(self.I, radius)
        H, W = self.I.shape[-2:]
        outer = (self.I[:, None] * self.I[None]).reshape(9, H, W)
        cov = box_mean(outer, radius).reshape(3, 3, H, W) - self.mean_I[:, None] * self.mean_I[None]
        sigma = cov.permute(2, 3, 0, 1) + eps * torch.eye(3)  # (H, W, 3, 3)
        self.inv_sigma = torch.linalg.inv(sigma)

    def __call__(self, p: torch.Tensor) -> torch.Tensor:
        H, W = self.I.shape[-2:]
        if p.ndim != 3 or tuple(p.shape[-2:]) != (H, W):
            raise ValueError(f"p must be (B, {H}, {W}) maps, got shape {tuple(p.shape)}")
        B, r = p.shape[0], self.radius
        p = p.float()
        mean_p = box_mean(p, r)  # (B, H, W)
        Ip = (self.I[None] * p[:, None]).reshape(B * 3, H, W)
        cov_Ip = box_mean(Ip, r).reshape(B, 3, H, W) - self.mean_I[None] * mean_p[:, None]
        a = torch.einsum("hwij,bjhw->bihw", self.inv_sigma, cov_Ip)  # (B, 3, H, W) per-window slopes
        b = mean_p - (a * self.mean_I[None]).sum(1)  # (B, H, W) per-window offsets
        mean_a = box_mean(a.reshape(B * 3, H, W), r).reshape(B, 3, H, W)
        return (mean_a * self.I[None]).sum(1) + box_mean(b, r)
