"""Memory encoder, object pointers and memory bank of SAM4D (Sec. 4.2 "Memory Encoder and Memory
Bank", Sec. 4.4 Eq. 8-9).

The memory encoder processes the 2D and 3D masks separately: convolutions for the image and
sparse convolutions for LiDAR downsample the mask to the stride-16 token grid; the result is
summed element-wise with the encoder's stride-16 features and a light convolutional fuser turns
the sum into a ``mem_dim``-wide memory feature per token. Next to the features, an entry keeps the
tokens' 3D geometry (``TokenGeometry``) so that memory attention can move them by the ego-motion
and re-encode them (Eq. 8), and one object pointer per modality, computed from the decoder's
mask token.

The bank keeps, per object, the entries of prompted frames (up to M used) and of unprompted
frames (the N most recent in the direction of propagation): the paper's two FIFO queues. We
store entries by frame index and select the window when a frame is tracked, rather than popping
a deque, so that reverse propagation and re-propagation after a correction see the neighbours
of the frame being tracked (SAM2 does the same); unprompted entries far from the newest one are
dropped, so memory stays bounded on long sequences and the cost per frame is flat.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from .common import MLP, LayerNorm2d
from .frame import TokenGeometry
from .prompt_encoder import ImageMaskDownsampler, LidarMaskDownsampler
from .sparse import SparseConv3d

if TYPE_CHECKING:  # pragma: no cover
    from .frame import FrameFeatures


@dataclass
class MemoryEntry:
    """One object's memory of one frame: features per modality (S_m, mem_dim), the frame's token
    geometry, its ego pose, and the object pointer (D,) per modality."""

    frame_idx: int
    is_prompted: bool
    lidar_to_world: torch.Tensor
    feats: dict[str, torch.Tensor]
    geometry: dict[str, TokenGeometry]
    obj_ptr: dict[str, torch.Tensor]


class ImageMemoryFuser(nn.Module):
    """Two residual 3x3 conv blocks over the (mask + feature) map, then a projection to mem_dim."""

    def __init__(self, d_model: int, mem_dim: int):
        super().__init__()
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.Conv2d(d_model, d_model, 3, padding=1), LayerNorm2d(d_model), nn.GELU()) for _ in range(2)
        )
        self.out = nn.Linear(d_model, mem_dim)

    def forward(self, x: torch.Tensor, frame: "FrameFeatures") -> torch.Tensor:  # x (B, T, D)
        h, w = frame.image.s16.shape[-2:]
        B, _, D = x.shape
        y = x.transpose(1, 2).reshape(B, D, h, w)
        for blk in self.blocks:
            y = y + blk(y)
        return self.out(y.flatten(2).transpose(1, 2))


class LidarMemoryFuser(nn.Module):
    """The sparse analogue: residual submanifold sparse conv blocks on the stride-16 voxels."""

    def __init__(self, d_model: int, mem_dim: int):
        super().__init__()
        self.convs = nn.ModuleList(SparseConv3d(d_model, d_model, kernel_size=3) for _ in range(2))
        self.norms = nn.ModuleList(nn.LayerNorm(d_model) for _ in range(2))
        self.out = nn.Linear(d_model, mem_dim)

    def forward(self, x: torch.Tensor, frame: "FrameFeatures") -> torch.Tensor:  # x (B, V, D)
        s16 = frame.lidar.s16
        y = x.transpose(0, 1)  # (V, B, D): sparse ops carry the object dim in the middle
        for conv, norm in zip(self.convs, self.norms):
            y = y + F.gelu(norm(conv(s16.replace(y)).feats))
        return self.out(y.transpose(0, 1))


class MemoryEncoder(nn.Module):
    """Masks of B objects on one frame -> memory features per modality (B, S_m, mem_dim).

    Arguments:
      d_model: encoder token width D.
      mem_dim: memory feature width (smaller than D: memory attention is where a CPU budget goes).
      modalities: the modalities handled.
    """

    def __init__(self, *, d_model: int, mem_dim: int, modalities: tuple[str, ...]):
        super().__init__()
        self.modalities = tuple(modalities)
        down = {"img": lambda: ImageMaskDownsampler(out_dim=d_model), "pts": lambda: LidarMaskDownsampler(out_dim=d_model)}
        fuse = {"img": ImageMemoryFuser, "pts": LidarMemoryFuser}
        self.mask_down = nn.ModuleDict({m: down[m]() for m in self.modalities})
        self.feat_proj = nn.ModuleDict({m: nn.Linear(d_model, d_model) for m in self.modalities})
        self.fuser = nn.ModuleDict({m: fuse[m](d_model, mem_dim) for m in self.modalities})

    def forward(self, masks: dict[str, torch.Tensor], frame: "FrameFeatures") -> dict[str, torch.Tensor]:
        """``masks[m]``: probabilities, (B, S, S) image at model resolution or (B, N) per point."""
        out = {}
        for m, mask in masks.items():
            x = self.mask_down[m](mask, frame) + self.feat_proj[m](frame.tokens[m])
            out[m] = self.fuser[m](x, frame)
        return out


class ObjectPointer(nn.Module):
    """Object pointers (Sec. 4.4): a projection of the chosen mask token, per modality; an object
    judged absent in a modality (object score < 0) gets a learned "no object" pointer instead, as
    SAM2 does, so memory still tells the model "it was not visible there"."""

    def __init__(self, *, d_model: int, modalities: tuple[str, ...]):
        super().__init__()
        self.proj = nn.ModuleDict({m: MLP(d_model, d_model, d_model) for m in modalities})
        self.no_obj = nn.ParameterDict({m: nn.Parameter(torch.randn(d_model) * 0.02) for m in modalities})

    def forward(self, mask_token: dict[str, torch.Tensor], object_score: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = {}
        for m, tok in mask_token.items():
            present = (object_score[m] > 0).float().unsqueeze(-1)
            out[m] = present * self.proj[m](tok) + (1 - present) * self.no_obj[m]
        return out


@dataclass
class MemoryBank:
    """Per-object memory: N unprompted and M prompted frames (the paper's two FIFO queues).

    Arguments:
      max_unprompted: N, recent unprompted frames attended to.
      max_prompted: M, prompted frames attended to (the closest in time to the current frame).
      keep: unprompted entries farther than ``keep`` frames from the newest one are dropped.
    """

    max_unprompted: int = 4
    max_prompted: int = 2
    keep: int = 16
    entries: dict[int, MemoryEntry] = field(default_factory=dict)

    def add(self, entry: MemoryEntry) -> None:
        self.entries[entry.frame_idx] = entry
        far = [f for f, e in self.entries.items() if not e.is_prompted and abs(f - entry.frame_idx) > self.keep]
        for f in far:
            del self.entries[f]

    def clear(self) -> None:
        self.entries.clear()

    def select(self, frame_idx: int, reverse: bool = False) -> list[MemoryEntry]:
        """The entries frame ``frame_idx`` attends to: up to M prompted (closest first) and up to N
        unprompted ones just before it in the direction of tracking (just after it when reverse)."""
        prompted = sorted(
            (e for e in self.entries.values() if e.is_prompted and e.frame_idx != frame_idx),
            key=lambda e: (abs(e.frame_idx - frame_idx), e.frame_idx),
        )[: self.max_prompted]
        step = 1 if reverse else -1
        unprompted = []
        f = frame_idx + step
        while len(unprompted) < self.max_unprompted and abs(f - frame_idx) <= self.keep:
            e = self.entries.get(f)
            if e is not None and not e.is_prompted:
                unprompted.append(e)
            f += step
        return prompted + unprompted

    def __len__(self) -> int:
        return len(self.entries)
