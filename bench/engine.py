"""Data engine speed and quality, printed as JSON (DESIGN.md target: >= 5 frames/s for one
camera + LiDAR on 2 CPU cores; data-engine LiDAR masklets mean IoU >= 0.75, fusion >= 10 points
over naive projection).

    python bench/engine.py [--frames 40] [--seeds 5 11] [--cameras FRONT] [--threads 2]

Speed is the engine's compute on an in-memory sequence (steps 1-3, the noisy oracle as the VFM),
frames per second per step and in total; ``end_to_end_fps`` adds loading the sequence folder and
writing the pseudo-labelled one; ``engine_fps_per_cpu_second`` divides by the CPU time the
engine used instead of the wall time, which a concurrent load does not inflate. Quality is ``evaluate_engine``'s report. Note the load: on a
shared machine (e.g. a training run on the same cores) the times are pessimistic.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np
import torch

from sam4d_lite.utils import machine_info


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--seeds", type=int, nargs="+", default=[5, 11])
    p.add_argument("--cameras", default="FRONT")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    from data_synth import SceneConfig, generate_sequence, load_sequence, save_sequence
    from sam4d_lite.engine import EngineConfig, evaluate_engine, run_engine, write_output

    cams = tuple(a.cameras.split(","))
    rows = []
    for seed in a.seeds:
        seq = generate_sequence(SceneConfig(seed=seed, num_frames=a.frames, cameras=cams))
        with tempfile.TemporaryDirectory() as tmp:
            save_sequence(seq, os.path.join(tmp, "in"))
            t0 = time.perf_counter()
            loaded = load_sequence(os.path.join(tmp, "in"))
            c0 = time.process_time()
            res = run_engine(loaded, config=EngineConfig())
            cpu = time.process_time() - c0
            write_output(loaded, res, os.path.join(tmp, "out"))
            e2e = time.perf_counter() - t0
        rep = evaluate_engine(seq, res)
        n = seq.num_frames
        rows.append({
            "seed": seed, "frames": n, "cameras": list(cams),
            "points_per_frame": int(np.mean([len(f.points) for f in seq.frames])),
            "voxels": res.recon.num_voxels, "masklets": len(res.fusion.masklets),
            "engine_fps": round(n / res.timings["total_s"], 2), "end_to_end_fps": round(n / e2e, 2),
            "engine_fps_per_cpu_second": round(n / cpu, 2),
            "step_fps": {k.replace("_s", "_fps"): round(n / v, 1) for k, v in res.timings.items() if k != "total_s"},
            "step1_image_mean_iou": {c: round(v["mean_iou"], 3) for c, v in rep["step1_image"].items()},
            "step1_image_id_consistency": {c: round(v["id_consistency"], 3) for c, v in rep["step1_image"].items()},
            **{f"{k}_mean_iou": round(rep[k]["mean_iou"], 3) for k in
               ("naive_lidar", "fused_lidar", "naive_lidar_kept", "fused_lidar_kept")},
            "fused_lidar_id_consistency": round(rep["fused_lidar"]["id_consistency"], 3),
            "naive_lidar_id_consistency": round(rep["naive_lidar"]["id_consistency"], 3),
            "kept_masklets": rep["fused_lidar_kept"]["masklets"],
            "fusion_gain_iou": round(rep["fusion_gain_iou"], 3),
            "fusion_gain_iou_kept": round(rep["fusion_gain_iou_kept"], 3),
            "self_score_pearson": rep["self_score"]["pearson"] and round(rep["self_score"]["pearson"], 3),
            "self_score_spearman": rep["self_score"]["spearman"] and round(rep["self_score"]["spearman"], 3),
            "mean_score": round(rep["self_score"]["mean_score"], 3),
            "pnp_rotation_deg": {c: round(v["rotation_deg"], 4) for c, v in rep["pnp"].items()},
            "pnp_translation_m": {c: round(v["translation_m"], 4) for c, v in rep["pnp"].items()},
        })
    mean = lambda k: round(float(np.mean([r[k] for r in rows])), 3)
    summary = {k: mean(k) for k in ("engine_fps", "end_to_end_fps", "engine_fps_per_cpu_second", "naive_lidar_mean_iou", "fused_lidar_mean_iou",
                                    "naive_lidar_kept_mean_iou", "fused_lidar_kept_mean_iou", "fusion_gain_iou",
                                    "fusion_gain_iou_kept")}
    summary["load_average_1min"] = round(os.getloadavg()[0], 2)
    summary["threads"] = a.threads
    summary["machine"] = machine_info()
    print(json.dumps({"benchmark": "engine", "summary": summary, "runs": rows}, indent=1))


if __name__ == "__main__":
    main()
