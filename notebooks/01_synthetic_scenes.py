"""01 · Synthetic scenes: layout, agents, sensors, ray casting, and why the labels are true.

SAM4D trains on Waymo-4DSeg, whose masks are pseudo-labels made by a data engine (paper Sec. 5).
This kit makes its own data instead: `data_synth` builds a street procedurally and ray-casts a
camera rig and a spinning LiDAR through it. Because the generator knows which triangle every ray
hit, each pixel and each LiDAR point carries its true instance and class: every number the kit
reports is scored against exact labels.

    python notebooks/01_synthetic_scenes.py [--quick] [--save F | --serve | --connect]

With no Rerun flag the recording goes to out/notebooks/01_synthetic_scenes.rrd (headless machines):
open it with `rerun out/notebooks/01_synthetic_scenes.rrd`.
"""

# %% Setup.
import time

import numpy as np
import rerun as rr
from scipy.spatial import cKDTree

from data_synth import CAMERA_NAMES, SceneBuilder, SceneConfig
from data_synth.classes import CLASSES, color_lut
from data_synth.snapshot import save_snapshot
from data_synth.view import log_sequence
from sam4d_lite import notebook as nb
from sam4d_lite.exercises import check
from sam4d_lite.modeling.geometry import lift, project

args = nb.start("01_synthetic_scenes", __doc__)
NUM_FRAMES = 3 if args.quick else 20
CAMERAS = ("FRONT",) if args.quick else CAMERA_NAMES
cfg = SceneConfig(seed=3, num_frames=NUM_FRAMES, cameras=CAMERAS)

# %% Layout. A seed draws a street along world +x: travel lanes both ways, bike and parking lanes,
# curbs, sidewalks, then buildings, trees and poles. Each part is one *instance* with a class, even
# "stuff" (the road is one instance, each building its own), so anything can be prompted. The
# config is a dataclass of every knob; the same config gives byte-identical sequences.
nb.section("layout")
builder = SceneBuilder(cfg)
street = builder.street
print(
    f"street x in [{street.x_min:.0f}, {street.x_max:.0f}] m, {street.num_lanes} lanes at y = {street.lane_y.tolist()}"
    f" (directions {street.lane_dir.astype(int).tolist()}), curb at |y| = {street.road_half:.2f} m, "
    f"crosswalks at x = {[round(x, 1) for x in street.crosswalk_x]}"
)
per_class = {}
for inst in builder.instances:
    row = per_class.setdefault(
        CLASSES[inst.class_id].name, {"class": CLASSES[inst.class_id].name, "static": 0, "moving": 0}
    )
    row["moving" if inst.dynamic else "static"] += 1
nb.print_table(list(per_class.values()))
r = builder.renderer
tri = r.static_scene_triangles
# The static world as one mesh coloured by class (3 vertices per triangle, so colours stay per face).
verts = r.static_scene_vertices[tri.reshape(-1)]
colors = np.repeat(color_lut()[r.tab_semantic[: r.n_static]], 3, axis=0)
rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
rr.log(
    "world/static_mesh",
    rr.Mesh3D(
        vertex_positions=verts, triangle_indices=np.arange(len(verts)).reshape(-1, 3), vertex_colors=colors
    ),
    static=True,
)
print(f"static world: {r.n_static} triangles; moving objects: {r.n_dyn} triangles, re-posed every frame")

# %% Agents. Parked cars and cones stand still; moving cars keep their lane at their own speed,
# pedestrians walk the sidewalks (a quarter cross on a crosswalk), cyclists ride the bike lane.
# The ego drives its lane and weaves a little, so its poses carry rotation as well as translation
# (which the ego-motion of notebook 04 has to undo). Trajectories are logged as world lines.
nb.section("agents")
times = np.arange(NUM_FRAMES) / cfg.frame_rate_hz
poses = np.stack([builder.actor_poses(t) for t in times])  # (T, A, 4, 4) object-to-world
moving = [k for k, a in enumerate(builder.actors) if a.dynamic]
speeds = [float(np.hypot(*builder.actors[k].trajectory.velocity)) for k in moving]
print(
    f"{len(builder.actors)} movable objects, {len(moving)} moving, speeds {min(speeds, default=0):.1f}"
    f"-{max(speeds, default=0):.1f} m/s; ego at {cfg.ego_speed_mps} m/s"
)
rr.log("world/trajectories", rr.LineStrips3D([poses[:, k, :3, 3] for k in moving], radii=0.05), static=True)
ego_path = np.stack([builder.ego.pose(t)[:3, 3] for t in times])
rr.log("world/ego_path", rr.LineStrips3D([ego_path], radii=0.1, colors=[255, 200, 0]), static=True)
print(f"ego moves {np.linalg.norm(ego_path[-1] - ego_path[0]):.1f} m over the sequence")

# %% Sensors. Cameras are pinholes with OpenCV axes (x right, y down, z forward) and an extrinsic
# `camera_to_lidar`; the LiDAR frame is the ego frame (x forward, y left, z up) with its origin at
# the sensor. The LiDAR is a beam model: `channels` beams spaced uniformly in elevation, each
# sampled at `columns` azimuths per revolution. One frame is one batch of rays: every camera
# pixel and every LiDAR beam.
nb.section("sensors")
for name, cam in builder.cameras.items():
    print(
        f"{name}: {cam.width}x{cam.height}, fx = {cam.K[0, 0]:.1f} px, at {cam.camera_to_lidar[:3, 3].round(2).tolist()} m"
    )
