"""00 · A tour of sam4d-lite: a scene, the trained model, one click, propagation, the recording.

SAM4D (ICCV 2025) segments "anything" in a camera stream and a LiDAR stream at once: you prompt
an object in either modality, on any frame, and get its mask in *both* modalities on every frame
(the Promptable Multi-modal Segmentation task, paper Sec. 3). This notebook runs the whole loop
once; the next notebooks open each box.

Run it top to bottom:

    python notebooks/00_tour.py            # full: a 30-frame scene
    python notebooks/00_tour.py --quick    # a few frames (what CI runs)

Pictures go to Rerun. With no flag the recording is saved to out/notebooks/00_tour.rrd, because
the machines this kit runs on are headless: open it with `rerun out/notebooks/00_tour.rrd`.
`--serve` opens the web viewer instead, `--connect` logs to a running viewer, `--save F` picks the file.
"""

# %% Setup. Every notebook starts the same way: its flags (--quick, --checkpoint, Rerun's) and a recording.
import time

import numpy as np
import rerun as rr

from data_synth import SceneConfig, generate_sequence
from data_synth.view import log_sequence
from sam4d_lite import notebook as nb
from sam4d_lite.cli import choose_car, pick_click
from sam4d_lite.exercises import check
from sam4d_lite.metrics import iou
from sam4d_lite.viz import bev_image, log_masks, mask_annotation_context, overlay_masks, save_strip

args = nb.start("00_tour", __doc__)
NUM_FRAMES = 5 if args.quick else 30
CAMERA = "FRONT"

# %% A scene. `data_synth` builds a street from a seed (road, buildings, parked and moving cars,
# pedestrians ...) and ray-casts a camera and a 64-beam LiDAR along the ego's path. Because the
# generator placed every triangle, every pixel and every LiDAR point comes with its true instance
# id: the labels the model is scored against are exact (notebook 01). Seed 3000 is the first
# scene of the held-out test split.
nb.section("a scene")
t0 = time.perf_counter()
seq = generate_sequence(SceneConfig(seed=3000, num_frames=NUM_FRAMES))
fr0 = seq.frames[0]
print(f"{seq.num_frames} frames at {seq.frame_rate_hz:g} Hz generated in {time.perf_counter() - t0:.1f} s")
print(
    f"cameras {list(seq.cameras)}: {fr0.images[CAMERA].shape[1]}x{fr0.images[CAMERA].shape[0]} RGB + depth + ids"
)
print(
    f"LiDAR {seq.lidar.name}: {len(fr0.points)} points in frame 0, {len(seq.instances)} instances in the scene"
)
counts = {}
for inst in seq.instances:
    counts[seq.class_name(inst.class_id)] = counts.get(seq.class_name(inst.class_id), 0) + 1
print("instances per class:", counts)
log_sequence(seq)  # world/ego (pose), world/ego/lidar, world/ego/boxes, world/ego/FRONT/image/{rgb,depth,...}

# %% The trained model. `SAM4DPredictor.from_checkpoint()` loads the checkpoint shipped inside the
# package (trained on a 2-core CPU by `python -m sam4d_lite.train`). It has SAM2's API:
# init_state, add_new_points_or_box, propagate_in_video. If the file is missing we fall back to an
# untrained model so that the notebook still runs; its masks are then noise.
nb.section("the model")
predictor, trained = nb.load_predictor(args.checkpoint)
nb.print_table([{"component": k, "parameters": v} for k, v in predictor.model.parameter_counts().items()])

# %% One click. We pick the largest car seen by both sensors in frame 0 and click the pixel deepest
# inside it (where a person would click). The prompt is in the *image* only, yet the model returns
# a mask for the LiDAR points too: both modalities share one positional space (UMPE, notebook 03)
# and one mask decoder (notebook 05). This is the cross-modal prompting of the paper's Table 1.
# The shipped checkpoint does not yet segment from a click (README, Results: 0.0 on the test split),
# so expect empty masks here and in the propagation below; it does track from a mask prompt
# (`add_new_mask`, notebook 04). Exercise for the curious: give `fr0.instance_maps[CAMERA] == car`
# as a mask instead and compare.
nb.section("one click")
try:
    car = choose_car(seq, CAMERA)
except RuntimeError:  # a scene without a big car: take the largest instance seen by both sensors
    from sam4d_lite.evaluate import select_objects

    car = select_objects(seq, CAMERA)[0].obj_id
