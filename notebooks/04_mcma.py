"""04 · MCMA: the memory bank, ego-motion alignment, memory attention (paper Sec. 4.4, Eq. 6-9).

Motion-aware Cross-modal Memory Attention conditions the current frame's tokens of each modality
on itself (Eq. 6), on the other modality (Eq. 7) and on memory of earlier frames (Eq. 9). The
memory stores features *with their 3D positions*; at frame t a position recorded at frame t' is
moved by the ego-motion T_{t<-t'} and re-encoded with UMPE (Eq. 8):

    M^{t<-t'} = M^{t'} + Phi(T_{t<-t'} x),      T_{t<-t'} = inv(L_t) L_t'   (L = lidar_to_world)

so that a parked car remembered 10 m ahead is looked for where it is *now*, 10 m closer. In the
predictor (the paper's, as SAM2's video predictor) a tracked frame has no prompt at all: the
decoder reads the object from the memory-conditioned tokens alone, so whatever it finds, memory
attention brought it there. This notebook opens that attention up on a tracked frame.

    python notebooks/04_mcma.py [--quick] [--checkpoint CKPT] [--save F | --serve | --connect]

With no Rerun flag the recording goes to out/notebooks/04_mcma.rrd (headless machines): open it
with `rerun out/notebooks/04_mcma.rrd`.
"""

# %% Setup: a scene, the model, a parked car given by its true masks on frame 0 (the semi-supervised
# protocol of Table 2), then propagation. The encoders' output of a frame does not depend on the
# memory, so every run below shares one feature cache (`state.features`) and only memory differs.
import numpy as np
import rerun as rr
import torch
import torch.nn.functional as F
from scipy.spatial import cKDTree

from data_synth import SceneConfig, generate_sequence
from data_synth.view import log_sequence
from sam4d_lite import notebook as nb
from sam4d_lite.cli import choose_car
from sam4d_lite.evaluate import GROUND_CLASSES
from sam4d_lite.exercises import check
from sam4d_lite.modeling.geometry import relative_pose
from sam4d_lite.modeling.mcma import align_memory
from sam4d_lite.modeling.memory import MemoryBank
from sam4d_lite.metrics import iou
from sam4d_lite.predictor import SAM4DPredictor
from sam4d_lite.projection import ego_sources
from sam4d_lite.viz import log_masks, overlay_masks, save_strip

args = nb.start("04_mcma", __doc__)
torch.set_grad_enabled(False)  # we only look: the predictor's cached features are inference tensors
NUM_FRAMES = 6 if args.quick else 20
T_LAST = NUM_FRAMES - 1
predictor, trained = nb.load_predictor(args.checkpoint)
model = predictor.model
seq = generate_sequence(SceneConfig(seed=3001, num_frames=NUM_FRAMES))
log_sequence(seq, instances=False)
fr0, fr_t = seq.frames[0], seq.frames[T_LAST]


def seen(i: int) -> bool:
    """Seen by both sensors on frame 0 and by the camera on the last frame."""
    return ((fr0.instance_maps["FRONT"] == i).sum() >= 150 and (fr0.point_instance == i).sum() >= 30
            and (fr_t.instance_maps["FRONT"] == i).sum() >= 150)


cars = [i for i in seq.instances if seq.class_name(i.class_id) == "car" and seen(i.id)]
# A parked car if there is one: its motion in the LiDAR frame is the ego's motion only, which Eq. 8 undoes.
cars = [i for i in cars if not i.dynamic] or cars
car = max((i.id for i in cars), key=lambda i: (fr0.instance_maps["FRONT"] == i).sum()) if cars else choose_car(seq, "FRONT")
features = predictor.init_state(seq, cache_size=NUM_FRAMES).features  # shared by every run


