"""05 · Prompts and the mask decoder: a click in one modality, masks in both (paper Sec. 4.2-4.3, Table 1).

The prompt encoder turns clicks and boxes of *either* modality into tokens with the same UMPE as
the features (an image click at (u, v) gets SinPE2D + the depth-weighted MLP of its lifted ray; a
LiDAR click at (x, y, z) gets SinPE3D + MLP), plus a learned embedding per prompt type and
modality; a modality without prompts gives one "empty placeholder" token. Masks are embedded by
convolution (image) or sparse convolution (LiDAR). One shared two-way transformer then decodes
both modalities at once, and the *same* mask token gives the object's mask in the image and on
the points: that is why a prompt in one modality segments the other (cross-modal prompting).

    python notebooks/05_prompts_decoder.py [--quick] [--checkpoint CKPT] [--save F | --serve | --connect]

With no Rerun flag the recording goes to out/notebooks/05_prompts_decoder.rrd (headless machines):
open it with `rerun out/notebooks/05_prompts_decoder.rrd`.
"""

# %% Setup: a scene, the model, a target car (the largest seen by both sensors in frame 0).
import numpy as np
import rerun as rr
import torch

from data_synth import SceneConfig, generate_sequence
from data_synth.view import log_sequence
from sam4d_lite import notebook as nb
from sam4d_lite.cli import choose_car
from sam4d_lite.evaluate import box_of, corrective_click, first_click, project_image_mask, truth
from sam4d_lite.exercises import check
from sam4d_lite.extras import Extras, lift_clicks
from sam4d_lite.metrics import iou
from sam4d_lite.modeling.frame import camera_to_model_pixels
from sam4d_lite.predictor import SAM4DPredictor
from sam4d_lite.projection import points_in_mask
from sam4d_lite.modeling.prompts import ModalityPrompt, ObjectPrompt
from sam4d_lite.viz import bev_image, log_masks, overlay_masks, save_strip

args = nb.start("05_prompts_decoder", __doc__)
torch.set_grad_enabled(False)
NUM_FRAMES = 1 if args.quick else 12
predictor, trained = nb.load_predictor(args.checkpoint)
model = predictor.model
seq = generate_sequence(SceneConfig(seed=3000, num_frames=NUM_FRAMES))
log_sequence(seq, frames=[0], instances=False)
fr = seq.frames[0]
car = choose_car(seq, "FRONT")
gts = truth(seq, 0, "FRONT", car)
state = predictor.init_state(seq)
print(f"target: car {car}, {gts['img'].sum()} pixels and {gts['pts'].sum()} LiDAR points in frame 0")

# %% Prompts of every kind, in either modality. Each row prompts the same car on frame 0 in one
# way and scores the masks of *both* modalities against the truth (Table 1's protocol on one
# object). Image prompts are camera pixels; LiDAR prompts are metres in the LiDAR frame, a box
# being two bird's-eye-view corners. The first click is the point deepest inside the object
# (evaluate.first_click), the box its tight bounds (evaluate.box_of).
nb.section("cross-modal prompting")
img_click, img_lab = first_click(seq, 0, "img", gts["img"])
pts_click, pts_lab = first_click(seq, 0, "pts", gts["pts"])
prompts = {
    "image click": [dict(points=img_click, labels=img_lab, modality="img")],
    "image box": [dict(box=box_of(seq, 0, "img", gts["img"]), modality="img")],
    "LiDAR click": [dict(points=pts_click, labels=pts_lab, modality="pts")],
    "LiDAR BEV box": [dict(box=box_of(seq, 0, "pts", gts["pts"]), modality="pts")],
    "a click in each": [
        dict(points=img_click, labels=img_lab, modality="img"),
        dict(points=pts_click, labels=pts_lab, modality="pts"),
    ],
}
rows, tiles, labels, results = [], [], [], {}
for name, calls in prompts.items():
    predictor.reset_state(state)
    for c in calls:
        _, ids, out = predictor.add_new_points_or_box(state, 0, car, **c)
    m_img, m_pts = out["img"][0].numpy() > 0, out["pts"][0].numpy() > 0
    results[name] = (m_img, m_pts)
    rows.append(
        {
            "prompt": name,
            "image IoU %": 100 * iou(m_img, gts["img"]),
            "LiDAR IoU %": 100 * iou(m_pts, gts["pts"]),
        }
    )
    tiles += [
        overlay_masks(fr.images["FRONT"], m_img[None], gt=gts["img"][None]),
        bev_image(fr.points, m_pts[None], gt=gts["pts"][None], size=fr.images["FRONT"].shape[0], extent=30),
    ]
    labels += [f"{name}: image", f"{name}: LiDAR"]
    seg = m_img.astype(np.uint16)
    rr.log(f"prompts/{name.replace(' ', '_')}/image", rr.Image(fr.images["FRONT"]), static=True)
    rr.log(
        f"prompts/{name.replace(' ', '_')}/image/mask", rr.SegmentationImage(seg, opacity=0.5), static=True
    )
    rr.log(
        f"prompts/{name.replace(' ', '_')}/points",
        rr.Points3D(
            fr.points,
            radii=0.04,
            colors=np.where(m_pts[:, None], [[255, 80, 40]], [[120, 120, 120]]).astype(np.uint8),
        ),
        static=True,
    )
