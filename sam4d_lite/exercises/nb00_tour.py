"""Notebook 00 (the tour): ``iou``, the IoU of two boolean masks, graded against ``metrics.iou``."""

from __future__ import annotations

import numpy as np

from .. import metrics
from .checker import Exercise, _masks, register


def iou_inputs(rng, trial):
    """Image masks (H, W) on even trials, point masks (N,) on odd ones; trial 2 has both empty."""
    shape = (
        (4, 5)
        if trial == 0
        else [(rng.integers(5, 40), rng.integers(5, 40)), (rng.integers(10, 500),)][trial % 2]
    )
    pred, gt = _masks(rng, tuple(int(s) for s in shape))
    if trial == 2:  # both empty: nothing to find, nothing found
        pred, gt = np.zeros_like(pred), np.zeros_like(gt)
    return (pred, gt), {}


def iou_zero_when_empty(pred, gt):
    u = np.logical_or(pred, gt).sum()
    return float(np.logical_and(pred, gt).sum() / u) if u else 0.0


register(
    Exercise(
        "iou",
        metrics.iou,
        iou_inputs,
        notebook="00_tour",
        summary="iou(pred, gt) -> float: |pred & gt| / |pred | gt| of two boolean masks, "
        "1.0 when both are empty",
        mistakes=(
            (
                iou_zero_when_empty,
                (
                    "when both masks are empty the union is 0: the IoU is defined as 1 "
                    "(nothing to find, nothing found), as DAVIS's db_eval_iou does"
                ),
            ),
            (
                lambda p, g: float(np.logical_and(p, g).sum() / max(1, np.sum(g))),
                "that is the recall |pred & gt| / |gt|; the IoU divides by the union |pred | gt|",
            ),
        ),
    )
)
