"""Step 2 of the data engine: 4D reconstruction and ray casting (paper Sec. 5.1; supp. B.1, "Step 2").

**4D reconstruction.** One background component, the static scene as a voxel map in the world
frame built from every LiDAR scan and its ego pose, and one foreground component per movable
object (boxes' track ids), voxelized in the object's own body frame through its 3D box of each
frame, so that a moving car keeps its voxels and only its pose changes. A point belongs to the
first box that holds it (the box grown by ``box_margin``, its bottom raised by
``ground_clearance`` so the road under a car stays background). The paper uses VDBFusion; a plain
occupancy grid of the points (voxel 0.1 m, as the paper's statistics) is enough here. A
component's voxels in frame t are its body-frame voxels moved by its box pose of frame t.

**Camera poses by PnP.** The paper solves PnP from one frame's LiDAR point <-> pixel
correspondences. Such correspondences come with the data (Waymo ships each point's projection
into the cameras); ``lidar_pixel_correspondences`` makes them the same way, from the rig's
calibration, keeping points that the camera sees (depth agrees with the depth image) and rounding
to whole pixels as a dataset stores them. ``solve_pnp`` (OpenCV, RANSAC then Levenberg-Marquardt)
recovers ``camera_to_lidar``; ``pose_error`` compares it with the true extrinsic.

**Pixel <-> voxel mapping table.** A ray is cast from the camera to the centre of every voxel in
its frustum; the pixel it falls in is matched with the voxel if that voxel is the first one the
ray meets. "First" is decided with a z-buffer of voxel footprints: a voxel at depth z covers
about ``f * voxel_size / z`` pixels, so each voxel is splatted into the level of an image pyramid
where it covers one to two cells, the levels are combined by a minimum, and a voxel is visible
when its depth is within ``tolerance`` voxels of the buffer at its pixel. Several far voxels may
share a pixel; each visible voxel has exactly one pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..modeling.geometry import project, se3_inverse

__all__ = ["MappingTable", "Reconstruction4D", "box_to_lidar", "cast_rays", "lidar_pixel_correspondences",
           "pose_error", "reconstruct_4d", "solve_pnp"]

_BITS = 17  # bits per axis of a packed voxel key: +-65536 voxels (6.5 km at 0.1 m)
_OFF = 1 << (_BITS - 1)  # indices are stored offset so that the packed key is non-negative
_MAX_COMPONENTS = 1 << (63 - 3 * _BITS)


def box_to_lidar(box: np.ndarray) -> np.ndarray:
    """4x4 body-to-LiDAR pose of a box row (track, class, cx, cy, cz, l, w, h, yaw)."""
    c, s = np.cos(box[8]), np.sin(box[8])
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = box[2:5]
    return T


def _pack(comp: np.ndarray, ijk: np.ndarray) -> np.ndarray:
    """One int64 key per (component, voxel index); sorting keys sorts by component, then x, y, z."""
    if len(ijk) and (np.abs(ijk) >= _OFF).any():
        raise ValueError("voxel_size: the scene spans more than 2^16 voxels from the origin; use a larger voxel")
    i = ijk.astype(np.int64) + _OFF
    return (((comp.astype(np.int64) << _BITS | i[:, 0]) << _BITS | i[:, 1]) << _BITS) | i[:, 2]


def _unpack(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = (1 << _BITS) - 1
    ijk = np.stack([(keys >> 2 * _BITS) & m, (keys >> _BITS) & m, keys & m], 1) - _OFF
    return keys >> 3 * _BITS, ijk


# ------------------------------------------------------------------------------ 4D reconstruction


def _assign_points(points: np.ndarray, boxes: np.ndarray, comp_of_track: dict[int, int], *, margin: float,
                   clearance: float) -> tuple[np.ndarray, np.ndarray]:
    """Component of each LiDAR-frame point (0 = background) and its coordinates in the box's body
    frame (background points keep their LiDAR coordinates). The first box that holds a point wins."""
    comp = np.zeros(len(points), np.int64)
    local = np.array(points, np.float64, copy=True)
    if len(boxes) == 0 or len(points) == 0:
        return comp, local
    order = np.argsort(points[:, 0], kind="stable")
    xs = points[order, 0]
    for b in boxes:
        r = 0.5 * float(np.hypot(b[5], b[6])) + margin
        lo, hi = np.searchsorted(xs, [b[2] - r, b[2] + r])
        cand = order[lo:hi]
        cand = cand[comp[cand] == 0]
        if len(cand) == 0:
            continue
        c, s = np.cos(b[8]), np.sin(b[8])
        d = points[cand].astype(np.float64) - b[2:5]
        x, y = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        inside = ((np.abs(x) <= b[5] / 2 + margin) & (np.abs(y) <= b[6] / 2 + margin)
                  & (d[:, 2] >= -b[7] / 2 + clearance) & (d[:, 2] <= b[7] / 2 + margin))
        sel = cand[inside]
        comp[sel] = comp_of_track[int(b[0])]
        local[sel] = np.stack([x[inside], y[inside], d[inside, 2]], 1)
    return comp, local


@dataclass
class Reconstruction4D:
    """The 4D voxel reconstruction of a sequence (see the module docstring).

    Voxels are rows, sorted by (component, x, y, z) so that each component is one contiguous slice.

    Attributes:
      voxel_size: edge length in metres.
      keys: (V,) int64 packed (component, voxel index), sorted.
      component: (V,) int64, 0 for the background, c > 0 for the object ``track_ids[c - 1]``.
      centres: (V, 3) float64 voxel centres, in the world frame (background) or the body frame.
      hits: (V,) int32 LiDAR points that fell in each voxel over the whole sequence.
      track_ids: (C,) int64 track id of each foreground component.
      class_ids: (C,) int64 class of each component, from its boxes.
      dynamic: (C,) bool, True when the object moves more than 0.5 m in the world.
      poses: (T, C, 4, 4) body-to-LiDAR pose of each component per frame, NaN where it has no box.
      lidar_to_world: (T, 4, 4) ego poses.
      box_margin, ground_clearance: the point-in-box rule used to build it.
      point_voxels: per frame, (N_t,) the voxel of each LiDAR point of the scans that built it.
    """

    voxel_size: float
    keys: np.ndarray
    component: np.ndarray
    centres: np.ndarray
    hits: np.ndarray
    track_ids: np.ndarray
    class_ids: np.ndarray
    dynamic: np.ndarray
    poses: np.ndarray
    lidar_to_world: np.ndarray
    box_margin: float
    ground_clearance: float
    point_voxels: list[np.ndarray]

    @property
    def num_voxels(self) -> int:
        return len(self.keys)

    @property
    def num_frames(self) -> int:
        return len(self.lidar_to_world)

    def _slices(self) -> np.ndarray:
        return np.searchsorted(self.component, np.arange(len(self.track_ids) + 2))

    def _transforms(self, frame: int, to_world: bool) -> list[tuple[int, int, np.ndarray]]:
        """(start, stop, 4x4) per component present on ``frame``: its voxels' frame -> LiDAR (or world)."""
        L = self.lidar_to_world[frame]
        sl = self._slices()
        out = [(int(sl[0]), int(sl[1]), np.eye(4) if to_world else se3_inverse(L))]
        for c in range(1, len(self.track_ids) + 1):
            P = self.poses[frame, c - 1]
            if sl[c + 1] > sl[c] and np.isfinite(P).all():
                out.append((int(sl[c]), int(sl[c + 1]), L @ P if to_world else P))
        return out

    def positions(self, frame: int, *, world: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``(voxel_ids (n,), xyz (n, 3))`` of every voxel present on ``frame``, in its LiDAR frame
        (or the world frame): background voxels by the ego pose, an object's by its box pose."""
        self._check_frame(frame)
        ids, xyz = [], []
        for a, b, T in self._transforms(frame, world):
            ids.append(np.arange(a, b))
            xyz.append(self.centres[a:b] @ T[:3, :3].T + T[:3, 3])
        return np.concatenate(ids), np.concatenate(xyz)

    def world_positions(self, voxel_ids: np.ndarray, frame: int) -> np.ndarray:
        """(n, 3) world positions of ``voxel_ids`` on ``frame``; an object's voxels without a box on
        that frame are placed by the nearest frame where it has one."""
        self._check_frame(frame)
        voxel_ids = np.asarray(voxel_ids, np.int64)
        out = np.empty((len(voxel_ids), 3))
        comp = self.component[voxel_ids]
        for c in np.unique(comp):
            sel = comp == c
            if c == 0:
                T = np.eye(4)
            else:
                ok = np.flatnonzero(np.isfinite(self.poses[:, c - 1]).all(axis=(1, 2)))
                t = int(ok[np.argmin(np.abs(ok - frame))])
                T = self.lidar_to_world[t] @ self.poses[t, c - 1]
            out[sel] = self.centres[voxel_ids[sel]] @ T[:3, :3].T + T[:3, 3]
        return out

    def voxel_of_points(self, frame: int, points: np.ndarray, boxes: np.ndarray, *,
                        max_distance: float | None = None) -> np.ndarray:
        """(N,) the voxel of each LiDAR point of ``frame`` (-1 if none): the voxel holding it, that
        is the nearest voxel centre of its component; a point in no voxel of the map (a scan that
        did not build it) takes the nearest present voxel within ``max_distance`` (default: one voxel)."""
        self._check_frame(frame)
        comp_of_track = {int(t): i + 1 for i, t in enumerate(self.track_ids)}
        known = np.array([int(b[0]) in comp_of_track for b in boxes], bool) if len(boxes) else np.zeros(0, bool)
        comp, local = _assign_points(np.asarray(points), np.asarray(boxes)[known], comp_of_track,
                                     margin=self.box_margin, clearance=self.ground_clearance)
        bg = comp == 0
        L = self.lidar_to_world[frame]
        local[bg] = local[bg] @ L[:3, :3].T + L[:3, 3]
        keys = _pack(comp, np.floor(local / self.voxel_size).astype(np.int64))
        idx = np.minimum(np.searchsorted(self.keys, keys), max(self.num_voxels - 1, 0))
        out = np.where(self.keys[idx] == keys, idx, -1) if self.num_voxels else np.full(len(keys), -1)
        miss = np.flatnonzero(out < 0)
        if len(miss):
            from scipy.spatial import cKDTree

            ids, xyz = self.positions(frame)
            d, j = cKDTree(xyz).query(np.asarray(points, np.float64)[miss], k=1)
            r = self.voxel_size if max_distance is None else max_distance
            out[miss] = np.where(d <= r, ids[np.minimum(j, len(ids) - 1)], -1)
        return out.astype(np.int64)

    def _check_frame(self, frame: int) -> None:
        if not 0 <= int(frame) < self.num_frames:
            raise ValueError(f"frame must be in [0, {self.num_frames - 1}], got {frame!r}")


def reconstruct_4d(sequence, *, voxel_size: float = 0.1, box_margin: float = 0.1, ground_clearance: float = 0.1,
                   progress: bool = False) -> Reconstruction4D:
    """Build the 4D reconstruction of ``sequence`` from its LiDAR scans, ego poses and 3D boxes.

    Arguments:
      sequence: a ``data_synth.Sequence`` (only points, ego poses and boxes are read, no labels).
      voxel_size: voxel edge in metres (0.1 m in the paper's statistics).
      box_margin: a box is grown by this much (sides and top) when collecting its points.
      ground_clearance: points lower than this above a box's bottom stay background (the road).
      progress: show a progress bar.
    """
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size!r}")
    if box_margin < 0 or ground_clearance < 0:
        raise ValueError("box_margin and ground_clearance must be >= 0")
    T = sequence.num_frames
    tracks: dict[int, int] = {}
    for f in sequence.frames:
        for b in np.asarray(f.boxes).reshape(-1, 9):
            tracks.setdefault(int(b[0]), int(b[1]))
    track_ids = np.array(sorted(tracks), np.int64)
    if len(track_ids) + 1 > _MAX_COMPONENTS:
        raise ValueError(f"sequence: {len(track_ids)} tracked objects, at most {_MAX_COMPONENTS - 1} are supported")
    comp_of_track = {int(t): i + 1 for i, t in enumerate(track_ids)}
    poses = np.full((T, len(track_ids), 4, 4), np.nan)
    lidar_to_world = np.stack([np.asarray(f.lidar_to_world, np.float64) for f in sequence.frames])
    all_keys = []
    frames = sequence.frames
    if progress:
        from tqdm import tqdm

        frames = tqdm(frames, desc="step 2 reconstruction", unit="frame")
    for t, f in enumerate(frames):
        boxes = np.asarray(f.boxes, np.float64).reshape(-1, 9)
        for b in boxes:
            poses[t, comp_of_track[int(b[0])] - 1] = box_to_lidar(b)
        pts = np.asarray(f.points, np.float64)
        comp, local = _assign_points(pts, boxes, comp_of_track, margin=box_margin, clearance=ground_clearance)
        bg = comp == 0
        L = lidar_to_world[t]
        local[bg] = local[bg] @ L[:3, :3].T + L[:3, 3]
        all_keys.append(_pack(comp, np.floor(local / voxel_size).astype(np.int64)))
    keys, inverse, hits = np.unique(np.concatenate(all_keys) if all_keys else np.zeros(0, np.int64),
                                    return_inverse=True, return_counts=True)
    point_voxels = np.split(inverse.ravel().astype(np.int64), np.cumsum([len(k) for k in all_keys])[:-1])
    comp, ijk = _unpack(keys)
    centres = (ijk + 0.5) * voxel_size
    dynamic = np.zeros(len(track_ids), bool)
    for c in range(len(track_ids)):
        ok = np.isfinite(poses[:, c]).all(axis=(1, 2))
        w = np.einsum("tij,tj->ti", lidar_to_world[ok], poses[ok, c, :, 3])[:, :3]
        dynamic[c] = len(w) > 1 and float(np.linalg.norm(w - w[0], axis=1).max()) > 0.5
    return Reconstruction4D(voxel_size=float(voxel_size), keys=keys, component=comp, centres=centres,
                            hits=hits.astype(np.int32), track_ids=track_ids,
                            class_ids=np.array([tracks[int(t)] for t in track_ids], np.int64), dynamic=dynamic,
                            poses=poses, lidar_to_world=lidar_to_world, box_margin=float(box_margin),
                            ground_clearance=float(ground_clearance), point_voxels=point_voxels)


