"""The paper's evaluation protocols on any folder of sequences (Sec. 6, Tables 1-6 and Fig. 6).

    python -m sam4d_lite.evaluate --data DIR --protocol semi --json out.json
    python -m sam4d_lite.evaluate --data DIR --protocol cross-modal --checkpoint CKPT
    python -m sam4d_lite.evaluate --data DIR --protocol semi --extras guided_upsampling,lift_clicks
    python -m sam4d_lite.evaluate --data DIR --protocol semi --variant camera-only --checkpoint CAMERA_CKPT
    python -m sam4d_lite.evaluate --all --data test --frames 30      # every table -> docs/RESULTS.md

DIR is one sequence folder or a folder of them (``data_synth`` format), or the name of a split
(``data_synth.splits``: ``test``, ``dev``, ``val``, ...; the default is ``test``), generated with
``--frames`` frames per sequence; a folder of that name, where one exists, is read instead. The
predictor is the paper's (``SAM4DPredictor(model)``) unless ``--extras NAME[,NAME]`` turns
additions on (``extras.py``). Output: the table as markdown, with the
paper's Waymo figures beside ours, and every figure in the JSON, whose rows carry the keys
``prompt``, ``prompt_modality``, ``image_miou``, ``image_jf``, ``image_nmp``, ``lidar_miou``,
``lidar_nmp``; beside the rows it records ``predictor`` (every option and its value), ``extras``
(the enabled extras' names), ``checkpoint_sha256``, ``lidar_scope`` and the sequences and objects
scored. The offline and online protocols also draw Fig. 6 beside the JSON (same name, ``.png``).

Object selection (supp. C.1): objects seen in at least one frame by both the FRONT camera (>=
``MIN_PIXELS``) and the LiDAR (>= ``MIN_POINTS``), excluding the ground classes (road, lane
marking, sidewalk, curb, terrain), whose pseudo-labels the paper also leaves out. LiDAR is scored
on every point of the scan, the points outside the model's voxel grid included (they are the
model's cost to show: it cannot segment them).

Simulated clicks are deterministic: the first click is the point deepest inside the object
(image: largest distance to the mask border; LiDAR: the object's point nearest to its median),
and each further click is placed the same way in the largest error of the modality doing worse
(positive in a missed region, negative on a false positive), as SAM's evaluation does.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from .extras import Extras
from .metrics import StreamScores, iou
from .modeling.memory import MemoryBank
from .predictor import SAM4DPredictor
from .utils import machine_info

GROUND_CLASSES = ("road", "lane_marking", "sidewalk", "curb", "terrain")
THING_CLASS_NAMES = ("car", "pedestrian", "cyclist", "traffic_cone", "pole")
PROMPTS = ("1-click", "3-click", "5-click", "box", "mask")
CAMERA = "FRONT"  # the camera scored
MIN_PIXELS = 100  # supp. C.1: an object is selected if seen by >= MIN_PIXELS pixels and >= MIN_POINTS
MIN_POINTS = 20  # points in one frame
MAX_PROMPTED = 4  # offline/online interactive (Fig. 6): the budget of prompted frames

# The paper's Waymo figures (Tables 1, 2, 4, 6), shown beside ours.
PAPER = {
    ("cross-modal", "1-click", "img"): dict(image_miou=68.0, lidar_miou=42.3),
    ("cross-modal", "3-click", "img"): dict(image_miou=73.6, lidar_miou=53.1),
    ("cross-modal", "box", "img"): dict(image_miou=74.7, lidar_miou=47.0),
    ("cross-modal", "1-click", "pts"): dict(image_miou=49.6, lidar_miou=58.8),
    ("cross-modal", "3-click", "pts"): dict(image_miou=64.2, lidar_miou=68.4),
    ("cross-modal", "box", "pts"): dict(image_miou=46.0, lidar_miou=63.9),
    ("semi", "1-click"): dict(image_miou=61.4, image_jf=72.2, image_nmp=398, lidar_miou=50.1, lidar_nmp=784),
    ("semi", "3-click"): dict(image_miou=65.6, image_jf=76.3, image_nmp=327, lidar_miou=52.8, lidar_nmp=711),
    ("semi", "5-click"): dict(image_miou=67.1, image_jf=77.7, image_nmp=315, lidar_miou=52.6, lidar_nmp=702),
    ("semi", "box"): dict(image_miou=64.5, image_jf=75.4, image_nmp=347, lidar_miou=51.3, lidar_nmp=762),
    ("semi", "mask"): dict(image_miou=69.8, image_jf=80.1, image_nmp=280, lidar_miou=55.7, lidar_nmp=582),
    ("variant", "sam4d"): dict(image_miou=69.8, image_jf=80.1, image_nmp=280, lidar_miou=55.7, lidar_nmp=582),
    ("variant", "camera-only"): dict(image_miou=68.6, image_jf=80.4, image_nmp=301),
    ("variant", "lidar-only"): dict(lidar_miou=47.0, lidar_nmp=799),
    ("variant", "sam2-project"): dict(image_miou=68.2, image_jf=79.7, image_nmp=383, lidar_miou=32.0),
    ("variant", "no-ego"): dict(image_miou=69.7, image_jf=80.3, image_nmp=298, lidar_miou=52.2, lidar_nmp=746),
    ("variant", "zero-shot"): dict(image_miou=58.4, image_jf=65.8, image_nmp=36, lidar_miou=25.9, lidar_nmp=117),
    ("variant", "fine-tuned"): dict(image_miou=67.5, image_jf=75.4, image_nmp=22, lidar_miou=44.8, lidar_nmp=70),
    ("variant", "low-res"): dict(image_miou=60.5, image_jf=70.6, image_nmp=291, lidar_miou=48.2, lidar_nmp=985),
    ("variant", "high-res"): dict(image_miou=69.8, image_jf=80.1, image_nmp=280, lidar_miou=55.7, lidar_nmp=582),
}
KEYS = ("image_miou", "image_jf", "image_nmp", "lidar_miou", "lidar_nmp")


# ---------------------------------------------------------------------------------- objects & clicks


@dataclass
class EvalObject:
    obj_id: int
    first_frame: int  # first frame where it is seen in any modality
    first_modalities: tuple[str, ...]  # the modalities it is seen in there
    best_frame: int  # the frame where it is seen by both, largest in the image (Table 1)


def truth(seq, t: int, camera: str, oid: int) -> dict[str, np.ndarray]:
    fr = seq.frames[t]
    return {"img": fr.instance_maps[camera] == oid, "pts": fr.point_instance == oid}


def within_lidar_range(seq, point_range):
    """The sequence as a model's LiDAR branch sees it: points outside ``point_range`` (the model's
    voxel grid, half-open per axis like ``geometry.voxelize``) removed with their labels.

    The lite model's grid spans +-40 m, the simulated LiDAR reaches farther. The evaluation scores
    every point of the scan, so a far object's points count as missed; the benchmarks use this to
    measure the model where it can see.
    """
    lo = np.array([r[0] for r in point_range], np.float32)
    hi = np.array([r[1] for r in point_range], np.float32)
    frames = []
    for f in seq.frames:
        ok = np.all((f.points >= lo) & (f.points < hi), axis=1)
        frames.append(replace(f, points=f.points[ok], point_instance=f.point_instance[ok],
                              point_semantic=f.point_semantic[ok]))
    return replace(seq, frames=frames)


def select_objects(seq, camera: str = "FRONT", min_pixels: int = 100, min_points: int = 20,
                   max_objects: int | None = None) -> list[EvalObject]:
    """Supp. C.1's selection: seen by the camera and the LiDAR in at least one frame."""
    ground = {c.id for c in seq.classes if c.name in GROUND_CLASSES}
    out = []
    for info in seq.instances:
        if info.class_id in ground:
            continue
        px = np.array([int((f.instance_maps[camera] == info.id).sum()) for f in seq.frames])
        pt = np.array([int((f.point_instance == info.id).sum()) for f in seq.frames])
        both = (px >= min_pixels) & (pt >= min_points)
        if not both.any():
            continue
        seen = (px >= min_pixels) | (pt >= min_points)
        first = int(np.argmax(seen))
        mods = tuple(m for m, ok in (("img", px[first] >= min_pixels), ("pts", pt[first] >= min_points)) if ok)
        best = int(np.argmax(np.where(both, px, -1)))
        out.append(EvalObject(info.id, first, mods, best))
    # Things (cars, pedestrians, ...) before stuff, so that --max-objects keeps what a user
    # would prompt first; then by id, for a deterministic order.
    things = {c.id for c in seq.classes if c.name in THING_CLASS_NAMES}
    cls = {i.id: i.class_id for i in seq.instances}
    out.sort(key=lambda o: (cls[o.obj_id] not in things, o.obj_id))
    return out[:max_objects] if max_objects else out


