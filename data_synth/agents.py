"""Movable objects and their trajectories, and the ego's own motion.

Movable objects (cars, pedestrians, cyclists, traffic cones) are rigid meshes in their own
frame, centred on their box centre (x forward, z up), moved by a ``Trajectory``. Rigid bodies
keep the labels exact: a moving object's points coincide across frames in its box frame.

Traffic rules that keep the scene plausible without a planner: all cars of one lane share the
lane's speed (no rear-ending), the ego's lane runs at the ego's speed, cyclists ride the bike
lanes, pedestrians walk the sidewalks or cross on a crosswalk (waiting at the curb before and
standing on the far side after). Crossing pedestrians do not stop traffic: a car may drive
through one; the labels stay true, the scene is a little less polite than a real street.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import classes as C
from .config import SceneConfig
from .layout import Street
from .meshes import Mesh, box, concat, prism, sphere
from .palette import PALETTES, jitter, pick

EGO_LENGTH, EGO_WIDTH, EGO_BOTTOM, EGO_TOP = 4.8, 2.0, 0.25, 1.5  # metres, heights above ground


@dataclass
class Trajectory:
    """Constant-velocity motion in the ground plane, held still outside ``[t_start, t_end]``.

    Position at time t: ``xy0 + velocity * (clip(t, t_start, t_end) - t_start)``; heading ``yaw``
    is fixed; height is the ground under the object plus half its height.
    """

    xy0: tuple[float, float]
    velocity: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0
    t_start: float = -np.inf
    t_end: float = np.inf

    def xy(self, t: float) -> np.ndarray:
        t_ref = self.t_start if np.isfinite(self.t_start) else 0.0
        return np.asarray(self.xy0) + np.asarray(self.velocity) * (np.clip(t, self.t_start, self.t_end) - t_ref)


@dataclass
class Actor:
    """A movable instance: class, whether it moves, local mesh (centred), box size (l, w, h), trajectory."""

    class_id: int
    dynamic: bool
    mesh: Mesh
    size: np.ndarray
    trajectory: Trajectory
    name: str

    def pose(self, t: float, street: Street) -> np.ndarray:
        """4x4 object-to-world pose at time ``t`` (box centre, yaw about z)."""
        x, y = self.trajectory.xy(t)
        z = float(street.ground_z(np.asarray(y))) + self.size[2] / 2
        return pose_matrix(x, y, z, self.trajectory.yaw)


def pose_matrix(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, z]
    return T


def _centred(mesh: Mesh) -> tuple[Mesh, np.ndarray]:
    """Shift a mesh so its bounding box is centred at the origin; the box size is exact."""
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    return Mesh(mesh.vertices - (lo + hi) / 2, mesh.triangles, mesh.colors), hi - lo


# ---------------------------------------------------------------- meshes of movable objects
def car_mesh(rng: np.random.Generator, pal: dict) -> tuple[Mesh, np.ndarray]:
    tall = rng.random() < 0.2  # vans and SUVs
    length = rng.uniform(4.6, 5.3) if tall else rng.uniform(3.9, 4.9)
    width = rng.uniform(1.75, 1.95)
    height = rng.uniform(1.8, 2.1) if tall else rng.uniform(1.4, 1.65)
    body = pick(rng, pal["cars"], 0.05)
    glass = (0.12, 0.15, 0.2)
    r_wheel, clearance = 0.33, 0.2
    body_h = 0.5 * height if not tall else 0.45 * height
    cabin_len = length * (0.75 if tall else 0.55)
    parts = [
        box((length, width, body_h), (0, 0, clearance + body_h / 2), body),
        box((cabin_len, width * 0.9, height - clearance - body_h),
            (-0.05 * length if not tall else -0.1 * length, 0, (clearance + body_h + height) / 2), glass),
        box((0.1, width * 0.7, 0.12), (length / 2 - 0.04, 0, clearance + body_h * 0.55), (0.85, 0.85, 0.8)),
    ]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(prism(r_wheel, 0.22, (sx * (length / 2 - 0.85), sy * (width / 2 - 0.11), r_wheel),
                               (0.05, 0.05, 0.05), sides=7, axis="y"))
    return _centred(concat(parts))


def pedestrian_mesh(rng: np.random.Generator) -> tuple[Mesh, np.ndarray]:
    h = rng.uniform(1.55, 1.9)
    shirt = tuple(rng.uniform(0.1, 0.9, 3))
    trousers = tuple(rng.uniform(0.05, 0.5, 3))
    skin = jitter(rng, (0.75, 0.58, 0.45), 0.25)
    leg_h, torso_h = 0.47 * h, 0.33 * h
    parts = [
        box((0.22, 0.14, leg_h), (0.04, -0.1, leg_h / 2), trousers),
        box((0.22, 0.14, leg_h), (-0.04, 0.1, leg_h / 2), trousers),
        box((0.26, 0.42, torso_h), (0, 0, leg_h + torso_h / 2), shirt),
        box((0.1, 0.09, torso_h * 0.9), (0.0, -0.26, leg_h + torso_h * 0.52), shirt),
        box((0.1, 0.09, torso_h * 0.9), (0.0, 0.26, leg_h + torso_h * 0.52), shirt),
    ]
    head_r = (h - leg_h - torso_h) / 2
    parts.append(sphere((head_r * 0.85, head_r * 0.8, head_r), (0, 0, h - head_r), skin, subdivisions=0))
    return _centred(concat(parts))


def cyclist_mesh(rng: np.random.Generator) -> tuple[Mesh, np.ndarray]:
    frame = tuple(rng.uniform(0.1, 0.9, 3))
    shirt = tuple(rng.uniform(0.1, 0.9, 3))
    r = 0.34
    parts = [
        prism(r, 0.05, (0.52, 0, r), (0.05, 0.05, 0.05), sides=8, axis="y"),
        prism(r, 0.05, (-0.52, 0, r), (0.05, 0.05, 0.05), sides=8, axis="y"),
        box((1.0, 0.06, 0.06), (0, 0, 0.62), frame),
        box((0.06, 0.06, 0.5), (-0.2, 0, 0.62), frame),
        box((0.06, 0.5, 0.05), (0.45, 0, 1.0), (0.2, 0.2, 0.2)),  # handlebar
        box((0.18, 0.3, 0.45), (-0.15, 0, 0.95), (0.1, 0.1, 0.2)),  # legs/hips
        box((0.5, 0.38, 0.28), (0.05, 0, 1.3), shirt),  # leaning torso
        sphere(0.12, (0.35, 0, 1.55), jitter(rng, (0.75, 0.58, 0.45), 0.25), subdivisions=0),
    ]
    return _centred(concat(parts))


def cone_mesh(rng: np.random.Generator) -> tuple[Mesh, np.ndarray]:
    h = rng.uniform(0.5, 0.75)
    return _centred(concat([
        box((0.38, 0.38, 0.04), (0, 0, 0.02), (0.1, 0.1, 0.1)),
        prism(0.15, h, (0, 0, 0.04), (0.98, 0.4, 0.05), sides=8, top_radius=0.025),
    ]))


def ego_body_mesh(lidar_height_m: float) -> Mesh:
    """The ego's body in the LiDAR frame: LiDAR rays that hit it are removed from the scan."""
    zc = (EGO_BOTTOM + EGO_TOP) / 2 - lidar_height_m
    return box((EGO_LENGTH, EGO_WIDTH, EGO_TOP - EGO_BOTTOM), (0.0, 0.0, zc), (0.3, 0.3, 0.32))