def track(pred: SAM4DPredictor, use_ego_motion: bool = True, log: bool = False):
    """Give the car's true frame-0 masks, propagate; returns the state and, per tracked frame t,
    (image IoU, LiDAR IoU, an image mask found, a LiDAR mask found)."""
    model.config.use_ego_motion = use_ego_motion  # read by model.memory_tokens at every step
    state = pred.init_state(seq, cache_size=NUM_FRAMES)
    state.features = features
    pred.add_new_mask(state, 0, car, fr0.instance_maps["FRONT"] == car, modality="img")
    pred.add_new_mask(state, 0, car, fr0.point_instance == car, modality="pts")
    ious = {}
    for t, ids, logits in pred.propagate_in_video(state):
        if t > 0:
            m_img, m_pts = logits["img"][0].numpy() > 0, logits["pts"][0].numpy() > 0
            ious[t] = (
                iou(m_img, seq.frames[t].instance_maps["FRONT"] == car),
                iou(m_pts, seq.frames[t].point_instance == car),
                bool(m_img.any()),
                bool(m_pts.any()),
            )
        if log:
            log_masks(rr, seq, t, "FRONT", ids, (logits["img"] > 0).numpy(), (logits["pts"] > 0).numpy())
    model.config.use_ego_motion = True
    return state, ious


state, ious_full = track(predictor, log=True)
obj = state.objects[car]
print(f"{'moving' if seq.instance(car).dynamic else 'parked'} car {car}: {(fr0.instance_maps['FRONT'] == car).sum()} "
      f"pixels, {(fr0.point_instance == car).sum()} LiDAR points on frame 0; tracked over frames 1-{T_LAST}")

