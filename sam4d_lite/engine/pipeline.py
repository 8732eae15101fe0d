"""The 3-step data engine end to end (paper Sec. 5.1, Fig. 4; supp. B.1), its output and its report.

    result = run_engine(sequence)                    # steps 1-3 with the noisy oracle as the VFM
    pseudo = pseudo_sequence(sequence, result)       # the same sequence, labelled by the engine
    write_output(sequence, result, "out/pseudo")     # folder format + masklets.json + stats.png
    report = evaluate_engine(sequence, result)       # every step against the truth

Only the engine's inputs are read from the sequence (images, LiDAR points, ego poses, 3D boxes,
intrinsics, the rig's point <-> pixel projections); the true labels are read by the oracle VFM
(which is the stand-in for the foundation models) and by the report, nowhere else.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from data_synth.sequence import InstanceInfo, Sequence

from .fusion import FusionConfig, FusionResult, fuse_masklets, project_masklets
from .masklets import VFM, NoisyOracle, OracleErrors, VideoMasklets, labelled_class_ids, video_masklets
from .recon4d import (
    MappingTable,
    Reconstruction4D,
    cast_rays,
    lidar_pixel_correspondences,
    pose_error,
    reconstruct_4d,
    solve_pnp,
)
from .report import label_scores, plot_statistics, self_score_quality, summarise

__all__ = ["EngineConfig", "EngineResult", "evaluate_engine", "masklets_json", "pseudo_sequence", "run_engine",
           "write_output"]

MASKLETS_FORMAT = "sam4d-lite-masklets"


@dataclass(kw_only=True)
class EngineConfig:
    """Every option of the engine.

    Arguments:
      cameras: cameras whose videos are labelled (default: all of the sequence's).
      keyframe_interval: K of step 1.
      match_iou: step 1's detection <-> masklet matching threshold.
      min_pixels: smallest object the oracle detects, in pixels.
      errors: the oracle's error rates.
      voxel_size: step 2's voxel edge, metres (0.1 in the paper).
      box_margin, ground_clearance: step 2's point-in-box rule.
      ray_tolerance: step 2's visibility tolerance, in voxels.
      pnp_frame: the frame whose correspondences give each camera's pose.
      fusion: step 3's options.
      seed: the oracle's seed.
    """

    cameras: tuple[str, ...] | None = None
    keyframe_interval: int = 5
    match_iou: float = 0.3
    min_pixels: int = 20
    errors: OracleErrors = field(default_factory=OracleErrors)
    voxel_size: float = 0.1
    box_margin: float = 0.1
    ground_clearance: float = 0.1
    ray_tolerance: float = 2.0
    pnp_frame: int = 0
    fusion: FusionConfig = field(default_factory=FusionConfig)
    seed: int = 0

    def to_dict(self) -> dict:
        return {"cameras": list(self.cameras) if self.cameras else None, "keyframe_interval": self.keyframe_interval,
                "match_iou": self.match_iou, "min_pixels": self.min_pixels, "errors": self.errors.to_dict(),
                "voxel_size": self.voxel_size, "box_margin": self.box_margin,
                "ground_clearance": self.ground_clearance, "ray_tolerance": self.ray_tolerance,
                "pnp_frame": self.pnp_frame, "fusion": self.fusion.to_dict(), "seed": self.seed}


@dataclass
class EngineResult:
    """Everything the engine made: step 1's videos, step 2's reconstruction, camera poses and
    tables, step 3's fusion, and the seconds each step took."""

    config: EngineConfig
    videos: dict[str, VideoMasklets]
    recon: Reconstruction4D
    extrinsics: dict[str, np.ndarray]
    pnp_error: dict[str, dict]
    tables: dict[str, list[MappingTable]]
    fusion: FusionResult
    timings: dict[str, float]


def run_engine(sequence: Sequence, *, config: EngineConfig | None = None, vfm: VFM | None = None,
               progress: bool = False) -> EngineResult:
    """Steps 1-3 on one sequence.

    Arguments:
      sequence: the sequence to label.
      config: the options (defaults: ``EngineConfig()``).
      vfm: the vision foundation model (default: a ``NoisyOracle`` with ``config.errors``).
      progress: show progress bars.
    """
    cfg = config or EngineConfig()
    cams = list(cfg.cameras or sequence.cameras)
    for c in cams:
        if c not in sequence.cameras:
            raise ValueError(f"config.cameras: {c!r} is not in the sequence (it has {list(sequence.cameras)})")
    if not 0 <= cfg.pnp_frame < sequence.num_frames:
        raise ValueError(f"config.pnp_frame must be in [0, {sequence.num_frames - 1}], got {cfg.pnp_frame!r}")
    if vfm is None:
        vfm = NoisyOracle(sequence, errors=cfg.errors, min_pixels=cfg.min_pixels, seed=cfg.seed)
    timings = {}
    t0 = time.perf_counter()
    videos, next_id = {}, 1
    for c in cams:  # ids unique across cameras, so step 3 can tell the videos apart
        cam = sequence.cameras[c]
        videos[c] = video_masklets(vfm, camera=c, num_frames=sequence.num_frames, image_shape=(cam.height, cam.width),
                                   keyframe_interval=cfg.keyframe_interval, match_iou=cfg.match_iou,
                                   first_id=next_id, progress=progress)
        next_id = max([next_id - 1, *videos[c].class_of]) + 1
    timings["step1_masklets_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    recon = reconstruct_4d(sequence, voxel_size=cfg.voxel_size, box_margin=cfg.box_margin,
                           ground_clearance=cfg.ground_clearance, progress=progress)
    timings["step2_reconstruction_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    extrinsics, pnp_err, tables = {}, {}, {}
    for c in cams:
        cam = sequence.cameras[c]
        xyz, uv = lidar_pixel_correspondences(sequence.frames[cfg.pnp_frame], cam, seed=cfg.seed)
        extrinsics[c] = solve_pnp(xyz, uv, cam.K, seed=cfg.seed)
        pnp_err[c] = {**pose_error(extrinsics[c], cam.camera_to_lidar), "correspondences": len(xyz)}
        frames = range(sequence.num_frames)
        if progress:
            from tqdm import tqdm

            frames = tqdm(frames, desc=f"step 2 ray casting {c}", unit="frame")
        tables[c] = [cast_rays(recon, frame=t, K=cam.K, camera_to_lidar=extrinsics[c], width=cam.width,
                               height=cam.height, camera=c, tolerance=cfg.ray_tolerance) for t in frames]
    timings["step2_pnp_raycast_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    fusion = fuse_masklets(sequence, recon, videos, tables, config=cfg.fusion, progress=progress)
    timings["step3_fusion_s"] = time.perf_counter() - t0
    timings["total_s"] = sum(timings.values())
    return EngineResult(config=cfg, videos=videos, recon=recon, extrinsics=extrinsics, pnp_error=pnp_err,
                        tables=tables, fusion=fusion, timings=timings)


def _fused_lut(result: EngineResult) -> np.ndarray:
    mx = max(result.fusion.image_to_fused, default=0)
    lut = np.zeros(mx + 1, np.int32)
    for m, f in result.fusion.image_to_fused.items():
        lut[m] = f
    return lut


def masklets_json(sequence: Sequence, result: EngineResult) -> list[dict]:
    """The ``masklets.json`` entries: id, score, volume, frames seen (image, LiDAR, either),
    cameras, class, and the mean image area (pixels per frame where it has pixels)."""
    lut = _fused_lut(result)
    area_sum: dict[int, int] = {}
    for v in result.videos.values():
        for t in range(sequence.num_frames):
            u, n = np.unique(lut[v.labels[t]], return_counts=True)
            for f, k in zip(u.tolist(), n.tolist()):
                area_sum[f] = area_sum.get(f, 0) + k
    out = []
    for m in result.fusion.masklets:
        d = m.to_json()
        d["area"] = round(area_sum.get(m.id, 0) / max(len(m.frames_img), 1), 1)
        out.append(d)
    return out


def pseudo_sequence(sequence: Sequence, result: EngineResult) -> Sequence:
    """``sequence`` with the engine's labels in place of the true ones (same format): fused masklet
    ids in every labelled camera's instance map and in the LiDAR points, their classes in the
    semantic maps, the masklets as instances, the boxes' track ids set to the masklet owning most
    of the object's voxels (0 if none), and ``extra["masklets"]``."""
    lut = _fused_lut(result)
    fused = result.fusion.by_id()
    cls = np.zeros(max(fused, default=0) + 1, np.int32)
    for f, m in fused.items():
        cls[f] = m.class_id
    recon = result.recon
    owner = result.fusion.voxel_owner
    track_to_fused = {}
    for c, tid in enumerate(recon.track_ids, start=1):
        o = owner[recon.component == c]
        o = o[o > 0]
        track_to_fused[int(tid)] = int(np.bincount(o).argmax()) if len(o) else 0
    frames = []
    for t, fr in enumerate(sequence.frames):
        inst = {c: (lut[result.videos[c].labels[t]] if c in result.videos else np.zeros_like(fr.instance_maps[c]))
                for c in sequence.cameras}
        pl = result.fusion.point_labels[t].astype(np.int32)
        boxes = np.array(fr.boxes, np.float32, copy=True).reshape(-1, 9)
        for b in boxes:
            b[0] = track_to_fused.get(int(b[0]), 0)
        frames.append(replace(fr, point_instance=pl, point_semantic=cls[pl],
                              instance_maps={c: m.astype(np.int32) for c, m in inst.items()},
                              semantic_maps={c: cls[m].astype(np.int32) for c, m in inst.items()}, boxes=boxes))
    instances = [InstanceInfo(id=m.id, class_id=m.class_id, dynamic=m.dynamic) for m in result.fusion.masklets]
    extra = {"pseudo_labels": {"engine": "sam4d_lite.engine", "config": result.config.to_dict(),
                               "source": sequence.extra}, "masklets": masklets_json(sequence, result)}
    if "name" in sequence.extra:
        extra["name"] = sequence.extra["name"]
    return replace(sequence, instances=instances, frames=frames, extra=extra)


def _atomic_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_output(sequence: Sequence, result: EngineResult, out_dir, *, report: dict | None = None) -> Path:
    """Write the pseudo-labelled sequence to ``out_dir`` (frames, ``masklets.json``, ``stats.png``,
    ``report.json`` when given, then ``meta.json`` last, every file atomically)."""
    from data_synth.io import save_frame, save_meta

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pseudo = pseudo_sequence(sequence, result)
    names = list(pseudo.cameras)
    for fr in pseudo.frames:
        save_frame(fr, out, names)
    entries = pseudo.extra["masklets"]
    doc = {"format": MASKLETS_FORMAT, "version": 1, "config": result.config.to_dict(), "masklets": entries}
    _atomic_text(out / "masklets.json", json.dumps(doc, indent=1))
    plot_statistics(entries, out / "stats.png", voxel_size=result.config.voxel_size)
    if report is not None:
        _atomic_text(out / "report.json", json.dumps(report, indent=1))
    save_meta(pseudo, out)
    return out


def evaluate_engine(sequence: Sequence, result: EngineResult) -> dict:
    """Every step against the truth (see ``report``): image masklets after step 1 (per camera),
    LiDAR labels by naive projection of the video masks, LiDAR labels after fusion (all
    masklets, and those the paper's filter keeps), how the score predicts the true IoU, the PnP
    pose errors and the timings.

    The LiDAR scores count the points a camera can see: those whose voxel is observed by some
    labelled camera on some frame (a camera-driven engine cannot label the rest, e.g. the side of
    a car the FRONT camera never sees); the other points are ignored in both truth and labels.
    ``*_all_points`` repeat the scores over every point. ``*_kept`` score the masklets that pass
    the paper's training filter (score and volume, supp. C.1), naive projection on the same
    objects (the video masklets merged into them)."""
    fcfg = result.config.fusion
    true_ids = {i.id for i in sequence.instances if i.class_id in labelled_class_ids()}
    rep: dict = {"step1_image": {}}
    for c, v in result.videos.items():
        truth = [np.asarray(f.instance_maps[c]) for f in sequence.frames]
        rep["step1_image"][c] = summarise(label_scores(truth, list(v.labels)), truth=truth, true_ids=true_ids)
    # LiDAR truth where a camera can see it: points whose voxel some camera observes on some frame
    seen = np.zeros(result.recon.num_voxels, bool)
    for tabs in result.tables.values():
        for tab in tabs:
            seen[tab.voxel_ids] = True
    observable = []
    for t, f in enumerate(sequence.frames):
        vox = result.recon.point_voxels[t]
        observable.append((vox >= 0) & seen[np.maximum(vox, 0)])
    pts_all = [np.asarray(f.point_instance) for f in sequence.frames]
    pts_truth = [np.where(o, g, 0) for o, g in zip(observable, pts_all)]
    naive_all = project_masklets(sequence, result.videos, extrinsics=result.extrinsics)
    naive = [np.where(o, p, 0) for o, p in zip(observable, naive_all)]
    fused_pred = [np.where(o, p, 0) for o, p in zip(observable, result.fusion.point_labels)]
    rep["observable_point_fraction"] = float(np.mean(np.concatenate(observable)))
    naive_scores = label_scores(pts_truth, naive)
    rep["naive_lidar"] = summarise(naive_scores, truth=pts_truth, true_ids=true_ids)
    fused_scores = label_scores(pts_truth, fused_pred)
    rep["fused_lidar"] = summarise(fused_scores, truth=pts_truth, true_ids=true_ids)
    # the masklets the paper's filter keeps, and the same objects' video masklets projected naively
    kept = [m for m in result.fusion.masklets if m.keep(min_score=fcfg.min_score, min_volume=fcfg.min_volume)]
    rep["fused_lidar_kept"] = summarise(fused_scores, truth=pts_truth, true_ids=true_ids, ids={m.id for m in kept})
    rep["naive_lidar_kept"] = summarise(naive_scores, truth=pts_truth, true_ids=true_ids,
                                        ids={i for m in kept for i in m.members})
    rep["fusion_gain_iou"] = rep["fused_lidar"]["mean_iou"] - rep["naive_lidar"]["mean_iou"]
    rep["fusion_gain_iou_kept"] = rep["fused_lidar_kept"]["mean_iou"] - rep["naive_lidar_kept"]["mean_iou"]
    rep["naive_lidar_all_points"] = summarise(label_scores(pts_all, naive_all), truth=pts_all, true_ids=true_ids)
    rep["fused_lidar_all_points"] = summarise(label_scores(pts_all, result.fusion.point_labels), truth=pts_all,
                                              true_ids=true_ids)
    fm = result.fusion.by_id()
    ids = [i for i in fused_scores if fm[i].volume > 0]
    rep["self_score"] = self_score_quality([fm[i].score for i in ids], [fused_scores[i]["iou"] for i in ids])
    rep["self_score"]["mean_score"] = float(np.mean([fm[i].score for i in ids])) if ids else 0.0
    rep["pnp"] = result.pnp_error
    rep["timings"] = dict(result.timings)
    rep["num_frames"] = sequence.num_frames
    rep["cameras"] = list(result.videos)
    return rep
