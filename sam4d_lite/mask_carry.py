"""Mask carry: the previous frame's masks, moved by the ego-motion (LiDAR) and the optical flow
(image), as the dense prompt of a propagated frame.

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
- Image: the previous stride-4 mask probabilities, moved by the dense optical flow between the
  two camera images (``image_flow``: DIS, as OpenCV implements it) onto the current frame. The
  flow sees every motion at once: the ego's, the object's own, and the change of scale as it
  comes closer. Without a warp the carried image mask stays where it was while the camera drives
  past, and the decoder, which learns to refine the carry, follows it slowly (measured: a parked
  car's image IoU fell from 0.94 to 0.09 over 19 frames while its LiDAR IoU stayed at 0.99).
  An earlier version moved the mask by a scale and shift fitted to the object's LiDAR points.
  Carrying the true previous masks of the val split's objects, that warp overlapped the current
  masks at mean IoU 0.58, below leaving them unmoved (0.66); the flow reaches 0.70. The fitted
  warp had to guess the object's own motion from the carried points, which take in the ground
  around a car and pulled the mask down, and a car driving ahead at the ego's speed moves further
  than the carry reaches; small objects slid off their carry a few pixels a frame.

An object judged absent in a modality on the previous frame (object score <= 0) carries an
empty mask there. Memory attention (MCMA) still runs and still trains; the carry only gives the
decoder a starting point.
"""

from __future__ import annotations

import itertools
import math

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .geometry import dbscan, lift, project, relative_pose, transform_points
from .prompts import ModalityPrompt, ObjectPrompt

CARRY_VOXEL = 0.5  # metres: LiDAR rescans a surface a few tens of cm away from its last samples
CARRY_MIN_PROB = 1e-4  # previous point probabilities up to this carry nothing (see carry_points)
# DIS's medium preset: on the val split's objects, their true previous masks moved by it overlap the
# current ones at mean IoU 0.70 (fast preset 0.67, Farneback 0.70 at twice the time; unmoved 0.66).
FLOW_PRESET = cv2.DISOPTICAL_FLOW_PRESET_MEDIUM
WARPS = ("flow", "still")  # how the image carry moves (carry_prompts' `warp`)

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


def model_gray(image: np.ndarray, image_size: int) -> np.ndarray:
    """An (H, W, 3) RGB camera image (uint8, or float in [0, 1]) as the model sees it,
    ``image_size`` pixels square, in grey levels (uint8): what the optical flow compares."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"`image` must be an (H,W,3) RGB array, got shape {tuple(img.shape)}")
    if img.dtype != np.uint8:
        img = np.clip(np.rint(img.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
    if img.shape[:2] != (image_size, image_size):
        shrink = img.shape[0] > image_size or img.shape[1] > image_size
        img = cv2.resize(img, (image_size, image_size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)


def image_flow(prev_gray: np.ndarray, gray: np.ndarray) -> torch.Tensor:
    """Backward optical flow (S, S, 2), in model pixels: pixel u of the current image shows what
    the previous image showed at u + flow(u). DIS (Kroeger et al., ECCV 2016) as OpenCV implements
    it, ``FLOW_PRESET``; deterministic, ~10 ms for 256 x 256 on one core."""
    if prev_gray.shape != gray.shape or gray.ndim != 2:
        raise ValueError(f"image_flow: two grey images of one size expected, got {prev_gray.shape} and {gray.shape}")
    flow = cv2.DISOpticalFlow_create(FLOW_PRESET).calc(np.ascontiguousarray(gray), np.ascontiguousarray(prev_gray), None)
    return torch.from_numpy(flow)


def warp_by_flow(probs: torch.Tensor, flow: torch.Tensor, image_size: int) -> torch.Tensor:
    """Stride-4 probabilities (B, h, w) of the previous model image moved onto the current one by
    the backward ``flow`` (S, S, 2) of ``image_flow``: each cell takes the previous probability at
    its centre displaced by the cell's mean flow (bilinear; 0 from outside the image)."""
    B, h, w = probs.shape
    S = float(image_size)
    if tuple(flow.shape) != (image_size, image_size, 2):
        raise ValueError(f"flow must be ({image_size}, {image_size}, 2), got {tuple(flow.shape)}")
    f = torch.nn.functional.interpolate(flow.permute(2, 0, 1)[None].to(probs), size=(h, w), mode="area")[0]
    # grid_sample's normalised coordinates (align_corners=False: -1 and 1 are the outer edges): the
    # cell centres, displaced by the flow (S model pixels span 2).
    ys = (torch.arange(h, dtype=probs.dtype, device=probs.device) + 0.5) / h * 2 - 1
    xs = (torch.arange(w, dtype=probs.dtype, device=probs.device) + 0.5) / w * 2 - 1
    grid = torch.stack([xs[None, :] + f[0] * (2 / S), ys[:, None] + f[1] * (2 / S)], -1)
    return torch.nn.functional.grid_sample(probs[:, None], grid[None].expand(B, h, w, 2), mode="bilinear",
                                           padding_mode="zeros", align_corners=False)[:, 0]


