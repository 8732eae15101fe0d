"""03 · UMPE: one positional space for image tokens and LiDAR voxels (paper Sec. 4.3, Eq. 1-5).

For the image and the LiDAR to attend to each other (MCMA, notebook 04) and for a click in one
to select the other (notebook 05), a pixel and the LiDAR point it sees must get *close*
positional encodings. UMPE gives every token two terms:

- a modality-specific sinusoidal prior: SinPE2D(u, v) for image tokens (Eq. 1), SinPE3D(x, y, z)
  for LiDAR tokens (Eq. 4);
- a shared 3D term: the image token is lifted into the LiDAR frame at K depth bins (Eq. 2,
  x = T_c^l K^-1 [u d, v d, d, 1]^T) and gets sum_k w_k MLP(x_k), weighted by a predicted depth
  distribution (Eq. 3); the LiDAR token gets MLP(x) of its own position (Eq. 5) - the *same* MLP.

    python notebooks/03_umpe.py [--quick] [--checkpoint CKPT] [--save F | --serve | --connect]

With no Rerun flag the recording goes to out/notebooks/03_umpe.rrd (headless machines): open it
with `rerun out/notebooks/03_umpe.rrd`.
"""

# %% Setup. We use the trained model's UMPE when the checkpoint exists (an untrained one otherwise:
# every comparison below still holds, because it is about *which function* encodes each token).
import math

import numpy as np
import rerun as rr
import torch
import torch.nn.functional as F

from data_synth import SceneConfig, generate_sequence
from data_synth.classes import CAR
from data_synth.view import log_sequence
from sam4d_lite import notebook as nb
from sam4d_lite.exercises import check
from sam4d_lite.modeling.geometry import lift, project
from sam4d_lite.modeling.frame import FrameInput, camera_to_model_pixels, scale_intrinsics
from sam4d_lite.modeling.umpe import MLP3D, sine_encoding

args = nb.start("03_umpe", __doc__)
predictor, trained = nb.load_predictor(args.checkpoint)
model = predictor.model
umpe = model.umpe
S = model.config.image_size
seq = generate_sequence(SceneConfig(seed=3, num_frames=1))
fr, cam = seq.frames[0], seq.cameras["FRONT"]
log_sequence(seq)
K_model = scale_intrinsics(torch.tensor(cam.K, dtype=torch.float32), S / cam.width, S / cam.height)
plt = nb.matplotlib()


def centred_cos(a, b):
    """Cosine similarity after removing each set's mean encoding (a shared offset is not agreement)."""
    return F.cosine_similarity(a - a.mean(0), b - b.mean(0), dim=-1)


# %% The sinusoidal prior (Eq. 1, Eq. 4). Each coordinate in [0, 1] gets interleaved sin/cos at
# frequencies f_j = 2 pi / T^(2j / F) (T = 10000, F channels per axis): fast ones tell neighbours
# apart, slow ones keep far positions distinct. The dot product of two encodings depends only on
# their distance. The SAM4D public code writes the exponent as `T ** 2 * j / F`; Python reads that
# as (T^2) j / F, so the "frequencies" collapse to ~1e-7 (and j = 0 divides by zero): every
# channel is then flat, and the prior says nothing about position.
nb.section("SinPE")
xs = torch.linspace(0, 1, 200)[:, None]
enc = sine_encoding(xs, 32)
j = torch.arange(16, dtype=torch.float32)
with np.errstate(all="ignore"):
    a_bug = xs[..., None] * (2 * math.pi / (10000.0**2 * j / 32))
    enc_bug = torch.stack((a_bug.sin(), a_bug.cos()), -1).flatten(-3)
sim = enc @ enc.T
print(
    f"encoding of 200 positions: {tuple(enc.shape)}; frequencies {2 * math.pi:.2f} ... "
    f"{2 * math.pi / 10000 ** (30 / 32):.2e} rad per unit"
)
print(
    f"the precedence bug: {int(torch.isnan(enc_bug).any(0).sum())} NaN channels, the other channels vary by at most "
    f"{float(torch.nan_to_num(enc_bug).std(0).max()):.1e} across positions"
)
fig, ax = plt.subplots(1, 3, figsize=(13, 3.2))
ax[0].imshow(enc.T, aspect="auto", cmap="RdBu")
ax[0].set(title="SinPE of x in [0, 1] (32 channels)", xlabel="position", ylabel="channel")
ax[1].imshow(sim, cmap="viridis")
ax[1].set(title="dot product of two positions' encodings", xlabel="position", ylabel="position")
ax[2].imshow(torch.nan_to_num(enc_bug, nan=0.0).T, aspect="auto", cmap="RdBu", vmin=-1, vmax=1)
ax[2].set(title="with the precedence bug (NaN shown as 0)", xlabel="position")
nb.figure(fig, "sinpe")

