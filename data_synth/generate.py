"""``generate_sequence``: a config and its seed in, a fully labelled ``Sequence`` out.

Instance ids are assigned in a fixed order: static stuff and furniture first (road, markings,
curbs, sidewalks, terrain, buildings, trees, poles), then parked cars and cones, then the
moving agents. Random streams are separate per component (layout, agents, ego, per-frame
sensor noise), so changing, say, the camera set does not reshuffle the street.
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from . import classes as C
from .agents import EgoMotion, build_actors, ego_body_mesh
from .config import SceneConfig
from .layout import build_street
from .meshes import concat
from .palette import PALETTES
from .render import Renderer
from .sensors import BEAM_MODELS, CAMERA_RIGS, camera_info, lidar_info
from .sequence import CAMERA_NAMES, ClassInfo, Frame, InstanceInfo, Sequence

GENERATOR_NAME = "data_synth"
GENERATOR_VERSION = 1

# Component ids of the per-seed random streams.
_RNG_LAYOUT, _RNG_AGENTS, _RNG_EGO, _RNG_SENSOR = 1, 2, 3, 4


def _rng(seed: int, component: int, *more: int) -> np.random.Generator:
    return np.random.default_rng([seed, component, *more])


def sun_direction(cfg: SceneConfig) -> np.ndarray:
    az, el = np.radians(cfg.sun_azimuth_deg), np.radians(cfg.sun_elevation_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def yaw_of(T: np.ndarray) -> float:
    return float(np.arctan2(T[1, 0], T[0, 0]))


def wrap_angle(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class SceneBuilder:
    """The street, its actors, the ego and a renderer for one config; frames on demand.

    ``generate_sequence`` uses it frame by frame; the benchmark uses it to time rendering.
    """

    def __init__(self, config: SceneConfig):
        self.config = cfg = config.validate()
        self.street, parts = build_street(cfg, _rng(cfg.seed, _RNG_LAYOUT))
        self.actors = build_actors(cfg, self.street, _rng(cfg.seed, _RNG_AGENTS))
        self.ego = EgoMotion.create(cfg, self.street, _rng(cfg.seed, _RNG_EGO))
        # Instances: parts, then actors; ids from 1.
        self.instances: list[InstanceInfo] = []
        for p in parts:
            self.instances.append(InstanceInfo(len(self.instances) + 1, p.class_id, False))
        self.actor_ids = []
        for a in self.actors:
            self.actor_ids.append(len(self.instances) + 1)
            self.instances.append(InstanceInfo(self.actor_ids[-1], a.class_id, a.dynamic))
        self.actor_ids = np.array(self.actor_ids, np.int64)
        self.actor_class = np.array([a.class_id for a in self.actors], np.int64)
        self.actor_size = np.array([a.size for a in self.actors], np.float64).reshape(-1, 3)
        self.dynamic_idx = [k for k, a in enumerate(self.actors) if a.dynamic]
        trajs = [a.trajectory for a in self.actors]
        self._traj = {
            "xy0": np.array([tr.xy0 for tr in trajs], np.float64).reshape(-1, 2),
            "vel": np.array([tr.velocity for tr in trajs], np.float64).reshape(-1, 2),
            "t0": np.array([tr.t_start for tr in trajs], np.float64),
            "t1": np.array([tr.t_end for tr in trajs], np.float64),
            "yaw": np.array([tr.yaw for tr in trajs], np.float64),
        }
        self._traj["t_ref"] = np.where(np.isfinite(self._traj["t0"]), self._traj["t0"], 0.0)

        static_meshes = [p.mesh for p in parts]
        static_inst = [np.full(p.mesh.num_triangles, i + 1) for i, p in enumerate(parts)]
        static_sem = [np.full(p.mesh.num_triangles, p.class_id) for p in parts]
        for k, a in enumerate(self.actors):
            if not a.dynamic:
                static_meshes.append(a.mesh.transformed(a.pose(0.0, self.street)))
                static_inst.append(np.full(a.mesh.num_triangles, self.actor_ids[k]))
                static_sem.append(np.full(a.mesh.num_triangles, a.class_id))

        beam = BEAM_MODELS[cfg.lidar]
        rig = CAMERA_RIGS[cfg.camera_rig]
        names = [n for n in CAMERA_NAMES if n in cfg.cameras]  # canonical order
        self.cameras = {n: camera_info(n, rig[n], cfg.image_width, cfg.image_height, cfg.lidar_height_m)
                        for n in names}
        self.lidar = lidar_info(beam)
        self.renderer = Renderer(
            static_mesh=concat(static_meshes), static_instance=np.concatenate(static_inst),
            static_semantic=np.concatenate(static_sem),
            dynamic_meshes=[self.actors[k].mesh for k in self.dynamic_idx],
            dynamic_instance=[int(self.actor_ids[k]) for k in self.dynamic_idx],
            dynamic_semantic=[self.actors[k].class_id for k in self.dynamic_idx],
            ego_mesh=ego_body_mesh(cfg.lidar_height_m), cameras=list(self.cameras.values()),
            beam_model=beam, lidar_columns=cfg.lidar_columns, range_noise_m=cfg.lidar_range_noise_m,
            drop_prob=cfg.lidar_drop_prob, palette=PALETTES[cfg.style], sun_dir=sun_direction(cfg))

    def actor_poses(self, t: float) -> np.ndarray:
        """(A, 4, 4) object-to-world poses of all movable objects at time ``t`` (vectorised
        ``Actor.pose``)."""
        tr = self._traj
        xy = tr["xy0"] + tr["vel"] * (np.clip(t, tr["t0"], tr["t1"]) - tr["t_ref"])[:, None]
        z = self.street.ground_z(xy[:, 1]) + self.actor_size[:, 2] / 2
        c, s = np.cos(tr["yaw"]), np.sin(tr["yaw"])
        T = np.zeros((len(xy), 4, 4))
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
        T[:, 2, 2] = T[:, 3, 3] = 1.0
        T[:, :2, 3], T[:, 2, 3] = xy, z
        return T

    def boxes(self, poses: np.ndarray, lidar_to_world: np.ndarray) -> np.ndarray:
        """(M, 9) float32 boxes of every movable object in the LiDAR frame."""
        world_to_lidar = np.linalg.inv(lidar_to_world)
        centres = poses[:, :3, 3] @ world_to_lidar[:3, :3].T + world_to_lidar[:3, 3]
        yaws = wrap_angle(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]) - yaw_of(lidar_to_world))
        out = np.concatenate([self.actor_ids[:, None], self.actor_class[:, None], centres, self.actor_size,
                              yaws[:, None]], axis=1)
        return out.astype(np.float32).reshape(-1, 9)

    def frame(self, index: int) -> Frame:
        cfg = self.config
        t = index / cfg.frame_rate_hz
        lidar_to_world = self.ego.pose(t)
        poses = self.actor_poses(t)
        r = self.renderer.render(lidar_to_world, poses[self.dynamic_idx].reshape(-1, 4, 4),
                                 _rng(cfg.seed, _RNG_SENSOR, index))
        return Frame(index=index, lidar_to_world=lidar_to_world, points=r.points, point_instance=r.point_instance,
                     point_semantic=r.point_semantic, images=r.images, depths=r.depths,
                     instance_maps=r.instance_maps, semantic_maps=r.semantic_maps,
                     boxes=self.boxes(poses, lidar_to_world))

    def extra(self) -> dict:
        return {"generator": GENERATOR_NAME, "generator_version": GENERATOR_VERSION,
                "config": self.config.to_dict(), "street": self.street.summary(),
                "lidar_columns": int(self.config.lidar_columns)}

    def empty_sequence(self) -> Sequence:
        return Sequence(frame_rate_hz=float(self.config.frame_rate_hz), lidar=self.lidar, cameras=self.cameras,
                        classes=[ClassInfo(c.id, c.name) for c in C.CLASSES], instances=self.instances,
                        frames=[], extra=self.extra())


def generate_sequence(config: SceneConfig, progress: bool = False) -> Sequence:
    """Generate every frame of ``config``'s sequence (``progress`` shows a tqdm bar)."""
    builder = SceneBuilder(config)
    seq = builder.empty_sequence()
    for i in tqdm(range(config.num_frames), desc=f"seed {config.seed}", unit="frame", disable=not progress):
        seq.frames.append(builder.frame(i))
    return seq
