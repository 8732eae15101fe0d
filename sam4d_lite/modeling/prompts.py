"""Typed prompt containers shared by the predictor, the prompt encoder and the trainer.

A prompt for one object on one frame may hold clicks, a box and a mask in each modality
(``"img"``: pixels of the model's resized image; ``"pts"``: metres in the LiDAR frame). The
classes validate their inputs so that a bad click fails where the user made it, with the
argument named, instead of deep inside attention.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

MODALITIES = ("img", "pts")

# Point labels, as SAM: 0 negative click, 1 positive click, 2/3 the two box corners,
# -1 padding ("not a point").
LABEL_PAD, LABEL_NEG, LABEL_POS, LABEL_BOX_A, LABEL_BOX_B = -1, 0, 1, 2, 3


def check_modality(modality: str) -> str:
    if modality not in MODALITIES:
        raise ValueError(f"modality must be one of {MODALITIES} ('img' camera, 'pts' LiDAR), got {modality!r}")
    return modality


@dataclass
class ModalityPrompt:
    """Prompts of one object in one modality on one frame.

    ``points`` (P, 2) pixels for ``img`` or (P, 3) metres for ``pts``; ``labels`` (P,) in {0, 1};
    ``box`` (2, 2) pixels / (2, 3) metres, two opposite corners; ``mask`` (H, W) for ``img`` at the
    model's image resolution or (N,) per LiDAR point for ``pts``, float in [0, 1].
    """

    points: torch.Tensor | None = None
    labels: torch.Tensor | None = None
    box: torch.Tensor | None = None
    mask: torch.Tensor | None = None

    def is_empty(self) -> bool:
        return self.points is None and self.box is None and self.mask is None

    def sparse_points(self, lift_box=None) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Clicks and box corners as one point list with SAM labels (box corners last, labels 2, 3).
        ``lift_box`` turns box corners into click coordinates where they differ (LiDAR: BEV corners
        get a height)."""
        pts, lab = [], []
        if self.points is not None and len(self.points):
            pts.append(self.points.float())
            lab.append(self.labels.long())
        if self.box is not None:
            pts.append((lift_box(self.box) if lift_box is not None else self.box).float())
            lab.append(torch.tensor([LABEL_BOX_A, LABEL_BOX_B]))
        if not pts:
            return None
        return torch.cat(pts), torch.cat(lab)


@dataclass
class ObjectPrompt:
    """All prompts of one object on one frame, keyed by modality."""

    by_modality: dict[str, ModalityPrompt] = field(default_factory=dict)

    def get(self, modality: str) -> ModalityPrompt:
        return self.by_modality.setdefault(check_modality(modality), ModalityPrompt())

    def is_empty(self) -> bool:
        return all(p.is_empty() for p in self.by_modality.values())

    def modalities(self) -> list[str]:
        return [m for m, p in self.by_modality.items() if not p.is_empty()]
