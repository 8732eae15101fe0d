"""Where two machines part: hashes of each stage of one evaluated test sequence, printed as JSON.

    python bench/fingerprint.py [--checkpoint CKPT] [--frames 20] > my_fingerprint.json

Why: the same code and weights can give figures a point apart on two machines. Tracking 20
frames decides object scores near their thresholds, so a difference in the last bits of any
stage can move a figure, and the renderer casts rays with open3d (Embree), whose kernels follow
the CPU's instruction set. Run this script on both machines and compare the outputs to see which
stage differs first:

- ``data``: the generated sequence (test split, its first seed), per kind of array, over all frames:
  camera images, depths and instance maps; LiDAR points and labels; ego poses.
- ``encoders``: the model's image features, LiDAR features and tokens of frame 0.
- ``tracking``: every returned mask of a semi-supervised run of the paper's predictor (first-frame
  true image and LiDAR masks of the sequence's evaluated objects), thresholded, and its mean IoU.

Each entry holds the first 16 hex digits of a SHA-256 over the arrays' exact bytes and, to tell a
difference in the last bits from a difference in what was computed, the sum of their absolute
values (float64, 7 significant digits) and their element count; with the machine
(``sam4d_lite.utils.machine_info``) and the package versions beside them. Equal hashes mean equal
results at that stage; equal sums under unequal hashes mean rounding; the first stage whose sums
differ is where to look.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from importlib import metadata

import numpy as np
import torch

from data_synth import SceneConfig, generate_sequence
from data_synth.splits import get_split
from sam4d_lite import evaluate as E
from sam4d_lite.metrics import iou
from sam4d_lite.modeling.frame import FrameInput
from sam4d_lite.utils import machine_info

PACKAGES = ("torch", "numpy", "scipy", "open3d", "opencv-python-headless")


def digest(arrays) -> dict:
    """``sha``: first 16 hex digits of SHA-256 over the arrays' shapes and bytes; ``abs_sum``: the
    sum of their absolute values (7 significant digits); ``count``: their elements."""
    h, total, count = hashlib.sha256(), 0.0, 0
    for a in arrays:
        a = np.ascontiguousarray(a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a))
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(a.tobytes())
        total += float(np.abs(a.astype(np.float64)).sum())
        count += a.size
    return {"sha": h.hexdigest()[:16], "abs_sum": float(f"{total:.7g}"), "count": int(count)}


def fingerprint(checkpoint: str | None = None, frames: int = 20, camera: str = "FRONT") -> dict:
    split = get_split("test")
    seq = generate_sequence(SceneConfig.from_preset(split.preset, seed=split.seeds[0], num_frames=frames))
    fr = seq.frames
    data = {"images": digest([f.images[camera] for f in fr]), "depths": digest([f.depths[camera] for f in fr]),
            "instance_maps": digest([f.instance_maps[camera] for f in fr]), "points": digest([f.points for f in fr]),
            "point_labels": digest([a for f in fr for a in (f.point_instance, f.point_semantic)]),
            "poses": digest([f.lidar_to_world for f in fr])}
    pred = E.build_predictor(checkpoint, "sam4d", "cpu")
    with torch.inference_mode():
        f0 = pred.model.encode_frame(FrameInput.from_sequence(seq, 0), image_size=pred.image_size)
        enc = {"image": digest([f0.image.s4, *f0.tokens.values()]),
               "lidar": digest([t for t in f0.lidar.__dict__.values() if isinstance(t, torch.Tensor)])}
    seq_m = E.within_lidar_range(seq, pred.model.config.point_range)
    objs = E.select_objects(seq_m, camera, max_objects=6)
    state = pred.init_state(seq_m, camera=camera)
    for o in objs:  # as the semi protocol prompts them (``evaluate.semi_scores``)
        E.prompt_object(pred, state, seq_m, o, o.first_frame, "mask", o.first_modalities, camera)
    masks, ious = [], []
    for t, ids, out in pred.propagate_in_video(state):
        for r, oid in enumerate(ids):
            gt = E.truth(seq_m, t, camera, oid)
            for m in pred.modalities:
                mask = out[m][r].numpy() > 0
                masks.append(mask)
                if gt[m].any():
                    ious.append(iou(mask, gt[m]))
    track = {"masks": digest(masks), "objects": len(objs), "mean_iou": round(float(np.mean(ious)), 6)}
    return {"sequence": f"test seed {split.seeds[0]}, {frames} frames", "data": data,
            "encoders": enc, "tracking": track,
            "packages": {p: metadata.version(p) for p in PACKAGES}, "machine": machine_info()}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--frames", type=int, default=20)
    a = p.parse_args(argv)
    res = fingerprint(a.checkpoint, a.frames)
    print(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
