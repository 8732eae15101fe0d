"""07 · Training on a CPU: simulated prompts, a short run, the curves (paper Sec. 4.5, supp. A.2).

SAM4D is trained like SAM2, by *simulating* an interactive user: on each 8-frame clip the first
frame gets a prompt per object (its true mask with probability 0.5, a click 0.25, a box 0.25, in
one modality), sometimes a second frame gets corrective clicks, and the model tracks the rest
from memory. Losses: focal x20 + dice on masks (only the best of several candidates), L1 on the
predicted IoU, cross-entropy on the object score; a modality where the object is absent only
learns "absent". `sam4d_lite/train.py` does this on a 2-core CPU, by named recipes: the shipped
checkpoint came from `python -m sam4d_lite.train --recipe lite-v3`, the run below is the
`classroom` recipe.

    python notebooks/07_training.py [--quick] [--save F | --serve | --connect]

With no Rerun flag the recording goes to out/notebooks/07_training.rrd (headless machines): open
it with `rerun out/notebooks/07_training.rrd`.
"""

# %% Setup: a small training sequence (a train-split seed), saved as a folder like any data set.
import csv
import json
import time

import numpy as np
import rerun as rr
import torch

from data_synth import SceneConfig, generate_sequence, save_sequence
from data_synth.splits import split_seeds
from sam4d_lite import notebook as nb
from sam4d_lite import train as T
from sam4d_lite.data import ClipDataset
from sam4d_lite.exercises import check
from sam4d_lite.predictor import DEFAULT_CHECKPOINT

args = nb.start("07_training", __doc__)
seq = generate_sequence(
    SceneConfig(
        seed=split_seeds("train")[0],
        num_frames=4 if args.quick else 12,
        lidar_columns=512 if args.quick else 1024,
    )
)
seq_dir = args.out / "07_training_data" / "seq"
save_sequence(seq, seq_dir)
print(f"training sequence: {seq.num_frames} frames, saved to {seq_dir}")
plt = nb.matplotlib()

# %% A training clip. `ClipDataset` cuts clips of consecutive frames, picks up to `max_objects`
# targets (present in both modalities with probability 0.5, camera only 0.25, LiDAR only 0.25, so
# the model learns that an object can be missing from one stream) and augments the whole clip
# consistently: a LiDAR rotation about z and flips move the poses and the camera extrinsic with
# the points, a mirror flips the image too. Image masks are given at the model's resolution S x S.
# Two thresholds: `min_pixels` / `min_points` make an object a target on the first frame (large
# enough to be prompted there), `visible_pixels` / `visible_points` make it present on a frame (its
# masks are supervised, its object score should say "here"), so a far car is learnt as present.
nb.section("a training clip")
S_VIEW = 128  # the lite model's view of a clip, for the pictures (the run below uses S = 64)
ds = ClipDataset([seq], clip_len=3, max_objects=3, image_size=S_VIEW, min_pixels=100, min_points=20,
                 visible_pixels=16, visible_points=5)
rng = np.random.default_rng(0)
clips = [ds.sample(rng) for _ in range(4)]  # keep the clip with the largest target, for the pictures
clip = max(clips, key=lambda c: int(c.frames[0].img_gt.sum((1, 2)).max()))
f0 = clip.frames[0]
A = clip.augmentation
print(
    f"clip: frames {clip.start}..{clip.start + len(clip.frames) - 1}, objects {clip.obj_ids} "
    f"({', '.join(clip.categories)}); augmentation: rotation {np.degrees(np.arctan2(A.A[1, 0], A.A[0, 0])):.1f} deg, "
    f"mirrored {A.mirrored}"
)
nb.print_table(
    [
        {
            "object": oid,
            "category": c,
            "pixels (S x S)": int(f0.img_gt[o].sum()),
            "LiDAR points": int(f0.pts_gt[o].sum()),
            "present img": bool(f0.img_present[o]),
            "present pts": bool(f0.pts_present[o]),
        }
        for o, (oid, c) in enumerate(zip(clip.obj_ids, clip.categories))
    ]
)

