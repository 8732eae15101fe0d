"""The data engine (paper Sec. 5.1, supp. B.1): each step on a small scene against the truth, the vote
rate and DBSCAN selection on hand-made cases, PnP on a known pose, and the output folder read back
by the training side. Tiny scenes (96x64 images, 256 LiDAR columns, 8 frames) keep it fast."""

import itertools
import json
import os

import numpy as np
import pytest
import torch

from data_synth import SceneConfig, generate_sequence, load_sequence
from sam4d_lite.engine import (
    EngineConfig,
    ModelVFM,
    NoisyOracle,
    OracleErrors,
    cast_rays,
    dbscan,
    evaluate_engine,
    lidar_pixel_correspondences,
    pose_error,
    pseudo_sequence,
    reconstruct_4d,
    run_engine,
    solve_pnp,
    video_masklets,
    vote_rate,
    write_output,
)
from sam4d_lite.engine.fusion import FusionConfig, select_main_cluster
from sam4d_lite.engine.masklets import labelled_class_ids
from sam4d_lite.engine.recon4d import Reconstruction4D, box_to_lidar
from sam4d_lite.engine.report import label_scores

torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")

TINY = {"num_frames": 8, "image_width": 96, "image_height": 64, "lidar_columns": 256}


@pytest.fixture(scope="module")
def seq():
    return generate_sequence(SceneConfig(seed=3, **TINY))


@pytest.fixture(scope="module")
def seq2():
    return generate_sequence(SceneConfig(seed=3, cameras=("FRONT", "FRONT_LEFT"), **TINY))


@pytest.fixture(scope="module")
def recon(seq):
    return reconstruct_4d(seq)


def _truth(seq, cam="FRONT"):
    return [np.asarray(f.instance_maps[cam]) for f in seq.frames]


# ------------------------------------------------------------------------------ step 1


def test_oracle_at_rate_zero_reproduces_the_truth(seq):
    oracle = NoisyOracle(seq, errors=OracleErrors().scaled(0), min_pixels=8)
    vm = video_masklets(oracle, camera="FRONT", num_frames=seq.num_frames, image_shape=(64, 96), keyframe_interval=3)
    truth = _truth(seq)
    labelled = set(labelled_class_ids())
    seen = set()
    for mid in vm.ids:
        gids = {int(np.unique(truth[t][vm.labels[t] == mid])[0]) for t in range(seq.num_frames)
                if (vm.labels[t] == mid).any()}
        assert len(gids) == 1, f"masklet {mid} covers several true instances {gids}"
        g = gids.pop()
        for t in range(seq.num_frames):  # exactly the true mask, in every frame
            assert np.array_equal(vm.labels[t] == mid, truth[t] == g)
        assert seq.instance(g).class_id == vm.class_of[mid] and vm.class_of[mid] in labelled
        seen.add(g)
    # every labelled instance that a keyframe shows is a masklet, once
    assert len(seen) == len(vm.ids)
    for k in vm.keyframes:
        ids, n = np.unique(truth[k], return_counts=True)
        want = {int(i) for i, c in zip(ids, n) if i > 0 and c >= 8 and seq.instance(int(i)).class_id in labelled}
        assert want <= seen
    # the ground is never labelled
    ground = {i.id for i in seq.instances if i.class_id not in labelled}
    assert not (seen & ground)


def test_noisy_oracle_is_noisy_but_consistent_and_deterministic(seq):
    def run():
        oracle = NoisyOracle(seq, errors=OracleErrors(edge_rate=0.3, blob_rate=1.0, miss_rate=0.2), seed=1,
                             min_pixels=8)
        return video_masklets(oracle, camera="FRONT", num_frames=seq.num_frames, image_shape=(64, 96),
                              keyframe_interval=3)

    a, b = run(), run()
    assert np.array_equal(a.labels, b.labels) and a.class_of == b.class_of
    scores = label_scores(_truth(seq), list(a.labels))
    ious = [s["iou"] for s in scores.values()]
    assert 0.3 < np.mean(ious) < 0.99  # corrupted, not destroyed
    assert np.mean([s["id_consistency"] for s in scores.values()]) > 0.8


