"""Notebook 06 (the data engine): ``vote_rate``, the fusion step's per-voxel vote rate, graded against
``engine.fusion.vote_rate``. Registering it takes the name out of ``RESERVED``."""

from __future__ import annotations

import numpy as np

from ..engine import fusion
from .checker import Exercise, register


def vote_inputs(rng, trial):
    """Observations of V voxels; voxel V - 1 is never observed (its rate is 0)."""
    V = int(rng.integers(3, 30))
    n = int(rng.integers(1, 200))
    return (rng.integers(0, V - 1, n), rng.random(n) < 0.5, V), {}


def vote_counts(voxel_ids, in_mask, num_voxels):
    return np.bincount(voxel_ids[in_mask], minlength=num_voxels).astype(np.float64)


def vote_over_n(voxel_ids, in_mask, num_voxels):
    return vote_counts(voxel_ids, in_mask, num_voxels) / len(voxel_ids)


def vote_nan_unseen(voxel_ids, in_mask, num_voxels):
    with np.errstate(invalid="ignore"):
        return vote_counts(voxel_ids, in_mask, num_voxels) / np.bincount(voxel_ids, minlength=num_voxels)


register(
    Exercise(
        "vote_rate",
        fusion.vote_rate,
        vote_inputs,
        notebook="06_data_engine",
        summary="vote_rate(voxel_ids (n,), in_mask (n,) bool, num_voxels) -> (V,) float: times a voxel was "
        "mapped to the object / times it was observed, 0 where never observed",
        mistakes=(
            (vote_counts, "divide the mapped count by how often each voxel was observed"),
            (vote_over_n, "the rate is per voxel: divide by that voxel's observations, not by all n"),
            (
                vote_nan_unseen,
                "a voxel never observed has rate 0, not 0 / 0 = NaN (np.divide(..., where=observed > 0))",
            ),
        ),
    )
)