u, v = pick_click(fr0.instance_maps[CAMERA], car)
print(
    f"target: instance {car} ({seq.class_name(seq.instance(car).class_id)}); click at pixel ({u:.0f}, {v:.0f})"
)
state = predictor.init_state(seq, camera=CAMERA)
_, obj_ids, logits = predictor.add_new_points_or_box(
    state, frame_idx=0, obj_id=car, points=[[u, v]], labels=[1]
)
gt_img, gt_pts = fr0.instance_maps[CAMERA] == car, fr0.point_instance == car
img0, pts0 = (logits["img"][0] > 0).numpy(), (logits["pts"][0] > 0).numpy()
print(f"frame 0: image IoU {100 * iou(img0, gt_img):.1f}%  (the modality clicked)")
print(f"frame 0: LiDAR IoU {100 * iou(pts0, gt_pts):.1f}%  (the other modality: cross-modal)")
# the predicted mask says "object slot 1"; its colour and label live next to it (not on world/ego, where
# they would hide the class colours of the LiDAR points and boxes)
rr.log(f"world/ego/{CAMERA}/image/pred_mask", mask_annotation_context(rr, [car]), static=True)
rr.log(f"world/ego/{CAMERA}/image/click", rr.Points2D([[u, v]], radii=4, colors=[255, 255, 0]), static=True)

# %% Propagation. `propagate_in_video` walks the sequence; each frame attends to the memory of
# earlier ones (the prompted frame and the last few), moved by the ego-motion into the current
# LiDAR frame (MCMA, notebook 04). The encoders run once per frame, whatever the number of objects.
nb.section("propagation")
rows, tiles, labels = [], [], []
t0 = time.perf_counter()
for t, obj_ids, logits in predictor.propagate_in_video(state):
    fr = seq.frames[t]
    img_m, pts_m = (logits["img"] > 0).numpy(), (logits["pts"] > 0).numpy()
    g_img, g_pts = fr.instance_maps[CAMERA] == car, fr.point_instance == car
    rows.append(
        {
            "frame": t,
            "image IoU %": 100 * iou(img_m[0], g_img),
            "LiDAR IoU %": 100 * iou(pts_m[0], g_pts),
            "true pixels": int(g_img.sum()),
            "true points": int(g_pts.sum()),
        }
    )
    log_masks(rr, seq, t, CAMERA, obj_ids, img_m, pts_m)
    if t % max(1, NUM_FRAMES // 3) == 0 and len(tiles) < 8:
        tiles += [
            overlay_masks(fr.images[CAMERA], img_m, gt=g_img[None]),
            bev_image(fr.points, pts_m, gt=g_pts[None], size=fr.images[CAMERA].shape[0]),
        ]
        labels += [f"frame {t} camera", f"frame {t} LiDAR BEV"]
dt = time.perf_counter() - t0
nb.print_table(rows, fmt=".1f")
vis = [r for r in rows if r["true pixels"] > 0]
print(
    f"mean over frames where the car is visible: image {np.mean([r['image IoU %'] for r in vis]):.1f}%, "
    f"LiDAR {np.mean([r['LiDAR IoU %'] for r in rows if r['true points'] > 0]):.1f}%"
)
print(f"{1000 * dt / len(rows):.0f} ms per frame on this CPU (encoders included)")
if not trained:
    print("(untrained model: these IoUs are what chance gives)")

# %% The recording. Everything above is in the Rerun file, on the `frame` timeline: the ego pose,
# the camera as a pinhole under it (so the image and the 3D points line up), the LiDAR scan by
# class, the 3D boxes, and our predictions (world/ego/FRONT/image/pred_mask, world/ego/pred_points).
# The same pictures, as a PNG strip: the mask tinted, the true outline in white; in the
# bird's-eye views (x forward = up) the predicted points are coloured and the missed true ones white.
nb.section("the recording")
strip = nb.out_path("strip.png")
save_strip(strip, tiles, ncols=4, labels=labels)
nb.image(strip, "figures/strip")

# %% Exercise 1: IoU. The number printed above is the intersection over union of two boolean
# masks. Complete `my_iou` (image masks (H, W) or per-point masks (N,)); when both masks are
# empty the IoU is 1 (nothing to find, nothing found), as in DAVIS. The checker compares your
# function with `sam4d_lite.metrics.iou` on random masks.
nb.section("exercises")


def my_iou(pred, gt):
    # pred, gt: boolean numpy arrays of the same shape. Return a float in [0, 1].
    raise NotImplementedError


check("iou", my_iou)

nb.finish(args)
