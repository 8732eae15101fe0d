"""Cross-modal mask transfer: a mask in one modality as a dense prompt in the other, by geometry.

**This is sam4d-lite's addition, not the paper's** (``SAM4DPredictor(cross_rounds=0,
cross_pickup=False, cross_refine=())`` is the paper's predictor). SAM4D answers a prompt in one modality with
masks in both through the decoder alone (Sec. 4.3, Table 1); its cross-modal figures come from
SAM2's pretrained decoder and 300k Waymo masklets. Our decoder, trained from scratch for a few
hundred CPU steps, does segment the prompted modality but barely reaches the other one: one
image click gave LiDAR mIoU 26.7 and one LiDAR click image mIoU 25.2 on the test split. It does
refine a dense mask prompt in either modality well (that is what it learns from the mask carry,
``mask_carry.py``). So the predictor hands the decoder, as the other modality's dense prompt,
the mask it already has moved across by the calibration: camera and LiDAR see the same surfaces.

- LiDAR -> image: each point's probability goes to the stride-4 cell it projects into (the
  maximum where several do). At 64 beams a car's points hit nearly every one of its cells.
- image -> LiDAR: each point takes the probability of the cell it projects into, but only inside
  a depth window: ``[z_near - DEPTH_BEFORE, z_near + DEPTH_SPAN]`` in camera depth, ``z_near``
  the ``NEAR_QUANTILE`` quantile of the depths of the points inside the mask. The ground and
  buildings seen past the mask's edge project into it as well; they lie behind the object. An
  object the LiDAR does not see (beyond its range, or hidden from it) moves nothing: at least
  ``MIN_COVER`` of the mask's cells must hold a kept point, or the window would keep whatever
  stray points land in a loose mask (measured: a far car's click mask took a nearer car's
  points, and the non-overlap rule then took that car's LiDAR mask away from it). With the true
  masks of the test split's objects the coverage is 0.9-1.0 for cars, 0.3-0.4 for a pedestrian
  and 0 for the two objects beyond the LiDAR's range.

Measured with the true masks of the test split's objects (on each one's largest frame): the
transferred LiDAR mask has mean IoU 0.75 with the true image mask, the transferred image mask
0.66 with the true LiDAR mask (the window cuts background, not the ground under a car's wheels);
the decoder refines from there. How the predictor uses it (``predictor.py``):

1. ``cross_rounds``: on a prompted frame, an object with no prompt in one modality is decoded
   again, each round with the user's prompt plus, as each modality's dense prompt, the other
   modality's mask of the round before moved across (a user's mask stays as given). The first
   round gives the unprompted modality a shape and moves nothing the other way (that modality's
   mask is still the decoder's guess from a prompt it never saw, which for an object the LiDAR
   does not see is some other surface); from the second on, the prompted one gets the other's.
2. ``cross_pickup``: on a propagated frame, a modality whose carry is empty (the object was
   judged absent there on the previous frame) while the other modality's carry holds the object
   gets that carry moved across: an object first seen by the LiDAR is picked up by the camera
   when it comes into view, and the other way round.
3. ``cross_refine``: a tracked frame is decoded a second time, each modality's dense prompt the
   higher of its own first-pass mask and the other's moved across; the image takes that second
   output (the LiDAR keeps its first: it drifts less, and taking the second lowered it on val).
4. ``lidar_support``: the tracked image logits take a share of what the LiDAR mask says about each
   cell (``lidar_support`` below): a cell the LiDAR sees is pushed towards the object if its points
   are in the LiDAR mask and away from it if they are not. Where 3 adds the LiDAR's mask as a
   prompt (a union), this also takes away: a cell whose points the LiDAR labels background (the
   road below a car the image mask has slid onto, a neighbour) has a LiDAR point to say so. The
   LiDAR masks drift less over a track than the image masks (semi-supervised, the LiDAR mIoU is
   the higher on every split), so they keep the image masks where they lie.

Clicks move too (``lift_clicks``): an image click is a ray, and the prompt fields carry it into the
LiDAR as such (a Gaussian over the points that project near the click, whatever their depth:
the car, the wall behind it and the road in front). The LiDAR itself says which surface the
pixel shows: the point nearest the camera among those projecting within ``LIFT_RADIUS`` of the
click (with ``LIFT_DEPTH_SPAN`` of slack for the beam's spacing, the one projecting closest). The
predictor adds it as a LiDAR click with the image click's label (``SAM4DPredictor(lift_clicks=...)``).
A LiDAR click needs no lifting: a 3D point projects to one pixel, which its image field already
centres on.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from .prompt_fields import point_cells, projected_points

if TYPE_CHECKING:  # pragma: no cover
    from .model import FrameFeatures

NEAR_QUANTILE = 0.1  # the object's near surface: robust to a few stray points in front of it
DEPTH_BEFORE = 0.5  # metres in front of it still kept (LiDAR noise, a mirror sticking out)
DEPTH_SPAN = 4.0  # metres behind it: a car's visible surfaces span up to its length
MIN_COVER = 0.3  # fraction of an image mask's cells the LiDAR must hit for the mask to move to it
MIN_SOURCE = 3  # cells / points above 0.5 a source mask needs for the depth window and the pickup


def lidar_to_image(probs: torch.Tensor, frame: FrameFeatures) -> torch.Tensor:
    """(B, N) per-point probabilities -> (B, h, w) stride-4 cell probabilities (max per cell, 0 where no point lands)."""
    cell, ok = point_cells(frame)
    h, w = frame.image.s4.shape[-2:]
    B = probs.shape[0]
    out = torch.zeros(B, h * w, dtype=probs.dtype, device=probs.device)
    out = out.scatter_reduce(1, cell[ok][None].expand(B, -1), probs[:, ok], "amax")
    return out.view(B, h, w)


# Cross-modal, one image click, image / LiDAR mIoU: dev (72 objects) no lift 53.6 / 47.5 -> radius 4
# 62.6 / 55.8 (8: 61.4 / 54.7), 3 clicks 65.1 / 85.0 -> 68.8 / 86.1; test (18) 52.6 / 47.9 -> 60.7 / 63.3.
LIFT_RADIUS = 4.0  # model pixels (one stride-4 cell) around an image click to look for its LiDAR point
LIFT_DEPTH_SPAN = 1.0  # metres behind the nearest of them still in the running (the closest in the image wins)


def lift_clicks(uv: torch.Tensor, frame: FrameFeatures, radius: float = LIFT_RADIUS,
                depth_span: float = LIFT_DEPTH_SPAN) -> tuple[torch.Tensor, torch.Tensor]:
    """Image clicks ``uv`` (P, 2) model pixels -> LiDAR points (Q, 3) metres in the LiDAR frame and
    the indices (Q,) of the clicks they lift (module docstring). A click no point projects near
    (the sky, a car beyond the LiDAR's range) lifts to nothing."""
    puv, z = projected_points(frame)
    pts, which = [], []
    for i, c in enumerate(uv.to(puv)):
        d = (puv - c).norm(dim=1)
        near = (d < radius) & (z > 0.1)
        if not bool(near.any()):
            continue
        front = near & (z <= z[near].min() + depth_span)
        pts.append(frame.points[int(torch.argmin(d.masked_fill(~front, float("inf"))))])
        which.append(i)
    if not pts:
        return frame.points.new_zeros((0, 3)), torch.zeros(0, dtype=torch.long)
    return torch.stack(pts), torch.tensor(which, dtype=torch.long)


SUPPORT_CLAMP = 0.05  # lidar_support's probabilities within [c, 1 - c]: logits within +-2.9


def lidar_support(probs: torch.Tensor, frame: FrameFeatures, clamp: float = SUPPORT_CLAMP) -> torch.Tensor:
    """(B, N) per-point probabilities -> (B, h, w) stride-4 logits: in each cell some points project
    into, the logit of their mean probability (clamped to [clamp, 1 - clamp]); 0, no say, in a cell
    no point reaches. Unlike ``lidar_to_image`` it says "not the object" too (module docstring, 4)."""
    cell, ok = point_cells(frame)
    h, w = frame.image.s4.shape[-2:]
    idx = cell[ok]
    total = probs.new_zeros(probs.shape[0], h * w).index_add_(1, idx, probs[:, ok])
    count = probs.new_zeros(h * w).index_add_(0, idx, probs.new_ones(idx.shape[0]))
    mean = total / count.clamp(min=1)
    return (torch.logit(mean.clamp(clamp, 1 - clamp)) * (count > 0)).view(-1, h, w)


def image_to_lidar(probs: torch.Tensor, frame: FrameFeatures) -> torch.Tensor:
    """(B, h, w) stride-4 cell probabilities -> (B, N) per-point probabilities, depth-windowed (module docstring)."""
    cell, ok = point_cells(frame)
    _, z = projected_points(frame)
    B = probs.shape[0]
    flat = probs.reshape(B, -1)
    out = flat[:, cell] * ok
    for b in range(B):
        inside = out[b] > 0.5
        if int(inside.sum()) < MIN_SOURCE:
            out[b] = 0
            continue
        near = torch.quantile(z[inside], NEAR_QUANTILE)
        out[b] = out[b] * ((z >= near - DEPTH_BEFORE) & (z <= near + DEPTH_SPAN))
        # The LiDAR must see the object the mask shows: most of its cells hold a kept point.
        hit = torch.zeros_like(flat[b], dtype=torch.bool)
        hit[cell[out[b] > 0.5]] = True
        mask_cells = flat[b] > 0.5
        if float(hit[mask_cells].float().mean()) < MIN_COVER:
            out[b] = 0
    return out


_TRANSFER = {("pts", "img"): lidar_to_image, ("img", "pts"): image_to_lidar}


def transfer(probs: torch.Tensor, source: str, target: str, frame: FrameFeatures) -> torch.Tensor:
    """B objects' probabilities in modality ``source`` ((B, h, w) stride-4 cells for ``"img"``, (B, N)
    points for ``"pts"``) as probabilities in modality ``target`` on the same frame."""
    if (source, target) not in _TRANSFER:
        raise ValueError(f"transfer goes between 'img' and 'pts', got {source!r} -> {target!r}")
    if frame.camera is None or frame.image is None:
        raise ValueError("transfer needs a frame with a camera (FrameFeatures.camera and .image)")
    return _TRANSFER[(source, target)](probs, frame)


def other(modality: str) -> str:
    return "pts" if modality == "img" else "img"


def holds_objects(probs: torch.Tensor) -> torch.Tensor:
    """(B,) whether each of B probability masks (B, ...) has enough of an object to move across
    (``MIN_SOURCE`` cells / points above 0.5)."""
    return (probs > 0.5).flatten(1).sum(1) >= MIN_SOURCE


def holds_object(probs: torch.Tensor) -> bool:
    """``holds_objects`` of one mask."""
    return bool(holds_objects(probs[None])[0])
