"""Notebook 07 (training): ``focal_loss`` and ``dice_loss``, the mask losses, graded against
``train.sigmoid_focal`` and ``train.dice``.

The training module is imported when a loss is checked, not with the checker (it is heavy)."""

from __future__ import annotations

import numpy as np
import torch

from .checker import Exercise, register


def sigmoid_focal(logits, target):
    from ..train import sigmoid_focal as reference

    return reference(logits, target)


def dice(logits, target):
    from ..train import dice as reference

    return reference(logits, target)


def loss_inputs(rng, trial):
    """Logits (B, L) and 0/1 targets; trial 1 has several rows (the losses reduce the last dim only)."""
    if trial == 0:
        shape = (1, 4)
    else:
        shape = (3 if trial == 1 else int(rng.integers(1, 5)), int(rng.integers(2, 100)))
    logits = torch.from_numpy(rng.normal(0, 3, shape).astype(np.float32))
    target = torch.from_numpy((rng.random(shape) < 0.4).astype(np.float32))
    return (logits, target), {}


def focal(logits, target, alpha_pos=0.25):
    """The focal loss with alpha_pos on positives and 1 - alpha_pos on negatives (None: no alpha)."""
    p = torch.sigmoid(logits)
    ce = torch.nn.functional.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    loss = ce * (1 - p_t) ** 2
    if alpha_pos is not None:
        loss = (alpha_pos * target + (1 - alpha_pos) * (1 - target)) * loss
    return loss.mean(-1)


def focal_no_alpha(logits, target):
    return focal(logits, target, alpha_pos=None)


register(
    Exercise(
        "focal_loss",
        sigmoid_focal,
        loss_inputs,
        notebook="07_training",
        rtol=1e-4,
        atol=1e-6,
        summary="focal_loss(logits (...,L), target (...,L)) -> (...,): mean over L of "
        "alpha_t (1 - p_t)^2 CE, alpha = 0.25 on positives, 0.75 on negatives",
        mistakes=(
            (focal_no_alpha, "the alpha weighting is missing: 0.25 for target 1, 0.75 for target 0"),
            (
                lambda logits, target: focal(logits, target, alpha_pos=0.75),
                "alpha_t is swapped: 0.25 on positives (target 1), 0.75 on negatives (target 0)",
            ),
        ),
    )
)


def dice_no_smoothing(logits, target):
    p = torch.sigmoid(logits)
    return 1 - 2 * (p * target).sum(-1) / (p.sum(-1) + target.sum(-1))


def dice_of_logits(logits, target):
    return 1 - (2 * (logits * target).sum(-1) + 1) / (logits.sum(-1) + target.sum(-1) + 1)


register(
    Exercise(
        "dice_loss",
        dice,
        loss_inputs,
        notebook="07_training",
        rtol=1e-4,
        atol=1e-6,
        summary="dice_loss(logits (...,L), target (...,L)) -> (...,): "
        "1 - (2 sum(p t) + 1) / (sum p + sum t + 1)",
        mistakes=(
            (
                dice_no_smoothing,
                (
                    "add 1 to the numerator and the denominator: it keeps an empty target "
                    "finite and matches the library"
                ),
            ),
            (dice_of_logits, "p is the probability sigmoid(logits), not the logits themselves"),
        ),
    )
)
