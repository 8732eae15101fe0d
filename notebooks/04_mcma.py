"""04 · MCMA: the memory bank, ego-motion alignment, attention maps (paper Sec. 4.4, Eq. 6-9).

Motion-aware Cross-modal Memory Attention conditions the current frame's tokens of each modality
on itself (Eq. 6), on the other modality (Eq. 7) and on memory of earlier frames (Eq. 9). The
memory stores features *with their 3D positions*; at frame t a position recorded at frame t' is
moved by the ego-motion T_{t<-t'} and re-encoded with UMPE (Eq. 8):

    M^{t<-t'} = M^{t'} + Phi(T_{t<-t'} x),      T_{t<-t'} = inv(L_t) L_t'   (L = lidar_to_world)

so that a parked car remembered 10 m ahead is looked for where it is *now*, 10 m closer.

    python notebooks/04_mcma.py [--quick] [--checkpoint CKPT] [--save F | --serve | --connect]

With no Rerun flag the recording goes to out/notebooks/04_mcma.rrd (headless machines): open it
with `rerun out/notebooks/04_mcma.rrd`.
"""

# %% Setup: a scene, the model, one click on a car, propagation (as in the tour).
import numpy as np
import rerun as rr
import torch
from scipy.spatial import cKDTree

from data_synth import SceneConfig, generate_sequence
from data_synth.view import log_sequence
from sam4d_lite import notebook as nb
from sam4d_lite.cli import choose_car, pick_click
from sam4d_lite.exercises import check
from sam4d_lite.geometry import relative_pose
from sam4d_lite.mask_carry import mask_width
from sam4d_lite.mcma import align_memory
from sam4d_lite.metrics import iou
from sam4d_lite.predictor import SAM4DPredictor
from sam4d_lite.viz import log_masks, save_strip

args = nb.start("04_mcma", __doc__)
torch.set_grad_enabled(False)  # we only look: the predictor's cached features are inference tensors
NUM_FRAMES = 6 if args.quick else 20
predictor, trained = nb.load_predictor(args.checkpoint)
model = predictor.model
seq = generate_sequence(SceneConfig(seed=3000, num_frames=NUM_FRAMES))
log_sequence(seq, instances=False)
fr0 = seq.frames[0]
parked = [
    i.id
    for i in seq.instances
    if seq.class_name(i.class_id) == "car"
    and not i.dynamic
    and (fr0.instance_maps["FRONT"] == i.id).sum() >= 150
    and (fr0.point_instance == i.id).sum() >= 30
]
# A parked car: its motion in the LiDAR frame is the ego's motion only, which Eq. 8 undoes.
car = (
    max(parked, key=lambda i: (fr0.instance_maps["FRONT"] == i).sum()) if parked else choose_car(seq, "FRONT")
)
u, v = pick_click(fr0.instance_maps["FRONT"], car)


def track(use_ego_motion: bool):
    """Click on the car in frame 0, propagate; returns the state and per-frame LiDAR IoU."""
    model.config.use_ego_motion = use_ego_motion  # read by model.memory_tokens at every step
    state = predictor.init_state(seq)
    predictor.add_new_points_or_box(state, 0, car, points=[[u, v]], labels=[1])
    ious = {}
    for t, ids, logits in predictor.propagate_in_video(state):
        ious[t] = (
            iou(logits["img"][0].numpy() > 0, seq.frames[t].instance_maps["FRONT"] == car),
            iou(logits["pts"][0].numpy() > 0, seq.frames[t].point_instance == car),
        )
        if use_ego_motion:
            log_masks(rr, seq, t, "FRONT", ids, (logits["img"] > 0).numpy(), (logits["pts"] > 0).numpy())
    model.config.use_ego_motion = True
    return state, ious


state, ious_ego = track(True)
T_LAST = NUM_FRAMES - 1

