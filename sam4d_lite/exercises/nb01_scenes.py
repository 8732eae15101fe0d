"""Notebook 01 (synthetic scenes): ``project``, LiDAR points into a camera, graded against
``geometry.project``; ``lidar_rays``, a spinning LiDAR's beam directions, graded against
``data_synth.sensors.lidar_rays``."""

from __future__ import annotations

import numpy as np

from data_synth.sensors import BeamModel
from data_synth.sensors import lidar_rays as _lidar_rays

from ..modeling.geometry import project
from .checker import Exercise, _camera_to_lidar, _intrinsics, register


def project_inputs(rng, trial):
    """Points 2-60 m in front of a random roof camera, given in the LiDAR frame."""
    K, c2l = _intrinsics(rng), _camera_to_lidar(rng)
    n = 3 if trial == 0 else int(rng.integers(10, 200))
    cam = np.stack([rng.uniform(-8, 8, n), rng.uniform(-3, 3, n), rng.uniform(2, 60, n)], 1)
    xyz = cam @ c2l[:3, :3].T + c2l[:3, 3]
    return (xyz, K, c2l), {}


def project_wrong_extrinsic(xyz, K, c2l):
    cam = xyz @ c2l[:3, :3].T + c2l[:3, 3]  # camera_to_lidar used as if it were lidar_to_camera
    pix = cam @ K.T
    return pix[:, :2] / pix[:, 2:3], cam[:, 2]


def project_distance(xyz, K, c2l):
    uv, _ = project(xyz, K, c2l)
    return uv, np.linalg.norm(xyz - c2l[:3, 3], axis=1)  # the range, not the z-depth


register(
    Exercise(
        "project",
        project,
        project_inputs,
        notebook="01_synthetic_scenes",
        rtol=1e-6,
        atol=1e-6,
        summary="project(xyz_lidar (N,3), K (3,3), camera_to_lidar (4,4)) -> (uv (N,2) pixels, z (N,) depth)",
        mistakes=(
            (
                project_wrong_extrinsic,
                (
                    "camera_to_lidar maps camera coordinates to the LiDAR frame; to go "
                    "from the LiDAR into the camera use its inverse (geometry.se3_inverse)"
                ),
            ),
            (
                project_distance,
                (
                    "z is the camera z-depth (the point's third camera coordinate), not its distance "
                    "from the camera"
                ),
            ),
        ),
    )
)


def rays_inputs(rng, trial):
    if trial == 0:
        return (2, (-10.0, 2.0), 4), {}
    lo = rng.uniform(-30, -5)
    return (int(rng.integers(2, 64)), (lo, rng.uniform(lo + 5, 12)), int(rng.integers(4, 256))), {}


def rays_reference(channels, elevation_deg, columns):
    return _lidar_rays(BeamModel("exercise", channels, tuple(elevation_deg), 100.0), columns)


def _rays(elevations, azimuths):
    el, az = np.meshgrid(elevations, azimuths, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)


def rays_bottom_first(channels, elevation_deg, columns):
    lo, hi = np.radians(elevation_deg)
    return _rays(np.linspace(lo, hi, channels), np.pi - 2 * np.pi * (np.arange(columns) + 0.5) / columns)


def rays_column_edges(channels, elevation_deg, columns):
    lo, hi = np.radians(elevation_deg)
    return _rays(np.linspace(hi, lo, channels), np.pi - 2 * np.pi * np.arange(columns) / columns)


register(
    Exercise(
        "lidar_rays",
        rays_reference,
        rays_inputs,
        notebook="01_synthetic_scenes",
        summary="lidar_rays(channels, (elev_low_deg, elev_high_deg), columns) -> (channels*columns, 3) unit "
        "directions: top beam first, azimuth pi - 2 pi (c + 0.5) / columns",
        mistakes=(
            (rays_bottom_first, "rows go from the top beam (highest elevation) down, like a range image"),
            (
                rays_column_edges,
                (
                    "a column's ray points at the column's centre: azimuth pi - 2 pi (c + 0.5) / columns, "
                    "not pi - 2 pi c / columns"
                ),
            ),
        ),
    )
)
