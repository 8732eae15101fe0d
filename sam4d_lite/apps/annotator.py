"""Click-to-prompt annotation of a sequence folder, in both modalities at once (paper Sec. 3, PMS).

    ann = Annotator("out/seq3")                        # the shipped checkpoint by default
    ann.new_object()                                   # object 1 becomes the current object
    ann.add_click(0, "img", (120, 140))                # a positive click in the camera image
    ann.add_click(0, "pts", (12.3, -1.0, 0.4), positive=False)   # a negative click on a LiDAR point
    ann.propagate()                                    # every frame, both modalities
    ann.add_click(7, "img", (98, 131))                 # a correction on frame 7, then propagate again
    ann.export("out/seq3_labels")                      # a sequence folder + masklets.json

``Annotator`` is the logic, a plain class over ``SAM4DPredictor`` (every click is one
``add_new_points_or_box`` call with ``clear_old_points=False``, so that, as in SAM2, a click adds to
the frame's earlier clicks and the frame's previous mask is the decoder's dense prompt; that is
what makes a click on a propagated frame a correction). ``AnnotatorApp`` is the viser GUI around it
(``sam4d-lite annotate DIR``).

How clicks reach the annotator in the browser. viser 1.1.1 has no click events on point clouds
(``PointCloudHandle`` "does not support click events") nor on GUI-panel images (``GuiImageHandle``
has no ``on_click``), so both modalities go through the scene-level ``server.scene.on_click``,
which gives the click's ray in world coordinates for any click on the canvas:

- the camera image is drawn in the 3D scene as a textured plane (``scene.add_image``), an upright
  "screen" in front of and above the ego; a ray that meets that plane is turned into the pixel
  it hit (``ImagePanel.pixel_of_ray``);
- otherwise the ray picks the nearest LiDAR point within a small cone around it
  (``pick_point``): the point's metres are the LiDAR prompt.

Both are pure functions of the ray, so a test can aim a ray at a pixel or a point and drive the
same path the browser drives (``AnnotatorApp.handle_ray``). The scene is in the LiDAR (= ego)
frame of the current frame. Left click adds a prompt of the toggled sign (positive / negative);
shift + click always adds a negative one.

Export. ``export(out_dir)`` writes a sequence folder in the public format (DESIGN.md) with the
annotated object ids in ``point_instance`` and in ``instance_<CAM>`` of the annotated camera
(0 elsewhere and in the other cameras), every other array copied, the boxes' track ids set to
the annotated object owning most of the box's points (0 if none), the annotated objects as the
instances, plus ``masklets.json`` in the data engine's format (``sam4d_lite.engine.pipeline``,
whose writers it reuses), so ``ClipDataset(..., labels="pseudo")`` trains on it.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import check_sequence_dir

MODALITIES = ("img", "pts")


@dataclass
class Click:
    """One prompt: a frame, a modality, pixels (u, v) for ``img`` or metres (x, y, z) in the LiDAR
    frame for ``pts``, and its sign."""

    frame: int
    modality: str
    xy: tuple[float, ...]
    positive: bool = True

    def to_json(self) -> dict:
        return {"frame": int(self.frame), "modality": self.modality, "xy": [round(float(x), 4) for x in self.xy],
                "positive": bool(self.positive)}


@dataclass
class AnnotatedObject:
    """One object being annotated: its id, its class (None: taken from the sequence's semantic
    labels under its masks at export), whether it moves (None: from the box holding it), its
    clicks, and per frame its logits in each modality (float16: camera (H, W), LiDAR (N,))."""

    obj_id: int
    class_id: int | None = None
    dynamic: bool | None = None
    clicks: list[Click] = field(default_factory=list)
    logits: dict[str, dict[int, np.ndarray]] = field(default_factory=lambda: {m: {} for m in MODALITIES})


# ------------------------------------------------------------------------------ ray picking


@dataclass
class ImagePanel:
    """Where the camera image is drawn in the 3D scene: a ``width_m`` x ``height_m`` plane centred
    at ``position`` whose local axes (the columns of ``rotation``) are the image's u (right), v
    (down) and its normal, like an OpenCV camera's x, y, z. viser draws ``add_image`` this way:
    its plane is rotated by pi about x, so the image's first row is at local -y."""

    position: np.ndarray
    rotation: np.ndarray
    width_m: float
    height_m: float
    width_px: int
    height_px: int

    @classmethod
    def for_camera(cls, camera, *, distance: float = 26.0, clearance: float = 3.0, width_m: float = 20.0) -> ImagePanel:
        """An upright screen ``width_m`` wide, ``distance`` metres ahead of ``camera`` (along its
        heading in the ground plane), its lower edge ``clearance`` metres above the camera, facing
        back at a viewer behind the ego."""
        T = np.asarray(camera.camera_to_lidar, np.float64)
        fwd = T[:3, 2].copy()
        fwd[2] = 0.0
        fwd = fwd / max(np.linalg.norm(fwd), 1e-9)
        right = np.cross(fwd, [0.0, 0.0, 1.0])  # image x: to the right of the heading
        down = np.array([0.0, 0.0, -1.0])
        R = np.stack([right, down, fwd], axis=1)
        height_m = float(width_m) * camera.height / camera.width
        pos = T[:3, 3] + distance * fwd + np.array([0.0, 0.0, clearance + height_m / 2])
        return cls(pos, R, float(width_m), height_m, camera.width, camera.height)

    def pixel_of_ray(self, origin, direction) -> tuple[float, float, float] | None:
        """(t, u, v): the ray's distance to the panel and the pixel it hits, or None if it misses."""
        o, d = np.asarray(origin, np.float64), np.asarray(direction, np.float64)
        n = self.rotation[:, 2]
        den = float(d @ n)
        if abs(den) < 1e-9:
            return None
        t = float((self.position - o) @ n) / den
        if t <= 0:
            return None
        local = self.rotation.T @ (o + t * d - self.position)
        x, y = local[0] / self.width_m + 0.5, local[1] / self.height_m + 0.5
        if not (0.0 <= x <= 1.0 and 0.0 <= y <= 1.0):
            return None
        # the plane spans pixel coordinates -0.5 .. W - 0.5 (pixel centres are integers, OpenCV)
        u = min(max(x * self.width_px - 0.5, 0.0), self.width_px - 1.0)
        v = min(max(y * self.height_px - 0.5, 0.0), self.height_px - 1.0)
        return t, u, v

    def point_of_pixel(self, u: float, v: float) -> np.ndarray:
        """The panel's 3D point showing pixel (u, v) (the inverse of ``pixel_of_ray``)."""
        x = (u + 0.5) / self.width_px - 0.5
        y = (v + 0.5) / self.height_px - 0.5
        return self.position + self.rotation @ np.array([x * self.width_m, y * self.height_m, 0.0])

    @property
    def wxyz(self) -> np.ndarray:
        from scipy.spatial.transform import Rotation

        x, y, z, w = Rotation.from_matrix(self.rotation).as_quat()
        return np.array([w, x, y, z])


