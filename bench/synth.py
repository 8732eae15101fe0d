"""Benchmark of the generator: frames/s for FRONT + LiDAR and five cameras + LiDAR, against the
bare ray-casting time of the same rays (one prebuilt scene holding everything, one cast).

Prints JSON. Targets (DESIGN.md, 2 cores): >= 20 frames/s for FRONT 256x256 + 64-beam LiDAR and
within 2x of the bare cast; >= 8 frames/s for five cameras + LiDAR. Numbers on a shared machine
are inflated by the other processes; ``load_average`` is recorded next to them.

    python bench/synth.py [--frames 20] [--seed 3000]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import open3d as o3d

from data_synth import CAMERA_NAMES, SceneConfig
from data_synth.generate import SceneBuilder
from data_synth.meshes import Mesh, concat
from sam4d_lite.utils import machine_info


def bare_cast_seconds(builder: SceneBuilder, frame_indices) -> float:
    """Median time of one cast of a frame's rays into one prebuilt scene with all its geometry."""
    r = builder.renderer
    times = []
    for i in frame_indices:
        t = i / builder.config.frame_rate_hz
        L = builder.ego.pose(t)
        poses = builder.actor_poses(t)[builder.dynamic_idx]
        world = concat([Mesh(np.asarray(r.static_scene_vertices), r.static_scene_triangles, np.zeros((0, 3))),
                        Mesh(r.dynamic_mesh(poses), r.dyn_triangles.astype(np.int64), np.zeros((0, 3)))])
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(world.vertices.astype(np.float32)),
                            o3d.core.Tensor(world.triangles.astype(np.uint32)))
        rays = o3d.core.Tensor.from_numpy(r.world_rays(L))
        scene.cast_rays(rays)  # builds the BVH (not timed: a bare cast has a ready scene)
        t0 = time.perf_counter()
        scene.cast_rays(rays)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def bench(cameras, frames: int, seed: int) -> dict:
    builder = SceneBuilder(SceneConfig(seed=seed, num_frames=frames + 2, cameras=cameras))
    builder.frame(0)  # warm-up: first-touch allocations, the static BVH build
    per_frame = []
    for i in range(1, frames + 1):
        t0 = time.perf_counter()
        builder.frame(i)
        per_frame.append(time.perf_counter() - t0)
    ms = 1e3 * float(np.median(per_frame))
    bare = 1e3 * bare_cast_seconds(builder, range(1, frames + 1, max(1, frames // 5)))
    return {"cameras": list(cameras), "image": [builder.config.image_width, builder.config.image_height],
            "lidar": builder.config.lidar, "rays_per_frame": builder.renderer.num_rays,
            "points_per_frame": len(builder.frame(1).points),
            "frames_per_s": round(1e3 / ms, 2), "ms_per_frame": round(ms, 2),
            "bare_cast_ms": round(bare, 2), "ratio_to_bare": round(ms / bare, 2)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--seed", type=int, default=3000)
    args = p.parse_args()
    load0 = os.getloadavg()[0]
    out = {
        "front_lidar": bench(("FRONT",), args.frames, args.seed),
        "five_cameras_lidar": bench(CAMERA_NAMES, args.frames, args.seed),
        "load_average_1min": [round(load0, 2), round(os.getloadavg()[0], 2)],
        "machine": machine_info(),
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