# %% Lifting with depths (Eq. 2). An image token at pixel (u, v) has no depth, so UMPE lifts it
# at K log-spaced depth bins along its ray, into the LiDAR frame. These are the stride-16 tokens
# of the model image, each a frustum of K points; in Rerun they sit among the LiDAR points. A depth
# head (a 1x1 conv on the image features) predicts how much each bin weighs.
nb.section("lifting with depths")
h = w = S // 16
uv_norm, xyz_bins = umpe.lift_grid(h, w, K_model, cam.camera_to_lidar, S)
print(
    f"{h}x{w} image tokens x {umpe.num_bins} depth bins {umpe.depth_values.numpy().round(1).tolist()} m "
    f"-> {tuple(xyz_bins.shape)} lifted points"
)
bin_colors = (plt.cm.viridis(np.linspace(0, 1, umpe.num_bins))[:, :3] * 255).astype(np.uint8)
rr.set_time("frame", sequence=0)
rr.log(
    "world/ego/token_frustums",
    rr.Points3D(xyz_bins.reshape(-1, 3).numpy(), radii=0.25, colors=np.tile(bin_colors, (h * w, 1))),
)

# %% The shared 3D space. Take every LiDAR point the FRONT camera sees (projected, with the camera's
# depth equal to the point's: the same surface). Encode the point as a LiDAR token, MLP(x), and its
# pixel as an image token, sum_k w_k MLP(x_k), with four choices of depth weights: the true depth
# exactly, the one-hot nearest bin, the model's predicted distribution, and uniform (no idea).
# A matched pair should be far more similar than a random pair. Then break the design: give the
# image its *own* MLP (a second MLP3D), as two separate positional encoders would. The matched
# pairs lose all their similarity: the two modalities' positions no longer live in one space,
# and nothing ties a pixel to the point it sees.
nb.section("a pixel and the point it sees")
uv, z = project(fr.points.astype(np.float64), cam.K, cam.camera_to_lidar)
px = np.round(uv).astype(int)
ok = (z > 1) & (px[:, 0] >= 0) & (px[:, 0] < cam.width) & (px[:, 1] >= 0) & (px[:, 1] < cam.height)
d_img = fr.depths["FRONT"][px[:, 1].clip(0, cam.height - 1), px[:, 0].clip(0, cam.width - 1)]
seen = ok & (np.abs(d_img - z) < 0.1)
xyz = torch.from_numpy(fr.points[seen])
uv_cam, depth = uv[seen], d_img[seen]
uv_model = camera_to_model_pixels(torch.tensor(uv_cam, dtype=torch.float32), S / cam.width, S / cam.height)
with torch.no_grad():
    bins = umpe.lift_pixels(uv_model, K_model, cam.camera_to_lidar)  # (P, K, 3)
    mlp_bins = umpe.mlp_3d(bins)
    feats = model.encode_frame(FrameInput.from_sequence(seq, 0, "FRONT"))
    weights = {
        "predicted depth": feats.depth_weights_at(uv_model),
        "nearest bin (one-hot)": F.one_hot(
            umpe.depth_bin_targets(torch.tensor(depth)), umpe.num_bins
        ).float(),
        "uniform": torch.full((len(xyz), umpe.num_bins), 1 / umpe.num_bins),
    }
    e_pts = umpe.mlp_3d(xyz)
    x_true = torch.from_numpy(lift(uv_cam, depth, cam.K, cam.camera_to_lidar)).float()
    e_img = {"true depth (exact)": umpe.mlp_3d(x_true)}
    e_img.update({k: (w_[..., None] * mlp_bins).sum(-2) for k, w_ in weights.items()})
    torch.manual_seed(1)
    own_mlp = MLP3D(
        d_model=umpe.d_model,
        point_range=model.config.point_range,
        hidden=umpe.mlp_3d.net[0].out_features,
        num_octaves=umpe.mlp_3d.num_octaves,
    )
    e_img["true depth, image has its own MLP"] = own_mlp(x_true)
