"""Evaluation metrics of SAM4D (paper Sec. 6.1, "Evaluation Metrics"): mIoU, J&F and NMP.

The paper scores promptable segmentation in camera and LiDAR streams with three numbers:

- **mIoU**, "to assess segmentation performance for both camera and LiDAR in each single
  frame". Here: the IoU of one object's predicted mask with its true mask in one frame of one
  modality; averaged over the frames where the object is present in that modality's truth;
  then averaged over objects (each object counts once, however many frames it spans).
- **J&F**, the video object segmentation metric of DAVIS 2017 (Pont-Tuset et al., 2017),
  image streams only. J is the region similarity (IoU); F the boundary F-measure (see
  `boundary_f`). Both are averaged per object over frames, then over objects, and
  J&F = (J-mean + F-mean) / 2, as in the official davis2017-evaluation code.
- **NMP**, the Number of Mismatched Predictions: "the number of instances where a predicted
  object fails to match the ground truth with an IoU below 0.01". Here: over every
  (object, frame) of a modality where the object is present in the truth, count 1 when the
  IoU of the prediction with the truth is < 0.01 (an empty prediction counts); sum over frames
  and objects. Frames where the object is absent from the truth are never counted.

Per-frame functions (`iou`, `boundary_map`, `boundary_f`, `is_mismatch`) take numpy or torch
masks, bool or 0/1; `StreamScores` collects them over a stream and reports the five numbers of
the project's evaluation JSON (`image_miou`, `image_jf`, `image_nmp`, `lidar_miou`,
`lidar_nmp`).
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

MODALITIES = ("img", "pts")  # the predictor's keys: camera pixels (H, W), LiDAR points (N,)
MASK_NDIM = {"img": 2, "pts": 1}
NMP_IOU_THRESHOLD = 0.01  # paper Sec. 6.1
DAVIS_BOUND_TH = 0.008  # davis2017-evaluation default: tolerance as a fraction of the diagonal


# --------------------------------------------------------------------------- input checks


def as_mask(x: Any, name: str) -> np.ndarray:
    """Return `x` (numpy array or torch tensor, bool or 0/1 of any dtype) as a numpy bool array.

    Raises `ValueError` naming `name` if `x` holds anything other than 0 and 1 (logits must be
    thresholded by the caller: which threshold is part of the method, not of the metric).
    """
    if hasattr(x, "detach"):  # torch tensor, without importing torch here
        x = x.detach().cpu().numpy()
    a = np.asarray(x)
    if a.dtype == bool:
        return a
    if a.dtype.kind not in "biuf":
        raise ValueError(f"{name} must be a binary mask (bool or 0/1), got dtype {a.dtype}")
    if a.size and not np.isin(a, (0, 1)).all():
        bad = a[~np.isin(a, (0, 1))].flat[0]
        raise ValueError(f"{name} must be a binary mask (bool or 0/1), found value {bad!r}")
    return a.astype(bool)


def _pair(pred: Any, gt: Any, ndim: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    p, g = as_mask(pred, "pred"), as_mask(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred and gt must have the same shape, got pred {p.shape} and gt {g.shape}")
    if ndim is not None and p.ndim != ndim:
        raise ValueError(f"pred and gt must be {ndim}-D masks, got shape {p.shape}")
    return p, g


# --------------------------------------------------------------------------- per-frame scores


def iou(pred: Any, gt: Any) -> float:
    """Intersection over union of two binary masks of the same shape (image (H,W) or points (N,)).

    This is also DAVIS's J (`db_eval_iou`): when both masks are empty the union is 0 and the
    IoU is defined as 1 (nothing to find, nothing found); one empty and one not gives 0.
    """
    p, g = _pair(pred, gt)
    union = np.count_nonzero(p | g)
    if union == 0:
        return 1.0
    return np.count_nonzero(p & g) / union


def is_mismatch(pred: Any, gt: Any, threshold: float = NMP_IOU_THRESHOLD) -> bool:
    """One NMP event: the object is present in the truth and the prediction has IoU < `threshold`.

    An object absent from the truth is never a mismatch, whatever is predicted (NMP counts
    failed associations with a true object, paper Sec. 6.1).
    """
    p, g = _pair(pred, gt)
    return bool(g.any()) and iou(p, g) < threshold


def boundary_map(mask: Any) -> np.ndarray:
    """One-pixel-wide boundary of a 2-D binary mask, with the semantics of DAVIS's `seg2bmap`.

    A pixel is a boundary pixel when it differs from its right, bottom or bottom-right
    neighbour, among those that exist: the last row looks only right, the last column only
    down, and the bottom-right corner is never boundary. So the image border is not itself a
    boundary (a mask filling the whole image has an empty boundary map), and the boundary sits
    on both sides of an edge only where a pixel's right/bottom neighbour crosses it.
    """
    m = as_mask(mask, "mask")
    if m.ndim != 2:
        raise ValueError(f"mask must be a 2-D image mask, got shape {m.shape}")
    b = np.zeros_like(m)
    b[:, :-1] |= m[:, :-1] != m[:, 1:]  # right neighbour
    b[:-1, :] |= m[:-1, :] != m[1:, :]  # bottom neighbour
    b[:-1, :-1] |= m[:-1, :-1] != m[1:, 1:]  # bottom-right neighbour
    return b


def boundary_tolerance(shape: Sequence[int], bound_th: float = DAVIS_BOUND_TH) -> int:
    """DAVIS's match tolerance in pixels: ceil(bound_th * image diagonal), or `bound_th` itself
    when it is >= 1 (then it is already in pixels, as in `db_eval_boundary`)."""
    if bound_th >= 1:
        return math.ceil(bound_th)
    h, w = shape[:2]
    return math.ceil(bound_th * math.hypot(h, w))


def disk(radius: int) -> np.ndarray:
    """Disk structuring element of DAVIS (skimage.morphology.disk): all (dy, dx) with
    dy^2 + dx^2 <= radius^2, as a (2r+1, 2r+1) uint8 array for cv2.dilate. Not cv2's
    MORPH_ELLIPSE, which is a different (rasterised ellipse) shape for the same size."""
    r = np.arange(-radius, radius + 1)
    return (r[:, None] ** 2 + r[None, :] ** 2 <= radius**2).astype(np.uint8)


def boundary_f(pred: Any, gt: Any, bound_th: float = DAVIS_BOUND_TH) -> float:
    """DAVIS 2017 boundary F-measure (`db_eval_boundary` / `f_measure`) of two (H, W) masks.

    Boundaries come from `boundary_map`. A predicted boundary pixel is matched when a true
    boundary pixel lies within the tolerance `boundary_tolerance` (ceil(0.008 x diagonal)
    pixels), tested by dilating the other boundary with a disk of that radius; likewise for
    the true boundary pixels. precision = matched predicted / predicted boundary pixels,
    recall = matched true / true boundary pixels, F = 2PR / (P + R) (0 when P + R = 0).

    Empty boundaries, exactly as DAVIS: both empty -> P = R = 1, F = 1; predicted empty and
    true not -> P = 1, R = 0, F = 0; predicted not empty and true empty -> P = 0, R = 1, F = 0.
    """
    p, g = _pair(pred, gt, ndim=2)
    pb, gb = boundary_map(p), boundary_map(g)
    n_p, n_g = np.count_nonzero(pb), np.count_nonzero(gb)
    if n_p == 0 and n_g == 0:
        return 1.0
    if n_p == 0 or n_g == 0:
        return 0.0
    kernel = disk(boundary_tolerance(p.shape, bound_th))
    # uint8 for cv2; the default border adds nothing to a dilation, so edges need no padding.
    p_dil = cv2.dilate(pb.astype(np.uint8), kernel).astype(bool)
    g_dil = cv2.dilate(gb.astype(np.uint8), kernel).astype(bool)
    precision = np.count_nonzero(pb & g_dil) / n_p
    recall = np.count_nonzero(gb & p_dil) / n_g
    if precision + recall == 0:
        return 0.0
    return 2 * precision * recall / (precision + recall)


# --------------------------------------------------------------------------- stream accumulator


@dataclass(frozen=True)
class FrameScore:
    """Scores of one object in one frame of one modality (masks are not kept)."""

    present: bool  # the object is in this frame's truth
    iou: float  # J for images
    f: float | None  # boundary F; images only


def _mean(xs: Sequence[float]) -> float:
    return float(sum(xs) / len(xs))


class StreamScores:
    """Collects per-object, per-frame predictions against truth and reports the paper's metrics.

    Objects and frames are any hashable keys: use `(sequence_name, obj_id)` to pool several
    sequences (each pair is then one object of the average), and `(frame_idx, camera)` when a
    frame has several cameras. Only scalars are kept, so a long stream costs no memory.

    Which frames count (write-up of the averages in `summary`):

    - `*_miou`: per object, mean IoU over the frames added where the object is present in that
      modality's truth; then mean over the objects present in at least one such frame. Percent.
    - `image_jf`: per object, DAVIS's J-mean and F-mean over *all* frames added for it (a frame
      where the object is absent from the truth scores J = F = 1 if nothing is predicted, 0
      otherwise, as in DAVIS); J-mean and F-mean over the same objects as mIoU; then their
      average. Percent. DAVIS itself leaves out the first (prompted) and last frame of each
      sequence: the caller chooses which frames to add, so leave out prompted frames there.
    - `*_nmp`: number of (object, frame) pairs present in the truth with IoU < 0.01. A count.

    A modality with no object present in any added frame reports None for all its keys.
    """

    def __init__(self) -> None:
        self._scores: dict[str, dict[Hashable, dict[Hashable, FrameScore]]] = {m: {} for m in MODALITIES}

    def add(self, obj_id: Hashable, frame: Hashable, modality: str, pred: Any, gt: Any) -> FrameScore:
        """Score one object's predicted mask `pred` against its true mask `gt` in one frame.

        Arguments:
          obj_id: the object (any hashable; an instance id, or (sequence, id) across sequences).
          frame: the frame (any hashable; frame index, or (frame index, camera)).
          modality: "img" for (H, W) image masks, "pts" for (N,) per-point LiDAR masks.
          pred, gt: binary masks of the same shape, numpy or torch, bool or 0/1.
        """
        if modality not in MODALITIES:
            raise ValueError(f"modality must be one of {MODALITIES}, got {modality!r}")
        p, g = _pair(pred, gt, ndim=MASK_NDIM[modality])
        frames = self._scores[modality].setdefault(obj_id, {})
        if frame in frames:
            # A second score for the same frame would silently weight it twice.
            raise ValueError(f"frame {frame!r} of object {obj_id!r} ({modality}) was already added")
        score = FrameScore(
            present=bool(g.any()), iou=iou(p, g), f=boundary_f(p, g) if modality == "img" else None
        )
        frames[frame] = score
        return score

    def add_frame(
        self,
        frame: Hashable,
        obj_ids: Sequence[Hashable],
        masks: Mapping[str, Any],
        truth: Mapping[str, Any],
    ) -> None:
        """Score every object of one frame, in the shapes the predictor yields.

        Arguments:
          frame: the frame key.
          obj_ids: the objects, in the order of the first axis of `masks[modality]`; also the
            instance ids looked up in `truth` (so they must be ints matching the id maps).
          masks: modality -> binary masks (n_obj, H, W) for "img", (n_obj, N) for "pts"
            (threshold the predictor's logits first, e.g. `logits > 0`).
          truth: modality -> instance id map, (H, W) or (N,) ints (0 = no instance); a modality
            in `masks` but not in `truth` is skipped.
        """
        for modality, stack in masks.items():
            if modality not in truth:
                continue
            ids = truth[modality]
            if hasattr(ids, "detach"):
                ids = ids.detach().cpu().numpy()
            ids = np.asarray(ids)
            stack = as_mask(stack, f"masks[{modality!r}]")
            if stack.shape[:1] != (len(obj_ids),):
                raise ValueError(
                    f"masks[{modality!r}] must have one mask per object ({len(obj_ids)}), got shape {stack.shape}"
                )
            for k, obj_id in enumerate(obj_ids):
                self.add(obj_id, frame, modality, stack[k], ids == obj_id)

    def per_object(self) -> dict[str, dict[Hashable, dict[str, float | int]]]:
        """modality -> object -> {"miou", "j", "f" (images), "nmp", "frames"}; scores in [0, 1],
        "frames" the number of frames where the object is present in the truth.

        Only objects present in the modality's truth in at least one frame appear.
        """
        out: dict[str, dict[Hashable, dict[str, float | int]]] = {}
        for modality, objects in self._scores.items():
            rows: dict[Hashable, dict[str, float | int]] = {}
            for obj_id, frames in objects.items():
                scores = list(frames.values())
                present = [s for s in scores if s.present]
                if not present:
                    continue
                row: dict[str, float | int] = {
                    "miou": _mean([s.iou for s in present]),
                    "nmp": sum(s.iou < NMP_IOU_THRESHOLD for s in present),
                    "frames": len(present),
                }
                if modality == "img":
                    row["j"] = _mean([s.iou for s in scores])
                    row["f"] = _mean([s.f for s in scores])
                rows[obj_id] = row
            out[modality] = rows
        return out

    def summary(self) -> dict[str, float | int | None]:
        """The evaluation JSON's figures: image_miou, image_jf, image_nmp, lidar_miou, lidar_nmp.

        mIoU and J&F in percent, NMP as counts, None where a modality had no data.
        """
        per = self.per_object()
        out: dict[str, float | int | None] = {}
        for modality, prefix in (("img", "image"), ("pts", "lidar")):
            rows = list(per[modality].values())
            out[f"{prefix}_miou"] = 100.0 * _mean([r["miou"] for r in rows]) if rows else None
            if modality == "img":
                # DAVIS: J-mean and F-mean over objects first, then their average.
                jf = (_mean([r["j"] for r in rows]) + _mean([r["f"] for r in rows])) / 2 if rows else None
                out["image_jf"] = 100.0 * jf if rows else None
            out[f"{prefix}_nmp"] = int(sum(r["nmp"] for r in rows)) if rows else None
        return out
