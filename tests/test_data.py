"""Tests of sam4d_lite.data: training clips of supp. A.2 (target selection, filters, augmentations).

Most tests use a tiny hand-made sequence whose answers are known exactly: every object is a
rectangle facing the camera, painted into the instance map and sampled as LiDAR points lifted
(Eq. 2) from inside the same rectangle, so each point projects onto its own object's pixels.
"""

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import data_synth
from data_synth.classes import (
    BUILDING,
    CAR,
    CYCLIST,
    PEDESTRIAN,
    POLE,
    ROAD,
    SIDEWALK,
    THING_CLASS_IDS,
    VEGETATION,
)
from data_synth.sequence import CameraInfo, ClassInfo, Frame, InstanceInfo, LidarInfo, Sequence
from sam4d_lite.data import CATEGORIES, Augmentation, ClipDataset, nearest_resize
from sam4d_lite.modeling.geometry import check_rigid, lift, project, se3_inverse

W, H, S = 64, 48, 32
MIN_PIXELS, MIN_POINTS = 20, 5

# id, class, pixel box (u0, u1, v0, v1) inclusive or None, points: "box" (6x6 grid inside the
# box), an int n (the first n of that grid) or "behind" (20 points behind the ego, unseen).
OBJECTS = [
    (10, CAR, (4, 13, 6, 17), "box"),  # both
    (11, BUILDING, (16, 27, 2, 13), "box"),  # both
    (20, PEDESTRIAN, (30, 35, 4, 15), 2),  # camera only: 2 points < MIN_POINTS
    (21, VEGETATION, (38, 47, 2, 9), 0),  # camera only
    (22, POLE, (51, 54, 16, 20), MIN_POINTS),  # both, just: exactly MIN_PIXELS pixels and MIN_POINTS points
    (30, CYCLIST, None, "behind"),  # LiDAR only
    (31, SIDEWALK, None, "behind"),  # LiDAR only
    (32, CAR, (54, 56, 2, 2), "box"),  # LiDAR only: 3 pixels < MIN_PIXELS
    (40, CAR, (59, 60, 3, 3), 1),  # neither: never a target
]
ROAD_ID = 1  # rows 14.. under everything: > 60% of the image, never a target


