"""08 · Evaluation: the paper's protocols and tables at lite scale (paper Sec. 6, Tables 1, 2, 4, 6).

SAM4D is scored by simulating a user (supp. C.1): objects seen by both the camera and the LiDAR
are prompted, and the masks are compared with the truth.

- Cross-modal (Table 1): a prompt in *one* modality on one frame; mIoU in both, on that frame.
- Semi-supervised (Table 2): prompts on the first frame only (1/3/5 clicks, a box or the mask),
  then propagation over the whole sequence; mIoU and NMP in both modalities, J&F for the image.
- Ablations (Tables 4, 6): the same protocol with ego-motion off, or with "SAM2 + Project" (image
  masks carried to the LiDAR points that project into them instead of predicted in 3D).

Metrics (`sam4d_lite.metrics`): mIoU per object over the frames it is present, then over objects;
J&F = (mean IoU + mean boundary F) / 2 as DAVIS 2017 defines it; NMP counts (object, frame) pairs
present in the truth whose prediction has IoU < 0.01. All of this is one command on any folder:
`python -m sam4d_lite.evaluate --data DIR --protocol semi --json out.json`.

    python notebooks/08_evaluation.py [--quick] [--checkpoint CKPT] [--save F | --serve | --connect]

With no Rerun flag the recording goes to out/notebooks/08_evaluation.rrd (headless machines): open
it with `rerun out/notebooks/08_evaluation.rrd`.
"""

# %% Setup: the model and held-out sequences of the test split (quick: one short sequence).
import time

import numpy as np
import rerun as rr

from data_synth import SceneConfig, generate_sequence
from data_synth.splits import split_seeds
from sam4d_lite import notebook as nb
from sam4d_lite.evaluate import (
    KEYS,
    PROMPTS,
    markdown_table,
    run_cross_modal,
    run_semi,
    select_objects,
    semi_scores,
)
from sam4d_lite.exercises import check
from sam4d_lite.metrics import boundary_f, boundary_map, boundary_tolerance, iou

args = nb.start("08_evaluation", __doc__)
NUM_SEQ, NUM_FRAMES, MAX_OBJ = (1, 5, 2) if args.quick else (3, 20, 6)
predictor, trained = nb.load_predictor(args.checkpoint)
raw = [generate_sequence(SceneConfig(seed=s, num_frames=NUM_FRAMES)) for s in split_seeds("test")[:NUM_SEQ]]

# %% Which objects. Supp. C.1: an object is evaluated when it is seen in at least one frame by the
# FRONT camera (>= 100 pixels) and by the LiDAR (>= 20 points); the ground classes (road, markings,
# sidewalk, curb, terrain) are left out. Each object is prompted where it first appears (Table 2)
# or on the frame where it is largest in the image (Table 1).
nb.section("the objects")
THINGS = ("car", "pedestrian", "cyclist", "traffic_cone", "pole")


def things_first(s, objs):
    """select_objects keeps instance-id order (static stuff first); we show things first, to keep it short."""
    return sorted(objs, key=lambda o: s.class_name(s.instance(o.obj_id).class_id) not in THINGS)[:MAX_OBJ]


seqs = [(s, things_first(s, select_objects(s, "FRONT"))) for s in raw]
nb.print_table(
    [
        {
            "sequence": i,
            "object": o.obj_id,
            "class": s.class_name(s.instance(o.obj_id).class_id),
            "first frame": o.first_frame,
            "seen first in": "+".join(o.first_modalities),
            "best frame": o.best_frame,
        }
        for i, (s, objs) in enumerate(seqs)
        for o in objs
    ]
)
print(f"{sum(len(o) for _, o in seqs)} objects in {len(seqs)} sequences of {NUM_FRAMES} frames")

# %% Table 1: cross-modal prompting. A click (or 3 clicks, or a box) in one modality; scored in
# both modalities on the prompted frame. The paper's Waymo figures sit beside ours.
nb.section("Table 1: cross-modal")
t0 = time.perf_counter()
kinds = ("1-click",) if args.quick else ("1-click", "3-click", "box")
rows_cross = run_cross_modal(predictor, seqs, "FRONT", kinds=kinds, progress=False)
print(markdown_table("cross-modal", rows_cross, "sam4d"))
print(f"({time.perf_counter() - t0:.1f} s)")

# %% Table 2: semi-supervised segmentation. Prompts on the first frame each object appears, then
# propagation; the prompted frames are not scored (DAVIS's rule).
nb.section("Table 2: semi-supervised")
t0 = time.perf_counter()
kinds = ("mask",) if args.quick else PROMPTS
rows_semi = run_semi(predictor, seqs, "FRONT", kinds=kinds, progress=False)
print(markdown_table("semi", rows_semi, "sam4d"))
print(f"({time.perf_counter() - t0:.1f} s)")

