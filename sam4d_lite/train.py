"""Training SAM4D with simulated interactive prompting (paper Sec. 4.5, supp. A.2, Table A1).

    python -m sam4d_lite.train --out runs/lite                       # the shipped checkpoint's recipe
    python -m sam4d_lite.train --recipe classroom --out runs/class   # the training notebook's, minutes
    python -m sam4d_lite.train --out runs/lite --set stage2.steps=300 --set seed=3
    torchrun --nproc_per_node 2 -m sam4d_lite.train --out runs/ddp   # data parallel (gloo on CPU)

A recipe (``RECIPES``) is a named list of stages, each a set of ``TrainConfig`` values; a stage
after the first starts from the weights of the one before. Running a command again continues it:
finished stages are skipped and an interrupted one resumes where its last checkpoint left it.

One step is one clip of consecutive frames with up to ``max_objects`` objects, tracked frame by
frame as at inference: a tracked frame is decoded from the memory-conditioned tokens alone, with
no prompt (paper Sec. 4.4).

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
  backpropagates, while the IoU head learns every candidate's IoU (SAM2's ``supervise_all_iou``).
  A modality where the object is absent gets no mask or IoU supervision, only the object-score
  target 0. Beyond the paper, the depth distribution that lifts image tokens (UMPE) gets an
  auxiliary cross-entropy to the depth of the LiDAR points that project into each token
  (``depth_weight``); the data has LiDAR, so the lifting need not be guessed.
- AdamW + OneCycleLR (cosine, initial lr = max/10) + gradient clipping (Table A1), with a larger
  learning rate and clip for a small model trained from scratch.

Checkpoints are atomic and hold step, optimizer, scheduler and RNG, so a resumed run continues as
an uninterrupted one would: each step's randomness is drawn from a generator seeded by (seed,
step, rank). docs/OPTIONS.md has what the options measured.
"""

from __future__ import annotations

import argparse
import copy
import csv
import difflib
import json
import os
import re
import sys
import time
import typing
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .checkpoint import atomic_torch_save, config_from_dict, load_checkpoint, load_matching, remove_partial_writes
from .modeling.memory import MemoryBank
from .modeling.frame import TrackOutput
from .modeling.model import SAM4DConfig, SAM4DLite, build_sam4d, mask_to_logits
from .modeling.prompts import ModalityPrompt, ObjectPrompt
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
    from .modeling.geometry import project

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


@dataclass
class SimConfig:
    """Prompt simulation of supp. A.2."""

    first_prompt_probs: tuple[float, float, float] = (0.5, 0.25, 0.25)  # mask, click, box
    second_prompt_prob: float = 0.5
    correct_prob: float = 0.5
    # Corrective clicks in a row on a corrected frame, each in the error region the click before it
    # left, every decode supervised, as SAM2 samples its correction points. The evaluation's
    # interactive protocols give a frame several clicks in a row; each one costs a decoder pass.
    correct_clicks: int = 1
    box_noise: float = 0.1
    # Teacher forcing of the memory (``true_memory``): on a tracked frame, with this probability, the
    # memory encoder is given the frame's true masks and presence instead of the model's own output.
    # A fresh model's tracked masks are noise, from which memory attention learns nothing to read;
    # the loop lowers the probability to 0 over the first two thirds of the steps (``teacher_forcing_at``).
    teacher_forcing: float = 0.0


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


def true_memory(model: SAM4DLite, out: TrackOutput, clip_frame, feats) -> tuple[TrackOutput, dict]:
    """Teacher forcing (``SimConfig.teacher_forcing``): ``out`` with object scores set to the
    frame's true presence, and the true masks as logits, for ``SAM4DLite.encode_memory``."""
    scores, masks = {}, {}
    for m in model.modalities:
        gt = clip_frame.img_gt if m == "img" else clip_frame.pts_gt
        present = torch.as_tensor(clip_frame.img_present if m == "img" else clip_frame.pts_present)
        masks[m] = mask_to_logits(m, gt.float(), feats)
        scores[m] = torch.where(present, 10.0, -10.0).to(out.object_score[m])
    return replace(out, object_score=scores), masks


def teacher_forcing_at(step: int, tc: TrainConfig) -> float:
    """``SimConfig.teacher_forcing`` at a step: linear from its value to 0 at 2/3 of the steps."""
    return tc.sim.teacher_forcing * max(0.0, 1.0 - step / (2 / 3 * tc.steps))