# %% The memory bank. Per object, SAM4D keeps two FIFO queues: up to M prompted frames and the N
# most recent unprompted ones (Sec. 4.2). Each entry holds the memory encoder's features for every
# stride-16 token of both modalities, the tokens' 3D geometry (LiDAR voxel centres; image tokens
# lifted at the depth bins, with their depth weights) and the frame's ego pose, plus one object
# pointer per modality. Memory attention is where a CPU budget goes: the token count below is what
# every current token attends to.
nb.section("the memory bank")
obj = state.objects[car]
print(
    f"M = {obj.bank.max_prompted} prompted, N = {obj.bank.max_unprompted} unprompted; the bank holds frames "
    f"{sorted(obj.bank.entries)}"
)
selected = obj.bank.select(T_LAST)
nb.print_table(
    [
        {
            "frame": e.frame_idx,
            "prompted": e.is_prompted,
            "image tokens": e.feats["img"].shape[0],
            "LiDAR tokens": e.feats["pts"].shape[0],
            "mem_dim": e.feats["img"].shape[1],
            "pointer width": e.obj_ptr["img"].shape[0],
        }
        for e in selected
    ]
)
frame_t = predictor.frame_features(state, T_LAST)
mem = model.memory_tokens(frame_t, [selected])
for m, mm in mem.items():
    print(
        f"memory of {m}: {mm.num_tokens} tokens (spatial tokens of {len(selected)} frames + "
        f"{model.config.d_model // model.config.mem_dim} pointer tokens per frame); "
        f"{frame_t.tokens[m].shape[1]} current tokens attend to them"
    )

# %% Ego-motion alignment (Eq. 8). Everything static in the world - poles, trees, parked cars - moves
# in the LiDAR frame by exactly the inverse of the ego's motion. So take each static object's
# centroid at frame 0, in frame 0's LiDAR coordinates, and compare it with its centroid at frame t:
# stored as is, it is off by everything the ego drove; moved by T_{t<-0} = relative_pose(L_t, L_0),
# it lands back on the object (up to the change of viewpoint, which changes which side is seen).
# The memory's LiDAR tokens (stride-16 voxel centres) are moved the same way; Rerun shows frame 0's
# tokens raw (red) and aligned (green) among frame t's (white).
nb.section("ego-motion alignment")
e0 = obj.bank.entries[0]
T = relative_pose(frame_t.lidar_to_world, e0.lidar_to_world).numpy()
fr_t = seq.frames[T_LAST]
static_ids = [
    i.id
    for i in seq.instances
    if not i.dynamic and seq.class_name(i.class_id) in ("car", "pole", "vegetation", "traffic_cone")
]
pairs = [(fr0.points[fr0.point_instance == i], fr_t.points[fr_t.point_instance == i]) for i in static_ids]
pairs = [(a, b) for a, b in pairs if len(a) >= 20 and len(b) >= 20]
c0 = torch.from_numpy(np.stack([a.mean(0) for a, _ in pairs]))
ct = np.stack([b.mean(0) for _, b in pairs])
rows = []
for ego in (False, True):
    moved = align_memory(c0, T, use_ego_motion=ego).numpy()
    err = np.linalg.norm(moved - ct, axis=1)
    rows.append(
        {
            "frame-0 positions": "T_{t<-0} x (Eq. 8)" if ego else "x as stored (no ego-motion)",
            "static objects": len(pairs),
            "median centroid error (m)": float(np.median(err)),
            "largest (m)": float(err.max()),
        }
    )
    rr.set_time("frame", sequence=T_LAST)
    rr.log(
        f"world/ego/memory_frame0_{'aligned' if ego else 'raw'}",
        rr.Points3D(
            align_memory(e0.geometry["pts"].xyz, T, ego).numpy(),
            radii=0.4,
            colors=[80, 220, 120] if ego else [230, 70, 70],
        ),
    )
