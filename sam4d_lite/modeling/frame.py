"""What a frame is to the model: its inputs, its encoded features and one tracking step's output.

``FrameInput`` (a camera image with its calibration, and a LiDAR scan) goes through the encoders
once into ``FrameFeatures`` (tokens, UMPE positions, token geometry), which every prompt, object
and decoder pass of that frame reuses; ``TrackOutput`` is what one step returns for B objects.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from .image_encoder import ImageFeatures
from .lidar_encoder import LidarFeatures
from .umpe import UMPE

# SAM2's logit for "no object here": low enough that sigmoid is 0, finite so arithmetic stays sane.
NO_OBJ_LOGIT = -1024.0


@dataclass
class TokenGeometry:
    """Where a frame's stride-16 tokens are, in that frame's LiDAR coordinates.

    ``xyz``: (S, 3) voxel centres (LiDAR) or (S, K, 3) token centres lifted at K depth bins
    (image); ``uv_norm`` (S, 2) and ``weights`` (S, K) the image tokens' normalised pixel centres
    and depth distribution (None for LiDAR).
    """

    xyz: torch.Tensor
    uv_norm: torch.Tensor | None = None
    weights: torch.Tensor | None = None


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """K of an image resized by (sx, sy). Pixel centres are at integer coordinates (OpenCV, and
    the generator's rays), so a pixel u maps to (u + 0.5) * s - 0.5, and so does the principal point."""
    K = K.clone()
    K[0, 0], K[1, 1] = K[0, 0] * sx, K[1, 1] * sy
    K[0, 1] = K[0, 1] * sx
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


def camera_to_model_pixels(uv, sx: float, sy: float):
    """Camera pixels (..., 2) -> model-image pixels, with integer pixel centres (see ``scale_intrinsics``)."""
    return (uv + 0.5) * uv.new_tensor([sx, sy]) - 0.5


@dataclass
class CameraGeometry:
    """The camera as the model sees it: intrinsics scaled to the square model image."""

    name: str
    K: torch.Tensor  # (3,3) in model-image pixels
    camera_to_lidar: torch.Tensor  # (4,4)
    image_size: int  # S, model image is S x S
    orig_hw: tuple[int, int]  # (H, W) of the camera image



@dataclass
class FrameInput:
    """What one frame gives the model: a camera image with its calibration, and a LiDAR scan."""

    frame_idx: int
    lidar_to_world: np.ndarray  # (4,4) float64 ego pose
    points: np.ndarray  # (N,3) LiDAR frame
    image: np.ndarray | None = None  # (H,W,3) uint8
    camera_name: str = "FRONT"
    K: np.ndarray | None = None  # (3,3) camera pixels
    camera_to_lidar: np.ndarray | None = None  # (4,4)

    @classmethod
    def from_sequence(cls, seq, frame_idx: int, camera: str = "FRONT") -> "FrameInput":
        fr = seq.frames[frame_idx]
        cam = seq.cameras[camera]
        return cls(frame_idx=frame_idx, lidar_to_world=fr.lidar_to_world, points=fr.points,
                   image=fr.images[camera], camera_name=camera, K=cam.K, camera_to_lidar=cam.camera_to_lidar)


@dataclass
class FrameFeatures:
    """A frame after the encoders (computed once, reused by every prompt and object).

    ``tokens[m]`` (1, T_m, D) encoder tokens at stride 16; ``pos[m]`` (1, T_m, D) their UMPE;
    ``geometry[m]`` what the memory stores to re-encode the positions at a later frame.
    """

    frame_idx: int
    lidar_to_world: torch.Tensor  # (4,4) float64
    points: torch.Tensor  # (N,3)
    camera: CameraGeometry | None
    image: ImageFeatures | None
    lidar: LidarFeatures | None
    depth_prob: torch.Tensor | None  # (1, K, h, w) depth-bin distribution of the image tokens
    tokens: dict[str, torch.Tensor]
    pos: dict[str, torch.Tensor]
    geometry: dict[str, TokenGeometry]
    guide: np.ndarray | None = None  # (H, W, 3) camera image (extras.Extras.guided_upsampling)
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def cache(self, key: str, make: Callable):
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    def depth_weights_at(self, uv: torch.Tensor) -> torch.Tensor:
        """Depth-bin weights (P, K) at model pixels uv (P, 2), bilinearly sampled."""
        h, w = self.depth_prob.shape[-2:]
        weights = self.depth_prob.flatten(2).transpose(1, 2)  # (1, h*w, K)
        return UMPE.sample_depth_weights(weights, (h, w), (uv + 0.5) / self.camera.image_size)[0]


@dataclass
class TrackOutput:
    """One tracking step's result for B objects.

    ``masks[m]``: best-candidate logits, (B, 4h, 4w) for img (stride 4 of the model image) or
    (B, N) for pts; ``all_masks[m]`` every candidate (B, K, ...); ``iou[m]`` (B, K) predicted IoU;
    ``best[m]`` (B,) chosen candidate; ``object_score[m]`` (B,) logit; ``obj_ptr[m]`` (B, D).
    """

    masks: dict[str, torch.Tensor]
    all_masks: dict[str, torch.Tensor]
    iou: dict[str, torch.Tensor]
    best: dict[str, torch.Tensor]
    object_score: dict[str, torch.Tensor]
    obj_ptr: dict[str, torch.Tensor]