def test_error_modes_each_act(seq):
    base = NoisyOracle(seq, errors=OracleErrors().scaled(0), min_pixels=8)
    n_true = len(base.detect("FRONT", 0))
    missed = NoisyOracle(seq, errors=OracleErrors(miss_rate=1.0, edge_rate=0, blob_rate=0, swap_rate=0), min_pixels=8)
    assert missed.detect("FRONT", 0) == []
    blobs = NoisyOracle(seq, errors=OracleErrors(miss_rate=0, edge_rate=0, swap_rate=0, blob_rate=5.0), min_pixels=8)
    assert len(blobs.detect("FRONT", 0)) > n_true
    ragged = NoisyOracle(seq, errors=OracleErrors(miss_rate=0, edge_rate=0.5, swap_rate=0, blob_rate=0), min_pixels=8)
    d0, d1 = base.detect("FRONT", 0), ragged.detect("FRONT", 0)
    assert len(d0) == len(d1) and any(not np.array_equal(x.mask, y.mask) for x, y in zip(d0, d1))


def test_keyframe_args_are_checked(seq):
    oracle = NoisyOracle(seq)
    with pytest.raises(ValueError, match="keyframe_interval"):
        video_masklets(oracle, camera="FRONT", num_frames=8, image_shape=(64, 96), keyframe_interval=0)
    with pytest.raises(ValueError, match="swap_rate"):
        OracleErrors(swap_rate=1.5)
    with pytest.raises(ValueError, match="factor"):
        OracleErrors().scaled(-1)


def test_model_vfm_plumbing(seq):
    from sam4d_lite.modeling.model import SAM4DLite
    from sam4d_lite.predictor import SAM4DPredictor
    from sam4d_lite.train import tiny_config

    torch.manual_seed(0)
    short = generate_sequence(SceneConfig(seed=3, **{**TINY, "num_frames": 4}))
    detector = NoisyOracle(short, errors=OracleErrors().scaled(0), class_ids=(1,), min_pixels=8)  # cars only
    vfm = ModelVFM(SAM4DPredictor(SAM4DLite(tiny_config())), short, detector=detector)
    dets = vfm.detect("FRONT", 0)
    assert all(d.mask.shape == (64, 96) and d.mask.dtype == bool for d in dets)
    vm = video_masklets(vfm, camera="FRONT", num_frames=4, image_shape=(64, 96), keyframe_interval=2)
    assert vm.labels.shape == (4, 64, 96) and set(np.unique(vm.labels)) <= {0, *vm.ids}
    assert all(c == 1 for c in vm.class_of.values())


# ------------------------------------------------------------------------------ step 2


def test_pnp_recovers_a_known_pose():
    rng = np.random.default_rng(0)
    K = np.array([[120.0, 0, 47.5], [0, 120.0, 31.5], [0, 0, 1]])
    a = rng.normal(size=3)
    a *= 0.3 / np.linalg.norm(a)
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(a)[0]
    T[:3, 3] = [0.4, -0.2, 1.5]  # lidar_to_camera
    cam = np.column_stack([rng.uniform(-4, 4, 200), rng.uniform(-3, 3, 200), rng.uniform(4, 30, 200)])
    xyz = (cam - T[:3, 3]) @ T[:3, :3]  # camera -> LiDAR
    uv = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    est = solve_pnp(xyz, uv, K)
    err = pose_error(est, np.linalg.inv(T))
    assert err["rotation_deg"] < 1e-6 and err["translation_m"] < 1e-6
    with pytest.raises(ValueError, match="at least 6"):
        solve_pnp(xyz[:3], uv[:3], K)


def test_pnp_from_a_frame_matches_the_rig(seq):
    cam = seq.cameras["FRONT"]
    xyz, uv = lidar_pixel_correspondences(seq.frames[0], cam)
    assert len(xyz) > 50 and np.allclose(uv, np.rint(uv))
    err = pose_error(solve_pnp(xyz, uv, cam.K), cam.camera_to_lidar)
    assert err["rotation_deg"] < 0.2 and err["translation_m"] < 0.05


