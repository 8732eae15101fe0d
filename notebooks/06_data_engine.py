"""06 · The data engine: pseudo-labels for camera and LiDAR from video masklets (paper Sec. 5.1, supp. B.1).

SAM4D is trained on Waymo-4DSeg, whose labels nobody drew: a 3-step engine made them.

1. **Video masklets.** A vision foundation model (Grounding-DINO + SAM on keyframes, SAM2 between
   them) segments each camera's video; new objects are propagated backward, so ids hold.
2. **4D reconstruction and ray casting.** The LiDAR scans become a voxel map: one static
   background in the world frame, one body-frame voxel set per moving object (through its 3D
   boxes). Camera poses come from PnP; rays from each camera to the voxel centres give a
   pixel <-> voxel table.
3. **Cross-modal fusion.** Masks vote on voxels; DBSCAN on the bird's-eye view keeps the cluster
   with the highest vote rate; cameras' masklets that overlap are merged; voxels label the LiDAR
   points of every frame; a cross-modal IoU scores each masklet.

Here the foundation model is a *noisy oracle*: the generator's truth with the mistakes the paper
names (identity swaps, ragged edges, light spots, misses), so every step can be scored against
the truth.

    python notebooks/06_data_engine.py [--quick] [--save F | --serve | --connect]

With no Rerun flag the recording goes to out/notebooks/06_data_engine.rrd.
"""

# %% Setup. One street; --quick makes it small (8 frames, 128x128 images, 512 LiDAR columns).
import numpy as np
import rerun as rr
import torch

from data_synth import SceneConfig, generate_sequence
from data_synth.view import log_sequence
from sam4d_lite import notebook as nb
from sam4d_lite.engine import (
    EngineConfig,
    NoisyOracle,
    OracleErrors,
    cast_rays,
    evaluate_engine,
    lidar_pixel_correspondences,
    masklets_json,
    pose_error,
    reconstruct_4d,
    run_engine,
    solve_pnp,
    video_masklets,
    vote_rate,
)
from sam4d_lite.engine.fusion import project_masklets, select_main_cluster
from sam4d_lite.engine.masklets import labelled_class_ids
from sam4d_lite.engine.report import label_scores, plot_statistics, summarise
from sam4d_lite.exercises import check
from sam4d_lite.viz import bev_image, overlay_masks

torch.set_num_threads(1)
args = nb.start("06_data_engine", __doc__)
size = ({"num_frames": 8, "image_width": 128, "image_height": 128, "lidar_columns": 512} if args.quick
        else {"num_frames": 30})
seq = generate_sequence(SceneConfig(seed=5, **size))
T, cam = seq.num_frames, seq.cameras["FRONT"]
H, W = cam.height, cam.width
log_sequence(seq)
plt = nb.matplotlib()
truth_img = [f.instance_maps["FRONT"] for f in seq.frames]
print(f"{T} frames, FRONT {W}x{H}, {np.mean([len(f.points) for f in seq.frames]):.0f} LiDAR points per frame, "
      f"{len(seq.instances)} true instances")

# %% Step 1a: the VFM's mistakes. On the first keyframe, the oracle at rate 0 returns the true
# masks; with errors it misses some objects, frays the edges and adds light spots (shown here at
# exaggerated rates; the engine below runs at the modest defaults).
nb.section("step 1: the noisy oracle")
errors = OracleErrors()
print("error rates:", errors.to_dict())
exact = NoisyOracle(seq, errors=errors.scaled(0)).detect("FRONT", 0)
loud = OracleErrors(swap_rate=0.1, edge_rate=0.5, edge_px=2, blob_rate=3.0, miss_rate=0.2)  # to see them
noisy = NoisyOracle(seq, errors=loud, seed=1).detect("FRONT", 0)
print(f"keyframe 0: {len(exact)} true detections; at exaggerated rates {len(noisy)} detections "
      f"({sum(d.score < 1 for d in noisy)} of them light spots)")