# ---------------------------------------------------------------------- the ego-motion warp
# A still object's image motion between two frames follows from the ego-motion and its depths
# alone, where the flow (patch-based, smoothed) tears thin objects apart. Carrying the true previous
# masks of the dev split's objects at the camera's resolution (1128 object-frames), lamp posts
# overlap the current masks at mean IoU 0.57 moved by the flow and 0.78 by the ego-motion warp; cars
# 0.89 and 0.83 (most of them move). ``carry_prompts(warp="still")`` moves an object by the
# ego-motion when its LiDAR points say it stands still (``stands_still``): posts 0.78, cars 0.88,
# all 0.820 -> 0.858 at that resolution. Through the predictor's stride-4 masks the gain mostly goes
# (bench/decoder_diagnostics.py ``carry_ceiling``, test: posts 0.66 -> 0.68, and walking pedestrians,
# 0.14 m a frame, pass for still: 0.73 -> 0.56), and end to end it is within the noise (semi mask /
# box, image / LiDAR mIoU: dev 62.0 / 74.4, 55.7 / 62.8 -> 62.5 / 74.2, 55.1 / 61.4; val 67.1 / 69.3,
# 61.7 / 61.4 -> 66.3 / 70.0, 60.8 / 61.6): a post is under a stride-4 cell wide, and the decoder
# thins what the carry keeps. So the flow stays the default (``SAM4DConfig.carry_warp``); the warp
# is here for a finer output stride, where it should pay. A photometric choice (the warp under
# which the object's pixels look alike in both images) reached 0.865 with true camera-resolution
# masks, but with the model's stride-4 masks, twice a post's width, the background in them decides.
STILL_DIST = 0.2  # metres: median distance of the moved points to the current scan for "still"
STILL_MIN_POINTS = 3  # LiDAR points of the object, in front of the camera, for the ego-motion warp
_STILL_SAMPLE = 256  # points of the object the still test and the depth fill look at (an even subsample)


def _subsample(x: torch.Tensor, k: int) -> torch.Tensor:
    return x if len(x) <= k else x[torch.linspace(0, len(x) - 1, k, device=x.device).long()]


def stands_still(moved: torch.Tensor, points: torch.Tensor, dist: float = STILL_DIST) -> bool:
    """Whether an object's previous points ``moved`` (n, 3) into the current LiDAR frame by the
    ego-motion lie on the current scan ``points`` (N, 3): median nearest-neighbour distance below
    ``dist``. The scan resamples a still surface a few centimetres away (dev lamp posts: median
    0.06 m); a car driving at 10 m/s is 1 m away a frame later (dev cars: median 0.31 m)."""
    if len(moved) == 0 or len(points) == 0:
        return False
    m = _subsample(moved.double(), _STILL_SAMPLE)
    near = points.double()
    # The lower median of the distances is below `dist` iff at least (n + 1) // 2 points have a scan
    # point within `dist`: only the scan within `dist` of the object's box can decide that.
    lo, hi = m.min(0).values - dist, m.max(0).values + dist
    near = near[((near >= lo) & (near <= hi)).all(1)]
    if len(near) == 0:
        return False
    close = torch.zeros(len(m), dtype=torch.bool)
    for i in range(0, len(near), 4096):  # bounded memory for a large, close object
        close |= (torch.cdist(m, near[i: i + 4096]) < dist).any(1)
    return int(close.sum()) >= (len(m) + 1) // 2


