"""Notebook 09 (prototyping): ``memory_select``, the memory bank's default rule for the frames a frame
attends to, graded against ``MemoryBank.select``."""

from __future__ import annotations

import numpy as np

from ..modeling.memory import MemoryBank, MemoryEntry
from .checker import Exercise, register


def select_inputs(rng, trial):
    """Stored prompted and unprompted frames and the frame to select for (backward, or forward on
    trials 2 and 5). Trial 1: frame_idx is prompted itself and two prompted frames are equally far
    from it; trial 3: frame_idx is stored unprompted and prompted frames lie on the walk; trial 4: an
    unprompted frame lies exactly ``keep`` frames away, with room left for it."""
    n = 5 if trial == 0 else int(rng.integers(3, 30))
    frames = rng.choice(40, size=n, replace=False)
    prompted = {int(f) for f in frames[: max(1, n // 5)]}
    unprompted = {int(f) for f in frames[max(1, n // 5) :]}
    t = int(rng.integers(0, 40))
    kw = {
        "max_unprompted": int(rng.integers(1, 6)),
        "max_prompted": int(rng.integers(1, 3)),
        "keep": int(rng.integers(4, 17)),
        "reverse": bool(trial % 3 == 2),
    }
    if trial == 1:
        t, prompted = 20, {5, 17, 20, 23}
        kw["max_prompted"] = 2
    elif trial == 3:
        t = 25
        prompted = (prompted - {20, 21, 23, 25}) | {22, 24}
        unprompted |= {20, 21, 23, 25}
        kw.update(max_unprompted=3, keep=8)
    elif trial == 4:
        t = 30
        prompted -= {24, 28}
        unprompted = {f for f in unprompted if not 24 <= f < 30} | {24, 28}
        kw.update(max_unprompted=4, keep=6)
    return (sorted(prompted), sorted(unprompted - prompted), t), kw


def select_reference(
    prompted, unprompted, frame_idx, max_unprompted=4, max_prompted=2, keep=16, reverse=False
):
    bank = MemoryBank(max_unprompted=max_unprompted, max_prompted=max_prompted, keep=keep)
    for f in [*prompted, *unprompted]:  # straight into the store: selection is the exercise, not eviction
        bank.entries[f] = MemoryEntry(f, f in prompted, None, {}, {}, {})
    return np.array([e.frame_idx for e in bank.select(frame_idx, reverse)], dtype=np.int64)


def select_no_window(
    prompted, unprompted, frame_idx, max_unprompted=4, max_prompted=2, keep=16, reverse=False
):
    return select_reference(prompted, unprompted, frame_idx, max_unprompted, max_prompted, 10**6, reverse)


def select_with_current(
    prompted, unprompted, frame_idx, max_unprompted=4, max_prompted=2, keep=16, reverse=False
):
    chosen = sorted(prompted, key=lambda f: (abs(f - frame_idx), f))[:max_prompted]  # frame_idx kept
    walk = select_reference([], unprompted, frame_idx, max_unprompted, 0, keep, reverse)
    return np.array([*chosen, *walk], dtype=np.int64)


def select_walk_from_current(
    prompted, unprompted, frame_idx, max_unprompted=4, max_prompted=2, keep=16, reverse=False
):
    step = 1 if reverse else -1
    found = [f for f in range(frame_idx, frame_idx + step * (keep + 1), step) if f in unprompted]
    head = select_reference(prompted, [], frame_idx, 0, max_prompted, keep, reverse)
    return np.array([*head, *found[:max_unprompted]], dtype=np.int64)


register(
    Exercise(
        "memory_select",
        select_reference,
        select_inputs,
        notebook="09_prototyping",
        summary="memory_select(prompted frames, unprompted frames, frame_idx, max_unprompted, max_prompted, "
        "keep, "
        "reverse) -> frame indices: up to M prompted (closest first, not frame_idx itself), then up to N "
        "unprompted walking back from frame_idx (forward when reverse), at most keep frames away",
        mistakes=(
            (
                select_no_window,
                "unprompted frames more than `keep` frames away from frame_idx are not looked at",
            ),
            (
                select_with_current,
                "frame_idx is the frame being segmented, not a memory: leave its own prompted entry out",
            ),
            (
                select_walk_from_current,
                (
                    "the walk starts one frame away, at frame_idx - 1 (frame_idx + 1 when reverse): frame_idx's "
                    "own entry is not a memory"
                ),
            ),
        ),
    )
)