cur_xyz = frame_t.geometry["pts"].xyz
tree = cKDTree(cur_xyz.numpy())
rr.log("world/ego/current_tokens", rr.Points3D(cur_xyz.numpy(), radii=0.25, colors=[240, 240, 240]))
nb.print_table(rows)
car_t = fr_t.points[fr_t.point_instance == car]
print(
    f"the ego moved {np.linalg.norm(T[:3, 3]):.1f} m and turned {np.degrees(np.arctan2(T[1, 0], T[0, 0])):.2f} deg "
    f"between frame 0 and frame {T_LAST}"
)

# %% Attention maps. Memory attention is scaled dot-product attention (Eq. 9): queries from the
# current tokens, keys = W_k M + Phi(T x) + a temporal encoding, values = W_v M. We hook the first
# layer's memory attention and recompute its weights: how much of each current token's attention
# goes to each memory frame (and to the object pointers), and, for the current LiDAR token at the
# car, which memory LiDAR tokens it looks at (logged in Rerun at their aligned positions).
nb.section("attention maps")
captured = {}


def capture(m):
    def hook(module, args_, kwargs):
        q, k = module.q_proj(args_[0]), module.k_proj(args_[1]) + kwargs["k_pos"]
        H = module.num_heads
        qh, kh = q.unflatten(-1, (H, -1)).transpose(1, 2), k.unflatten(-1, (H, -1)).transpose(1, 2)
        w = torch.softmax(qh @ kh.transpose(-1, -2) / qh.shape[-1] ** 0.5, dim=-1)  # (B, H, L, S)
        captured[m] = w.mean(1)[0]  # average over heads, object 0: (L, S)

    return hook


handles = [
    model.mcma.layers[0][m].mem_attn.register_forward_pre_hook(capture(m), with_kwargs=True)
    for m in model.modalities
]
model.track_step(frame_t, [None], [selected])
for hd in handles:
    hd.remove()
rows = []
for m, w in captured.items():
    sizes = [e.feats[m].shape[0] for e in selected]
    n_ptr = model.config.d_model // model.config.mem_dim * len(selected)
    bounds = np.cumsum([0, *sizes])
    row = {"modality": m}
    for e, a, b in zip(selected, bounds[:-1], bounds[1:]):
        row[f"frame {e.frame_idx}{'*' if e.is_prompted else ''}"] = float(w[:, a:b].sum(1).mean())
    row["pointers"] = float(w[:, bounds[-1] : bounds[-1] + n_ptr].sum(1).mean())
    rows.append(row)
print("mean attention mass per memory frame (* = prompted), first MCMA layer:")
nb.print_table(rows, fmt=".2f")
w_pts = captured["pts"]
car_tok = int(tree.query(car_t.mean(0))[1])
recent = selected[-1] if not selected[-1].is_prompted else selected[0]
a = sum(e.feats["pts"].shape[0] for e in selected[: selected.index(recent)])
att = w_pts[car_tok, a : a + recent.feats["pts"].shape[0]]
pos = align_memory(
    recent.geometry["pts"].xyz, relative_pose(frame_t.lidar_to_world, recent.lidar_to_world), True
)
heat = (255 * (att / att.max()).numpy()[:, None] * np.array([1.0, 0.6, 0.1])).astype(np.uint8)
rr.log("world/ego/attention_of_car_token", rr.Points3D(pos.numpy(), radii=0.6, colors=heat))
top = pos[att.argmax()].numpy()
print(
    f"the current LiDAR token at the car looks hardest at a memory token of frame {recent.frame_idx} that sits "
    f"{np.linalg.norm(top - car_t.mean(0)):.1f} m from the car (after alignment)"
)