nb.print_table(rows, fmt=".1f")
rr.log("world/ego/lidar_click", rr.Points3D(pts_click, radii=0.5, colors=[255, 255, 0]), static=True)
rr.log("world/ego/FRONT/image/click", rr.Points2D(img_click, radii=4, colors=[255, 255, 0]), static=True)
strip = nb.out_path("prompts.png")
save_strip(strip, tiles, ncols=4, labels=labels)
nb.image(strip, "figures/prompts")

# %% The paper's predictor, and what the kit adds. The rows above come from `SAM4DPredictor(model)`,
# the paper's predictor: the prompt goes to the prompt encoder, the decoder answers in both
# modalities, and that is the output. What sam4d-lite adds beyond the paper is passed in as one
# `extras.Extras` object, every rule off unless asked for, so that each can be measured against
# the paper (`evaluate --extras NAME`). One of them concerns a click: an image click is a ray, and
# every LiDAR point that projects near it lies on that ray: the car, the wall behind it, the road in
# front. The LiDAR says which of them the pixel shows: the point nearest the camera among those
# projecting within one stride-4 cell of the click (`extras.lift_clicks`).
# `Extras(lift_clicks=True)` adds that point as a LiDAR click. Look at the yellow point in the 3D
# view: where it sits says whether the lift found the car's surface; the table says what it did to
# the masks of this one car (the evaluation measures it over many objects).
nb.section("the paper's predictor and Extras(lift_clicks=True)")
frame = predictor.frame_features(state, 0)
S, (H, W) = frame.camera.image_size, frame.camera.orig_hw
uv_model = camera_to_model_pixels(torch.tensor(img_click, dtype=torch.float32), S / W, S / H)
xyz, which = lift_clicks(uv_model, frame)
if len(which):
    k = int(torch.argmin((frame.points - xyz[0]).norm(dim=1)))
    print(f"the click lifts to LiDAR point {k} at {xyz[0].numpy().round(2)} m, "
          f"{'on the car' if fr.point_instance[k] == car else 'not on the car'}")
    rr.log("world/ego/lifted_click", rr.Points3D(xyz.numpy(), radii=0.4, colors=[255, 255, 0]), static=True)
else:
    print("no LiDAR point projects near the click: nothing to lift")
lifting = SAM4DPredictor(model, device=predictor.device, extras=Extras(lift_clicks=True))
print(f"the paper's predictor: extras {predictor.extras.enabled()}; the other: extras {lifting.extras.enabled()}")
lift_state = lifting.init_state(seq)
_, ids, out = lifting.add_new_points_or_box(lift_state, 0, car, **prompts["image click"][0])
paper = results["image click"]
nb.print_table([{"image click": "as a ray (paper)", "image %": 100 * iou(paper[0], gts["img"]),
                 "LiDAR %": 100 * iou(paper[1], gts["pts"])},
                {"image click": "lifted (extra)", "image %": 100 * iou(out["img"][0].numpy() > 0, gts["img"]),
                 "LiDAR %": 100 * iou(out["pts"][0].numpy() > 0, gts["pts"])}], fmt=".1f")