def test_recon_moving_objects_keep_their_voxels(seq, recon):
    assert isinstance(recon, Reconstruction4D) and recon.dynamic.any()
    assert np.all(np.diff(recon.keys) > 0)
    half_diag = recon.voxel_size * np.sqrt(3) / 2 + 1e-9
    for t, f in enumerate(seq.frames):
        ids, xyz = recon.positions(t)
        pos = np.empty((recon.num_voxels, 3))
        pos[ids] = xyz
        pv = recon.point_voxels[t]
        # each point lies in its voxel, wherever that voxel's object is on this frame
        assert np.all(np.linalg.norm(pos[pv] - f.points, axis=1) <= half_diag)
        assert np.array_equal(recon.voxel_of_points(t, f.points, f.boxes), pv)
    # a moving car's points of every frame land in the same body-frame voxels
    c = int(np.flatnonzero(recon.dynamic)[0]) + 1
    track = int(recon.track_ids[c - 1])
    per_frame = [set(recon.point_voxels[t][seq.frames[t].point_instance == track].tolist()) for t in range(8)]
    comp = [recon.component[list(s)] for s in per_frame if s]
    assert comp and all((x == c).mean() > 0.9 for x in comp)
    shared = [len(a & b) / max(min(len(a), len(b)), 1) for a, b in itertools.pairwise(per_frame) if a and b]
    assert np.mean(shared) > 0.1  # re-observed voxels, though the car moved
    # box_to_lidar is the pose of the box centre with its heading
    b = seq.frames[0].boxes[0].astype(np.float64)
    assert np.allclose(box_to_lidar(b) @ [1, 0, 0, 1], [b[2] + np.cos(b[8]), b[3] + np.sin(b[8]), b[4], 1])


def test_ray_casting_keeps_the_first_voxel(seq, recon):
    cam = seq.cameras["FRONT"]
    tab = cast_rays(recon, frame=4, K=cam.K, camera_to_lidar=cam.camera_to_lidar, width=96, height=64)
    depth = seq.frames[4].depths["FRONT"].ravel()[tab.pixels]
    # visible voxels sit on the surface the camera sees; hidden ones behind it are dropped
    assert np.mean(np.abs(depth - tab.depth) < 0.5) > 0.7
    assert np.mean(depth - tab.depth < -0.5) < 0.03
    assert len(np.unique(tab.voxel_ids)) == len(tab.voxel_ids)


def test_ray_casting_hand_made_occlusion():
    # three voxels on the optical axis, at 5, 5.1 (same surface) and 9 m, and one off-axis at 9 m
    vs = 0.1
    centres = np.array([[0.05, 0.05, 5.05], [0.05, 0.05, 5.15], [0.05, 0.05, 9.05], [2.05, 0.05, 9.05]])
    T = 1
    recon = Reconstruction4D(voxel_size=vs, keys=np.arange(4), component=np.zeros(4, np.int64), centres=centres,
                             hits=np.ones(4, np.int32), track_ids=np.zeros(0, np.int64),
                             class_ids=np.zeros(0, np.int64), dynamic=np.zeros(0, bool),
                             poses=np.zeros((T, 0, 4, 4)), lidar_to_world=np.eye(4)[None], box_margin=0.1,
                             ground_clearance=0.1, point_voxels=[np.zeros(0, np.int64)])
    K = np.array([[50.0, 0, 20.0], [0, 50.0, 20.0], [0, 0, 1]])
    tab = cast_rays(recon, frame=0, K=K, camera_to_lidar=np.eye(4), width=41, height=41)  # camera = LiDAR axes
    assert sorted(tab.voxel_ids.tolist()) == [0, 1, 3]


# ------------------------------------------------------------------------------ step 3


def test_vote_rate_hand_made():
    ids = np.array([0, 0, 0, 1, 1, 3, 3, 3, 3])
    hit = np.array([1, 1, 0, 1, 1, 0, 0, 0, 1], bool)
    np.testing.assert_allclose(vote_rate(ids, hit, 5), [2 / 3, 1.0, 0.0, 0.25, 0.0])
    with pytest.raises(ValueError, match="num_voxels"):
        vote_rate(ids, hit, 3)
    with pytest.raises(ValueError, match="same length"):
        vote_rate(ids, hit[:2], 5)


def test_dbscan_matches_open3d():
    import open3d as o3d

    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.normal(c, 0.15, size=(40, 2)) for c in ([0, 0], [3, 0], [0, 4])] +
                         [rng.uniform(-2, 6, size=(10, 2))])
    ours = dbscan(pts, eps=0.3, min_samples=5)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.column_stack([pts, np.zeros(len(pts))])))
    theirs = np.asarray(pc.cluster_dbscan(eps=0.3, min_points=5))
    assert np.array_equal(ours < 0, theirs < 0)
    # the same partition, up to the numbering
    pairs = {(a, b) for a, b in zip(ours, theirs) if a >= 0}
    assert len(pairs) == len({a for a, _ in pairs}) == len({b for _, b in pairs})
    # numbered in order of each cluster's lowest-index point
    firsts = [int(np.flatnonzero(ours == k)[0]) for k in range(ours.max() + 1)]
    assert firsts == sorted(firsts) and set(ours[ours >= 0]) == set(range(ours.max() + 1))