def decode_subset(feats, clip_frame, share: float, rng: np.random.Generator):
    """The frame as if its scan held only a random ``share`` of its points, after the LiDAR encoder
    saw all of them: ``(feats, clip_frame)`` with the per-point features, points, LiDAR truth and
    presence cut to that subset. Everything after the encoders (decoder heads, losses, corrective
    clicks, the memory encoding) then works on the subset.

    Our addition, for speed on a CPU (``TrainConfig.decode_points``): the decoder's per-point heads
    and losses are most of a step's time, while the voxel encoder and every voxel-level tensor stay
    whole. The mask loss on uniformly sampled points estimates the loss on all of them without bias,
    as Mask2Former's loss on sampled points (Cheng et al., 2022). An object present in the LiDAR with
    none of its points drawn counts as absent on that frame."""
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
             decode_points: float = 1.0) -> tuple[torch.Tensor, dict]:
    """Track one clip with simulated prompts; returns the mean loss over decodes and log values.
    ``decode_points``: the share of each scan's points decoded and supervised (``decode_subset``)."""
    cfg = model.config
    O, T = len(clip.obj_ids), len(clip.frames)
    banks = [MemoryBank(max_unprompted=cfg.max_unprompted, max_prompted=cfg.max_prompted) for _ in range(O)]
    second = int(rng.integers(1, T)) if (T > 1 and rng.random() < sim.second_prompt_prob) else -1
    total, logs, n = 0.0, {}, 0
    track_logs, tracked = {}, 0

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

    for t, cf in enumerate(clip.frames):
        feats = model.encode_frame(cf.input)
        if w.depth and "img" in model.modalities:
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
            if T == 1:  # nothing reads a single frame's memory
                continue
            # A mask prompt is the frame's memory as given, as SAM2 keeps it.
            override = {}
            for m in model.modalities:
                rows = [pr.by_modality.get(m) for pr in prompts]
                given = [r is not None and r.mask is not None and r.points is None for r in rows]
                if any(given):
                    override[m] = torch.stack([mask_to_logits(m, r.mask, feats) if g else out.masks[m][o]
                                               for o, (r, g) in enumerate(zip(rows, given))])
            entries = model.encode_memory(feats, out, is_prompted=True, masks=override or None)
        else:
            out = model.track_step(feats, [None] * O, memories)  # memory alone, as at inference
            loss, parts = step_loss(model, out, cf, feats, w)
            add(loss, parts)
            tracked += 1
            for k in ("img_iou", "pts_iou"):  # the tracking figure of a training curve
                if k in parts:
                    track_logs["track_" + k] = track_logs.get("track_" + k, 0.0) + parts[k]
            if t == second:
                out, prompts = correct(out, [None] * O, cf, feats, memories)
            if t == T - 1:  # the clip's last memory would never be read
                break
            if sim.teacher_forcing > 0 and t != second and rng.random() < sim.teacher_forcing:
                mem_out, mem_masks = true_memory(model, out, cf, feats)
                entries = model.encode_memory(feats, mem_out, is_prompted=False, masks=mem_masks)
            else:
                entries = model.encode_memory(feats, out, is_prompted=t == second)
        for b, e in zip(banks, entries):
            b.add(e)
    logs = {k: v / (n if not k.startswith("depth") else T) for k, v in logs.items()}
    logs.update({k: v / tracked for k, v in track_logs.items()})
    return total / n, logs