# %% From an image mask to the LiDAR, by geometry alone. What the decoder does across modalities can
# be set against a rule with no learning in it. SAM2+Project (the baseline of Table 4,
# `evaluate.project_image_mask`) gives a point to the object when it projects into the image mask;
# it also takes in what lies behind the object on the same rays, the road and the walls seen past
# the mask's edge. A depth window around the object's near surface keeps the object
# (`projection.mask_points`, an exercise below). Here with the car's true image mask, and with the image
# mask the paper's predictor made from the image box, against the decoder's own LiDAR mask. Neither
# rule reaches the points the camera does not see (the car's far side, the part outside the image):
# the decoder can.
nb.section("an image mask moved into the LiDAR by geometry")
K, c2l = seq.cameras["FRONT"].K, seq.cameras["FRONT"].camera_to_lidar
rows = []
for name, m_img in (("the true image mask", gts["img"]), ("the image mask of the box prompt", results["image box"][0])):
    rows.append({"LiDAR mask": f"SAM2+Project of {name}",
                 "LiDAR IoU %": 100 * iou(project_image_mask(seq, 0, "FRONT", m_img), gts["pts"])})
    rows.append({"LiDAR mask": f"depth window of {name}",
                 "LiDAR IoU %": 100 * iou(points_in_mask(m_img, fr.points, K, c2l).numpy(), gts["pts"])})
rows.append({"LiDAR mask": "the decoder's, from the image box", "LiDAR IoU %": 100 * iou(results["image box"][1], gts["pts"])})
nb.print_table(rows, fmt=".1f")

# %% Inside the decoder: tokens and candidates. Here is one image click encoded by hand. The sparse
# prompt tokens are [the click (UMPE + "positive" + "image" embeddings), the LiDAR placeholder].
# A single click is ambiguous (the wheel, the car, the row of parked cars?), so, as SAM, the
# decoder returns 3 candidate masks with a predicted IoU each and the predictor keeps the best;
# with more prompts it uses one output (so does an image click with `Extras(lift_clicks=True)`,
# which makes it two clicks). Each candidate comes in both modalities from the same mask token. A
# well-trained decoder's predicted IoU tracks the actual one.
nb.section("inside the decoder")
frame = predictor.frame_features(state, 0)
cam = seq.cameras["FRONT"]
S = frame.camera.image_size  # the side the model image is resized to
uv_model = camera_to_model_pixels(torch.tensor(img_click, dtype=torch.float32), S / cam.width, S / cam.height)
prompt = ObjectPrompt({"img": ModalityPrompt(points=uv_model, labels=torch.tensor([1]))})
sparse, dense = model.prompt_encoder([prompt], frame)
print(
    f"click at camera pixel {img_click[0].tolist()} -> model pixel {uv_model[0].numpy().round(2).tolist()} "
    f"(the {cam.width}x{cam.height} image is resized to {S}x{S})"
)
print(
    f"sparse prompt tokens {tuple(sparse.shape)} (click + LiDAR placeholder); dense: "
    + ", ".join(f"{m} {tuple(d.shape)}" for m, d in dense.items())
)
out = model.track_step(frame, [prompt], [[]], multimask=True)
cand_img = predictor.upsample_image_logits(out.all_masks["img"][0], frame) > 0  # (K, H, W), as the predictor returns them
cand_pts = out.all_masks["pts"][0] > 0  # (K, N)
rows, tiles, labels = [], [], []
for k in range(cand_img.shape[0]):
    rows.append(
        {
            "candidate": k,
            "chosen": bool(out.best["img"][0] == k),
            "image: predicted IoU": float(out.iou["img"][0, k]),
            "image: actual IoU": iou(cand_img[k], gts["img"]),
            "LiDAR: predicted IoU": float(out.iou["pts"][0, k]),
            "LiDAR: actual IoU": iou(cand_pts[k], gts["pts"]),
        }
    )
    tiles += [
        overlay_masks(fr.images["FRONT"], cand_img[k][None].numpy(), gt=gts["img"][None]),
        bev_image(fr.points, cand_pts[k][None].numpy(), gt=gts["pts"][None], size=cam.height, extent=30),
    ]
    labels += [f"candidate {k}: image", f"candidate {k}: LiDAR"]
nb.print_table(rows, fmt=".2f")
print(
    "object score logits (is the object visible in this modality?): "
    + ", ".join(f"{m} {float(s[0]):.2f}" for m, s in out.object_score.items())
)
strip = nb.out_path("candidates.png")
save_strip(strip, tiles, ncols=2, labels=labels)
nb.image(strip, "figures/candidates")