# %% Prompt simulation. For the first frame, `first_prompt` draws each object's prompt kind and
# modality. For an image click, `sample_click` draws a pixel inside the mask; for a box, `image_box`
# jitters the tight box by 10% of its side (SAM2's noise). Corrective clicks sample the error
# region of the current prediction: positive where the object was missed, negative on a false
# positive, each region drawn in proportion to its area. We fake a "prediction" (the mask shifted
# by a few pixels) to show where corrections land.
nb.section("prompt simulation")
image = np.asarray(
    torch.nn.functional.interpolate(
        torch.from_numpy(f0.input.image).permute(2, 0, 1)[None].float(),
        size=(S_VIEW, S_VIEW),
        mode="bilinear",
    )[0].permute(1, 2, 0)
).astype(np.uint8)
sim = T.SimConfig()
kinds = []
for o in range(len(clip.obj_ids)):
    p = T.first_prompt(f0, o, rng, sim, ("img", "pts"), S_VIEW, clip.categories[o])
    ((m, mp),) = p.by_modality.items()
    kinds.append(
        {
            "object": clip.obj_ids[o],
            "modality": m,
            "prompt": "mask" if mp.mask is not None else "box" if mp.box is not None else "click",
            "coords": None
            if mp.mask is not None
            else np.round((mp.box if mp.box is not None else mp.points).numpy(), 1).tolist(),
        }
    )
nb.print_table(kinds)
o = int(np.argmax([int(g.sum()) for g in f0.img_gt]))  # the largest object in the image
gt = f0.img_gt[o]
pos = [T.sample_click(gt, None, rng)[0] for _ in range(30)]
boxes = [T.image_box(gt, rng, sim.box_noise).numpy() for _ in range(8)]
fake_pred = torch.roll(gt, shifts=(2, 3), dims=(0, 1))
corr = [T.sample_click(gt, fake_pred, rng) for _ in range(60)]


def yx(idx):
    return divmod(idx, S_VIEW)  # a flat pixel index -> (row, col)


fig, ax = plt.subplots(1, 3, figsize=(12, 4))
for a in ax:
    a.imshow(image)
    a.contour(gt.numpy(), levels=[0.5], colors="white", linewidths=1)
ax[0].scatter([yx(i)[1] for i in pos], [yx(i)[0] for i in pos], c="yellow", s=12)
ax[0].set_title("first clicks: inside the mask")
for b in boxes:
    ax[1].add_patch(plt.Rectangle(b[0], *(b[1] - b[0]), fill=False, color="cyan", lw=1))
ax[1].set_title("boxes: tight box + 10% noise")
ax[2].contour(fake_pred.numpy(), levels=[0.5], colors="orange", linewidths=1)
for idx, lab in [c for c in corr if c is not None]:
    r_, c_ = yx(idx)
    ax[2].plot(c_, r_, "o", ms=3, color="lime" if lab == 1 else "red")
ax[2].set_title("corrections: + on misses, - on false positives")
for a in ax:
    a.axis("off")
nb.figure(fig, "prompt_simulation")
n_pos = sum(1 for c in corr if c is not None and c[1] == 1)
print(
    f"{n_pos} positive and {len(corr) - n_pos} negative corrective clicks out of {len(corr)}; "
    f"missed area {int((gt & ~fake_pred).sum())} px, false positive area {int((fake_pred & ~gt).sum())} px"
)
rr.log("prompt_simulation/image", rr.Image(image), static=True)
rr.log(
    "prompt_simulation/image/first_clicks",
    rr.Points2D([yx(i)[::-1] for i in pos], radii=0.8, colors=[255, 255, 0]),
    static=True,
)
rr.log(
    "prompt_simulation/image/boxes",
    rr.Boxes2D(mins=[b[0] for b in boxes], sizes=[b[1] - b[0] for b in boxes]),
    static=True,
)