class WeightAverage:
    """An average of a model's weights over the last steps of a run (``TrainConfig.ema``).

    After the n-th optimizer step every floating-point tensor of the state dict moves toward the
    model's: ``avg <- d * avg + (1 - d) * w`` with ``d = min(decay, (n - 1) / n)``; integer buffers
    are the model's. So the average is the plain mean of the weights after steps 1..n while n is
    under ``1 / (1 - decay)``, then an exponential moving average over about that many steps: the
    weights the run started from (an ``--init`` stage's) have no share in it, and a short run
    averages what it has. Not in the paper (SAM2's training keeps no average); our option against
    the variance between runs (docs/OPTIONS.md). With a cosine schedule the last steps barely move
    the weights, so the window (about 100 steps at 0.99) reaches back to larger learning rates.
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


def tiny_config(**overrides) -> SAM4DConfig:
    """A very small model for tests and smoke runs."""
    kw = dict(d_model=32, mem_dim=16, image_size=64, image_channels=(8, 16, 24, 32), image_global_blocks=1,
              voxel_size=0.5, lidar_channels=(8, 8, 16, 16, 32), mcma_layers=1, num_heads=2, decoder_depth=1,
              max_unprompted=2, max_prompted=1)
    kw.update(overrides)
    return SAM4DConfig(**kw)


# The model configs a new model is built from (``TrainConfig.model``), each called with the image side.
MODEL_CONFIGS = {"lite": SAM4DConfig.lite, "base": SAM4DConfig.base, "tiny": tiny_config}
VARIANTS = ("sam4d", "camera-only", "lidar-only", "no-ego")  # build_sam4d's ablation variants


@dataclass
class TrainConfig:
    """One training stage (Table A1, scaled to a 2-core CPU); ``RECIPES`` names the stages of the
    kit's runs. docs/OPTIONS.md has what the options measured."""

    model: str = "lite"  # a new model's config (MODEL_CONFIGS); --init and resume keep their own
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
    split: str = "train"  # generated when no data is given; "train-nuscenes" for Table 3's fine-tuning
    image_size: int = 256
    voxel_size: float = 0.0  # 0: the model config's (the resolution ablation, Table 5, sets both)
    min_pixels: int = 100  # a target on the clip's first frame, promptable there (as evaluate selects)
    min_points: int = 20
    visible_pixels: int = 16  # present on a frame: one stride-4 cell of the 256 model image
    visible_points: int = 5
    # Activation checkpointing of the decoder's per-pixel / per-point mask logits (MaskDecoder.recompute_heads).
    recompute_heads: bool = True
    # The share of each scan's points decoded and supervised in a step (decode_subset): faster steps.
    decode_points: float = 1.0
    # Decay of an average of the weights kept beside them (WeightAverage), 0: none. With it the run
    # also writes OUT/ema.pt, a checkpoint of the averaged weights, which is what --export ships.
    ema: float = 0.0
    sim: SimConfig = field(default_factory=SimConfig)
    weights: LossWeights = field(default_factory=LossWeights)

    def __post_init__(self) -> None:
        from data_synth.splits import SPLITS

        checks = {
            "model": (self.model in MODEL_CONFIGS, f"one of {sorted(MODEL_CONFIGS)}"),
            "variant": (self.variant in VARIANTS, f"one of {list(VARIANTS)}"),
            "split": (self.split in SPLITS, f"one of {sorted(SPLITS)}"),
            "steps": (self.steps >= 1, ">= 1"), "lr": (self.lr > 0, "> 0"),
            "weight_decay": (self.weight_decay >= 0, ">= 0"), "grad_clip": (self.grad_clip > 0, "> 0"),
            "pct_start": (0 < self.pct_start < 1, "in (0, 1)"), "clip_len": (self.clip_len >= 1, ">= 1"),
            "curriculum": (0 <= self.curriculum <= 1, "in [0, 1]"), "max_objects": (self.max_objects >= 1, ">= 1"),
            "ckpt_every": (self.ckpt_every >= 1, ">= 1"), "log_every": (self.log_every >= 1, ">= 1"),
            "num_sequences": (self.num_sequences >= 1, ">= 1"),
            "frames_per_sequence": (self.frames_per_sequence >= 1, ">= 1"),
            "image_size": (self.image_size >= 16 and self.image_size % 16 == 0, "a multiple of 16"),
            "voxel_size": (self.voxel_size >= 0, ">= 0 (0: the model config's)"),
            "decode_points": (0 < self.decode_points <= 1, "in (0, 1]"),
            "ema": (0 <= self.ema < 1, "in [0, 1) (0: no average)"),
            "sim.correct_clicks": (self.sim.correct_clicks >= 1, ">= 1"),
            "sim.teacher_forcing": (0 <= self.sim.teacher_forcing <= 1, "in [0, 1]"),
        }
        for name, (ok, want) in checks.items():
            if not ok:
                value = getattr(self.sim, name[4:]) if name.startswith("sim.") else getattr(self, name)
                raise ValueError(f"TrainConfig.{name} must be {want}, got {value!r}")


# Named training recipes: each a list of stages, each stage the TrainConfig values it sets
# ("sim.<field>" and "weights.<field>" for the nested ones, the defaults for the rest). A stage after
# the first starts from the last.pt of the one before. A recipe that changes takes a new name, so that
# the name a checkpoint records keeps its meaning.
_TINY = {"model": "tiny", "image_size": 64, "max_objects": 2, "lr": 3e-3, "pct_start": 0.1, "num_sequences": 1,
         "frames_per_sequence": 4, "min_pixels": 10, "min_points": 5, "ckpt_every": 1}
RECIPES: dict[str, list[dict]] = {
    # The shipped checkpoint's. Stage 1: single frames with prompts (segmentation). Stage 2: clips
    # tracked from memory alone, the memory written from the true masks at first (teacher forcing).
    "lite-v3": [
        {"model": "lite", "steps": 1500, "clip_len": 1, "curriculum": 0.0, "max_objects": 16, "lr": 3e-3,
         "pct_start": 0.1, "decode_points": 0.5, "recompute_heads": False, "num_sequences": 48},
        # The memory readout first: 3-frame clips prompted by the true mask on their first frame, so
        # that every tracked frame reads a true mask from memory (and, teacher-forced, writes one).
        {"steps": 300, "clip_len": 3, "curriculum": 0.0, "max_objects": 8, "lr": 1e-3, "pct_start": 0.1, "seed": 1,
         "decode_points": 0.5, "recompute_heads": False, "sim.teacher_forcing": 1.0,
         "sim.first_prompt_probs": (1.0, 0.0, 0.0), "num_sequences": 48},
        # Then tracking as at inference: 4-frame clips, every kind of first prompt, memory written
        # from the model's own masks in the last third of the stage.
        {"steps": 400, "clip_len": 4, "curriculum": 0.0, "max_objects": 8, "lr": 5e-4, "pct_start": 0.1, "seed": 2,
         "decode_points": 0.5, "recompute_heads": False, "ema": 0.99, "sim.teacher_forcing": 1.0,
         "num_sequences": 48},
    ],
    # What notebooks/07_training.py trains: the tiny model on one short sequence, learning visibly in minutes.
    "classroom": [
        {"model": "tiny", "image_size": 64, "steps": 60, "lr": 3e-3, "clip_len": 3, "max_objects": 2,
         "num_sequences": 1, "frames_per_sequence": 12, "ckpt_every": 20},
    ],
    # A smoke run of the two-stage machinery, in seconds (the tests).
    "tiny": [
        {**_TINY, "steps": 2, "clip_len": 1, "curriculum": 0.0},
        {**_TINY, "steps": 2, "clip_len": 3, "seed": 1, "ema": 0.5, "sim.teacher_forcing": 1.0},
    ],
}


