"""Training speed, printed as JSON (DESIGN.md target: the shipped recipe within 30 minutes of a 2-core
CPU, peak memory <= 4 GB).

    python bench/train_step.py [--steps 6] [--decode-points 1.0] [--no-recompute-heads] [--freeze-encoders]
                               [--stage-steps 500 220] [--sequences 24]

Times the training recipe's two kinds of step (README, "Training"): stage 1 (single frames, 24
objects) and stage 2 (4-frame clips, 12 objects, the mask carry), each over the same clips, from
the shipped weights, on freshly generated train-split sequences (the recipe's 24, of 40 frames).
The defaults are session 5's recipe; the one that trained the shipped weights since session 24 is
``--decode-points 0.5 --no-recompute-heads --stage-steps 500 300`` (its ``--ema`` adds one
average update a step: median stage-2 step 3.88 s with it, 3.97 s without, two runs, session 24). ``--freeze-encoders`` holds the encoders in stage
2 as ``train --freeze-encoders`` does;
``--stage-steps`` forecasts a recipe of other lengths. ``recipe_minutes`` is the two stages' step
counts times these means: a forecast of
``train_seconds``, not a measurement of a run (the clips of a run vary; stage 2's first fifth has
shorter clips). Steps are timed whole: the clip's reading, forward, backward and the optimizer step. Compare runs on the same machine
only: these shared 2-core machines differ by up to 2x.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from sam4d_lite.checkpoint import config_from_dict, load_checkpoint, load_matching
from sam4d_lite.data import ClipDataset
from sam4d_lite.model import build_sam4d
from sam4d_lite.predictor import DEFAULT_CHECKPOINT
from sam4d_lite.train import TrainConfig, cap_heap_growth, frozen_encoders, peak_rss_mb, prepare_sequences, run_clip
from sam4d_lite.utils import machine_info

# The shipped recipe's two stages (README, "Training"; sam4d_lite/checkpoints/training.json).
STAGES = {
    "stage1": {"steps": 500, "clip_len": 1, "curriculum": 0.0, "max_objects": 24, "lr": 3e-3, "pct_start": 0.1,
               "seed": 0},
    "stage2": {"steps": 220, "clip_len": 4, "curriculum": 0.2, "max_objects": 12, "lr": 2e-3, "pct_start": 0.1,
               "seed": 1},
}


def time_stage(name: str, seqs: list, steps: int, decode_points: float, recompute_heads: bool,
               freeze_encoders: bool = False, recipe_steps: int | None = None) -> dict:
    stage = {**STAGES[name], **({"steps": recipe_steps} if recipe_steps else {})}
    tc = TrainConfig(**stage, decode_points=decode_points, recompute_heads=recompute_heads,
                     freeze_encoders=freeze_encoders)
    state = load_checkpoint(DEFAULT_CHECKPOINT)
    torch.manual_seed(tc.seed)
    model = build_sam4d(replace(config_from_dict(state["config"]), image_size=tc.image_size))
    load_matching(model, state["model"])
    model.mask_decoder.recompute_heads = tc.recompute_heads
    if tc.freeze_encoders:
        frozen_encoders(model)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-5)  # small: the weights stay near the shipped ones
    ds = ClipDataset(seqs, clip_len=tc.clip_len, max_objects=tc.max_objects, image_size=tc.image_size, seed=tc.seed,
                     min_pixels=tc.min_pixels, min_points=tc.min_points, visible_pixels=tc.visible_pixels,
                     visible_points=tc.visible_points)
    times = []
    for step in range(steps + 1):  # the first step warms the caches and is not counted
        t = time.perf_counter()
        rng = np.random.default_rng((tc.seed, step, 0))
        clip = ds.sample(rng)
        loss, _ = run_clip(model, clip, rng, tc.sim, tc.weights, tc.recompute_encoders, tc.decode_points)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        opt.step()
        times.append(time.perf_counter() - t)
    sec = float(np.mean(times[1:]))
    return {"sec_per_step": round(sec, 3), "recipe_steps": tc.steps, "stage_minutes": round(sec * tc.steps / 60, 1),
            "freeze_encoders": tc.freeze_encoders}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=6, help="timed steps per stage (after one warm-up step)")
    p.add_argument("--decode-points", type=float, default=1.0,
                   help="share of each scan's points decoded (train's flag)")
    p.add_argument("--no-recompute-heads", dest="recompute_heads", action="store_false",
                   help="keep the decoder heads' activations (train's flag; the recipe recomputes them)")
    p.add_argument("--freeze-encoders", action="store_true",
                   help="hold the encoders in stage 2 (train's flag)")
    p.add_argument("--stage-steps", type=int, nargs=2, metavar=("STAGE1", "STAGE2"),
                   default=[STAGES["stage1"]["steps"], STAGES["stage2"]["steps"]],
                   help="the two stages' step counts the forecast multiplies by")
    p.add_argument("--sequences", type=int, default=24,
                   help="train-split sequences generated, 40 frames each (the recipe's 24: fewer fit the "
                        "reader's cache and hide its cost)")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    if a.steps < 1 or a.sequences < 1:
        p.error("--steps and --sequences must be >= 1")
    if min(a.stage_steps) < 1:
        p.error(f"--stage-steps must be two counts >= 1, got {a.stage_steps}")
    if not 0 < a.decode_points <= 1:
        p.error(f"--decode-points must be in (0, 1], got {a.decode_points}")
    torch.set_num_threads(a.threads)
    cap_heap_growth()
    with tempfile.TemporaryDirectory() as tmp:
        tc = TrainConfig(num_sequences=a.sequences)
        seqs = prepare_sequences(None, Path(tmp), tc, "truth")
        stages = {name: time_stage(name, seqs, a.steps, a.decode_points, a.recompute_heads,
                                   freeze_encoders=a.freeze_encoders and name == "stage2", recipe_steps=n)
                  for name, n in zip(STAGES, a.stage_steps)}
    res = {
        "decode_points": a.decode_points, "recompute_heads": a.recompute_heads, "timed_steps": a.steps,
        "freeze_encoders": a.freeze_encoders,
        **stages, "recipe_minutes": round(sum(s["stage_minutes"] for s in stages.values()), 1),
        "peak_rss_mb": round(peak_rss_mb(), 1), "machine": machine_info(),
    }
    print(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