fig, ax = plt.subplots(1, 2, figsize=(10, 4.5))
for a, dets, title in ((ax[0], exact, "rate 0: the truth"), (ax[1], noisy, "exaggerated rates")):
    a.imshow(overlay_masks(seq.frames[0].images["FRONT"], np.array([d.mask for d in dets]).reshape(-1, H, W)))
    a.set_title(title)
    a.axis("off")
nb.figure(fig, "oracle_errors")

# %% Step 1b: the keyframe loop (supp. B.1). Keyframes every K = 5 frames: detect, match to the
# masks propagated from the last keyframe, propagate newcomers backward, everyone forward.
# Scored against the truth: IoU over the sequence with the matched true instance, and id
# consistency (share of frames where the masklet is on its matched instance).
oracle = NoisyOracle(seq, errors=errors)
video = video_masklets(oracle, camera="FRONT", num_frames=T, image_shape=(H, W), keyframe_interval=5)
img_scores = label_scores(truth_img, list(video.labels))
s1 = summarise(img_scores, truth=truth_img)
print(f"{len(video.ids)} image masklets, keyframes {video.keyframes}")
nb.print_table([{"step": "1: image masklets", **s1}])
for t in range(T):
    rr.set_time("frame", sequence=t)
    rr.log("world/ego/FRONT/image/masklets", rr.SegmentationImage(video.labels[t].astype(np.uint16), opacity=0.6))

# %% Step 2a: 4D reconstruction. Background voxels in the world frame; each movable object in
# its body frame through its boxes, so a moving car's voxels stay put in its own frame.
nb.section("step 2: 4D reconstruction, PnP, ray casting")
recon = reconstruct_4d(seq, voxel_size=0.1)
bg = int((recon.component == 0).sum())
print(f"{recon.num_voxels} voxels of 0.1 m: {bg} background, {recon.num_voxels - bg} on {len(recon.track_ids)} "
      f"objects ({int(recon.dynamic.sum())} moving)")
ids, xyz = recon.positions(T - 1, world=True)
rr.log("world/voxels", rr.Points3D(xyz, colors=np.where((recon.component[ids] > 0)[:, None], [230, 80, 40],
                                                       [150, 150, 150]).astype(np.uint8), radii=0.05), static=True)

# %% Step 2b: the camera pose by PnP, from one frame's point <-> pixel correspondences (as a
# dataset ships them), against the rig's true extrinsic.
xyz_c, uv_c = lidar_pixel_correspondences(seq.frames[0], cam)
c2l = solve_pnp(xyz_c, uv_c, cam.K)
err = pose_error(c2l, cam.camera_to_lidar)
print(f"PnP from {len(xyz_c)} correspondences: rotation error {err['rotation_deg']:.4f} deg, "
      f"translation error {100 * err['translation_m']:.2f} cm")

# %% Step 2c: ray casting. Rays to every voxel centre in the frustum; the first voxel each ray
# meets is kept. The visible voxels' depths should match the camera's depth image.
tables = [cast_rays(recon, frame=t, K=cam.K, camera_to_lidar=c2l, width=W, height=H, camera="FRONT")
          for t in range(T)]
