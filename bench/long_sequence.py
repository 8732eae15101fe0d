"""Memory over a long propagation, printed as JSON (issue target: peak RSS at frame 1,000 within 10%
of frame 100's).

    python bench/long_sequence.py [--frames 1000] [--base-frames 40] [--checkpoint CKPT] [--threads 2]

A ``--base-frames`` sequence of the test split is generated once and played in a loop up to
``--frames`` frames (frame i is base frame i mod B, with its own index), so a thousand frames cost
the memory of forty. One object is given by its mask on frame 0 and tracked through every frame with the
paper's predictor. What grows with the sequence is what the predictor keeps: the memory bank
drops far unprompted entries, the encoded frames sit in an LRU cache, and each frame's result
(float16 logits, as SAM2 keeps its outputs) stays, so a small linear growth is by design. The
process's resident memory (VmRSS) and its peak (VmHWM) are read at frames 100, 250, 500 and the
last, with the milliseconds per frame over each span.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import torch

from sam4d_lite.utils import machine_info


def rss_mb() -> tuple[float, float]:
    """(current, peak) resident set size of this process in MB, from /proc/self/status."""
    fields = {}
    with open("/proc/self/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                fields[key] = int(value.split()[0]) / 1024
    return round(fields["VmRSS"], 1), round(fields["VmHWM"], 1)


def looped(seq, n: int):
    """The sequence played in a loop to ``n`` frames (shared arrays, new indices)."""
    frames = [replace(seq.frames[i % seq.num_frames], index=i) for i in range(n)]
    return replace(seq, frames=frames)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--base-frames", type=int, default=40)
    p.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    if a.frames < 2 or a.base_frames < 1:
        p.error("--frames must be >= 2 and --base-frames >= 1")
    torch.set_num_threads(a.threads)
    import numpy as np

    from data_synth import SceneConfig, generate_sequence
    from data_synth.splits import get_split
    from sam4d_lite import SAM4DPredictor

    sp = get_split("test")
    base = generate_sequence(SceneConfig.from_preset(sp.preset, seed=sp.seeds[0], num_frames=a.base_frames))
    seq = looped(base, a.frames)
    predictor = SAM4DPredictor.from_checkpoint(a.checkpoint)
    state = predictor.init_state(seq)
    inst = base.frames[0].instance_maps["FRONT"]
    ids, counts = np.unique(inst[inst > 0], return_counts=True)
    oid = int(ids[np.argmax(counts)])  # the largest object of frame 0, given by its mask
    predictor.add_new_mask(state, 0, oid, inst == oid)
    marks = sorted({m for m in (100, 250, 500, a.frames) if m <= a.frames})
    rows, t0, last = [], time.perf_counter(), 0
    for frame_idx, _, _ in predictor.propagate_in_video(state):
        done = frame_idx + 1
        if done in marks:
            now = time.perf_counter()
            cur, peak = rss_mb()
            rows.append({"frame": done, "rss_mb": cur, "peak_rss_mb": peak,
                         "ms_per_frame": round(1000 * (now - t0) / (done - last), 1)})
            t0, last = now, done
    first, end = rows[0], rows[-1]
    res = {"frames": a.frames, "base_frames": a.base_frames, "marks": rows,
           "peak_growth": round(end["peak_rss_mb"] / first["peak_rss_mb"] - 1, 4),
           "target": "peak RSS at the last frame within 10% of frame 100's", "machine": machine_info()}
    res["holds"] = res["peak_growth"] <= 0.10
    print(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
