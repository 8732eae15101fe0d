"""A one-picture summary of a frame: every camera image, its instance map, and a bird's-eye
view of the LiDAR scan coloured by instance, with the boxes drawn on top (matplotlib, headless)."""

from __future__ import annotations

import os

import numpy as np

from .classes import CLASS_NAMES
from .sequence import Frame, Sequence


def instance_colors(ids: np.ndarray) -> np.ndarray:
    """A stable pseudo-random RGB colour in [0, 1] per instance id (0 is dark grey)."""
    ids = np.asarray(ids, np.int64)
    h = (ids * 2654435761) & 0xFFFFFF
    rgb = np.stack([(h >> 16) & 255, (h >> 8) & 255, h & 255], -1) / 255.0
    rgb = 0.25 + 0.75 * rgb
    rgb[ids == 0] = 0.2
    return rgb


def box_corners_bev(box: np.ndarray) -> np.ndarray:
    """(5, 2) closed outline of a (9,) box row in the ground plane."""
    cx, cy, l, w, yaw = box[2], box[3], box[5], box[6], box[8]
    c, s = np.cos(yaw), np.sin(yaw)
    pts = np.array([[l, w], [l, -w], [-l, -w], [-l, w], [l, w]]) / 2
    return pts @ np.array([[c, s], [-s, c]]) + [cx, cy]


def save_snapshot(seq: Sequence, path: str | os.PathLike, *, frame_index: int = 0, bev_range_m: float = 50.0) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frame: Frame = seq.frames[frame_index]
    names = list(seq.cameras)
    n = len(names)
    fig = plt.figure(figsize=(3.2 * max(n, 2) + 6.5, 6.6), dpi=110)
    gs = fig.add_gridspec(2, n + 2)
    for k, name in enumerate(names):
        ax = fig.add_subplot(gs[0, k])
        ax.imshow(frame.images[name])
        ax.set_title(name, fontsize=9)
        ax.axis("off")
        ax = fig.add_subplot(gs[1, k])
        ax.imshow(instance_colors(frame.instance_maps[name]))
        ax.set_title(f"{name} instances", fontsize=8)
        ax.axis("off")
    ax = fig.add_subplot(gs[:, n:])
    p, inst = frame.points, frame.point_instance
    keep = (np.abs(p[:, 0]) < bev_range_m) & (np.abs(p[:, 1]) < bev_range_m)
    ax.scatter(p[keep, 0], p[keep, 1], s=0.3, c=instance_colors(inst[keep]), linewidths=0)
    for b in frame.boxes:
        if np.abs(b[2:4]).max() < bev_range_m:
            o = box_corners_bev(b)
            ax.plot(o[:, 0], o[:, 1], lw=0.6, color="white")
    for name, cam in seq.cameras.items():
        t = cam.camera_to_lidar
        ax.arrow(t[0, 3], t[1, 3], 3 * t[0, 2], 3 * t[1, 2], width=0.3, color="yellow")
    ax.set_facecolor("black")
    ax.set_aspect("equal")
    ax.set_xlim(-bev_range_m, bev_range_m)
    ax.set_ylim(-bev_range_m, bev_range_m)
    cfg = seq.extra.get("config", {})
    ax.set_title(f"LiDAR BEV ({seq.lidar.name}, {len(p)} points) by instance, boxes; seed {cfg.get('seed')}, "
                 f"frame {frame.index}", fontsize=9)
    counts = np.bincount(frame.point_semantic, minlength=len(CLASS_NAMES))
    legend = ", ".join(f"{CLASS_NAMES[i]} {c}" for i, c in enumerate(counts) if c)
    fig.text(0.01, 0.01, "points per class: " + legend, fontsize=7)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return str(path)