# %% The memory bank. Per object, SAM4D keeps two FIFO queues: up to M prompted frames and the N
# most recent unprompted ones (Sec. 4.2). Each entry holds the memory encoder's features for every
# stride-16 token of both modalities, the tokens' 3D geometry (LiDAR voxel centres; image tokens
# lifted at the depth bins, with their depth weights) and the frame's ego pose, plus one object
# pointer per modality. Memory attention is where a CPU budget goes: the token count below is what
# every current token attends to.
nb.section("the memory bank")
print(
    f"M = {obj.bank.max_prompted} prompted, N = {obj.bank.max_unprompted} unprompted; the bank holds frames "
    f"{sorted(obj.bank.entries)}"
)
selected = obj.bank.select(T_LAST)  # what frame T_LAST attended to
n_ptr = model.config.d_model // model.config.mem_dim  # pointer tokens per entry
nb.print_table(
    [
        {
            "frame": e.frame_idx,
            "prompted": e.is_prompted,
            "image tokens": e.feats["img"].shape[0],
            "LiDAR tokens": e.feats["pts"].shape[0],
            "mem_dim": e.feats["img"].shape[1],
            "pointer tokens": n_ptr,
        }
        for e in selected
    ]
)
frame_t = predictor.frame_features(state, T_LAST)
mem = model.memory_tokens(frame_t, [selected])
for m, mm in mem.items():
    print(
        f"memory of {m}: {mm.num_tokens} tokens (spatial tokens of {len(selected)} frames + {n_ptr} pointer "
        f"tokens per frame); {frame_t.tokens[m].shape[1]} current tokens attend to them"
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
rr.set_time("frame", sequence=T_LAST)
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
    rr.log(
        f"world/ego/memory_frame0_{'aligned' if ego else 'raw'}",
        rr.Points3D(
            align_memory(e0.geometry["pts"].xyz, T, ego).numpy(),
            radii=0.4,
            colors=[80, 220, 120] if ego else [230, 70, 70],
        ),
    )
rr.log("world/ego/current_tokens", rr.Points3D(frame_t.geometry["pts"].xyz.numpy(), radii=0.25, colors=[240, 240, 240]))
nb.print_table(rows)
print(
    f"the ego moved {np.linalg.norm(T[:3, 3]):.1f} m and turned {np.degrees(np.arctan2(T[1, 0], T[0, 0])):.2f} deg "
    f"between frame 0 and frame {T_LAST}"
)

# %% The same in the image. An image token is stored with its pixel's ray lifted at the depth bins;
# Eq. 8 moves those 3D points. For one pixel with a known depth that is: lift it (Eq. 2), move it
# by the ego-motion, project it again (`projection.ego_sources`, Exercise 3). The pixels of frame t
# that show a static thing (parked cars, poles, trees, buildings; not the road), at their true
# depths, are sent back to frame 0: moved, they land on the same thing there; left where they are,
# fewer do (the nearer the thing, the more it has moved in the image).
cam = seq.cameras["FRONT"]
ground = {c.id for c in seq.classes if c.name in GROUND_CLASSES}
static = [i.id for i in seq.instances if not i.dynamic and i.class_id not in ground]
inst_t = fr_t.instance_maps["FRONT"]
vs, us = np.nonzero(np.isin(inst_t, static) & (fr_t.depths["FRONT"] > 0))
uv_t = np.stack([us, vs], 1).astype(np.float64)
src = ego_sources(torch.from_numpy(uv_t), torch.from_numpy(fr_t.depths["FRONT"][vs, us].astype(np.float64)), cam.K,
                  cam.camera_to_lidar, relative_pose(fr0.lidar_to_world, fr_t.lidar_to_world)).numpy()


def same_thing_at_frame0(uv: np.ndarray) -> float:
    """The share of frame-t pixels whose position ``uv`` (P, 2) in frame 0's image shows the same instance."""
    u, v = np.floor(uv[:, 0] + 0.5).astype(int), np.floor(uv[:, 1] + 0.5).astype(int)
    ok = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    hit = np.zeros(len(uv), bool)
    hit[ok] = fr0.instance_maps["FRONT"][v[ok], u[ok]] == inst_t[vs[ok], us[ok]]
    return float(hit.mean()) if len(uv) else float("nan")


nb.print_table([{f"{len(us)} static pixels of frame {T_LAST}": "where they are",
                 "same thing in frame 0 %": 100 * same_thing_at_frame0(uv_t)},
                {f"{len(us)} static pixels of frame {T_LAST}": "moved by ego_sources",
                 "same thing in frame 0 %": 100 * same_thing_at_frame0(src)}], fmt=".1f")

# %% Memory attention, opened up. Eq. 9 is scaled dot-product attention: the query of a current token
# is W_q x + g P_t (its UMPE, times a learned gain g, added after the projection), the key of a memory
# token W_k M + g (Phi(T x') + a temporal encoding), the value W_v M. The positions' channels are
# interleaved across the heads first (`mcma.interleave_heads`): UMPE lays them out axis by axis, and
# a head that saw only the x axis would match every token of a column equally. `ModalityBlock.attend_memory` calls `Attention` with those
# pieces; a forward pre-hook on each layer's `mem_attn` receives them, and we recompute the weights
# softmax(q k^T / sqrt(d)) per head from the module's own projections (and check them against the
# module's output). Then: of the attention of the current tokens *on the car*, how much lands on the
# memory tokens *inside the car's stored masks* (what the memory encoder was given on each frame),
# against the share of the memory those tokens are (what uniform attention would give). The same
# weights with Eq. 8 switched off (`use_ego_motion=False`) see the memory where it was recorded.
nb.section("memory attention on a tracked frame")


def attention(frame, entries, use_ego_motion: bool) -> dict:
    """{(layer, modality): (L current, S memory) weights, averaged over heads} of one object's memory
    attention on ``frame``, and the largest difference between the recomputed and the module's output."""
    weights, err = {}, []

    def hooks(key):
        def pre(module, a, kw):
            q = module.q_proj(a[0]) + kw["q_pos"]
            k = module.k_proj(a[1]) + kw["k_pos"]
            v = module.v_proj(a[2])
            H = module.num_heads
            qh, kh, vh = (x[0].unflatten(-1, (H, -1)).transpose(0, 1) for x in (q, k, v))  # (H, n, d)
            w = torch.softmax(qh @ kh.transpose(-1, -2) / qh.shape[-1] ** 0.5, dim=-1)  # (H, L, S)
            weights[key] = w.mean(0)
            module._recomputed = module.out_proj((w @ vh).transpose(0, 1).flatten(1))

        def post(module, a, kw, out):
            err.append(float((out[0] - module._recomputed).abs().max()))

        return pre, post

    handles = []
    for li, layer in enumerate(model.mcma.layers):
        for m in model.modalities:
            pre, post = hooks((li, m))
            handles += [layer[m].mem_attn.register_forward_pre_hook(pre, with_kwargs=True),
                        layer[m].mem_attn.register_forward_hook(post, with_kwargs=True)]
    model.config.use_ego_motion = use_ego_motion
    try:
        model.condition(frame, [entries])
    finally:
        model.config.use_ego_motion = True
        for h in handles:
            h.remove()
    return weights, max(err)


def token_cover(m: str, probs: torch.Tensor, frame) -> torch.Tensor:
    """How much of each stride-16 token of modality m a mask covers, in [0, 1]: image probabilities
    (any resolution) area-averaged onto the token grid; per-point probabilities averaged over the
    points of each LiDAR token."""
    if m == "img":
        h, w = frame.image.s16.shape[-2:]
        return F.adaptive_avg_pool2d(probs.float()[None, None], (h, w)).flatten()
    rows = frame.lidar.point_to_s16
    ok = rows >= 0
    n = frame.lidar.s16.feats.shape[0]
    total = torch.zeros(n).index_add_(0, rows[ok], probs.float()[ok])
    return total / torch.zeros(n).index_add_(0, rows[ok], torch.ones(int(ok.sum()))).clamp(min=1)


def stored_cover(m: str) -> torch.Tensor:
    """Over the memory tokens of modality m (every selected entry's spatial tokens, then the pointer
    tokens): how much of each the car's stored mask covers (pointers: 0)."""
    parts = [token_cover(m, torch.sigmoid(obj.results[e.frame_idx].logits[m].float()),
                         predictor.frame_features(state, e.frame_idx)) for e in selected]
    return torch.cat(parts + [torch.zeros(n_ptr * len(selected))])


truth_t = {"img": torch.from_numpy(fr_t.instance_maps["FRONT"] == car), "pts": torch.from_numpy(fr_t.point_instance == car)}
query_cover = {m: token_cover(m, truth_t[m], frame_t) for m in model.modalities}
mem_cover = {m: stored_cover(m) for m in model.modalities}
runs = {ego: attention(frame_t, selected, ego) for ego in (True, False)}
print(f"recomputed weights reproduce the module's output to {max(e for _, e in runs.values()):.1e}")
rows = []
for ego in (True, False):
    for (layer, m), w in runs[ego][0].items():
        c, qc = mem_cover[m], query_cover[m]
        on_car = float(((qc[:, None] * w).sum(0) / qc.sum().clamp(min=1e-6)) @ c)  # the car's queries, on average
        off_car = float((((1 - qc)[:, None] * w).sum(0) / (1 - qc).sum().clamp(min=1e-6)) @ c)
        rows.append({"Eq. 8": "on" if ego else "off", "modality": m, "layer": layer,
                     "memory held by the car %": 100 * float(c.mean()),
                     "car queries -> car memory %": 100 * on_car,
                     "other queries -> car memory %": 100 * off_car,
                     "car queries / uniform": on_car / max(float(c.mean()), 1e-12)})
nb.print_table(rows, fmt=".2f")
print("read a row: uniform attention puts 'memory held by the car %' of each query's mass on the car's stored\n"
      "tokens (ratio 1); a memory that tracks puts more there from the car's own queries than from the others")

# %% The attention maps as pictures. For each memory frame, the first layer's attention of the car's
# current image tokens over that frame's image tokens, as a heat map on that frame's camera image
# (bright = looked at; one scale for all frames of a row), the car's stored mask outlined; the first
# row with Eq. 8, the second without. In Rerun: `attention/...` images, and the LiDAR's attention
# (the current car token over frame 0's LiDAR tokens, at their aligned positions) in the 3D view.
h16, w16 = frame_t.image.s16.shape[-2:]
sizes = [e.feats["img"].shape[0] for e in selected]
bounds = np.cumsum([0, *sizes])
tiles, labels = [], []
for ego in (True, False):
    w = runs[ego][0][(0, "img")]
    a = ((query_cover["img"][:, None] * w).sum(0) / query_cover["img"].sum().clamp(min=1e-6)).numpy()
    top = max(a[: bounds[-1]].max(), 1e-12)
    for e, lo, hi in zip(selected, bounds[:-1], bounds[1:]):
        heat = torch.from_numpy(a[lo:hi].reshape(h16, w16) / top)[None, None].float()
        heat = F.interpolate(heat, size=(cam.height, cam.width), mode="nearest")[0, 0].numpy()
        img = seq.frames[e.frame_idx].images["FRONT"].astype(np.float32)
        tile = (0.35 * img + 0.65 * heat[..., None] * np.array([255.0, 200.0, 40.0])).clip(0, 255).astype(np.uint8)
        stored = torch.sigmoid(obj.results[e.frame_idx].logits["img"].float())[None, None]
        stored = F.interpolate(stored, size=(cam.height, cam.width), mode="bilinear")[0, 0].numpy() > 0.5
        tile = overlay_masks(tile, np.zeros((0, *stored.shape), bool), gt=stored[None])
        tag = "eq8_on" if ego else "eq8_off"
        rr.log(f"attention/{tag}/frame_{e.frame_idx}", rr.Image(tile), static=True)
        tiles.append(tile)
        labels.append(f"{'Eq. 8' if ego else 'no Eq. 8'}: frame {e.frame_idx}{'*' if e.is_prompted else ''}")
strip = nb.out_path("memory_attention.png")
save_strip(strip, tiles, ncols=len(selected), labels=labels)
nb.image(strip, "figures/memory_attention")
print("(* = prompted frame)")

tree = cKDTree(frame_t.geometry["pts"].xyz.numpy())
car_tok = int(tree.query(fr_t.points[fr_t.point_instance == car].mean(0))[1])
k0 = next(i for i, e in enumerate(selected) if e.frame_idx == 0)
lo = sum(e.feats["pts"].shape[0] for e in selected[:k0])
att = runs[True][0][(0, "pts")][car_tok, lo: lo + e0.feats["pts"].shape[0]]
pos = align_memory(e0.geometry["pts"].xyz, T, True)
heat = (255 * (att / att.max().clamp(min=1e-12)).numpy()[:, None] * np.array([1.0, 0.6, 0.1])).astype(np.uint8)
rr.set_time("frame", sequence=T_LAST)
rr.log("world/ego/attention_of_car_token", rr.Points3D(pos.numpy(), radii=0.6, colors=heat))
top = pos[int(att.argmax())].numpy()
print(f"the current LiDAR token at the car looks hardest at a frame-0 memory token "
      f"{np.linalg.norm(top - fr_t.points[fr_t.point_instance == car].mean(0)):.1f} m from the car (after alignment)")

# %% Ablations: what the memory is worth. The same weights, the same frame-0 masks, tracked with
# (a) the full memory (N + M frames), (b) an empty bank (no memory at all: tracked frames see only
# `no_mem_embed`), (c) a bank of only the prompted frame, (d) the full memory with Eq. 8 switched
# off (the "w/o ego-motion" row of Table 6; `evaluate --variant no-ego` does this at scale). A bank
# rule is a `MemoryBank` subclass passed as `bank_cls` (notebook 09). The figures are mean IoU over
# the tracked frames 1..T of this one car: what the checkpoint you run does, not a benchmark.
nb.section("ablations: tracked-frame IoU")


class EmptyBank(MemoryBank):
    """Stores everything, attends to nothing."""

    def select(self, frame_idx, reverse=False):
        return []


class PromptedOnlyBank(MemoryBank):
    """Attends to the prompted frames only."""

    def select(self, frame_idx, reverse=False):
        return [e for e in super().select(frame_idx, reverse) if e.is_prompted]


variants = {
    "full memory (N + M)": ious_full,
    "empty bank": track(SAM4DPredictor(model, device=predictor.device, bank_cls=EmptyBank))[1],
    "prompted frame only": track(SAM4DPredictor(model, device=predictor.device, bank_cls=PromptedOnlyBank))[1],
    "full memory, no Eq. 8": track(predictor, use_ego_motion=False)[1],
}
nb.print_table(
    [
        {
            "memory": name,
            "image IoU %": 100 * np.mean([v[0] for v in ious.values()]),
            "LiDAR IoU %": 100 * np.mean([v[1] for v in ious.values()]),
            f"image IoU % @ {T_LAST}": 100 * ious[T_LAST][0],
            f"LiDAR IoU % @ {T_LAST}": 100 * ious[T_LAST][1],
            "frames found (image, LiDAR)": f"{sum(v[2] for v in ious.values())}, {sum(v[3] for v in ious.values())}",
        }
        for name, ious in variants.items()
    ],
    fmt=".1f",
)
if not trained:
    print("(untrained model: the IoUs and attention shares are meaningless; the geometry above is not)")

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

# %% Exercise 3: where a still pixel was (Eq. 8 for one pixel, as in the image cell above). Complete
# `my_ego_sources(uv, depth, K, camera_to_lidar, T_prev_from_t)`: current-image pixels (N, 2) at
# camera z-depths (N,) that show something standing still -> their pixels (N, 2) in the previous
# image. Lift them (Eq. 2), move them by the ego-motion T_prev_from_t (4, 4, current LiDAR frame ->
# previous one), project them again (the camera moved with the car: same K and extrinsics).
# Checked against `sam4d_lite.projection.ego_sources`.


def my_ego_sources(uv, depth, K, camera_to_lidar, T_prev_from_t):
    raise NotImplementedError


check("ego_sources", my_ego_sources)

nb.finish(args)
