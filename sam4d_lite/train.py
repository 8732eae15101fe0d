"""Training SAM4D with simulated interactive prompting (paper Sec. 4.5, supp. A.2, Table A1).

    python -m sam4d_lite.train --out runs/lite                 # lite config, train split, CPU
    python -m sam4d_lite.train --out runs/lite --resume        # continue exactly where it stopped
    torchrun --nproc_per_node 2 -m sam4d_lite.train --out runs/ddp   # data parallel (gloo on CPU)

One step is one 8-frame clip with up to 6 objects, tracked frame by frame as at inference:

- Prompt simulation (supp. A.2): the first frame is prompted; with probability 0.5 a second,
  random frame is too (up to 2 prompted frames). The first prompt of each object is its true
  mask (0.5), a click (0.25) or a box (0.25), in one modality: chosen at random when the object is
  in both, else the one it is in. Corrective clicks (on the first frame with probability
  ``correct_prob``, and on the second prompted frame; ``correct_clicks`` in a row, 1 by default)
  are sampled from the error region of the modality doing worse — a positive click in a missed
  region, a negative one on a false positive — and come with the previous mask logits as a dense
  prompt, as SAM and SAM2 do.
- Losses as SAM2's: focal (x20) + dice (x1) on masks, L1 between predicted and actual IoU (x1),
  object-score cross-entropy (x1). With several candidates only the best one's mask loss
  backpropagates, while the IoU head learns every candidate's IoU (SAM2's ``supervise_all_iou``;
  trained on the best one alone its other outputs are free, and picking the argmax among them was
  measured no better than always taking the first candidate). A modality where the object is
  absent gets no mask or IoU supervision, only the object-score target 0. Beyond the paper, the depth distribution that lifts image tokens
  (UMPE) gets an auxiliary cross-entropy to the depth of the LiDAR points that project into each
  token (``depth_weight``); the data has LiDAR, so the lifting need not be guessed.
- AdamW + OneCycleLR (cosine, pct_start 0.4, initial lr = max/10) + gradient clipping (Table A1),
  with a larger learning rate and clip for a small model trained from scratch.

Checkpoints are atomic; ``--resume`` restores step, optimizer, scheduler and RNG. Each step's
randomness is drawn from a generator seeded by (seed, step, rank), so a resumed run draws the
same clips and prompts as an uninterrupted one.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .checkpoint import atomic_torch_save, config_from_dict, load_checkpoint, load_matching
from .mask_transfer import other
from .memory import MemoryBank
from .model import SAM4DConfig, SAM4DLite, TrackOutput, build_sam4d, mask_to_logits
from .prompts import ModalityPrompt, ObjectPrompt
from .utils import machine_info

# ---------------------------------------------------------------------------------- prompt simulation


def sample_click(gt: torch.Tensor, pred: torch.Tensor | None, rng: np.random.Generator) -> tuple[int, int] | None:
    """A click as (flat index, label). Without ``pred``: a positive click inside ``gt``. With it: a
    click in the error region, positive where the object was missed, negative on a false positive
    (SAM's corrective clicks; the region is drawn with probability proportional to its area)."""
    gt = gt.reshape(-1).bool()
    if pred is None:
        region, label = gt, 1
    else:
        pred = pred.reshape(-1).bool()
        fn, fp = gt & ~pred, pred & ~gt
        n_fn, n_fp = int(fn.sum()), int(fp.sum())
        if n_fn + n_fp == 0:
            region, label = gt, 1
        elif rng.random() < n_fn / (n_fn + n_fp):
            region, label = fn, 1
        else:
            region, label = fp, 0
    idx = torch.nonzero(region).flatten()
    if len(idx) == 0:
        return None
    return int(idx[rng.integers(len(idx))]), label


def image_box(gt: torch.Tensor, rng: np.random.Generator, noise: float = 0.1) -> torch.Tensor:
    """Tight box of an (S, S) mask with SAM2-style noise (a fraction of the box side) -> (2, 2) pixels."""
    ys, xs = torch.nonzero(gt, as_tuple=True)
    S = gt.shape[-1]
    box = np.array([[xs.min().item(), ys.min().item()], [xs.max().item(), ys.max().item()]], dtype=np.float64)
    side = box[1] - box[0]
    box += rng.normal(0, noise, size=(2, 2)) * side
    box = np.clip(box, 0, S - 1)
    box = np.stack([box.min(0), np.maximum(box.max(0), box.min(0) + 1)])
    return torch.tensor(box, dtype=torch.float32)


def lidar_box(points: torch.Tensor, gt: torch.Tensor, rng: np.random.Generator, noise: float = 0.1) -> torch.Tensor:
    """Bird's-eye-view box (2, 2) metres of an object's points, with noise like ``image_box``."""
    xy = points[gt.bool(), :2]
    box = torch.stack([xy.min(0).values, xy.max(0).values]).double().numpy()
    side = np.maximum(box[1] - box[0], 0.2)
    box += rng.normal(0, noise, size=(2, 2)) * side
    box = np.stack([box.min(0), np.maximum(box.max(0), box.min(0) + 0.1)])
    return torch.tensor(box, dtype=torch.float32)


def click_coords(modality: str, idx: int, frame_input_points: torch.Tensor, S: int) -> torch.Tensor:
    """A flat index into the target (S*S pixels or N points) -> the click's coordinates."""
    if modality == "img":
        y, x = divmod(idx, S)  # integer pixel centres, as the cameras
        return torch.tensor([[float(x), float(y)]], dtype=torch.float32)
    return frame_input_points[idx][None].float()


# ---------------------------------------------------------------------------------- losses


def sigmoid_focal(logits: torch.Tensor, target: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Mean focal loss over the last dim (RetinaNet, as SAM/SAM2)."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    loss = ce * (1 - p_t) ** gamma
    loss = (alpha * target + (1 - alpha) * (1 - target)) * loss
    return loss.mean(-1)


def dice(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    p = torch.sigmoid(logits)
    return 1 - (2 * (p * target).sum(-1) + 1) / (p.sum(-1) + target.sum(-1) + 1)


def soft_iou(pred_bool: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    inter = (pred_bool & target).sum(-1).float()
    union = (pred_bool | target).sum(-1).float()
    return torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(inter))


@dataclass
class LossWeights:
    focal: float = 20.0
    dice: float = 1.0
    iou: float = 1.0
    score: float = 1.0
    depth: float = 0.5


def modality_targets(model: SAM4DLite, out: TrackOutput, m: str, frame) -> tuple[torch.Tensor, torch.Tensor]:
    """Every candidate's logits and the truth on the same support: (O, K, L) and (O, L)."""
    logits = out.all_masks[m]
    if m == "img":
        S = model.config.image_size
        O, K = logits.shape[:2]
        logits = F.interpolate(logits, size=(S, S), mode="bilinear", align_corners=False).reshape(O, K, S * S)
        return logits, frame.img_gt.reshape(O, -1).float()
    return logits, frame.pts_gt.float()


def step_loss(model: SAM4DLite, out: TrackOutput, frame, feats, w: LossWeights) -> tuple[torch.Tensor, dict]:
    """SAM2's losses for one frame's prediction of O objects, both modalities."""
    total = 0.0
    parts = {}
    for m in model.modalities:
        present = (frame.img_present if m == "img" else frame.pts_present).float()
        logits, target = modality_targets(model, out, m, frame)
        if m == "pts":  # only the points the encoder sees; an object beyond its range is absent to it
            valid = feats.lidar.point_valid
            logits, target = logits[..., valid], target[..., valid]
            present = present * (target.sum(-1) > 0).float()
        tgt = target[:, None].expand_as(logits)
        focal = sigmoid_focal(logits, tgt)  # (O, K)
        dl = dice(logits, tgt)
        mask_loss = w.focal * focal + w.dice * dl
        best = mask_loss.argmin(dim=1)  # only the best candidate backpropagates
        ar = torch.arange(len(best))
        with torch.no_grad():  # every candidate's true IoU: the IoU head must rank them (SAM2's supervise_all_iou)
            actual = soft_iou(logits > 0, tgt.bool())  # (O, K)
        iou_l = (out.iou[m] - actual).abs().mean(dim=1)
        score_l = F.binary_cross_entropy_with_logits(out.object_score[m], present, reduction="none")
        per_obj = present * (mask_loss[ar, best] + w.iou * iou_l) + w.score * score_l
        total = total + per_obj.mean()
        parts[f"{m}_mask"] = float((present * mask_loss[ar, best].detach()).sum() / present.sum().clamp(min=1))
        parts[f"{m}_iou"] = float((present * actual[ar, best]).sum() / present.sum().clamp(min=1))
    return total, parts


def depth_loss(model: SAM4DLite, feats, frame_input) -> torch.Tensor:
    """Cross-entropy of the image tokens' depth distribution against the nearest depth bin of the
    LiDAR points projecting into each token (closest point per token; tokens with none are skipped)."""
    from .geometry import project

    cam = feats.camera
    uv, z = project(feats.points.double(), cam.K.double(), cam.camera_to_lidar.double())
    S = cam.image_size
    h, w = feats.image.s16.shape[-2:]
    ok = (z > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < S) & (uv[:, 1] >= 0) & (uv[:, 1] < S)
    if not ok.any():
        return feats.depth_prob.sum() * 0
    cell = (uv[ok, 1] * h / S).long() * w + (uv[ok, 0] * w / S).long()
    zmin = torch.full((h * w,), float("inf"), dtype=torch.float64).scatter_reduce(0, cell, z[ok], "amin")
    has = torch.isfinite(zmin)
    target = model.umpe.depth_bin_targets(zmin[has])
    logp = feats.depth_prob.flatten(2)[0].T[has].clamp(min=1e-6).log()
    return F.nll_loss(logp, target)


# ---------------------------------------------------------------------------------- one clip


@dataclass
class SimConfig:
    """Prompt simulation of supp. A.2."""

    first_prompt_probs: tuple[float, float, float] = (0.5, 0.25, 0.25)  # mask, click, box
    second_prompt_prob: float = 0.5
    correct_prob: float = 0.5
    # Corrective clicks in a row on a corrected frame (the first frame when ``correct_prob`` draws
    # it, and the second prompted frame): each one in the error region the previous click left,
    # the clicks accumulating and the newest logits the dense prompt, every decode supervised, as
    # SAM2 samples its correction points (the paper: "other hyperparameters align with SAM2").
    # Why more than one: the evaluation's interactive protocols (Fig. 6) give a frame three clicks
    # in a row, which training at 1 never shows; three clicks on small objects made their frames
    # worse (docs/HISTORY.md, session 25). Each click costs a decoder pass with gradient, and as
    # the clip's loss is the mean over its decodes, more clicks weigh the prompted frames more.
    correct_clicks: int = 1
    box_noise: float = 0.1
    # Our addition (with mask_carry.py): on a tracked frame, each object's carried mask is emptied
    # in one random modality with this probability. At inference an object entering a modality's
    # view (a far car reaching the LiDAR grid, a car leaving the camera's edge and coming back) has
    # an empty carry there; in short training clips that almost never happens, and without this the
    # decoder learns "empty carry -> absent" and never picks such an object up.
    carry_drop: float = 0.2
    # On a tracked frame, each object's carry is withheld altogether (no dense prompt in either
    # modality) with this probability: that frame is tracked from memory alone, as SAM2 tracks every
    # frame. Without it the carry answers every tracked frame and the memory attention learns
    # nothing (measured on session 5's weights: dev semi mask 59.1 / 74.2 with the memory bank,
    # 59.4 / 74.8 with an empty one). 0.5 for a 100-step fine-tune did not teach it either
    # (docs/HISTORY.md, session 11): a recipe that needs the memory has to start from stage 2.
    carry_none: float = 0.0
    # On a tracked frame, each object's carried image mask is moved by a random shift and scale
    # (``jitter_carry``) with this probability: MaskTrack's deformed previous masks (Perazzi et al.,
    # CVPR 2017). In 2-4 frame training clips the carry is rarely as far off as after 15 frames of
    # tracking, so the decoder learns to trust it; at inference it then follows its own drift.
    # Measured, 100 steps from session 5's weights (4-frame clips, lr 1e-3), dev semi image / LiDAR
    # mIoU, first-frame mask; box: 0.5 gave 62.1 / 72.1, 54.4 / 59.0; the same fine-tune without it
    # 62.3 / 74.7, 53.1 / 61.3 (session 5's weights 61.0 / 74.3, 53.9 / 61.6): the LiDAR lost, so 0.
    carry_jitter: float = 0.0
    jitter_shift: float = 0.15  # the largest shift, a fraction of the mask's extent along each axis
    jitter_scale: float = 0.15  # scales drawn in [1 - s, 1 + s] about the mask's centroid
    # Our addition (``first_prompt``): a first mask prompt gives, with this probability, the object's
    # true mask in the other modality too, empty where the object is absent there. Why: on single
    # frames every mask prompt is a true mask of a present object, so the object score can learn
    # whether a mask is given instead of what it holds, and two of three from-scratch stage-1 runs
    # did (docs/HISTORY.md, sessions 18-19); tracked, such a score keeps every emptied carry present.
    # An empty true mask judged absent makes "a mask is given" no answer. It teaches through the
    # training data what ``MaskDecoder.score_evidence`` hands the score head directly, and leaves
    # the decoder as it is: with score_evidence, two runs tracked the LiDAR 12-15 points worse.
    # Measured at 0.5: 1 of 4 stage-1 runs learned the LiDAR reading (sessions 19-20), as 1 of 3
    # did without it, so the default stays 0; ``score_reading`` is the check that holds. With
    # ``SAM4DConfig.score_from_mask`` as well, 4 of 4 read (session 21).
    both_masks: float = 0.0
    # Our addition (``run_clip``): a clip's first k tracked frames, k drawn from 0..burn_in per clip,
    # are decoded without gradient and without loss, ahead of the clip's supervised frames (the data
    # set reads ``clip_len + burn_in`` frames). Why: at inference a tracked frame's carry has been
    # through up to 19 frames of the model's own decoding, in training through 3 at most, and
    # retrains track camera-first objects as well as session 5's weights for 3 frames after the
    # prompt, then fade (dev image IoU 1 / 3 / 16 frames on: 70 / 59 / 48, shipped 71 / 63 / 61;
    # docs/HISTORY.md, session 20). Scheduled sampling's remedy (Bengio et al., NeurIPS 2015): train
    # on the carries the model itself makes after k frames. A frame without gradient costs its
    # forward pass only and keeps no activations; 8-frame clips with gradient cost twice a 4-frame
    # step and, at the same cost, did not help (session 20). Measured (session 23, one pair of stage-2
    # runs from one stage 1, the recipe at ``--decode-points 0.5``): 6 made a stage 2 1.45x as long
    # (17.9 against 12.4 min) and lost the image on both splits, dev semi mask 68.2 / 64.8 -> 66.2 /
    # 64.9, test 77.5 / 73.0 -> 74.6 / 77.8 (image click -> LiDAR 59.8 -> 62.2, LiDAR click -> image
    # 70.5 -> 71.0): supervising drifted carries did not stop the fade, so the default stays 0.
    burn_in: int = 0
    # Our addition (``run_clip``): with this probability a clip's carried image masks are not moved
    # by the optical flow (they stay where the previous frame had them; the LiDAR carry still moves
    # by the ego-motion). Why: session 5's weights were trained on a carry moved by a
    # scale and shift fitted to the object's LiDAR points, which overlapped the true current masks at
    # mean IoU 0.58 on val, below the flow's 0.70 (unmoved: 0.66; mask_carry.py); every retrain
    # since trains on the flow's carry, and every one loses the small camera-first objects session 5's
    # weights recover after they fade (docs/HISTORY.md, sessions 20, 24). A decoder that has only seen
    # well-placed carries may learn to copy them; one that has seen carries a motion behind, to find
    # the object near them. At inference the flow moves the carry either way. Measured (session 24,
    # one run at 0.5 against the same command without it, the recipe's 300-step stage 2 from one
    # stage 1, raw / averaged weights): dev semi mask 72.5 / 76.8 -> 72.4 / 75.1, 72.4 / 78.1 -> 72.0
    # / 79.4; test 79.3 / 81.3 -> 79.1 / 75.2, 80.1 / 86.8 -> 79.1 / 81.8; image click -> LiDAR +2.7 /
    # +2.0. The image as before, the test LiDAR 5-6 points lower; a stage 2 ~18% faster (no flow to
    # compute: 16.1 min against 19.5 for the same command uncontended in session 23). Off.
    carry_unwarped: float = 0.0


CATEGORY_MODALITIES = {"both": ("img", "pts"), "img": ("img",), "pts": ("pts",)}


def first_prompt(clip_frame, o: int, rng: np.random.Generator, sim: SimConfig, modalities, S: int,
                 category: str = "both") -> ObjectPrompt:
    """Object o's first prompt, in one of the modalities its ``category`` (``Clip.categories``: where
    it was large enough to be a target) allows and it is present in."""
    present = [m for m in modalities if m in CATEGORY_MODALITIES[category]
               and bool((clip_frame.img_present if m == "img" else clip_frame.pts_present)[o])]
    if not present:
        present = [m for m in modalities]
    m = present[rng.integers(len(present))]
    gt = clip_frame.img_gt[o] if m == "img" else clip_frame.pts_gt[o]
    kind = rng.choice(3, p=np.array(sim.first_prompt_probs) / sum(sim.first_prompt_probs))
    prompt = ObjectPrompt()
    if not gt.any():  # absent in every modality of the model: a negative click somewhere
        kind = 1
    if kind == 0:
        prompt.by_modality[m] = ModalityPrompt(mask=gt.float())
        if sim.both_masks > 0 and len(modalities) > 1 and rng.random() < sim.both_masks:  # no draw at 0
            k = other(m)
            there = bool((clip_frame.img_present if k == "img" else clip_frame.pts_present)[o])
            gt_k = clip_frame.img_gt[o] if k == "img" else clip_frame.pts_gt[o]
            prompt.by_modality[k] = ModalityPrompt(mask=gt_k.float() * there)  # empty where the score's target is 0
    elif kind == 1:
        click = sample_click(gt, None, rng) if gt.any() else (int(rng.integers(gt.numel())), 0)
        pts = torch.as_tensor(clip_frame.input.points)
        prompt.by_modality[m] = ModalityPrompt(points=click_coords(m, click[0], pts, S), labels=torch.tensor([click[1]]))
    else:
        pts = torch.as_tensor(clip_frame.input.points)
        box = image_box(gt, rng, sim.box_noise) if m == "img" else lidar_box(pts, gt, rng, sim.box_noise)
        prompt.by_modality[m] = ModalityPrompt(box=box)
    return prompt


def corrective_prompt(model: SAM4DLite, out: TrackOutput, clip_frame, o: int, prev: ObjectPrompt | None,
                      rng: np.random.Generator) -> ObjectPrompt:
    """Adds one click in the error region of the worse modality, with the previous logits as a
    dense prompt, to the object's prompt on this frame."""
    S = model.config.image_size
    ious = {}
    preds = {}
    for m in model.modalities:
        present = bool((clip_frame.img_present if m == "img" else clip_frame.pts_present)[o])
        if not present:
            continue
        logit = out.masks[m][o].detach()
        if m == "img":
            logit = F.interpolate(logit[None, None], size=(S, S), mode="bilinear", align_corners=False)[0, 0]
        gt = clip_frame.img_gt[o] if m == "img" else clip_frame.pts_gt[o]
        preds[m] = logit
        ious[m] = float(soft_iou((logit > 0).reshape(1, -1), gt.reshape(1, -1).bool())[0])
    prompt = ObjectPrompt(by_modality={k: ModalityPrompt(v.points, v.labels, v.box, None)
                                       for k, v in (prev.by_modality.items() if prev else [])})
    if not ious:
        return prompt
    m = min(ious, key=ious.get)
    gt = clip_frame.img_gt[o] if m == "img" else clip_frame.pts_gt[o]
    click = sample_click(gt, preds[m] > 0, rng)
    if click is None:
        return prompt
    pts = torch.as_tensor(clip_frame.input.points)
    xy = click_coords(m, click[0], pts, S)
    mp = prompt.get(m)
    if mp.points is None:
        mp.points, mp.labels = xy, torch.tensor([click[1]])
    else:
        mp.points, mp.labels = torch.cat([mp.points, xy]), torch.cat([mp.labels, torch.tensor([click[1]])])
    for k in model.modalities:  # previous masks as dense prompts (SAM's iterative refinement)
        if k in preds or k == m:
            prompt.get(k).mask = torch.sigmoid(preds.get(k, out.masks[k][o].detach()))
    return prompt


def drop_carry(prompts: list[ObjectPrompt | None], rng: np.random.Generator, p: float,
               p_none: float = 0.0) -> list[ObjectPrompt | None]:
    """``SimConfig.carry_drop``: each carried prompt with two modalities has, with probability p,
    one modality's mask replaced by an empty one (what an object absent there carries).
    ``SimConfig.carry_none``: with probability p_none a carried prompt is withheld (None)."""
    if p_none > 0:
        prompts = [None if rng.random() < p_none else pr for pr in prompts]
    if p <= 0:
        return prompts
    out = []
    for pr in prompts:
        mods = sorted(pr.by_modality) if pr is not None else []
        if len(mods) > 1 and rng.random() < p:
            m = mods[int(rng.integers(len(mods)))]
            pr = ObjectPrompt({**pr.by_modality, m: ModalityPrompt(mask=torch.zeros_like(pr.by_modality[m].mask))})
        out.append(pr)
    return out


def jitter_carry(prompts: list[ObjectPrompt | None], rng: np.random.Generator, p: float,
                 max_shift: float = 0.15, max_scale: float = 0.15) -> list[ObjectPrompt | None]:
    """``SimConfig.carry_jitter``: each carried image mask (h, w) holding the object is, with
    probability p, resampled under a random similarity about its probability-weighted centroid:
    scale ``s`` in [1 - max_scale, 1 + max_scale], then a shift of up to ``max_shift`` of its extent
    (four probability-weighted standard deviations) along each axis. Bilinear, zeros outside."""
    if p <= 0:
        return prompts
    out = []
    for pr in prompts:
        mp = None if pr is None else pr.by_modality.get("img")
        if mp is None or mp.mask is None or float(mp.mask.max()) <= 0.5 or rng.random() >= p:
            out.append(pr)
            continue
        m = mp.mask
        h, w = m.shape
        ys = (torch.arange(h, dtype=m.dtype) + 0.5) / h * 2 - 1  # grid_sample's coordinates
        xs = (torch.arange(w, dtype=m.dtype) + 0.5) / w * 2 - 1
        mass = m.sum()
        cy, cx = (m.sum(1) @ ys) / mass, (m.sum(0) @ xs) / mass
        sy = ((m.sum(1) @ (ys - cy) ** 2) / mass).sqrt()
        sx = ((m.sum(0) @ (xs - cx) ** 2) / mass).sqrt()
        s = 1.0 + float(rng.uniform(-max_scale, max_scale))
        dx, dy = (float(v) for v in rng.uniform(-max_shift, max_shift, 2))
        dx, dy = dx * 4 * float(sx), dy * 4 * float(sy)  # a box of side L has a deviation of L / 3.5
        # Output cell x shows the input at c + (x - c - d) / s: the mask scaled about c, then moved by d.
        gx = (cx + (xs - cx - dx) / s)[None, :].expand(h, w)
        gy = (cy + (ys - cy - dy) / s)[:, None].expand(h, w)
        grid = torch.stack([gx, gy], -1)
        moved = F.grid_sample(m[None, None], grid[None], mode="bilinear", padding_mode="zeros",
                              align_corners=False)[0, 0]
        out.append(ObjectPrompt({**pr.by_modality, "img": ModalityPrompt(mask=moved)}))
    return out


def frozen_encoders(model: SAM4DLite) -> list[torch.nn.Parameter]:
    """Hold the image and LiDAR encoders' weights (``TrainConfig.freeze_encoders``); returns them.

    Our option, not the paper's (SAM4D trains every part in every stage). A second stage learns to
    track: the memory, MCMA, the prompt encoder and the decoder. With the encoders' weights out of
    the graph, autograd records nothing inside them (their inputs need no gradient), so the
    backward pass skips them and their activations are not kept. UMPE's depth head, which reads the
    image features, still trains. The optimizer keeps them but never moves them: a parameter whose
    gradient stays None is skipped by AdamW, weight decay included.

    Measured on the lite recipe's stage 2 (session 22): a step 0.85x the time (interleaved on the
    same clips), peak memory 3.5 -> 3.0 GB; in three pairs of runs from the same stage 1, dev semi
    mask 1.1-1.8 image points lower, the LiDAR +5.1, -7.7 and 0.0 (single runs)."""
    frozen = []
    for name in ("image_encoder", "lidar_encoder"):
        enc = getattr(model, name, None)
        if enc is not None:
            enc.requires_grad_(False)
            frozen.extend(enc.parameters())
    return frozen


def decode_subset(feats, clip_frame, share: float, rng: np.random.Generator):
    """The frame as if its scan held only a random ``share`` of its points, after the LiDAR encoder
    saw all of them: ``(feats, clip_frame)`` with the per-point features, points, LiDAR truth and
    presence cut to that subset. Everything after the encoders (prompt fields, decoder heads,
    losses, corrective clicks, the mask carry, the memory encoding) then works on the subset.

    Our addition to the recipe, for a 2-core CPU: with 12-24 objects a step, each (objects x points)
    tensor of the decoder's per-point heads and losses is most of a step's time (halving a scan's
    points halves a stage-1 step), while the voxel encoder and every voxel-level tensor stay whole.
    The mask loss on a random share of the points estimates the loss on all of them without bias,
    as Mask2Former's loss on sampled points (Cheng et al., 2022; uniform here, where a scan's points
    already lie on the surfaces). An object present in the LiDAR with none of its points drawn
    counts as absent on that frame.

    Measured, and not in the shipped recipe (docs/HISTORY.md, sessions 17-18):
    - The recipe at 0.5 (with ``--no-recompute-heads``) trained in 35.8 min (stage 1 15.5 min; 22.8
      min with every point, on the same CPU). But its object scores stopped reading the dense
      (carried) prompts: every tracked LiDAR mask was judged absent (dev semi mask 56.3 / 0.0).
    - The subset is not the cause: the recipe with every point decoded, rerun, has the same fault
      (dev semi mask 46.4 / 0.0). Stage 1 is. There every mask prompt is a true mask of a present
      object, so the score can learn whether a mask is given, not what it holds. One run of two
      with every point learned to read the content, between steps 100 and 500; the other never did.
      Their losses part by step 50: CPU float sums are not bit-reproducible across runs.
    - ``--score-evidence`` (``MaskDecoder.score_evidence``) gives the score that content directly.
      With it the recipe at 0.5 trained in 38.7 min at a 3.58 GB peak, and its scores read the
      carries. It tracks better than the rerun above but worse than session 5's weights: dev semi
      mask 66.2 / 63.2 against 72.6 / 78.3. Small objects' LiDAR masks go empty while they are
      scored present. With every point and ``--score-evidence`` too (70.7 / 66.1, session 19): the
      evidence path, not the subset, costs the LiDAR (``SimConfig.both_masks`` was tried against the
      blind scores: 1 of 4 runs read; ``score_reading`` tells a blind run at its end).
    - With ``SAM4DConfig.score_from_mask`` (``MaskDecoder.mask_evidence``) a stage 1 at 0.5 read
      the LiDAR mask (session 21: 3.04 true / 0.40 emptied, 19.2 min)."""
    if share >= 1.0 or feats.lidar is None:
        return feats, clip_frame
    n = feats.num_points
    keep = np.flatnonzero(rng.random(n) < share)
    idx = torch.from_numpy(keep)
    lid = feats.lidar
    lid = replace(lid, point_feats=lid.point_feats[idx], point_valid=lid.point_valid[idx],
                  point_to_s16=lid.point_to_s16[idx], point_to_s4=lid.point_to_s4[idx])
    feats = replace(feats, points=feats.points[idx], lidar=lid, _cache={})
    pts_gt = clip_frame.pts_gt[:, idx]
    clip_frame = replace(clip_frame, input=replace(clip_frame.input, points=np.asarray(clip_frame.input.points)[keep]),
                         pts_gt=pts_gt, pts_present=clip_frame.pts_present & pts_gt.any(1))
    return feats, clip_frame


def run_clip(model: SAM4DLite, clip, rng: np.random.Generator, sim: SimConfig, w: LossWeights,
             recompute_encoders: bool = False, decode_points: float = 1.0,
             burn_in: int = 0) -> tuple[torch.Tensor, dict]:
    """Track one clip with simulated prompts; returns the mean loss over frames and log values.
    ``recompute_encoders``: activation checkpointing of the encoders (``SAM4DLite.encode_frame``).
    ``decode_points``: the share of each scan's points decoded and supervised (``decode_subset``).
    ``burn_in``: tracked frames 1..burn_in are decoded without gradient or loss (``SimConfig.burn_in``);
    the second prompt, when drawn, falls on a supervised frame after them."""
    cfg = model.config
    O, T = len(clip.obj_ids), len(clip.frames)
    if not 0 <= burn_in <= max(T - 2, 0):
        raise ValueError(f"run_clip: `burn_in` must be >= 0 and leave the prompted frame and one supervised "
                         f"tracked frame of the clip's {T}, got {burn_in!r}")
    banks = [MemoryBank(max_unprompted=cfg.max_unprompted, max_prompted=cfg.max_prompted) for _ in range(O)]
    second = int(rng.integers(1 + burn_in, T)) if (T > 1 and rng.random() < sim.second_prompt_prob) else -1
    unwarped = sim.carry_unwarped > 0 and rng.random() < sim.carry_unwarped  # no draw without it: same steps
    total, logs, n = 0.0, {}, 0

    def add(loss, parts):
        nonlocal total, n
        total = total + loss
        n += 1
        for k, v in parts.items():
            logs[k] = logs.get(k, 0.0) + v

    def correct(out, prompts, cf, feats, memories):
        """``sim.correct_clicks`` corrective clicks in a row on this frame, each decode supervised."""
        for _ in range(sim.correct_clicks):
            prompts = [corrective_prompt(model, out, cf, o, prompts[o], rng) for o in range(O)]
            out = model.track_step(feats, prompts, memories)
            add(*step_loss(model, out, cf, feats, w))
        return out, prompts

    prev = None  # (features, mask logits, object scores) of the previous frame, for the mask carry

    for t, cf in enumerate(clip.frames):
        burn = 1 <= t <= burn_in  # tracked without gradient or loss (SimConfig.burn_in)
        with torch.no_grad() if burn else contextlib.nullcontext():
            feats = model.encode_frame(cf.input, recompute=recompute_encoders)
            if w.depth and "img" in model.modalities and not burn:
                d = depth_loss(model, feats, cf.input)
                total = total + w.depth * d
                logs["depth"] = logs.get("depth", 0.0) + float(d.detach())
            feats, cf = decode_subset(feats, cf, decode_points, rng)
            memories = [b.select(t) for b in banks]
            if t == 0:
                prompts = [first_prompt(cf, o, rng, sim, model.modalities, cfg.image_size, clip.categories[o])
                           for o in range(O)]
                single = all(sum(len(p.points) for p in pr.by_modality.values() if p.points is not None) == 1 and
                             all(p.box is None and p.mask is None for p in pr.by_modality.values()) for pr in prompts)
                out = model.track_step(feats, prompts, memories, multimask=single)
                add(*step_loss(model, out, cf, feats, w))
                if rng.random() < sim.correct_prob:
                    out, prompts = correct(out, prompts, cf, feats, memories)
                if T == 1:  # nothing reads a single frame's memory or carry
                    continue
                # A mask prompt is the frame's output and its memory, as SAM2 keeps it.
                override, scores = {}, dict(out.object_score)
                for m in model.modalities:
                    rows = [pr.by_modality.get(m) for pr in prompts]
                    given = [r is not None and r.mask is not None and r.points is None for r in rows]
                    if any(given):
                        override[m] = torch.stack([mask_to_logits(m, r.mask, feats) if g else out.masks[m][o]
                                                   for o, (r, g) in enumerate(zip(rows, given))])
                        # a given mask is the truth: present where it holds the object, absent where empty
                        holds = torch.tensor([g and bool(r.mask.any()) for r, g in zip(rows, given)])
                        scores[m] = scores[m].masked_fill(torch.tensor(given), -10.0).masked_fill(holds, 10.0)
                entries = model.encode_memory(feats, out, is_prompted=True, masks=override or None)
                masks = {**out.masks, **override}
                prev = (feats, masks, scores)
                for b, e in zip(banks, entries):
                    b.add(e)
                continue
            carried = drop_carry(model.carry_prompts(*prev, feats, use_flow=not unwarped), rng, sim.carry_drop, sim.carry_none)
            carried = jitter_carry(carried, rng, sim.carry_jitter, sim.jitter_shift, sim.jitter_scale)
            out = model.track_step(feats, carried, memories)
            if not burn:
                add(*step_loss(model, out, cf, feats, w))
            if t == second:
                out, prompts = correct(out, [None] * O, cf, feats, memories)
            if t == T - 1:  # the clip's last memory would never be read
                break
            entries = model.encode_memory(feats, out, is_prompted=t == second)
            prev = (feats, out.masks, out.object_score)
            for b, e in zip(banks, entries):
                b.add(e)
    logs = {k: v / (n if not k.startswith("depth") else T - burn_in) for k, v in logs.items()}
    return total / n, logs


@torch.no_grad()
def score_reading(model: SAM4DLite, ds, rng: np.random.Generator, clips: int = 6, margin: float = 0.3) -> dict:
    """Does the object score read what a mask prompt holds, or only that one is given? Our check,
    run at the end of a training run. On ``clips`` single frames of ``ds``, every object present
    in both modalities is prompted with its true masks in both, and again with modality m's mask
    emptied; per modality, the mean score of each (``true``, ``empty``) and ``reads``: whether
    ``true - empty`` is at least ``margin`` logits.

    Why: a model that does not read it keeps an emptied carry present and cannot tell a carried
    mask from its absence. Two of three from-scratch stage-1 runs of the recipe did not (their
    LiDAR scores for the two prompts agreed to two decimals), and after stage 2 they judged every
    tracked LiDAR mask absent (dev semi mask LiDAR 0.0; docs/HISTORY.md, sessions 17-19).

    The margin: blind runs' two LiDAR means differed by 0.08 at most (0.00 in four stage-1 runs,
    -0.03 in one, 0.08 in a blind stage 1's stage 2); runs that track the LiDAR differed by 0.58 at
    least (two stage 2s, one with dev semi LiDAR 77.0). After stage 2 an object whose LiDAR mask is
    emptied while its image mask holds it may rightly stay present: the model learned to pick a
    modality up from the other. 0.3 lies between; sessions 19-21 used 1.0, which called that
    stage 2 blind."""
    if len(model.modalities) < 2:
        return {}
    was = model.training
    model.eval()
    sums = {m: {"true": [], "empty": []} for m in model.modalities}
    for _ in range(clips):
        cf = ds.sample(rng).frames[0]
        both = [o for o in range(len(cf.img_present)) if cf.img_present[o] and cf.pts_present[o]]
        if not both:
            continue
        feats = model.encode_frame(cf.input)
        cond = model.condition(feats, [[] for _ in both])
        gt = {"img": cf.img_gt, "pts": cf.pts_gt}
        true = [ObjectPrompt({k: ModalityPrompt(mask=gt[k][o].float()) for k in gt}) for o in both]
        scores = model.decode(feats, true, cond).object_score
        for m in model.modalities:
            emptied = [ObjectPrompt({k: ModalityPrompt(mask=gt[k][o].float() * (k != m)) for k in gt}) for o in both]
            sums[m]["true"] += scores[m].tolist()
            sums[m]["empty"] += model.decode(feats, emptied, cond).object_score[m].tolist()
    model.train(was)
    out = {}
    for m, v in sums.items():
        if v["true"]:
            t, e = float(np.mean(v["true"])), float(np.mean(v["empty"]))
            out[m] = {"true": round(t, 3), "empty": round(e, 3), "reads": t - e >= margin, "objects": len(v["true"])}
    return out


class WeightAverage:
    """An average of a model's weights over the last steps of a run (``TrainConfig.ema``).

    After the n-th optimizer step every floating-point tensor of the state dict moves toward the
    model's: ``avg <- d * avg + (1 - d) * w`` with ``d = min(decay, (n - 1) / n)``; integer buffers
    are the model's. So the average is the plain mean of the weights after steps 1..n while n is
    under ``1 / (1 - decay)``, then an exponential moving average over about that many steps: the
    weights the run started from (an ``--init`` stage's) have no share in it, and a short run
    averages what it has. Not in the paper (SAM2's training keeps no average); our option against
    the variance between runs, measured in ``TrainConfig.ema``'s comment. With a cosine schedule the
    last steps barely move the weights, so a window of ~100 steps (0.99) reaches back to where the
    learning rate is still about a third of its peak (the recipe's 300-step stage 2).
    """

    def __init__(self, model: torch.nn.Module, decay: float):
        if not 0 < decay < 1:
            raise ValueError(f"WeightAverage decay must be in (0, 1), got {decay!r}")
        self.decay, self.updates = float(decay), 0
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items() if v.is_floating_point()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        d = min(self.decay, self.updates / (self.updates + 1))
        for k, v in model.state_dict().items():
            if k in self.shadow:
                self.shadow[k].mul_(d).add_(v.detach(), alpha=1.0 - d)
        self.updates += 1

    def weights(self, model: torch.nn.Module) -> dict:
        """The model's state dict with the averaged tensors in place of its own."""
        return {k: self.shadow[k].clone() if k in self.shadow else v.detach().clone()
                for k, v in model.state_dict().items()}

    def state_dict(self) -> dict:
        return {"decay": self.decay, "updates": self.updates, "shadow": self.shadow}

    def load_state_dict(self, state: dict) -> None:
        if set(state["shadow"]) != set(self.shadow):
            raise ValueError("the checkpoint's weight average holds other tensors than this model")
        self.decay, self.updates = float(state["decay"]), int(state["updates"])
        for k, v in state["shadow"].items():
            self.shadow[k].copy_(v)


# ---------------------------------------------------------------------------------- the loop


@dataclass
class TrainConfig:
    """The training recipe (Table A1, scaled to a 2-core CPU)."""

    steps: int = 450
    lr: float = 2e-3
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    pct_start: float = 0.4
    clip_len: int = 8
    curriculum: float = 0.3
    max_objects: int = 4
    seed: int = 0
    ckpt_every: int = 50
    log_every: int = 1
    num_sequences: int = 24
    frames_per_sequence: int = 40
    variant: str = "sam4d"
    split: str = "train"  # generated when --data is not given; "train-nuscenes" for Table 3's fine-tuning
    image_size: int = 256
    voxel_size: float = 0.0  # 0: the model config's (the resolution ablation, Table 5, sets both)
    min_pixels: int = 100  # a target on the clip's first frame, promptable there (as evaluate selects)
    min_points: int = 20
    visible_pixels: int = 16  # present on a frame: one stride-4 cell of the 256 model image
    visible_points: int = 5
    recompute_encoders: bool = False  # activation checkpointing of the encoders: less memory, more time
    # The same for the decoder's per-pixel / per-point mask logits (MaskDecoder.recompute_heads). On
    # 30 stage-2 steps (4-frame clips, 12 objects, heap cap on): peak 3403 -> 3008 MB, 172 -> 188 s.
    recompute_heads: bool = True
    # The share of each scan's points decoded and supervised in a step (run_clip, decode_subset);
    # 0.5 halves a stage-1 step but trained object scores blind to the carried masks (its docstring).
    decode_points: float = 1.0
    # The encoders' weights held as they are (a second stage's option): no gradient reaches them, so
    # the backward pass skips them and keeps none of their activations (``frozen_encoders``).
    freeze_encoders: bool = False
    # Decay of an average of the weights kept beside them (WeightAverage), 0: none. With it the run
    # also writes OUT/ema.pt, a checkpoint of the averaged weights (``--export`` ships that one).
    # Measured (session 24, the recipe's 300-step stage 2 at 0.99, two runs from two stage 1s and a
    # third with --carry-unwarped 0.5; the raw last.pt against ema.pt of the same run): dev semi
    # mask 72.5 / 76.8 -> 72.4 / 78.1, 72.0 / 77.1 -> 72.1 / 77.8, 72.4 / 75.1 -> 72.0 / 79.4; test
    # semi mask 79.3 / 81.3 -> 80.1 / 86.8, 77.9 / 81.9 -> 77.0 / 82.6, 79.1 / 75.2 -> 79.1 / 81.8:
    # the LiDAR +0.7 to +6.6 in all six, the image within +-1. The shipped weights are the first
    # run's average. Off by default (the recipe's stage 2 sets it).
    ema: float = 0.0
    sim: SimConfig = field(default_factory=SimConfig)
    weights: LossWeights = field(default_factory=LossWeights)

    def __post_init__(self) -> None:
        checks = {
            "steps": (self.steps >= 1, ">= 1"), "lr": (self.lr > 0, "> 0"),
            "weight_decay": (self.weight_decay >= 0, ">= 0"), "grad_clip": (self.grad_clip > 0, "> 0"),
            "pct_start": (0 < self.pct_start < 1, "in (0, 1)"), "clip_len": (self.clip_len >= 1, ">= 1"),
            "curriculum": (0 <= self.curriculum <= 1, "in [0, 1]"), "max_objects": (self.max_objects >= 1, ">= 1"),
            "ckpt_every": (self.ckpt_every >= 1, ">= 1"), "log_every": (self.log_every >= 1, ">= 1"),
            "num_sequences": (self.num_sequences >= 1, ">= 1"),
            "frames_per_sequence": (self.frames_per_sequence >= 1, ">= 1"),
            "voxel_size": (self.voxel_size >= 0, ">= 0 (0: the model config's)"),
            "decode_points": (0 < self.decode_points <= 1, "in (0, 1]"),
            "ema": (0 <= self.ema < 1, "in [0, 1) (0: no average)"),
            "sim.carry_drop": (0 <= self.sim.carry_drop <= 1, "in [0, 1]"),
            "sim.both_masks": (0 <= self.sim.both_masks <= 1, "in [0, 1]"),
            "sim.carry_none": (0 <= self.sim.carry_none <= 1, "in [0, 1]"),
            "sim.carry_jitter": (0 <= self.sim.carry_jitter <= 1, "in [0, 1]"),
            "sim.jitter_shift": (0 <= self.sim.jitter_shift <= 1, "in [0, 1]"),
            "sim.jitter_scale": (0 <= self.sim.jitter_scale < 1, "in [0, 1)"),
            "sim.carry_unwarped": (0 <= self.sim.carry_unwarped <= 1, "in [0, 1]"),
            "sim.correct_clicks": (self.sim.correct_clicks >= 1, ">= 1"),
            "sim.burn_in": (self.sim.burn_in >= 0 and (self.sim.burn_in == 0 or self.clip_len >= 2),
                            ">= 0, and 0 with clip_len 1 (single frames track nothing)"),
        }
        for name, (ok, want) in checks.items():
            if not ok:
                flag = "--" + name.split(".")[-1].replace("_", "-")
                value = getattr(self.sim, name[4:]) if name.startswith("sim.") else getattr(self, name)
                raise ValueError(f"TrainConfig.{name} ({flag}) must be {want}, got {value!r}")


def curriculum_length(step: int, tc: TrainConfig) -> int:
    """Clip length at a step: from 2 frames up to ``clip_len`` over the first ``curriculum``
    fraction of the run. Our addition to the recipe: SAM4D starts from SAM2's weights, we start
    from scratch, and with 8-frame clips at once the unprompted frames (7 of 8, which a fresh
    model cannot track) teach it only to predict nothing. Short clips first make single-frame
    segmentation, then tracking, learnable; and the early steps are cheaper."""
    if tc.curriculum <= 0 or tc.clip_len <= 2:
        return tc.clip_len
    frac = min(1.0, step / (tc.curriculum * tc.steps))
    return int(round(2 + (tc.clip_len - 2) * frac))


def one_cycle(opt: torch.optim.Optimizer, tc: TrainConfig) -> torch.optim.lr_scheduler.OneCycleLR:
    """Table A1's schedule: OneCycleLR, cosine, from lr / 10 up to lr over ``pct_start`` of the steps,
    then down to lr / 1000. torch ends the warm-up at step ``pct_start * steps - 1``, which must be
    past step 0 (at 0 it divides by zero, below it runs backwards), so a run of a few steps (a smoke
    run, ``--steps 10 --pct-start 0.1``) warms up over 1.5 steps instead; longer runs are unchanged."""
    pct = max(tc.pct_start, min(0.9, 1.5 / tc.steps))
    return torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=tc.lr, total_steps=tc.steps, pct_start=pct,
                                               anneal_strategy="cos", div_factor=10.0, final_div_factor=100.0)


def _dist_info() -> tuple[int, int]:
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
        return int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    return 0, 1


def prepare_sequences(data: str | None, cache: Path, tc: TrainConfig, labels: str) -> list:
    """Sequence folders to train on: ``data`` if given, else the train split generated into ``cache``."""
    from data_synth import load_sequence  # noqa: F401  (fails early if the generator is missing)

    if data:
        root = Path(data)
        if (root / "meta.json").is_file():
            return [root]
        dirs = sorted(p for p in root.iterdir() if (p / "meta.json").is_file())
        if not dirs:
            raise ValueError(f"--data {data}: no sequence folders (with meta.json) found")
        return dirs
    if labels != "truth":
        raise ValueError("--labels pseudo needs a folder: --labels pseudo DIR")
    from data_synth import SceneConfig, generate_sequence, save_sequence
    from data_synth.splits import get_split

    sp = get_split(tc.split)
    out = []
    from tqdm import tqdm

    tag = "" if sp.preset == "default" else f"_{sp.preset}"
    for s in tqdm(sp.seeds[: tc.num_sequences], desc=f"generating {sp.name} split", disable=_dist_info()[0] != 0):
        d = cache / f"seed_{s:05d}_{tc.frames_per_sequence}f{tag}"
        if not (d / "meta.json").is_file():
            cfg = SceneConfig.from_preset(sp.preset, seed=s, num_frames=tc.frames_per_sequence)
            save_sequence(generate_sequence(cfg), d)
        out.append(d)
    return out


def train(tc: TrainConfig, out_dir: str | Path, *, data: str | None = None, labels: str = "truth",
          pseudo_dir: str | None = None, resume: bool = False, device: str = "cpu",
          model_config: SAM4DConfig | None = None, rerun: bool = True, progress: bool = True,
          stop_after: int | None = None, init: str | Path | None = None,
          check_scores: bool = True) -> tuple[Path, SAM4DLite]:
    """Train; returns the checkpoint path (``out_dir/last.pt``) and the trained model.

    ``stop_after`` ends the run after that many steps without finishing the schedule, as an
    interruption would (tests of ``resume`` use it). ``init``: start from the weights (and model
    config) of a checkpoint, with a fresh optimizer and schedule: a second training stage or a
    fine-tuning (Table 3). ``check_scores``: when the run ends, ``score_reading`` goes into the
    checkpoint and is printed, with a warning where the LiDAR's object score does not read it."""
    import torch.distributed as dist
    from tqdm import tqdm

    from .data import ClipDataset

    cap_heap_growth()
    rank, world = _dist_info()
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / "last.pt"
    torch.manual_seed(tc.seed)
    cfg = model_config or SAM4DConfig.lite(image_size=tc.image_size)
    state = None
    if resume and ckpt_path.is_file():
        state = load_checkpoint(ckpt_path)
        cfg = config_from_dict(state["config"])
    init_state = None
    if init is not None and state is None:
        init_state = load_checkpoint(init)
        cfg = replace(config_from_dict(init_state["config"]), image_size=tc.image_size)
    if state is None and tc.voxel_size:
        cfg = replace(cfg, voxel_size=tc.voxel_size)
    model = build_sam4d(cfg, variant=tc.variant).to(device)
    model.mask_decoder.recompute_heads = tc.recompute_heads
    if init_state is not None:
        fresh = load_matching(model, init_state["model"])
        if fresh and rank == 0:
            print(f"--init {init}: {len(fresh)} tensors not in the checkpoint start fresh, or are adapted: "
                  f"{', '.join(fresh[:6])}{' ...' if len(fresh) > 6 else ''}")
    if world > 1:  # every rank starts from rank 0's weights
        for p in model.parameters():
            dist.broadcast(p.data, src=0)
    if tc.freeze_encoders:
        frozen = frozen_encoders(model)
        if rank == 0:
            print(f"--freeze-encoders: {sum(p.numel() for p in frozen)} of {sum(p.numel() for p in model.parameters())} "
                  "weights held" + ("" if init_state is not None or state is not None else
                                    "; warning: without --init they stay at their random initial values"))
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    sched = one_cycle(opt, tc)
    average = WeightAverage(model, tc.ema) if tc.ema else None
    start, train_seconds = 0, 0.0
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        if average is not None:
            if "ema" not in state:
                raise ValueError(f"--resume with --ema: {ckpt_path} was written without a weight average")
            average.load_state_dict(state["ema"])
        torch.set_rng_state(state["torch_rng"])
        start = int(state["step"])
        train_seconds = float(state.get("train_seconds", 0.0))
    seqs = prepare_sequences(pseudo_dir if labels == "pseudo" else data, out_dir.parent / "data_cache", tc, labels)
    ds = ClipDataset(seqs, clip_len=tc.clip_len + tc.sim.burn_in, max_objects=tc.max_objects, image_size=model.config.image_size,
                     labels=labels, seed=tc.seed, min_pixels=tc.min_pixels, min_points=tc.min_points,
                     visible_pixels=tc.visible_pixels, visible_points=tc.visible_points)
    csv_path = out_dir / "train_log.csv"
    log_cols = ["step", "lr", "loss", "img_mask", "img_iou", "pts_mask", "pts_iou", "depth", "sec_per_step"]
    if rank == 0 and (start == 0 or not csv_path.is_file()):
        with open(csv_path, "w", newline="") as f:
            csv.writer(f).writerow(log_cols)
    elif rank == 0:  # a run killed after its last checkpoint logged steps that will be redone
        rows = list(csv.reader(open(csv_path)))
        kept = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) <= start]
        tmp = csv_path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            csv.writer(f).writerows(kept)
        os.replace(tmp, csv_path)
    if rerun and rank == 0:
        import rerun as rr

        rr.init("sam4d_lite_train", spawn=False)
        rr.save(str(out_dir / "train.rrd"))
    model.train()
    bar = tqdm(range(start, tc.steps), initial=start, total=tc.steps, desc="train", disable=not progress or rank != 0)
    t_last = time.perf_counter()
    for step in bar:
        if stop_after is not None and step >= start + stop_after:
            break
        rng = np.random.default_rng((tc.seed, step, rank))
        clip = ds.sample(rng)
        burn = int(rng.integers(0, tc.sim.burn_in + 1)) if tc.sim.burn_in else 0  # no draw without it: same steps
        clip.frames = clip.frames[: burn + curriculum_length(step, tc)]
        loss, logs = run_clip(model, clip, rng, tc.sim, tc.weights, tc.recompute_encoders, tc.decode_points,
                              burn_in=burn)
        opt.zero_grad(set_to_none=True)  # an unused parameter is skipped, the same way after a resume
        loss.backward()
        if world > 1:
            for p in model.parameters():
                if not p.requires_grad:  # frozen: a zero gradient would still move it (AdamW's decay)
                    continue
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                dist.all_reduce(p.grad)
                p.grad /= world
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        lr_used = sched.get_last_lr()[0]
        opt.step()
        sched.step()
        if average is not None:
            average.update(model)
        now = time.perf_counter()
        dt, t_last = now - t_last, now
        train_seconds += dt
        if rank == 0:
            loss_v = float(loss.detach())
            row = {"step": step + 1, "lr": lr_used, "loss": loss_v, "sec_per_step": dt, **logs}
            bar.set_postfix(loss=f"{loss_v:.3f}", img=f"{logs.get('img_iou', 0):.2f}",
                            pts=f"{logs.get('pts_iou', 0):.2f}", s_it=f"{dt:.2f}")
            with open(csv_path, "a", newline="") as f:
                csv.writer(f).writerow([row.get(c, "") for c in log_cols])
            if rerun:
                import rerun as rr

                rr.set_time("step", sequence=step + 1)
                for k, v in row.items():
                    if k != "step":
                        rr.log(f"train/{k}", rr.Scalars(float(v)))
            if (step + 1) % tc.ckpt_every == 0 or step + 1 == tc.steps:
                atomic_torch_save({
                    "config": model.config.to_dict(), "model": model.state_dict(), "optimizer": opt.state_dict(),
                    "scheduler": sched.state_dict(), "step": step + 1, "torch_rng": torch.get_rng_state(),
                    "train_config": asdict(tc), "train_seconds": train_seconds, "peak_rss_mb": peak_rss_mb(),
                    "machine": machine_info(),  # the seconds are this CPU's: 2-core hosts differ up to ~2x
                    **({"ema": average.state_dict()} if average is not None else {}),
                }, ckpt_path)
    finished = start < tc.steps and (stop_after is None or start + stop_after >= tc.steps)
    if rank == 0 and average is not None and finished:
        averaged = copy.deepcopy(model)
        averaged.load_state_dict(average.weights(model))
        last = load_checkpoint(ckpt_path)
        atomic_torch_save({"config": last["config"], "model": averaged.state_dict(), "step": last["step"],
                           "train_config": last["train_config"], "train_seconds": last["train_seconds"],
                           "peak_rss_mb": last["peak_rss_mb"], "ema_decay": average.decay}, out_dir / "ema.pt")
    if rank == 0 and check_scores and finished:
        runs = [(ckpt_path, model, "")] + ([(out_dir / "ema.pt", averaged, "averaged weights, ")]
                                           if average is not None else [])
        for path, m_, what in runs:
            reading = score_reading(m_, ds, np.random.default_rng((tc.seed, tc.steps, 99)))
            if not reading:
                continue
            saved = load_checkpoint(path)
            saved["score_reading"] = reading
            atomic_torch_save(saved, path)
            print(f"{what}object score, true mask prompt vs emptied: " +
                  "; ".join(f"{m} {v['true']:.2f} vs {v['empty']:.2f}" for m, v in reading.items()))
            if "pts" in reading and not reading["pts"]["reads"]:
                print(f"WARNING: {what}the pts object score does not read what a mask prompt holds "
                      "(train.score_reading): tracked, this model keeps an emptied carry as present or loses "
                      "every carried mask. Train this stage again with another --seed.")
    if world > 1:
        dist.barrier()
    return ckpt_path, model


