"""The data engine measured against the generator's truth, and the dataset statistics of supp. Fig. A2.

Per step: the image masklets after step 1; the LiDAR labels by naive projection of the video
masks; the LiDAR labels after fusion (step 3). For each masklet:

- **IoU** with its matched true instance, the one it overlaps most over the whole sequence:
  ``sum_t |M_t & G_t| / sum_t |M_t | G_t|`` (pixels of one camera, or LiDAR points).
- **id consistency**: the share of the frames where the masklet is non-empty in which the true
  instance holding most of its pixels / points is the matched one (1.0 = it never swapped).

A summary averages over masklets that label anything; ``coverage`` is the share of true
instances of the labelled classes (at least ``min_count`` pixels / points over the sequence)
matched by some masklet with IoU >= 0.5. ``self_score`` says how well the paper's cross-modal
score predicts the true LiDAR IoU (Pearson and Spearman correlation over fused masklets).
"""

from __future__ import annotations

import numpy as np

__all__ = ["label_scores", "plot_statistics", "self_score_quality", "summarise"]


def label_scores(truth: list[np.ndarray], pred: list[np.ndarray]) -> dict[int, dict]:
    """Per predicted id: matched true id, IoU over the sequence, id consistency, size, frames.

    Arguments:
      truth: per frame, the true instance ids (an (H,W) map or (N,) point labels).
      pred: per frame, the predicted masklet ids, the same shapes (0 = none).
    """
    if len(truth) != len(pred):
        raise ValueError(f"truth and pred must have the same number of frames, got {len(truth)} and {len(pred)}")
    inter: dict[tuple[int, int], int] = {}
    size_p: dict[int, int] = {}
    size_g: dict[int, int] = {}
    per_frame: list[dict[int, int]] = []  # frame -> {pred id: majority true id}
    for g, p in zip(truth, pred):
        g = np.asarray(g).ravel().astype(np.int64)
        p = np.asarray(p).ravel().astype(np.int64)
        if g.shape != p.shape:
            raise ValueError(f"truth and pred frames must have the same shape, got {g.shape} and {p.shape}")
        ug, cg = np.unique(g, return_counts=True)
        for i, n in zip(ug, cg):
            size_g[int(i)] = size_g.get(int(i), 0) + int(n)
        sel = p > 0
        if not sel.any():
            per_frame.append({})
            continue
        key = p[sel] * (1 << 31) + g[sel]
        uk, ck = np.unique(key, return_counts=True)
        pid, gid = uk >> 31, uk & ((1 << 31) - 1)
        maj: dict[int, tuple[int, int]] = {}
        for a, b, n in zip(pid.tolist(), gid.tolist(), ck.tolist()):
            size_p[a] = size_p.get(a, 0) + n
            if b > 0:
                inter[(a, b)] = inter.get((a, b), 0) + n
            if a not in maj or n > maj[a][1]:
                maj[a] = (b, n)
        per_frame.append({a: b for a, (b, _) in maj.items()})
    best: dict[int, tuple[int, int]] = {}
    for (a, b), n in inter.items():
        if a not in best or n > best[a][1] or (n == best[a][1] and b < best[a][0]):
            best[a] = (b, n)
    out = {}
    for a, sp in sorted(size_p.items()):
        b, n = best.get(a, (0, 0))
        iou = n / (sp + size_g.get(b, 0) - n) if b else 0.0
        frames = [t for t, d in enumerate(per_frame) if a in d]
        cons = float(np.mean([per_frame[t][a] == b for t in frames])) if frames else 0.0
        out[a] = {"true_id": int(b), "iou": float(iou), "id_consistency": cons, "size": int(sp),
                  "frames": len(frames)}
    return out