print(
    f"LiDAR {builder.lidar.name}: {builder.lidar.channels} beams over {builder.lidar.vertical_fov_deg} deg, "
    f"{cfg.lidar_columns} columns, range {builder.lidar.max_range_m} m"
)
print(f"rays per frame: {r.num_rays} ({r.num_rays - len(r.lidar_dirs)} camera + {len(r.lidar_dirs)} LiDAR)")

# %% Ray casting. open3d's RaycastingScene answers "first triangle hit, and at what distance" for
# every ray. The static world's BVH is built once; moving objects go into a small scene rebuilt per
# frame, and only rays that may hit them (their boxes projected into every sensor) are cast into
# it. The hit triangle indexes per-triangle tables: instance, class, colour. So labels cost one
# gather, and depth and label come from the *same* ray: they cannot disagree.
nb.section("ray casting")
seq = builder.empty_sequence()
rows = []
for i in range(NUM_FRAMES):
    cast0, t0 = r.cast_seconds, time.perf_counter()
    seq.frames.append(builder.frame(i))
    rows.append(
        {
            "frame": i,
            "ms total": 1000 * (time.perf_counter() - t0),
            "ms casting": 1000 * (r.cast_seconds - cast0),
            "rays into movers %": 100 * r.dynamic_rays / r.num_rays,
            "LiDAR points": len(seq.frames[-1].points),
        }
    )
nb.print_table(rows, fmt=".1f")
log_sequence(seq)

# %% Why the labels are true. Two sensors see the same world, so their labels must agree where they
# see the same surface. Project every LiDAR point into the FRONT camera (geometry.project); where
# the camera's depth at that pixel equals the point's depth (the camera sees that very surface, not
# an occluder in front of it: the sensors sit at different places), the pixel's instance id and
# the point's must be the same. And lifting the depth image back to 3D (Eq. 2, geometry.lift)
# lands on the LiDAR points. Small residuals are pixel quantisation at object edges and the
# LiDAR's 2 cm range noise.
nb.section("why the labels are true")
fr, cam = seq.frames[0], seq.cameras["FRONT"]
uv, z = project(fr.points.astype(np.float64), cam.K, cam.camera_to_lidar)
px = np.round(uv).astype(int)
ok = (z > 1) & (px[:, 0] >= 0) & (px[:, 0] < cam.width) & (px[:, 1] >= 0) & (px[:, 1] < cam.height)
d_img = fr.depths["FRONT"][px[ok, 1], px[ok, 0]]
same_surface = np.abs(d_img - z[ok]) < 0.1
agree = fr.instance_maps["FRONT"][px[ok, 1], px[ok, 0]][same_surface] == fr.point_instance[ok][same_surface]
print(
    f"{ok.sum()} LiDAR points fall in the FRONT image; {same_surface.sum()} on the surface the camera sees; "
    f"instance ids agree for {100 * agree.mean():.2f}% of them"
)
pts_seen = fr.points[ok][same_surface].astype(np.float64)
back = lift(
    uv[ok][same_surface], d_img[same_surface], cam.K, cam.camera_to_lidar
)  # the pixel's depth, lifted
err = np.linalg.norm(back - pts_seen, axis=1)
print(
    f"a LiDAR point vs its pixel's depth lifted back to 3D: {100 * np.median(err):.1f} cm apart (median), "
    f"{100 * np.percentile(err, 95):.1f} cm (95th percentile)"
)
vv, uu = np.nonzero(fr.depths["FRONT"] > 0)
pseudo = lift(
    np.stack([uu, vv], 1).astype(np.float64), fr.depths["FRONT"][vv, uu], cam.K, cam.camera_to_lidar
)
dist, _ = cKDTree(pseudo).query(pts_seen)
print(
    f"the whole depth image lifted: {len(pseudo)} points; each seen LiDAR point has one within "
    f"{100 * np.median(dist):.1f} cm (median): one surface, two samplings"
)
rr.set_time("frame", sequence=0)
rr.log("world/ego/lifted_depth", rr.Points3D(pseudo[::4], colors=fr.images["FRONT"][vv, uu][::4], radii=0.03))

# %% One picture of a frame: every camera, its instance ids and the LiDAR bird's-eye view with boxes.
snap = nb.out_path("snapshot.png")
save_snapshot(seq, snap)
nb.image(snap, "figures/snapshot")

# %% Exercise 1: projection. Complete `my_project`: LiDAR-frame points (N, 3) to pixels (N, 2) and
# camera depths (N,). camera_to_lidar maps camera coordinates into the LiDAR frame, so you need its
# inverse; then K, then divide by z. Checked against `sam4d_lite.modeling.geometry.project`.
nb.section("exercises")


def my_project(xyz_lidar, K, camera_to_lidar):
    # numpy in, numpy out: return uv (N, 2), z (N,)
    raise NotImplementedError


check("project", my_project)

# %% Exercise 2: LiDAR beams. Complete `my_lidar_rays`: unit directions (channels * columns, 3),
# row-major like a range image: the top beam first (elevations evenly spaced from high to low),
# then azimuth pi - 2 pi (c + 0.5) / columns for column c. x = cos(el) cos(az), y = cos(el) sin(az),
# z = sin(el). Checked against `data_synth.sensors.lidar_rays`.


def my_lidar_rays(channels, elevation_deg, columns):
    # elevation_deg = (lowest, highest) in degrees
    raise NotImplementedError


check("lidar_rays", my_lidar_rays)

nb.finish(args)
