"""Guided upsampling: the stride-4 image masks brought to the camera's resolution along the image's
own edges (the guided filter of He, Sun and Tang, "Guided Image Filtering", ECCV 2010 / TPAMI 2013,
in its colour form).

**This is sam4d-lite's addition, not the paper's** (``extras.Extras.guided_upsampling``, off by
default). SAM2 (and so SAM4D) upsamples its low-resolution mask logits bilinearly; its masks come
out at stride 4 of a 1024-pixel image, ours at stride 4 of a 256-pixel one, where a car is a few
mask cells across and a bilinear boundary cuts its corners off. No learning: the filter fits, in
each (2r+1)^2 window, the mask probability as a linear function of the pixel's colour (ridge
regression, ``eps`` the ridge), and averages the fits of the windows covering each pixel, so a
boundary that the coarse mask puts a pixel or two off moves to where the colour changes. Only the
masks the predictor returns are filtered; training, the memory and the stored results stay at
stride 4.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["GuidedFilter", "box_mean"]


def box_mean(x: torch.Tensor, radius: int) -> torch.Tensor:
    """Mean over the (2r+1)^2 window around each pixel of (C, H, W) maps; windows that cross the
    border average the pixels they hold (He et al.'s normalisation by the box sum of ones).

    Box sums as differences of cumulative sums, one axis at a time (several times faster than a
    pooling kernel on a CPU), in float64: the filter subtracts such means from each other."""
    r = radius
    H, W = x.shape[-2:]
    c = F.pad(x.double(), (r + 1, r)).cumsum(-1)
    rows = c[..., 2 * r + 1:] - c[..., : W]
    c = F.pad(rows, (0, 0, r + 1, r)).cumsum(-2)
    sums = c[..., 2 * r + 1:, :] - c[..., : H, :]
    return (sums / (_window_counts(H, r)[:, None] * _window_counts(W, r)[None])).to(x.dtype)


def _window_counts(n: int, r: int) -> torch.Tensor:
    """(n,) pixels in the window of radius r around each index of a line of n, clipped at its ends."""
    i = torch.arange(n, dtype=torch.float64)
    return (i + r).clamp(max=n - 1) - (i - r).clamp(min=0) + 1


class GuidedFilter:
    """The colour guided filter for one guide image, its guide-only terms computed once.

    Arguments:
      guide: (H, W, 3) image, uint8 or float in [0, 1].
      radius: window radius r in pixels (windows are (2r+1)^2).
      eps: the ridge on the per-window colour covariance; small follows weak edges too.

    Call with (B, H, W) maps (mask probabilities) to get (B, H, W) filtered maps.

    The guide-only terms (window means and inverse covariances) are computed for the region a call
    filters, from the guide widened by r around it: every window centred in the region then lies in
    the widened guide (or is clipped by the image's own border, as it is in the whole image), so
    they equal the whole image's there. One call computes them once, over the box holding every
    map's crop: for one small mask that is its crop, not the whole image (a 256 px camera: the whole
    image's terms took ~8 of the 20 ms that filtering one car took on a 2-core CPU).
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
        self.radius, self.eps = radius, eps
        self.I = g.permute(2, 0, 1).contiguous()  # (3, H, W)

    def _guide_terms(self, ys: slice, xs: slice) -> tuple[torch.Tensor, torch.Tensor]:
        """The guide's window means (3, h, w) and inverse window covariances (3, 3, h, w) over the
        region (ys, xs) (the class docstring: from the guide widened by r, then cropped)."""
        H, W = self.I.shape[-2:]
        r = self.radius
        y0, y1, _ = ys.indices(H)
        x0, x1, _ = xs.indices(W)
        Y0, Y1, X0, X1 = max(0, y0 - r), min(H, y1 + r), max(0, x0 - r), min(W, x1 + r)
        I = self.I[:, Y0:Y1, X0:X1]
        h, w = I.shape[-2:]
        mean_I = box_mean(I, r)
        outer = (I[:, None] * I[None]).reshape(9, h, w)
        cov = box_mean(outer, r).reshape(3, 3, h, w) - mean_I[:, None] * mean_I[None]
        inner = (slice(y0 - Y0, y1 - Y0), slice(x0 - X0, x1 - X0))
        cov = cov[(..., *inner)] + self.eps * torch.eye(3)[:, :, None, None]
        return mean_I[(..., *inner)], _inverse_3x3(cov)

    def __call__(self, p: torch.Tensor, support: float = 0.0) -> torch.Tensor:
        """Filter (B, H, W) maps. ``support`` > 0: each map is filtered only inside the box around
        its values above ``support``, widened by 3r + 1 pixels, and kept as it is outside. Exact
        when the map is 0 outside that box: within 2r of the crop's edge every window holds only
        zeros, so its fit is 0 whether the crop cuts it or not, and a pixel within r of the edge
        averages only such fits. Masks are small, so this is most of the speed."""
        H, W = self.I.shape[-2:]
        if p.ndim != 3 or tuple(p.shape[-2:]) != (H, W):
            raise ValueError(f"p must be (B, {H}, {W}) maps, got shape {tuple(p.shape)}")
        p = p.float()
        if support <= 0:
            return self._filter(p, slice(None), slice(None))
        out = p.clone()
        m = 3 * self.radius + 1
        crops = {}
        for b in range(p.shape[0]):
            on = p[b] > support
            if not on.any():
                continue
            rows, cols = on.any(1).nonzero()[:, 0], on.any(0).nonzero()[:, 0]
            crops[b] = (max(0, int(rows[0]) - m), min(H, int(rows[-1]) + m + 1),
                        max(0, int(cols[0]) - m), min(W, int(cols[-1]) + m + 1))
        if not crops:
            return out
        # The guide's terms once, over the box holding every crop (one mask: its crop alone).
        Y0, Y1 = min(c[0] for c in crops.values()), max(c[1] for c in crops.values())
        X0, X1 = min(c[2] for c in crops.values()), max(c[3] for c in crops.values())
        mean_I, inv_sigma = self._guide_terms(slice(Y0, Y1), slice(X0, X1))
        for b, (y0, y1, x0, x1) in crops.items():
            ys, xs = slice(y0, y1), slice(x0, x1)
            local = (slice(y0 - Y0, y1 - Y0), slice(x0 - X0, x1 - X0))
            terms = (mean_I[(..., *local)], inv_sigma[(..., *local)])
            out[b, ys, xs] = self._filter(p[b: b + 1, ys, xs], ys, xs, terms)[0]
        return out

    def _filter(self, p: torch.Tensor, ys: slice, xs: slice,
                terms: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """The filter on (B, h, w) maps over the window (ys, xs) of the guide; ``terms``: the guide's
        terms there (``_guide_terms``), computed when not given."""
        B, (h, w), r = p.shape[0], p.shape[-2:], self.radius
        I = self.I[:, ys, xs]
        mean_I, inv_sigma = self._guide_terms(ys, xs) if terms is None else terms
        mean_p = box_mean(p, r)  # (B, h, w)
        Ip = (I[None] * p[:, None]).reshape(B * 3, h, w)
        cov_Ip = box_mean(Ip, r).reshape(B, 3, h, w) - mean_I[None] * mean_p[:, None]
        a = (inv_sigma[None] * cov_Ip[:, None]).sum(2)  # (B, 3, h, w) per-window slopes
        b = mean_p - (a * mean_I[None]).sum(1)  # (B, h, w) per-window offsets
        mean_a = box_mean(a.reshape(B * 3, h, w), r).reshape(B, 3, h, w)
        return (mean_a * I[None]).sum(1) + box_mean(b, r)


def _inverse_3x3(m: torch.Tensor) -> torch.Tensor:
    """Inverse of (3, 3, H, W) matrices by cofactors: elementwise over the pixels, several times
    faster on a CPU than a batched ``torch.linalg.inv`` of (H*W, 3, 3)."""
    cof = torch.empty_like(m)
    for i in range(3):
        for j in range(3):
            r0, r1 = [k for k in range(3) if k != i]
            c0, c1 = [k for k in range(3) if k != j]
            cof[j, i] = (-1) ** (i + j) * (m[r0, c0] * m[r1, c1] - m[r0, c1] * m[r1, c0])  # adjugate: transposed
    det = (m[0] * cof[:, 0]).sum(0)
    return cof / det