class RecipeError(ValueError):
    """A recipe name, a ``--set`` override or a run folder that does not fit (one line)."""


def config_keys() -> dict[str, type]:
    """Every key a recipe stage or ``--set`` takes, with its type: the TrainConfig fields, and
    ``sim.<field>`` / ``weights.<field>`` for SimConfig's and LossWeights'."""
    keys = {}
    for prefix, cls in (("", TrainConfig), ("sim.", SimConfig), ("weights.", LossWeights)):
        for name, kind in typing.get_type_hints(cls).items():
            if kind not in (SimConfig, LossWeights):
                keys[prefix + name] = kind
    return keys


def _parse_value(item: str, key: str, text: str, kind) -> object:
    try:
        if kind is bool:
            if text.lower() not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                raise ValueError
            return text.lower() in ("true", "1", "yes", "on")
        if typing.get_origin(kind) is tuple:
            parts, types = text.split(","), typing.get_args(kind)
            if len(parts) != len(types):
                raise ValueError
            return tuple(t(p) for t, p in zip(types, parts))
        return kind(text)
    except ValueError:
        want = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(kind)
        if want is None:
            want = f"{len(typing.get_args(kind))} comma-separated numbers"
        raise RecipeError(f"--set {item}: {key} takes {want}, got {text!r}") from None


def parse_override(item: str, stages: int) -> tuple[int | None, str, object]:
    """One ``--set`` item, ``KEY=VALUE`` or ``stageN.KEY=VALUE`` -> (stage N or None for every
    stage, key, value parsed to the key's type). Raises RecipeError naming what is wrong."""
    key, eq, text = item.partition("=")
    key = key.strip()
    if not eq or not key:
        raise RecipeError(f"--set {item}: expected KEY=VALUE")
    stage, m = None, re.fullmatch(r"stage(\d+)\.(.+)", key)
    if m:
        stage, key = int(m[1]), m[2]
        if not 1 <= stage <= stages:
            raise RecipeError(f"--set {item}: the recipe has {stages} stage{'s' if stages > 1 else ''}, "
                              f"so stage{stage} is none of them")
    keys = config_keys()
    if key not in keys:
        close = difflib.get_close_matches(key, list(keys), n=1)
        raise RecipeError(f"--set {item}: unknown key {key!r}; expected a TrainConfig field, sim.<field>, "
                          f"weights.<field> or stageN.<key>" + (f" (did you mean {close[0]!r}?)" if close else ""))
    return stage, key, _parse_value(item, key, text.strip(), keys[key])


def make_config(values: dict) -> TrainConfig:
    """A TrainConfig from flat keys (``config_keys``): ``{"lr": 1e-3, "sim.teacher_forcing": 1.0}``."""
    keys = config_keys()
    unknown = sorted(set(values) - set(keys))
    if unknown:
        raise RecipeError(f"unknown config keys {unknown}; expected a TrainConfig field, sim.<field> or "
                          "weights.<field>")
    top = {k: v for k, v in values.items() if "." not in k}
    nested = {p: {k[len(p) + 1:]: v for k, v in values.items() if k.startswith(p + ".")} for p in ("sim", "weights")}
    try:
        return TrainConfig(**top, sim=SimConfig(**nested["sim"]), weights=LossWeights(**nested["weights"]))
    except ValueError as e:
        raise RecipeError(str(e)) from None