# ------------------------------------------------------------------------------ camera poses by PnP


def lidar_pixel_correspondences(frame, camera, *, depth_tolerance: float = 0.05,
                                max_points: int | None = 4000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """One frame's LiDAR point <-> pixel correspondences, as a dataset ships them.

    Points are projected with the rig's calibration (``camera.camera_to_lidar``), kept where the
    camera sees them (the depth image agrees within ``depth_tolerance``, relative) and rounded to
    whole pixels. Returns ``(xyz (n,3) LiDAR frame, uv (n,2) pixels)``.

    Arguments:
      frame: a ``data_synth.Frame``.
      camera: its ``CameraInfo``.
      depth_tolerance: relative depth agreement for a point to count as seen.
      max_points: keep at most this many (a deterministic random subset).
      seed: seed of that subset.
    """
    pts = np.asarray(frame.points, np.float64)
    uv, z = project(pts, camera.K, camera.camera_to_lidar)
    pix = np.rint(uv).astype(np.int64)
    ok = (z > 0.1) & (pix[:, 0] >= 0) & (pix[:, 0] < camera.width) & (pix[:, 1] >= 0) & (pix[:, 1] < camera.height)
    depth = np.asarray(frame.depths[camera.name])
    d = np.zeros(len(pts))
    d[ok] = depth[pix[ok, 1], pix[ok, 0]]
    ok &= (d > 0) & (np.abs(d - z) <= depth_tolerance * np.maximum(z, 1e-6))
    idx = np.flatnonzero(ok)
    if max_points is not None and len(idx) > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_points, replace=False))
    return pts[idx], pix[idx].astype(np.float64)