# ---------------------------------------------------------------- placement
def _slots(rng, lo: float, hi: float, min_gap: float, mean_extra: float) -> list[float]:
    """Increasing positions in [lo, hi] at least ``min_gap`` apart (a Poisson-like stream)."""
    out, x = [], lo + rng.uniform(0, min_gap + mean_extra)
    while x < hi:
        out.append(float(x))
        x += min_gap + rng.exponential(mean_extra)
    return out


def build_actors(cfg: SceneConfig, street: Street, rng: np.random.Generator) -> list[Actor]:
    """All movable objects of the street: parked cars and cones (static), then moving cars,
    cyclists and pedestrians (dynamic)."""
    pal = PALETTES[cfg.style]
    x0, x1 = street.x_min, street.x_max
    span = x1 - x0
    actors: list[Actor] = []
    near_crossing = lambda x, r: any(abs(x - xc) < r for xc in street.crosswalk_x)

    # Parked cars in slots along both parking lanes; free slots may hold a few cones.
    p_park = min(1.0, cfg.parked_cars_per_100m * 6.5 / 100 / 2)
    free: list[tuple[float, int]] = []
    for side in (-1, 1):
        for xs in np.arange(x0 + 4, x1 - 4, 6.5):
            if near_crossing(xs, 6):
                continue
            if rng.random() < p_park:
                mesh, size = car_mesh(rng, pal)
                yaw = (0.0 if side < 0 else np.pi) + rng.normal(0, 0.03)
                xy = (xs + rng.uniform(-0.5, 0.5), street.parking_y(side) + rng.uniform(-0.2, 0.15) * side)
                actors.append(Actor(C.CAR, False, mesh, size, Trajectory(xy, yaw=yaw), "parked car"))
            else:
                free.append((float(xs), side))
    n_groups = int(round(cfg.cones_per_100m * span / 100 / 2))
    for k in rng.permutation(len(free))[:n_groups]:
        xs, side = free[k]
        for j in range(int(rng.integers(1, 4))):
            mesh, size = cone_mesh(rng)
            xy = (xs - 1.5 + 1.5 * j, street.parking_y(side) + side * 0.4 + rng.normal(0, 0.1))
            actors.append(Actor(C.TRAFFIC_CONE, False, mesh, size, Trajectory(xy, yaw=rng.uniform(0, np.pi)), "cone"))

    # Moving cars: one speed per lane; the ego's lane moves at the ego's speed, so gaps hold.
    per_lane = cfg.moving_cars_per_100m * (span + 80) / 100 / street.num_lanes
    for k in range(street.num_lanes):
        d = int(street.lane_dir[k])
        v = cfg.ego_speed_mps if k == street.ego_lane else rng.uniform(5.0, 13.0)
        mean_gap = max(0.0, (span + 80) / max(per_lane, 1e-3) - 12.0)
        for xs in _slots(rng, x0 - 40, x1 + 40, 12.0, mean_gap):
            if k == street.ego_lane and -16.0 < xs < 14.0:
                continue  # the ego is there (it starts at x = 0)
            mesh, size = car_mesh(rng, pal)
            y = street.lane_y[k] + rng.uniform(-0.25, 0.25)
            actors.append(Actor(C.CAR, True, mesh, size,
                                Trajectory((xs, y), (d * v, 0.0), 0.0 if d > 0 else np.pi), "car"))

    # Cyclists in the bike lanes; per side one speed, so they do not ride through each other.
    per_side = cfg.cyclists_per_100m * span / 100 / 2
    for side in (-1, 1):
        d = -side  # keep right
        v = rng.uniform(3.5, 6.5)
        mean_gap = max(0.0, span / max(per_side, 1e-3) - 8.0)
        if per_side <= 0:
            continue
        for xs in _slots(rng, x0, x1, 8.0, mean_gap):
            mesh, size = cyclist_mesh(rng)
            y = street.bike_lane_y(side) + rng.uniform(-0.2, 0.2)
            actors.append(Actor(C.CYCLIST, True, mesh, size,
                                Trajectory((xs, y), (d * v, 0.0), 0.0 if d > 0 else np.pi), "cyclist"))

    # Pedestrians: most walk along a sidewalk; some cross the road on a crosswalk.
    n_ped = int(round(cfg.pedestrians_per_100m * span / 100))
    sw0, sw1 = street.sidewalk
    for _ in range(n_ped):
        mesh, size = pedestrian_mesh(rng)
        speed = rng.uniform(0.9, 1.7)
        if street.crosswalk_x and rng.random() < cfg.crossing_fraction:
            xc = street.crosswalk_x[int(rng.integers(len(street.crosswalk_x)))] + rng.uniform(-1.2, 1.2)
            d = 1 if rng.random() < 0.5 else -1
            y_from, y_to = -d * (sw0 + 0.8), d * (sw0 + 0.8)
            t_cross = abs(y_to - y_from) / speed
            t_a = rng.uniform(-0.8 * t_cross, max(cfg.duration_s - 1.0, 0.0))
            traj = Trajectory((xc, y_from), (0.0, d * speed), d * np.pi / 2, t_a, t_a + t_cross)
            actors.append(Actor(C.PEDESTRIAN, True, mesh, size, traj, "crossing pedestrian"))
        else:
            side = 1 if rng.random() < 0.5 else -1
            d = 1 if rng.random() < 0.5 else -1
            y = side * rng.uniform(sw0 + 1.5, sw1 - 0.4)
            traj = Trajectory((rng.uniform(x0, x1), y), (d * speed, 0.0), 0.0 if d > 0 else np.pi)
            actors.append(Actor(C.PEDESTRIAN, True, mesh, size, traj, "pedestrian"))
    return actors


@dataclass
class EgoMotion:
    """The ego drives its lane at constant speed, weaving gently (so poses carry rotation).

    The ego (= LiDAR) frame's origin is the LiDAR sensor, ``lidar_height_m`` above the road.
    """

    lane_y: float
    speed: float
    lidar_height_m: float
    weave_m: float
    weave_period_s: float
    phase: float

    @classmethod
    def create(cls, cfg: SceneConfig, street: Street, rng: np.random.Generator) -> EgoMotion:
        return cls(float(street.lane_y[street.ego_lane]), cfg.ego_speed_mps, cfg.lidar_height_m,
                   float(rng.uniform(0.1, 0.3)), float(rng.uniform(5, 10)), float(rng.uniform(0, 2 * np.pi)))

    def pose(self, t: float) -> np.ndarray:
        """``lidar_to_world`` at time ``t``: heading follows the path's tangent."""
        w = 2 * np.pi / self.weave_period_s
        y = self.lane_y + self.weave_m * np.sin(w * t + self.phase)
        dy_dt = self.weave_m * w * np.cos(w * t + self.phase)
        yaw = np.arctan2(dy_dt, self.speed) if self.speed > 0 else 0.0
        return pose_matrix(self.speed * t, y, self.lidar_height_m, yaw)