tab = tables[T // 2]
d_img = seq.frames[T // 2].depths["FRONT"].ravel()[tab.pixels]
print(f"frame {T // 2}: {len(tab.voxel_ids)} visible voxels for {W * H} pixels; voxel depth within 0.3 m of the "
      f"depth image for {100 * np.mean(np.abs(d_img - tab.depth) < 0.3):.1f}% of them")
zimg = np.zeros(H * W, np.float32)
np.maximum.at(zimg, tab.pixels, tab.depth)
fig, ax = plt.subplots(1, 2, figsize=(10, 4.5))
ax[0].imshow(seq.frames[T // 2].depths["FRONT"], cmap="turbo", vmax=60)
ax[0].set_title("camera depth (truth)")
ax[1].imshow(zimg.reshape(H, W), cmap="turbo", vmax=60)
ax[1].set_title("depth of the voxels the rays meet first")
for a in ax:
    a.axis("off")
nb.figure(fig, "ray_casting")

# %% Step 3a: the vote rate. For one masklet, each voxel counts how often it was seen and how
# often its pixel was in the mask. A masklet that swapped identity shows two groups of voxels;
# DBSCAN on the BEV keeps the one with the higher mean vote rate.
nb.section("step 3: fusion")
vids = np.concatenate([t.voxel_ids for t in tables])
labs = np.concatenate([video.labels[t.frame].ravel()[t.pixels] for t in tables])
swapped = [m for m in video.ids if img_scores.get(m, {}).get("id_consistency", 1) < 1 and (labs == m).sum() > 50]
m = swapped[0] if swapped else max(video.ids, key=lambda i: (labs == i).sum())
rate = vote_rate(vids, labs == m, recon.num_voxels)
vox = np.flatnonzero(rate > 0)
xy = recon.world_positions(vox, int(np.bincount(np.concatenate([np.full(int((video.labels[t.frame].ravel()[t.pixels] == m).sum()), t.frame) for t in tables])).argmax()))[:, :2]
keep = select_main_cluster(xy[rate[vox] >= 0.5], rate[vox][rate[vox] >= 0.5], eps=1.0, min_samples=3)
print(f"masklet {m} ({'an identity swap' if swapped else 'no swap found'}): {len(vox)} voxels, mean vote rate "
      f"{rate[vox].mean():.2f}; {int((rate[vox] >= 0.5).sum())} with rate >= 0.5, {int(keep.sum())} in the main cluster")
fig, ax = plt.subplots(1, 2, figsize=(11, 4))
ax[0].hist(rate[vox], bins=20, color="#4c72b0")
ax[0].set(title=f"vote rates of masklet {m}", xlabel="mapped / observed", ylabel="voxels")
sc = ax[1].scatter(xy[:, 0], xy[:, 1], c=rate[vox], s=4, cmap="viridis", vmin=0, vmax=1)
hi = xy[rate[vox] >= 0.5]
ax[1].scatter(hi[keep, 0], hi[keep, 1], s=14, facecolors="none", edgecolors="red", linewidths=0.5)
ax[1].set(title="BEV: colour = vote rate, red = main cluster", xlabel="x (m)", ylabel="y (m)")
fig.colorbar(sc, ax=ax[1])
nb.figure(fig, "vote_rate")

# %% Step 3b: fuse all masklets and carry the voxel masklets to every LiDAR frame. Against the
# truth (LiDAR points a camera can see): naive projection of the video masks vs fusion; "kept"
# are the masklets passing the paper's training filter (score >= 0.3, volume >= 10 voxels).
cfg = EngineConfig(errors=errors)
result = run_engine(seq, config=cfg)
report = evaluate_engine(seq, result)
rows = [{"labels": "step 1: image masklets (FRONT)", **report["step1_image"]["FRONT"]}]
for k, name in (("naive_lidar", "LiDAR, naive projection"), ("fused_lidar", "LiDAR, after fusion"),
                ("naive_lidar_kept", "LiDAR, naive, kept objects"), ("fused_lidar_kept", "LiDAR, fused, kept")):
    rows.append({"labels": name, **report[k]})
nb.print_table(rows, headers=["labels", "masklets", "mean_iou", "median_iou", "id_consistency", "swapped_masklets",
                              "coverage"])
print(f"fusion gain: {100 * report['fusion_gain_iou']:+.1f} IoU points over all masklets, "
      f"{100 * report['fusion_gain_iou_kept']:+.1f} on the kept ones")
print("seconds per step:", {k: round(v, 2) for k, v in result.timings.items()},
      f"-> {T / result.timings['total_s']:.1f} frames/s")
naive = project_masklets(seq, result.videos, extrinsics=result.extrinsics)
t = T - 1
pts = seq.frames[t].points
labelled = {i.id for i in seq.instances if i.class_id in labelled_class_ids()}  # the ground is not labelled
truth_t = np.where(np.isin(seq.frames[t].point_instance, list(labelled)), seq.frames[t].point_instance, 0)
fig, ax = plt.subplots(1, 3, figsize=(15, 5))
for a, lab, title in ((ax[0], truth_t, "truth (labelled classes)"), (ax[1], naive[t], "naive projection"),
                      (ax[2], result.fusion.point_labels[t], "after fusion")):
    u = [i for i in np.unique(lab) if i > 0]
    a.imshow(bev_image(pts, np.array([lab == i for i in u]).reshape(-1, len(pts)), extent=40))
    a.set_title(f"{title}: frame {t}, {len(u)} objects")
    a.axis("off")
nb.figure(fig, "lidar_labels")
for t in range(T):
    rr.set_time("frame", sequence=t)
    lab = result.fusion.point_labels[t]
    sel = lab > 0
    rr.log("world/ego/fused_points", rr.Points3D(seq.frames[t].points[sel], class_ids=lab[sel] % 1000, radii=0.08))

# %% Step 3c: the paper's self-score. The cross-modal IoU needs no truth; how well does it
# predict the true LiDAR IoU of each masklet?
ss = report["self_score"]
print(f"self-score over {ss['n']} masklets: Pearson {ss['pearson']:.2f}, Spearman {ss['spearman']:.2f}; mean true "
      f"IoU {ss['mean_iou_score_ge_0.5']:.2f} when score >= 0.5, {ss['mean_iou_score_lt_0.5'] or 0:.2f} below")
fused = result.fusion.by_id()
seen = np.zeros(recon.num_voxels, bool)
seen[np.concatenate([tb.voxel_ids for tb in result.tables["FRONT"]])] = True
obs = [seen[result.recon.point_voxels[t]] for t in range(T)]
fs = label_scores([np.where(o, f.point_instance, 0) for o, f in zip(obs, seq.frames)],
                  [np.where(o, p, 0) for o, p in zip(obs, result.fusion.point_labels)])
xs = [fused[i].score for i in fs if fused[i].volume > 0]
ys = [fs[i]["iou"] for i in fs if fused[i].volume > 0]
fig, ax = plt.subplots(figsize=(5, 4.5))
ax.scatter(xs, ys, s=12)
ax.plot([0, 1], [0, 1], "k--", lw=0.8)
ax.set(xlabel="self-score (cross-modal IoU)", ylabel="true LiDAR IoU", title="does the score predict quality?")
nb.figure(fig, "self_score")

# %% The dataset statistics of supp. Fig. A2 for this street: volume, image area, the share of
# frames in both modalities, score.
entries = masklets_json(seq, result)
path = nb.out_path("stats.png")
plot_statistics(entries, path)
nb.image(path, "figures/stats")
vols = np.array([e["volume"] for e in entries])
print(f"{len(entries)} masklets; volume median {np.median(vols):.0f} voxels (max {vols.max()}); "
      f"mean score {np.mean([e['score'] for e in entries]):.2f}; "
      f"{sum(e['score'] >= 0.3 and e['volume'] >= 10 for e in entries)} pass the training filter")

# %% Exercise: the vote rate. Complete `my_vote_rate(voxel_ids, in_mask, num_voxels)`: one entry
# per observation (a voxel seen in one image); return, per voxel, the share of its observations
# whose pixel was in the mask, (num_voxels,) floats, 0 for a voxel never observed. Checked
# against `sam4d_lite.engine.fusion.vote_rate` (hint: `np.bincount` with and without `weights`).
nb.section("exercise")


def my_vote_rate(voxel_ids, in_mask, num_voxels):
    raise NotImplementedError


check("vote_rate", my_vote_rate)

nb.finish(args)
