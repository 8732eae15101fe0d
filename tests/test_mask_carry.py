"""Mask carry (mask_carry.py) against a brute-force reference and a static scene seen twice."""

import cv2
import numpy as np
import pytest
import torch

from sam4d_lite.geometry import se3_inverse, transform_points
from sam4d_lite.mask_carry import (
    BOUND_GROUND,
    BOUND_LINK,
    BOUND_PAD,
    FILL_SHARE,
    WINDOW_GROW,
    WINDOW_PAD,
    bound_clusters,
    carry_bound,
    carry_points,
    carry_prompts,
    carry_window,
    image_flow,
    model_gray,
    warp_by_flow,
)


def _pose(yaw: float, t) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = torch.tensor([[c, -s], [s, c]])
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T


def _reference(prev_points, prev_probs, T, points, voxel):
    """Plain loop: for each current point, the max probability over moved previous points whose
    cell is within one cell (in every axis) of the current point's cell."""
    moved = prev_points.double() if T is None else transform_points(T, prev_points.double())
    pc = torch.floor(moved / voxel).long()
    out = torch.zeros(prev_probs.shape[0], len(points), dtype=prev_probs.dtype)
    for i, c in enumerate(torch.floor(points.double() / voxel).long()):
        near = (pc - c).abs().max(1).values <= 1
        if near.any():
            out[:, i] = prev_probs[:, near].max(1).values
    return out


def test_carry_points_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    prev = torch.rand(300, 3, generator=g) * 6 - 3
    probs = torch.rand(2, 300, generator=g)
    cur = torch.rand(200, 3, generator=g) * 6 - 3
    T = _pose(0.3, [0.7, -0.2, 0.05])
    probs[:, ::7] = 1e-3  # at or below min_prob: carried as 0
    for TT in (T, None):
        got = carry_points(prev, probs, TT, cur, voxel=0.5, min_prob=1e-2)
        assert torch.allclose(got, _reference(prev, probs.masked_fill(probs <= 1e-2, 0), TT, cur, 0.5))
    assert carry_points(prev, torch.zeros(2, 300), T, cur).eq(0).all()


def test_ego_motion_carries_a_static_object_onto_its_new_points():
    """The same world points seen from two ego poses 3 m apart: with the ego-motion the carried mask
    is the object's mask; without it, it lands 3 m off."""
    g = torch.Generator().manual_seed(1)
    world = torch.cat([torch.rand(400, 3, generator=g) * torch.tensor([2.0, 2.0, 1.5]) + torch.tensor([10.0, 0, 0]),
                       torch.rand(2000, 3, generator=g) * torch.tensor([30.0, 20, 0.1]) - torch.tensor([0, 10, 0])])
    inside = torch.zeros(len(world), dtype=torch.bool)
    inside[:400] = True
    L_prev, L_cur = _pose(0.0, [0, 0, 0]), _pose(0.1, [3.0, 0.5, 0])
    prev_pts = transform_points(se3_inverse(L_prev), world.double()).float()
    keep = torch.randperm(len(world), generator=g)[:1800]  # the new scan samples other points
    cur_pts = transform_points(se3_inverse(L_cur), world[keep].double()).float()
    cur_inside = inside[keep]
    probs = inside.float()[None]
    prompts = carry_prompts({"pts": torch.where(inside, 10.0, -10.0)[None]}, {"pts": torch.tensor([5.0])},
                            prev_pts, L_prev, cur_pts, L_cur, use_ego_motion=True)
    carried = prompts[0].by_modality["pts"].mask > 0.5
    recall = (carried & cur_inside).sum() / cur_inside.sum()
    precision = (carried & cur_inside).sum() / carried.sum()
    assert recall == 1.0 and precision > 0.9
    wrong = carry_points(prev_pts, probs, None, cur_pts) > 0.5
    assert (wrong & cur_inside).sum() / cur_inside.sum() < 0.5