def recipe_configs(recipe: str, sets: Sequence[str] = ()) -> list[TrainConfig]:
    """The TrainConfig of each stage of ``RECIPES[recipe]``, with ``--set`` overrides applied
    (``parse_override``: to every stage, or ``stageN.`` to one). Raises RecipeError."""
    if recipe not in RECIPES:
        raise RecipeError(f"unknown recipe {recipe!r}; choose from {sorted(RECIPES)}")
    stages = RECIPES[recipe]
    every, one = {}, [{} for _ in stages]
    for item in sets:
        k, key, value = parse_override(item, len(stages))
        (every if k is None else one[k - 1])[key] = value
    configs = []
    for k, stage in enumerate(stages):
        try:
            configs.append(make_config({**stage, **every, **one[k]}))
        except RecipeError as e:
            raise RecipeError(f"recipe {recipe!r}, stage {k + 1}: {e}") from None
    return configs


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
    run, ``steps=10, pct_start=0.1``) warms up over 1.5 steps instead; longer runs are unchanged."""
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


LOG_COLUMNS = ["step", "lr", "loss", "img_mask", "img_iou", "pts_mask", "pts_iou", "track_img_iou", "track_pts_iou",
               "depth", "sec_per_step"]


def train(tc: TrainConfig, out_dir: str | Path, *, data: str | None = None, labels: str = "truth",
          pseudo_dir: str | None = None, resume: bool = False, device: str = "cpu",
          model_config: SAM4DConfig | None = None, rerun: bool = True, progress: bool = True,
          stop_after: int | None = None, init: str | Path | None = None,
          meta: dict | None = None) -> tuple[Path, SAM4DLite]:
    """Train one stage; returns the checkpoint path (``out_dir/last.pt``) and the trained model.

    ``model_config``: a new model's config (default ``MODEL_CONFIGS[tc.model]``). ``resume``: go on
    from ``out_dir/last.pt`` where there is one. ``stop_after``: end after that many steps, as an
    interruption would (the resume tests). ``init``: start from a checkpoint's weights and config
    with a fresh optimizer and schedule (a second stage, a fine-tuning). ``meta``: more keys for
    every checkpoint the run writes (the recipe's name, stage and ``--set`` overrides)."""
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
    if rank == 0:
        remove_partial_writes(out_dir)  # a write killed by SIGKILL left its temporary
    torch.manual_seed(tc.seed)
    state = load_checkpoint(ckpt_path) if resume and ckpt_path.is_file() else None
    model = _build_model(tc, state, init, model_config, rank).to(device)
    if world > 1:  # every rank starts from rank 0's weights
        for p in model.parameters():
            dist.broadcast(p.data, src=0)
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    sched = one_cycle(opt, tc)
    average = WeightAverage(model, tc.ema) if tc.ema else None
    start, train_seconds = 0, 0.0
    if state is not None:
        start, train_seconds = _restore(state, model, opt, sched, average, tc, ckpt_path)
    seqs = prepare_sequences(pseudo_dir if labels == "pseudo" else data, out_dir.parent / "data_cache", tc, labels)
    ds = ClipDataset(seqs, clip_len=tc.clip_len, max_objects=tc.max_objects, image_size=model.config.image_size,
                     labels=labels, seed=tc.seed, min_pixels=tc.min_pixels, min_points=tc.min_points,
                     visible_pixels=tc.visible_pixels, visible_points=tc.visible_points)
    csv_path = out_dir / "train_log.csv"
    if rank == 0:
        _open_log(csv_path, start, out_dir / "train.rrd" if rerun else None)
    model.train()
    bar = tqdm(range(start, tc.steps), initial=start, total=tc.steps, desc="train", disable=not progress or rank != 0)
    t_last = time.perf_counter()
    for step in bar:
        if stop_after is not None and step >= start + stop_after:
            break
        rng = np.random.default_rng((tc.seed, step, rank))
        clip = ds.sample(rng)
        clip.frames = clip.frames[: curriculum_length(step, tc)]
        sim = replace(tc.sim, teacher_forcing=teacher_forcing_at(step, tc)) if tc.sim.teacher_forcing else tc.sim
        loss, logs = run_clip(model, clip, rng, sim, tc.weights, tc.decode_points)
        lr_used = _optimizer_step(loss, model, opt, sched, average, tc.grad_clip, world)
        now = time.perf_counter()
        dt, t_last = now - t_last, now
        train_seconds += dt
        if rank != 0:
            continue
        row = {"step": step + 1, "lr": lr_used, "loss": float(loss.detach()), "sec_per_step": dt, **logs}
        _log_step(row, csv_path, bar, rerun)
        if (step + 1) % tc.ckpt_every == 0 or step + 1 == tc.steps:
            atomic_torch_save({
                "config": model.config.to_dict(), "model": model.state_dict(), "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(), "step": step + 1, "torch_rng": torch.get_rng_state(),
                "train_config": asdict(tc), "train_seconds": train_seconds, "peak_rss_mb": peak_rss_mb(),
                "machine": machine_info(), **({"ema": average.state_dict()} if average else {}), **(meta or {}),
            }, ckpt_path)  # the seconds are this CPU's: 2-core hosts differ up to ~2x
    finished = stop_after is None or start + stop_after >= tc.steps  # at tc.steps (a resumed finished run too)
    if rank == 0 and average is not None and finished:
        _write_average(model, average, ckpt_path, out_dir / "ema.pt", meta)
    if world > 1:
        dist.barrier()
    return ckpt_path, model


def _optimizer_step(loss, model, opt, sched, average, grad_clip: float, world: int) -> float:
    """Backward, (data parallel) every rank's gradients replaced by their mean, clipping, the
    optimizer and schedule steps and the weight average; returns the learning rate used."""
    import torch.distributed as dist

    opt.zero_grad(set_to_none=True)  # an unused parameter is skipped, the same way after a resume
    loss.backward()
    if world > 1:
        for p in model.parameters():
            if p.grad is None:  # a missing gradient counts as zero
                p.grad = torch.zeros_like(p)
            dist.all_reduce(p.grad)
            p.grad /= world
    torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    lr_used = sched.get_last_lr()[0]
    opt.step()
    sched.step()
    if average is not None:
        average.update(model)
    return lr_used


def _build_model(tc: TrainConfig, state: dict | None, init, model_config: SAM4DConfig | None, rank: int) -> SAM4DLite:
    """The stage's model: a resumed run's config, else ``--init``'s weights and config, else a new one."""
    cfg = model_config or MODEL_CONFIGS[tc.model](image_size=tc.image_size)
    init_state = None
    if state is not None:
        cfg = config_from_dict(state["config"])
    elif init is not None:
        init_state = load_checkpoint(init)
        cfg = replace(config_from_dict(init_state["config"]), image_size=tc.image_size)
    if state is None and tc.voxel_size:
        cfg = replace(cfg, voxel_size=tc.voxel_size)
    model = build_sam4d(cfg, variant=tc.variant)
    model.mask_decoder.recompute_heads = tc.recompute_heads
    if init_state is not None:
        fresh = load_matching(model, init_state["model"])
        if fresh and rank == 0:
            print(f"--init {init}: {len(fresh)} tensors not in the checkpoint start fresh, or are adapted: "
                  f"{', '.join(fresh[:6])}{' ...' if len(fresh) > 6 else ''}")
    return model


def _restore(state: dict, model, opt, sched, average, tc: TrainConfig, ckpt_path: Path) -> tuple[int, float]:
    """Resume: weights, optimizer, schedule, weight average and RNG; returns (step, train seconds)."""
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    if average is not None:
        if "ema" not in state:
            raise ValueError(f"resuming with ema {tc.ema}: {ckpt_path} was written without a weight average")
        average.load_state_dict(state["ema"])
    torch.set_rng_state(state["torch_rng"])
    return int(state["step"]), float(state.get("train_seconds", 0.0))


def _open_log(csv_path: Path, start: int, recording: Path | None) -> None:
    """A new log, or a resumed one cut to the checkpoint's step (a run killed after its last
    checkpoint logged steps that will be redone); and the Rerun recording, if any."""
    if recording is not None:
        import rerun as rr

        rr.init("sam4d_lite_train", spawn=False)
        rr.save(str(recording))
    if start == 0 or not csv_path.is_file():
        with open(csv_path, "w", newline="") as f:
            csv.writer(f).writerow(LOG_COLUMNS)
        return
    rows = list(csv.reader(open(csv_path)))
    kept = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) <= start]
    tmp = csv_path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        csv.writer(f).writerows(kept)
    os.replace(tmp, csv_path)