# %% A correction. Interaction goes on: after the first click, add a click in the largest error of
# the modality doing worse (positive on a miss, negative on a false positive; evaluate's rule).
# `clear_old_points=False` keeps the first click, and the previous logits come in as a dense prompt.
nb.section("a corrective click")
predictor.reset_state(state)
_, ids, out = predictor.add_new_points_or_box(state, 0, car, points=img_click, labels=img_lab)
before = {m: iou(out[m][0].numpy() > 0, gts[m]) for m in ("img", "pts")}
worst = min(before, key=before.get)
click = corrective_click(seq, 0, worst, gts[worst], out[worst][0].numpy() > 0)
if click is not None:
    _, ids, out = predictor.add_new_points_or_box(
        state, 0, car, points=click[0], labels=click[1], modality=worst, clear_old_points=False
    )
after = {m: iou(out[m][0].numpy() > 0, gts[m]) for m in ("img", "pts")}
print(
    f"correction in {worst} ({'positive' if click is None or click[1][0] == 1 else 'negative'} click at "
    f"{None if click is None else np.round(click[0][0], 2).tolist()})"
)
nb.print_table(
    [
        {"": "image IoU %", "1 click": 100 * before["img"], "+ correction": 100 * after["img"]},
        {"": "LiDAR IoU %", "1 click": 100 * before["pts"], "+ correction": 100 * after["pts"]},
    ],
    fmt=".1f",
)

# %% Full mode: a LiDAR click, propagated. Prompted only in 3D, the object is tracked in both streams.
if not args.quick:
    nb.section("a LiDAR click, propagated")
    predictor.reset_state(state)
    predictor.add_new_points_or_box(state, 0, car, points=pts_click, labels=pts_lab, modality="pts")
    rows = []
    for t, ids, logits in predictor.propagate_in_video(state):
        g = truth(seq, t, "FRONT", car)
        rows.append(
            {
                "frame": t,
                "image IoU %": 100 * iou(logits["img"][0].numpy() > 0, g["img"]),
                "LiDAR IoU %": 100 * iou(logits["pts"][0].numpy() > 0, g["pts"]),
            }
        )
        log_masks(rr, seq, t, "FRONT", ids, (logits["img"] > 0).numpy(), (logits["pts"] > 0).numpy())
    log_sequence(seq, instances=False)
    nb.print_table(rows, fmt=".1f")
if not trained:
    print("(untrained model: the masks and IoUs above are meaningless)")

# %% Exercise: camera pixels to model pixels. The predictor takes clicks in camera pixels, the model
# works on an S x S resize. Pixel centres sit at integer coordinates (OpenCV, and the generator's
# rays), so pixel u spans [u - 0.5, u + 0.5]. Complete `my_model_pixels(uv, sx, sy)` with sx = S / W,
# sy = S / H. Checked against `sam4d_lite.modeling.model.camera_to_model_pixels`.
nb.section("exercises")


def my_model_pixels(uv, sx, sy):
    # uv: (P, 2) float tensor of camera pixels -> (P, 2) model pixels
    raise NotImplementedError


check("model_pixels", my_model_pixels)

# %% Exercise: the points an image mask shows. Complete `my_mask_points(mask, points, K,
# camera_to_lidar)`, the depth window of the cell above: the LiDAR points (N, 3) whose projections
# (nearest pixel, `geometry.project`) fall inside the (H, W) mask and in front of the camera
# (z > 0.1), within [z_near - 0.5, z_near + 4] m of camera depth, z_near the 0.1 quantile of those
# points' depths (the wall behind a loose mask's edge projects into it too); none when fewer than 3
# fall inside. Checked against `sam4d_lite.projection.mask_points`.


def my_mask_points(mask, points, K, camera_to_lidar):
    # mask: (H, W) bool array; points: (N, 3) tensor; K (3, 3), camera_to_lidar (4, 4) tensors
    raise NotImplementedError


check("mask_points", my_mask_points)

# %% Exercise: a box mean. The decoder's image masks come out at stride 4 and the predictor brings
# them to the camera's resolution bilinearly, as SAM2 does. `Extras(guided_upsampling=True)` uses a
# guided filter instead (`sam4d_lite/guided_upsampling.py`), which moves a boundary to where the
# image's colour changes; it is built from window means: the mean over the (2r+1) x (2r+1) window
# around each pixel, where a window that crosses the image border averages only the pixels it
# holds. Complete `my_box_mean(x, radius)` for (C, H, W) maps (a loop is fine; the library uses
# cumulative sums). Checked against `sam4d_lite.guided_upsampling.box_mean`.


def my_box_mean(x, radius):
    # x: (C, H, W) float tensor -> (C, H, W) window means
    raise NotImplementedError


check("box_mean", my_box_mean)

nb.finish(args)