# %% With and without ego-motion, end to end. The same weights, tracking the same click, with Eq. 8's
# transform switched off (the "w/o ego-motion" row of Table 6; evaluate.py's --variant no-ego does
# this at scale). On a short clip at 8 m/s the memory is only a few metres off, so expect small
# differences here; over longer gaps (prompted frames far in the past) they grow.
nb.section("tracking with and without ego-motion")
_, ious_no = track(False)
nb.print_table(
    [
        {
            "frame": t,
            "LiDAR IoU % (ego)": 100 * ious_ego[t][1],
            "LiDAR IoU % (no ego)": 100 * ious_no[t][1],
            "image IoU % (ego)": 100 * ious_ego[t][0],
            "image IoU % (no ego)": 100 * ious_no[t][0],
        }
        for t in sorted(ious_ego)
    ],
    fmt=".1f",
)
if not trained:
    print("(untrained model: the IoUs are meaningless; the geometry above is not)")

# %% A still post, kept by the geometry. The decoder works at stride 4 of the model image, so a post
# two or three pixels wide is a column of cells that it thins away within a few frames (on dev, the
# decoder alone follows posts at 0.22 image IoU, cars at 0.74). A still object given an image mask
# needs nothing learned to be followed: the ego-motion says where it went. The predictor moves the
# given mask by the ego-motion at the camera's resolution (a plane at the median depth of the LiDAR
# points the mask shows), clears what a LiDAR point in front hides, and adds it to the returned
# mask; a post returns it alone (SAM4DPredictor(still_geometry=True), the default; mask_carry.still_mask).
# What it tracks, carries and remembers stays the decoder's. A test-split scene with a lamp post:
nb.section("a still post: the decoder alone and the given mask moved by the ego-motion")
post_seq = generate_sequence(SceneConfig(seed=3002, num_frames=NUM_FRAMES))
p0 = post_seq.frames[0]
posts = [i.id for i in post_seq.instances if post_seq.class_name(i.class_id) == "pole" and not i.dynamic
         and (p0.instance_maps["FRONT"] == i.id).sum() >= 100 and (p0.point_instance == i.id).sum() >= 10]
post = max(posts, key=lambda i: (p0.instance_maps["FRONT"] == i).sum())
given = p0.instance_maps["FRONT"] == post
print(f"post {post}: {given.sum()} pixels, {mask_width(given):.0f} px wide, "
      f"{(p0.point_instance == post).sum()} LiDAR points on frame 0; prompted by its image mask alone")
runs = {}
for name, pred in (("decoder alone", SAM4DPredictor(model, device=predictor.device, still_geometry=False)),
                   ("still_geometry", predictor)):
    st = pred.init_state(post_seq)
    pred.add_new_mask(st, 0, post, given)
    runs[name] = {t: logits["img"][0].numpy() > 0 for t, _, logits in pred.propagate_in_video(st)}
truth_post = {t: post_seq.frames[t].instance_maps["FRONT"] == post for t in runs["decoder alone"]}
nb.print_table([{"frame": t, **{f"{n}: image IoU %": 100 * iou(runs[n][t], truth_post[t]) for n in runs}}
                for t in sorted(truth_post)], fmt=".1f")
ys, xs = np.nonzero(truth_post[T_LAST] | given)
y0, y1 = max(0, ys.min() - 12), min(given.shape[0], ys.max() + 13)
x0, x1 = max(0, xs.min() - 24), min(given.shape[1], xs.max() + 25)


def hits(image, pred, gt):
    """The image with the mask's hits yellow, its extra pixels red and what it missed green."""
    out = image.copy()
    out[pred & gt], out[pred & ~gt], out[gt & ~pred] = (255, 230, 0), (230, 30, 30), (40, 220, 60)
    return out


tiles = [hits(post_seq.frames[T_LAST].images["FRONT"], runs[n][T_LAST], truth_post[T_LAST])[y0:y1, x0:x1]
         .repeat(3, 0).repeat(3, 1) for n in runs]
strip = nb.out_path("still_post.png")
save_strip(strip, tiles, ncols=2, labels=[f"{n}, frame {T_LAST}" for n in runs])
print("in the figure: yellow the mask's hits, red its extra pixels, green what it missed. The decoder keeps the\n"
      "part of the post the LiDAR's beams cover; the moved mask keeps all of it, a pixel off at one side: a binary\n"
      "mask warped by the ego-motion lands up to a pixel from where the post's pixel centres fall, which on a post\n"
      "2-3 pixels wide is what its IoU loses")
