"""Mask carry (mask_carry.py) against a brute-force reference and a static scene seen twice."""

import numpy as np
import pytest
import torch

from sam4d_lite.geometry import project, se3_inverse, transform_points
from sam4d_lite.mask_carry import carry_points, carry_prompts, image_motion, warp_image_probs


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


# A forward-looking camera on the ego: camera z = LiDAR x, camera x = -LiDAR y, camera y = -LiDAR z.
_C2L = torch.tensor([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=torch.float64)
_K = torch.tensor([[100.0, 0, 127.5], [0, 100.0, 127.5], [0, 0, 1]], dtype=torch.float64)


def _footprint(points: torch.Tensor, size: int = 64, S: int = 256) -> torch.Tensor:
    """Stride-4 cells (size x size) that the points project into: the reference rasteriser."""
    uv, z = project(points.double(), _K, _C2L)
    out = torch.zeros(size, size)
    c = torch.floor((uv + 0.5) * size / S).long()
    ok = (z > 0) & (c >= 0).all(1) & (c < size).all(1)
    out[c[ok, 1], c[ok, 0]] = 1.0
    return out


def test_identity_and_whole_cell_warps_are_exact():
    g = torch.Generator().manual_seed(3)
    probs = torch.rand(2, 64, 64, generator=g)
    same = warp_image_probs(probs, torch.tensor([[1.0, 0, 0], [1.0, 0, 0]]), 256)
    assert torch.allclose(same, probs, atol=1e-6)
    moved = warp_image_probs(probs, torch.tensor([[1.0, 8.0, -4.0], [1.0, 0, 0]]), 256)  # 2 cells right, 1 up
    assert torch.allclose(moved[0, :-1, 2:], probs[0, 1:, :-2], atol=1e-6)
    assert (moved[0, :, :2] == 0).all() and (moved[0, -1] == 0).all()  # nothing comes in from outside


def test_image_motion_follows_a_static_object_under_ego_motion():
    """A plane facing the camera 10 m ahead; the ego drives 1 m towards it: the image footprint
    grows by 10/9 about the principal point, which the fitted warp must reproduce."""
    ys, zs = torch.meshgrid(torch.linspace(1.0, 2.6, 30), torch.linspace(-0.5, 1.0, 30), indexing="ij")
    plane = torch.stack([torch.full_like(ys, 10.0), ys, zs], -1).reshape(-1, 3)
    T = torch.eye(4, dtype=torch.float64)
    T[0, 3] = -1.0  # previous LiDAR coordinates -> current ones
    cur = transform_points(T, plane.double()).float()
    probs = torch.ones(1, len(plane))
    carried = carry_points(plane, probs, T, cur)
    motion = image_motion(plane, probs, carried, T, cur, _K, _C2L)
    s, dx, dy = motion[0].tolist()
    assert s == pytest.approx(10 / 9, rel=1e-3)
    u0, _ = project(plane.double(), _K, _C2L)
    u1, _ = project(cur.double(), _K, _C2L)
    assert torch.allclose(s * u0 + torch.tensor([dx, dy], dtype=torch.float64), u1, atol=1e-3)
    before, after = _footprint(plane), _footprint(cur)
    warped = warp_image_probs(before[None], motion, 256)[0] > 0.5

    def iou(a, b):
        return float((a & b).sum() / (a | b).sum())

    assert iou(warped, after > 0) > 0.95 > iou(before > 0, after > 0) + 0.1


def test_image_motion_needs_points():
    T = torch.eye(4, dtype=torch.float64)
    pts = torch.rand(10, 3) + torch.tensor([5.0, 0, 0])
    probs = torch.zeros(1, 10)
    probs[0, :2] = 1.0  # two points: too few to fit a warp
    motion = image_motion(pts, probs, probs, T, pts, _K, _C2L)
    assert motion.tolist() == [[1.0, 0.0, 0.0]]


def test_image_motion_is_not_trusted_where_the_modalities_disagree():
    """The LiDAR motion moves the image mask only if the object's points project into it."""
    ys, zs = torch.meshgrid(torch.linspace(1.0, 2.6, 30), torch.linspace(-0.5, 1.0, 30), indexing="ij")
    plane = torch.stack([torch.full_like(ys, 10.0), ys, zs], -1).reshape(-1, 3)
    T = torch.eye(4, dtype=torch.float64)
    T[0, 3] = -1.0
    cur = transform_points(T, plane.double()).float()
    probs = torch.ones(1, len(plane))
    carried = carry_points(plane, probs, T, cur)
    agree = image_motion(plane, probs, carried, T, cur, _K, _C2L, prev_image=_footprint(plane)[None], image_size=256)
    assert agree[0, 0] == pytest.approx(10 / 9, rel=1e-3)
    elsewhere = torch.zeros(1, 64, 64)
    elsewhere[0, :5, :5] = 1.0  # the image mask is on something else
    apart = image_motion(plane, probs, carried, T, cur, _K, _C2L, prev_image=elsewhere, image_size=256)
    assert apart.tolist() == [[1.0, 0.0, 0.0]]
