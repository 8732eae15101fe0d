"""The paper's loop closed: data-engine labels in, model out, scored against the truth (JSON).

    python bench/engine_loop.py [--sequences 8] [--frames 20] [--steps 150] [--out runs/engine_loop]

SAM4D is trained on the pseudo-labels of its own data engine (Sec. 5). Here the generator knows
the truth, so the cost of that choice can be measured:

1. the first ``--sequences`` sequences of the train split, with their true labels;
2. the same sequences pseudo-labelled by the data engine (noisy-oracle VFM, steps 1-3);
3. two models trained from scratch with the same recipe, seed and steps, one on each label set
   (stage 1 of the shipped checkpoint's recipe, ``train.RECIPES["lite-v3"]``, for ``--steps``
   steps: single frames with up to 24 objects, so that both learn within a few minutes;
   ``--labels pseudo`` applies the paper's masklet filter of supp. C.1);
4. both evaluated on the test split against the *true* labels (Table 1's cross-modal prompts).

The JSON gives the pseudo-labels' quality (the engine's report), both tables and the gap
(truth minus pseudo, in mIoU points). Runs are kept in ``--out``, so a second call reuses
the labels and (with ``--resume``) finished trainings.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def target_mix(root: Path, labels: str, clips: int = 40) -> dict:
    """Which modalities the training targets are present in, over ``clips`` sampled single-frame
    clips (fractions). The recipe asks for 0.5 both / 0.25 / 0.25, but a label set with few
    single-modality objects fills those slots with objects in both: a model trained on it sees
    the other modality present more often, which decides what its object-score head learns."""
    import numpy as np

    from sam4d_lite.data import ClipDataset

    dirs = sorted(p for p in root.iterdir() if (p / "meta.json").is_file())
    ds = ClipDataset([str(d) for d in dirs], clip_len=1, max_objects=24, image_size=256, labels=labels)
    rng = np.random.default_rng(0)
    counts = {"both": 0, "img_only": 0, "pts_only": 0}
    for _ in range(clips):
        f = ds.sample(rng).frames[0]
        for a, b in zip(f.img_present.tolist(), f.pts_present.tolist()):
            if a or b:
                counts["both" if a and b else "img_only" if a else "pts_only"] += 1
    n = max(1, sum(counts.values()))
    return {k: round(v / n, 3) for k, v in counts.items()}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser()
    p.add_argument("--sequences", type=int, default=8)
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--test-sequences", type=int, default=3)
    p.add_argument("--test-objects", type=int, default=6)
    p.add_argument("--out", default="runs/engine_loop")
    a = p.parse_args(argv)

    import numpy as np
    from tqdm import tqdm

    from data_synth import SceneConfig, generate_sequence, save_sequence
    from data_synth.splits import split_seeds
    from sam4d_lite import evaluate as E
    from sam4d_lite.engine import EngineConfig, evaluate_engine, run_engine, write_output
    from sam4d_lite.train import recipe_configs, train

    out = Path(a.out)
    truth_dir, pseudo_dir = out / "truth", out / "pseudo"
    reports = []
    for s in tqdm(split_seeds("train")[: a.sequences], desc="truth + engine labels"):
        name = f"seed_{s:05d}"
        t_dir, p_dir = truth_dir / name, pseudo_dir / name
        if (p_dir / "masklets.json").is_file() and (t_dir / "meta.json").is_file():
            rep = p_dir / "report.json"
            reports.append(json.loads(rep.read_text()) if rep.is_file() else None)
            continue
        seq = generate_sequence(SceneConfig(seed=s, num_frames=a.frames))
        save_sequence(seq, t_dir)
        res = run_engine(seq, config=EngineConfig())
        rep = evaluate_engine(seq, res)
        write_output(seq, res, p_dir, report=rep)
        reports.append(rep)

    test = [(s, E.select_objects(s, "FRONT", 100, 20, a.test_objects))
            for s in E.load_sequences("test", a.frames, a.test_sequences, progress=False)]
    tables = {}
    for labels, data in (("truth", truth_dir), ("pseudo", pseudo_dir)):
        tc = recipe_configs("lite-v3", [f"stage1.steps={a.steps}", "stage1.ckpt_every=25"])[0]
        run = out / f"train_{labels}"
        ckpt, _ = train(tc, run, data=str(data) if labels == "truth" else None, labels=labels,
                        pseudo_dir=str(data) if labels == "pseudo" else None, resume=True, rerun=False)
        pred = E.build_predictor(str(ckpt), "sam4d", "cpu")
        tables[labels] = E.run_cross_modal(pred, test, "FRONT", ("1-click", "box"), progress=False)

    def key(r):
        return f"{r['prompt_modality']} {r['prompt']}"

    gap = {key(t): {m: round(t[m] - p[m], 2) for m in ("image_miou", "lidar_miou")}
           for t, p in zip(tables["truth"], tables["pseudo"])}
    fused = [r["fused_lidar_kept"]["mean_iou"] for r in reports if r and "fused_lidar_kept" in r]
    mix = {labels: target_mix(data, labels) for labels, data in (("truth", truth_dir), ("pseudo", pseudo_dir))}
    result = {
        "sequences": a.sequences, "frames": a.frames, "steps": a.steps,
        "pseudo_label_lidar_mean_iou_kept": round(float(np.mean(fused)), 3) if fused else None,
        "trained_on_truth": tables["truth"], "trained_on_pseudo": tables["pseudo"],
        "gap_truth_minus_pseudo": gap,
        "training_targets_by_modality": mix,
    }
    print(json.dumps(result, indent=2))
    (out / "result.json").write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