nb.image(strip, "figures/still_post")

# %% Exercise 1: the ego-motion. Complete `my_relative_pose(L_t, L_src)`: the 4x4 transform that
# maps points of LiDAR frame src into LiDAR frame t, given both ego poses (lidar_to_world).
nb.section("exercises")


def my_relative_pose(lidar_to_world_t, lidar_to_world_src):
    raise NotImplementedError


check("relative_pose", my_relative_pose)

# %% Exercise 2: moving memory positions (Eq. 8). Complete `my_align_memory(xyz, T)`: memory
# positions (S, 3) recorded in frame t' moved into frame t by T = T_{t<-t'} (4, 4).


def my_align_memory(xyz, T_t_from_src):
    raise NotImplementedError


check("align_memory", my_align_memory)

# %% Exercise 3: where a still pixel was. The mask carry can move a still object's image mask by the
# ego-motion instead of the optical flow (`SAM4DConfig(carry_warp="still")`, `mask_carry.py`).
# Complete `my_ego_sources(uv, depth, K, camera_to_lidar, T_prev_from_t)`: current-image pixels
# (N, 2) at camera z-depths (N,) that show something standing still -> their pixels (N, 2) in the
# previous image. Lift them (Eq. 2), move them by the ego-motion T_prev_from_t (4, 4, current LiDAR
# frame -> previous one), project them again (the camera moved with the car: same K and extrinsics).


def my_ego_sources(uv, depth, K, camera_to_lidar, T_prev_from_t):
    raise NotImplementedError


check("ego_sources", my_ego_sources)

# %% Exercise 4: the points a mask shows. still_geometry needs an object's LiDAR points on its
# prompted frame; given only its image mask, they are the points that mask shows. Complete
# `my_mask_points(mask, points, K, camera_to_lidar)`: the points (N, 3) whose projections (nearest
# pixel, `geometry.project`) fall inside the (H, W) mask and in front of the camera (z > 0.1), within
# the depth window [z_near - 0.5, z_near + 4] m, z_near the 0.1 quantile of those points' depths
# (the wall behind a loose mask's edge projects into it too); none when fewer than 3 fall inside.


def my_mask_points(mask, points, K, camera_to_lidar):
    raise NotImplementedError


check("mask_points", my_mask_points)

# %% Exercise 5: a bound on a tracked LiDAR mask. The decoder's mask of a tracked car spreads onto
# an untracked car that comes alongside (they share stride-16 tokens), and the carry then keeps the
# spread for good. The scan itself says where one surface ends: the predictor (`cluster_bound`,
# on by default) keeps only the mask's points on clusters its carry (the seeds) reaches. Complete
# `my_carry_bound(mask, seeds, points)` -> (N,) bool, the mask's points to switch off: take the
# scan's points inside the bird's-eye box of the mask and the seeds grown by 1 m, leave out the
# ground (below their 10th-percentile height + 0.3 m), link the rest into clusters (two points
# within 0.5 m are one surface: `geometry.dbscan(p, eps=0.5, min_samples=1)`), and return the mask's
# points on clusters that hold no seed; nothing when no cluster holds one. On the dev split this
# took the first-frame mask row from 70.5 / 74.4 to 71.1 / 75.7 (image / LiDAR mIoU). The same
# clusters also say where the decoder left holes: `mask_carry.bound_clusters` returns, beside the
# drop, the rest of each seeded cluster the mask holds half of (`cluster_fill`), which took the row
# on to 72.6 / 78.3. Going further: change `my_carry_bound` to return that fill too, and find a
# rule that keeps a touching neighbour (a bush against a parked car) out of it.


def my_carry_bound(mask, seeds, points):
    raise NotImplementedError


check("carry_bound", my_carry_bound)

nb.finish(args)