def _log_step(row: dict, csv_path: Path, bar, rerun: bool) -> None:
    """One step's values to the progress bar, the CSV log and (``rerun``) the Rerun recording."""
    bar.set_postfix(loss=f"{row['loss']:.3f}", img=f"{row.get('img_iou', 0):.2f}", pts=f"{row.get('pts_iou', 0):.2f}",
                    trk=f"{row.get('track_img_iou', 0):.2f}/{row.get('track_pts_iou', 0):.2f}",
                    s_it=f"{row['sec_per_step']:.2f}")
    with open(csv_path, "a", newline="") as f:
        csv.writer(f).writerow([row.get(c, "") for c in LOG_COLUMNS])
    if rerun:
        import rerun as rr

        rr.set_time("step", sequence=row["step"])
        for k, v in row.items():
            if k != "step":
                rr.log(f"train/{k}", rr.Scalars(float(v)))


def _write_average(model, average: WeightAverage, ckpt_path: Path, path: Path, meta: dict | None) -> None:
    """``ema.pt``: a checkpoint of the averaged weights beside ``last.pt`` (what ``--export`` ships)."""
    averaged = copy.deepcopy(model)
    averaged.load_state_dict(average.weights(model))
    last = load_checkpoint(ckpt_path)
    atomic_torch_save({"config": last["config"], "model": averaged.state_dict(), "step": last["step"],
                       "train_config": last["train_config"], "train_seconds": last["train_seconds"],
                       "peak_rss_mb": last["peak_rss_mb"], "ema_decay": average.decay, **(meta or {})}, path)


def stage_dirs(out: str | Path, stages: int) -> list[Path]:
    """Where a recipe's stages write: ``out`` itself for one stage, else ``out/stage1``, ``out/stage2``, ..."""
    out = Path(out)
    return [out] if stages == 1 else [out / f"stage{k}" for k in range(1, stages + 1)]


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = list(v) if isinstance(v, tuple) else v
    return out


def stage_state(run_dir: Path, tc: TrainConfig) -> str:
    """``"new"``, ``"partial"`` or ``"done"``: what ``run_dir`` holds of a stage trained with ``tc``.
    A checkpoint written with another config raises RecipeError: resuming or skipping it would mix
    two runs."""
    ckpt = run_dir / "last.pt"
    if not ckpt.is_file():
        return "new"
    state = load_checkpoint(ckpt)
    if "train_config" in state:
        had, want = _flat(state["train_config"]), _flat(asdict(tc))
        diff = [f"{k} {had.get(k)!r} there, {want.get(k)!r} now" for k in sorted(set(had) | set(want))
                if had.get(k) != want.get(k)]
        if diff:
            raise RecipeError(f"{run_dir} holds a run with another config ({'; '.join(diff[:3])}"
                              f"{'; ...' if len(diff) > 3 else ''}): give another --out, or the same --set as before")
    if int(state["step"]) < tc.steps or (tc.ema and not (run_dir / "ema.pt").is_file()):
        return "partial"
    return "done"