def solve_pnp(xyz_lidar: np.ndarray, uv: np.ndarray, K: np.ndarray, *, ransac_px: float = 2.0,
              seed: int = 0) -> np.ndarray:
    """``camera_to_lidar`` (4,4) from 3D LiDAR points and their pixels: OpenCV's RANSAC PnP
    (EPnP hypotheses) refined by Levenberg-Marquardt on the inliers.

    Arguments:
      xyz_lidar: (n, 3) points in the LiDAR frame, n >= 6.
      uv: (n, 2) their pixels.
      K: (3, 3) intrinsics.
      ransac_px: inlier threshold in pixels.
      seed: OpenCV's RNG seed, for a deterministic RANSAC.
    """
    X = np.ascontiguousarray(np.asarray(xyz_lidar, np.float64).reshape(-1, 3))
    x = np.ascontiguousarray(np.asarray(uv, np.float64).reshape(-1, 2))
    if len(X) != len(x):
        raise ValueError(f"xyz_lidar and uv must have the same length, got {len(X)} and {len(x)}")
    if len(X) < 6:
        raise ValueError(f"xyz_lidar: PnP needs at least 6 correspondences, got {len(X)}")
    Km = np.asarray(K, np.float64)
    cv2.setRNGSeed(int(seed))
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(X, x, Km, None, iterationsCount=200, reprojectionError=ransac_px,
                                                 confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inliers is None or len(inliers) < 6:
        raise ValueError("xyz_lidar/uv: PnP found no consistent pose (too few inliers)")
    inl = inliers.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X[inl], x[inl], Km, None, rvec, tvec)
    lidar_to_camera = np.eye(4)
    lidar_to_camera[:3, :3] = cv2.Rodrigues(rvec)[0]
    lidar_to_camera[:3, 3] = tvec.ravel()
    return se3_inverse(lidar_to_camera)


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> dict[str, float]:
    """Rotation error (degrees, geodesic) and translation error (metres) between two poses."""
    dR = np.asarray(T_est)[:3, :3].T @ np.asarray(T_true)[:3, :3]
    ang = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0))))
    return {"rotation_deg": ang, "translation_m": float(np.linalg.norm(np.asarray(T_est)[:3, 3] - np.asarray(T_true)[:3, 3]))}


