"""Mask carry (mask_carry.py) against a brute-force reference and a static scene seen twice."""

import numpy as np
import pytest
import torch

from sam4d_lite.geometry import se3_inverse, transform_points
from sam4d_lite.mask_carry import carry_points, carry_prompts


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
    for TT in (T, None):
        got = carry_points(prev, probs, TT, cur, voxel=0.5)
        assert torch.allclose(got, _reference(prev, probs, TT, cur, 0.5))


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