def pick_point(points: np.ndarray, origin, direction, *, tol_rad: float = 0.008,
               min_tol_m: float = 0.15) -> tuple[int, float] | None:
    """The LiDAR point a click ray picks: of the points within ``max(min_tol_m, tol_rad * t)`` of
    the ray (t: distance along it), the nearest to the viewer. Returns (index, t) or None."""
    o, d = np.asarray(origin, np.float64), np.asarray(direction, np.float64)
    d = d / max(np.linalg.norm(d), 1e-12)
    rel = np.asarray(points, np.float64) - o
    t = rel @ d
    perp = np.linalg.norm(rel - t[:, None] * d, axis=1)
    ok = (t > 0) & (perp <= np.maximum(min_tol_m, tol_rad * t))
    if not ok.any():
        return None
    i = int(np.flatnonzero(ok)[np.argmin(t[ok])])
    return i, float(t[i])


# ------------------------------------------------------------------------------ the annotator


class Annotator:
    """Interactive annotation of one sequence folder with ``SAM4DPredictor``.

    Arguments:
      sequence_dir: a sequence folder (DESIGN.md's format).
      predictor: a ``SAM4DPredictor`` (default: the shipped checkpoint, on ``device``).
      camera: the camera whose image is prompted and labelled.
      checkpoint: a checkpoint path for the default predictor (default: the shipped one).
      device: where the default predictor runs.
    """

    def __init__(self, sequence_dir, predictor=None, camera: str = "FRONT", *, checkpoint=None, device: str = "cpu"):
        from data_synth import load_sequence

        self.sequence_dir = check_sequence_dir(sequence_dir, "sequence_dir")
        self.sequence = load_sequence(self.sequence_dir)
        if camera not in self.sequence.cameras:
            raise ValueError(f"camera: {camera!r} is not in {self.sequence_dir} (it has {list(self.sequence.cameras)})")
        if predictor is None:
            from ..predictor import SAM4DPredictor

            predictor = SAM4DPredictor.from_checkpoint(checkpoint, device=device)
        self.predictor = predictor
        self.camera = camera
        self.state = predictor.init_state(self.sequence, camera=camera)
        self.objects: dict[int, AnnotatedObject] = {}
        self.current: int | None = None

    # -------------------------------------------------------------------------- objects
    @property
    def num_frames(self) -> int:
        return self.sequence.num_frames

    @property
    def obj_ids(self) -> list[int]:
        return list(self.objects)

    def new_object(self, obj_id: int | None = None, class_id: int | None = None) -> int:
        """Start a new object (the next free id unless given) and make it the current one."""
        if obj_id is None:
            obj_id = max(self.objects, default=0) + 1
        if isinstance(obj_id, bool) or not isinstance(obj_id, (int, np.integer)) or obj_id <= 0:
            raise ValueError(f"obj_id must be a positive int (0 means no instance), got {obj_id!r}")
        if obj_id in self.objects:
            raise ValueError(f"obj_id {obj_id} already exists; objects: {self.obj_ids}")
        self.objects[int(obj_id)] = AnnotatedObject(int(obj_id))
        if class_id is not None:
            self.set_class(int(obj_id), class_id)
        self.current = int(obj_id)
        return int(obj_id)

    def select_object(self, obj_id: int) -> None:
        self._obj(obj_id)
        self.current = int(obj_id)

    def set_class(self, obj_id: int, class_id: int | None) -> None:
        """The object's semantic class (None: the majority semantic label under its masks at export)."""
        known = {c.id for c in self.sequence.classes}
        if class_id is not None and class_id not in known:
            raise ValueError(f"class_id must be one of {sorted(known)} or None, got {class_id!r}")
        self._obj(obj_id).class_id = class_id

    def remove_object(self, obj_id: int) -> None:
        if self._obj(obj_id).clicks:  # the predictor knows an object from its first prompt on
            self.predictor.remove_object(self.state, obj_id)
        del self.objects[obj_id]
        if self.current == obj_id:
            self.current = next(reversed(self.objects), None)

    def _obj(self, obj_id) -> AnnotatedObject:
        if obj_id not in self.objects:
            raise ValueError(f"obj_id {obj_id!r} is not an object; objects: {self.obj_ids}")
        return self.objects[obj_id]

    # -------------------------------------------------------------------------- prompting
    def add_click(self, frame: int, modality: str, xy_or_point, positive: bool = True, obj_id: int | None = None):
        """Add a click for the current object (or ``obj_id``) and segment that frame: pixels (u, v)
        for ``"img"``, a point (x, y, z) in metres in the LiDAR frame for ``"pts"``. Both
        modalities' masks of every object on that frame are updated. Returns ``masks(frame)``."""
        if modality not in MODALITIES:
            raise ValueError(f"modality must be 'img' or 'pts', got {modality!r}")
        if not isinstance(frame, (int, np.integer)) or not 0 <= frame < self.num_frames:
            raise ValueError(f"frame must be an int in [0, {self.num_frames - 1}], got {frame!r}")
        if obj_id is None:
            if self.current is None:
                self.new_object()
            obj_id = self.current
        obj = self._obj(obj_id)
        xy = tuple(float(x) for x in np.asarray(xy_or_point, np.float64).reshape(-1))
        if len(xy) != (2 if modality == "img" else 3):
            raise ValueError(f"xy_or_point must be (u, v) pixels for img or (x, y, z) metres for pts, got {xy}")
        # clear_old_points=False: the click joins the frame's earlier clicks of this modality and the
        # frame's current mask (prompted or propagated) is the dense prompt, SAM2's correction click.
        out = self.predictor.add_new_points_or_box(self.state, int(frame), obj.obj_id, points=[xy],
                                                   labels=[int(bool(positive))], modality=modality,
                                                   clear_old_points=False)
        obj.clicks.append(Click(int(frame), modality, xy, bool(positive)))
        self._store(*out)
        return self.masks(int(frame))

    def propagate(self, progress=None) -> int:
        """Track every object through the sequence: forward from the earliest prompted frame, then
        backward from the latest first prompt for the frames before an object's first prompt.
        ``progress(frame_idx)`` is called per frame. Returns the number of frames processed."""
        firsts = {oid: min(c.frame for c in o.clicks) for oid, o in self.objects.items() if o.clicks}
        if not firsts:
            raise ValueError("add a click before propagating")
        n = 0
        for out in self.predictor.propagate_in_video(self.state):
            self._store(*out)
            n += 1
            if progress:
                progress(out[0])
        start = max(firsts.values())
        if start > 0:
            for t, ids, logits in self.predictor.propagate_in_video(self.state, start_frame_idx=start, reverse=True):
                keep = [i for i, oid in enumerate(ids) if oid in firsts and t < firsts[oid]]
                self._store(t, [ids[i] for i in keep], {m: logits[m][keep] for m in MODALITIES})
                n += 1
                if progress:
                    progress(t)
        return n

    def _store(self, frame_idx: int, obj_ids: list[int], logits: dict) -> None:
        for i, oid in enumerate(obj_ids):
            if oid not in self.objects:
                continue
            for m in MODALITIES:
                self.objects[oid].logits[m][int(frame_idx)] = logits[m][i].float().cpu().numpy().astype(np.float16)

    # -------------------------------------------------------------------------- outputs
    def labels(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """The frame's labels: camera (H, W) int32 and LiDAR (N,) int32 object ids, 0 for none; a
        pixel or point claimed by several objects goes to the one with the highest logit."""
        fr = self.sequence.frames[frame]
        cam = self.sequence.cameras[self.camera]
        shapes = {"img": (cam.height, cam.width), "pts": (len(fr.points),)}
        out = []
        for m in MODALITIES:
            ids, rows = [], []
            for oid, obj in self.objects.items():
                if frame in obj.logits[m]:
                    ids.append(oid)
                    rows.append(obj.logits[m][frame].astype(np.float32))
            lab = np.zeros(shapes[m], np.int32)
            if rows:
                stack = np.stack(rows)
                best = stack.argmax(0)
                lab = np.where(stack.max(0) > 0, np.asarray(ids, np.int32)[best], 0).astype(np.int32)
            out.append(lab)
        return out[0], out[1]

    def masks(self, frame: int) -> dict[int, dict[str, np.ndarray]]:
        """``{obj_id: {"img": (H, W) bool, "pts": (N,) bool}}`` on ``frame`` (exclusive masks)."""
        img, pts = self.labels(frame)
        return {oid: {"img": img == oid, "pts": pts == oid} for oid in self.objects}

    def clicks(self, frame: int) -> list[tuple[int, Click]]:
        """(obj_id, click) of every object's clicks on ``frame``."""
        return [(oid, c) for oid, o in self.objects.items() for c in o.clicks if c.frame == frame]

    # -------------------------------------------------------------------------- export
    def _box_owners(self, frame: int, pts_labels: np.ndarray, margin: float = 0.1,
                    ground_clearance: float = 0.1) -> np.ndarray:
        """Per box of ``frame``: the annotated object owning most of the LiDAR points inside it (0:
        none); the box grown by ``margin``, less its bottom ``ground_clearance`` (the ground under
        an object is not the object: the data engine's point-in-box rule, ``recon4d``)."""
        fr = self.sequence.frames[frame]
        boxes = np.asarray(fr.boxes, np.float64).reshape(-1, 9)
        owners = np.zeros(len(boxes), np.int32)
        P = np.asarray(fr.points, np.float64)
        for k, (_, _, cx, cy, cz, ln, wd, ht, yaw) in enumerate(boxes):
            d = P - (cx, cy, cz)
            c, s = np.cos(yaw), np.sin(yaw)
            x, y = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
            inside = ((np.abs(x) <= ln / 2 + margin) & (np.abs(y) <= wd / 2 + margin)
                      & (d[:, 2] >= -ht / 2 + ground_clearance) & (d[:, 2] <= ht / 2 + margin))
            lab = pts_labels[inside]
            lab = lab[lab > 0]
            if len(lab):
                owners[k] = int(np.bincount(lab).argmax())
        return owners

    def export(self, out_dir) -> Path:
        """Write the annotation as a sequence folder (frames, ``masklets.json``, ``meta.json`` last,
        each file atomically) and return its path. See the module docstring for what it holds.

        A masklet's ``score`` is the model's mean confidence (sigmoid of the logit) inside its masks
        over the frames and modalities where it has one (>= 0.5 by construction); ``volume`` is
        the most 0.1 m voxels its LiDAR points fill on one frame (the engine's filter reads both).
        """
        from data_synth.io import save_frame, save_meta
        from data_synth.sequence import InstanceInfo

        from ..engine.pipeline import MASKLETS_FORMAT, _atomic_text

        out = Path(out_dir)
        if out.resolve() == self.sequence_dir.resolve():
            raise ValueError(f"out_dir: {str(out)!r} is the annotated sequence itself; export to another folder")
        if out.exists() and not out.is_dir():
            raise ValueError(f"out_dir: {str(out)!r} exists and is not a folder")
        out.mkdir(parents=True, exist_ok=True)
        seq, cam = self.sequence, self.camera
        src_dynamic = {i.id: i.dynamic for i in seq.instances}
        stats = {oid: {"frames_img": [], "frames_pts": [], "conf": [], "volume": 0, "sem": [], "dyn": []}
                 for oid in self.objects}
        frames = []
        for t, fr in enumerate(seq.frames):
            img_lab, pts_lab = self.labels(t)
            boxes = np.array(fr.boxes, np.float32, copy=True).reshape(-1, 9)
            owners = self._box_owners(t, pts_lab)
            for b, o in zip(boxes, owners):
                if o > 0:
                    stats[int(o)]["dyn"].append(bool(src_dynamic.get(int(b[0]), False)))
                b[0] = o
            for oid, obj in self.objects.items():
                st = stats[oid]
                for m, lab, sem in (("img", img_lab, fr.semantic_maps[cam]), ("pts", pts_lab, fr.point_semantic)):
                    sel = lab == oid
                    if not sel.any():
                        continue
                    st[f"frames_{m}"].append(t)
                    lg = obj.logits[m][t].astype(np.float32)[sel]
                    st["conf"].append(float(np.mean(1.0 / (1.0 + np.exp(-lg)))))
                    st["sem"].append(np.asarray(sem)[sel].ravel())
                    if m == "pts":
                        vox = np.unique(np.floor(np.asarray(fr.points)[sel] / 0.1).astype(np.int64), axis=0)
                        st["volume"] = max(st["volume"], len(vox))
            inst_maps = {c: (img_lab if c == cam else np.zeros_like(fr.instance_maps[c])) for c in seq.cameras}
            frames.append(replace(fr, point_instance=pts_lab, instance_maps=inst_maps, boxes=boxes))
        instances, entries = [], []
        for oid, obj in self.objects.items():
            st = stats[oid]
            seen = sorted(set(st["frames_img"]) | set(st["frames_pts"]))
            if not seen:
                continue  # never segmented: no instance
            cls = obj.class_id
            if cls is None:
                sem = np.concatenate(st["sem"]).astype(np.int64)
                sem = sem[sem > 0]
                cls = int(np.bincount(sem).argmax()) if len(sem) else 0
            dyn = obj.dynamic if obj.dynamic is not None else any(st["dyn"])
            instances.append(InstanceInfo(oid, int(cls), bool(dyn)))
            entries.append({"id": oid, "class_id": int(cls), "score": round(float(np.mean(st["conf"])), 4),
                            "volume": int(st["volume"]), "frames": seen, "frames_img": st["frames_img"],
                            "frames_pts": st["frames_pts"], "cameras": [cam], "dynamic": bool(dyn),
                            "clicks": [c.to_json() for c in obj.clicks]})
        for fr in frames:
            save_frame(fr, out, list(seq.cameras))
        tool = {"tool": "sam4d_lite.apps.annotator", "camera": cam, "source": str(self.sequence_dir)}
        doc = {"format": MASKLETS_FORMAT, "version": 1, "config": tool, "masklets": entries}
        _atomic_text(out / "masklets.json", json.dumps(doc, indent=1))
        extra = {"annotation": {**tool, "source_extra": seq.extra}, "masklets": entries}
        if "name" in seq.extra:
            extra["name"] = seq.extra["name"]
        save_meta(replace(seq, instances=instances, frames=frames, extra=extra), out)
        return out


# ------------------------------------------------------------------------------ the viser app


def _overlay(image: np.ndarray, labels: np.ndarray, ids: list[int], clicks, current: int | None) -> np.ndarray:
    """The camera image with each object's mask tinted in its colour and its clicks as dots
    (white-ringed for the current object; green centre positive, red negative)."""
    import cv2

    from ..viz import obj_color

    out = image.astype(np.float32).copy()
    for slot, oid in enumerate(ids):
        m = labels == oid
        out[m] = 0.45 * out[m] + 0.55 * obj_color(slot).astype(np.float32)
    out = out.clip(0, 255).astype(np.uint8)
    r = max(2, round(min(image.shape[:2]) / 60))
    for oid, c in clicks:
        if c.modality != "img" or oid not in ids:
            continue
        uv = (round(c.xy[0]), round(c.xy[1]))
        cv2.circle(out, uv, r + 1, (255, 255, 255) if oid == current else (0, 0, 0), -1, cv2.LINE_AA)
        cv2.circle(out, uv, r, (0, 200, 0) if c.positive else (230, 0, 0), -1, cv2.LINE_AA)
    return out


class AnnotatorApp:
    """The viser GUI of an ``Annotator``: the LiDAR of the current frame as a point cloud, the
    camera image as a clickable screen in the scene (see the module docstring), a frame slider,
    object and class pickers, the positive / negative toggle, propagate and export buttons.

    Arguments:
      annotator: the ``Annotator`` to drive.
      host, port: where the server listens (127.0.0.1: this machine only).
      export_dir: the export button's default folder (default: ``<sequence>_labels`` beside it).
    """

    def __init__(self, annotator: Annotator, *, host: str = "127.0.0.1", port: int = 8080, export_dir=None):
        import viser

        from ..viz import obj_color

        self._obj_color = obj_color
        self.ann = annotator
        self.lock = threading.RLock()
        self.frame = 0
        self.positive = True
        self._refreshing = False  # GUI values set by refresh() call their callbacks: ignore those
        seq = annotator.sequence
        self.panel = ImagePanel.for_camera(seq.cameras[annotator.camera])
        self.server = viser.ViserServer(host=host, port=port, label="sam4d-lite annotate", verbose=False)
        self.url = f"http://{self.server.get_host()}:{self.server.get_port()}"
        sc, gui = self.server.scene, self.server.gui
        sc.set_up_direction("+z")
        fwd = self.panel.rotation[:, 2]
        self.server.initial_camera.position = tuple(-20.0 * fwd + np.array([0.0, 0.0, 14.0]))
        self.server.initial_camera.look_at = tuple(12.0 * fwd + np.array([0.0, 0.0, 3.0]))
        fr = seq.frames[0]
        self.h_points = sc.add_point_cloud("/lidar", points=np.asarray(fr.points, np.float32),
                                           colors=self._point_colors(0), point_size=0.08, precision="float32")
        self.h_image = sc.add_image("/camera_image", self._image(0), self.panel.width_m, self.panel.height_m,
                                    position=tuple(self.panel.position), wxyz=tuple(self.panel.wxyz))
        self.h_clicks = None
        sc.add_frame("/ego", axes_length=1.5, axes_radius=0.06, show_axes=True)

        gui.add_markdown(f"**{annotator.sequence_dir.name}**, {seq.num_frames} frames, camera {annotator.camera}. "
                         "Click a LiDAR point or a pixel of the image (shift+click: negative).")
        self.g_frame = gui.add_slider("frame", 0, max(1, seq.num_frames - 1), 1, 0, disabled=seq.num_frames < 2)
        self.g_sign = gui.add_button_group("click adds", ("positive", "negative"))
        self.g_object = gui.add_dropdown("object", ("(none)",))
        self.g_new = gui.add_button("new object")
        self.g_class = gui.add_dropdown("class", ("auto",) + tuple(c.name for c in seq.classes))
        self.g_remove = gui.add_button("remove object")
        self.g_propagate = gui.add_button("propagate")
        default_out = export_dir or annotator.sequence_dir.with_name(annotator.sequence_dir.name + "_labels")
        self.g_out = gui.add_text("export to", str(default_out))
        self.g_export = gui.add_button("export")
        self.g_status = gui.add_markdown("")
        self._wire()
        self.refresh()

    # -------------------------------------------------------------------------- drawing
    def _slot(self, oid: int) -> int:
        return self.ann.obj_ids.index(oid)

    def _point_colors(self, frame: int) -> np.ndarray:
        n = len(self.ann.sequence.frames[frame].points)
        z = np.asarray(self.ann.sequence.frames[frame].points)[:, 2]
        col = np.repeat((100 + 80 * np.clip((z + 2.0) / 6.0, 0, 1)).astype(np.uint8)[:, None], 3, axis=1)
        if self.ann.objects:
            _, pts = self.ann.labels(frame)
            for slot, oid in enumerate(self.ann.obj_ids):
                col[pts == oid] = self._obj_color(slot)
        return col.reshape(n, 3)

    def _image(self, frame: int) -> np.ndarray:
        fr = self.ann.sequence.frames[frame]
        img = np.asarray(fr.images[self.ann.camera])
        if not self.ann.objects:
            return img
        lab, _ = self.ann.labels(frame)
        return _overlay(img, lab, self.ann.obj_ids, self.ann.clicks(frame), self.ann.current)

    def refresh(self, status: str | None = None) -> None:
        """Redraw the current frame (points, their colours, image, click markers) and the GUI state."""
        with self.lock:
            t = self.frame
            fr = self.ann.sequence.frames[t]
            with self.server.atomic():
                self.h_points.points = np.asarray(fr.points, np.float32)
                self.h_points.colors = self._point_colors(t)
                self.h_image.image = self._image(t)
                pts = [(oid, c) for oid, c in self.ann.clicks(t) if c.modality == "pts"]
                if self.h_clicks is not None:
                    self.h_clicks.remove()
                    self.h_clicks = None
                if pts:
                    P = np.array([c.xy for _, c in pts], np.float32)
                    C = np.array([(0, 220, 0) if c.positive else (230, 0, 0) for _, c in pts], np.uint8)
                    self.h_clicks = self.server.scene.add_point_cloud("/clicks", points=P, colors=C, point_size=0.45,
                                                                      point_shape="circle")
            names = [self._name(o) for o in self.ann.obj_ids] or ["(none)"]
            cur = self.ann.objects.get(self.ann.current) if self.ann.current is not None else None
            self._refreshing = True
            try:
                self.g_object.options = names
                self.g_object.value = self._name(cur.obj_id) if cur is not None else names[0]
                self.g_class.value = ("auto" if cur is None or cur.class_id is None
                                      else self.ann.sequence.class_name(cur.class_id))
            finally:
                self._refreshing = False
            if status is not None:
                self.g_status.content = status

    def _name(self, oid: int) -> str:
        return f"object {oid}"

    # -------------------------------------------------------------------------- events
    def handle_ray(self, origin, direction, positive: bool | None = None) -> tuple[str, tuple] | None:
        """A click ray (world = LiDAR frame of the current frame) -> a prompt of the current object:
        the image pixel it hits on the image panel, else the LiDAR point it picks, whichever is
        nearer to the viewer. Returns (modality, pixel or point), or None when it hits nothing."""
        with self.lock:
            positive = self.positive if positive is None else positive
            t = self.frame
            pts = np.asarray(self.ann.sequence.frames[t].points)
            hit_img = self.panel.pixel_of_ray(origin, direction) if self.h_image.visible else None
            hit_pt = pick_point(pts, origin, direction)
            if hit_img is None and hit_pt is None:
                return None
            if hit_pt is None or (hit_img is not None and hit_img[0] < hit_pt[1]):
                modality, xy = "img", (hit_img[1], hit_img[2])
            else:
                modality, xy = "pts", tuple(float(x) for x in pts[hit_pt[0]])
            if self.ann.current is None:
                self.ann.new_object()
            self.ann.add_click(t, modality, xy, positive=positive)
            where = f"pixel ({xy[0]:.0f}, {xy[1]:.0f})" if modality == "img" else "point ({:.1f}, {:.1f}, {:.1f})".format(*xy)
            self.refresh(f"{'+' if positive else '-'} click on {where}, object {self.ann.current}, frame {t}")
            return modality, xy

    def set_frame(self, frame: int) -> None:
        with self.lock:
            self.frame = int(min(max(frame, 0), self.ann.num_frames - 1))
            self.refresh()

    def propagate(self) -> int:
        with self.lock:
            n = self.ann.propagate()
            self.refresh(f"propagated {len(self.ann.obj_ids)} object(s) over {self.ann.num_frames} frames")
            return n

    def export(self, out_dir=None) -> Path:
        with self.lock:
            out = self.ann.export(out_dir or self.g_out.value)
            self.refresh(f"exported {len(self.ann.obj_ids)} object(s) to `{out}`")
            return out

    def _guard(self, fn):
        def run(*args):
            try:
                fn(*args)
            except ValueError as e:  # a bad action (propagate before a click, ...): tell the user
                self.refresh(f"**{e}**")
        return run

    def _wire(self) -> None:
        sc = self.server.scene
        sc.on_click()(self._guard(lambda e: self.handle_ray(e.ray_origin, e.ray_direction)))
        sc.on_click(modifier="shift")(self._guard(lambda e: self.handle_ray(e.ray_origin, e.ray_direction, False)))
        self.g_frame.on_update(self._guard(lambda _: self.set_frame(int(self.g_frame.value))))

        def sign(_):
            self.positive = self.g_sign.value == "positive"
            self.refresh(f"clicks add {'positive' if self.positive else 'negative'} prompts")
        self.g_sign.on_click(self._guard(sign))

        def new(_):
            with self.lock:
                oid = self.ann.new_object()
                self.refresh(f"new object {oid}: click on it")
        self.g_new.on_click(self._guard(new))

        def pick(_):
            with self.lock:
                if self._refreshing:
                    return
                v = self.g_object.value
                if v.startswith("object "):
                    oid = int(v.split()[1])
                    if oid != self.ann.current and oid in self.ann.objects:
                        self.ann.select_object(oid)
                        self.refresh()
        self.g_object.on_update(self._guard(pick))

        def cls(_):
            with self.lock:
                if self._refreshing or self.ann.current is None:
                    return
                v = self.g_class.value
                cid = None if v == "auto" else next(c.id for c in self.ann.sequence.classes if c.name == v)
                self.ann.set_class(self.ann.current, cid)
        self.g_class.on_update(self._guard(cls))

        def remove(_):
            with self.lock:
                if self.ann.current is not None:
                    oid = self.ann.current
                    self.ann.remove_object(oid)
                    self.refresh(f"removed object {oid}")
        self.g_remove.on_click(self._guard(remove))
        self.g_propagate.on_click(self._guard(lambda _: self.propagate()))
        self.g_export.on_click(self._guard(lambda _: self.export()))

    def stop(self) -> None:
        self.server.stop()


def serve_annotator(sequence_dir, *, host: str = "127.0.0.1", port: int = 8080, camera: str = "FRONT",
                    checkpoint=None, device: str = "cpu", predictor=None, export_dir=None) -> AnnotatorApp:
    """Start the annotator on ``sequence_dir`` and return the running app (``app.url``, ``app.stop()``)."""
    ann = Annotator(sequence_dir, predictor=predictor, camera=camera, checkpoint=checkpoint, device=device)
    return AnnotatorApp(ann, host=host, port=port, export_dir=export_dir)
