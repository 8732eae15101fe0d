"""Save and load sequences in the public folder format of DESIGN.md ("Contracts").

A folder holds ``meta.json`` and ``frame_NNNN.npz`` files readable with numpy and json alone.
Writes are atomic: each file is written to a temporary file in the same folder and moved into
place with ``os.replace``, so an interrupted run never leaves a half-written frame under a final
name. ``meta.json`` is written last: a folder with a ``meta.json`` is complete.
The npz files are deterministic (fixed zip timestamps, fixed member order), so the same
config and seed give byte-identical files.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from .sequence import (
    FORMAT_NAME,
    FORMAT_VERSION,
    CameraInfo,
    ClassInfo,
    Frame,
    InstanceInfo,
    LidarInfo,
    Sequence,
)

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def frame_filename(index: int) -> str:
    return f"frame_{index:04d}.npz"


def _atomic_write(path: Path, write) -> None:
    """Call ``write(file)`` on a temp file next to ``path``, then move it into place."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _npz_bytes(arrays: dict[str, np.ndarray], f) -> None:
    """An ``np.load``-able npz, deterministic: fixed timestamps, given member order, deflated."""
    with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue(), compresslevel=1)


def frame_arrays(frame: Frame, camera_names: list[str]) -> dict[str, np.ndarray]:
    """The named arrays of one frame file, with the dtypes of the format."""
    a = {
        "lidar_to_world": np.asarray(frame.lidar_to_world, np.float64),
        "points": np.asarray(frame.points, np.float32),
        "point_instance": np.asarray(frame.point_instance, np.int32),
        "point_semantic": np.asarray(frame.point_semantic, np.int32),
    }
    for n in camera_names:
        a[f"image_{n}"] = np.asarray(frame.images[n], np.uint8)
        a[f"depth_{n}"] = np.asarray(frame.depths[n], np.float32)
        a[f"instance_{n}"] = np.asarray(frame.instance_maps[n], np.int32)
        a[f"semantic_{n}"] = np.asarray(frame.semantic_maps[n], np.int32)
    a["boxes"] = np.asarray(frame.boxes, np.float32).reshape(-1, 9)
    return a


def meta_dict(seq: Sequence, num_frames: int | None = None) -> dict:
    """``meta.json`` content; ``num_frames`` when the frames were streamed to disk, not kept."""
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "num_frames": seq.num_frames if num_frames is None else int(num_frames),
        "frame_rate_hz": float(seq.frame_rate_hz),
        "lidar": {"name": seq.lidar.name, "channels": int(seq.lidar.channels),
                  "vertical_fov_deg": [float(x) for x in seq.lidar.vertical_fov_deg],
                  "max_range_m": float(seq.lidar.max_range_m)},
        "cameras": {n: {"width": int(c.width), "height": int(c.height), "K": np.asarray(c.K).tolist(),
                        "camera_to_lidar": np.asarray(c.camera_to_lidar).tolist()} for n, c in seq.cameras.items()},
        "classes": [{"id": int(c.id), "name": c.name} for c in seq.classes],
        "instances": [{"id": int(i.id), "class_id": int(i.class_id), "dynamic": bool(i.dynamic)} for i in seq.instances],
        "extra": seq.extra,
    }


def save_frame(frame: Frame, folder: str | os.PathLike, camera_names: list[str]) -> Path:
    """Write one frame file atomically; returns its path."""
    path = Path(folder) / frame_filename(frame.index)
    arrays = frame_arrays(frame, camera_names)
    _atomic_write(path, lambda f: _npz_bytes(arrays, f))
    return path


def save_meta(seq: Sequence, folder: str | os.PathLike, num_frames: int | None = None) -> Path:
    path = Path(folder) / "meta.json"
    text = json.dumps(meta_dict(seq, num_frames), indent=1, allow_nan=False).encode()
    _atomic_write(path, lambda f: f.write(text))
    return path


def save_sequence(seq: Sequence, path: str | os.PathLike) -> Path:
    """Write ``seq`` to folder ``path`` (created if needed): frames first, ``meta.json`` last."""
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    names = list(seq.cameras)
    for i, frame in enumerate(seq.frames):
        if frame.index != i:
            raise ValueError(f"frames[{i}].index: expected {i}, got {frame.index}")
        save_frame(frame, folder, names)
    save_meta(seq, folder)
    return folder


