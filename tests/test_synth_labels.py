"""The generator's labels against independent computations: LiDAR vs camera depth and ids,
boxes vs points, poses vs static geometry, rigid motion of movers, culling vs brute force."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

import data_synth as ds
from data_synth.generate import SceneBuilder


def small_config(**kw):
    base = dict(seed=7, num_frames=3, cameras=ds.CAMERA_NAMES, image_width=128, image_height=96, lidar_columns=512)
    return ds.SceneConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def seq():
    return ds.generate_sequence(small_config())


def to_world(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


def project(seq, name, points):
    cam = seq.cameras[name]
    l2c = np.linalg.inv(cam.camera_to_lidar)
    pc = to_world(l2c, points.astype(np.float64))
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(cam.K[0, 0] * pc[:, 0] / z + cam.K[0, 2]).astype(np.int64)
        v = np.round(cam.K[1, 1] * pc[:, 1] / z + cam.K[1, 2]).astype(np.int64)
    ok = (z > 0.5) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    return u, v, z, ok


def test_lidar_agrees_with_camera_depth_and_ids(seq):
    f = seq.frames[1]
    for name in seq.cameras:
        cam = seq.cameras[name]
        u, v, z, ok = project(seq, name, f.points)
        assert ok.sum() > 200, name
        inst = f.instance_maps[name][v[ok], u[ok]]
        same = inst == f.point_instance[ok]
        # A point's id is its pixel's id, except where the camera, mounted elsewhere on the roof,
        # sees something nearer (parallax occlusion); those points are excluded in the 2nd check.
        visible = f.depths[name][v[ok], u[ok]] > z[ok] - 0.5
        assert same.mean() > 0.8, (name, same.mean())
        assert same[visible].mean() > 0.95, (name, same[visible].mean())

        # Depth: the LiDAR point's camera z against the depth map at its sub-pixel position.
        # 1/depth is bilinear in (u, v) on a plane, so interpolate it between the 4 pixels
        # around the point, where all 4 see the point's own instance (the same surface).
        pc = to_world(np.linalg.inv(cam.camera_to_lidar), f.points[ok].astype(np.float64))
        uf = cam.K[0, 0] * pc[:, 0] / pc[:, 2] + cam.K[0, 2]
        vf = cam.K[1, 1] * pc[:, 1] / pc[:, 2] + cam.K[1, 2]
        u0, v0 = np.floor(uf).astype(int), np.floor(vf).astype(int)
        inner = (u0 >= 0) & (v0 >= 0) & (u0 + 1 < cam.width) & (v0 + 1 < cam.height)
        uf, vf, u0, v0, zc, pid = uf[inner], vf[inner], u0[inner], v0[inner], pc[inner, 2], f.point_instance[ok][inner]
        D, I = f.depths[name], f.instance_maps[name]
        corners = [(v0, u0), (v0, u0 + 1), (v0 + 1, u0), (v0 + 1, u0 + 1)]
        good = np.all([(I[a, b] == pid) & (D[a, b] > 0) for a, b in corners], axis=0)
        au, av = uf - u0, vf - v0
        w = [(1 - au) * (1 - av), au * (1 - av), (1 - au) * av, au * av]
        with np.errstate(divide="ignore"):
            inv = sum(wk * (1.0 / D[a, b]) for wk, (a, b) in zip(w, corners))
        err = np.abs(1.0 / inv[good] - zc[good])
        assert good.sum() > 100, name
        assert np.median(err) < 0.04, (name, np.median(err))  # noise std is 2 cm


def test_ids_are_consistent_with_tables(seq):
    inst_class = {i.id: i.class_id for i in seq.instances}
    lut = np.zeros(max(inst_class) + 1, np.int64)
    for i, c in inst_class.items():
        lut[i] = c
    for f in seq.frames:
        assert np.array_equal(lut[f.point_instance], f.point_semantic)
        for name in seq.cameras:
            assert np.array_equal(lut[f.instance_maps[name]], f.semantic_maps[name])
            sky = f.depths[name] == 0
            assert (f.instance_maps[name][sky] == 0).all()


def test_every_movable_object_has_a_box_in_every_frame(seq):
    movable = sorted(i.id for i in seq.instances if i.class_id in ds.MOVABLE_CLASS_IDS)
    for f in seq.frames:
        assert f.boxes.dtype == np.float32 and f.boxes.shape == (len(movable), 9)
        assert sorted(f.boxes[:, 0].astype(int)) == movable
        for row in f.boxes:
            assert seq.instance(int(row[0])).class_id == int(row[1])


def box_frame(row, points):
    """Points in the frame of a (9,) box row: centred, x along its heading."""
    c, s = np.cos(row[8]), np.sin(row[8])
    d = points - row[2:5]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)


def test_boxes_contain_their_points(seq):
    checked = 0
    for f in seq.frames:
        for row in f.boxes:
            pts = f.points[f.point_instance == int(row[0])]
            if len(pts) < 5:
                continue
            local = box_frame(row, pts)
            inside = (np.abs(local) <= row[5:8] / 2 + 0.1).all(1)  # 0.1 m: range noise
            assert inside.mean() > 0.99, (int(row[0]), inside.mean())
            checked += 1
    assert checked > 10


def test_static_points_coincide_in_the_world(seq):
    dynamic = {i.id for i in seq.instances if i.dynamic}
    worlds = []
    for f in seq.frames[:2]:
        static = ~np.isin(f.point_instance, list(dynamic)) & (np.linalg.norm(f.points, axis=1) < 30)
        worlds.append(to_world(f.lidar_to_world, f.points[static].astype(np.float64)))
    d_true = cKDTree(worlds[0]).query(worlds[1])[0]
    # Control: a pose error of 0.3 m across the street and up must look clearly worse (an error
    # along the street would hide in the street's own symmetry).
    d_wrong = cKDTree(worlds[0]).query(worlds[1] + [0.0, 0.3, 0.3])[0]
    assert np.median(d_true) < 0.12, np.median(d_true)
    assert np.median(d_wrong) > 2 * np.median(d_true)


def test_static_points_lie_on_the_static_world(seq):
    """Independent of the scan pattern: world-mapped static points sit on the static meshes."""
    import open3d as o3d

    b = SceneBuilder(small_config())
    f = seq.frames[2]
    dynamic = {i.id for i in seq.instances if i.dynamic}
    static = ~np.isin(f.point_instance, list(dynamic))
    w = to_world(f.lidar_to_world, f.points[static].astype(np.float64)).astype(np.float32)
    dist = b.renderer.static_scene.compute_distance(o3d.core.Tensor(w)).numpy()
    assert np.median(dist) < 0.03 and np.quantile(dist, 0.95) < 0.1


def test_moving_object_points_coincide_in_its_box_frame(seq):
    f0, f2 = seq.frames[0], seq.frames[2]
    dyn = [i.id for i in seq.instances if i.dynamic]
    counts = [(min((f0.point_instance == k).sum(), (f2.point_instance == k).sum()), k) for k in dyn]
    n, k = max(counts)
    assert n > 30
    loc = []
    for f in (f0, f2):
        row = f.boxes[f.boxes[:, 0] == k][0]
        loc.append(box_frame(row, f.points[f.point_instance == k].astype(np.float64)))
    d = cKDTree(loc[0]).query(loc[1])[0]
    assert np.median(d) < 0.15, np.median(d)


def test_culled_dynamic_cast_equals_brute_force(monkeypatch):
    """Casting only the rays that the box footprints select gives exactly the brute-force result."""
    cfg = small_config(num_frames=1, lidar_drop_prob=0.0, lidar_range_noise_m=0.0, cameras=("FRONT", "SIDE_LEFT"))
    fast = SceneBuilder(cfg).frame(0)
    slow_builder = SceneBuilder(cfg)
    monkeypatch.setattr(slow_builder.renderer, "dynamic_ray_mask",
                        lambda poses: np.ones(slow_builder.renderer.num_rays, bool))
    slow = slow_builder.frame(0)
    assert np.array_equal(fast.points, slow.points)
    assert np.array_equal(fast.point_instance, slow.point_instance)
    for name in cfg.cameras:
        assert np.array_equal(fast.instance_maps[name], slow.instance_maps[name])
        assert np.array_equal(fast.depths[name], slow.depths[name])


def test_ego_body_is_removed_from_the_scan(seq):
    for f in seq.frames:
        p = f.points
        on_roof = (np.abs(p[:, 0]) < 2.4) & (np.abs(p[:, 1]) < 1.0) & (p[:, 2] > -2.0 + 0.2)
        assert not on_roof.any()
    assert (np.linalg.norm(seq.frames[0].points, axis=1) >= 1.0).all()
