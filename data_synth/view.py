"""Log a sequence to Rerun: world (z up), ego poses, pinhole cameras with image, depth and
segmentation, LiDAR coloured by class, boxes with track ids, all on a ``frame`` timeline.

``log_sequence`` is the reusable piece (the model demo logs its predictions next to it);
entity layout::

    world                         ViewCoordinates RIGHT_HAND_Z_UP, AnnotationContext (classes)
    world/ego                     Transform3D = lidar_to_world (per frame)
    world/ego/lidar               Points3D, class_ids = semantic ids
    world/ego/boxes               Boxes3D, class_ids = class, labels = "class #track"
    world/ego/NAME                Transform3D = camera_to_lidar (static)
    world/ego/NAME/image          Pinhole + Image, DepthImage, SegmentationImage (semantic, instance)
"""

from __future__ import annotations

import numpy as np
import rerun as rr

from .classes import CLASSES
from .sequence import Sequence


def annotation_context() -> rr.AnnotationContext:
    return rr.AnnotationContext([rr.AnnotationInfo(id=c.id, label=c.name, color=c.color) for c in CLASSES])


def yaw_quaternions(yaw: np.ndarray) -> np.ndarray:
    """(M, 4) xyzw quaternions of rotations about z."""
    q = np.zeros((len(yaw), 4), np.float32)
    q[:, 2], q[:, 3] = np.sin(yaw / 2), np.cos(yaw / 2)
    return q


def log_static(seq: Sequence, *, root: str = "world") -> None:
    """Things that do not change over time: axes convention, class colours, camera mounts."""
    rr.log(root, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rr.log(root, annotation_context(), static=True)
    for name, cam in seq.cameras.items():
        T = cam.camera_to_lidar
        rr.log(f"{root}/ego/{name}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
        rr.log(f"{root}/ego/{name}/image", rr.Pinhole(image_from_camera=cam.K, width=cam.width, height=cam.height,
                                                      camera_xyz=rr.ViewCoordinates.RDF), static=True)


def log_frame(seq: Sequence, i: int, *, root: str = "world", timeline: str = "frame",
              instances: bool = True) -> None:
    """Log frame ``i`` (its position in ``seq.frames``) under ``root``."""
    f = seq.frames[i]
    rr.set_time(timeline, sequence=f.index)
    L = f.lidar_to_world
    rr.log(f"{root}/ego", rr.Transform3D(translation=L[:3, 3], mat3x3=L[:3, :3]))
    rr.log(f"{root}/ego/lidar", rr.Points3D(f.points, class_ids=f.point_semantic, radii=0.04))
    b = f.boxes
    names = [f"{seq.class_name(int(c))} #{int(t)}" for t, c in b[:, :2]] if len(b) else []
    rr.log(f"{root}/ego/boxes", rr.Boxes3D(centers=b[:, 2:5], sizes=b[:, 5:8], quaternions=yaw_quaternions(b[:, 8]),
                                           class_ids=b[:, 1].astype(np.int64), labels=names, show_labels=False))
    for name in seq.cameras:
        base = f"{root}/ego/{name}/image"
        rr.log(f"{base}/rgb", rr.Image(f.images[name]))
        rr.log(f"{base}/depth", rr.DepthImage(f.depths[name], meter=1.0))
        rr.log(f"{base}/semantic", rr.SegmentationImage(f.semantic_maps[name], opacity=0.5))
        if instances:  # instance ids have no annotation entries; Rerun gives each a colour
            rr.log(f"{base}/instance", rr.SegmentationImage(f.instance_maps[name].astype(np.uint16), opacity=0.5))


def log_sequence(seq: Sequence, *, root: str = "world", frames: range | list[int] | None = None,
                 timeline: str = "frame", instances: bool = True) -> None:
    """Log the whole sequence (or the positions ``frames``) to the current recording."""
    log_static(seq, root=root)
    for i in range(seq.num_frames) if frames is None else frames:
        log_frame(seq, i, root=root, timeline=timeline, instances=instances)
