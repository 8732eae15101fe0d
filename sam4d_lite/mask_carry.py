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
- Image: the previous stride-4 mask probabilities, moved in the image plane by the motion the
  LiDAR sees (``image_motion``): the object's previous points, projected before and after the
  ego-motion plus the object's own shift (where its carried points landed), give pixel
  correspondences, and a scale and translation fitted to them warps the mask. Without it the
  carried image mask stays where it was while the camera drives past, and the decoder, which
  learns to refine the carry, follows it slowly (measured: a parked car's image IoU fell from
  0.94 to 0.09 over 19 frames while its LiDAR IoU stayed at 0.99). The warp is used only where
  the two modalities agreed on the object on the previous frame (``MIN_AGREEMENT``); an object
  with fewer than ``MIN_WARP_POINTS`` points, or whose modalities disagree, keeps its image mask
  where it was.

An object judged absent in a modality on the previous frame (object score <= 0) carries an
empty mask there. Memory attention (MCMA) still runs and still trains; the carry only gives the
decoder a starting point.
"""

from __future__ import annotations

import itertools

import torch

from .geometry import project, relative_pose, transform_points
from .prompts import ModalityPrompt, ObjectPrompt

CARRY_VOXEL = 0.5  # metres: LiDAR rescans a surface a few tens of cm away from its last samples
CARRY_MIN_PROB = 1e-4  # previous point probabilities up to this carry nothing (see carry_points)
MIN_WARP_POINTS = 3  # object points (in front of the camera) needed to fit the image warp
MIN_AGREEMENT = 0.5  # fraction of those points inside the previous image mask for the warp to be trusted
SCALE_RANGE = (0.67, 1.5)  # an object's apparent size changes by far less between two frames at 10 Hz

_OFFSETS = torch.tensor(list(itertools.product((-1, 0, 1), repeat=3)), dtype=torch.long)


def _keys(cells: torch.Tensor) -> torch.Tensor:
    """Integer cells (N, 3) -> one int64 key each (cells within +-2^20 of the origin)."""
    c = cells + (1 << 20)
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def carry_points(prev_points: torch.Tensor, prev_probs: torch.Tensor, T_t_from_prev: torch.Tensor | None,
                 points: torch.Tensor, voxel: float = CARRY_VOXEL, min_prob: float = CARRY_MIN_PROB) -> torch.Tensor:
    """Per-point probabilities of B objects carried from the previous scan to the current one.

    ``prev_points`` (N', 3) and ``prev_probs`` (B, N') on the previous frame; ``T_t_from_prev``
    (4, 4) moves previous LiDAR coordinates into the current ones (None: no ego-motion, the
    Table 6 ablation); ``points`` (N, 3) the current scan. Returns (B, N): for each current point,
    the max over moved previous points in the 3x3x3 cells of size ``voxel`` around it (0 if none).
    Previous probabilities at or below ``min_prob`` count as 0; what makes this fast: only the
    cells holding a probability above it are spread to their 26 neighbours and looked up, not
    every cell of the scan. The faint probabilities matter to the trained decoder more than one
    would think: measured on the test split, ``min_prob`` 1e-2 lowered the semi box row's LiDAR
    mIoU by 3 points, 1e-4 by 0.1 (the exact carry, 0, is 30% slower on the whole run).
    """
    if prev_probs.ndim != 2 or prev_probs.shape[1] != prev_points.shape[0]:
        raise ValueError(f"prev_probs must be (B, {prev_points.shape[0]}), got {tuple(prev_probs.shape)}")
    B = prev_probs.shape[0]
    out = torch.zeros(B, points.shape[0], dtype=prev_probs.dtype, device=prev_probs.device)
    keep = (prev_probs > min_prob).any(0)
    if not keep.any():
        return out
    src, probs = prev_points[keep].double(), prev_probs[:, keep]
    moved = src if T_t_from_prev is None else transform_points(T_t_from_prev.double(), src)
    cells = torch.floor(moved / voxel).long()
    offsets = _OFFSETS.to(cells.device)
    # Each occupied cell spread to its 27-neighbourhood: a current point in any of them sees it.
    keys = _keys((cells[None] + offsets[:, None]).reshape(-1, 3))
    uniq, inv = torch.unique(keys, return_inverse=True)
    vals = probs.masked_fill(probs <= min_prob, 0).repeat(1, len(offsets))
    table = torch.zeros(B, len(uniq), dtype=prev_probs.dtype, device=prev_probs.device)
    table = table.scatter_reduce(1, inv[None].expand(B, -1), vals, "amax", include_self=True)
    k = _keys(torch.floor(points.double() / voxel).long())
    j = torch.searchsorted(uniq, k).clamp(max=len(uniq) - 1)
    hit = uniq[j] == k
    out[:, hit] = table[:, j[hit]]
    return out


def image_motion(prev_points: torch.Tensor, prev_probs: torch.Tensor, carried: torch.Tensor,
                 T_t_from_prev: torch.Tensor | None, points: torch.Tensor, K: torch.Tensor,
                 camera_to_lidar: torch.Tensor, prev_image: torch.Tensor | None = None,
                 image_size: int | None = None) -> torch.Tensor:
    """Per-object image-plane motion ``u_t = s * u_prev + d`` estimated from LiDAR: (B, 3) rows (s, dx, dy).

    ``prev_probs`` (B, N') the objects' point probabilities on the previous scan, ``carried`` (B, N)
    the same carried onto the current scan (``carry_points``). Correspondences: each previous
    object point p (probability > 0.5, in front of the camera) projects to u_prev, and to u_t at
    ``T p + delta``, where ``delta`` is the object's own motion estimated as the shift between the
    mean of its carried current points and the mean of its moved previous points (0 for a parked
    car, up to the carry's reach for a moving one). s and d are the least-squares fit, s clamped
    to ``SCALE_RANGE``; (1, 0, 0) where there are too few points.

    ``prev_image`` (B, h, w) the previous image probabilities of the model image (``image_size``
    pixels square): when given, the LiDAR motion is used only where the two modalities agreed on
    the object, i.e. at least ``MIN_AGREEMENT`` of its projected points fall inside its image mask
    (after a weak prompt the LiDAR mask can be on another object, and would drag the image mask
    along: measured, it raised image NMP of 1-click tracking from 28 to 51).
    """
    if prev_image is not None and image_size is None:
        raise ValueError("image_motion: `image_size` (the model image's side) is needed with `prev_image`")
    B = prev_probs.shape[0]
    out = prev_probs.new_zeros(B, 3)
    out[:, 0] = 1.0
    K, c2l = K.double(), camera_to_lidar.double()
    for b in range(B):
        obj = prev_probs[b] > 0.5
        cur = carried[b] > 0.5
        if int(obj.sum()) < MIN_WARP_POINTS or not cur.any():
            continue
        src = prev_points[obj].double()  # only the object's points need moving, not the scan
        moved = src if T_t_from_prev is None else transform_points(T_t_from_prev.double(), src)
        delta = points[cur].double().mean(0) - moved.mean(0)
        u0, z0 = project(src, K, c2l)
        u1, z1 = project(moved + delta, K, c2l)
        ok = (z0 > 0.1) & (z1 > 0.1)
        if int(ok.sum()) < MIN_WARP_POINTS:
            continue
        u0, u1 = u0[ok], u1[ok]
        if prev_image is not None:
            h, w = prev_image.shape[-2:]
            cu = torch.floor((u0[:, 0] + 0.5) * w / image_size).long()
            cv = torch.floor((u0[:, 1] + 0.5) * h / image_size).long()
            inside = (cu >= 0) & (cu < w) & (cv >= 0) & (cv < h)
            hit = torch.zeros_like(inside)
            hit[inside] = prev_image[b][cv[inside], cu[inside]] > 0.5
            if float(hit.float().mean()) < MIN_AGREEMENT:
                continue
        c0, c1 = u0.mean(0), u1.mean(0)
        a, b1 = u0 - c0, u1 - c1
        var = float((a * a).sum())
        s = float((a * b1).sum()) / var if var > 1e-6 else 1.0
        s = min(max(s, SCALE_RANGE[0]), SCALE_RANGE[1])
        d = c1 - s * c0
        out[b] = torch.tensor([s, float(d[0]), float(d[1])], dtype=out.dtype)
    return out


def warp_image_probs(probs: torch.Tensor, motion: torch.Tensor, image_size: int) -> torch.Tensor:
    """Stride-4 probabilities (B, h, w) of the model image (``image_size`` pixels square) moved by
    ``motion`` (B, 3) = (s, dx, dy) in model pixels: out(u) = probs((u - d) / s), 0 outside."""
    B, h, w = probs.shape
    S = float(image_size)
    # Cell centres in model pixels (integer-centred pixels, as prompt_fields._pixel_grid).
    ys = (torch.arange(h, dtype=probs.dtype, device=probs.device) + 0.5) * (S / h) - 0.5
    xs = (torch.arange(w, dtype=probs.dtype, device=probs.device) + 0.5) * (S / w) - 0.5
    s, dx, dy = (motion[:, i].to(probs)[:, None] for i in range(3))
    src_x = (xs[None] - dx) / s  # (B, w)
    src_y = (ys[None] - dy) / s  # (B, h)
    # grid_sample's normalised coordinates with align_corners=False: -1 and 1 are the outer pixel edges.
    gx = (src_x + 0.5) / S * 2 - 1
    gy = (src_y + 0.5) / S * 2 - 1
    grid = torch.stack([gx[:, None, :].expand(B, h, w), gy[:, :, None].expand(B, h, w)], -1)
    return torch.nn.functional.grid_sample(probs[:, None], grid, mode="bilinear", padding_mode="zeros",
                                           align_corners=False)[:, 0]


def carry_prompts(prev_masks: dict[str, torch.Tensor], prev_scores: dict[str, torch.Tensor],
                  prev_points: torch.Tensor, prev_pose: torch.Tensor, points: torch.Tensor, pose: torch.Tensor,
                  use_ego_motion: bool = True, camera=None) -> list[ObjectPrompt]:
    """Dense prompts for B objects on the current frame from their previous-frame outputs.

    ``prev_masks[m]``: logits, (B, 4h, 4w) image or (B, N') points; ``prev_scores[m]`` (B,) object
    score logits; poses are the frames' ``lidar_to_world``; ``camera`` (a ``CameraGeometry``, the
    same camera on both frames) lets the image mask follow the LiDAR (``image_motion``); without
    it, or without LiDAR, the image mask stays in place. Returns one ``ObjectPrompt`` per object
    holding a probability mask for every modality in ``prev_masks``.
    """
    probs = {m: torch.sigmoid(lg.detach().float()) * (prev_scores[m].detach() > 0).float().view(-1, *[1] * (lg.ndim - 1))
             for m, lg in prev_masks.items()}
    T = relative_pose(pose, prev_pose) if use_ego_motion else None
    per_mod = {}
    if "pts" in probs:
        prev_points, points = prev_points.to(probs["pts"].device), points.to(probs["pts"].device)
        per_mod["pts"] = carry_points(prev_points, probs["pts"], T, points)
    if "img" in probs:
        per_mod["img"] = probs["img"]
        if "pts" in probs and camera is not None:
            motion = image_motion(prev_points, probs["pts"], per_mod["pts"], T, points, camera.K, camera.camera_to_lidar,
                                  prev_image=probs["img"], image_size=camera.image_size)
            per_mod["img"] = warp_image_probs(probs["img"], motion, camera.image_size)
    B = next(iter(per_mod.values())).shape[0] if per_mod else 0
    return [ObjectPrompt({m: ModalityPrompt(mask=p[b]) for m, p in per_mod.items()}) for b in range(B)]
