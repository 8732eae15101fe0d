"""Tests of sam4d_lite.modeling.geometry: poses, projection/lifting (Eq. 2) and voxelization."""

import itertools

import numpy as np
import pytest
import torch

from sam4d_lite.modeling.geometry import (
    check_rigid,
    lift,
    project,
    relative_pose,
    se3_inverse,
    transform_points,
    voxelize,
)


def random_pose(rng: np.random.Generator, scale: float = 50.0) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    T = np.eye(4)
    T[:3, :3] = q
    T[:3, 3] = rng.normal(size=3) * scale
    return T


def front_camera() -> tuple[np.ndarray, np.ndarray]:
    K = np.array([[120.0, 0.0, 64.0], [0.0, 110.0, 60.0], [0.0, 0.0, 1.0]])
    c2l = np.eye(4)
    # camera z forward = LiDAR x, camera x right = LiDAR -y, camera y down = LiDAR -z
    c2l[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c2l[:3, 3] = [1.5, 0.1, 1.6]
    return K, c2l


def test_se3_inverse_and_transform_roundtrip():
    rng = np.random.default_rng(0)
    T = random_pose(rng)
    np.testing.assert_allclose(se3_inverse(T) @ T, np.eye(4), atol=1e-12)
    x = rng.normal(size=(5, 7, 3))
    back = transform_points(se3_inverse(T), transform_points(T, x))
    np.testing.assert_allclose(back, x, atol=1e-10)
    # torch in, torch out, dtype kept
    xt = torch.from_numpy(x).float()
    out = transform_points(torch.from_numpy(T), xt)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32 and out.shape == xt.shape


def test_relative_pose_maps_src_points_into_t():
    rng = np.random.default_rng(1)
    L_t, L_src = random_pose(rng), random_pose(rng)
    x_src = rng.normal(size=(20, 3)) * 10
    world = transform_points(L_src, x_src)
    expected_t = transform_points(np.linalg.inv(L_t), world)
    T = relative_pose(L_t, L_src)
    np.testing.assert_allclose(transform_points(T, x_src), expected_t, atol=1e-9)
    Tt = relative_pose(torch.from_numpy(L_t), torch.from_numpy(L_src))
    assert isinstance(Tt, torch.Tensor) and Tt.dtype == torch.float64
    np.testing.assert_allclose(Tt.numpy(), T, atol=1e-12)


def test_lift_of_project_returns_the_point():
    K, c2l = front_camera()
    rng = np.random.default_rng(2)
    x = np.stack([rng.uniform(3, 40, 100), rng.uniform(-10, 10, 100), rng.uniform(-2, 3, 100)], 1)
    uv, z = project(x, K, c2l)
    assert (z > 0).all()
    np.testing.assert_allclose(lift(uv, z, K, c2l), x, atol=1e-9)
    # torch float32 path is differentiable and keeps dtype
    xt = torch.tensor(x, dtype=torch.float32, requires_grad=True)
    uvt, zt = project(xt, K, c2l)
    back = lift(uvt, zt, K, c2l)
    assert back.dtype == torch.float32
    torch.testing.assert_close(back, xt, atol=1e-4, rtol=1e-5)
    back.sum().backward()
    assert xt.grad is not None and torch.isfinite(xt.grad).all()


def test_project_of_lift_returns_the_pixel():
    K, c2l = front_camera()
    u, v = np.meshgrid(np.arange(0, 128, 16.0), np.arange(0, 120, 15.0))
    uv = np.stack([u, v], -1)
    d = np.linspace(1.0, 60.0, uv[..., 0].size).reshape(uv.shape[:-1])
    uv2, z2 = project(lift(uv, d, K, c2l), K, c2l)
    np.testing.assert_allclose(uv2, uv, atol=1e-8)
    np.testing.assert_allclose(z2, d, atol=1e-9)
    # depth broadcasts: K depth bins for the same pixels
    bins = torch.tensor([2.0, 5.0, 10.0])
    xyz = lift(torch.tensor(uv.reshape(-1, 1, 2)), bins, K, c2l)
    assert xyz.shape == (uv[..., 0].size, 3, 3)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.diag([2.0, 2.0, 2.0, 1.0]), "orthonormal"),
        (np.full((4, 4), np.nan), "finite"),
        (np.eye(3), "4x4"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "determinant"),
        (np.vstack([np.eye(4)[:3], [0.0, 0.0, 1.0, 1.0]]), "last row"),
    ],
)
def test_check_rigid_rejects_and_names_argument(bad, match):
    with pytest.raises(ValueError, match="camera_to_lidar") as err:
        check_rigid(bad, "camera_to_lidar")
    assert match in str(err.value)


def test_check_rigid_accepts_poses():
    rng = np.random.default_rng(3)
    T = random_pose(rng)
    assert check_rigid(T, "T") is T
    check_rigid(torch.from_numpy(T).float(), "T")


def test_voxelize_matches_brute_force():
    rng = np.random.default_rng(4)
    xyz = rng.uniform(-5, 5, size=(400, 3)).astype(np.float32)
    xyz[:5] = [[-2.0, -2.0, -1.0], [2.0, 0.0, 0.0], [1.999, 1.999, 0.999], [0, 0, 1.0], [np.nan, 0, 0]]
    vs, rng_ = 0.5, ((-2.0, 2.0), (-2.0, 2.0), (-1.0, 1.0))
    vox = voxelize(torch.from_numpy(xyz), vs, rng_)

    keys = []
    for p in xyz.astype(np.float64):
        ok = all(lo <= c < hi for c, (lo, hi) in zip(p, rng_))
        keys.append(tuple(int(np.floor((c - lo) / vs)) for c, (lo, _) in zip(p, rng_)) if ok else None)
    unique = sorted({k for k in keys if k is not None})
    assert vox.coords.tolist() == [list(k) for k in unique]
    expected = [unique.index(k) if k is not None else -1 for k in keys]
    assert vox.point_to_voxel.tolist() == expected
    assert vox.coords.dtype == torch.long and vox.point_to_voxel.dtype == torch.long
    torch.testing.assert_close(vox.origin, torch.tensor([-2.0, -2.0, -1.0]))
    assert vox.grid_size.tolist() == [8, 8, 4]
    # every in-range point lies inside its voxel
    inside = vox.point_to_voxel >= 0
    centres = vox.centres()[vox.point_to_voxel[inside]]
    assert (torch.from_numpy(xyz)[inside] - centres).abs().max() <= vs / 2 + 1e-6


def test_voxelize_rejects_bad_input():
    with pytest.raises(ValueError, match="xyz"):
        voxelize(np.zeros((4, 2)), 0.5, ((0, 1), (0, 1), (0, 1)))
    with pytest.raises(ValueError, match="voxel_size"):
        voxelize(np.zeros((4, 3)), 0.0, ((0, 1), (0, 1), (0, 1)))
    with pytest.raises(ValueError, match="point_range"):
        voxelize(np.zeros((4, 3)), 0.5, ((1, 0), (0, 1), (0, 1)))
    empty = voxelize(np.zeros((0, 3)), 0.5, ((0, 1), (0, 1), (0, 1)))
    assert empty.coords.shape == (0, 3) and empty.point_to_voxel.shape == (0,)


def test_voxel_order_is_lexicographic():
    pts = np.array(list(itertools.product([1.2, 0.2], [0.7, 0.1], [0.3, 0.9])), dtype=np.float32)
    c = voxelize(pts, 0.5, ((0, 2), (0, 2), (0, 2))).coords.tolist()
    assert c == sorted(c)
