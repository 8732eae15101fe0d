"""Predictor speed, printed as JSON (DESIGN.md targets: <= 40 ms per frame for one object at
100 GFLOP/s, i.e. ms x GFLOP/s <= 4,000; six objects <= 3x one; per-frame cost flat in sequence
length; sparse conv vs dense conv3d).

    python bench/predictor.py [--frames 210] [--checkpoint CKPT] [--threads 2]

Per-frame times include the encoders (each frame is encoded once during propagation). The
machine's yardstick, fp32 matmul GFLOP/s, is measured in the same run, and the one-object time
is split into where it goes (encoders, memory attention, decoder, memory encoder).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from sam4d_lite.utils import machine_info


def propagate_times(predictor, seq, obj_ids_clicks):
    state = predictor.init_state(seq)
    for oid, (u, v) in obj_ids_clicks:
        predictor.add_new_points_or_box(state, 0, oid, points=[[u, v]], labels=[1])
    times = []
    t = time.perf_counter()
    for _ in predictor.propagate_in_video(state):
        now = time.perf_counter()
        times.append(now - t)
        t = now
    return np.array(times[1:])  # frame 0 was prompted (its result is reused)


def matmul_gflops(n: int = 1024, reps: int = 10) -> float:
    """fp32 matrix-product throughput of this machine at the bench's thread count."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n ** 3 * reps / (time.perf_counter() - t) / 1e9


def stage_times(predictor, seq, obj_ids_clicks) -> dict:
    """Median ms per tracked frame spent in each stage, for the objects given."""
    model, spent = predictor.model, {}

    def timed(name, fn):
        def run(*args, **kwargs):
            t = time.perf_counter()
            out = fn(*args, **kwargs)
            spent.setdefault(name, []).append(time.perf_counter() - t)
            return out
        return run

    saved = {k: getattr(model, k) for k in ("encode_frame", "condition", "decode", "encode_memory")}
    try:
        for k, fn in saved.items():
            setattr(model, k, timed(k, fn))
        propagate_times(predictor, seq, obj_ids_clicks)
    finally:
        for k in saved:
            delattr(model, k)  # the instance attributes go; the class's methods are back
    names = {"encode_frame": "encoders", "condition": "memory_attention", "decode": "decoder",
             "encode_memory": "memory_encoder"}
    return {names[k]: round(float(np.median(v[1:] if len(v) > 1 else v)) * 1000, 1) for k, v in spent.items()}


def clicks_for(seq, n):
    from sam4d_lite.cli import pick_click

    inst = seq.frames[0].instance_maps["FRONT"]
    ids, counts = np.unique(inst[inst > 0], return_counts=True)
    order = ids[np.argsort(-counts)][:n]
    return [(int(i), pick_click(inst, int(i))) for i in order]


def sparse_vs_dense(points, voxel_size=0.25, channels=16):
    from sam4d_lite.modeling.geometry import voxelize
    from sam4d_lite.modeling.sparse import SparseConv3d, SparseTensor

    rng = ((-40, 40), (-40, 40), (-3, 5))
    vox = voxelize(torch.as_tensor(points), voxel_size, rng)
    x = SparseTensor.from_voxels(vox, torch.randn(vox.coords.shape[0], channels))
    conv = SparseConv3d(channels, channels, 3)
    conv(x)  # builds and caches the kernel map, as the encoder's first layer does
    t = time.perf_counter()
    for _ in range(5):
        conv(x.replace(torch.randn_like(x.feats)))
    sparse_ms = (time.perf_counter() - t) / 5 * 1000
    t = time.perf_counter()
    x2 = SparseTensor.from_voxels(vox, x.feats)
    conv(x2)
    sparse_with_map_ms = (time.perf_counter() - t) * 1000
    shape = tuple(int(round((r[1] - r[0]) / voxel_size)) for r in rng)
    dense = torch.zeros(1, channels, *shape)
    t = time.perf_counter()
    with torch.no_grad():
        dense[0, :, vox.coords[:, 0], vox.coords[:, 1], vox.coords[:, 2]] = x.feats.T
        # weight (27, C_in, C_out) in (kx, ky, kz) order -> conv3d's (C_out, C_in, 3, 3, 3)
        w = conv.weight.detach().permute(2, 1, 0).reshape(channels, channels, 3, 3, 3)
        torch.nn.functional.conv3d(dense, w, padding=1)
    dense_ms = (time.perf_counter() - t) * 1000
    return {"voxels": int(vox.coords.shape[0]), "grid": list(shape), "channels": channels,
            "sparse_conv_ms": round(sparse_ms, 2), "sparse_conv_incl_kernel_map_ms": round(sparse_with_map_ms, 2),
            "dense_conv3d_ms": round(dense_ms, 2), "speedup": round(dense_ms / sparse_ms, 1)}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=210)
    p.add_argument("--checkpoint", default=None, help="default: shipped checkpoint, else an untrained lite model")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    from data_synth import SceneConfig, generate_sequence
    from sam4d_lite.modeling.model import SAM4DLite
    from sam4d_lite.predictor import DEFAULT_CHECKPOINT, SAM4DPredictor

    if a.checkpoint or DEFAULT_CHECKPOINT.is_file():
        predictor = SAM4DPredictor.from_checkpoint(a.checkpoint)
        which = str(a.checkpoint or DEFAULT_CHECKPOINT.name)
    else:
        predictor = SAM4DPredictor(SAM4DLite())
        which = "untrained lite"
    short = generate_sequence(SceneConfig(seed=11, num_frames=21))
    gflops = matmul_gflops()
    one = propagate_times(predictor, short, clicks_for(short, 1))
    six = propagate_times(predictor, short, clicks_for(short, 6))
    long = generate_sequence(SceneConfig(seed=12, num_frames=a.frames))
    lt = propagate_times(predictor, long, clicks_for(long, 1))
    near10 = float(np.median(lt[5:15]) * 1000)
    near200 = float(np.median(lt[-15:-5]) * 1000)
    res = {
        "model": which,
        "threads": a.threads,
        "image": list(short.frames[0].images["FRONT"].shape[:2]),
        "points_per_frame": int(np.mean([len(f.points) for f in short.frames])),
        "matmul_gflops": round(gflops, 1),
        "ms_per_frame_1_object": round(float(np.median(one) * 1000), 1),
        "ms_x_gflops_1_object": round(float(np.median(one) * 1000) * gflops),
        "ms_per_stage_1_object": stage_times(predictor, short, clicks_for(short, 1)),
        "ms_per_frame_6_objects": round(float(np.median(six) * 1000), 1),
        "ratio_6_to_1": round(float(np.median(six) / np.median(one)), 2),
        "ms_per_frame_near_frame_10": round(near10, 1),
        "ms_per_frame_near_frame_200": round(near200, 1),
        "long_sequence_frames": a.frames,
        "sparse_vs_dense": sparse_vs_dense(short.frames[0].points),
        "machine": machine_info(),
    }
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