def test_main_cluster_is_the_highest_mean_vote_rate():
    # an object (rates ~0.9), a swapped neighbour 3 m away (~0.3, more voxels), stray voxels (noise)
    rng = np.random.default_rng(1)
    obj = rng.uniform(0, 1, size=(30, 2))
    other = rng.uniform(0, 1, size=(60, 2)) + [3, 0]
    stray = np.array([[10.0, 10.0], [-8.0, 5.0]])
    xy = np.concatenate([obj, other, stray])
    rates = np.concatenate([np.full(30, 0.9), np.full(60, 0.3), [1.0, 1.0]])
    keep = select_main_cluster(xy, rates, eps=0.5, min_samples=3)
    assert keep[:30].all() and not keep[30:].any()


def test_engine_steps_against_the_truth(seq):
    res = run_engine(seq, config=EngineConfig(min_pixels=8))
    rep = evaluate_engine(seq, res)
    assert rep["pnp"]["FRONT"]["rotation_deg"] < 0.2
    # fusion beats naive projection and keeps ids
    assert rep["fused_lidar"]["mean_iou"] >= rep["naive_lidar"]["mean_iou"]
    assert rep["fused_lidar_kept"]["mean_iou"] > rep["naive_lidar_kept"]["mean_iou"] + 0.1
    assert rep["fused_lidar_kept"]["mean_iou"] > 0.6
    assert rep["fused_lidar"]["id_consistency"] >= rep["naive_lidar"]["id_consistency"]
    # the paper's self-score says something about the true IoU
    assert rep["self_score"]["pearson"] is not None and rep["self_score"]["pearson"] > 0.3
    for m in res.fusion.masklets:
        assert 0.0 <= m.score <= 1.0 and m.volume == len(m.voxels)
    # deterministic
    again = run_engine(seq, config=EngineConfig(min_pixels=8))
    assert all(np.array_equal(a, b) for a, b in zip(res.fusion.point_labels, again.fusion.point_labels))


def test_masklets_merge_across_cameras(seq2):
    res = run_engine(seq2, config=EngineConfig(min_pixels=8, errors=OracleErrors().scaled(0)))
    merged = [m for m in res.fusion.masklets if len(m.cameras) == 2]
    assert merged
    sc = {c: label_scores(_truth(seq2, c), list(res.videos[c].labels)) for c in res.videos}
    cam_of = {i: c for c, v in res.videos.items() for i in v.ids}
    for m in merged:  # only views of one object are merged
        assert len({sc[cam_of[i]][i]["true_id"] for i in m.members}) == 1
    with pytest.raises(ValueError, match="merge_threshold"):
        FusionConfig(merge_threshold=2.0)


def test_output_folder_loads_for_training(seq, tmp_path):
    from sam4d_lite.data import ClipDataset

    res = run_engine(seq, config=EngineConfig(min_pixels=8))
    out = write_output(seq, res, tmp_path / "pseudo", report=evaluate_engine(seq, res))
    doc = json.loads((out / "masklets.json").read_text())
    assert all({"id", "score", "volume", "frames"} <= set(m) for m in doc["masklets"])
    assert (out / "stats.png").stat().st_size > 0 and (out / "report.json").is_file()
    back = load_sequence(out)
    assert back == pseudo_sequence(seq, res)
    ids = {m["id"] for m in doc["masklets"]}
    for f in back.frames:
        assert set(np.unique(f.point_instance)) <= ids | {0}
        assert set(np.unique(f.instance_maps["FRONT"])) <= ids | {0}
        np.testing.assert_array_equal(f.points, seq.frames[f.index].points)
    ds = ClipDataset([out], labels="pseudo", clip_len=4, image_size=32, min_pixels=4, min_points=3)
    clip = ds.sample(np.random.default_rng(0))
    assert clip.obj_ids and set(clip.obj_ids) <= {m["id"] for m in doc["masklets"]
                                                   if m["score"] >= 0.3 and m["volume"] >= 10}


def test_cli(seq, tmp_path):
    from data_synth import save_sequence
    from sam4d_lite.engine.__main__ import main

    save_sequence(seq, tmp_path / "seq")
    main(["--data", str(tmp_path / "seq"), "--out", str(tmp_path / "out"), "--keyframe-interval", "4"])
    assert (tmp_path / "out" / "meta.json").is_file() and (tmp_path / "out" / "masklets.json").is_file()
    with pytest.raises(SystemExit):
        main(["--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "o2")])