# %% A short run: the classroom recipe. `T.RECIPES` names the kit's training runs, each a list of
# stages of `TrainConfig` values: "lite-v3", the shipped checkpoint's, has three (single frames
# with prompts; 3-frame clips that teach the memory readout, their first frame prompted by its
# true mask; 4-frame clips tracked from memory); "classroom" has one, a *tiny* model (width 32, 64x64
# images, 0.5 m voxels) on our one sequence, enough to see the machinery work and the loss move.
# From the command line it is `python -m sam4d_lite.train --recipe classroom --out runs/classroom`,
# and `--set steps=200` (or `--set stage2.lr=1e-3` in a recipe of several stages) changes a value,
# as `recipe_configs` does here. `train` runs one stage: AdamW with a one-cycle schedule, gradient
# clipping, one clip per step, checkpoints (atomic, resumable exactly). Each row of train_log.csv
# is one step.
overrides = ["steps=3"] if args.quick else []
(tc,) = T.recipe_configs("classroom", overrides)
STEPS = tc.steps
nb.section(f"a short run ({STEPS} steps)")
print(
    f"recipe classroom: {T.RECIPES['classroom'][0]}"
    + (f", with --set {' '.join(overrides)}" if overrides else "")
)
run_dir = args.out / "07_training_run"
t0 = time.perf_counter()
ckpt, model = T.train(tc, run_dir, data=str(seq_dir), rerun=False, progress=False)
dt = time.perf_counter() - t0
with open(run_dir / "train_log.csv") as f:
    log = list(csv.DictReader(f))
nb.print_table(
    [
        {
            k: float(r[k]) if r[k] else None
            for k in ("step", "lr", "loss", "img_iou", "pts_iou", "sec_per_step")
        }
        for r in log
    ]
)
print(
    f"{STEPS} steps in {dt:.1f} s; checkpoint {ckpt} ({sum(p.numel() for p in model.parameters())} parameters)"
)
for r in log:
    rr.set_time("step", sequence=int(r["step"]))
    for k in ("loss", "img_iou", "pts_iou"):
        if r[k]:
            rr.log(f"train/{k}", rr.Scalars(float(r[k])))

# %% The curves. `plot_curves` draws the loss (log scale) and the training IoU per modality, each as
# a moving mean. A few steps give a few points; the shipped checkpoint's full log is below.
T.plot_curves(run_dir / "train_log.csv", nb.out_path("curves.png"))
nb.image(nb.out_path("curves.png"), "figures/curves")

# %% The shipped checkpoint's training. Its log and summary travel with it in the package
# (sam4d_lite/checkpoints/): steps, wall time on the 2-core CPU, peak memory, and the curves.
nb.section("the shipped checkpoint's training")
shipped_log = DEFAULT_CHECKPOINT.parent / "train_log.csv"
if shipped_log.is_file():
    with open(shipped_log) as f:
        rows = list(csv.DictReader(f))
    last = rows[-50:]
    print(
        f"{len(rows)} steps; last 50: loss {np.mean([float(r['loss']) for r in last]):.3f}, training IoU image "
        f"{np.mean([float(r['img_iou']) for r in last if r['img_iou']]):.2f}, "
        f"LiDAR {np.mean([float(r['pts_iou']) for r in last if r['pts_iou']]):.2f}"
    )
    summary = DEFAULT_CHECKPOINT.parent / "training.json"
    if summary.is_file():
        info = json.loads(summary.read_text())
        print(
            f"trained for {info.get('step')} steps in {info.get('train_seconds') or 0:.0f} s, "
            f"peak memory {info.get('peak_rss_mb') or 0:.0f} MB"
        )
    if not args.quick:
        T.plot_curves(shipped_log, nb.out_path("shipped_curves.png"))
        nb.image(nb.out_path("shipped_curves.png"), "figures/shipped_curves")
else:
    print(
        f"no {shipped_log} (the checkpoint is not trained yet); train with `python -m sam4d_lite.train --out runs/lite`"
    )

# %% Exercise 1: the focal loss (RetinaNet, as SAM). Complete `my_focal_loss(logits, target)`: with
# p = sigmoid(logits), p_t = p where target is 1 and 1 - p where 0, CE the binary cross-entropy,
# loss = mean over the last dim of alpha_t (1 - p_t)^2 CE, alpha_t = 0.25 on positives, 0.75 on negatives.
nb.section("exercises")


def my_focal_loss(logits, target):
    raise NotImplementedError


check("focal_loss", my_focal_loss)

# %% Exercise 2: the dice loss. Complete `my_dice_loss(logits, target)`: with p = sigmoid(logits),
# 1 - (2 sum(p t) + 1) / (sum p + sum t + 1) over the last dim.


def my_dice_loss(logits, target):
    raise NotImplementedError


check("dice_loss", my_dice_loss)

nb.finish(args)
