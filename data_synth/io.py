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


def begin_sequence_folder(path: str | os.PathLike) -> Path:
    """Make ``path`` ready for a sequence write: created if needed, its ``meta.json`` removed
    (until the new one is written last, the folder is no sequence, never a mix of two) and the
    temporaries of a write that was killed deleted."""
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "meta.json").unlink(missing_ok=True)
    for stale in folder.glob(".*.tmp"):
        stale.unlink(missing_ok=True)
    return folder


def save_sequence(seq: Sequence, path: str | os.PathLike) -> Path:
    """Write ``seq`` to folder ``path`` (created if needed): frames first, ``meta.json`` last."""
    folder = begin_sequence_folder(path)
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
    """``meta.json`` of sequence folder ``path``, checked for this reader's format and version."""
    folder = Path(path)
    meta_path = folder / "meta.json"
    if not folder.exists():
        raise ValueError(f"{folder}: no such folder (expected a sequence folder holding meta.json)")
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a folder (expected a sequence folder holding meta.json)")
    if not meta_path.is_file():
        raise ValueError(f"{folder}: not a sequence folder (no meta.json; an interrupted write leaves none)")
    try:
        meta = json.loads(meta_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{meta_path}: not valid JSON ({e})") from e
    if not isinstance(meta, dict):
        # a bad file is a ValueError, whatever is wrong in it (the readers' one contract)
        raise ValueError(f"{meta_path}: expected a JSON object, got a {type(meta).__name__}")  # noqa: TRY004
    if meta.get("format") != FORMAT_NAME:
        raise ValueError(f"{meta_path}: field 'format' is {meta.get('format')!r}, expected {FORMAT_NAME!r}")
    if meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"{meta_path}: field 'version' is {meta.get('version')!r}; this reader supports "
                         f"version {FORMAT_VERSION}")
    return meta


def _is_rigid(T: np.ndarray, atol: float = 1e-5) -> bool:
    """A finite 4x4 with an orthonormal, determinant +1 rotation block and last row ``0 0 0 1``."""
    if T.shape != (4, 4) or not np.isfinite(T).all() or not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
        return False
    R = T[:3, :3]
    return bool(np.abs(R.T @ R - np.eye(3)).max() <= atol and abs(np.linalg.det(R) - 1.0) <= atol)


def load_frame(folder: str | os.PathLike, index: int, camera_names: list[str]) -> Frame:
    """Frame ``index`` of a sequence folder, its arrays checked for presence, shape and a rigid pose."""
    path = Path(folder) / frame_filename(index)
    if not path.is_file():
        raise ValueError(f"{path}: frame file missing (a sequence folder holds one per frame of meta.json's "
                         "num_frames)")
    try:
        with np.load(path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, EOFError, ValueError from a truncated member
        raise ValueError(f"{path}: not a readable frame file (truncated or corrupt: "
                         f"{type(e).__name__}: {e})") from e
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
    if not _is_rigid(np.asarray(a["lidar_to_world"], np.float64)):
        raise ValueError(f"{path}: lidar_to_world is not a finite rigid 4x4 (rotation orthonormal with "
                         f"determinant +1, last row 0 0 0 1)")
    if a["boxes"].ndim != 2 or a["boxes"].shape[1] != 9:
        raise ValueError(f"{path}: field 'boxes' must be (M, 9), got {a['boxes'].shape}")
    return Frame(index=index, lidar_to_world=a["lidar_to_world"], points=a["points"],
                 point_instance=a["point_instance"], point_semantic=a["point_semantic"],
                 images={c: a[f"image_{c}"] for c in camera_names}, depths={c: a[f"depth_{c}"] for c in camera_names},
                 instance_maps={c: a[f"instance_{c}"] for c in camera_names},
                 semantic_maps={c: a[f"semantic_{c}"] for c in camera_names}, boxes=a["boxes"])


def _field(meta: dict, key: str, where: str, parse):
    """``parse(meta[key])``; a missing or malformed field is a ``ValueError`` naming it and ``where``."""
    value = _require(meta, key, where)
    try:
        return parse(value)
    except (AttributeError, IndexError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{where}: field {key!r} is malformed ({type(e).__name__}: {e})") from None


def _camera(name: str, c: dict) -> CameraInfo:
    K, T = np.asarray(c["K"], np.float64), np.asarray(c["camera_to_lidar"], np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise ValueError(f"camera {name!r}: K must be a finite 3x3, got shape {K.shape}")
    if not _is_rigid(T):
        raise ValueError(f"camera {name!r}: camera_to_lidar is not a finite rigid 4x4")
    return CameraInfo(name, int(c["width"]), int(c["height"]), K, T)


def _check_image_sizes(frame: Frame, cameras: dict[str, CameraInfo], path: Path) -> None:
    """Every camera array of ``frame`` at the size ``meta.json`` gives its camera."""
    for n, c in cameras.items():
        for k, arr, shape in (("image", frame.images[n], (c.height, c.width, 3)),
                              ("depth", frame.depths[n], (c.height, c.width)),
                              ("instance", frame.instance_maps[n], (c.height, c.width)),
                              ("semantic", frame.semantic_maps[n], (c.height, c.width))):
            if arr.shape != shape:
                raise ValueError(f"{path}: field '{k}_{n}' is {arr.shape}, expected {shape} (meta.json's "
                                 f"{c.width}x{c.height} camera)")


def load_sequence(path: str | os.PathLike, *, frames: list[int] | range | None = None) -> Sequence:
    """Read a sequence folder; equal to what ``generate_sequence`` returned for it.

    ``frames`` loads only those frame indices (``Frame.index`` keeps the file's index). A folder
    that does not hold this format raises a ``ValueError`` naming the file and what was expected.
    """
    folder = Path(path)
    meta = load_meta(folder)
    where = str(folder / "meta.json")
    lidar = _field(meta, "lidar", where, lambda d: LidarInfo(
        str(d["name"]), int(d["channels"]), tuple(float(x) for x in d["vertical_fov_deg"]),
        float(d["max_range_m"])))
    cameras = _field(meta, "cameras", where, lambda d: {name: _camera(name, c) for name, c in d.items()})
    classes = _field(meta, "classes", where, lambda d: [ClassInfo(int(c["id"]), str(c["name"])) for c in d])
    instances = _field(meta, "instances", where, lambda d: [
        InstanceInfo(int(i["id"]), int(i["class_id"]), bool(i["dynamic"])) for i in d])
    num = _field(meta, "num_frames", where, int)
    rate = _field(meta, "frame_rate_hz", where, float)
    indices = range(num) if frames is None else frames
    for i in indices:
        if not 0 <= i < num:
            raise ValueError(f"frames: index {i} outside 0..{num - 1}")
    names = list(cameras)
    loaded = []
    for i in indices:
        loaded.append(load_frame(folder, i, names))
        _check_image_sizes(loaded[-1], cameras, folder / frame_filename(i))
    return Sequence(frame_rate_hz=rate, lidar=lidar, cameras=cameras, classes=classes, instances=instances,
                    frames=loaded, extra=meta.get("extra", {}))
