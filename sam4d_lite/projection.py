"""Between the camera and the LiDAR: which points an image mask shows, and where a still pixel was.

Two small uses of the camera model of ``geometry`` (``project``, and ``lift``, Eq. 2 of the paper,
SAM4D, ICCV 2025, arXiv 2506.21547):

- ``mask_points``: the LiDAR points an image mask covers. Projecting the scan into the mask
  (SAM2+Project, ``evaluate.project_image_mask``) also takes in what lies behind the object on the
  same rays, the road and the walls seen past a loose mask's edge; a depth window around the
  object's near surface keeps the object.
- ``ego_sources``: where the pixels of the current image were one frame earlier, if what they
  show stands still: lift, move by the ego-motion, project. This is Eq. 8's alignment of memory
  positions (Sec. 4.4) for a single pixel with a known depth; memory attention does the same for
  each image token at its depth bins.

Pixel centres sit at integer coordinates (OpenCV, and the generator's rays): a point belongs to
the pixel ``floor(uv + 0.5)``.
"""

from __future__ import annotations

import numpy as np
import torch

from .modeling.geometry import lift, project, transform_points

__all__ = [
    "DEPTH_BEFORE",
    "DEPTH_SPAN",
    "MIN_POINTS",
    "NEAR_QUANTILE",
    "ego_sources",
    "mask_points",
    "points_in_mask",
]

NEAR_QUANTILE = 0.1  # the object's near surface: robust to a few stray points in front of it
DEPTH_BEFORE = 0.5  # metres kept in front of it (LiDAR noise, a mirror sticking out)
DEPTH_SPAN = 4.0  # metres kept behind it: a car's visible surfaces span up to its length
MIN_POINTS = 3  # fewer points in the mask than this say nothing about its depth
MIN_Z = 0.1  # metres: points closer to the camera plane, or behind it, are not in view


def points_in_mask(mask, points, K, camera_to_lidar) -> torch.Tensor:
    """Which LiDAR points (N, 3) an image ``mask`` (H, W) bool shows: (N,) bool.

    A point is shown when it projects (nearest pixel, ``K`` in the mask's pixels) into the mask, in
    front of the camera (z > ``MIN_Z``), and lies in the depth window ``[z_near - DEPTH_BEFORE,
    z_near + DEPTH_SPAN]``, ``z_near`` the ``NEAR_QUANTILE`` of the camera depths of the points
    projecting into the mask. None is shown when fewer than ``MIN_POINTS`` project into it.
    """
    m = torch.as_tensor(np.asarray(mask)).bool()
    H, W = m.shape
    uv, z = project(torch.as_tensor(points, dtype=torch.float64), K, camera_to_lidar)
    u, v = torch.floor(uv[:, 0] + 0.5).long(), torch.floor(uv[:, 1] + 0.5).long()
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (z > MIN_Z)
    inside = torch.zeros(len(z), dtype=torch.bool)
    inside[ok] = m[v[ok], u[ok]]
    if int(inside.sum()) < MIN_POINTS:
        return torch.zeros_like(inside)
    near = float(torch.quantile(z[inside], NEAR_QUANTILE))
    return inside & (z >= near - DEPTH_BEFORE) & (z <= near + DEPTH_SPAN)


def mask_points(mask, points, K, camera_to_lidar) -> torch.Tensor:
    """The LiDAR points (n, 3) an image ``mask`` (H, W) shows (``points_in_mask``), as a tensor."""
    pts = torch.as_tensor(points)
    return pts[points_in_mask(mask, pts, K, camera_to_lidar).to(pts.device)]


def ego_sources(uv, depth, K, camera_to_lidar, T_prev_from_t) -> torch.Tensor:
    """Where pixels ``uv`` (P, 2) of the current image were in the previous one: (P, 2) float64.

    Each pixel is lifted at its camera z-depth ``depth`` (P,) into the current LiDAR frame (Eq. 2),
    moved by the ego-motion ``T_prev_from_t`` (4, 4: current LiDAR frame -> previous one,
    ``geometry.relative_pose(L_prev, L_t)``) and projected again; the camera rides with the car, so
    ``K`` and ``camera_to_lidar`` are the same on both frames. Right for what stands still; an object
    that moved between the frames was somewhere else.
    """
    X = lift(torch.as_tensor(uv, dtype=torch.float64), torch.as_tensor(depth, dtype=torch.float64), K,
             camera_to_lidar)
    return project(transform_points(T_prev_from_t, X), K, camera_to_lidar)[0]