# ------------------------------------------------------------------------------ ray casting


@dataclass
class MappingTable:
    """The pixel <-> voxel table of one camera on one frame: each visible voxel and the pixel its
    ray falls in (flat index ``v * width + u``), with its camera depth."""

    camera: str
    frame: int
    voxel_ids: np.ndarray
    pixels: np.ndarray
    depth: np.ndarray
    width: int
    height: int


def cast_rays(recon: Reconstruction4D, *, frame: int, K: np.ndarray, camera_to_lidar: np.ndarray, width: int,
              height: int, camera: str = "", tolerance: float = 2.0, near: float = 0.3,
              max_level: int = 6) -> MappingTable:
    """Cast a ray from the camera to every voxel centre in its frustum; keep the first voxel each
    ray meets (the footprint z-buffer of the module docstring).

    Arguments:
      recon: the 4D reconstruction.
      frame: the frame whose voxel positions (ego pose, box poses) are used.
      K: (3, 3) intrinsics.
      camera_to_lidar: (4, 4) camera pose in the LiDAR frame (from ``solve_pnp``).
      width, height: image size in pixels.
      camera: the camera's name, kept in the table.
      tolerance: a voxel deeper than the z-buffer by more than this many voxel sizes is hidden.
      near: voxels closer than this (metres, camera z) are ignored.
      max_level: coarsest pyramid level (cells of 2^max_level pixels) for the nearest voxels.
    """
    recon._check_frame(frame)
    l2c = se3_inverse(np.asarray(camera_to_lidar, np.float64))
    Km = np.asarray(K, np.float64)
    parts = []
    for a, b, T in recon._transforms(frame, False):
        M = l2c @ T  # component frame -> camera
        C = recon.centres[a:b]
        z = C @ M[2, :3] + M[2, 3]
        front = np.flatnonzero(z > near)  # depth first: half the voxels are behind the camera
        cam = C[front] @ M[:3, :3].T + M[:3, 3]
        pix = cam @ Km.T  # the same as geometry.project, kept in numpy for speed
        u, v = pix[:, 0] / cam[:, 2], pix[:, 1] / cam[:, 2]
        inside = (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
        parts.append((front[inside] + a, u[inside], v[inside], cam[inside, 2]))
    ids, u, v, z = (np.concatenate(x) for x in zip(*parts))
    f = float(np.sqrt(K[0][0] * K[1][1]))
    s = f * recon.voxel_size / z  # footprint in pixels
    level = np.clip(np.floor(np.log2(np.maximum(s, 1.0))), 0, max_level).astype(np.int64)
    zfull = np.full((height, width), np.inf, np.float32)
    for L in np.unique(level):
        sel = level == L
        scale = float(1 << int(L))
        Hc, Wc = int(np.ceil(height / scale)), int(np.ceil(width / scale))
        half = np.minimum(s[sel] / (2 * scale), 1.0)
        x, y = (u[sel] + 0.5) / scale, (v[sel] + 0.5) / scale
        x0, x1 = np.floor(x - half).astype(np.int64), np.floor(x + half).astype(np.int64)
        y0, y1 = np.floor(y - half).astype(np.int64), np.floor(y + half).astype(np.int64)
        flat, zz = [], []
        for dy in range(3):
            for dx in range(3):
                cx, cy = x0 + dx, y0 + dy
                ok = (cx <= x1) & (cy <= y1) & (cx >= 0) & (cx < Wc) & (cy >= 0) & (cy < Hc)
                flat.append(cy[ok] * Wc + cx[ok])
                zz.append(z[sel][ok])
        buf = torch.full((Hc * Wc,), float("inf"), dtype=torch.float32)
        buf.scatter_reduce_(0, torch.from_numpy(np.concatenate(flat)),
                            torch.from_numpy(np.concatenate(zz).astype(np.float32)), reduce="amin")
        up = np.repeat(np.repeat(buf.numpy().reshape(Hc, Wc), int(scale), 0), int(scale), 1)[:height, :width]
        np.minimum(zfull, up, out=zfull)
    pu = np.clip(np.rint(u).astype(np.int64), 0, width - 1)
    pv = np.clip(np.rint(v).astype(np.int64), 0, height - 1)
    vis = z <= zfull[pv, pu] + tolerance * recon.voxel_size
    return MappingTable(camera=camera, frame=int(frame), voxel_ids=ids[vis], pixels=(pv * width + pu)[vis],
                        depth=z[vis].astype(np.float32), width=int(width), height=int(height))
