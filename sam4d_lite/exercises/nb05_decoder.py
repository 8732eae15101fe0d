"""Notebook 05 (prompts and the mask decoder): ``model_pixels``, camera pixels to model pixels,
graded against ``frame.camera_to_model_pixels``; ``mask_points``, the LiDAR points an image mask
shows, graded against ``projection.mask_points``; ``box_mean``, window means clipped at the
border, graded against ``guided_upsampling.box_mean``."""

from __future__ import annotations

import numpy as np
import torch

from ..guided_upsampling import box_mean
from ..modeling.frame import camera_to_model_pixels
from ..modeling.geometry import project
from ..projection import mask_points
from .checker import Exercise, _camera_to_lidar, _intrinsics, register


def pix_inputs(rng, trial):
    """Clicks on camera images of several sizes; trial 1's image is not square (sx != sy)."""
    n = 2 if trial == 0 else int(rng.integers(1, 50))
    if trial == 0:
        W, H = 256, 256
    elif trial == 1:
        W, H = 320, 180
    else:
        W, H = int(rng.choice([96, 256, 320])), int(rng.choice([64, 180, 256]))
    S = 128
    uv = np.stack([rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)], 1)
    uv = torch.from_numpy(uv.astype(np.float32))
    if trial == 0:
        uv = torch.tensor([[0.0, 0.0], [255.0, 127.5]])
    return (uv, S / W, S / H), {}


register(
    Exercise(
        "model_pixels",
        camera_to_model_pixels,
        pix_inputs,
        notebook="05_prompts_decoder",
        summary="model_pixels(uv (P,2) camera pixels, sx, sy) -> (P,2) pixels of the resized model image, "
        "pixel centres at integer coordinates",
        mistakes=(
            (
                lambda uv, sx, sy: uv * uv.new_tensor([sx, sy]),
                (
                    "pixel centres sit at integer coordinates: pixel u covers [u - 0.5, u + 0.5], so it maps "
                    "to (u + 0.5) * s - 0.5, not u * s"
                ),
            ),
            (
                lambda uv, sx, sy: (uv + 0.5) * uv.new_tensor([sy, sx]) - 0.5,
                "u (the column, x) scales with sx = S / W and v (the row, y) with sy = S / H",
            ),
        ),
    )
)

# -- mask_points: from an image mask to the LiDAR (cross-modal), with a depth window.

W_IMG, H_IMG = 256, 192


def _pixels(cam, K):
    """The nearest pixel (u, v) of camera-frame points (K has no skew)."""
    return np.floor(cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]] + 0.5).astype(int)


def _on_rays(rng, obj, depths):
    """Points on the rays of random object points, at camera depths ``depths``: they land in its mask."""
    rows = obj[rng.integers(0, len(obj), len(depths))]
    return rows * (np.asarray(depths) / rows[:, 2])[:, None]


def _dilate(mask, r):
    """A boolean mask grown by r pixels (a (2r+1)^2 max)."""
    if r == 0:
        return mask
    t = torch.from_numpy(mask).float()[None, None]
    return (torch.nn.functional.max_pool2d(t, 2 * r + 1, stride=1, padding=r)[0, 0] > 0).numpy()


def _object_mask(obj, K, box):
    """The object's mask: its points' pixels, or (``box``) their bounding box clipped to the image."""
    uv = _pixels(obj, K)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < W_IMG) & (uv[:, 1] >= 0) & (uv[:, 1] < H_IMG)
    mask = np.zeros((H_IMG, W_IMG), bool)
    if box:
        (u0, v0), (u1, v1) = np.maximum(uv.min(0), 0), np.minimum(uv.max(0), [W_IMG - 1, H_IMG - 1])
        mask[v0 : v1 + 1, u0 : u1 + 1] = True
    else:
        mask[uv[ok, 1], uv[ok, 0]] = True
    return mask