def ego_sources(uv: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, camera_to_lidar: torch.Tensor,
                T_prev_from_t: torch.Tensor) -> torch.Tensor:
    """Where the current image's pixels ``uv`` (P, 2; pixel centres at integers, as ``project``)
    were in the previous image, if what they show stands still at camera z-depths ``depth`` (P,):
    lifted (Eq. 2), moved by the ego-motion ``T_prev_from_t`` (LiDAR frames) and projected again.
    (P, 2) float64."""
    X = lift(uv.double(), depth.double(), K, camera_to_lidar)
    return project(transform_points(T_prev_from_t.double(), X), K, camera_to_lidar)[0]


def _sample_at(img: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    """(H, W) map sampled bilinearly at pixel positions ``src`` (h, w, 2; pixel centres at integers,
    as ``project``; 0 outside): (h, w)."""
    H, W = img.shape
    g = ((src + 0.5) / torch.tensor([W, H], dtype=src.dtype, device=src.device) * 2 - 1).to(torch.float32)
    return F.grid_sample(img.float()[None, None], g[None], mode="bilinear", padding_mode="zeros",
                         align_corners=False)[0, 0]


def warp_still(probs: torch.Tensor, flowed: torch.Tensor, prev_pts_probs: torch.Tensor, prev_points: torch.Tensor,
               points: torch.Tensor, T_t_from_prev: torch.Tensor, K: torch.Tensor, camera_to_lidar: torch.Tensor,
               image_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per object, the previous stride-4 probabilities ``probs`` (B, h, w) moved by the ego-motion
    where the object stands still (``stands_still``: its previous points, ``prev_pts_probs`` (B, N')
    > 0.5 of ``prev_points``, moved by ``T_t_from_prev`` onto the current scan ``points``), else
    the flow's ``flowed`` (``warp_by_flow``). Each cell's depth is that of the moved point
    projecting nearest to it; an object with fewer than ``STILL_MIN_POINTS`` points in front of
    the camera keeps the flow. Returns the carried probabilities (B, h, w) and which objects took
    the ego-motion (B,) bool."""
    B, h, w = probs.shape
    S = float(image_size)
    out, still = flowed.clone(), torch.zeros(B, dtype=torch.bool)
    T = T_t_from_prev.double()
    moved_all = transform_points(T, prev_points.double())
    uv_all, z_all = project(moved_all, K.double(), camera_to_lidar.double())
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    cells = torch.stack([(xs + 0.5) * (S / w) - 0.5, (ys + 0.5) * (S / h) - 0.5], -1).reshape(-1, 2)
    T_prev_t = torch.linalg.inv(T)
    for b in range(B):
        mine = prev_pts_probs[b] > 0.5
        front = mine & (z_all > 0)
        if int(front.sum()) < STILL_MIN_POINTS or not stands_still(moved_all[mine], points):
            continue
        uv, z = _subsample(uv_all[front], _STILL_SAMPLE), _subsample(z_all[front], _STILL_SAMPLE)
        depth = z[torch.cdist(cells, uv).argmin(1)]
        src = ego_sources(cells, depth, K, camera_to_lidar, T_prev_t).reshape(h, w, 2)
        src = (src + 0.5) * (w / S) - 0.5  # model pixels -> stride-4 cells (centres at integers)
        out[b] = _sample_at(probs[b], src).to(probs)
        still[b] = True
    return out, still


# A still object's given mask, moved by the ego-motion straight from its prompted frame (no frame
# by frame accumulation, and at the camera's resolution, where a post is still a post). Prototype on
# dev (semi first-frame mask, per-object image IoU, the moved mask added to the predictor's output):
# posts 0.215 -> 0.497, cars 0.740 -> 0.740 (replacing the output instead: posts 0.652, cars 0.671).
# SAM4DPredictor(still_geometry=True), semi first-frame mask, image / LiDAR mIoU: dev 62.0 / 74.4 ->
# 67.0 / 74.4, val 67.1 / 69.3 -> 68.9 / 69.3; with the anchor's points from the given image mask
# (``mask_points``) and a post's moved mask returned alone (``predictor.STILL_THIN``): dev 70.5 / 74.4,
# val 70.3 / 69.3.
STILL_OCCLUSION = 1.0  # metres: a current LiDAR point this far in front of the object's plane hides it


def _pixels(points: torch.Tensor, K: torch.Tensor, camera_to_lidar: torch.Tensor, H: int, W: int):
    """Points (N, 3) -> the nearest pixel (u, v) (N,) each projects to, camera depth z (N,), and
    whether that pixel lies in the H x W image (N,) (check z for in front)."""
    uv, z = project(points.double(), K.double(), camera_to_lidar.double())
    u, v = torch.floor(uv[:, 0] + 0.5).long(), torch.floor(uv[:, 1] + 0.5).long()
    return u, v, z, (u >= 0) & (u < W) & (v >= 0) & (v < H)


def still_mask(mask: np.ndarray, points: torch.Tensor, pose0: torch.Tensor, pose: torch.Tensor, scan: torch.Tensor,
               K: torch.Tensor, camera_to_lidar: torch.Tensor) -> torch.Tensor | None:
    """The (H, W) camera-resolution ``mask`` of a still object on its prompted frame, moved onto the
    current frame by the ego-motion alone; None unless the object stands still.

    ``points`` (n, 3): the object's LiDAR points on the prompted frame (its LiDAR frame there);
    ``pose0``, ``pose``: the two frames' ``lidar_to_world``; ``scan`` (N, 3) the current LiDAR
    points; ``K`` (camera pixels) and ``camera_to_lidar`` the camera's. The points, moved into the
    current frame, must lie on the current scan (``stands_still``); the mask is then warped as a
    plane facing the camera at their median camera z-depth (a post's depth is the same from foot to
    top, a parked car's within a few tens of per cent), and cleared where a current LiDAR point
    projects more than ``STILL_OCCLUSION`` in front of that plane: something passing before it.
    Returns a bool tensor, or None (moving, fewer than ``STILL_MIN_POINTS`` points in front).
    """
    H, W = mask.shape
    T = relative_pose(pose, pose0).double()  # prompted frame -> current frame
    moved = transform_points(T, points.double())
    _, z = project(moved, K.double(), camera_to_lidar.double())
    z = z[z > 0]
    if len(z) < STILL_MIN_POINTS or not stands_still(moved, scan):
        return None
    d = float(z.median())
    T_back = torch.linalg.inv(T)
    out = torch.zeros(H, W, dtype=torch.bool)
    m = torch.as_tensor(np.asarray(mask))
    rows, cols = m.any(1).nonzero()[:, 0], m.any(0).nonzero()[:, 0]
    if not len(rows):
        return out
    # Where the mask can land: the pixels of a coarse grid (every 8th) whose sources fall within 8
    # pixels of the mask's box, widened by 8 (the warp is smooth); only there at full resolution.
    step = 8
    gy, gx = torch.meshgrid(torch.arange(0, H + step, step, dtype=torch.float64).clamp(max=H - 1),
                            torch.arange(0, W + step, step, dtype=torch.float64).clamp(max=W - 1), indexing="ij")
    coarse = torch.stack([gx, gy], -1).reshape(-1, 2)
    src = ego_sources(coarse, torch.full((len(coarse),), d, dtype=torch.float64), K, camera_to_lidar, T_back)
    near = ((src[:, 0] >= int(cols[0]) - step) & (src[:, 0] <= int(cols[-1]) + step)
            & (src[:, 1] >= int(rows[0]) - step) & (src[:, 1] <= int(rows[-1]) + step))
    if not near.any():
        return out
    x0, y0 = (coarse[near].min(0).values - step).clamp(min=0).long().tolist()
    x1, y1 = (coarse[near].max(0).values + step + 1).long().tolist()
    x1, y1 = min(x1, W), min(y1, H)
    ys, xs = torch.meshgrid(torch.arange(y0, y1, dtype=torch.float64), torch.arange(x0, x1, dtype=torch.float64),
                            indexing="ij")
    src = ego_sources(torch.stack([xs, ys], -1).reshape(-1, 2), torch.full((xs.numel(),), d, dtype=torch.float64), K,
                      camera_to_lidar, T_back)
    warped = _sample_at(m, src.reshape(y1 - y0, x1 - x0, 2)) > 0.5
    u, v, zs, seen = _pixels(scan, K, camera_to_lidar, H, W)
    front = seen & (zs > 0) & (zs < d - STILL_OCCLUSION)
    hidden = torch.zeros(1, 1, H, W)
    hidden[0, 0, v[front], u[front]] = 1.0
    hidden = F.max_pool2d(hidden, 3, stride=1, padding=1)[0, 0] > 0  # a point hides its 3x3 pixels
    out[y0:y1, x0:x1] = warped & ~hidden[y0:y1, x0:x1]
    return out


def mask_points(mask: np.ndarray | torch.Tensor, points: torch.Tensor, K: torch.Tensor,
                camera_to_lidar: torch.Tensor) -> torch.Tensor:
    """The LiDAR points (n, 3) that a camera-resolution image ``mask`` (H, W) shows: those projecting
    into it (nearest pixel; ``K`` in camera pixels), within the depth window of
    ``mask_transfer.image_to_lidar`` (``DEPTH_BEFORE`` in front of the ``NEAR_QUANTILE`` of their
    camera depths, ``DEPTH_SPAN`` behind): the ground and the walls seen past a loose mask's edge
    lie behind the object. Empty when fewer than ``STILL_MIN_POINTS`` project into the mask.

    ``still_geometry``'s anchor when no LiDAR mask is given: the decoder's own LiDAR mask of an
    object prompted in the image alone is empty for most posts (its cells are too few for the
    cross-modal transfer), and 6 of dev's 15 posts then had nothing to say they stand still (semi
    mask, image mIoU, dev 67.0 -> 70.5 with the thin rule, val 68.9 -> 70.3). Only the pixels of
    the mask itself: taking the points one pixel beside it too (a 2 px post's hits can land there)
    lowered dev to 69.3; doing so only when the mask's own pixels show too few points gave 70.7,
    within the noise.
    """
    from .mask_transfer import DEPTH_BEFORE, DEPTH_SPAN, NEAR_QUANTILE  # mask_transfer's window, one rule

    m = torch.as_tensor(np.asarray(mask)).bool()
    H, W = m.shape
    u, v, z, seen = _pixels(points, K, camera_to_lidar, H, W)
    ok = seen & (z > 0.1)
    inside = torch.zeros(len(points), dtype=torch.bool, device=points.device)
    inside[ok] = m[v[ok], u[ok]].to(points.device)
    if int(inside.sum()) < STILL_MIN_POINTS:
        return points[:0]
    near = float(torch.quantile(z[inside], NEAR_QUANTILE))
    return points[inside & (z >= near - DEPTH_BEFORE) & (z <= near + DEPTH_SPAN)]


def mask_width(mask: np.ndarray | torch.Tensor) -> float:
    """The median, over the rows a mask (H, W) covers, of its pixels in the row: a post's width in
    pixels (0 for an empty mask)."""
    w = torch.as_tensor(np.asarray(mask)).bool().sum(1)
    w = w[w > 0]
    return float(w.float().median()) if len(w) else 0.0


# cluster_bound / cluster_fill (SAM4DPredictor): a tracked LiDAR mask is cut back to the clusters
# of points its carry reaches, and completed over the clusters it mostly holds.
BOUND_LINK = 0.5  # metres: two points closer than this are one surface (64 beams sample a car every ~0.2 m at 30 m)
BOUND_GROUND = 0.3  # metres above the crop's ground (its 10th-percentile height): left out of the clusters
BOUND_PAD = 1.0  # metres around the mask and its seeds, in bird's-eye view, that the clusters are built over
# A seeded cluster the mask holds at least this share of is the object's surface, all of it.
# Semi-supervised, first-frame mask, image / LiDAR mIoU on dev (swept with the bound after
# cross_refine, as it was then): 0.3 72.4 / 77.9, 0.5 72.4 / 78.0, 0.7 72.5 / 76.8 (no fill 71.1 / 75.7).
FILL_SHARE = 0.5


def bound_clusters(mask: torch.Tensor, seeds: torch.Tensor, points: torch.Tensor, link: float = BOUND_LINK,
                   ground: float = BOUND_GROUND, pad: float = BOUND_PAD,
                   fill_share: float = FILL_SHARE) -> tuple[torch.Tensor, torch.Tensor]:
    """A tracked LiDAR ``mask`` (N,) bool checked against the surfaces of the scan ``points`` (N, 3)
    that ``seeds`` (N,) bool touch. Returns ``(drop, fill)``, both (N,) bool: the mask's points on
    a surface no seed touches (to switch off), and the points the mask lacks on a seeded surface it
    holds at least ``fill_share`` of (to switch on).

    The surfaces: the scan's points within ``pad`` of the mask and the seeds (bird's-eye box),
    less the ground (``ground`` above their 10th-percentile height), linked into clusters by
    ``link`` (``geometry.dbscan`` with one point a core, single linkage). Ground points are never
    dropped or filled (they link everything, and the decoder's mask rarely spreads over the road
    alone). Nothing changes when no cluster holds a seed: the seeds are not on the object then,
    the decoder may be.

    Why the drop: a tracked mask spreads onto an untracked car that comes alongside (the two touch
    in the decoder's stride-16 tokens, not in the scan), and once it has, the carry holds both and
    the spread is kept for good (dev, semi mask: 11 of 72 objects with a LiDAR mask over 3x their
    true points on some frame). The seeds are what the previous frame said the object is: its
    carried LiDAR mask and its carried image mask moved into the LiDAR (``image_to_lidar``), so a
    LiDAR carry that lay on a neighbour while the object had no points does not lock that
    neighbour in. A disc around the carried mask's centre was tried first: the ego-motion carry
    lags a moving car, and the disc cut it (``docs/HISTORY.md``).

    Why the fill: the decoder leaves holes in a car it tracks well, and the holes it leaves are
    where the image mask says nothing, most of all the few points of a car entering the camera's
    view at the image's edge. Those points are what would tell the image where the car is
    (``mask_transfer.lidar_support``, ``cross_pickup``): dev 0:74 and 10:74, cars beside the ego
    entering the image, kept their LiDAR masks at 0.7-0.9 while their image masks were lost (the
    fill brings 0:74's back, image IoU 0.15 -> 0.84; 10:74's in-view points are its lowest, ground
    to the clusters, and it only rises 0.11 -> 0.37). A cluster is one surface, so a
    mask holding most of one holds an object, and the rest of the cluster is that object too,
    unless a neighbour touches it (a parked car and a bush against it are one cluster, and the
    bush then joins the car: dev 0:66, LiDAR IoU 0.90 -> 0.76).
    """
    if mask.shape != seeds.shape or mask.shape != points.shape[:1]:
        raise ValueError(f"bound_clusters: mask {tuple(mask.shape)}, seeds {tuple(seeds.shape)} and points "
                         f"{tuple(points.shape)} must all have one entry per point")
    if not 0 < fill_share <= 1:
        raise ValueError(f"bound_clusters: fill_share must be in (0, 1], got {fill_share!r}")
    drop, fill = torch.zeros_like(mask), torch.zeros_like(mask)
    if int(mask.sum()) < 2 or not bool(seeds.any()):
        return drop, fill
    p = points.detach().cpu().double().numpy()
    m, s = mask.cpu().numpy(), seeds.cpu().numpy()
    both = p[m | s, :2]
    lo, hi = both.min(0) - pad, both.max(0) + pad
    crop = np.flatnonzero(((p[:, :2] >= lo) & (p[:, :2] <= hi)).all(1))
    z = p[crop, 2]
    crop = crop[z >= np.percentile(z, 10) + ground]
    if not len(crop):
        return drop, fill
    lab = dbscan(p[crop], eps=link, min_samples=1)
    n = int(lab.max()) + 1
    seeded = np.zeros(n, bool)
    seeded[lab[s[crop]]] = True
    if not seeded.any():
        return drop, fill
    in_mask = m[crop]
    held = np.bincount(lab, weights=in_mask, minlength=n) >= fill_share * np.bincount(lab, minlength=n)
    dev = drop.device
    drop[torch.as_tensor(crop[~seeded[lab] & in_mask], dtype=torch.long, device=dev)] = True
    fill[torch.as_tensor(crop[(seeded & held)[lab] & ~in_mask], dtype=torch.long, device=dev)] = True
    return drop, fill


def carry_bound(mask: torch.Tensor, seeds: torch.Tensor, points: torch.Tensor, link: float = BOUND_LINK,
                ground: float = BOUND_GROUND, pad: float = BOUND_PAD) -> torch.Tensor:
    """The points of a tracked LiDAR ``mask`` (N,) bool that lie on a surface none of ``seeds`` (N,)
    bool touches: (N,) bool, to be switched off; ``points`` (N, 3) the scan. The ``drop`` half of
    ``bound_clusters``, which says what the surfaces are and why."""
    return bound_clusters(mask, seeds, points, link, ground, pad)[0]


def carry_prompts(prev_masks: dict[str, torch.Tensor], prev_scores: dict[str, torch.Tensor],
                  prev_points: torch.Tensor, prev_pose: torch.Tensor, points: torch.Tensor, pose: torch.Tensor,
                  use_ego_motion: bool = True, flow: torch.Tensor | None = None,
                  image_size: int | None = None, warp: str = "flow",
                  camera: tuple[torch.Tensor, torch.Tensor] | None = None) -> list[ObjectPrompt]:
    """Dense prompts for B objects on the current frame from their previous-frame outputs.

    ``prev_masks[m]``: logits, (B, 4h, 4w) image or (B, N') points; ``prev_scores[m]`` (B,) object
    score logits; poses are the frames' ``lidar_to_world``. ``flow`` (S, S, 2, ``image_flow``) of
    the model image (``image_size`` = S pixels square) moves the image masks; without it they stay
    in place. ``warp="still"`` moves the objects that stand still by the ego-motion instead
    (``warp_still``); it needs the flow, ``camera`` (K in model pixels, camera_to_lidar), the LiDAR
    and the ego-motion; without them it is the flow. Returns one ``ObjectPrompt`` per object
    holding a probability mask for every modality in ``prev_masks``.
    """
    if flow is not None and image_size is None:
        raise ValueError("carry_prompts: `image_size` (the model image's side) is needed with `flow`")
    if warp not in WARPS:
        raise ValueError(f"carry_prompts: `warp` must be one of {WARPS}, got {warp!r}")
    probs = {m: torch.sigmoid(lg.detach().float()) * (prev_scores[m].detach() > 0).float().view(-1, *[1] * (lg.ndim - 1))
             for m, lg in prev_masks.items()}
    per_mod = {}
    if "pts" in probs:
        T = relative_pose(pose, prev_pose) if use_ego_motion else None
        prev_points, points = prev_points.to(probs["pts"].device), points.to(probs["pts"].device)
        per_mod["pts"] = carry_points(prev_points, probs["pts"], T, points)
    if "img" in probs:
        per_mod["img"] = probs["img"] if flow is None else warp_by_flow(probs["img"], flow, image_size)
        if warp == "still" and flow is not None and camera is not None and "pts" in probs and use_ego_motion:
            per_mod["img"] = warp_still(probs["img"], per_mod["img"], probs["pts"], prev_points, points,
                                        relative_pose(pose, prev_pose), *camera, image_size)[0]
    B = next(iter(per_mod.values())).shape[0] if per_mod else 0
    return [ObjectPrompt({m: ModalityPrompt(mask=p[b]) for m, p in per_mod.items()}) for b in range(B)]


# ---------------------------------------------------------------------- the image window
WINDOW_GROW = 0.5  # a tracked image mask may reach this share of its carry's extent beyond the carry's box
WINDOW_PAD = 2  # ... and this many stride-4 cells more: a flow a few pixels off, an object a cell wide


def carry_window(carried: torch.Tensor, grow: float = WINDOW_GROW, pad: int = WINDOW_PAD) -> torch.Tensor | None:
    """The cells (h, w) bool that a tracked image mask may hold on this frame, from its carried
    mask ``carried`` (h, w) probabilities: the box of the cells over 0.5, widened on every side by
    ``grow`` times its longer side plus ``pad`` cells. None when no cell is over 0.5 (the object
    was judged absent or lost: it may be found anywhere).

    Why: between two frames 0.1 s apart an object's image moves by the flow that carried its mask,
    and grows by a few percent (a car 5 m away closing at 10 m/s, the fastest the scenes hold near
    the camera, by 25%). A tracked mask far outside that window is the decoder spreading onto the
    background, not the object: a far object a few cells wide, whose carry fades frame by frame,
    is then taken for the road or a wall beside it (test 1:65, 10 cells at 80 x 80, became 136 in
    one frame and 545 by the end, and its LiDAR was never picked up). The window is the image's
    counterpart of ``bound_clusters``; it needs no depth, the carry has already moved.
    """
    if carried.ndim != 2:
        raise ValueError(f"carry_window: `carried` must be (h, w) probabilities, got shape {tuple(carried.shape)}")
    if grow < 0 or pad < 0:
        raise ValueError(f"carry_window: `grow` and `pad` must be >= 0, got {grow!r} and {pad!r}")
    on = carried > 0.5
    rows, cols = on.any(1).nonzero()[:, 0], on.any(0).nonzero()[:, 0]
    if not len(rows):
        return None
    y0, y1, x0, x1 = int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])
    m = int(math.ceil(grow * max(y1 - y0 + 1, x1 - x0 + 1))) + int(pad)
    window = torch.zeros_like(on)
    window[max(0, y0 - m): y1 + m + 1, max(0, x0 - m): x1 + m + 1] = True
    return window