perm = torch.randperm(len(xyz), generator=torch.Generator().manual_seed(0))
rows = [
    {
        "image token encoded with": k,
        "matched pairs": float(centred_cos(e, e_pts).mean()),
        "random pairs": float(centred_cos(e[perm], e_pts).mean()),
    }
    for k, e in e_img.items()
]
print(
    f"{len(xyz)} LiDAR points seen by the camera (median depth {np.median(depth):.1f} m); "
    "centred cosine similarity of the 3D (MLP) term:"
)
nb.print_table(rows)
if not trained:
    print("(untrained depth head: 'predicted depth' is uniform until the model is trained)")

# %% Where does a LiDAR point's position point to in the image? For one point on an object, compare
# its encoding with every token of a 32x32 grid over the image (each token lifted at the depth the
# camera measured there). With the shared MLP the similarity is highest around the pixel the point
# projects to (the cross); with the image's own MLP the map has nothing to do with it. This is the key/query geometry that
# the cross-modal attention of Eq. 7 starts from.
g = 32
rows_, cols_ = np.meshgrid(np.arange(g), np.arange(g), indexing="ij")
tok_uv = np.stack([(cols_ + 0.5) * cam.width / g - 0.5, (rows_ + 0.5) * cam.height / g - 0.5], -1).reshape(
    -1, 2
)
tok_d = fr.depths["FRONT"][np.round(tok_uv[:, 1]).astype(int), np.round(tok_uv[:, 0]).astype(int)]
tok_d = np.where(tok_d > 0, tok_d, 80.0)  # sky: far away
tok_x = torch.from_numpy(lift(tok_uv, tok_d, cam.K, cam.camera_to_lidar)).float()
on_car = fr.point_semantic[seen] == CAR
central = np.abs(uv_cam[:, 0] - cam.width / 2) < cam.width / 4
score = np.abs(depth - 15.0) + 100 * ~(on_car & central)
k = int(np.argmin(score))  # a point on a car near the image centre, about 15 m away
true_tok = int(np.argmin(np.linalg.norm(tok_uv - uv_cam[k], axis=1)))
with torch.no_grad():
    maps = {
        "shared MLP": centred_cos(umpe.mlp_3d(tok_x), umpe.mlp_3d(xyz[k : k + 1]).expand(len(tok_x), -1)),
        "image has its own MLP": centred_cos(
            own_mlp(tok_x), umpe.mlp_3d(xyz[k : k + 1]).expand(len(tok_x), -1)
        ),
    }
fig, ax = plt.subplots(1, 3, figsize=(12, 4))
ax[0].imshow(fr.images["FRONT"])
ax[0].plot(*uv_cam[k], "x", color="red", ms=12, mew=3)
ax[0].set_title(f"the LiDAR point ({depth[k]:.1f} m)")
for a, (name, m) in zip(ax[1:], maps.items()):
    a.imshow(m.reshape(g, g), cmap="magma", extent=(-0.5, cam.width - 0.5, cam.height - 0.5, -0.5))
    a.plot(*uv_cam[k], "x", color="cyan", ms=12, mew=3)
    a.set_title(name)
for a in ax:
    a.axis("off")
nb.figure(fig, "point_to_image")
for name, m in maps.items():
    peak = tok_uv[int(m.argmax())]
    beaten = float((m > m[true_tok]).float().mean())
    print(
        f"{name}: the token under the point beats {100 * (1 - beaten):.1f}% of the {g * g} tokens; "
        f"the most similar one is {np.hypot(*(peak - uv_cam[k])):.0f} px from it"
    )

# %% Exercise 1: SinPE. Complete `my_sine_encoding(x, num_feats, temperature)`: for each of the k
# coordinates of x (..., k), num_feats channels sin(f_j x), cos(f_j x) interleaved, with
# f_j = 2 pi / temperature ** (2 j / num_feats), j = 0 .. num_feats/2 - 1; axis i's channels
# contiguous. Mind the parentheses.
nb.section("exercises")


def my_sine_encoding(x, num_feats, temperature=10000.0):
    raise NotImplementedError


check("sine_encoding", my_sine_encoding)

# %% Exercise 2: lifting (Eq. 2). Complete `my_lift(uv, depth, K, camera_to_lidar)`: pixels (N, 2)
# with z-depths (N,) to LiDAR-frame points (N, 3). Checked against `sam4d_lite.modeling.geometry.lift`.


def my_lift(uv, depth, K, camera_to_lidar):
    raise NotImplementedError


check("lift", my_lift)

nb.finish(args)