def train_recipe(recipe: str, out: str | Path, *, sets: Sequence[str] = (), init: str | Path | None = None,
                 resume: bool = False, data: str | None = None, labels: str = "truth", pseudo_dir: str | None = None,
                 device: str = "cpu", rerun: bool = True, progress: bool = True) -> list[Path]:
    """Train the stages of ``RECIPES[recipe]`` (with ``--set`` overrides, ``recipe_configs``) into
    ``out`` (``stage_dirs``); returns the stages' folders. Stage 1 starts from ``init``'s weights
    when given, from scratch otherwise; each later stage from the last.pt of the one before. A
    finished stage is skipped and an interrupted one resumed, so the same call continues a killed
    run; ``resume=True`` also demands that ``out`` holds one. Each checkpoint records the recipe, the
    stage and the overrides; ``out/training.json`` sums the stages up (``recipe_summary``)."""
    configs = recipe_configs(recipe, sets)
    dirs = stage_dirs(out, len(configs))
    states = [stage_state(d, tc) for d, tc in zip(dirs, configs)]
    if resume and states[0] == "new":
        raise RecipeError(f"--resume: {dirs[0]} holds no run to continue")
    rank = _dist_info()[0]
    for k, (tc, d, st) in enumerate(zip(configs, dirs, states), 1):
        what = f"{recipe} stage {k}/{len(configs)}" if len(configs) > 1 else recipe
        if st == "done":
            if rank == 0:
                print(f"{what}: {d} is finished ({tc.steps} steps), skipped")
            continue
        start_from = init if k == 1 else dirs[k - 2] / "last.pt"
        if rank == 0:
            print(f"{what}: {'resuming' if st == 'partial' else 'training'} {d}"
                  + (f" from {start_from}" if start_from and st == "new" else ""))
        meta = {"recipe": recipe, "stage": k, "stages": len(configs), "overrides": list(sets),
                "init": str(start_from) if start_from else None}
        train(tc, d, data=data, labels=labels, pseudo_dir=pseudo_dir, resume=True, device=device, rerun=rerun,
              progress=progress, init=start_from, meta=meta)
        if rank == 0:
            plot_curves(d / "train_log.csv", d / "train_curves.png")
            recipe_summary(recipe, sets, dirs[:k], out)
    if rank == 0:
        recipe_summary(recipe, sets, dirs, out)
    return dirs


def recipe_summary(recipe: str, sets: Sequence[str], dirs: Sequence[Path], out: str | Path) -> dict:
    """``out/training.json``: the recipe, its overrides, and per stage its folder, steps, training
    seconds, peak memory and config, read from the stages' checkpoints (those written so far)."""
    stages = []
    for k, d in enumerate(dirs, 1):
        if not (d / "last.pt").is_file():
            break
        stages.append({"stage": k, **_stage_entry(d, load_checkpoint(d / "last.pt"))})
    summary = {"recipe": recipe, "overrides": list(sets), "stages": stages,
               "train_seconds": round(sum(float(s["train_seconds"] or 0) for s in stages), 1),
               "peak_rss_mb": max((float(s["peak_rss_mb"] or 0) for s in stages), default=0.0)}
    _write_json(summary, Path(out) / "training.json")
    return summary


def _stage_entry(run: Path, state: dict) -> dict:
    """One stage of a training summary, from its checkpoint."""
    return {"run": str(run), "steps": int(state["step"]), "train_seconds": state.get("train_seconds"),
            "peak_rss_mb": state.get("peak_rss_mb"), "train_config": state.get("train_config"),
            "machine": state.get("machine")}


def _write_json(obj, path: Path) -> None:
    """``path`` written whole or not at all (a temporary file, then a rename)."""
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str))
    os.replace(tmp, path)


