"""Ray-cast rendering of cameras and LiDAR with open3d's ``RaycastingScene``.

Speed comes from never rebuilding the big static BVH: the static world (street, buildings,
parked cars, cones) is one ``RaycastingScene`` built once; the moving objects and the ego's
body (a few thousand triangles) go into a small scene rebuilt each frame. Every ray of a
frame (all cameras and the LiDAR together) is cast into both in one call each, and the nearer
hit wins. Each hit's triangle indexes flat per-triangle tables (instance, class, albedo), so
labels and colours are one gather, and shading is a few vectorised numpy lines:
Lambert sun + sky ambient, procedural windows and surface grain, distance haze, a sky gradient.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from . import classes as C
from .meshes import Mesh, concat
from .sensors import BeamModel, camera_rays, lidar_rays
from .sequence import CameraInfo


@dataclass
class FrameRender:
    """Raw outputs for one frame, per camera name, and the LiDAR scan in the LiDAR frame."""

    images: dict[str, np.ndarray] = field(default_factory=dict)
    depths: dict[str, np.ndarray] = field(default_factory=dict)
    instance_maps: dict[str, np.ndarray] = field(default_factory=dict)
    semantic_maps: dict[str, np.ndarray] = field(default_factory=dict)
    points: np.ndarray | None = None
    point_instance: np.ndarray | None = None
    point_semantic: np.ndarray | None = None


# Box corners by bits (x, y, z) and the 12 edges joining corners that differ in one bit.
_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
_EDGES = np.array([(i, i | (1 << b)) for i in range(8) for b in range(3) if not i & (1 << b)])


def _scene(mesh: Mesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    if mesh.num_triangles:
        scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, np.float32)),
                            o3d.core.Tensor(np.ascontiguousarray(mesh.triangles, np.uint32)))
    return scene


def _cast(scene, rays: np.ndarray):
    r = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    return r["t_hit"].numpy(), r["primitive_ids"].numpy()


def _rotate(X: np.ndarray, R: np.ndarray, t=None) -> np.ndarray:
    """``X @ R.T + t`` in float32, column by column: no BLAS call, whose worker threads would
    fight the ray caster's just-finished thread pool for the two cores (10-50x slower)."""
    X = X.astype(np.float32, copy=False)
    R = np.asarray(R, np.float32)
    out = np.empty((len(X), 3), np.float32)
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    for i in range(3):
        out[:, i] = x * R[i, 0] + y * R[i, 1] + z * R[i, 2]
        if t is not None:
            out[:, i] += np.float32(t[i])
    return out


def _dot3(X: np.ndarray, v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, np.float32)
    return X[:, 0] * v[0] + X[:, 1] * v[1] + X[:, 2] * v[2]


