"""Notebook 04 (MCMA, memory attention): ``relative_pose``, the ego-motion between two frames, graded
against ``geometry.relative_pose``; ``align_memory``, Eq. 8's move of memory positions, graded
against ``mcma.align_memory``; ``ego_sources``, where a still pixel was one frame earlier, graded
against ``projection.ego_sources``."""

from __future__ import annotations

import numpy as np
import torch

from ..modeling import geometry
from ..modeling.geometry import relative_pose
from ..modeling.mcma import align_memory as _align_memory
from ..projection import ego_sources
from .checker import Exercise, _camera_to_lidar, _intrinsics, _pose, register


def rel_inputs(rng, trial):
    """Two ego poses: any rotation on even trials, a yaw with a little tilt on odd ones."""
    return (_pose(rng, full=trial % 2 == 0), _pose(rng, full=trial % 2 == 0)), {}


register(
    Exercise(
        "relative_pose",
        relative_pose,
        rel_inputs,
        notebook="04_mcma",
        rtol=1e-7,
        atol=1e-7,
        summary="relative_pose(lidar_to_world_t, lidar_to_world_src) -> T_{t<-src} (4,4): maps points of "
        "frame src into frame t",
        mistakes=(
            (
                lambda Lt, Ls: relative_pose(Ls, Lt),
                "inverted: inv(L_src) @ L_t maps frame t into frame src; T_{t<-src} = inv(L_t) @ L_src",
            ),
            (
                lambda Lt, Ls: Ls @ np.linalg.inv(Lt),
                "order: first L_src (src -> world), then inv(L_t) (world -> t): inv(L_t) @ L_src",
            ),
        ),
    )
)

# -- align_memory


def align_inputs(rng, trial):
    n = 3 if trial == 0 else int(rng.integers(5, 300))
    xyz = torch.from_numpy(rng.uniform(-30, 30, (n, 3)).astype(np.float32))
    T = torch.from_numpy(relative_pose(_pose(rng, 50, full=False), _pose(rng, 50, full=False)))
    return (xyz, T), {}


def align_reference(xyz, T_t_from_src):
    return _align_memory(xyz, T_t_from_src, use_ego_motion=True)


register(
    Exercise(
        "align_memory",
        align_reference,
        align_inputs,
        notebook="04_mcma",
        rtol=1e-5,
        atol=1e-4,
        summary="align_memory(xyz (S,3) in frame t', T_t_from_src (4,4)) -> (S,3) in frame t: Eq. 8's "
        "T_{t<-t'}(x) = R x + t",
        mistakes=(
            (
                lambda xyz, T: _align_memory(xyz, geometry.se3_inverse(T), True),
                (
                    "the ego-motion is applied inverted: you moved the points by T_{t'<-t}; "
                    "use T_{t<-t'} as given"
                ),
            ),
            (lambda xyz, T: xyz.double() @ T[:3, :3] + T[:3, 3], "rotate with R (x @ R.T), not R^T"),
            (lambda xyz, T: xyz.double() @ T[:3, :3].T, "the translation T[:3, 3] is missing"),
        ),
    )
)

# -- ego_sources: Eq. 8 for one pixel of known depth: lift, move by the ego-motion, project.


def ego_inputs(rng, trial):
    K, c2l = _intrinsics(rng), _camera_to_lidar(rng)
    n = 3 if trial == 0 else int(rng.integers(5, 200))
    uv = torch.from_numpy(np.stack([rng.uniform(0, 255, n), rng.uniform(0, 191, n)], 1))
    depth = torch.from_numpy(rng.uniform(3, 60, n))
    # one frame's ego-motion: a few degrees of yaw and up to 2 m, so the points stay in view
    a = rng.uniform(-0.1, 0.1)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:3, 3] = rng.uniform(-2, 2, 3) * [1, 1, 0.1]
    return (uv, depth, torch.from_numpy(K), torch.from_numpy(c2l), torch.from_numpy(T)), {}


register(
    Exercise(
        "ego_sources",
        ego_sources,
        ego_inputs,
        notebook="04_mcma",
        rtol=1e-6,
        atol=1e-5,
        summary="ego_sources(uv (N,2), depth (N,), K, camera_to_lidar, T_prev_from_t) -> (N,2): where pixels "
        "of the current image that show something still were in the previous image",
        mistakes=(
            (
                lambda uv, d, K, c2l, T: ego_sources(uv, d, K, c2l, geometry.se3_inverse(T)),
                (
                    "the ego-motion is applied inverted: T_prev_from_t moves current LiDAR points into the "
                    "previous frame; use it as given"
                ),
            ),
            (
                lambda uv, d, K, c2l, T: ego_sources(uv, torch.ones_like(d), K, c2l, T),
                "lift each pixel at its own depth: the ray K^-1 [u, v, 1] is the point at depth 1",
            ),
        ),
    )
)