# glibc's malloc keeps a freed large block in its heap once a block of that size has been freed (its
# mmap threshold rises up to 32 MiB), so a training process grows from step to step. A fixed threshold
# sends every block over it to mmap, given back when freed: a lower peak at the same speed.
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
    ``ema``). ``earlier``: the run folders of the stages before it, oldest first (stage 1 of a
    two-stage recipe, whose ``last.pt`` the run was initialised from): the shipped log holds every
    stage's rows, numbered on (a ``stage`` column tells them apart and the curves mark where each
    starts), and the summary (``training.json``) has their summed time and largest peak memory, each
    stage's own under ``stages``, and the recipe's name and ``--set`` overrides where the checkpoint
    records them (``train_recipe``). ``info``: more keys for the summary (the command, a note)."""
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
               **{k: state[k] for k in ("recipe", "overrides", "ema_decay") if k in state}, **info}
    if len(runs) > 1:
        summary["stages"] = [_stage_entry(r, st) for r, st in zip(runs, stages)]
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
    _write_json(summary, dest_dir / "training.json")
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
    for k in ("img_iou", "pts_iou", "track_img_iou", "track_pts_iou"):  # track_: frames decoded from memory
        if k in rows[0] and np.isfinite(col(k)).any():
            ax[1].plot(step[: len(smooth(col(k)))], smooth(col(k)), label=k, ls="--" if k.startswith("track") else "-")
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
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(
        prog="python -m sam4d_lite.train", formatter_class=argparse.RawDescriptionHelpFormatter,
        description=__doc__.split("\n")[0],
        epilog="recipes:\n" + "\n".join(f"  {name}: {len(st)} stage{'s' if len(st) > 1 else ''}"
                                        for name, st in RECIPES.items())
        + "\n\n--set keys: the fields of TrainConfig, sim.<field> (SimConfig), weights.<field> (LossWeights);"
          "\nstageN.<key> sets it in stage N only (sam4d_lite/train.py has them all)")
    p.add_argument("--out", required=True,
                   help="run folder: last.pt, train_log.csv, training.json (OUT/stageN/ for a recipe of several stages)")
    p.add_argument("--recipe", default="lite-v3", choices=sorted(RECIPES),
                   help="the stages to train (train.RECIPES; default: lite-v3, the shipped checkpoint's)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a recipe value in every stage (steps=300, sim.teacher_forcing=0.5) or in one "
                        "(stage2.lr=1e-3); repeatable")
    p.add_argument("--data", help="a sequence folder or a folder of them (default: generate the split)")
    p.add_argument("--labels", nargs="+", default=["truth"], metavar=("truth|pseudo", "DIR"),
                   help="'truth' (the generator's labels) or 'pseudo DIR' (the data engine's output)")
    p.add_argument("--resume", action="store_true",
                   help="continue OUT, which must hold a run (running a command again continues it too)")
    p.add_argument("--init", help="start the first stage from this checkpoint's weights (a fine-tuning)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--variant", choices=VARIANTS, help="an ablation's model, in every stage (= --set variant=...)")
    p.add_argument("--export", action="store_true",
                   help="afterwards, ship the last stage (its ema.pt where it keeps an average) into the package "
                        "(sam4d_lite/checkpoints/) with the log, curves and training.json")
    p.add_argument("--no-rerun", action="store_true", help="no train.rrd recording")
    a = p.parse_args(argv)

    from data_synth import load_sequence

    from .utils import one_line_errors

    def fail(msg: str):  # one line, argparse's exit code
        p.exit(2, f"{p.prog}: error: {msg}\n")

    labels = a.labels[0]
    if labels not in ("truth", "pseudo") or (labels == "pseudo") != (len(a.labels) == 2) or len(a.labels) > 2:
        fail("--labels takes 'truth' or 'pseudo DIR'")
    sets = a.sets + ([f"variant={a.variant}"] if a.variant else [])
    pseudo_dir = a.labels[1] if labels == "pseudo" else None
    # Bad input (a RecipeError, a folder, a sequence, a checkpoint) ends in one line, and every input
    # is read before OUT is made: training reads frames lazily, a corrupt one would fail mid-run.
    with one_line_errors(p.prog):
        configs = recipe_configs(a.recipe, sets)
        if a.init:
            load_checkpoint(a.init)
        source, arg = (pseudo_dir, "--labels pseudo") if pseudo_dir else (a.data, "--data")
        if source and not Path(source).is_dir():
            fail(f"{arg}: {source}: no such folder (expected a sequence folder or a folder of them)")
        clip_len = max(tc.clip_len for tc in configs)
        for d in prepare_sequences(source, Path(a.out) / "data_cache", configs[0], labels) if source else []:
            n = load_sequence(d).num_frames
            if n < clip_len:
                fail(f"{arg}: {d} has {n} frames, fewer than the recipe's clip_len={clip_len}")
            if pseudo_dir and not (Path(d) / "masklets.json").is_file():
                fail(f"--labels pseudo: {d} has no masklets.json (expected the data engine's output)")
        dirs = train_recipe(a.recipe, a.out, sets=sets, init=a.init, resume=a.resume, data=a.data, labels=labels,
                            pseudo_dir=pseudo_dir, device=a.device, rerun=not a.no_rerun)
        if _dist_info()[0] == 0:
            print(f"checkpoint: {dirs[-1] / 'last.pt'}")
            if configs[-1].ema:
                print(f"averaged weights: {dirs[-1] / 'ema.pt'}")
            if a.export:
                shipped = export_checkpoint(dirs[-1], weights="ema.pt" if configs[-1].ema else "last.pt",
                                            earlier=dirs[:-1], command="python -m sam4d_lite.train " + " ".join(argv))
                print(f"shipped: {shipped}")


if __name__ == "__main__":
    main(sys.argv[1:])