def summarise(scores: dict[int, dict], *, truth: list[np.ndarray] | None = None, true_ids: set[int] | None = None,
              min_count: int = 20, ids: set[int] | None = None) -> dict:
    """Mean IoU and id consistency over masklets (``ids`` only, if given), and coverage of the truth.

    Arguments:
      scores: ``label_scores`` output.
      truth: per-frame true ids, to count coverage (optional).
      true_ids: the true instances coverage counts (those of the labelled classes).
      min_count: a true instance needs this many pixels / points in all to count.
      ids: restrict the means to these masklet ids.
    """
    rows = [s for a, s in scores.items() if ids is None or a in ids]
    out = {"masklets": len(rows),
           "mean_iou": float(np.mean([s["iou"] for s in rows])) if rows else 0.0,
           "median_iou": float(np.median([s["iou"] for s in rows])) if rows else 0.0,
           "id_consistency": float(np.mean([s["id_consistency"] for s in rows])) if rows else 0.0,
           "swapped_masklets": int(sum(s["id_consistency"] < 1.0 for s in rows))}
    if truth is not None:
        counts: dict[int, int] = {}
        for g in truth:
            u, c = np.unique(np.asarray(g), return_counts=True)
            for i, n in zip(u.tolist(), c.tolist()):
                counts[i] = counts.get(i, 0) + n
        wanted = {i for i, n in counts.items() if i > 0 and n >= min_count and (true_ids is None or i in true_ids)}
        hit = {s["true_id"] for s in rows if s["iou"] >= 0.5}
        out["true_instances"] = len(wanted)
        out["coverage"] = float(len(wanted & hit) / len(wanted)) if wanted else 0.0
    return out


def self_score_quality(scores: list[float], ious: list[float]) -> dict:
    """How well the self-score predicts the true IoU: Pearson and Spearman correlation, and the
    mean true IoU of masklets scoring at least / below 0.5."""
    from scipy.stats import pearsonr, spearmanr

    s, y = np.asarray(scores, np.float64), np.asarray(ious, np.float64)
    out = {"n": len(s)}
    if len(s) >= 3 and s.std() > 0 and y.std() > 0:
        out["pearson"] = float(pearsonr(s, y)[0])
        out["spearman"] = float(spearmanr(s, y)[0])
    else:
        out["pearson"] = out["spearman"] = None
    hi = s >= 0.5
    out["mean_iou_score_ge_0.5"] = float(y[hi].mean()) if hi.any() else None
    out["mean_iou_score_lt_0.5"] = float(y[~hi].mean()) if (~hi).any() else None
    return out


def plot_statistics(masklets: list[dict], path, *, voxel_size: float = 0.1) -> None:
    """Supp. Fig. A2 for this sequence: volume, image area, cross-modal co-occurrence and score
    distributions of the masklets (``masklets.json`` entries with ``area`` added), as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vol = np.array([m["volume"] for m in masklets if m["volume"] > 0], np.float64)
    area = np.array([m.get("area", 0) for m in masklets if m.get("area", 0) > 0], np.float64)
    co = np.array([len(set(m["frames_img"]) & set(m["frames_pts"])) / max(len(m["frames"]), 1) for m in masklets])
    score = np.array([m["score"] for m in masklets if m["volume"] > 0])
    fig, ax = plt.subplots(1, 4, figsize=(15, 3.2))
    for a, data, title, log in ((ax[0], vol, f"volume (voxels of {voxel_size:g} m)", True),
                                (ax[1], area, "mean image area (pixels)", True)):
        if len(data):
            bins = np.logspace(0, np.log10(max(data.max(), 10)), 20) if log else 20
            a.hist(data, bins=bins, color="#4c72b0")
            a.set_xscale("log")
        a.set_title(title)
        a.set_ylabel("masklets")
    ax[2].hist(co, bins=np.linspace(0, 1, 11), color="#55a868")
    ax[2].set_title("frames in both modalities / frames seen")
    ax[3].hist(score, bins=np.linspace(0, 1, 11), color="#c44e52")
    ax[3].set_title("score (cross-modal IoU)")
    fig.suptitle(f"{len(masklets)} masklets")
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)


def _atomic_savefig(fig, path) -> None:
    import os
    import tempfile
    from pathlib import Path

    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=90)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