def mask_points_inputs(rng, trial):
    """A camera view (camera frame) of an object at depth d, a wall 6-12 m behind it, points on the
    object's rays (behind the camera; at 0 < z <= 0.1, on the car itself; 1-3 m in front of it; on
    its far side, across the window's end) and the object's mask, loose (dots grown by trial % 3
    pixels, or the object's box on trials 2 and 4). On trial 2 the object crosses the image's right
    edge. On trial 5 the mask holds two points in front of the camera, too few to show anything."""
    K, c2l = _intrinsics(rng), _camera_to_lidar(rng)
    few = trial == 5
    n, m = (12, 12) if trial == 0 else (2 if few else int(rng.integers(40, 300)), int(rng.integers(50, 400)))
    d, w = rng.uniform(6, 20), rng.uniform(0.3, 2.0)
    x0 = (W_IMG - 1 - K[0, 2]) * d / K[0, 0] if trial == 2 else 0.0
    obj = np.stack([x0 + rng.uniform(-w / 2, w / 2, n), rng.uniform(-1, 1, n), d + rng.uniform(0, 0.5, n)], 1)
    if few:  # the second point 4.7 m behind the first, past the window's end: an answer without the
        # fewer-than-3 rule keeps one point, an answer without the window both (two different hints)
        obj[1] *= (obj[0, 2] + 4.7) / obj[1, 2]
    wz = d + rng.uniform(6, 12)
    wall = np.stack([(x0 + rng.uniform(-w, w, m)) * wz / d, rng.uniform(-1.5, 1.5, m), np.full(m, wz)], 1)
    mask = _object_mask(obj, K, box=trial in (2, 4))
    if few:  # no wall point in the mask: only the object's two points fall inside
        uv = _pixels(wall, K)
        seen = (uv[:, 0] >= 0) & (uv[:, 0] < W_IMG) & (uv[:, 1] >= 0) & (uv[:, 1] < H_IMG)
        wall = wall[~seen | ~mask[uv[:, 1].clip(0, H_IMG - 1), uv[:, 0].clip(0, W_IMG - 1)]]
    elif trial not in (2, 4):
        mask = _dilate(mask, trial % 3)  # a loose mask: the wall shows through its edge
    rays = [
        _on_rays(rng, obj, -d * rng.uniform(0.3, 1.0, max(3, n // 4))),  # behind the camera
        _on_rays(rng, obj, rng.uniform(0.01, 0.1, max(2, n // 4))),  # 0 < z <= 0.1: not in view
    ]
    if not few:
        rays.append(_on_rays(rng, obj, d - rng.uniform(1, 3, n // 20)))  # strays in front of it
        rays.append(_on_rays(rng, obj, d + rng.uniform(3.5, 4.6, n // 5)))  # its far side
    cam = np.concatenate([obj, wall, *rays])
    cam = cam[rng.permutation(len(cam))]
    lidar = cam @ c2l[:3, :3].T + c2l[:3, 3]
    return (mask, torch.from_numpy(lidar), torch.from_numpy(K), torch.from_numpy(c2l)), {}


def shown(mask, points, K, c2l, min_z=0.1, min_points=3, window=True, near=None, pixel=None):
    """``mask_points`` with one rule changed (the known mistakes below); ``min_z`` None: no depth test."""
    uv, z = project(points, K, c2l)
    uv = torch.floor(uv + 0.5) if pixel is None else pixel(uv)
    u, v = uv[:, 0].long(), uv[:, 1].long()
    H, W = mask.shape
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H) & ((z > min_z) if min_z is not None else True)
    inside = torch.zeros(len(points), dtype=torch.bool)
    inside[ok] = torch.as_tensor(mask)[v[ok], u[ok]]
    if int(inside.sum()) < min_points:
        return points[:0]
    if not window:
        return points[inside]
    z_near = float(torch.quantile(z[inside], 0.1) if near is None else near(z[inside]))
    return points[inside & (z >= z_near - 0.5) & (z <= z_near + 4.0)]


def no_window(mask, points, K, c2l):
    return shown(mask, points, K, c2l, min_points=0, window=False)


def behind_too(mask, points, K, c2l):
    return shown(mask, points, K, c2l, min_z=None, min_points=0)


register(
    Exercise(
        "mask_points",
        mask_points,
        mask_points_inputs,
        notebook="05_prompts_decoder",
        summary="mask_points(mask (H,W) bool, points (N,3), K, camera_to_lidar) -> (n,3): the LiDAR points "
        "the image mask shows (projecting into it, in front of the camera, in the depth window "
        "[z_near - 0.5, z_near + 4] m with z_near the 0.1 quantile of their depths; none if fewer than 3)",
        mistakes=(
            (
                no_window,
                (
                    "the wall behind the object projects into the mask too: keep only the depth window "
                    "from 0.5 m in front of the near surface (0.1 quantile of the depths) to 4 m behind it"
                ),
            ),
            (
                behind_too,
                (
                    "points behind the camera (z <= 0.1) project into the image too (x / z keeps its "
                    "value when both change sign): they are not in view, keep only z > 0.1"
                ),
            ),
            (
                lambda *a: shown(*a, min_z=0.0),
                (
                    "points 0.1 m or less in front of the camera plane (on the car itself) are not in view: "
                    "keep z > 0.1, not z > 0"
                ),
            ),
            (
                lambda *a: shown(*a, min_points=0),
                "fewer than 3 points in the mask say nothing about its depth: then no point is shown",
            ),
            (
                lambda *a: shown(*a, near=torch.min),
                (
                    "z_near is the 0.1 quantile of the depths (torch.quantile(z, 0.1)), not their minimum: a "
                    "few stray points in front of the object must not move the window"
                ),
            ),
            (
                lambda *a: shown(*a, pixel=torch.floor),
                (
                    "a point belongs to its nearest pixel, floor(uv + 0.5) (pixel centres sit at integer "
                    "coordinates), not floor(uv)"
                ),
            ),
        ),
    )
)

# -- box_mean


def box_inputs(rng, trial):
    """(C, H, W) maps; on trial 1 the window is wider than the image (it is clipped at both ends)."""
    if trial == 0:
        C, H, W = 1, 4, 5
    elif trial == 1:
        C, H, W = 2, 3, int(rng.integers(3, 30))
    else:
        C, H, W = int(rng.integers(1, 4)), int(rng.integers(3, 30)), int(rng.integers(3, 30))
    radius = 3 if trial == 1 else int(rng.integers(1, 4))
    return (torch.tensor(rng.random((C, H, W)), dtype=torch.float32), radius), {}


def box_mean_zero_padded(x, radius):
    k = 2 * radius + 1
    return torch.nn.functional.avg_pool2d(x[None], k, stride=1, padding=radius, count_include_pad=True)[0]


def box_mean_replicated(x, radius):
    padded = torch.nn.functional.pad(x[None], (radius,) * 4, mode="replicate")
    return torch.nn.functional.avg_pool2d(padded, 2 * radius + 1, stride=1)[0]


register(
    Exercise(
        "box_mean",
        box_mean,
        box_inputs,
        notebook="05_prompts_decoder",
        rtol=1e-5,
        atol=1e-6,
        summary="box_mean(x (C,H,W), radius) -> (C,H,W): mean over the (2r+1)^2 window around each pixel, "
        "windows clipped at the border averaging the pixels they hold",
        mistakes=(
            (
                box_mean_zero_padded,
                (
                    "near the border the window holds fewer pixels: divide by how many it holds, not by "
                    "(2r+1)^2 (that averages in zeros from outside the image and darkens the edges)"
                ),
            ),
            (
                box_mean_replicated,
                (
                    "a window crossing the border averages only the pixels inside the image: do not repeat "
                    "the edge pixels (replicate padding) to fill it"
                ),
            ),
        ),
    )
)
