"""Mask carry: the previous frame's masks, moved by the ego-motion, as the dense prompt of a
propagated frame.

**This is sam4d-lite's addition, not the paper's** (``SAM4DConfig(carry_masks=False)`` is the
paper's design). SAM4D tracks through memory attention alone (Sec. 4.4) and inherits SAM2's
tracking ability from SAM2's pretrained weights; learning to retrieve an object through
attention over memory tokens from scratch takes far more steps than a 2-core CPU budget gives
(our from-scratch clip runs tracked nothing after several hundred steps). Video segmentation
models trained from static images solve this the way MaskTrack (Perazzi et al., CVPR 2017) did:
the previous frame's mask is an extra input that the network refines. Here it enters as a mask
prompt: through the dense mask embedding SAM uses for iterative refinement, and at full
resolution through the mask channel of the prompt fields (``prompt_fields.py``; most objects are
smaller than one stride-16 token, so the dense embedding alone loses them):

- LiDAR: each previous point keeps its mask probability; the points are moved into the current
  frame by T_{t<-t'} (the same ego-motion as Eq. 8, so the carry is "motion-aware" in the
  paper's sense) and every current point takes the largest probability among the moved points in
  its own and the 26 neighbouring ``voxel`` cells. Moving objects land a little off; the decoder,
  trained on carried masks, learns to correct that from the features and the memory.
- Image: the previous stride-4 mask probabilities as they are (the camera moves with the ego;
  at 10 Hz an object shifts a few pixels between frames).

An object judged absent in a modality on the previous frame (object score <= 0) carries an
empty mask there. Memory attention (MCMA) still runs and still trains; the carry only gives the
decoder a starting point.
"""

from __future__ import annotations

import itertools

import torch

from .geometry import relative_pose, transform_points
from .prompts import ModalityPrompt, ObjectPrompt

CARRY_VOXEL = 0.5  # metres: LiDAR rescans a surface a few tens of cm away from its last samples

_OFFSETS = torch.tensor(list(itertools.product((-1, 0, 1), repeat=3)), dtype=torch.long)


def _keys(cells: torch.Tensor) -> torch.Tensor:
    """Integer cells (N, 3) -> one int64 key each (cells within +-2^20 of the origin)."""
    c = cells + (1 << 20)
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def carry_points(prev_points: torch.Tensor, prev_probs: torch.Tensor, T_t_from_prev: torch.Tensor | None,
                 points: torch.Tensor, voxel: float = CARRY_VOXEL) -> torch.Tensor:
    """Per-point probabilities of B objects carried from the previous scan to the current one.

    ``prev_points`` (N', 3) and ``prev_probs`` (B, N') on the previous frame; ``T_t_from_prev``
    (4, 4) moves previous LiDAR coordinates into the current ones (None: no ego-motion, the
    Table 6 ablation); ``points`` (N, 3) the current scan. Returns (B, N): for each current point,
    the max over moved previous points in the 3x3x3 cells of size ``voxel`` around it (0 if none).
    """
    if prev_probs.ndim != 2 or prev_probs.shape[1] != prev_points.shape[0]:
        raise ValueError(f"prev_probs must be (B, {prev_points.shape[0]}), got {tuple(prev_probs.shape)}")
    B = prev_probs.shape[0]
    moved = prev_points.double() if T_t_from_prev is None else transform_points(T_t_from_prev.double(),
                                                                                  prev_points.double())
    keys = _keys(torch.floor(moved / voxel).long())
    uniq, inv = torch.unique(keys, return_inverse=True)
    cell_max = torch.zeros(B, len(uniq), dtype=prev_probs.dtype, device=prev_probs.device)
    cell_max = cell_max.scatter_reduce(1, inv[None].expand(B, -1), prev_probs, "amax", include_self=True)
    cur = torch.floor(points.double() / voxel).long()
    out = torch.zeros(B, points.shape[0], dtype=prev_probs.dtype, device=prev_probs.device)
    for off in _OFFSETS.to(cur.device):
        k = _keys(cur + off)
        j = torch.searchsorted(uniq, k).clamp(max=len(uniq) - 1)
        hit = uniq[j] == k
        if hit.any():
            out[:, hit] = torch.maximum(out[:, hit], cell_max[:, j[hit]])
    return out


def carry_prompts(prev_masks: dict[str, torch.Tensor], prev_scores: dict[str, torch.Tensor],
                  prev_points: torch.Tensor, prev_pose: torch.Tensor, points: torch.Tensor, pose: torch.Tensor,
                  use_ego_motion: bool = True) -> list[ObjectPrompt]:
    """Dense prompts for B objects on the current frame from their previous-frame outputs.

    ``prev_masks[m]``: logits, (B, 4h, 4w) image or (B, N') points; ``prev_scores[m]`` (B,) object
    score logits; poses are the frames' ``lidar_to_world``. Returns one ``ObjectPrompt`` per object
    holding a probability mask for every modality in ``prev_masks``.
    """
    per_mod = {}
    for m, logits in prev_masks.items():
        probs = torch.sigmoid(logits.detach().float()) * (prev_scores[m].detach() > 0).float().view(-1, *[1] * (logits.ndim - 1))
        if m == "pts":
            T = relative_pose(pose, prev_pose) if use_ego_motion else None
            probs = carry_points(prev_points.to(probs.device), probs, T, points.to(probs.device))
        per_mod[m] = probs
    B = next(iter(per_mod.values())).shape[0] if per_mod else 0
    return [ObjectPrompt({m: ModalityPrompt(mask=p[b]) for m, p in per_mod.items()}) for b in range(B)]
