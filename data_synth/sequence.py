"""The in-memory form of a sequence, mirroring the public folder format of DESIGN.md.

A sequence folder holds ``meta.json`` and one ``frame_NNNN.npz`` per frame. The classes below
hold exactly that content, so ``load_sequence(path)`` and ``generate_sequence(config)`` return
equal objects. Conventions: right-handed, z up, metres; the LiDAR frame is the ego frame;
``lidar_to_world`` is the ego pose; ``camera_to_lidar`` is a camera extrinsic with OpenCV camera
axes (x right, y down, z forward). Instance id 0 means "no instance".
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FORMAT_NAME = "sam4d-lite-sequence"
FORMAT_VERSION = 1
CAMERA_NAMES = ("FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT")


@dataclass
class CameraInfo:
    """A pinhole camera: image size, intrinsics ``K`` (3, 3) and extrinsic ``camera_to_lidar`` (4, 4)."""

    name: str
    width: int
    height: int
    K: np.ndarray
    camera_to_lidar: np.ndarray


@dataclass
class LidarInfo:
    """A spinning LiDAR's beam model: channel count, vertical FOV in degrees (low, high), range in metres."""

    name: str
    channels: int
    vertical_fov_deg: tuple[float, float]
    max_range_m: float


@dataclass
class ClassInfo:
    id: int
    name: str


@dataclass
class InstanceInfo:
    """One instance of the scene: its id (> 0), its semantic class and whether it moves."""

    id: int
    class_id: int
    dynamic: bool


@dataclass
class Frame:
    """Everything recorded at one timestamp. Per-camera arrays are keyed by camera name.

    Arrays: ``lidar_to_world`` (4,4) float64; ``points`` (N,3) float32 in the LiDAR frame;
    ``point_instance``/``point_semantic`` (N,) int32; ``images[name]`` (H,W,3) uint8;
    ``depths[name]`` (H,W) float32 z-depth, 0 where nothing was hit; ``instance_maps[name]`` and
    ``semantic_maps[name]`` (H,W) int32; ``boxes`` (M,9) float32 rows of
    (track_id, class_id, cx, cy, cz, length, width, height, yaw) in the LiDAR frame.
    """

    index: int
    lidar_to_world: np.ndarray
    points: np.ndarray
    point_instance: np.ndarray
    point_semantic: np.ndarray
    images: dict[str, np.ndarray] = field(default_factory=dict)
    depths: dict[str, np.ndarray] = field(default_factory=dict)
    instance_maps: dict[str, np.ndarray] = field(default_factory=dict)
    semantic_maps: dict[str, np.ndarray] = field(default_factory=dict)
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 9), np.float32))


@dataclass
class Sequence:
    """A whole sequence: sensor descriptions, class and instance tables, and its frames.

    ``extra`` carries optional metadata (the generator's config, a pseudo-label provenance) that
    round-trips through ``meta.json`` under the key ``"extra"``.
    """

    frame_rate_hz: float
    lidar: LidarInfo
    cameras: dict[str, CameraInfo]
    classes: list[ClassInfo]
    instances: list[InstanceInfo]
    frames: list[Frame]
    extra: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return len(self.frames)

    @property
    def camera_names(self) -> list[str]:
        return list(self.cameras)

    def instance(self, instance_id: int) -> InstanceInfo:
        for inst in self.instances:
            if inst.id == instance_id:
                return inst
        raise KeyError(f"instance_id {instance_id} is not in this sequence")

    def class_name(self, class_id: int) -> str:
        for c in self.classes:
            if c.id == class_id:
                return c.name
        raise KeyError(f"class_id {class_id} is not in this sequence")


def _values_equal(a, b) -> bool:
    """Deep equality that treats numpy arrays by dtype, shape and exact values."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype
                and a.shape == b.shape and bool(np.array_equal(a, b)))
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(_values_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_values_equal(x, y) for x, y in zip(a, b))
    if hasattr(a, "__dataclass_fields__") and type(a) is type(b):
        return all(_values_equal(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    return bool(a == b)


def sequences_equal(a: Sequence, b: Sequence) -> bool:
    """True when two sequences hold the same tables and bit-identical frame arrays."""
    return _values_equal(a, b)


# Dataclass ``==`` would compare arrays elementwise and fail; compare them exactly instead.
for _cls in (CameraInfo, Frame, Sequence):
    _cls.__eq__ = _values_equal  # type: ignore[method-assign]