def _tri_frame(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First vertex and unit normal of each triangle, float32."""
    v0, v1, v2 = (vertices[triangles[:, k]] for k in range(3))
    n = np.cross(v1 - v0, v2 - v0)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return v0.astype(np.float32), n.astype(np.float32)


def _grain(x: np.ndarray, y: np.ndarray, z: np.ndarray, cell: float = 0.25) -> np.ndarray:
    """Deterministic value noise in [-1, 1] per ``cell``-sized voxel of a world position
    (int32 hashing: wrap-around is intended)."""
    s = np.float32(1 / cell)
    h = (x * s).astype(np.int32) * np.int32(73856093)
    h ^= (y * s).astype(np.int32) * np.int32(19349663)
    h ^= (z * s).astype(np.int32) * np.int32(83492791)
    return (h & 1023).astype(np.float32) * np.float32(1 / 511.5) - 1


class Renderer:
    """Renders frames of one scene for a fixed set of cameras and a LiDAR.

    Arguments:
      static_mesh: world-frame mesh of everything that never moves.
      static_instance, static_semantic: (T,) per-triangle labels of ``static_mesh``.
      dynamic_meshes: local meshes of the moving objects (centred on their box), posed each frame.
      dynamic_instance, dynamic_semantic: one label per dynamic mesh.
      ego_mesh: the ego's body in the LiDAR frame. It moves with the sensors, so its hits are
        cast once here; it is labelled 0, and LiDAR returns from it are removed.
      cameras: camera descriptions, in output order.
      beam_model, lidar_columns: the LiDAR pattern.
      range_noise_m, drop_prob: LiDAR noise model.
      palette: sky colours; sun_dir: unit vector towards the sun, world frame.
    """

    def __init__(self, *, static_mesh: Mesh, static_instance: np.ndarray, static_semantic: np.ndarray,
                 dynamic_meshes: list[Mesh], dynamic_instance: list[int], dynamic_semantic: list[int],
                 ego_mesh: Mesh, cameras: list[CameraInfo], beam_model: BeamModel, lidar_columns: int,
                 range_noise_m: float, drop_prob: float, palette: dict, sun_dir: np.ndarray):
        self.static_scene = _scene(static_mesh)
        self.n_static = static_mesh.num_triangles
        self.static_scene_vertices, self.static_scene_triangles = static_mesh.vertices, static_mesh.triangles
        dyn = concat(dynamic_meshes)
        self.dyn_vertices = dyn.vertices
        self.dyn_triangles = np.ascontiguousarray(dyn.triangles, np.uint32)
        self.dyn_owner = np.repeat(np.arange(len(dynamic_meshes)), [len(m.vertices) for m in dynamic_meshes])
        self.dyn_half = np.array([np.abs(m.vertices).max(0) for m in dynamic_meshes]).reshape(-1, 3)
        tri_counts = [m.num_triangles for m in dynamic_meshes]
        self.n_dyn = n_dyn = sum(tri_counts)
        # Flat per-triangle tables over [static | dynamic | ego | miss sentinel].
        n_ego = ego_mesh.num_triangles
        zeros = np.zeros(n_ego + 1, np.int64)
        self.tab_instance = np.concatenate([static_instance, np.repeat(np.asarray(dynamic_instance, np.int64), tri_counts), zeros]).astype(np.int32)
        self.tab_semantic = np.concatenate([static_semantic, np.repeat(np.asarray(dynamic_semantic, np.int64), tri_counts), zeros]).astype(np.int32)
        self.tab_color = np.concatenate([static_mesh.colors, dyn.colors, ego_mesh.colors, np.zeros((1, 3), np.float32)]).astype(np.float32)
        self.tab_is_ego = np.zeros(len(self.tab_color), bool)
        self.tab_is_ego[self.n_static + n_dyn:-1] = True
        self.tab_is_building = self.tab_semantic == C.BUILDING
        self.miss = len(self.tab_color) - 1
        # Flat shading needs one normal and one vertex per triangle: the lighting of a triangle
        # is computed once per camera and frame (for the side the camera sees), not per pixel.
        n_tab = len(self.tab_color)
        self.tri_v0 = np.zeros((n_tab, 3), np.float32)
        self.tri_n = np.zeros((n_tab, 3), np.float32)
        self.tri_v0[:self.n_static], self.tri_n[:self.n_static] = _tri_frame(static_mesh.vertices, static_mesh.triangles)
        self.ego_v0_local, self.ego_n_local = _tri_frame(ego_mesh.vertices, ego_mesh.triangles)

        self.cameras = list(cameras)
        self.beam = beam_model
        self.columns = lidar_columns
        self.lidar_dirs = lidar_rays(beam_model, lidar_columns)
        self.beam_elev = np.linspace(*np.radians(beam_model.elevation_deg)[::-1], beam_model.channels)
        o, d = [], []
        for cam in self.cameras:
            co, cd = camera_rays(cam)
            o.append(np.broadcast_to(co, cd.shape))
            d.append(cd)
        o.append(np.zeros_like(self.lidar_dirs))
        d.append(self.lidar_dirs)
        self.local_origins = np.concatenate(o)
        self.local_dirs = np.concatenate(d)
        self.cam_slices = []
        start = 0
        for cam in self.cameras:
            self.cam_slices.append(slice(start, start + cam.width * cam.height))
            start += cam.width * cam.height
        self.lidar_slice = slice(start, start + len(self.lidar_dirs))
        self.segment_origins = [(sl, camera_rays(cam)[0]) for cam, sl in zip(self.cameras, self.cam_slices)]
        self.segment_origins.append((self.lidar_slice, np.zeros(3)))
        self.local_dir_columns = [np.ascontiguousarray(self.local_dirs[:, i], np.float32) for i in range(3)]
        self.dir_length = np.sqrt((self.local_dirs ** 2).sum(1)).astype(np.float32)  # rotation keeps it
        # The ego body is rigid with every sensor: its hits are the same in every frame.
        ego_rays = np.concatenate([self.local_origins, self.local_dirs], 1).astype(np.float32)
        te, pe = _cast(_scene(ego_mesh), ego_rays)
        self.ego_t = te.copy()
        self.ego_g = np.where(np.isfinite(te), pe.astype(np.int64) + self.n_static + n_dyn, self.miss)
        self.noise, self.drop = range_noise_m, drop_prob
        self.palette = palette
        self.sun = np.asarray(sun_dir, np.float32)
        self.cast_seconds = 0.0  # accumulated time inside cast_rays, for the benchmark
        self.dynamic_rays = 0  # rays cast into the dynamic scene in the last frame

    @property
    def num_rays(self) -> int:
        return len(self.local_dirs)

    def world_rays(self, lidar_to_world: np.ndarray) -> np.ndarray:
        """(R, 6) float32 world-frame rays of every camera pixel and LiDAR beam for an ego pose."""
        R, t = lidar_to_world[:3, :3], lidar_to_world[:3, 3]
        rays = np.empty((self.num_rays, 6), np.float32)
        for sl, o in self.segment_origins:  # one origin per sensor
            rays[sl, :3] = (R @ o + t).astype(np.float32)
        x, y, z = self.local_dir_columns
        Rf = R.astype(np.float32)
        if abs(R[2, 2] - 1.0) < 1e-12:  # a pure yaw (the ego drives on flat ground): 4 products
            c, s = Rf[0, 0], Rf[1, 0]
            rays[:, 3] = x * c - y * s
            rays[:, 4] = x * s + y * c
            rays[:, 5] = z
            return rays
        for i in range(3):  # column by column, no BLAS (see _rotate)
            col = x * Rf[i, 0]
            col += y * Rf[i, 1]
            col += z * Rf[i, 2]
            rays[:, 3 + i] = col
        return rays

    def dynamic_mesh(self, object_to_world: np.ndarray) -> np.ndarray:
        """World vertices of the moving objects, posed by ``object_to_world`` (A, 4, 4)."""
        Rs, ts = object_to_world[self.dyn_owner, :3, :3], object_to_world[self.dyn_owner, :3, 3]
        return np.einsum("nij,nj->ni", Rs, self.dyn_vertices) + ts

    def dynamic_ray_mask(self, object_to_lidar: np.ndarray) -> np.ndarray:
        """Conservative mask of the rays that may hit a moving object.

        Each object's box is projected into every camera (the image of a convex box in front of
        the camera lies inside the hull of its projected corners, after clipping at the near
        plane) and into the LiDAR's range image (azimuth span of the corners; elevation span
        from the nearest and farthest footprint distances). Only these rays are cast into the
        dynamic scene; the rest cannot hit a moving object.
        """
        mask = np.zeros(self.num_rays, bool)
        A = len(object_to_lidar)
        if A == 0:
            return mask
        half = self.dyn_half + 0.05
        corners = np.einsum("kd,aid->aki", _SIGNS, object_to_lidar[:, :3, :3] * half[:, None, :])
        corners += object_to_lidar[:, None, :3, 3]  # (A, 8, 3) in the LiDAR frame
        near = 0.05
        for cam, sl in zip(self.cameras, self.cam_slices):
            l2c = np.linalg.inv(cam.camera_to_lidar)
            pc = np.einsum("ij,akj->aki", l2c[:3, :3], corners) + l2c[:3, 3]
            z = pc[..., 2]
            front = z > near
            vis = front.any(1)
            if not vis.any():
                continue
            m = mask[sl].reshape(cam.height, cam.width)
            K = cam.K
            zs = np.where(front, z, 1.0)
            u = np.where(front, K[0, 0] * pc[..., 0] / zs + K[0, 2], np.nan)
            v = np.where(front, K[1, 1] * pc[..., 1] / zs + K[1, 2], np.nan)
            umin, umax = np.nanmin(np.where(vis[:, None], u, 0), 1), np.nanmax(np.where(vis[:, None], u, 0), 1)
            vmin, vmax = np.nanmin(np.where(vis[:, None], v, 0), 1), np.nanmax(np.where(vis[:, None], v, 0), 1)
            for k in np.nonzero(vis & ~front.all(1))[0]:  # straddles the near plane: clip its edges
                a, b = pc[k][_EDGES[:, 0]], pc[k][_EDGES[:, 1]]
                cross = (a[:, 2] - near) * (b[:, 2] - near) < 0
                a, b = a[cross], b[cross]
                q = a + (b - a) * ((near - a[:, 2]) / (b[:, 2] - a[:, 2]))[:, None]
                uq, vq = K[0, 0] * q[:, 0] / q[:, 2] + K[0, 2], K[1, 1] * q[:, 1] / q[:, 2] + K[1, 2]
                umin[k], umax[k] = min(umin[k], uq.min()), max(umax[k], uq.max())
                vmin[k], vmax[k] = min(vmin[k], vq.min()), max(vmax[k], vq.max())
            u0 = np.clip(np.floor(umin) - 1, 0, cam.width).astype(int)
            u1 = np.clip(np.ceil(umax) + 2, 0, cam.width).astype(int)
            v0 = np.clip(np.floor(vmin) - 1, 0, cam.height).astype(int)
            v1 = np.clip(np.ceil(vmax) + 2, 0, cam.height).astype(int)
            for k in np.nonzero(vis & (u0 < u1) & (v0 < v1))[0]:
                m[v0[k]:v1[k], u0[k]:u1[k]] = True

        m = mask[self.lidar_slice].reshape(self.beam.channels, self.columns)
        C_ = self.columns
        step = abs(self.beam_elev[0] - self.beam_elev[-1]) / max(self.beam.channels - 1, 1)
        # Nearest footprint point to the sensor: the sensor in the box frame, clamped to the box.
        R = object_to_lidar[:, :3, :3]
        o_box = -np.einsum("aji,aj->ai", R, object_to_lidar[:, :3, 3])
        nearest = np.clip(o_box[:, :2], -half[:, :2], half[:, :2]) - o_box[:, :2]
        rho_min = np.hypot(nearest[:, 0], nearest[:, 1])
        rho_max = np.hypot(corners[..., 0], corners[..., 1]).max(1)
        z_lo, z_hi = corners[..., 2].min(1), corners[..., 2].max(1)
        el_hi = np.arctan2(z_hi, np.where(z_hi > 0, rho_min, rho_max))
        el_lo = np.arctan2(z_lo, np.where(z_lo < 0, rho_min, rho_max))
        az = np.arctan2(corners[..., 1], corners[..., 0])
        a0 = np.arctan2(object_to_lidar[:, 1, 3], object_to_lidar[:, 0, 3])
        da = (az - a0[:, None] + np.pi) % (2 * np.pi) - np.pi
        c_lo = np.floor((np.pi - (a0 + da.max(1))) * C_ / (2 * np.pi) - 0.5).astype(int) - 1
        c_hi = np.ceil((np.pi - (a0 + da.min(1))) * C_ / (2 * np.pi) - 0.5).astype(int) + 2
        in_range = rho_min < self.beam.max_range_m + 1.0
        for k in np.nonzero(in_range)[0]:
            rows = np.nonzero((self.beam_elev >= el_lo[k] - step) & (self.beam_elev <= el_hi[k] + step))[0]
            if len(rows) == 0:
                continue
            r0, r1 = rows[0], rows[-1] + 1
            if rho_min[k] < 0.3 or c_hi[k] - c_lo[k] >= C_:  # the sensor is above or inside the footprint: every azimuth
                m[r0:r1] = True
            elif c_lo[k] < 0 or c_hi[k] > C_:  # wraps around the seam at azimuth +-pi
                lo, hi = c_lo[k] % C_, c_hi[k] % C_
                m[r0:r1, lo:] = True
                m[r0:r1, :hi] = True
            else:
                m[r0:r1, c_lo[k]:c_hi[k]] = True
        return mask

    def render(self, lidar_to_world: np.ndarray, object_to_world: np.ndarray, rng: np.random.Generator) -> FrameRender:
        """Cast, label and shade one frame. ``object_to_world``: (A, 4, 4) poses of the moving objects."""
        rays = self.world_rays(lidar_to_world)
        world_to_lidar = np.linalg.inv(lidar_to_world)
        sel = np.nonzero(self.dynamic_ray_mask(world_to_lidar @ object_to_world))[0]
        self.dynamic_rays = len(sel)
        t0 = time.perf_counter()
        t, ps = _cast(self.static_scene, rays)
        g = ps.astype(np.int64)
        self.cast_seconds += time.perf_counter() - t0
        dyn_world = self.dynamic_mesh(object_to_world) if self.n_dyn else None
        if self.n_dyn:
            sd = slice(self.n_static, self.n_static + self.n_dyn)
            self.tri_v0[sd], self.tri_n[sd] = _tri_frame(dyn_world, self.dyn_triangles)
        se = slice(self.n_static + self.n_dyn, self.miss)
        self.tri_v0[se] = _rotate(self.ego_v0_local, lidar_to_world[:3, :3], lidar_to_world[:3, 3])
        self.tri_n[se] = _rotate(self.ego_n_local, lidar_to_world[:3, :3])
        if len(sel) and self.n_dyn:
            dyn_scene = o3d.t.geometry.RaycastingScene()
            dyn_scene.add_triangles(o3d.core.Tensor(dyn_world.astype(np.float32)),
                                    o3d.core.Tensor(self.dyn_triangles))
            t0 = time.perf_counter()
            td, pd = _cast(dyn_scene, np.ascontiguousarray(rays[sel]))
            self.cast_seconds += time.perf_counter() - t0
            closer = td < t[sel]
            idx = sel[closer]
            t[idx], g[idx] = td[closer], pd[closer].astype(np.int64) + self.n_static
        ego = self.ego_t < t
        if ego.any():
            t[ego], g[ego] = self.ego_t[ego], self.ego_g[ego]
        hit = np.isfinite(t)
        g[~hit] = self.miss

        out = FrameRender()
        for cam, sl in zip(self.cameras, self.cam_slices):
            shape = (cam.height, cam.width)
            gi, ti, hi = g[sl], t[sl], hit[sl]
            out.depths[cam.name] = np.where(hi, ti, 0).astype(np.float32).reshape(shape)
            out.instance_maps[cam.name] = self.tab_instance[gi].reshape(shape)
            out.semantic_maps[cam.name] = self.tab_semantic[gi].reshape(shape)
            origin = rays[sl.start, :3]
            out.images[cam.name] = self.shade(rays[sl], ti, gi, hi, origin, self.dir_length[sl]).reshape(*shape, 3)

        sl = self.lidar_slice
        gl, tl = g[sl], t[sl]
        keep = hit[sl] & (tl >= self.beam.min_range_m) & (tl <= self.beam.max_range_m) & ~self.tab_is_ego[gl]
        if self.drop > 0:
            keep &= rng.random(len(tl), dtype=np.float32) >= self.drop
        r = tl[keep]
        if self.noise > 0:
            r = r + rng.standard_normal(len(r), dtype=np.float32) * np.float32(self.noise)
        out.points = (self.lidar_dirs[keep].astype(np.float32) * r[:, None]).astype(np.float32)
        out.point_instance = self.tab_instance[gl[keep]]
        out.point_semantic = self.tab_semantic[gl[keep]]
        return out

    def triangle_light(self, origin: np.ndarray) -> np.ndarray:
        """(T,) light on each triangle's side that faces ``origin``: sky ambient (more for
        up-facing sides) plus Lambert sun. Flat shading: per triangle, not per pixel."""
        n = self.tri_n
        d = origin[None, :] - self.tri_v0
        side = np.where(_dot3(d * n, np.ones(3)) >= 0, np.float32(1), np.float32(-1))
        return 0.38 + side * (0.12 * n[:, 2]) + 0.72 * np.clip(side * _dot3(n, self.sun), 0, 1)

    def shade(self, rays: np.ndarray, t: np.ndarray, g: np.ndarray, hit: np.ndarray, origin: np.ndarray,
              dir_length: np.ndarray) -> np.ndarray:
        """(R, 3) uint8 colours of one camera: lit albedo with grain, windows and haze where a ray
        hit, the sky where it did not."""
        pal = self.palette
        f32 = np.float32
        horizon, zenith = np.asarray(pal["sky_horizon"], f32), np.asarray(pal["sky_zenith"], f32)
        light = self.triangle_light(origin)
        tri_rgb = self.tab_color * light[:, None]
        th = np.where(hit, t, f32(0))
        dx, dy, dz = (np.ascontiguousarray(rays[:, 3 + i]) for i in range(3))
        px, py, pz = dx * th, dy * th, dz * th  # hit points relative to the camera, then world
        px += origin[0]
        py += origin[1]
        pz += origin[2]
        fog = 1 - np.exp(th * dir_length * f32(-1 / 450.0))
        k = (1 - fog) * (1 + f32(0.06) * _grain(px, py, pz))  # haze and surface grain
        col = tri_rgb[g]
        # Facade windows on buildings: a grid of dark panes on vertical faces above the ground floor.
        b = np.nonzero(self.tab_is_building[g] & (pz > 2.8))[0]
        if len(b):
            gb = g[b]
            vertical = np.abs(self.tri_n[gb, 2]) < 0.5
            b, gb = b[vertical], gb[vertical]
            along = np.where(np.abs(self.tri_n[gb, 1]) > np.abs(self.tri_n[gb, 0]), px[b], py[b])
            fz = np.mod(pz[b] - 0.4, 3.2) / 3.2
            fa = np.mod(along, 2.8) / 2.8
            w = (fz > 0.3) & (fz < 0.8) & (fa > 0.2) & (fa < 0.75)
            win, gw = b[w], gb[w]
            pane = 1 + 0.25 * _grain(np.floor(px[win] / 2.8), np.floor(py[win] / 2.8), np.floor(pz[win] / 3.2), cell=1.0)
            col[win] = np.asarray(pal["window"], f32) * (light[gw] * pane)[:, None]
        col *= k[:, None]
        col += fog[:, None] * horizon
        miss = np.nonzero(~hit)[0]
        if len(miss):
            inv = 1 / dir_length[miss]
            ux, uy, uz = dx[miss] * inv, dy[miss] * inv, dz[miss] * inv
            elev = np.sqrt(np.clip(uz * 2.5, 0, 1))
            sun = self.sun
            glare = np.clip(ux * sun[0] + uy * sun[1] + uz * sun[2] - 0.985, 0, None) * 40.0  # sun disc, halo
            col[miss] = horizon + (zenith - horizon) * elev[:, None] + glare[:, None]
        col *= 255
        col += 0.5
        return np.clip(col, 0, 255).astype(np.uint8)
