"""Notebook 08 (evaluation): ``boundary_map`` and ``boundary_f``, DAVIS's boundary and boundary
F-measure, graded against ``metrics.boundary_map`` and ``metrics.boundary_f``."""

from __future__ import annotations

import cv2
import numpy as np

from .. import metrics
from .checker import Exercise, _masks, register


def bmap_inputs(rng, trial):
    """Rectangles and blobs; trial 1's mask fills the image (no boundary: the border is not one) and
    trial 2's is a rectangle in the bottom-right corner, touching both borders."""
    shape = (5, 6) if trial == 0 else (int(rng.integers(4, 40)), int(rng.integers(4, 40)))
    mask = _masks(rng, shape)[1]
    if trial == 1:
        mask = np.ones(shape, bool)
    elif trial == 2:
        mask = np.zeros(shape, bool)
        mask[int(rng.integers(1, shape[0] - 1)) :, int(rng.integers(1, shape[1] - 1)) :] = True
    return (mask,), {}


def bmap_4_neighbours(mask):
    m = np.asarray(mask, bool)
    b = np.zeros_like(m)
    b[:, :-1] |= m[:, :-1] != m[:, 1:]
    b[:-1, :] |= m[:-1, :] != m[1:, :]
    return b


def bmap_outside_false(mask):
    m = np.pad(np.asarray(mask, bool), ((0, 1), (0, 1)))  # the image continued by False pixels
    c = m[:-1, :-1]
    return (c != m[:-1, 1:]) | (c != m[1:, :-1]) | (c != m[1:, 1:])


register(
    Exercise(
        "boundary_map",
        metrics.boundary_map,
        bmap_inputs,
        notebook="08_evaluation",
        summary="boundary_map(mask (H,W)) -> (H,W) bool: pixels that differ from their right, bottom or "
        "bottom-right neighbour (DAVIS seg2bmap)",
        mistakes=(
            (
                bmap_4_neighbours,
                "the bottom-right (diagonal) neighbour counts too, as in DAVIS's seg2bmap",
            ),
            (
                bmap_outside_false,
                (
                    "only neighbours inside the image count: the last row looks only right, the last column "
                    "only down, so a mask touching the border has no boundary along it"
                ),
            ),
        ),
    )
)

# -- boundary_f

# Trials 1, 3 and 4: the image (H, W) and the prediction's shift (dy, dx) from the truth. The
# diagonals give tolerances ceil(0.008 x diagonal) of 2 px (where rounding would give 1), 3 px and
# 1 px; the diagonal shifts tell a disk from a square.
BF_SHIFTED = {1: ((100, 130), (2, 0)), 3: ((160, 240), (2, 2)), 4: ((40, 60), (1, 1))}


def bf_inputs(rng, trial):
    """Pairs (pred, gt) of masks: shifted copies on images of 1, 2 and 3 px tolerance (the last with
    a stray line), an empty prediction (trial 2) and two full masks, whose boundaries are both empty
    (trial 5)."""
    t = trial % 6
    if t == 0:  # a square one pixel off: F = 1 within the 1-px tolerance of a 12 x 12 image
        gt = np.zeros((12, 12), bool)
        gt[3:9, 3:9] = True
        return (np.roll(gt, 1, axis=1), gt), {}
    if t in BF_SHIFTED:
        shape, shift = BF_SHIFTED[t]
        gt = _masks(rng, shape)[1]
        pred = np.roll(gt, shift, axis=(0, 1))
        if t == 3:  # a stray line of errors: more predicted boundary, so precision and recall differ
            pred[int(rng.integers(0, shape[0])), :] ^= True
        return (pred, gt), {}
    shape = (int(rng.integers(20, 90)), int(rng.integers(20, 90)))
    if t == 2:
        return (np.zeros(shape, bool), _masks(rng, shape)[1]), {}
    return (np.ones(shape, bool), np.ones(shape, bool)), {}


def bf_no_tolerance(pred, gt):
    return metrics.boundary_f(pred, gt, bound_th=0.0)  # a radius-0 disk: exact pixel matches only


def bf_one_pixel(pred, gt):
    return metrics.boundary_f(pred, gt, bound_th=1)  # a tolerance of 1 px whatever the image


def bf_square(pred, gt):
    """The boundary F with a square (2r+1)^2 dilation instead of the disk."""
    pb, gb = metrics.boundary_map(pred), metrics.boundary_map(gt)
    if not pb.any() or not gb.any():
        return metrics.boundary_f(pred, gt)
    r = metrics.boundary_tolerance(np.shape(pred))
    square = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    p = np.count_nonzero(pb & cv2.dilate(gb.astype(np.uint8), square).astype(bool)) / pb.sum()
    rec = np.count_nonzero(gb & cv2.dilate(pb.astype(np.uint8), square).astype(bool)) / gb.sum()
    return 0.0 if p + rec == 0 else 2 * p * rec / (p + rec)


def bf_empty_zero(pred, gt):
    empty = not metrics.boundary_map(pred).any() and not metrics.boundary_map(gt).any()
    return 0.0 if empty else metrics.boundary_f(pred, gt)


register(
    Exercise(
        "boundary_f",
        metrics.boundary_f,
        bf_inputs,
        notebook="08_evaluation",
        rtol=1e-6,
        atol=1e-6,
        summary="boundary_f(pred, gt) -> float: DAVIS boundary F; boundary pixels match within "
        "ceil(0.008 * image diagonal) pixels",
        mistakes=(
            (
                bf_no_tolerance,
                (
                    "the boundaries are compared without a tolerance: a boundary pixel counts as "
                    "matched when the other boundary lies within ceil(0.008 x diagonal) pixels "
                    "(dilate it with a disk of that radius, metrics.disk)"
                ),
            ),
            (
                bf_one_pixel,
                (
                    "the tolerance grows with the image: r = ceil(0.008 x diagonal) pixels, rounded up "
                    "(2 px from a diagonal over 125 px, 3 px over 250), not a fixed 1 px"
                ),
            ),
            (
                bf_square,
                (
                    "dilate with a disk of radius r (metrics.disk(r)), not a square: a pixel diagonally "
                    "r pixels away is farther than r"
                ),
            ),
            (bf_empty_zero, "both boundaries empty: nothing to find, nothing found, F = 1 (as DAVIS)"),
        ),
    )
)
