"""Training speed of a recipe's stages, printed as JSON (DESIGN.md target: the shipped checkpoint's
recipe within 90 minutes of a 2-core CPU, peak memory <= 6 GB).

    python bench/train_step.py [--recipe lite-v3] [--steps 6] [--decode-points P] [--no-recompute-heads]
                               [--stage-steps N1 N2 ...] [--sequences N]

Times each stage of a training recipe (``sam4d_lite.train.RECIPES``; by default lite-v3, the shipped
checkpoint's: single frames with up to 16 objects, then 6-frame clips with up to 8 objects tracked
from memory) over the same clips, from the shipped weights, on freshly generated train-split
sequences. ``--decode-points`` and ``--no-recompute-heads`` change the recipe as ``train --set`` would; ``--stage-steps`` forecasts other
lengths. ``recipe_minutes`` is the stages' step counts times these means: a forecast of
``train_seconds``, not a measurement of a run (the clips of a run vary, and a stage with a curriculum
starts on shorter clips). Steps are timed whole: the clip's reading, forward, backward and the
optimizer step. Compare runs on the same machine only: these shared 2-core machines differ by up to 2x.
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
from sam4d_lite.modeling.model import build_sam4d
from sam4d_lite.predictor import DEFAULT_CHECKPOINT
from sam4d_lite.train import (
    RECIPES,
    RecipeError,
    TrainConfig,
    cap_heap_growth,
    peak_rss_mb,
    prepare_sequences,
    recipe_configs,
    run_clip,
)
from sam4d_lite.utils import machine_info

RECIPE = "lite-v3"  # the shipped checkpoint's (sam4d_lite/checkpoints/training.json)
STAGES = {f"stage{k}": stage for k, stage in enumerate(RECIPES[RECIPE], 1)}


def time_stage(tc: TrainConfig, seqs: list, steps: int) -> dict:
    state = load_checkpoint(DEFAULT_CHECKPOINT)
    torch.manual_seed(tc.seed)
    model = build_sam4d(replace(config_from_dict(state["config"]), image_size=tc.image_size), variant=tc.variant)
    load_matching(model, state["model"])
    model.mask_decoder.recompute_heads = tc.recompute_heads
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
        loss, _ = run_clip(model, clip, rng, tc.sim, tc.weights, tc.decode_points)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        opt.step()
        times.append(time.perf_counter() - t)
    sec = float(np.mean(times[1:]))
    return {"sec_per_step": round(sec, 3), "recipe_steps": tc.steps, "stage_minutes": round(sec * tc.steps / 60, 1),
            "clip_len": tc.clip_len, "max_objects": tc.max_objects, "decode_points": tc.decode_points,
            "recompute_heads": tc.recompute_heads}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--recipe", default=RECIPE, choices=sorted(RECIPES))
    p.add_argument("--steps", type=int, default=6, help="timed steps per stage (after one warm-up step)")
    p.add_argument("--decode-points", type=float, help="share of each scan's points decoded (default: the recipe's)")
    p.add_argument("--no-recompute-heads", dest="recompute_heads", action="store_const", const=False,
                   help="keep the decoder heads' activations in every stage (default: the recipe's choice)")
    p.add_argument("--stage-steps", type=int, nargs="+", metavar="N",
                   help="the stages' step counts the forecast multiplies by (default: the recipe's)")
    p.add_argument("--sequences", type=int,
                   help="train-split sequences generated, of 40 frames (default: the recipe's largest count; fewer "
                        "fit the reader's cache and hide its cost)")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    n = len(RECIPES[a.recipe])
    if a.steps < 1 or (a.sequences is not None and a.sequences < 1):
        p.error("--steps and --sequences must be >= 1")
    if a.stage_steps is not None and len(a.stage_steps) != n:
        p.error(f"--stage-steps takes {n} counts for recipe {a.recipe}, got {len(a.stage_steps)}")
    sets = [f"decode_points={a.decode_points}"] if a.decode_points is not None else []
    sets += ["recompute_heads=false"] if a.recompute_heads is False else []
    sets += [f"stage{k}.steps={s}" for k, s in enumerate(a.stage_steps or [], 1)]
    try:
        configs = recipe_configs(a.recipe, sets)
    except RecipeError as e:
        p.error(str(e))
    torch.set_num_threads(a.threads)
    cap_heap_growth()
    with tempfile.TemporaryDirectory() as tmp:
        sequences = a.sequences or max(tc.num_sequences for tc in configs)
        seqs = prepare_sequences(None, Path(tmp), replace(configs[0], num_sequences=sequences), "truth")
        stages = {f"stage{k}": time_stage(tc, seqs, a.steps) for k, tc in enumerate(configs, 1)}
    res = {
        "recipe": a.recipe, "overrides": sets, "timed_steps": a.steps, "sequences": sequences,
        **stages, "recipe_minutes": round(sum(s["stage_minutes"] for s in stages.values()), 1),
        "peak_rss_mb": round(peak_rss_mb(), 1), "machine": machine_info(),
    }
    print(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