def _require(d: dict, key: str, where: str):
    if key not in d:
        raise ValueError(f"{where}: missing field {key!r}")
    return d[key]


def load_meta(path: str | os.PathLike) -> dict:
    folder = Path(path)
    meta_path = folder / "meta.json"
    if not meta_path.is_file():
        raise ValueError(f"{folder}: not a sequence folder (no meta.json; an interrupted write leaves none)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{meta_path}: not valid JSON ({e})") from e
    if meta.get("format") != FORMAT_NAME:
        raise ValueError(f"{meta_path}: field 'format' is {meta.get('format')!r}, expected {FORMAT_NAME!r}")
    if meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{meta_path}: field 'version' is {meta.get('version')!r}; this reader supports "
                         f"version {FORMAT_VERSION}")
    return meta


def load_frame(folder: str | os.PathLike, index: int, camera_names: list[str]) -> Frame:
    path = Path(folder) / frame_filename(index)
    if not path.is_file():
        raise ValueError(f"{path}: frame file missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, EOFError, ValueError from a truncated member
        raise ValueError(f"{path}: unreadable frame file (truncated or corrupt: {type(e).__name__}: {e})") from e
    keys = ["lidar_to_world", "points", "point_instance", "point_semantic", "boxes"] + [
        f"{k}_{n}" for n in camera_names for k in ("image", "depth", "instance", "semantic")]
    for k in keys:
        if k not in a:
            raise ValueError(f"{path}: missing array {k!r}")
    n = len(a["points"])
    if a["points"].shape != (n, 3) or a["point_instance"].shape != (n,) or a["point_semantic"].shape != (n,):
        raise ValueError(f"{path}: field 'points'/'point_instance'/'point_semantic' shapes disagree")
    if a["lidar_to_world"].shape != (4, 4):
        raise ValueError(f"{path}: field 'lidar_to_world' must be (4, 4), got {a['lidar_to_world'].shape}")
    if a["boxes"].ndim != 2 or a["boxes"].shape[1] != 9:
        raise ValueError(f"{path}: field 'boxes' must be (M, 9), got {a['boxes'].shape}")
    return Frame(index=index, lidar_to_world=a["lidar_to_world"], points=a["points"],
                 point_instance=a["point_instance"], point_semantic=a["point_semantic"],
                 images={c: a[f"image_{c}"] for c in camera_names}, depths={c: a[f"depth_{c}"] for c in camera_names},
                 instance_maps={c: a[f"instance_{c}"] for c in camera_names},
                 semantic_maps={c: a[f"semantic_{c}"] for c in camera_names}, boxes=a["boxes"])


def load_sequence(path: str | os.PathLike, *, frames: list[int] | range | None = None) -> Sequence:
    """Read a sequence folder; equal to what ``generate_sequence`` returned for it.

    ``frames`` loads only those frame indices (``Frame.index`` keeps the file's index).
    """
    folder = Path(path)
    meta = load_meta(folder)
    where = str(folder / "meta.json")
    lid = _require(meta, "lidar", where)
    lidar = LidarInfo(str(lid["name"]), int(lid["channels"]), tuple(float(x) for x in lid["vertical_fov_deg"]),
                      float(lid["max_range_m"]))
    cameras = {}
    for name, c in _require(meta, "cameras", where).items():
        cameras[name] = CameraInfo(name, int(c["width"]), int(c["height"]), np.asarray(c["K"], np.float64),
                                   np.asarray(c["camera_to_lidar"], np.float64))
    classes = [ClassInfo(int(c["id"]), str(c["name"])) for c in _require(meta, "classes", where)]
    instances = [InstanceInfo(int(i["id"]), int(i["class_id"]), bool(i["dynamic"]))
                 for i in _require(meta, "instances", where)]
    num = int(_require(meta, "num_frames", where))
    indices = range(num) if frames is None else frames
    for i in indices:
        if not 0 <= i < num:
            raise ValueError(f"frames: index {i} outside 0..{num - 1}")
    names = list(cameras)
    return Sequence(frame_rate_hz=float(_require(meta, "frame_rate_hz", where)), lidar=lidar, cameras=cameras,
                    classes=classes, instances=instances, frames=[load_frame(folder, i, names) for i in indices],
                    extra=meta.get("extra", {}))