def test_absent_object_carries_an_empty_mask_and_image_is_kept():
    logits = torch.randn(2, 16, 16) * 5
    pts = torch.rand(50, 3)
    out = carry_prompts({"img": logits, "pts": torch.full((2, 50), 8.0)},
                        {"img": torch.tensor([1.0, -1.0]), "pts": torch.tensor([-2.0, 3.0])},
                        pts, torch.eye(4, dtype=torch.float64), pts, torch.eye(4, dtype=torch.float64))
    assert torch.allclose(out[0].by_modality["img"].mask, torch.sigmoid(logits[0]))
    assert not out[1].by_modality["img"].mask.any()
    assert not out[0].by_modality["pts"].mask.any()
    assert (out[1].by_modality["pts"].mask > 0.99).all()


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="prev_probs"):
        carry_points(torch.rand(5, 3), torch.rand(2, 4), None, torch.rand(3, 3))


# ---------------------------------------------------------------------------------- the image warp


def _texture(size: int = 320, seed: int = 0) -> np.ndarray:
    """A smooth random grey texture (uint8), which optical flow can follow everywhere."""
    rng = np.random.default_rng(seed)
    noise = rng.random((size // 8, size // 8)).astype(np.float32)
    big = cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    big += 0.3 * cv2.resize(rng.random((size // 2, size // 2)).astype(np.float32), (size, size))
    return np.clip((big - big.min()) / (big.max() - big.min()) * 255, 0, 255).astype(np.uint8)


def _cells(mask: np.ndarray) -> torch.Tensor:
    """A 256 x 256 float mask as its 64 x 64 stride-4 cells' covered fractions."""
    return torch.from_numpy(cv2.resize(mask, (64, 64), interpolation=cv2.INTER_AREA))


def _iou(a, b) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_identity_and_whole_cell_flow_warps_are_exact():
    g = torch.Generator().manual_seed(3)
    probs = torch.rand(2, 64, 64, generator=g)
    same = warp_by_flow(probs, torch.zeros(256, 256, 2), 256)
    assert torch.allclose(same, probs, atol=1e-6)
    flow = torch.zeros(256, 256, 2)
    flow[..., 0], flow[..., 1] = -8.0, 4.0  # each pixel shows what was 8 px left of it and 4 px below
    moved = warp_by_flow(probs, flow, 256)  # so the mask moves 2 cells right and 1 up
    assert torch.allclose(moved[:, :-1, 2:], probs[:, 1:, :-2], atol=1e-6)
    assert (moved[:, :, :2] == 0).all() and (moved[:, -1] == 0).all()  # nothing comes in from outside


def test_flow_carries_a_mask_with_the_image_it_is_on():
    """The camera image shifts by (6, -4) px and grows by 10/9 about a point (the ego driving
    towards an object): the carried mask must follow both, where leaving it in place does not."""
    tex = _texture()
    M_shift = np.float32([[1, 0, 6], [0, 1, -4]])
    c = np.float32([150.0, 120.0])
    M_zoom = np.float32([[10 / 9, 0, c[0] * (1 - 10 / 9)], [0, 10 / 9, c[1] * (1 - 10 / 9)]])
    prev = tex[:256, :256]
    mask = np.zeros((256, 256), np.float32)
    mask[96:160, 112:176] = 1.0  # a 64 px square, 16 x 16 cells
    for M in (M_shift, M_zoom):
        cur = cv2.warpAffine(tex, M, (320, 320), flags=cv2.INTER_LINEAR)[:256, :256]
        target = cv2.warpAffine(mask, M, (256, 256), flags=cv2.INTER_NEAREST)
        carried = warp_by_flow(_cells(mask)[None], image_flow(prev, cur), 256)[0] > 0.5
        want = _cells(target) > 0.5
        assert _iou(carried, want) > 0.9 > _iou(_cells(mask) > 0.5, want) + 0.1


def test_model_gray_resizes_and_accepts_float_images():
    img = np.zeros((128, 200, 3), np.uint8)
    img[:, :100] = (255, 255, 255)
    g = model_gray(img, 64)
    assert g.shape == (64, 64) and g.dtype == np.uint8
    assert g[:, :30].min() == 255 and g[:, 34:].max() == 0
    assert np.array_equal(model_gray(img.astype(np.float32) / 255.0, 64), g)
    with pytest.raises(ValueError, match="image"):
        model_gray(np.zeros((8, 8)), 64)


def test_carry_prompts_moves_the_image_mask_by_the_flow():
    logits = torch.full((1, 64, 64), -8.0)
    logits[0, 10:20, 10:20] = 8.0
    pts = torch.rand(20, 3)
    eye = torch.eye(4, dtype=torch.float64)
    flow = torch.zeros(256, 256, 2)
    flow[..., 0] = -12.0  # 3 cells right
    out = carry_prompts({"img": logits, "pts": torch.full((1, 20), 8.0)}, {"img": torch.ones(1), "pts": torch.ones(1)},
                        pts, eye, pts, eye, flow=flow, image_size=256)
    assert torch.allclose(out[0].by_modality["img"].mask[:, 3:], torch.sigmoid(logits[0, :, :-3]), atol=1e-6)
    with pytest.raises(ValueError, match="image_size"):
        carry_prompts({"img": logits}, {"img": torch.ones(1)}, pts, eye, pts, eye, flow=flow)
    with pytest.raises(ValueError, match="flow"):
        warp_by_flow(torch.rand(1, 64, 64), torch.zeros(128, 128, 2), 256)


def test_model_carry_follows_the_camera_image():
    """Through SAM4DLite: the frames' grey images give the flow (once per pair of frames), and a
    carried image mask moves with the image content (here 16 camera px = 2 cells to the right)."""
    from sam4d_lite.model import FrameInput, SAM4DLite
    from sam4d_lite.train import tiny_config

    model = SAM4DLite(tiny_config(image_size=128)).eval()
    tex = _texture(seed=1)
    K = np.array([[200.0, 0, 127.5], [0, 200.0, 127.5], [0, 0, 1]])
    c2l = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
    pts = np.random.default_rng(0).uniform([2, -5, -1], [20, 5, 1], (200, 3)).astype(np.float32)
    frames = []
    for t, dx in enumerate((0, 16)):
        img = np.repeat(tex[:256, 40 - dx:296 - dx, None], 3, axis=2)  # content moves dx px right
        frames.append(model.encode_frame(FrameInput(t, np.eye(4), pts, image=img, K=K, camera_to_lidar=c2l)))
    assert frames[0].gray.shape == (128, 128)
    logits = {"img": torch.full((1, 32, 32), -10.0), "pts": torch.full((1, 200), -10.0)}
    logits["img"][0, 10:20, 8:16] = 10.0
    scores = {"img": torch.ones(1), "pts": -torch.ones(1)}
    with torch.no_grad():
        carried = model.carry_prompts(frames[0], logits, scores, frames[1])[0].by_modality["img"].mask
    assert ("flow", 0) in frames[1]._cache
    want = torch.zeros(32, 32, dtype=torch.bool)
    want[10:20, 10:18] = True
    assert _iou(carried > 0.5, want) > 0.85 > _iou(torch.sigmoid(logits["img"][0]) > 0.5, want) + 0.2
    off = SAM4DLite(tiny_config(image_size=128, carry_masks=False))
    assert off.encode_frame(FrameInput(0, np.eye(4), pts, image=img, K=K, camera_to_lidar=c2l)).gray is None


# ------------------------------------------------------------------------- the ego-motion warp
_K = torch.tensor([[100.0, 0, 63.5], [0, 100.0, 63.5], [0, 0, 1]], dtype=torch.float64)  # 128 px model image
_C2L = torch.tensor([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=torch.float64)


def test_ego_sources_finds_where_a_still_point_was():
    """A point of the current frame, lifted at its own depth and moved by the ego-motion, lands
    where the previous camera saw it: the direct projection of its previous LiDAR coordinates."""
    from sam4d_lite.geometry import project
    from sam4d_lite.mask_carry import ego_sources

    g = torch.Generator().manual_seed(2)
    X = torch.rand(50, 3, generator=g, dtype=torch.float64) * torch.tensor([20.0, 8, 3]) + torch.tensor([4.0, -4, -1])
    T_t_prev = _pose(0.05, [1.5, 0.2, 0.0])
    uv, z = project(X, _K, _C2L)
    want, _ = project(transform_points(se3_inverse(T_t_prev), X), _K, _C2L)
    got = ego_sources(uv, z, _K, _C2L, se3_inverse(T_t_prev))
    assert torch.allclose(got, want, atol=1e-9)


def _bar(x: float, y: float, n: int = 40, width: float = 0.1) -> torch.Tensor:
    """Points on a vertical post (a square section ``width`` wide, 3 m tall) at (x, y) of the world."""
    zs = torch.linspace(-1.0, 2.0, n, dtype=torch.float64)
    side = torch.linspace(-width / 2, width / 2, 8, dtype=torch.float64)
    a, b, c = torch.meshgrid(side, side, zs, indexing="ij")
    return torch.stack([a.flatten() + x, b.flatten() + y, c.flatten()], 1)


def _cells_of(points_lidar: torch.Tensor, h: int = 32, S: int = 128) -> torch.Tensor:
    """(h, h) stride-S/h cells that any of the points projects into: a rasterised mask."""
    from sam4d_lite.geometry import project

    uv, z = project(points_lidar, _K, _C2L)
    c = torch.floor((uv + 0.5) / (S / h)).long()
    ok = (z > 0) & (c >= 0).all(1) & (c < h).all(1)
    out = torch.zeros(h, h, dtype=torch.bool)
    out[c[ok, 1], c[ok, 0]] = True
    return out


def test_stands_still_tells_a_still_object_from_a_moving_one():
    from sam4d_lite.mask_carry import stands_still

    T_t_prev = _pose(0.1, [2.0, 0.3, 0.0])
    world = _bar(9.0, 1.0, n=60)
    prev = world[::2]  # each scan samples the surface elsewhere
    cur = transform_points(T_t_prev, world[1::2])
    assert stands_still(transform_points(T_t_prev, prev), cur)
    driven = transform_points(T_t_prev, world[1::2] + torch.tensor([1.0, 0, 0], dtype=torch.float64))  # 1 m on
    assert not stands_still(transform_points(T_t_prev, prev), driven)
    assert not stands_still(torch.zeros(0, 3), cur) and not stands_still(cur, torch.zeros(0, 3))


def test_warp_still_moves_a_still_post_by_the_ego_motion_and_leaves_a_moving_one_to_the_flow():
    """Two posts seen from two ego poses 2 m apart: the still one's carried mask is where its points
    project now (rasterised independently); the one that moved 1 m keeps the flow's carry."""
    from sam4d_lite.mask_carry import warp_still

    L_prev, L_cur = _pose(0.0, [0, 0, 0]), _pose(0.08, [2.0, 0.2, 0])
    T_t_prev = se3_inverse(L_cur) @ L_prev
    # 0.8 m wide at 10 m: 2 cells, so that a mask cell is in or out, not half of it
    still_w, moving_w = _bar(10.0, 1.5, width=0.8), _bar(12.0, -2.0, width=0.8)
    moved_w = moving_w + torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    ground = torch.stack(torch.meshgrid(torch.linspace(4, 20, 30, dtype=torch.float64),
                                        torch.linspace(-6, 6, 30, dtype=torch.float64), indexing="ij"), -1).reshape(-1, 2)
    ground = torch.cat([ground, torch.full((len(ground), 1), -1.5, dtype=torch.float64)], 1)
    to_prev, to_cur = se3_inverse(L_prev), se3_inverse(L_cur)
    prev_pts = transform_points(to_prev, torch.cat([still_w, moving_w, ground]))
    cur_pts = transform_points(to_cur, torch.cat([still_w, moved_w, ground]))
    n = len(still_w)
    pts_probs = torch.zeros(2, len(prev_pts))
    pts_probs[0, :n], pts_probs[1, n: 2 * n] = 1.0, 1.0
    img = torch.stack([_cells_of(transform_points(to_prev, still_w)), _cells_of(transform_points(to_prev, moving_w))]).float()
    flowed = img.clone() * 0.9  # what the flow would give: here the previous masks, marked
    out, still = warp_still(img, flowed, pts_probs, prev_pts.float(), cur_pts.float(), T_t_prev, _K, _C2L, 128)
    assert still.tolist() == [True, False]
    assert torch.equal(out[1], flowed[1])
    want = _cells_of(transform_points(to_cur, still_w))
    assert _iou(out[0] > 0.5, want) > 0.75 and _iou(img[0] > 0.5, want) < 0.4


def _raster_px(points_lidar: torch.Tensor, H: int = 128, W: int = 128) -> torch.Tensor:
    """(H, W) camera pixels that any of the points projects into."""
    from sam4d_lite.geometry import project

    uv, z = project(points_lidar, _K, _C2L)
    c = torch.floor(uv + 0.5).long()
    ok = (z > 0) & (c[:, 0] >= 0) & (c[:, 0] < W) & (c[:, 1] >= 0) & (c[:, 1] < H)
    out = torch.zeros(H, W, dtype=torch.bool)
    out[c[ok, 1], c[ok, 0]] = True
    return out


def test_still_mask_moves_a_still_post_by_the_ego_motion_hides_it_behind_a_passer_and_ignores_a_moving_one():
    """A post (dense surface points) seen from two poses 2 m apart: its prompted-frame mask, moved,
    is where its points project now (rasterised independently); a box of points between the camera
    and the post hides the pixels it covers; a post that drove 1 m gives None."""
    from sam4d_lite.mask_carry import still_mask

    L0, L1 = _pose(0.0, [0, 0, 0]), _pose(0.06, [2.0, 0.2, 0])
    post = _bar(10.0, 1.5, n=200, width=0.3)
    ground = torch.stack(torch.meshgrid(torch.linspace(4, 20, 30, dtype=torch.float64),
                                        torch.linspace(-6, 6, 30, dtype=torch.float64), indexing="ij"), -1).reshape(-1, 2)
    ground = torch.cat([ground, torch.full((len(ground), 1), -1.5, dtype=torch.float64)], 1)
    to0, to1 = se3_inverse(L0), se3_inverse(L1)
    mask0 = _raster_px(transform_points(to0, post)).numpy()
    pts0 = transform_points(to0, post)
    scan1 = transform_points(to1, torch.cat([post, ground]))
    got = still_mask(mask0, pts0, L0, L1, scan1, _K, _C2L)
    want = _raster_px(transform_points(to1, post))
    assert got is not None and _iou(got, want) > 0.7 and _iou(torch.from_numpy(mask0), want) < 0.3
    # a passer 4 m in front of the post, covering its lower half on the current frame
    eye = transform_points(L1, torch.zeros(1, 3, dtype=torch.float64))[0]
    foot = post[post[:, 2] < 0.5]
    passer = eye + (foot - eye) * 0.6  # on the rays from the camera to the post's lower part
    hidden = still_mask(mask0, pts0, L0, L1, transform_points(to1, torch.cat([post, ground, passer])), _K, _C2L)
    covered = _raster_px(transform_points(to1, passer))
    assert hidden is not None and not (hidden & covered).any() and (hidden & ~covered).sum() > 0.5 * (got & ~covered).sum()
    driven = transform_points(to1, torch.cat([post + torch.tensor([1.0, 0, 0], dtype=torch.float64), ground]))
    assert still_mask(mask0, pts0, L0, L1, driven, _K, _C2L) is None


def test_mask_points_keeps_the_surface_a_mask_shows_and_not_the_wall_behind():
    """A post 10 m away before a wall at 20 m: the points its rasterised mask shows are the post's,
    all of them, even from a loose mask (the wall's points in it lie past the depth window); an
    empty mask shows none. ``mask_width`` is the post's width in pixels."""
    from sam4d_lite.mask_carry import mask_points, mask_width

    post = _bar(10.0, 0.5, n=60, width=0.2)
    wall = torch.stack(torch.meshgrid(torch.linspace(-5, 5, 80, dtype=torch.float64),
                                      torch.linspace(-1, 3, 40, dtype=torch.float64), indexing="ij"), -1).reshape(-1, 2)
    wall = torch.cat([torch.full((len(wall), 1), 20.0, dtype=torch.float64), wall], 1)
    scan = torch.cat([post, wall])
    mask = _raster_px(post)
    got = mask_points(mask.numpy(), scan, _K, _C2L)
    assert len(got) == len(post) and torch.equal(got, post)
    loose = torch.nn.functional.max_pool2d(mask.float()[None, None], 5, stride=1, padding=2)[0, 0] > 0
    assert len(mask_points(loose, scan, _K, _C2L)) == len(post)
    assert (torch.cdist(mask_points(loose, scan, _K, _C2L), post).min(1).values == 0).all()
    assert len(mask_points(torch.zeros_like(mask), scan, _K, _C2L)) == 0
    assert 2.0 <= mask_width(mask) <= 4.0  # 0.2 m at 10 m is 2 px at a focal length of 100 px; rasterised, 3-4
    assert mask_width(torch.zeros(4, 4, dtype=torch.bool)) == 0.0
    rect = torch.zeros(20, 20, dtype=torch.bool)
    rect[2:12, 5:8] = True
    assert mask_width(rect) == 3.0


def _clusters_reference(mask, seeds, points, link, ground, pad, share=FILL_SHARE):
    """bound_clusters' written rule with plain loops: flood-fill clusters over the cropped, non-ground
    points; drop the mask's points on unseeded clusters, fill the rest of the seeded ones it holds
    at least ``share`` of; nothing when no cluster has a seed."""
    p = points.double()
    both = p[mask | seeds, :2]
    lo, hi = both.min(0).values - pad, both.max(0).values + pad
    crop = [i for i in range(len(p)) if bool(((p[i, :2] >= lo) & (p[i, :2] <= hi)).all())]
    z = p[crop, 2].numpy()
    level = np.percentile(z, 10) + ground
    crop = [i for i in crop if float(p[i, 2]) >= level]
    clusters, left = [], set(crop)
    while left:
        members, todo = set(), [left.pop()]
        while todo:
            i = todo.pop()
            members.add(i)
            near = [j for j in left if float((p[i] - p[j]).norm()) <= link]
            left.difference_update(near)
            todo.extend(near)
        clusters.append(members)
    drop, fill = torch.zeros_like(mask), torch.zeros_like(mask)
    seeded = [c for c in clusters if any(bool(seeds[i]) for i in c)]
    if not seeded:
        return drop, fill
    for c in clusters:
        held = sum(bool(mask[i]) for i in c) >= share * len(c)
        for i in c:
            if c in seeded and held and not mask[i]:
                fill[i] = True
            if c not in seeded and mask[i]:
                drop[i] = True
    return drop, fill


def _block(rng, centre, size, n):
    return torch.as_tensor(centre + (rng.random((n, 3)) - 0.5) * size, dtype=torch.float32)


def test_carry_bound_drops_the_neighbour_a_mask_spread_onto_and_keeps_the_ground():
    rng = np.random.default_rng(0)
    ground = torch.as_tensor(np.c_[rng.uniform(-4, 12, (600, 2)), rng.normal(-1.7, 0.02, 600)], dtype=torch.float32)
    # Two car bodies above the wheels (below BOUND_GROUND over the road is ground), 1.5 m apart.
    car = _block(rng, np.array([0.0, 0.0, -0.8]), np.array([4.0, 1.8, 1.0]), 400)
    neighbour = _block(rng, np.array([5.5, 0.0, -0.8]), np.array([4.0, 1.8, 1.0]), 400)
    points = torch.cat([ground, car, neighbour])
    is_car = torch.arange(len(points)).ge(600) & torch.arange(len(points)).lt(1000)
    is_neighbour = torch.arange(len(points)) >= 1000
    near_ground = (points[:, 2] < -1.5) & (points[:, 0] > -3) & (points[:, 0] < 9) & (points[:, 1].abs() < 2)
    mask = is_car | is_neighbour | near_ground  # spread over both cars and the road between
    seeds = is_car & (points[:, 0] < -1.0)  # the carry holds the car's back half
    drop = carry_bound(mask, seeds, points)
    assert torch.equal(drop, is_neighbour)  # the neighbour goes, all of it; the car and the road stay
    assert torch.equal(drop, _clusters_reference(mask, seeds, points, BOUND_LINK, BOUND_GROUND, BOUND_PAD)[0])
    # Seeds on the neighbour keep it and drop the car; no seed at all (or no mask) drops nothing.
    assert torch.equal(carry_bound(mask, is_neighbour & (points[:, 0] > 6), points), is_car)
    assert not carry_bound(mask, torch.zeros_like(mask), points).any()
    assert not carry_bound(torch.zeros_like(mask), seeds, points).any()
    with pytest.raises(ValueError, match="bound_clusters"):
        carry_bound(mask[:-1], seeds, points)


def test_bound_clusters_matches_a_flood_fill_on_random_clouds():
    rng = np.random.default_rng(1)
    filled = dropped = 0
    for trial in range(5):
        points = torch.as_tensor(rng.uniform(-3, 3, (150, 3)) * np.array([1, 1, 0.3]), dtype=torch.float32)
        mask = torch.as_tensor(rng.random(150) < 0.5)
        seeds = torch.as_tensor(rng.random(150) < 0.05)
        share = (0.3, 0.5, 0.9, 1.0, 0.5)[trial]
        drop, fill = _clusters_reference(mask, seeds, points, 0.6, 0.1, 0.5, share)
        assert torch.equal(carry_bound(mask, seeds, points, link=0.6, ground=0.1, pad=0.5), drop)
        got = bound_clusters(mask, seeds, points, link=0.6, ground=0.1, pad=0.5, fill_share=share)
        assert torch.equal(got[0], drop) and torch.equal(got[1], fill)
        filled, dropped = filled + int(fill.sum()), dropped + int(drop.sum())
    assert filled and dropped, "an empty fill or drop in every trial would make this vacuous"


def test_bound_clusters_fills_the_hole_in_a_car_and_nothing_it_holds_little_of():
    """A tracked car whose mask lacks its front third (where the camera's view starts, say): the
    hole is filled. A second car the carry also reaches but the mask holds a fifth of stays as it
    is, and so does the road under both."""
    rng = np.random.default_rng(2)
    ground = torch.as_tensor(np.c_[rng.uniform(-4, 12, (600, 2)), rng.normal(-1.7, 0.02, 600)], dtype=torch.float32)
    car = _block(rng, np.array([0.0, 0.0, -0.8]), np.array([4.0, 1.8, 1.0]), 400)
    other = _block(rng, np.array([6.0, 0.0, -0.8]), np.array([4.0, 1.8, 1.0]), 400)
    points = torch.cat([ground, car, other])
    idx = torch.arange(len(points))
    is_car, is_other = (idx >= 600) & (idx < 1000), idx >= 1000
    hole = is_car & (points[:, 0] > 0.7)
    mask = (is_car & ~hole) | (is_other & (points[:, 0] < 4.8))
    seeds = (is_car & (points[:, 0] < -1.0)) | (is_other & (points[:, 0] < 4.5))
    assert 0.1 < float(mask[is_other].float().mean()) < 0.3 and int(hole.sum()) > 50
    drop, fill = bound_clusters(mask, seeds, points)
    assert torch.equal(fill, hole) and not drop.any()
    assert torch.equal(fill, _clusters_reference(mask, seeds, points, BOUND_LINK, BOUND_GROUND, BOUND_PAD)[1])
    with pytest.raises(ValueError, match="fill_share"):
        bound_clusters(mask, seeds, points, fill_share=0.0)


def test_carry_window_is_the_carrys_box_dilated_by_its_grown_side():
    """The window against OpenCV: the box of the carry's cells over 0.5, filled, dilated by a square
    of half-side ``ceil(grow * longer side) + pad``; on random carries, clipped at the edges."""
    rng = np.random.default_rng(4)
    for trial in range(20):
        h, w = 24, 32
        carried = torch.zeros(h, w)
        y, x = rng.integers(0, h - 3), rng.integers(0, w - 3)
        dy, dx = rng.integers(1, 12, size=2)
        carried[y: y + dy, x: x + dx] = torch.as_tensor(rng.uniform(0.2, 1.0, (min(dy, h - y), min(dx, w - x))), dtype=torch.float32)
        grow, pad = (WINDOW_GROW, WINDOW_PAD) if trial % 2 else (rng.uniform(0, 1), int(rng.integers(0, 4)))
        on = carried.numpy() > 0.5
        got = carry_window(carried, grow, pad)
        if not on.any():
            assert got is None
            continue
        ys, xs = np.nonzero(on)
        box = np.zeros((h, w), np.uint8)
        box[ys.min(): ys.max() + 1, xs.min(): xs.max() + 1] = 1
        r = int(np.ceil(grow * max(np.ptp(ys) + 1, np.ptp(xs) + 1))) + pad
        want = cv2.dilate(box, np.ones((2 * r + 1, 2 * r + 1), np.uint8), borderValue=0).astype(bool)
        assert np.array_equal(got.numpy(), want), trial
    assert carry_window(torch.full((8, 8), 0.4)) is None  # nothing over 0.5: judged absent, no window
    with pytest.raises(ValueError, match="carried"):
        carry_window(torch.zeros(1, 8, 8))
    with pytest.raises(ValueError, match="grow"):
        carry_window(torch.ones(8, 8), grow=-1)
