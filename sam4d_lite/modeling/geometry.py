"""Geometry shared by every part of sam4d-lite: SE(3) poses, camera projection and lifting,
voxelization of LiDAR points.

Conventions (docs/ARCHITECTURE.md): right-handed, z up, metres; the LiDAR frame is the ego
frame; a pose is a 4x4 float64 matrix; ``camera_to_lidar`` maps camera coordinates (OpenCV:
x right, y down, z forward) to the LiDAR frame; ``lidar_to_world`` is the ego pose; image
points are (u, v) pixels measured with the intrinsics ``K`` exactly as given.

Lifting a pixel with a depth into 3D is Eq. 2 of the paper (Sec. 4.3),

    x_img = T_c^l K^-1 [u d, v d, d, 1]^T,

and ``project`` is its inverse. Motion-aware memory attention (Sec. 4.4, Eq. 8) moves memory
positions from frame t' to frame t with ``relative_pose``.

Inputs may be numpy arrays or torch tensors. The type (and dtype) of the *points* argument
decides the type of the result; poses and intrinsics are used in float64 internally so that
world-scale translations do not lose precision in float32. The torch path is differentiable
with respect to points, pixels and depths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = [
    "Voxels",
    "check_rigid",
    "lift",
    "project",
    "relative_pose",
    "se3_inverse",
    "transform_points",
    "voxelize",
]


# ---------------------------------------------------------------------------- helpers


def _to_torch(x, *, name: str, device=None, dtype=None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x
    elif isinstance(x, (np.ndarray, list, tuple, float, int)):
        t = torch.as_tensor(np.asarray(x))
    else:
        raise TypeError(f"`{name}` must be a numpy array or a torch tensor, got {type(x).__name__}")
    if device is not None or dtype is not None:
        t = t.to(device=device if device is not None else t.device, dtype=dtype or t.dtype)
    return t


def _out_like(t: torch.Tensor, ref):
    """Return ``t`` in the container type and floating dtype of ``ref``."""
    if isinstance(ref, torch.Tensor):
        return t.to(ref.dtype) if ref.is_floating_point() else t.float()
    ref = np.asarray(ref)
    dtype = ref.dtype if np.issubdtype(ref.dtype, np.floating) else np.float64
    return t.detach().cpu().numpy().astype(dtype, copy=False)


def _check_last_dim(t: torch.Tensor, k: int, name: str) -> None:
    if t.ndim < 1 or t.shape[-1] != k:
        raise ValueError(f"`{name}` must have shape (..., {k}), got {tuple(t.shape)}")


# ---------------------------------------------------------------------------- SE(3)


def check_rigid(T, name: str = "T", *, atol: float = 1e-5):
    """Raise ``ValueError`` naming ``name`` unless ``T`` is a finite 4x4 rigid transform.

    Rigid means: rotation block orthonormal with determinant +1 (to ``atol``) and last row
    exactly ``0 0 0 1``. A batch (...,4,4) is accepted; every matrix must pass. Returns ``T``
    unchanged so that it can be used inline.
    """
    t = _to_torch(T, name=name, dtype=torch.float64)
    if t.ndim < 2 or tuple(t.shape[-2:]) != (4, 4):
        raise ValueError(f"`{name}` must be a 4x4 matrix, got shape {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"`{name}` must be finite, it contains NaN or inf")
    last = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64, device=t.device)
    if not torch.equal(t[..., 3, :], last.expand_as(t[..., 3, :])):
        raise ValueError(f"`{name}` must have last row [0, 0, 0, 1], got {t[..., 3, :].tolist()}")
    R = t[..., :3, :3]
    eye = torch.eye(3, dtype=torch.float64, device=t.device)
    err = (R.transpose(-1, -2) @ R - eye).abs().amax()
    if err > atol:
        raise ValueError(
            f"`{name}` rotation block is not orthonormal (max |R^T R - I| = {err:.2e}); "
            "a scaled or sheared matrix is not a rigid pose"
        )
    det = torch.linalg.det(R)
    if ((det - 1.0).abs() > atol).any():
        raise ValueError(f"`{name}` rotation block must have determinant +1 (a reflection is not a pose)")
    return T


def se3_inverse(T):
    """Inverse of a rigid transform (...,4,4) by ``[R^T, -R^T t]``, without a general inverse."""
    t = _to_torch(T, name="T", dtype=torch.float64)
    if t.ndim < 2 or tuple(t.shape[-2:]) != (4, 4):
        raise ValueError(f"`T` must be a 4x4 matrix, got shape {tuple(t.shape)}")
    Rt = t[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(t)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    if isinstance(T, torch.Tensor):
        return out.to(T.dtype) if T.is_floating_point() else out
    return out.numpy()


def transform_points(T, xyz):
    """Apply the 4x4 transform ``T`` to points ``xyz`` (...,3); result has the type of ``xyz``."""
    p = _to_torch(xyz, name="xyz")
    _check_last_dim(p, 3, "xyz")
    t = _to_torch(T, name="T", device=p.device, dtype=torch.float64)
    if tuple(t.shape) != (4, 4):
        raise ValueError(f"`T` must be a 4x4 matrix, got shape {tuple(t.shape)}")
    out = p.to(torch.float64) @ t[:3, :3].T + t[:3, 3]
    return _out_like(out, xyz)


def relative_pose(lidar_to_world_t, lidar_to_world_src):
    """``T_{t<-src} = inv(L_t) @ L_src``: maps points of LiDAR frame ``src`` into frame ``t``.

    This is the ego-motion of Eq. 8 (Sec. 4.4): a memory position x' recorded at frame t'
    is at ``transform_points(relative_pose(L_t, L_t'), x')`` in the current frame.
    Returns float64, as a tensor if ``lidar_to_world_t`` is one, else numpy.
    """
    Lt = _to_torch(lidar_to_world_t, name="lidar_to_world_t", dtype=torch.float64)
    Ls = _to_torch(lidar_to_world_src, name="lidar_to_world_src", device=Lt.device, dtype=torch.float64)
    for t, n in ((Lt, "lidar_to_world_t"), (Ls, "lidar_to_world_src")):
        if tuple(t.shape) != (4, 4):
            raise ValueError(f"`{n}` must be a 4x4 matrix, got shape {tuple(t.shape)}")
    out = se3_inverse(Lt) @ Ls
    return out if isinstance(lidar_to_world_t, torch.Tensor) else out.numpy()


# ---------------------------------------------------------------------------- cameras


def project(xyz_lidar, K, camera_to_lidar):
    """Project LiDAR-frame points into a camera: returns ``(uv (...,2) pixels, z (...,) depth)``.

    ``z`` is the camera z-depth (the quantity a depth image stores). Points with ``z <= 0``
    are behind the camera: their ``uv`` is finite but meaningless, so mask with ``z > 0``
    (and the image bounds) before use.
    """
    p = _to_torch(xyz_lidar, name="xyz_lidar")
    _check_last_dim(p, 3, "xyz_lidar")
    Kt = _to_torch(K, name="K", device=p.device, dtype=torch.float64)
    if tuple(Kt.shape) != (3, 3):
        raise ValueError(f"`K` must be a 3x3 matrix, got shape {tuple(Kt.shape)}")
    lidar_to_camera = se3_inverse(
        _to_torch(camera_to_lidar, name="camera_to_lidar", device=p.device, dtype=torch.float64)
    )
    cam = p.to(torch.float64) @ lidar_to_camera[:3, :3].T + lidar_to_camera[:3, 3]
    z = cam[..., 2]
    # Keep the division finite for points on the camera plane; callers mask them by z anyway.
    eps = 1e-9
    z_safe = torch.where(z.abs() < eps, torch.full_like(z, eps), z)
    pix = cam @ Kt.T
    uv = pix[..., :2] / z_safe[..., None]
    return _out_like(uv, xyz_lidar), _out_like(z, xyz_lidar)


def lift(uv, depth, K, camera_to_lidar):
    """Lift pixels with z-depths into the LiDAR frame, paper Eq. 2 (Sec. 4.3).

    ``x = T_c^l K^-1 [u d, v d, d, 1]^T`` for ``uv`` (...,2) pixels and ``depth`` (...,)
    camera z-depth in metres (broadcast against ``uv[..., 0]``). ``lift(*project(x)) == x``.
    The result has the type and floating dtype of ``uv``.
    """
    q = _to_torch(uv, name="uv")
    _check_last_dim(q, 2, "uv")
    d = _to_torch(depth, name="depth", device=q.device, dtype=torch.float64)
    Kt = _to_torch(K, name="K", device=q.device, dtype=torch.float64)
    if tuple(Kt.shape) != (3, 3):
        raise ValueError(f"`K` must be a 3x3 matrix, got shape {tuple(Kt.shape)}")
    c2l = _to_torch(camera_to_lidar, name="camera_to_lidar", device=q.device, dtype=torch.float64)
    if tuple(c2l.shape) != (4, 4):
        raise ValueError(f"`camera_to_lidar` must be a 4x4 matrix, got shape {tuple(c2l.shape)}")
    q64 = q.to(torch.float64)
    u, v = q64[..., 0], q64[..., 1]
    u, v, d = torch.broadcast_tensors(u, v, d)
    hom = torch.stack([u * d, v * d, d], dim=-1)
    cam = hom @ torch.linalg.inv(Kt).T
    out = cam @ c2l[:3, :3].T + c2l[:3, 3]
    return _out_like(out, uv)


# ---------------------------------------------------------------------------- voxels


@dataclass
class Voxels:
    """Occupied voxels of a point cloud.

    Attributes:
      coords: LongTensor (V,3), integer grid indices (ix, iy, iz) of occupied voxels, unique and
        sorted lexicographically so that the same points always give the same order.
      point_to_voxel: LongTensor (N,), row of ``coords`` holding each point, -1 if out of range.
      voxel_size: edge length in metres.
      origin: float Tensor (3,), the metric position of the corner of voxel (0,0,0), i.e. the
        lower bounds of ``point_range``. Voxel centres are ``origin + (coords + 0.5) * voxel_size``.
      grid_size: LongTensor (3,), number of voxels per axis over ``point_range``.
    """

    coords: torch.Tensor
    point_to_voxel: torch.Tensor
    voxel_size: float
    origin: torch.Tensor
    grid_size: torch.Tensor

    @property
    def num_voxels(self) -> int:
        return int(self.coords.shape[0])

    def centres(self) -> torch.Tensor:
        return self.origin + (self.coords.to(self.origin.dtype) + 0.5) * self.voxel_size


def _parse_range(point_range, device) -> tuple[torch.Tensor, torch.Tensor]:
    try:
        r = torch.as_tensor(np.asarray(point_range, dtype=np.float64), device=device)
    except (TypeError, ValueError) as exc:
        raise ValueError("`point_range` must be ((x0,x1),(y0,y1),(z0,z1))") from exc
    if tuple(r.shape) != (3, 2) or not (r[:, 1] > r[:, 0]).all():
        raise ValueError(
            f"`point_range` must be ((x0,x1),(y0,y1),(z0,z1)) with x0 < x1 etc., got {point_range}"
        )
    return r[:, 0], r[:, 1]


def voxelize(xyz, voxel_size: float, point_range) -> Voxels:
    """Assign points to a regular grid over ``point_range`` (half-open ``[lo, hi)`` per axis).

    Voxel index ``floor((x - lo) / voxel_size)``, computed in float64 so that the assignment
    does not depend on the input dtype. Points outside the range get ``point_to_voxel = -1``.
    An empty cloud gives zero voxels (the encoder, not this function, refuses it).
    """
    p = _to_torch(xyz, name="xyz")
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"`xyz` must be an (N,3) array, got shape {tuple(p.shape)}")
    if not (float(voxel_size) > 0):
        raise ValueError(f"`voxel_size` must be positive, got {voxel_size}")
    vs = float(voxel_size)
    lo, hi = _parse_range(point_range, p.device)
    span = (hi - lo) / vs
    grid = torch.ceil(span - 1e-9).long()
    f = (p.to(torch.float64) - lo) / vs
    # NaN compares False, so non-finite points fall out here too.
    inside = ((f >= 0) & (f < span)).all(dim=1)
    idx = torch.floor(f).long()
    ii = idx[inside]
    # One int64 key per voxel; sorted unique keys are lexicographic (x, y, z) order.
    key = (ii[:, 0] * grid[1] + ii[:, 1]) * grid[2] + ii[:, 2]
    ukey, inverse = torch.unique(key, sorted=True, return_inverse=True)
    coords = torch.stack([ukey // (grid[1] * grid[2]), (ukey // grid[2]) % grid[1], ukey % grid[2]], dim=1)
    p2v = torch.full((p.shape[0],), -1, dtype=torch.long, device=p.device)
    p2v[inside] = inverse
    return Voxels(
        coords=coords, point_to_voxel=p2v, voxel_size=vs, origin=lo.to(torch.float32), grid_size=grid
    )


# ---------------------------------------------------------------------------- clusters