# %% Inside the numbers. `semi_scores` returns the `StreamScores` that the table summarises: per
# object, the mIoU over its frames, J (mean IoU over *all* its frames, absent ones count 1 if
# nothing is predicted), F (boundary F, same frames) and its NMP count.
scores = semi_scores(predictor, seqs, "FRONT", "mask", progress=False)
per = scores.per_object()
nb.print_table(
    [
        {
            "object": f"seq {k[0]} / {k[1]}",
            "image mIoU": r["miou"],
            "J": r["j"],
            "F": r["f"],
            "image NMP": r["nmp"],
            "LiDAR mIoU": per["pts"].get(k, {}).get("miou"),
            "LiDAR NMP": per["pts"].get(k, {}).get("nmp"),
            "frames": r["frames"],
        }
        for k, r in per["img"].items()
    ],
    fmt=".2f",
)

# %% Ablations at test time (Tables 4 and 6). "no-ego": the same weights with Eq. 8's ego-motion
# switched off. "sam2-project": the image masks projected onto the LiDAR points (what SAM2 plus a
# calibration would give); SAM4D's own LiDAR head should beat it. (camera-only and lidar-only need
# their own trained checkpoints: `python -m sam4d_lite.train --variant camera-only`.)
nb.section("Tables 4 and 6: variants")
variants = []
for name in ("sam4d", "no-ego", "sam2-project"):
    if name == "sam4d" and "mask" in [r["prompt"] for r in rows_semi]:  # already run for Table 2
        variants.append({**next(r for r in rows_semi if r["prompt"] == "mask"), "variant": name})
        continue
    predictor.model.config.use_ego_motion = name != "no-ego"
    row = run_semi(predictor, seqs, "FRONT", kinds=("mask",), progress=False, project=name == "sam2-project")[
        0
    ]
    variants.append({**row, "variant": name})
predictor.model.config.use_ego_motion = True
print(markdown_table("variant", variants, "sam4d"))
for r in variants:
    rr.log(f"tables/variants/{r['variant']}", rr.TextDocument(str({k: r[k] for k in KEYS})), static=True)
if not trained:
    print("(untrained model: every number above is chance level)")

# %% Boundary F, by hand. J is the IoU; F asks whether the *outline* is right, within a tolerance of
# ceil(0.008 x image diagonal) pixels (DAVIS's bound_th; 3 px for a 256x256 image). Shift a true
# car mask by a few pixels: IoU drops smoothly, F stays at 1 within the tolerance and falls beyond
# it. Without the tolerance (bound_th = 0) a one-pixel shift already looks like a failure.
nb.section("boundary F")
s0, objs0 = seqs[0]
fr = s0.frames[objs0[0].best_frame]  # the first object (a thing when there is one), where it is largest
gt = fr.instance_maps["FRONT"] == objs0[0].obj_id


def shift_right(mask, k):
    """The mask moved k pixels to the right (no wrap-around)."""
    out = np.zeros_like(mask)
    out[:, k:] = mask[:, : mask.shape[1] - k]
    return out


print(f"tolerance for a {gt.shape[1]}x{gt.shape[0]} image: {boundary_tolerance(gt.shape)} px")
rows = []
for shift in (0, 1, 2, 3, 5, 8):
    pred = shift_right(gt, shift)
    rows.append(
        {
            "shift px": shift,
            "IoU (J)": iou(pred, gt),
            "boundary F": boundary_f(pred, gt),
            "F without tolerance": boundary_f(pred, gt, bound_th=0.0),
        }
    )
nb.print_table(rows, fmt=".3f")
plt = nb.matplotlib()
fig, ax = plt.subplots(1, 2, figsize=(8, 4))
ax[0].imshow(fr.images["FRONT"])
ax[0].imshow(np.ma.masked_where(~gt, gt), alpha=0.5, cmap="autumn")
ax[0].set_title("the true mask")
b_gt, b_pred = boundary_map(gt), boundary_map(shift_right(gt, 3))
ax[1].imshow(np.stack([b_pred, b_gt, np.zeros_like(b_gt)], -1).astype(float))
ax[1].set_title("boundaries: truth (green), shifted by 3 px (red)")
for a in ax:
    a.axis("off")
nb.figure(fig, "boundary_f")

# %% At full scale, from the shell (any folder of sequences, or a named split generated on the fly):
nb.section("the evaluate command")
for protocol in ("cross-modal", "semi"):
    print(f"python -m sam4d_lite.evaluate --data test --protocol {protocol} --json out/{protocol}.json")
print("python -m sam4d_lite.evaluate --data test --protocol semi --variant no-ego --json out/no_ego.json")

# %% Exercise 1: the boundary map. Complete `my_boundary_map(mask)`: a pixel is on the boundary when
# it differs from its right, bottom or bottom-right neighbour (where that neighbour exists), as
# DAVIS's seg2bmap. Checked against `sam4d_lite.metrics.boundary_map`.
nb.section("exercises")


def my_boundary_map(mask):
    raise NotImplementedError


check("boundary_map", my_boundary_map)

# %% Exercise 2: the boundary F-measure. Complete `my_boundary_f(pred, gt)`: boundaries of both
# masks; a predicted boundary pixel is matched when a true one lies within r = ceil(0.008 x diagonal)
# pixels (dilate the true boundary with a disk of radius r: `sam4d_lite.metrics.disk(r)` and
# cv2.dilate), and the other way round; precision, recall, F = 2PR / (P + R). Both boundaries empty:
# F = 1; exactly one empty: F = 0.


def my_boundary_f(pred, gt):
    raise NotImplementedError


check("boundary_f", my_boundary_f)

nb.finish(args)
