"""What sam4d-lite adds to the paper's predictor: named rules, each off unless asked for.

``SAM4DPredictor(model)`` is the paper's predictor (Sec. 4.2, as SAM2's video predictor): a
tracked frame is decoded from MCMA's memory-conditioned tokens alone. An addition is passed as
one object, so that the default path stays the paper's and every rule can be measured as an
ablation (``evaluate --extras NAME[,NAME]``; docs/RESULTS.md has paper against paper + extras):

    predictor = SAM4DPredictor(model, extras=Extras(guided_upsampling=True))
    predictor = SAM4DPredictor(model, extras=Extras.from_names("lift_clicks,memory_non_overlap"))

The rules:

* ``guided_upsampling``: returned image masks are brought from stride 4 to the camera's
  resolution by the colour guided filter of He, Sun and Tang ("Guided Image Filtering", ECCV 2010)
  instead of bilinearly, so a boundary that the coarse mask puts a pixel or two off moves to where
  the image's colour changes (``guided_upsampling.py``). Output only: memory is unchanged.
* ``lift_clicks``: an image click is also given to the LiDAR, as a click on the LiDAR point that
  projects nearest to it (the closest in depth among those within one stride-4 cell). The model
  can find an image click's object in the LiDAR through UMPE alone (Table 1); this hands it the
  point, where the depth of a thin object is ambiguous.
* ``memory_non_overlap``: SAM2's non-overlap constraint (each pixel / point positive for at most
  one object) also on the masks written to memory, not only on the returned ones (SAM2's
  ``non_overlap_masks_for_mem_enc``).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from .modeling.geometry import project
from .modeling.frame import FrameFeatures

__all__ = ["Extras", "lift_clicks"]


@dataclass(frozen=True)
class Extras:
    """The predictor's additions to the paper; all off by default (the paper's predictor)."""

    guided_upsampling: bool = False
    lift_clicks: bool = False
    memory_non_overlap: bool = False
    # The guided filter's window radius and ridge (``guided_upsampling.GuidedFilter``).
    guided_radius: int = 3
    guided_eps: float = 1e-4

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls) if f.type in (bool, "bool"))

    @classmethod
    def from_names(cls, names) -> "Extras":
        """``"a,b"`` or an iterable of names -> Extras with those rules on (empty: none)."""
        if isinstance(names, str):
            names = [n for n in names.replace(" ", "").split(",") if n]
        names = list(names or [])
        bad = [n for n in names if n not in cls.names()]
        if bad:
            raise ValueError(f"extras must be names from {list(cls.names())}, got {bad}")
        return cls(**{n: True for n in names})

    def enabled(self) -> list[str]:
        return [n for n in self.names() if getattr(self, n)]

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# ``lift_clicks``: how far (model pixels, one stride-4 cell) around an image click a LiDAR point may
# project, and how far behind the nearest such point (metres) another still counts as the click's.
LIFT_RADIUS = 4.0
LIFT_DEPTH_SPAN = 1.0


def lift_clicks(uv: torch.Tensor, frame: FrameFeatures) -> tuple[torch.Tensor, torch.Tensor]:
    """Image clicks ``uv`` (P, 2) in model pixels -> LiDAR points (Q, 3) in the LiDAR frame and the
    indices (Q,) of the clicks they lift. A click that no point projects near (the sky, a car
    beyond the LiDAR's range) lifts to nothing."""
    cam = frame.camera
    puv, z = project(frame.points, cam.K, cam.camera_to_lidar)
    pts, which = [], []
    for i, c in enumerate(uv.to(puv)):
        d = (puv - c).norm(dim=1)
        near = (d < LIFT_RADIUS) & (z > 0.1)
        if not bool(near.any()):
            continue
        front = near & (z <= z[near].min() + LIFT_DEPTH_SPAN)  # the surface the click is on, not behind it
        pts.append(frame.points[int(torch.argmin(d.masked_fill(~front, float("inf"))))])
        which.append(i)
    if not pts:
        return frame.points.new_zeros((0, 3)), torch.zeros(0, dtype=torch.long)
    return torch.stack(pts), torch.tensor(which, dtype=torch.long)



def lifted_prompt(call, frame: FrameFeatures):
    """``Extras.lift_clicks`` on one object's prompt (an ``ObjectPrompt``): its image clicks also
    given to the LiDAR, when the LiDAR has no click or box of its own."""
    img, pts = call.by_modality.get("img"), call.by_modality.get("pts")
    if img is None or img.points is None or (pts is not None and (pts.points is not None or pts.box is not None)):
        return call
    xyz, which = lift_clicks(img.points, frame)
    if len(which):
        call.get("pts").points, call.get("pts").labels = xyz, img.labels[which]
    return call