# glibc's malloc serves a large block from its heap once a block of that size has been freed (the mmap
# threshold rises with every freed mmapped block, up to 32 MiB), so the tensors one step frees stay in
# the heap, fragmented, and the process grows from step to step. A fixed threshold sends every block
# over it to mmap, given back to the system when freed. Measured over 30 stage-2 steps (clips of 4
# frames, 12 objects): peak RSS 4.37 -> 3.54 GB at the same speed; 128 KiB reaches 3.29 GB, 33% slower
# (every block a fresh mapping to fault in). The lite recipe's whole stage 2 (220 steps): 5.25 -> 4.14 GB.
MMAP_THRESHOLD = 4 << 20


def cap_heap_growth(threshold: int = MMAP_THRESHOLD) -> bool:
    """Fix glibc's mmap threshold (``mallopt(M_MMAP_THRESHOLD)``) for the rest of the process.
    Returns False, changing nothing, where the C library is not glibc."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(-3, int(threshold)))  # -3: M_MMAP_THRESHOLD in glibc's malloc.h
    except (OSError, AttributeError):
        return False


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (Linux reports ru_maxrss in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def export_checkpoint(run_dir: str | Path, dest_dir: str | Path | None = None, *, weights: str = "last.pt",
                      earlier: Sequence[str | Path] = (), **info) -> Path:
    """Ship a run: weights-only checkpoint, training log, curves and a JSON summary into the
    package's ``checkpoints/`` folder (what ``SAM4DPredictor.from_checkpoint()`` loads).

    ``weights``: the run folder's checkpoint to ship (``ema.pt``: the averaged weights of a run with
    ``--ema``). ``earlier``: the run folders of the stages before it, oldest first (stage 1 of a
    two-stage recipe, whose ``last.pt`` the run was ``--init`` from): the shipped log holds every
    stage's rows, numbered on (a ``stage`` column tells them apart and the curves mark where each
    starts), and the summary's time is their sum, its peak memory their largest, with each stage's
    own under ``stages``. ``info``: more keys for the summary (a ``recipe``, a note)."""
    import json

    from .checkpoint import save_model
    from .predictor import DEFAULT_CHECKPOINT

    runs = [Path(r) for r in (*earlier, run_dir)]
    for r in runs:
        if not (r / "train_log.csv").is_file():
            raise FileNotFoundError(f"export_checkpoint: {r} holds no train_log.csv (is it a training run folder?)")
    dest_dir = Path(dest_dir) if dest_dir else DEFAULT_CHECKPOINT.parent
    dest_dir.mkdir(parents=True, exist_ok=True)
    state = load_checkpoint(runs[-1] / weights)
    model = SAM4DLite(config_from_dict(state["config"]))
    model.load_state_dict(state["model"])
    stages = [load_checkpoint(r / "last.pt") for r in runs[:-1]] + [state]
    summary = {"step": sum(int(st["step"]) for st in stages),
               "train_seconds": round(sum(float(st.get("train_seconds") or 0.0) for st in stages), 1),
               "peak_rss_mb": max(float(st.get("peak_rss_mb") or 0.0) for st in stages),
               "train_config": state.get("train_config"), "machine": state.get("machine"),
               **({"ema_decay": state["ema_decay"]} if "ema_decay" in state else {}), **info}
    if len(runs) > 1:
        summary["stages"] = [{"run": str(r), "steps": int(st["step"]), "train_seconds": st.get("train_seconds"),
                              "peak_rss_mb": st.get("peak_rss_mb"), "train_config": st.get("train_config"),
                              "machine": st.get("machine"),
                              **({"score_reading": st["score_reading"]} if "score_reading" in st else {})}
                             for r, st in zip(runs, stages)]
    save_model(dest_dir / DEFAULT_CHECKPOINT.name, model, summary=summary)
    rows, offset = [], 0
    for i, r in enumerate(runs):
        with open(r / "train_log.csv", newline="") as f:
            stage_rows = list(csv.DictReader(f))
        stage = {"stage": i + 1} if len(runs) > 1 else {}  # one run's log ships as it is
        rows += [{**row, "step": int(row["step"]) + offset, **stage} for row in stage_rows]
        offset += int(stages[i]["step"])
    tmp = dest_dir / "train_log.csv.tmp"
    with open(tmp, "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["step"])
        wr.writeheader()
        wr.writerows(rows)
    os.replace(tmp, dest_dir / "train_log.csv")
    plot_curves(dest_dir / "train_log.csv", dest_dir / "train_curves.png")
    tmp = dest_dir / "training.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, default=str))
    os.replace(tmp, dest_dir / "training.json")
    return dest_dir / DEFAULT_CHECKPOINT.name


def plot_curves(csv_path: str | Path, png_path: str | Path) -> None:
    """Loss and training IoU curves from ``train_log.csv`` as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(csv_path)))
    step = np.array([int(r["step"]) for r in rows])

    def col(k):
        return np.array([float(r[k]) if r.get(k) not in (None, "") else np.nan for r in rows])

    def smooth(x, k=25):
        if len(x) < k:
            return x
        return np.convolve(np.nan_to_num(x), np.ones(k) / k, mode="valid")

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    ax[0].plot(step[: len(smooth(col("loss")))], smooth(col("loss")))
    ax[0].set(title="loss (moving mean)", xlabel="step", yscale="log")
    for k in ("img_iou", "pts_iou"):
        ax[1].plot(step[: len(smooth(col(k)))], smooth(col(k)), label=k)
    ax[1].set(title="training IoU (moving mean)", xlabel="step", ylim=(0, 1))
    ax[1].legend()
    stage = [r.get("stage") for r in rows]
    for i in range(1, len(rows)):  # a shipped log of several training stages: mark where each starts
        if stage[i] != stage[i - 1]:
            for a in ax:
                a.axvline(step[i], color="grey", lw=0.8, ls="--")
            ax[1].text(step[i], 0.03, f" stage {stage[i]}", color="grey", fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m sam4d_lite.train", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="run folder: last.pt, train_log.csv, train.rrd")
    p.add_argument("--data", help="a sequence folder or a folder of them (default: generate the train split)")
    p.add_argument("--labels", nargs="+", default=["truth"], metavar=("truth|pseudo", "DIR"),
                   help="'truth' (the generator's labels) or 'pseudo DIR' (the data engine's output)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--init", help="start from this checkpoint's weights (a second stage, a fine-tuning)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--variant", default="sam4d", choices=["sam4d", "camera-only", "lidar-only", "no-ego"])
    p.add_argument("--split", default="train", help="split generated when --data is not given (train, train-nuscenes)")
    p.add_argument("--image-size", type=int, default=256, help="model input resolution (the ablation's second one: 128)")
    p.add_argument("--config", choices=["lite", "base"], default="lite")
    p.add_argument("--tiny", action="store_true", help="a very small model (tests, smoke runs)")
    p.add_argument("--no-rerun", action="store_true")
    p.add_argument("--carry-drop", type=float, default=SimConfig.carry_drop,
                   help="probability that a tracked object's carried mask is emptied in one modality")
    p.add_argument("--both-masks", type=float, default=SimConfig.both_masks,
                   help="probability that a first mask prompt also gives the other modality's true mask, empty "
                        "where the object is absent there (SimConfig.both_masks; stage 1 of the recipe)")
    p.add_argument("--carry-none", type=float, default=SimConfig.carry_none,
                   help="probability that a tracked object gets no carried mask at all (tracked from memory alone)")
    p.add_argument("--carry-jitter", type=float, default=SimConfig.carry_jitter,
                   help="probability that a tracked object's carried image mask is shifted and scaled at random")
    p.add_argument("--jitter-shift", type=float, default=SimConfig.jitter_shift,
                   help="largest carry shift, a fraction of the mask's extent")
    p.add_argument("--jitter-scale", type=float, default=SimConfig.jitter_scale,
                   help="carry scales drawn in [1 - s, 1 + s]")
    p.add_argument("--carry-unwarped", type=float, default=SimConfig.carry_unwarped,
                   help="probability that a clip's carried image masks stay unmoved instead of following the "
                        "optical flow (SimConfig.carry_unwarped)")
    p.add_argument("--correct-clicks", type=int, default=SimConfig.correct_clicks,
                   help="corrective clicks in a row on a corrected frame, each in the error region the last left "
                        "(SimConfig.correct_clicks; SAM2 samples several)")
    p.add_argument("--burn-in", type=int, default=SimConfig.burn_in,
                   help="tracked frames, up to this many per clip (drawn 0..K), decoded without gradient before "
                        "the supervised ones: the carry as the model's own tracking leaves it (SimConfig.burn_in)")
    p.add_argument("--recompute-encoders", action="store_true",
                   help="activation checkpointing of the encoders (peak memory down, time per step up)")
    p.add_argument("--no-recompute-heads", dest="recompute_heads", action="store_false",
                   help="keep the decoder's per-pixel / per-point activations (faster, ~0.4 GB more in stage 2)")
    p.add_argument("--freeze-encoders", action="store_true",
                   help="hold the image and LiDAR encoders' weights (a second stage: faster steps, less memory)")
    p.add_argument("--score-evidence", action="store_true",
                   help="a new model's object score reads the prompt fields' sums (MaskDecoder.score_evidence)")
    p.add_argument("--score-from-mask", action="store_true",
                   help="a new model's object score reads its own decoded mask's peak and area (MaskDecoder.mask_evidence)")
    p.add_argument("--export", action="store_true",
                   help="afterwards, ship OUT/last.pt (OUT/ema.pt with --ema) into the package "
                        "(sam4d_lite/checkpoints/) with its log and curves")
    for f in fields(TrainConfig):
        if f.type in ("int", "float", int, float) and f.name != "image_size":
            p.add_argument("--" + f.name.replace("_", "-"), type=int if f.type in ("int", int) else float,
                           default=getattr(TrainConfig, f.name))
    a = p.parse_args(argv)
    labels = a.labels[0]
    if labels not in ("truth", "pseudo") or (labels == "pseudo") != (len(a.labels) == 2) or len(a.labels) > 2:
        p.error("--labels takes 'truth' or 'pseudo DIR'")
    tc = TrainConfig(**{f.name: getattr(a, f.name) for f in fields(TrainConfig)
                        if f.type in ("int", "float", int, float) and f.name != "image_size"},
                     variant=a.variant, image_size=a.image_size, split=a.split, recompute_encoders=a.recompute_encoders,
                     recompute_heads=a.recompute_heads, freeze_encoders=a.freeze_encoders,
                     sim=SimConfig(carry_drop=a.carry_drop, both_masks=a.both_masks, carry_none=a.carry_none, carry_jitter=a.carry_jitter,
                                   jitter_shift=a.jitter_shift, jitter_scale=a.jitter_scale, burn_in=a.burn_in,
                                   carry_unwarped=a.carry_unwarped, correct_clicks=a.correct_clicks))
    cfg = (SAM4DConfig.base if a.config == "base" else SAM4DConfig.lite)(image_size=a.image_size)
    if a.tiny:
        cfg = tiny_config(image_size=a.image_size)
    # A new model only: --init / --resume keep their own.
    cfg = replace(cfg, score_evidence=a.score_evidence, score_from_mask=a.score_from_mask)
    path, _ = train(tc, a.out, data=a.data, labels=labels, pseudo_dir=a.labels[1] if labels == "pseudo" else None,
                 resume=a.resume, device=a.device, model_config=cfg, rerun=not a.no_rerun, init=a.init)
    if _dist_info()[0] == 0:
        plot_curves(Path(a.out) / "train_log.csv", Path(a.out) / "train_curves.png")
        print(f"checkpoint: {path}")
        if tc.ema:
            print(f"averaged weights: {Path(a.out) / 'ema.pt'}")
        if a.export:
            print(f"shipped: {export_checkpoint(a.out, weights='ema.pt' if tc.ema else 'last.pt')}")


def tiny_config(**overrides) -> SAM4DConfig:
    """A very small model for tests and smoke runs."""
    kw = dict(d_model=32, mem_dim=16, image_size=64, image_channels=(8, 16, 24, 32), image_global_blocks=1,
              voxel_size=0.5, lidar_channels=(8, 8, 16, 16, 32), mcma_layers=1, num_heads=2, decoder_depth=1,
              max_unprompted=2, max_prompted=1)
    kw.update(overrides)
    return SAM4DConfig(**kw)


if __name__ == "__main__":
    main(sys.argv[1:])
