"""Sensor models: named LiDAR beam patterns, camera rigs, and the rays they cast.

The LiDAR frame is the ego frame (x forward, y left, z up) and its origin *is the LiDAR
sensor*, mounted ``lidar_height_m`` above the ground at the centre of the ego's roof; so the
ground is at ``z = -lidar_height_m`` in that frame. Cameras use OpenCV axes (x right, y down,
z forward); ``camera_to_lidar`` maps camera coordinates to the LiDAR frame. Pixel (u, v) with
integer u, v is the *centre* of ``image[v, u]`` (OpenCV convention), so ``np.round`` of a
projection gives the pixel index.

The LiDAR scan is instantaneous (no rolling-shutter motion distortion) and its beams are
spaced uniformly in elevation between the model's limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sequence import CameraInfo, LidarInfo


@dataclass(frozen=True)
class BeamModel:
    """A spinning LiDAR: channel count, elevation limits (deg, low to high), maximum range (m)."""

    name: str
    channels: int
    elevation_deg: tuple[float, float]
    max_range_m: float
    min_range_m: float = 1.0


BEAM_MODELS: dict[str, BeamModel] = {
    "waymo64": BeamModel("waymo64", 64, (-17.6, 2.4), 75.0),
    "hdl64": BeamModel("hdl64", 64, (-24.9, 2.0), 120.0),
    "hdl32": BeamModel("hdl32", 32, (-30.67, 10.67), 100.0),
}


@dataclass(frozen=True)
class CameraMount:
    """Where a camera sits on the ego: position (x, y in the LiDAR frame; height above ground), yaw, pitch (down > 0), horizontal FOV."""

    x: float
    y: float
    height_m: float
    yaw_deg: float
    hfov_deg: float
    pitch_deg: float = 0.0


# Cameras sit at the front and side edges of the roof rack, so they do not see the ego body.
CAMERA_RIGS: dict[str, dict[str, CameraMount]] = {
    "waymo": {
        "FRONT": CameraMount(2.25, 0.0, 1.85, 0.0, 50.4),
        "FRONT_LEFT": CameraMount(2.05, 0.65, 1.85, 45.0, 50.4),
        "FRONT_RIGHT": CameraMount(2.05, -0.65, 1.85, -45.0, 50.4),
        "SIDE_LEFT": CameraMount(1.0, 0.98, 1.85, 90.0, 50.4),
        "SIDE_RIGHT": CameraMount(1.0, -0.98, 1.85, -90.0, 50.4),
    },
    "nuscenes": {
        "FRONT": CameraMount(2.35, 0.0, 1.6, 0.0, 64.0, pitch_deg=2.0),
        "FRONT_LEFT": CameraMount(2.3, 0.95, 1.6, 55.0, 70.0, pitch_deg=2.0),
        "FRONT_RIGHT": CameraMount(2.3, -0.95, 1.6, -55.0, 70.0, pitch_deg=2.0),
        "SIDE_LEFT": CameraMount(0.3, 1.02, 1.6, 110.0, 70.0, pitch_deg=2.0),
        "SIDE_RIGHT": CameraMount(0.3, -1.02, 1.6, -110.0, 70.0, pitch_deg=2.0),
    },
}


def lidar_info(model: BeamModel) -> LidarInfo:
    return LidarInfo(model.name, model.channels, tuple(float(a) for a in model.elevation_deg),
                     float(model.max_range_m))


def camera_info(name: str, mount: CameraMount, width: int, height: int, lidar_height_m: float) -> CameraInfo:
    """Intrinsics from the FOV (square pixels, centred principal point) and the mount's extrinsic."""
    fx = (width / 2) / np.tan(np.radians(mount.hfov_deg) / 2)
    K = np.array([[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1]], np.float64)
    yaw, pitch = np.radians(mount.yaw_deg), np.radians(mount.pitch_deg)
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(forward, right)  # so that right x down = forward (a right-handed camera)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, forward], 1)
    T[:3, 3] = [mount.x, mount.y, mount.height_m - lidar_height_m]
    return CameraInfo(name, int(width), int(height), K, T)


def camera_rays(cam: CameraInfo) -> tuple[np.ndarray, np.ndarray]:
    """Origin (3,) and directions (H*W, 3) in the LiDAR frame, row-major over (v, u).

    Directions have unit z in the camera frame, so the ray parameter of a hit is its z-depth.
    """
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    d = np.stack([(u - cam.K[0, 2]) / cam.K[0, 0], (v - cam.K[1, 2]) / cam.K[1, 1], np.ones_like(u, float)], -1)
    R = cam.camera_to_lidar[:3, :3]
    return cam.camera_to_lidar[:3, 3].copy(), d.reshape(-1, 3) @ R.T


def lidar_rays(model: BeamModel, columns: int) -> np.ndarray:
    """Unit directions (channels*columns, 3) in the LiDAR frame, row-major: top beam first,
    azimuth from +pi (behind) going clockwise seen from above, like a range image."""
    lo, hi = np.radians(model.elevation_deg)
    el = np.linspace(hi, lo, model.channels)
    az = np.pi - 2 * np.pi * (np.arange(columns) + 0.5) / columns
    el, az = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
