"""Tests of the image and LiDAR encoders: shapes and strides, validity, invariances, gradients."""

import numpy as np
import pytest
import torch

from sam4d_lite.modeling.geometry import voxelize
from sam4d_lite.modeling.image_encoder import ImageEncoder, normalize_image
from sam4d_lite.modeling.lidar_encoder import LidarEncoder
from sam4d_lite.utils import count_parameters

RANGE = ((-8.0, 8.0), (-8.0, 8.0), (-2.0, 2.0))


def small_scan(seed: int = 0, n: int = 1500) -> torch.Tensor:
    """Ground plane, a wall and a box-shaped object; some points out of range."""
    g = torch.Generator().manual_seed(seed)
    ground = torch.cat([torch.rand(n, 2, generator=g) * 18 - 9, torch.full((n, 1), -1.5)], 1)
    wall = torch.cat(
        [
            torch.rand(n // 3, 1, generator=g) * 16 - 8,
            torch.full((n // 3, 1), 6.0),
            torch.rand(n // 3, 1, generator=g) * 3 - 1.5,
        ],
        1,
    )
    box = torch.rand(n // 3, 3, generator=g) * torch.tensor([2.0, 1.0, 1.5]) + torch.tensor([2.0, -3.0, -1.5])
    pts = torch.cat([ground, wall, box])
    return pts + 0.01 * torch.randn(pts.shape, generator=g)


def lidar_encoder(seed: int = 0) -> LidarEncoder:
    torch.manual_seed(seed)
    return LidarEncoder(d_model=32, voxel_size=0.25, point_range=RANGE, channels=(8, 16, 16, 24, 32))


# ---------------------------------------------------------------------------- LiDAR


def test_lidar_shapes_strides_and_point_indices():
    pts = small_scan()
    f = lidar_encoder()(pts)
    assert (f.s16.stride, f.s8.stride, f.s4.stride) == (16, 8, 4)
    assert (f.s16.num_channels, f.s8.num_channels, f.s4.num_channels) == (32, 8, 4)
    assert f.point_feats.shape == (pts.shape[0], 4)
    vox = voxelize(pts, 0.25, RANGE)
    base = vox.coords[vox.point_to_voxel[f.point_valid]]
    assert torch.equal(f.s16.coords[f.point_to_s16[f.point_valid]], base // 16)
    assert torch.equal(f.s4.coords[f.point_to_s4[f.point_valid]], base // 4)
    # s8 coords are the parents of s4's
    assert torch.equal(f.s8.coords, torch.unique(f.s4.coords // 2, dim=0))
    # every point lies inside its stride-16 voxel
    c16 = f.s16.centres()[f.point_to_s16[f.point_valid]]
    assert (pts[f.point_valid] - c16).abs().max() <= 0.25 * 16 / 2 + 1e-5


def test_lidar_out_of_range_points_are_invalid():
    pts = small_scan()
    lo = torch.tensor([r[0] for r in RANGE])
    hi = torch.tensor([r[1] for r in RANGE])
    expected = ((pts >= lo) & (pts < hi)).all(1)
    assert (~expected).sum() > 50  # the scan has points outside
    f = lidar_encoder()(pts.numpy())  # numpy in is fine
    assert torch.equal(f.point_valid, expected)
    assert (f.point_feats[~expected] == 0).all()
    assert (f.point_to_s16[~expected] == -1).all() and (f.point_to_s4[~expected] == -1).all()
    assert (f.point_to_s16[expected] >= 0).all() and (f.point_to_s4[expected] >= 0).all()


def test_lidar_is_invariant_to_point_order():
    pts = small_scan(1)
    perm = torch.randperm(pts.shape[0], generator=torch.Generator().manual_seed(3))
    enc = lidar_encoder()
    a, b = enc(pts), enc(pts[perm])
    torch.testing.assert_close(b.s16.feats, a.s16.feats, atol=1e-5, rtol=1e-5)  # same sorted coords
    torch.testing.assert_close(b.point_feats, a.point_feats[perm], atol=1e-5, rtol=1e-5)
    assert torch.equal(b.point_to_s4, a.point_to_s4[perm])


def test_lidar_gradients_reach_every_parameter():
    enc = lidar_encoder()
    f = enc(small_scan(2))
    g = torch.Generator().manual_seed(0)
    loss = sum(
        (t * torch.randn(t.shape, generator=g)).sum()
        for t in (f.s16.feats, f.s8.feats, f.s4.feats, f.point_feats)
    )
    loss.backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_lidar_deterministic_for_a_seed():
    pts = small_scan(4)
    a, b = lidar_encoder(7)(pts), lidar_encoder(7)(pts)
    assert torch.equal(a.point_feats, b.point_feats) and torch.equal(a.s16.feats, b.s16.feats)


def test_lidar_rejects_bad_points():
    enc = lidar_encoder()
    with pytest.raises(ValueError, match="`points` must be a non-empty"):
        enc(torch.zeros(0, 3))
    with pytest.raises(ValueError, match="`points`"):
        enc(torch.zeros(10, 2))
    with pytest.raises(ValueError, match="point_range"):
        enc(torch.full((10, 3), 100.0))


def test_lidar_default_size_is_lite():
    assert 0.3e6 < count_parameters(LidarEncoder()) < 2e6


# ---------------------------------------------------------------------------- image


def image_encoder(seed: int = 0) -> ImageEncoder:
    torch.manual_seed(seed)
    return ImageEncoder(d_model=32, image_size=64, channels=(8, 16, 24, 32))


def test_image_shapes_and_strides():
    f = image_encoder()(torch.randn(2, 3, 64, 64))
    assert f.s16.shape == (2, 32, 4, 4)
    assert f.s8.shape == (2, 8, 8, 8)
    assert f.s4.shape == (2, 4, 16, 16)
    # another multiple of 16 works too (position embedding is interpolated)
    assert image_encoder()(torch.randn(1, 3, 96, 96)).s16.shape == (1, 32, 6, 6)
    with pytest.raises(ValueError, match="`image`"):
        image_encoder()(torch.randn(1, 3, 60, 64))


def test_image_batch_items_are_independent():
    enc = image_encoder()
    x = torch.randn(3, 3, 64, 64)
    batched = enc(x).s16
    torch.testing.assert_close(batched[1:2], enc(x[1:2]).s16, atol=1e-5, rtol=1e-5)


def test_image_gradients_reach_every_parameter():
    enc = image_encoder()
    f = enc(torch.randn(1, 3, 64, 64))
    (f.s16.square().mean() + f.s8.square().mean() + f.s4.square().mean()).backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_image_deterministic_for_a_seed():
    x = torch.randn(1, 3, 64, 64)
    assert torch.equal(image_encoder(3)(x).s16, image_encoder(3)(x).s16)


def test_normalize_image():
    rgb = np.zeros((48, 80, 3), dtype=np.uint8)
    rgb[..., 0] = 255
    x = normalize_image(rgb, 64)
    assert x.shape == (1, 3, 64, 64) and x.dtype == torch.float32
    torch.testing.assert_close(
        x[0, :, 10, 10], torch.tensor([(1 - 0.485) / 0.229, -0.456 / 0.224, -0.406 / 0.225])
    )
    same = normalize_image(torch.from_numpy(rgb), 64)
    torch.testing.assert_close(x, same)
    with pytest.raises(ValueError, match="`image`"):
        normalize_image(np.zeros((4, 4)), 64)
