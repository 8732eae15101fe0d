"""Named, fixed splits of seeds, so that every experiment in the kit uses the same data.

``train``/``val``/``test`` use the default preset; ``test-nuscenes`` is a held-out set of the
``nuscenes-like`` preset for zero-shot generalisation, and ``train-nuscenes`` the same preset's
fine-tuning set; ``dev`` is a second tuning set of the default preset, 1.5x ``val``, for
choices a 36-object val run cannot settle (an object that flips between tracked and lost moves
a val mIoU by 2 points). Seed ranges do not overlap, so no street
appears in two splits. Change nothing here without bumping ``SPLITS_VERSION``: published
numbers refer to these lists.
"""

from __future__ import annotations

from dataclasses import dataclass

from .config import SceneConfig

SPLITS_VERSION = 3  # 2: added train-nuscenes; 3: added dev (the existing lists are unchanged)


@dataclass(frozen=True)
class Split:
    """A named list of seeds with the preset and frame count its sequences are made with."""

    name: str
    seeds: tuple[int, ...]
    preset: str = "default"
    num_frames: int = 20

    def configs(self, **overrides) -> list[SceneConfig]:
        """One ``SceneConfig`` per seed (``overrides`` e.g. ``cameras=CAMERA_NAMES``)."""
        kw = {"num_frames": self.num_frames, **overrides}
        return [SceneConfig.from_preset(self.preset, seed=s, **kw) for s in self.seeds]


SPLITS: dict[str, Split] = {
    "train": Split("train", tuple(range(1000, 1048))),
    "val": Split("val", tuple(range(2000, 2008))),
    "test": Split("test", tuple(range(3000, 3016))),
    "test-nuscenes": Split("test-nuscenes", tuple(range(4000, 4016)), preset="nuscenes-like"),
    # Fine-tuning data for the generalisation experiment (paper Table 3: zero-shot vs fine-tuned).
    "train-nuscenes": Split("train-nuscenes", tuple(range(5000, 5016)), preset="nuscenes-like"),
    "dev": Split("dev", tuple(range(6000, 6012))),
}


def get_split(name: str) -> Split:
    if name not in SPLITS:
        raise ValueError(f"split: unknown split {name!r}; choose from {sorted(SPLITS)}")
    return SPLITS[name]


def split_seeds(name: str) -> tuple[int, ...]:
    """The fixed seeds of split ``name``."""
    return get_split(name).seeds


def split_configs(name: str, **overrides) -> list[SceneConfig]:
    """The configs of split ``name``, one per seed."""
    return get_split(name).configs(**overrides)