def make_camera() -> CameraInfo:
    K = np.array([[40.0, 0.0, (W - 1) / 2], [0.0, 40.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
    yaw = np.radians(10.0)  # not along x, so that no symmetry hides a mistake
    forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([right, np.cross(forward, right), forward], 1)
    T[:3, 3] = [1.0, 0.2, 0.5]
    return CameraInfo("FRONT", W, H, K, T)


def pose(t: int) -> np.ndarray:
    a = np.radians(20.0 + 5.0 * t)
    L = np.eye(4)
    L[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    L[:3, 3] = [100.0 + 2.0 * t, -50.0 + 0.3 * t, 2.0]
    return L


def grid_in(box, n=6) -> np.ndarray:
    u0, u1, v0, v1 = box
    u, v = np.meshgrid(np.linspace(u0, u1, n), np.linspace(v0, v1, n))  # pixel centres
    return np.stack([u.ravel(), v.ravel()], 1)


def make_frame(t: int, cam: CameraInfo, rng: np.random.Generator, *, drop_car_at: int | None = 3) -> Frame:
    imap = np.zeros((H, W), np.int32)
    imap[14:] = ROAD_ID
    pts, ids = [], []
    for k, (oid, _, box, how) in enumerate(OBJECTS):
        if oid == 10 and t == drop_car_at:  # the car leaves both modalities on this frame
            continue
        depth = 8.0 + 2.0 * k
        if box is not None:
            u0, u1, v0, v1 = box
            box = (u0 + t, u1 + t, v0, v1)  # objects drift right by a pixel per frame
            imap[box[2]:box[3] + 1, box[0]:box[1] + 1] = oid
        if how == "behind":
            p = np.stack([rng.uniform(-12, -10, 20), rng.uniform(-1, 1, 20), rng.uniform(0, 1, 20)], 1)
        else:
            uv = grid_in(box)[: None if how == "box" else how]
            p = lift(uv, np.full(len(uv), depth), cam.K, cam.camera_to_lidar)
        pts.append(p)
        ids.append(np.full(len(p), oid))
    # Road points from its visible pixels, far behind every object.
    vv, uu = np.nonzero(imap == ROAD_ID)
    pick = rng.choice(len(uu), 300, replace=False)
    pts.append(lift(np.stack([uu[pick], vv[pick]], 1).astype(float), np.full(300, 40.0), cam.K, cam.camera_to_lidar))
    ids.append(np.full(300, ROAD_ID))
    lut = rng.integers(0, 256, size=(100, 3)).astype(np.uint8)
    boxes = np.array([[10, CAR, 9.0, -2.0, 0.5, 4.0, 2.0, 1.5, 0.3 + 0.1 * t]], np.float32)
    return Frame(index=t, lidar_to_world=pose(t), points=np.concatenate(pts).astype(np.float32),
                 point_instance=np.concatenate(ids).astype(np.int32),
                 point_semantic=np.zeros(sum(len(i) for i in ids), np.int32),
                 images={"FRONT": lut[imap % 100]}, instance_maps={"FRONT": imap}, boxes=boxes)


def make_sequence(num_frames: int = 4, name: str = "tiny", **kw) -> Sequence:
    cam = make_camera()
    rng = np.random.default_rng(0)
    instances = [InstanceInfo(oid, cls, False) for oid, cls, _, _ in OBJECTS] + [InstanceInfo(ROAD_ID, ROAD, False)]
    return Sequence(frame_rate_hz=10.0, lidar=LidarInfo("TOP", 32, (-20.0, 10.0), 80.0), cameras={"FRONT": cam},
                    classes=[ClassInfo(c, str(c)) for c in (CAR, PEDESTRIAN, CYCLIST, ROAD, SIDEWALK, BUILDING,
                                                             VEGETATION, POLE)],
                    instances=instances, frames=[make_frame(t, cam, rng, **kw) for t in range(num_frames)],
                    extra={"name": name})


SEQ = make_sequence()


def dataset(**kw) -> ClipDataset:
    args = {"clip_len": 4, "max_objects": 9, "image_size": S, "min_pixels": MIN_PIXELS, "min_points": MIN_POINTS}
    return ClipDataset([kw.pop("seq", SEQ)], **{**args, **kw})


def assert_clips_equal(a, b):
    assert (a.obj_ids, a.sequence_name, a.start, a.categories, a.class_ids) == \
        (b.obj_ids, b.sequence_name, b.start, b.categories, b.class_ids)
    np.testing.assert_array_equal(a.augmentation.A, b.augmentation.A)
    for fa, fb in zip(a.frames, b.frames, strict=True):
        for k in ("img_gt", "pts_gt", "img_present", "pts_present"):
            assert torch.equal(getattr(fa, k), getattr(fb, k)), k
        for k in ("lidar_to_world", "points", "image", "K", "camera_to_lidar"):
            np.testing.assert_array_equal(getattr(fa.input, k), getattr(fb.input, k), err_msg=k)
        np.testing.assert_array_equal(fa.boxes, fb.boxes)


# ------------------------------------------------------------------ augmentation and geometry

AUGS = {
    "identity": Augmentation(),
    "rotation": Augmentation.make(yaw_deg=33.0),
    "hflip": Augmentation.make(yaw_deg=-21.0, flip_y=True),
    "vflip": Augmentation.make(yaw_deg=40.0, flip_x=True),
    "both_flips": Augmentation.make(yaw_deg=12.0, flip_x=True, flip_y=True),
}


@pytest.mark.parametrize("name", list(AUGS))
def test_augmented_points_project_onto_their_augmented_masks(name):
    aug = AUGS[name]
    # At S >= W, H the resize only upsamples: a point at a pixel centre falls in a model pixel
    # sampled from that same camera pixel, so agreement is exact (downsampling moves boundaries).
    size = W
    ds = dataset(image_size=size)
    clip = ds.make_clip(0, 0, np.random.default_rng(0), augmentation=aug)
    cam = SEQ.cameras["FRONT"]
    checked = 0
    for t, cf in enumerate(clip.frames):
        inp, fr = cf.input, SEQ.frames[t]
        np.testing.assert_allclose(inp.points, fr.points @ aug.A.T, atol=1e-5)
        # Exact: a rotation leaves every pixel in place, a mirror sends u to (W - 1) - u.
        uv0, z0 = project(fr.points.astype(np.float64), cam.K, cam.camera_to_lidar)
        uv1, z1 = project(inp.points.astype(np.float64), inp.K, inp.camera_to_lidar)
        u_expect = (W - 1) - uv0[:, 0] if aug.mirrored else uv0[:, 0]
        np.testing.assert_allclose(uv1[:, 0], u_expect, atol=1e-3)
        np.testing.assert_allclose(uv1[:, 1], uv0[:, 1], atol=1e-3)
        np.testing.assert_allclose(z1, z0, atol=1e-4)
        # Each object's LiDAR points land on its own mask at the model's resolution.
        for o in range(len(clip.obj_ids)):
            uv, z = uv1[cf.pts_gt[o].numpy()], z1[cf.pts_gt[o].numpy()]
            ok = (z > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < H - 0.5)
            if ok.sum() < 4:
                continue
            iu = np.floor((uv[ok, 0] + 0.5) * size / W).astype(int)
            iv = np.floor((uv[ok, 1] + 0.5) * size / H).astype(int)
            hit = cf.img_gt[o].numpy()[iv, iu].mean()
            assert hit == 1.0, (name, t, clip.obj_ids[o], hit)
            checked += 1
        # With no colour jitter the image is the (flipped) original.
        img = fr.images["FRONT"][:, ::-1] if aug.mirrored else fr.images["FRONT"]
        np.testing.assert_array_equal(inp.image, img)
    assert checked >= 8


def test_augmented_poses_stay_rigid_and_relative_poses_conjugate():
    ds = dataset(augment=True)
    kinds = set()
    for i in range(24):
        clip = ds.sample(np.random.default_rng(i))
        aug = clip.augmentation
        np.testing.assert_allclose(aug.A.T @ aug.A, np.eye(3), atol=1e-12)
        yaw_deg = np.degrees(np.arctan2(aug.A[1, 0], aug.A[0, 0]))
        kinds.add(aug.mirrored)
        M = aug.M
        for cf in clip.frames:
            check_rigid(cf.input.lidar_to_world, "lidar_to_world")
            check_rigid(cf.input.camera_to_lidar, "camera_to_lidar")
        L0 = [SEQ.frames[clip.start + t].lidar_to_world for t in range(len(clip.frames))]
        for t, s in [(0, 1), (3, 0), (2, 3)]:
            rel_aug = se3_inverse(clip.frames[t].input.lidar_to_world) @ clip.frames[s].input.lidar_to_world
            np.testing.assert_allclose(rel_aug, M @ se3_inverse(L0[t]) @ L0[s] @ M.T, atol=1e-9)
        # Boxes: centre by A, heading by A.
        b0, b1 = SEQ.frames[clip.start].boxes, clip.frames[0].boxes
        np.testing.assert_allclose(b1[:, 2:5], b0[:, 2:5] @ aug.A.T, atol=1e-5)
        h0 = np.stack([np.cos(b0[:, 8]), np.sin(b0[:, 8]), 0 * b0[:, 8]], 1) @ aug.A.T
        np.testing.assert_allclose(np.stack([np.cos(b1[:, 8]), np.sin(b1[:, 8])], 1), h0[:, :2], atol=1e-5)
        if not aug.mirrored:
            assert abs(yaw_deg) <= 45.0 + 1e-9 or abs(abs(yaw_deg) - 180.0) <= 45.0 + 1e-9  # two flips = 180 deg
    assert kinds == {True, False}


def test_colour_jitter_changes_only_the_image():
    aug = Augmentation.make(brightness=1.3, contrast=0.8, saturation=0.7)
    clip = dataset().make_clip(0, 0, np.random.default_rng(0), augmentation=aug)
    ref = dataset().make_clip(0, 0, np.random.default_rng(0), augmentation=Augmentation())
    assert not np.array_equal(clip.frames[0].input.image, ref.frames[0].input.image)
    assert clip.frames[0].input.image.dtype == np.uint8
    for a, b in zip(clip.frames, ref.frames):
        assert torch.equal(a.img_gt, b.img_gt)
        np.testing.assert_array_equal(a.input.points, b.input.points)


def test_nearest_resize_matches_torch_nearest_exact():
    m = np.random.default_rng(0).integers(0, 50, size=(H, W))
    ref = F.interpolate(torch.as_tensor(m, dtype=torch.float64)[None, None], size=(S, S), mode="nearest-exact")
    np.testing.assert_array_equal(nearest_resize(m, S), ref[0, 0].long().numpy())


# ------------------------------------------------------------------ determinism


def test_same_rng_state_gives_the_same_clip():
    ds = dataset(augment=True, color_jitter=0.3)
    assert_clips_equal(ds.sample(np.random.default_rng(5)), ds.sample(np.random.default_rng(5)))
    assert_clips_equal(ds[0], ds[0])
    assert_clips_equal(dataset(augment=True, seed=3)[0], dataset(augment=True, seed=3)[0])
    a, b = dataset(augment=True, seed=3)[0], dataset(augment=True, seed=4)[0]
    assert not np.array_equal(a.augmentation.A, b.augmentation.A)


def test_index_maps_to_every_start_of_every_sequence():
    ds = ClipDataset([SEQ, make_sequence(6, name="six")], clip_len=3, image_size=S)
    assert len(ds) == 2 + 4
    assert [ds.locate(i) for i in range(len(ds))] == [(0, 0), (0, 1), (1, 0), (1, 1), (1, 2), (1, 3)]
    clip = ds[3]
    assert (clip.sequence_name, clip.start, len(clip.frames)) == ("six", 1, 3)
    assert [cf.input.frame_idx for cf in clip.frames] == [1, 2, 3]
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_shards_with_a_distributed_sampler():
    from torch.utils.data import DataLoader, DistributedSampler

    ds = ClipDataset([make_sequence(6)], clip_len=2, image_size=S, seed=1)
    got = {}
    for rank in range(2):
        sampler = DistributedSampler(ds, num_replicas=2, rank=rank, shuffle=False)
        for i, clip in zip(sampler, DataLoader(ds, batch_size=None, sampler=sampler, collate_fn=lambda c: c)):
            got[i] = clip
    assert sorted(got) == list(range(len(ds)))
    for i, clip in got.items():
        assert_clips_equal(clip, ds[i])


# ------------------------------------------------------------------ target selection


def brute_force_counts(fr, oid):
    return int((fr.instance_maps["FRONT"] == oid).sum()), int((fr.point_instance == oid).sum())


def test_candidates_of_the_hand_made_frame():
    cands = dataset().candidates(0, 0)
    expect = {"both": [(10, True), (11, False), (22, True)], "img": [(20, True), (21, False)],
              "pts": [(30, True), (31, False), (32, True)]}  # no road (too large), no id 40 (too small)
    assert cands == expect
    assert dataset().candidates(0, 3)["both"] == [(11, False), (22, True)]  # the car has left


def test_presence_flags_and_targets_follow_the_first_frame():
    ds = dataset(augment=True)
    seen = set()
    for i in range(30):
        clip = ds.sample(np.random.default_rng(i))
        assert 1 <= len(clip.obj_ids) <= 9 and len(set(clip.obj_ids)) == len(clip.obj_ids)
        assert ROAD_ID not in clip.obj_ids and 40 not in clip.obj_ids
        seen.update(clip.obj_ids)
        for t, cf in enumerate(clip.frames):
            O, N = len(clip.obj_ids), len(cf.input.points)
            assert cf.img_gt.shape == (O, S, S) and cf.pts_gt.shape == (O, N)
            assert cf.img_gt.dtype == cf.pts_gt.dtype == cf.img_present.dtype == torch.bool
            for o, oid in enumerate(clip.obj_ids):
                npix, npts = brute_force_counts(SEQ.frames[clip.start + t], oid)
                assert bool(cf.img_present[o]) == (npix >= MIN_PIXELS)
                assert bool(cf.pts_present[o]) == (npts >= MIN_POINTS)
                assert int(cf.pts_gt[o].sum()) == npts
        first = clip.frames[0]
        for o, cat in enumerate(clip.categories):
            assert cat == {(True, True): "both", (True, False): "img", (False, True): "pts"}[
                (bool(first.img_present[o]), bool(first.pts_present[o]))]
    assert seen == {10, 11, 20, 21, 22, 30, 31, 32}
    # The car is gone on frame 3: present nowhere there, but still a target of clips starting at 0.
    clip = ds.make_clip(0, 0, np.random.default_rng(0))
    o = clip.obj_ids.index(10)
    assert not clip.frames[3].img_present[o] and not clip.frames[3].pts_present[o]
    assert not clip.frames[3].img_gt[o].any()


def test_visibility_thresholds_set_presence_but_not_the_targets():
    # The car with 3 pixels (id 32) is a LiDAR-only target, and the pedestrian with 2 points (id 20)
    # a camera-only one, by the prompting thresholds; with lower visibility thresholds each is
    # present (supervised) in the other modality too.
    low = dataset(visible_pixels=2, visible_points=1)
    assert low.candidates(0, 0) == dataset().candidates(0, 0)
    for i in range(20):
        clip = low.sample(np.random.default_rng(i))
        for o, oid in enumerate(clip.obj_ids):
            for t, cf in enumerate(clip.frames):
                npix, npts = brute_force_counts(SEQ.frames[clip.start + t], oid)
                assert bool(cf.img_present[o]) == (npix >= 2) and bool(cf.pts_present[o]) == (npts >= 1)
            if oid == 32 and clip.start == 0:
                assert clip.categories[o] == "pts" and clip.frames[0].img_present[o]
            if oid == 20 and clip.start == 0:
                assert clip.categories[o] == "img" and clip.frames[0].pts_present[o]


def test_max_objects_and_fallback_to_categories_with_candidates():
    ds = dataset(max_objects=3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        assert len(ds.sample(rng).obj_ids) == 3
    cands = {"both": [(1, True), (2, False)], "img": [], "pts": []}
    picks = dataset(max_objects=5).select(cands, rng)
    assert sorted(p[0] for p in picks) == [1, 2] and {p[1] for p in picks} == {"both"}
    only_stuff = {"both": [], "img": [(7, False)], "pts": []}
    assert dataset(things_prob=1.0).select(only_stuff, rng) == [(7, "img")]


def test_category_and_thing_probabilities():
    # One slot per clip, so each draw follows supp. A.2's probabilities exactly.
    ds = dataset(seq=make_sequence(drop_car_at=None), max_objects=1, clip_len=1, augment=False)
    rng = np.random.default_rng(0)
    n = 1500
    cats, things = [], []
    for _ in range(n):
        clip = ds.sample(rng)
        cats.append(clip.categories[0])
        things.append(clip.class_ids[0] in THING_CLASS_IDS)
    freq = {c: cats.count(c) / n for c in CATEGORIES}
    # 4.5 standard deviations of a binomial proportion at n = 1500 is about 0.056 at p = 0.5.
    assert abs(freq["both"] - 0.5) < 0.056 and abs(freq["img"] - 0.25) < 0.05 and abs(freq["pts"] - 0.25) < 0.05
    assert abs(np.mean(things) - 0.75) < 0.05
    ds0 = dataset(max_objects=1, clip_len=1, augment=False, things_prob=0.0)
    assert not any(ds0.sample(rng).class_ids[0] in THING_CLASS_IDS for _ in range(50))


# ------------------------------------------------------------------ pseudo labels

MASKLETS = [
    {"id": 10, "score": 0.9, "volume": 120, "frames": [0, 1, 2]},
    {"id": 11, "score": 0.1, "volume": 500, "frames": [0, 1, 2, 3]},  # low score
    {"id": 20, "score": 0.8, "volume": 4, "frames": [0, 1, 2, 3]},  # small
    {"id": 21, "score": 0.6, "volume": 40, "frames": [0, 1, 2, 3]},
    {"id": 30, "score": 0.5, "volume": 30, "frames": [0, 1, 2, 3]},
    {"id": 1, "score": 0.9, "volume": 9000, "frames": [0, 1, 2, 3]},  # the road: too large anyway
]  # ids 31 and 32 have no masklet: not targets


def test_pseudo_labels_drop_low_score_and_small_masklets():
    seq = make_sequence()
    seq.extra["masklets"] = MASKLETS
    ds = dataset(seq=seq, labels="pseudo")
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(20):
        seen.update(ds.sample(rng).obj_ids)
    assert seen == {10, 21, 30}
    loose = dataset(seq=seq, labels="pseudo", min_score=0.05, min_volume=1)
    assert {o for _ in range(20) for o in loose.sample(rng).obj_ids} == {10, 11, 20, 21, 30}


def test_sequence_folders_read_lazily_each_frame_once_with_their_masklets(tmp_path, monkeypatch):
    import dataclasses

    import sam4d_lite.data as D

    folder = tmp_path / "seq_a"
    folder.mkdir()
    (folder / "meta.json").write_text(json.dumps({"num_frames": 4, "cameras": {"FRONT": {}}}))
    (folder / "masklets.json").write_text(json.dumps(MASKLETS))
    headers, frames = [], []
    monkeypatch.setattr(D, "load_sequence", lambda p, frames=None: headers.append(frames) or
                        dataclasses.replace(SEQ, frames=[]))
    monkeypatch.setattr(D, "load_frame", lambda p, t, cams: frames.append(t) or SEQ.frames[t])
    ds = ClipDataset([str(folder)], clip_len=2, image_size=S, labels="pseudo", augment=False, cache_size=4)
    assert headers == [] and frames == [] and len(ds) == 3
    clips = [ds.sample(np.random.default_rng(i)) for i in range(12)]
    assert headers == [[]], "the sequence's header is read once, without its frames"
    assert sorted(frames) == sorted(set(frames)) and set(frames) <= {0, 1, 2, 3}, "each frame is read once"
    assert clips[0].sequence_name == "seq_a"
    small = ClipDataset([str(folder)], clip_len=2, image_size=S, labels="pseudo", augment=False, cache_size=1)
    for i in range(4):
        small.sample(np.random.default_rng(i))
        assert len(small._frames) == 1, "the cache keeps at most cache_size frames"
    assert set().union(*(c.obj_ids for c in clips)) <= {10, 21, 30}
    direct = ClipDataset([dataclasses.replace(SEQ, extra={**SEQ.extra, "masklets": MASKLETS})], clip_len=2,
                         image_size=S, labels="pseudo", augment=False)
    for i in range(3):  # the frames read from the folder make the clips the sequence in memory makes
        a, b = ds.sample(np.random.default_rng(i)), direct.sample(np.random.default_rng(i))
        b.sequence_name = a.sequence_name
        assert_clips_equal(a, b)


@pytest.fixture(scope="module")
def generated():
    if not hasattr(data_synth, "generate_sequence"):
        pytest.skip("data_synth.generate_sequence is not available")
    return data_synth.generate_sequence(data_synth.SceneConfig(seed=1, num_frames=2, image_width=128, image_height=96,
                                                               lidar="hdl32", lidar_columns=512))


def test_generator_smoke(generated):
    seq = generated
    w, h = seq.cameras["FRONT"].width, seq.cameras["FRONT"].height
    ds = ClipDataset([seq], clip_len=2, image_size=w, min_pixels=10, min_points=5, augment=False, max_objects=64)
    rates = {}
    for name, aug in (("plain", Augmentation()), ("mirror", Augmentation.make(yaw_deg=30, flip_y=True))):
        clip = ds.make_clip(0, 0, np.random.default_rng(1), augmentation=aug)
        assert clip.obj_ids and len(clip.frames) == 2
        cf = clip.frames[0]
        hits = []
        for o in range(len(clip.obj_ids)):
            uv, z = project(cf.input.points[cf.pts_gt[o].numpy()].astype(np.float64), cf.input.K,
                            cf.input.camera_to_lidar)
            ok = (z > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < h - 0.5)
            iu = np.floor(uv[ok, 0] + 0.5).astype(int)  # S = w: columns map one to one
            iv = np.floor((uv[ok, 1] + 0.5) * w / h).astype(int)
            hits.append(cf.img_gt[o].numpy()[iv, iu])
        hits = np.concatenate(hits)
        assert len(hits) >= 200
        rates[name] = hits.mean()
    # Occlusion (the LiDAR sits elsewhere than the camera) makes agreement imperfect; mirroring must
    # not change it.
    assert abs(rates["plain"] - rates["mirror"]) < 0.02 and rates["plain"] > 0.85, rates


def test_sequence_folder_gives_the_same_clips_as_memory(generated, tmp_path):
    folder = data_synth.save_sequence(generated, tmp_path / "gen") or tmp_path / "gen"
    kw = {"clip_len": 2, "image_size": S, "min_pixels": 10}
    a, b = ClipDataset([generated], **kw)[0], ClipDataset([folder], **kw)[0]
    assert b.sequence_name == "gen"
    b.sequence_name = a.sequence_name
    assert_clips_equal(a, b)
    ids = [i.id for i in generated.instances]
    masklets = [{"id": i, "score": 0.9 if k % 2 else 0.1, "volume": 50} for k, i in enumerate(ids)]
    (tmp_path / "gen" / "masklets.json").write_text(json.dumps(masklets))
    pseudo = ClipDataset([folder], labels="pseudo", **kw)
    kept = {m["id"] for m in masklets if m["score"] > 0.5}
    assert set().union(*(pseudo.sample(np.random.default_rng(i)).obj_ids for i in range(5))) <= kept


# ------------------------------------------------------------------ bad input


@pytest.mark.parametrize("kw, word", [
    ({"clip_len": 0}, "clip_len"), ({"max_objects": 0}, "max_objects"), ({"image_size": -8}, "image_size"),
    ({"min_pixels": 0}, "min_pixels"), ({"visible_points": 0}, "visible_points"), ({"things_prob": 1.5}, "things_prob"),
    ({"labels": "gt"}, "labels"),
    ({"max_coverage": 2.0}, "max_coverage"), ({"category_probs": (1, 0)}, "category_probs"),
    ({"camera": "BACK"}, "camera"), ({"clip_len": 5}, "'tiny'"), ({"labels": "pseudo"}, "masklets"),
])
def test_bad_arguments_name_themselves(kw, word):
    with pytest.raises(ValueError, match=word):
        dataset(**kw)


def test_bad_sequences_name_the_argument(tmp_path):
    for bad in ([], [42], SEQ):
        with pytest.raises(ValueError, match="sequences"):
            ClipDataset(bad)
    with pytest.raises(ValueError, match="meta.json"):
        ClipDataset([tmp_path])
    seq = make_sequence()
    seq.extra["masklets"] = [{"id": 10, "score": 0.5}]
    with pytest.raises(ValueError, match="volume"):
        ClipDataset([seq], clip_len=2, labels="pseudo")
    with pytest.raises(ValueError, match="start"):
        dataset().make_clip(0, 1, np.random.default_rng(0))