def deepest_pixel(mask: np.ndarray) -> tuple[float, float]:
    import cv2

    dist = cv2.distanceTransform(np.pad(mask.astype(np.uint8), 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
    v, u = np.unravel_index(np.argmax(dist), dist.shape)
    return float(u), float(v)  # integer pixel centres


def central_point(points: np.ndarray, mask: np.ndarray) -> np.ndarray:
    p = points[mask]
    return p[np.argmin(np.linalg.norm(p - np.median(p, axis=0), axis=1))]


def first_click(seq, t: int, m: str, gt: np.ndarray):
    if m == "img":
        return np.array([deepest_pixel(gt)]), np.array([1])
    return central_point(seq.frames[t].points, gt)[None], np.array([1])


def corrective_click(seq, t: int, m: str, gt: np.ndarray, pred: np.ndarray):
    """A click in the larger error region of ``pred`` vs ``gt``, at its deepest point."""
    fn, fp = gt & ~pred, pred & ~gt
    if not fn.any() and not fp.any():
        return None
    region, label = (fn, 1) if fn.sum() >= fp.sum() else (fp, 0)
    if m == "img":
        import cv2

        n, lab = cv2.connectedComponents(region.astype(np.uint8))
        if n > 2:  # the largest connected error, as SAM's click simulator
            sizes = np.bincount(lab.ravel())[1:]
            region = lab == (1 + int(np.argmax(sizes)))
        return np.array([deepest_pixel(region)]), np.array([label])
    return central_point(seq.frames[t].points, region)[None], np.array([label])


def box_of(seq, t: int, m: str, gt: np.ndarray):
    if m == "img":
        ys, xs = np.nonzero(gt)
        return np.array([xs.min(), ys.min(), xs.max(), ys.max()], dtype=np.float64)
    xy = seq.frames[t].points[gt, :2]
    return np.stack([xy.min(0), xy.max(0)]).astype(np.float64)


# ---------------------------------------------------------------------------------- prompting


def prompt_object(predictor, state, seq, obj: EvalObject, t: int, kind: str, modalities, camera: str):
    """Apply a prompt of ``kind`` for one object on frame t in ``modalities`` (one or both);
    returns the final logits of that frame. Multi-click prompts add corrective clicks to the
    modality doing worse (Table 1's rule)."""
    gts = truth(seq, t, camera, obj.obj_id)
    out = None
    if kind == "mask":
        for m in modalities:
            _, ids, out = predictor.add_new_mask(state, t, obj.obj_id, gts[m], modality=m)
        return ids, out
    if kind == "box":
        for m in modalities:
            _, ids, out = predictor.add_new_points_or_box(state, t, obj.obj_id, box=box_of(seq, t, m, gts[m]),
                                                          modality=m, clear_old_points=False)
        return ids, out
    n_clicks = int(kind.split("-")[0])
    for m in modalities:
        pts, lab = first_click(seq, t, m, gts[m])
        _, ids, out = predictor.add_new_points_or_box(state, t, obj.obj_id, points=pts, labels=lab, modality=m,
                                                      clear_old_points=False)
    for _ in range(n_clicks - 1):
        row = ids.index(obj.obj_id)
        scores = {m: iou(out[m][row].numpy() > 0, gts[m]) for m in predictor.modalities if gts[m].any()}
        if not scores:
            break
        worst = min(scores, key=scores.get)
        click = corrective_click(seq, t, worst, gts[worst], out[worst][row].numpy() > 0)
        if click is None:
            break
        _, ids, out = predictor.add_new_points_or_box(state, t, obj.obj_id, points=click[0], labels=click[1],
                                                      modality=worst, clear_old_points=False)
    return ids, out


# ---------------------------------------------------------------------------------- protocols


def run_cross_modal(predictor, seqs, camera, kinds=("1-click", "3-click", "box"), progress=True) -> list[dict]:
    """Table 1: a prompt in one modality on one frame; IoU in both modalities on that frame."""
    from tqdm import tqdm

    rows = []
    for pm in [m for m in ("img", "pts") if m in predictor.modalities]:
        for kind in kinds:
            ious = {"img": [], "pts": []}
            for seq, objs in tqdm(seqs, desc=f"cross-modal {pm} {kind}", disable=not progress, leave=False):
                state = predictor.init_state(seq, camera=camera)
                for obj in objs:
                    predictor.reset_state(state)
                    t = obj.best_frame
                    ids, out = prompt_object(predictor, state, seq, obj, t, kind, (pm,), camera)
                    gts = truth(seq, t, camera, obj.obj_id)
                    for m in predictor.modalities:
                        ious[m].append(iou(out[m][ids.index(obj.obj_id)].numpy() > 0, gts[m]))
            rows.append(dict(prompt=kind, prompt_modality=pm,
                             image_miou=_pct(ious["img"]) if "img" in predictor.modalities else None,
                             image_jf=None, image_nmp=None,
                             lidar_miou=_pct(ious["pts"]) if "pts" in predictor.modalities else None,
                             lidar_nmp=None))
    return rows


def _pct(x):
    return round(100 * float(np.mean(x)), 2) if len(x) else None


def semi_scores(predictor, seqs, camera, kind: str, project_from=None, progress=True) -> StreamScores:
    """Table 2: first-frame prompts only, then propagation over the whole sequence.

    ``project_from``: for SAM2+Project (Table 4), the image masks are carried to the LiDAR points
    that project into them instead of predicted in 3D.
    """
    from tqdm import tqdm

    scores = StreamScores()
    for si, (seq, objs) in enumerate(tqdm(seqs, desc=f"semi {kind}", disable=not progress, leave=False)):
        state = predictor.init_state(seq, camera=camera)
        prompted = {}
        for obj in objs:
            mods = tuple(m for m in obj.first_modalities if m in predictor.modalities)
            if not mods:  # seen first only by a modality this model lacks: prompt where it can see it
                mods = predictor.modalities[:1]
            prompt_object(predictor, state, seq, obj, obj.first_frame, kind, mods, camera)
            prompted[obj.obj_id] = obj.first_frame
        for t, ids, out in predictor.propagate_in_video(state):
            fr = seq.frames[t]
            for row, oid in enumerate(ids):
                if t <= prompted[oid]:
                    continue  # DAVIS scores frames after the prompted one
                if "img" in out:
                    scores.add((si, oid), t, "img", out["img"][row].numpy() > 0, fr.instance_maps[camera] == oid)
                pts_pred = None
                if project_from is not None:
                    pts_pred = project_from(seq, t, camera, out["img"][row].numpy() > 0)
                elif "pts" in out:
                    pts_pred = out["pts"][row].numpy() > 0
                if pts_pred is not None:
                    scores.add((si, oid), t, "pts", pts_pred, fr.point_instance == oid)
    return scores


def project_image_mask(seq, t: int, camera: str, mask: np.ndarray) -> np.ndarray:
    """SAM2+Project: a LiDAR point is in the object if it projects into the image mask."""
    from .modeling.geometry import project

    fr, cam = seq.frames[t], seq.cameras[camera]
    uv, z = project(fr.points.astype(np.float64), cam.K, cam.camera_to_lidar)
    uv, z = np.asarray(uv), np.asarray(z)
    # integer pixel centres: pixel i covers [i - 0.5, i + 0.5)
    u, v = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
    ok = (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    out = np.zeros(len(fr.points), bool)
    out[ok] = mask[v[ok], u[ok]]
    return out


def run_semi(predictor, seqs, camera, kinds=PROMPTS, progress=True, project=False) -> list[dict]:
    rows = []
    for kind in kinds:
        s = semi_scores(predictor, seqs, camera, kind, project_from=project_image_mask if project else None,
                        progress=progress).summary()
        rows.append(dict(prompt=kind, prompt_modality="both", **{k: s[k] for k in KEYS}))
    return rows


def _refine_click(predictor, state, seq, obj: EvalObject, t: int, out, ids, camera: str):
    """One corrective click on frame t in the modality doing worse; returns the new outputs."""
    gts = truth(seq, t, camera, obj.obj_id)
    row = ids.index(obj.obj_id)
    scores = {m: iou(out[m][row].numpy() > 0, gts[m]) for m in predictor.modalities if gts[m].any()}
    if not scores:
        return ids, out
    worst = min(scores, key=scores.get)
    click = corrective_click(seq, t, worst, gts[worst], out[worst][row].numpy() > 0)
    if click is None:
        return ids, out
    _, ids, out = predictor.add_new_points_or_box(state, t, obj.obj_id, points=click[0], labels=click[1],
                                                  modality=worst, clear_old_points=False)
    return ids, out


def _frame_iou(seq, t, camera, oid, out, ids, modalities):
    """Mean IoU over the modalities the object is present in on frame t (None if absent)."""
    gts = truth(seq, t, camera, oid)
    row = ids.index(oid)
    vals = [iou(out[m][row].numpy() > 0, gts[m]) for m in modalities if gts[m].any()]
    return float(np.mean(vals)) if vals else None


def _score_track(scores, key, seq, camera, oid, outputs, prompted, first: int = 0):
    """Add one object's tracked frames (from ``first`` on, prompted frames left out) to ``scores``."""
    for t, (ids, out) in outputs.items():
        if t in prompted or t < first:
            continue
        fr = seq.frames[t]
        row = ids.index(oid)
        if "img" in out:
            scores.add(key, t, "img", out["img"][row].numpy() > 0, fr.instance_maps[camera] == oid)
        if "pts" in out:
            scores.add(key, t, "pts", out["pts"][row].numpy() > 0, fr.point_instance == oid)


def run_interactive(predictor, seqs, camera, mode: str, max_prompted: int = 4, threshold: float = 0.75,
                    progress=True) -> list[dict]:
    """Fig. 6: offline and online interactive stream segmentation.

    Both start with 3 clicks on each object's first frame. ``offline``: propagate, then prompt the
    frame with the lowest IoU (one corrective click in the worse modality, with 3 clicks' budget
    as on the first frame) and propagate again, until ``max_prompted`` frames are prompted.
    ``online``: propagate frame by frame and prompt any frame whose IoU falls below
    ``threshold``, until the budget is spent. Rows: the scores after k prompted frames
    (k = 1..max_prompted; unprompted frames only are scored, as DAVIS).

    The objects of a sequence are tracked together, as in ``semi``, and each gets its own prompts.
    Without the predictor's ``non_overlap`` an object's result depends only on its own prompts and
    memory, and this equals one object at a time (``test_interactive_objects_together_score_as_one_at_a_time``);
    with it (the default) objects tracked together do not share a pixel or a point.
    """
    from tqdm import tqdm

    per_k = {k: StreamScores() for k in range(1, max_prompted + 1)}
    for si, (seq, objs) in enumerate(tqdm(seqs, desc=mode, disable=not progress, leave=False)):
        if objs:
            _interactive_sequence(predictor, seq, objs, camera, mode, max_prompted, threshold, per_k, si)
    rows = []
    for k, sc in per_k.items():
        s = sc.summary()
        rows.append(dict(prompt="3-click", prompt_modality="both", prompted_frames=k, **{kk: s[kk] for kk in KEYS}))
    return rows


def _interactive_sequence(predictor, seq, objs, camera, mode, max_prompted, threshold, per_k, seq_key) -> None:
    """``run_interactive`` on one sequence: adds to ``per_k[k]`` (the scores after k prompted
    frames) under the keys (seq_key, obj_id)."""
    state = predictor.init_state(seq, camera=camera)
    first = {o.obj_id: o.first_frame for o in objs}

    def start():
        predictor.reset_state(state)
        for obj in objs:
            mods = tuple(m for m in obj.first_modalities if m in predictor.modalities) or predictor.modalities[:1]
            prompt_object(predictor, state, seq, obj, obj.first_frame, "3-click", mods, camera)
        return {o.obj_id: [o.first_frame] for o in objs}

    def score(k, outputs, prompted):
        for oid, frames in prompted.items():
            _score_track(per_k[k], (seq_key, oid), seq, camera, oid, outputs, set(frames), first[oid])

    if mode == "offline":
        prompted = start()
        for k in range(1, max_prompted + 1):
            outputs = {t: (ids, out) for t, ids, out in predictor.propagate_in_video(state)}
            score(k, outputs, prompted)
            if k == max_prompted:
                break
            for obj in objs:
                cand = {t: _frame_iou(seq, t, camera, obj.obj_id, o, i, predictor.modalities)
                        for t, (i, o) in outputs.items() if t > obj.first_frame and t not in prompted[obj.obj_id]}
                cand = {t: v for t, v in cand.items() if v is not None}
                if not cand:  # nothing left to prompt: its later rows repeat this one
                    continue
                t = min(cand, key=cand.get)
                i, o = outputs[t]
                for _ in range(3):
                    i, o = _refine_click(predictor, state, seq, obj, t, o, i, camera)
                prompted[obj.obj_id].append(t)
        return
    for k in range(1, max_prompted + 1):
        prompted, outputs = start(), {}
        for t, ids, out in predictor.propagate_in_video(state):
            for obj in objs:
                oid = obj.obj_id
                if t <= obj.first_frame or len(prompted[oid]) >= k:
                    continue
                v = _frame_iou(seq, t, camera, oid, out, ids, predictor.modalities)
                if v is not None and v < threshold:
                    for _ in range(3):
                        ids, out = _refine_click(predictor, state, seq, obj, t, out, ids, camera)
                    prompted[oid].append(t)
            outputs[t] = (ids, out)
        score(k, outputs, prompted)


def plot_interactive(rows_by_mode: dict[str, list[dict]], png: str | Path) -> None:
    """Fig. 6 as a PNG: mIoU of both modalities against the number of prompted frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(rows_by_mode), figsize=(5 * len(rows_by_mode), 3.5), squeeze=False)
    for ax, (mode, rows) in zip(axes[0], rows_by_mode.items()):
        k = [r["prompted_frames"] for r in rows]
        for key, label in (("image_miou", "image mIoU"), ("image_jf", "image J&F"), ("lidar_miou", "LiDAR mIoU")):
            if any(r[key] is not None for r in rows):
                ax.plot(k, [r[key] for r in rows], marker="o", label=label)
        ax.set(title=f"{mode} interactive", xlabel="prompted frames", ylabel="%", ylim=(0, 100))
        ax.legend()
    fig.tight_layout()
    Path(png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------------------------- tables


def _fmt(v, nd=1):
    return "-" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))


def markdown_table(protocol: str, rows: list[dict], variant: str) -> str:
    if protocol in ("offline", "online"):
        lines = ["| prompted frames | image mIoU | image J&F | image NMP | LiDAR mIoU | LiDAR NMP |", "|---|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| {r['prompted_frames']} | " + " | ".join(_fmt(r[k]) for k in KEYS) + " |")
        return "\n".join(lines)
    if protocol == "cross-modal":
        lines = ["| prompt modality | prompt | image mIoU (%) | LiDAR mIoU (%) | paper image | paper LiDAR |",
                 "|---|---|---|---|---|---|"]
        for r in rows:
            p = PAPER.get(("cross-modal", r["prompt"], r["prompt_modality"]), {})
            lines.append(f"| {r['prompt_modality']} | {r['prompt']} | {_fmt(r['image_miou'])} | {_fmt(r['lidar_miou'])}"
                         f" | {_fmt(p.get('image_miou'))} | {_fmt(p.get('lidar_miou'))} |")
        return "\n".join(lines)
    lines = [f"| {'variant' if protocol == 'variant' else 'prompt'} | image mIoU | image J&F | image NMP | LiDAR mIoU | LiDAR NMP |"
             " paper (mIoU img / J&F / NMP / mIoU LiDAR / NMP) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        key = ("variant", r.get("paper_key", r.get("variant", variant))) if protocol == "variant" else ("semi", r["prompt"])
        p = PAPER.get(key, {})
        name = r.get("variant", variant) if protocol == "variant" else r["prompt"]
        lines.append(f"| {name} | " + " | ".join(_fmt(r[k]) for k in KEYS) + " | "
                     + " / ".join(_fmt(p.get(k)) for k in KEYS) + " |")
    return "\n".join(lines)



# ---------------------------------------------------------------------------------- --all

VARIANTS_DIR = Path(__file__).parent / "checkpoints" / "variants"
VARIANT_CHECKPOINTS = {  # the ablation models --all takes, shipped next to the main checkpoint
    "camera-only": VARIANTS_DIR / "camera_only.pt",
    "lidar-only": VARIANTS_DIR / "lidar_only.pt",
    "nuscenes": VARIANTS_DIR / "nuscenes_finetuned.pt",
    "low-res": VARIANTS_DIR / "low_res.pt",
}
HOW_TO_TRAIN = {  # the section's note when an ablation model is missing
    "camera-only": "train --init the shipped model --variant camera-only",
    "lidar-only": "train --init the shipped model --variant lidar-only",
    "nuscenes": "train --init the shipped model --set split=train-nuscenes",
    "low-res": "train --init the shipped model --set image_size=192 --set voxel_size=0.35",
}


def _variant_path(key: str) -> Path | None:
    path = Path(VARIANT_CHECKPOINTS[key])
    return path if path.is_file() else None


def _missing(key: str, name: str | None = None) -> str:
    path = Path(VARIANT_CHECKPOINTS[key])
    root = Path(__file__).resolve().parent.parent
    shown = path.relative_to(root) if path.is_absolute() and path.is_relative_to(root) else path
    return f"{name or key}: no checkpoint at {shown} ({HOW_TO_TRAIN[key]})"


def _with_extras(pred, extras: Extras):
    """The same model and options as ``pred``, with ``extras`` instead of its own."""
    from .predictor import SAM4DPredictor

    return SAM4DPredictor(pred.model, device=pred.device, bank_cls=pred.bank_cls, non_overlap=pred.non_overlap,
                          extras=extras)


def extras_ablation(full, seqs, semi_mask_row: dict, cross_rows: list[dict], progress: bool = False) -> list[dict]:
    """The paper's predictor against itself with each extra on alone and with all of them on, on
    the first-frame mask (semi) and the one-click cross-modal rows. Same weights in every row.

    ``semi_mask_row`` and ``cross_rows`` are ``full``'s own rows, reused for the configuration
    that equals ``full``'s extras. Rows carry ``variant`` (``paper``, ``paper + NAME``,
    ``paper + all extras``), ``extras`` (the names on) and ``protocol`` (``semi``/``cross-modal``).
    """
    configs = [("paper", Extras())] + [(f"paper + {n}", Extras.from_names([n])) for n in Extras.names()]
    configs.append(("paper + all extras", Extras.from_names(Extras.names())))
    rows = []
    for name, ex in configs:
        if ex == full.extras:
            semi, cross = dict(semi_mask_row), [dict(r) for r in cross_rows if r["prompt"] == "1-click"]
        else:
            pred = _with_extras(full, ex)
            semi = run_semi(pred, seqs, CAMERA, ("mask",), progress=progress)[0]
            cross = run_cross_modal(pred, seqs, CAMERA, ("1-click",), progress=progress)
        tag = dict(variant=name, extras=ex.enabled())
        rows.append(dict(semi, protocol="semi", paper_key="sam4d", **tag))
        rows += [dict(r, protocol="cross-modal", **tag) for r in cross]
    return rows


def extras_table(rows: list[dict]) -> str:
    """``extras_ablation``'s rows as three markdown tables: first-frame mask, one image click,
    one LiDAR click."""
    parts = ["First-frame mask (semi-supervised; paper column: SAM4D's mask row of Table 2):\n\n"
             + markdown_table("variant", [r for r in rows if r["protocol"] == "semi"], "paper")]
    for pm, label in (("img", "one image click"), ("pts", "one LiDAR click")):
        sub = [r for r in rows if r["protocol"] == "cross-modal" and r["prompt_modality"] == pm]
        if sub:
            p = PAPER[("cross-modal", "1-click", pm)]
            parts.append(f"Cross-modal, {label} (Table 1; paper: image {_fmt(p['image_miou'])}, "
                         f"LiDAR {_fmt(p['lidar_miou'])}):\n\n" + markdown_table("variant", sub, "paper"))
    return "\n\n".join(parts)


def run_all(args) -> dict:
    """Every table of the paper at lite scale (Tables 1-6, Fig. 6), the memory-size ablation and the
    extras ablation -> one dict of sections.

    Each section: ``title``, ``paper`` (which table), ``rows`` (the JSON rows), ``table``
    (markdown), and ``note`` where a model was missing or stood in for another. The main tables
    use the predictor of ``--extras`` (the paper's when none are given).
    """
    from tqdm import tqdm

    full = _predictor(args, args.checkpoint, "sam4d")
    seqs = _selected(load_sequences(args.data, args.frames, args.max_sequences), args.max_objects)
    out = {"checkpoint": str(args.checkpoint or "shipped"), **_record(full, args),
           "data": f"--data {args.data or 'test'}", "num_sequences": len(seqs),
           "num_objects": sum(len(o) for _, o in seqs), "frames": args.frames, "sections": {},
           "machine": machine_info()}
    bar = tqdm(total=10, desc="evaluate --all")

    def add(key, title, paper, rows, protocol, note=None, table=None):
        out["sections"][key] = dict(title=title, paper=paper, rows=rows, note=note,
                                    table=table or markdown_table(protocol, rows, "sam4d"))
        bar.update(1)

    cross = run_cross_modal(full, seqs, CAMERA, progress=False)
    add("cross_modal", "Cross-modal prompting", "Table 1", cross, "cross-modal")
    semi = run_semi(full, seqs, CAMERA, PROMPTS, progress=False)
    add("semi", "Semi-supervised stream segmentation (first-frame prompts)", "Table 2", semi, "semi")
    interactive = {}
    for mode in ("offline", "online"):
        interactive[mode] = run_interactive(full, seqs, CAMERA, mode, max_prompted=MAX_PROMPTED, progress=False)
        add(mode, f"{mode.capitalize()} interactive stream segmentation", "Fig. 6", interactive[mode], mode)
    fig = Path(args.all) / "fig6_interactive.png"
    plot_interactive(interactive, fig)
    out["figures"] = {"fig6": fig.name}
    mask_row = next(r for r in semi if r["prompt"] == "mask")
    _ablations(args, full, seqs, mask_row, add)
    rows = extras_ablation(full, seqs, mask_row, cross)
    add("extras", "The predictor's extras, one at a time and all together", "Beyond the paper", rows, "variant",
        "same weights in every row; 'paper' is SAM4DPredictor(model), the others add "
        "SAM4DPredictor(model, extras=Extras(...)) with the named rules on (sam4d_lite/extras.py)",
        table=extras_table(rows))
    bar.close()
    out["findings"] = findings(out)
    return out


def _selected(raw: list, max_objects: int | None) -> list:
    """(sequence, its scored objects) pairs (``select_objects``)."""
    return [(s, select_objects(s, CAMERA, MIN_PIXELS, MIN_POINTS, max_objects)) for s in raw]


class PromptedOnlyBank(MemoryBank):
    """The memory-size ablation's bank: the prompted frames alone (M), no unprompted frame (N = 0)."""

    def select(self, frame_idx: int, reverse: bool = False) -> list:
        return [e for e in super().select(frame_idx, reverse) if e.is_prompted]


def _ablations(args, full, seqs: list, mask_row: dict, add) -> None:
    """Tables 3-6 and the memory size, each on the first-frame mask of the semi-supervised protocol."""

    def semi_mask(pred, on, variant, **kw):
        return dict(run_semi(pred, on, CAMERA, ("mask",), progress=False, **kw)[0], variant=variant)

    # Table 4: input modality.
    rows, notes, single = [dict(mask_row, variant="sam4d")], [], {}
    for v in ("camera-only", "lidar-only"):
        path = _variant_path(v)
        if path is None:
            notes.append(_missing(v))
            continue
        single[v] = pred = _predictor(args, str(path), v)
        rows.append(semi_mask(pred, seqs, v))
    proj_pred = single.get("camera-only", full)
    if proj_pred is full:
        notes.append("sam2-project: no camera-only model, so the full model's image masks are projected")
    rows.insert(0, dict(semi_mask(proj_pred, seqs, "sam2-project", project=True), lidar_nmp=None))
    add("modality", "Input modality (first-frame mask)", "Table 4", rows, "variant", "; ".join(notes) or None)

    # Table 3: generalisation to the nuscenes-like preset.
    nus = _selected(load_sequences("test-nuscenes", args.frames, args.max_sequences, progress=False),
                    args.max_objects)
    rows, path, note = [semi_mask(full, nus, "zero-shot")], _variant_path("nuscenes"), None
    if path is not None:
        rows.append(semi_mask(_predictor(args, str(path), "sam4d"), nus, "fine-tuned"))
    else:
        note = _missing("nuscenes", "fine-tuned")
    add("generalization", "Generalisation to the nuscenes-like preset (first-frame mask)", "Table 3", rows,
        "variant", note)

    # Table 5: input resolution.
    def res_label(pred) -> str:
        return f"{pred.model.config.image_size}px / {pred.model.config.voxel_size} m"

    rows, path, note = [dict(mask_row, variant=res_label(full), paper_key="high-res")], _variant_path("low-res"), None
    if path is not None:
        lo = _predictor(args, str(path), "sam4d")
        rows.insert(0, dict(semi_mask(lo, seqs, res_label(lo)), paper_key="low-res"))
    else:
        note = _missing("low-res", "low resolution")
    add("resolution", "Input resolution (first-frame mask)", "Table 5", rows, "variant", note)

    # Table 6: ego-motion in memory attention (Eq. 8), the same weights switched at test time.
    no_ego = _predictor(args, args.checkpoint, "no-ego")
    rows = [semi_mask(no_ego, seqs, "no-ego"), dict(mask_row, variant="sam4d")]
    add("ego_motion", "Ego-motion in memory attention (first-frame mask)", "Table 6", rows, "variant",
        "same weights in both rows; 'no-ego' leaves the memory's positions (Eq. 8) where they were recorded")

    # Memory size (Sec. 4.2's N unprompted + M prompted frames): the prompted frames alone.
    cfg = full.model.config
    prompted = SAM4DPredictor(full.model, device=full.device, bank_cls=PromptedOnlyBank, non_overlap=full.non_overlap,
                              extras=full.extras)
    rows = [semi_mask(prompted, seqs, f"N=0, M={cfg.max_prompted}"),
            dict(mask_row, variant=f"N={cfg.max_unprompted}, M={cfg.max_prompted}")]
    add("memory_size", "Memory size (first-frame mask)", "Sec. 4.2", rows, "variant",
        "same weights in both rows; N=0 keeps only the prompted frames' memory")


def _row(out, section, variant=None, prompt=None, modality=None):
    for r in out["sections"].get(section, {}).get("rows", []):
        if (variant is None or r.get("variant") == variant) and (prompt is None or r.get("prompt") == prompt) \
                and (modality is None or r.get("prompt_modality") == modality):
            return r
    return None


def findings(out) -> list[dict]:
    """The paper's claims and DESIGN.md's targets, each checked against the numbers: claim,
    ours (text), holds (True / False / None when a model is missing)."""
    res = []

    def check(claim, ok, ours):
        res.append(dict(claim=claim, holds=ok, ours=ours))

    def get(r, k):
        return None if r is None else r.get(k)

    semi_mask = _row(out, "semi", prompt="mask")
    a, b = get(semi_mask, "image_miou"), get(semi_mask, "lidar_miou")
    check("target: semi-supervised (first-frame mask) image mIoU >= 70 and LiDAR mIoU >= 60",
          None if a is None or b is None else (a >= 70 and b >= 60), f"image {_fmt(a)}, LiDAR {_fmt(b)}")
    c1 = get(_row(out, "cross_modal", prompt="1-click", modality="img"), "lidar_miou")
    check("target: one image click gives LiDAR mIoU >= 45", None if c1 is None else c1 >= 45, f"LiDAR {_fmt(c1)}")
    c2 = get(_row(out, "cross_modal", prompt="1-click", modality="pts"), "image_miou")
    check("target: one LiDAR click gives image mIoU >= 50", None if c2 is None else c2 >= 50, f"image {_fmt(c2)}")
    semi = out["sections"].get("semi", {}).get("rows", [])
    if semi:
        def total(r):
            return (r["image_miou"] or 0) + (r["lidar_miou"] or 0)

        best = max(semi, key=total)
        others = [total(r) for r in semi if r["prompt"] != "mask"]
        mask_row = next((r for r in semi if r["prompt"] == "mask"), None)
        # best by at least the tables' rounding: a tie (every row 0, say) is not a best prompt
        check("Table 2: a mask prompt is the best first-frame prompt",
              mask_row is not None and all(total(mask_row) >= o + 0.1 for o in others),
              f"best: {best['prompt']} (image {_fmt(best['image_miou'])}, LiDAR {_fmt(best['lidar_miou'])})")
    for mode in ("offline", "online"):
        rows = out["sections"].get(mode, {}).get("rows", [])
        if len(rows) > 1:
            first, last = rows[0], rows[-1]
            gain = (last["image_miou"] or 0) - (first["image_miou"] or 0) + (last["lidar_miou"] or 0) - (first["lidar_miou"] or 0)
            check(f"Fig. 6: more prompted frames raise mIoU ({mode})", gain >= 0.1,  # the tables' rounding
                  f"image {_fmt(first['image_miou'])} -> {_fmt(last['image_miou'])}, "
                  f"LiDAR {_fmt(first['lidar_miou'])} -> {_fmt(last['lidar_miou'])} over {len(rows)} prompted frames")
    _ablation_findings(out, check, get)
    return res


def _ablation_findings(out, check, get) -> None:
    """``findings`` of Tables 3-6 and the memory size."""
    full = _row(out, "modality", variant="sam4d")
    cam, lid, proj = (_row(out, "modality", variant=v) for v in ("camera-only", "lidar-only", "sam2-project"))
    def beats(a, b):
        return None if a is None or b is None else a > b

    check("Table 4: the full model beats camera-only on image mIoU", beats(get(full, "image_miou"), get(cam, "image_miou")),
          "no camera-only model" if cam is None else f"{_fmt(get(full, 'image_miou'))} vs {_fmt(get(cam, 'image_miou'))}")
    check("Table 4: the full model beats LiDAR-only on LiDAR mIoU", beats(get(full, "lidar_miou"), get(lid, "lidar_miou")),
          "no LiDAR-only model" if lid is None else f"{_fmt(get(full, 'lidar_miou'))} vs {_fmt(get(lid, 'lidar_miou'))}")
    if proj is not None and get(full, "lidar_miou") is not None and get(proj, "lidar_miou") is not None:
        d = get(full, "lidar_miou") - get(proj, "lidar_miou")
        check("Table 4: the full model beats SAM2+Project on LiDAR mIoU by >= 15 points", d >= 15,
              f"{_fmt(get(full, 'lidar_miou'))} vs {_fmt(get(proj, 'lidar_miou'))} ({d:+.1f})")
    zs, ft = _row(out, "generalization", variant="zero-shot"), _row(out, "generalization", variant="fine-tuned")
    check("Table 3: fine-tuning on the new domain beats zero-shot",
          None if ft is None else (get(ft, "image_miou") or 0) + (get(ft, "lidar_miou") or 0)
          > (get(zs, "image_miou") or 0) + (get(zs, "lidar_miou") or 0),
          "no fine-tuned model" if ft is None else
          f"zero-shot {_fmt(get(zs, 'image_miou'))} / {_fmt(get(zs, 'lidar_miou'))}, "
          f"fine-tuned {_fmt(get(ft, 'image_miou'))} / {_fmt(get(ft, 'lidar_miou'))} (image / LiDAR mIoU)")
    res_rows = out["sections"].get("resolution", {}).get("rows", [])
    if len(res_rows) > 1:
        lo, hi = res_rows[0], res_rows[-1]
        check("Table 5: the higher input resolution is better",
              (hi["image_miou"] or 0) + (hi["lidar_miou"] or 0) > (lo["image_miou"] or 0) + (lo["lidar_miou"] or 0),
              f"{lo['variant']}: {_fmt(lo['image_miou'])} / {_fmt(lo['lidar_miou'])}, "
              f"{hi['variant']}: {_fmt(hi['image_miou'])} / {_fmt(hi['lidar_miou'])}")
    ne, eg = _row(out, "ego_motion", variant="no-ego"), _row(out, "ego_motion", variant="sam4d")
    if ne is not None and eg is not None and ne["lidar_nmp"] is not None:
        cut = 1 - eg["lidar_nmp"] / max(ne["lidar_nmp"], 1)
        check("Table 6: ego-motion cuts LiDAR NMP by >= 15%", cut >= 0.15,
              f"NMP {ne['lidar_nmp']} -> {eg['lidar_nmp']} ({100 * cut:.0f}% fewer); "
              f"LiDAR mIoU {_fmt(ne['lidar_miou'])} -> {_fmt(eg['lidar_miou'])}")
    mem = out["sections"].get("memory_size", {}).get("rows", [])
    if len(mem) == 2:
        small, big = mem
        d = ((big["image_miou"] or 0) + (big["lidar_miou"] or 0) - (small["image_miou"] or 0)
             - (small["lidar_miou"] or 0)) / 2
        check("target: a memory of the prompted frames alone is worse than N + M frames by >= 3 mIoU points",
              d >= 3, f"{small['variant']}: {_fmt(small['image_miou'])} / {_fmt(small['lidar_miou'])}, "
              f"{big['variant']}: {_fmt(big['image_miou'])} / {_fmt(big['lidar_miou'])} "
              f"(image / LiDAR mIoU, mean gain {d:+.1f})")


def write_results_md(out: dict, path: str | Path) -> Path:
    """``docs/RESULTS.md`` from ``run_all``'s output: every table, the figure, the findings."""
    path = Path(path)
    mark = {True: "holds", False: "does not hold", None: "not measured"}
    L = ["# Results: the paper's tables at lite scale", "",
         "Generated by `python -m sam4d_lite.evaluate --all` (do not edit by hand) from the checkpoint "
         f"`{out['checkpoint']}`, on {out['num_objects']} objects in {out['num_sequences']} sequences of "
         f"{out['frames']} frames ({out.get('data', 'test split')}; Table 3 on the test-nuscenes split), with "
         + (f"the predictor plus the extras {', '.join(out['extras'])}" if out.get("extras")
            else "the paper's predictor (no extras)") + ". LiDAR is scored "
         + "on every point of the scan. "
         + "The paper's figures are on "
         "Waymo-4DSeg with a model 100x larger trained for 44k steps on GPUs; ours are a 2-core-CPU model on "
         "synthetic streets, so compare directions and gaps, not absolute numbers.", "",
         "## What holds and what does not", "", "| claim | ours | |", "|---|---|---|"]
    for f in out["findings"]:
        L.append(f"| {f['claim']} | {f['ours']} | **{mark[f['holds']]}** |")
    for s in out["sections"].values():
        L += ["", f"## {s['paper']}: {s['title']}", "", s["table"]]
        if s.get("note"):
            L += ["", f"*{s['note']}*"]
        if s["paper"] == "Fig. 6" and s["title"].startswith("Online"):
            L += ["", f"![Fig. 6]({out['figures']['fig6']})"]
    L += ["", "## Reading", "", out.get("reading", "").strip() or "-", ""]
    tmp = path.with_suffix(".md.tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp.write_text("\n".join(L))
    tmp.replace(path)
    return path


READING = """\
- The shipped checkpoint tracks in the image from memory alone, a little (the first-frame mask
  row), and its tracked LiDAR masks stay nearly empty. It does not segment from a click or a box:
  the rows of those prompts are near 0 on their own frame (Table 1) and so over the stream. A
  mask prompt is segmented, and tracked from there. `bench/decoder_diagnostics.py` measures how far
  the memory reaches (`memory_only`, `memory_attention`, `dense_prompt_identity`).
- The predictor is the paper's unless the run names extras: a prompted frame is decoded from its
  prompt, a tracked frame from the memory-conditioned tokens alone (memory-only tracking, as SAM2's
  video predictor), and the decoder's masks are returned, the image's upsampled bilinearly, with
  SAM2's non-overlap constraint between objects tracked together.
- The extras section scores the same weights with each of the kit's additions on alone and with
  all of them on (`extras.py`), on the first-frame mask row and the one-click cross-modal rows. An
  extra acts only where its rule applies: `guided_upsampling` changes the returned image masks,
  `lift_clicks` only image clicks (so not the first-frame mask row), `memory_non_overlap` only
  objects tracked together (so not the cross-modal rows, which prompt one object at a time).
- The ablation models (camera-only, LiDAR-only, fine-tuned, low resolution) are not trained from
  scratch as the paper's are: each starts from the full model's weights (`train --init`) and trains
  further in its own setting, so it has seen more steps than the full model.
- The synthetic streets are cleaner than Waymo: exact calibration, no motion blur or rolling
  shutter, true labels instead of pseudo-labels. The object count is small, so a few points
  between rows are within the noise of the run.
- LiDAR is scored on every point of the scan, including points beyond the model's +-40 m voxel
  grid, which the model cannot segment.
"""

# ---------------------------------------------------------------------------------- CLI


def load_sequences(data: str | None, frames: int, max_sequences: int | None, progress: bool = True):
    """``--data``: a sequence folder, a folder of them, or a split's name (generated; None: test)."""
    from data_synth import SceneConfig, generate_sequence, load_sequence
    from data_synth.splits import SPLITS, get_split

    if data and not (data in SPLITS and not Path(data).exists()):
        root = Path(data)
        if not root.exists():
            raise ValueError(f"--data {data}: no such folder, and not a split ({', '.join(SPLITS)})")
        dirs = [root] if (root / "meta.json").is_file() else sorted(p for p in root.iterdir() if (p / "meta.json").is_file())
        if not dirs:
            raise ValueError(f"--data {data}: no sequence folders (with meta.json) found")
        dirs = dirs[:max_sequences] if max_sequences else dirs
        return [load_sequence(d) for d in dirs]
    sp = get_split(data or "test")
    from tqdm import tqdm

    return [generate_sequence(SceneConfig.from_preset(sp.preset, seed=s, num_frames=frames))
            for s in tqdm(sp.seeds[: max_sequences or 8], desc=f"generating {sp.name} split", disable=not progress)]


def build_predictor(checkpoint: str | None, variant: str, device: str, extras: Extras | None = None,
                    non_overlap: bool = True):
    """The predictor of a checkpoint (the shipped one when None) and variant: the paper's
    ``SAM4DPredictor`` with ``extras`` (None: none). ``no-ego`` is the same weights with the
    ego-motion of memory attention (Eq. 8) switched off."""
    from .checkpoint import config_from_dict, load_checkpoint
    from .modeling.model import SAM4DLite
    from .predictor import DEFAULT_CHECKPOINT, SAM4DPredictor

    ckpt = load_checkpoint(checkpoint or DEFAULT_CHECKPOINT)
    cfg = config_from_dict(ckpt["config"])
    if variant == "no-ego":  # Table 6's ablation at test time
        cfg.use_ego_motion = False
    model = SAM4DLite(cfg)
    model.load_state_dict(ckpt["model"])
    return SAM4DPredictor(model, device=device, non_overlap=non_overlap, extras=extras)


def checkpoint_sha256(checkpoint: str | Path | None = None) -> str:
    """SHA-256 (hex) of a checkpoint file, the shipped one when None."""
    from .predictor import DEFAULT_CHECKPOINT

    h = hashlib.sha256()
    with open(checkpoint or DEFAULT_CHECKPOINT, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _predictor(args, checkpoint: str | None, variant: str):
    """``build_predictor`` with the command line's device and extras."""
    return build_predictor(checkpoint, variant, args.device, extras=args.extras)


def _record(predictor, args) -> dict:
    """What the JSON records of the run's main predictor beside its rows."""
    return {"predictor": predictor.options(), "extras": predictor.extras.enabled(),
            "checkpoint_sha256": checkpoint_sha256(args.checkpoint), "lidar_scope": "sensor"}


def evaluate(args) -> dict:
    torch.set_num_threads(max(1, torch.get_num_threads()))
    seqs_raw = load_sequences(args.data, args.frames, args.max_sequences)
    predictor = _predictor(args, args.checkpoint, args.variant)
    seqs = [(s, select_objects(s, CAMERA, MIN_PIXELS, MIN_POINTS, args.max_objects)) for s in seqs_raw]
    n_obj = sum(len(o) for _, o in seqs)
    kinds = args.prompts or (("1-click", "3-click", "box") if args.protocol == "cross-modal" else PROMPTS)
    if args.protocol == "cross-modal":
        rows = run_cross_modal(predictor, seqs, CAMERA, kinds, progress=True)
    elif args.protocol == "semi":
        rows = run_semi(predictor, seqs, CAMERA, kinds, progress=True,
                        project=args.variant == "sam2-project")
    else:
        rows = run_interactive(predictor, seqs, CAMERA, args.protocol, max_prompted=MAX_PROMPTED,
                               progress=True)
        if args.json:
            plot_interactive({args.protocol: rows}, Path(args.json).with_suffix(".png"))
    for r in rows:
        r["variant"] = args.variant
    return {"protocol": args.protocol, "variant": args.variant, "checkpoint": str(args.checkpoint or "shipped"),
            **_record(predictor, args), "num_sequences": len(seqs), "num_objects": n_obj, "rows": rows,
            "machine": machine_info()}


def _extras_arg(text: str) -> Extras:
    """``--extras a,b`` -> ``Extras``; an unknown name is an argparse error naming the valid ones."""
    try:
        return Extras.from_names(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sam4d_lite.evaluate", description=__doc__.split("\n")[0])
    p.add_argument("--data", help="a sequence folder, a folder of them, or a split to generate (default: test)")
    p.add_argument("--frames", type=int, default=30, help="frames per generated sequence")
    p.add_argument("--max-sequences", type=int, default=None)
    p.add_argument("--max-objects", type=int, default=None, help="per sequence")
    p.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    p.add_argument("--protocol", default="semi", choices=["cross-modal", "semi", "offline", "online"])
    p.add_argument("--variant", default="sam4d", choices=["sam4d", "camera-only", "lidar-only", "no-ego", "sam2-project"])
    p.add_argument("--prompts", nargs="+", choices=PROMPTS, default=None)
    p.add_argument("--extras", type=_extras_arg, default=Extras(), metavar="NAME[,NAME]",
                   help=f"turn the predictor's extras on ({', '.join(Extras.names())}; default: none, the paper's)")
    p.add_argument("--json", help="write every figure here (offline/online: Fig. 6 beside it, as .png)")
    p.add_argument("--all", nargs="?", const="docs", default=None, metavar="DIR",
                   help="run every table (1-6, Fig. 6, the extras) and write RESULTS.md, results.json and the "
                        "figure to DIR (default docs); the ablation models are taken from "
                        f"{VARIANTS_DIR.parent.name}/{VARIANTS_DIR.name}/")
    p.add_argument("--device", default="cpu")
    a = p.parse_args(argv)
    from .checkpoint import config_from_dict, load_checkpoint
    from .predictor import DEFAULT_CHECKPOINT
    from .utils import one_line_errors

    # Bad input (a folder, a sequence, a checkpoint) ends in one line, before anything is written.
    with one_line_errors(p.prog):
        ckpt = a.checkpoint or DEFAULT_CHECKPOINT
        mods = config_from_dict(load_checkpoint(ckpt)["config"], source=ckpt).modalities
        # SAM2 + Project takes the image masks of a camera-only or a full model; --all, the full one.
        fits = {"camera-only": [("img",)], "lidar-only": [("pts",)], "sam2-project": [("img",), ("img", "pts")]}
        fits = [("img", "pts")] if a.all is not None else fits.get(a.variant, [("img", "pts")])
        if tuple(mods) not in fits:
            what = "--all" if a.all is not None else f"--variant {a.variant}"
            raise ValueError(f"--checkpoint {ckpt}: a model of modalities {list(mods)}; {what} needs "
                             + " or ".join(str(list(m)) for m in fits))
        if a.all is not None:
            res = run_all(a)
            res["reading"] = READING
            for s in res["sections"].values():
                print(f"\n{s['paper']}: {s['title']}\n\n{s['table']}")
            print("\n" + "\n".join(f"- {f['claim']}: {f['ours']} -> {f['holds']}" for f in res["findings"]))
            md = write_results_md(res, Path(a.all) / "RESULTS.md")
            js = Path(a.json) if a.json else Path(a.all) / "results.json"
            js.parent.mkdir(parents=True, exist_ok=True)
            js.write_text(json.dumps(res, indent=2))
            print(f"\nwrote {md} and {js}")
            return 0
        res = evaluate(a)
        ex = f", extras {', '.join(res['extras'])}" if res["extras"] else ""
        print(f"\n{a.protocol} — variant {a.variant}{ex}, {res['num_objects']} objects in {res['num_sequences']} "
              "sequences\n")
        print(markdown_table(a.protocol, res["rows"], a.variant))
        if a.json:
            Path(a.json).parent.mkdir(parents=True, exist_ok=True)
            Path(a.json).write_text(json.dumps(res, indent=2))
        return 0


if __name__ == "__main__":
    sys.exit(main())
