"""``python -m sam4d_lite.engine --data DIR --out DIR2``: pseudo-label sequences with the 3-step data engine.

DIR is one sequence folder or a folder of them; each is written to DIR2 (or DIR2/NAME) in the same
format, plus ``masklets.json`` (per masklet: id, score, volume, frames seen), ``stats.png`` (the
statistics of supp. Fig. A2) and ``report.json`` (every step against the truth; ``--no-report``
skips it). The report's headline numbers are printed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..utils import one_line_errors
from .fusion import FusionConfig
from .masklets import ModelVFM, NoisyOracle, OracleErrors
from .pipeline import EngineConfig, evaluate_engine, run_engine, write_output


def _folders(data: Path) -> list[Path]:
    """``--data``: the sequence folder itself, or the sequence folders inside it."""
    if (data / "meta.json").is_file():
        return [data]
    if not data.exists():
        raise ValueError(f"--data: {data}: no such folder (expected a sequence folder or a folder of them)")
    subs = sorted(p for p in data.iterdir() if (p / "meta.json").is_file()) if data.is_dir() else []
    if not subs:
        raise ValueError(f"--data: {data} is neither a sequence folder nor a folder of them (no meta.json)")
    return subs


def _check_inputs(folders: list[Path], cfg: EngineConfig, out: Path, predictor, checkpoint: str) -> dict:
    """Every input read and checked before the first output is written: each sequence whole (its
    ``meta.json`` and frames), the cameras asked for, the model's modalities and the output path.
    Returns ``{folder: sequence}`` for a single folder (read once), else an empty dict."""
    from data_synth import load_sequence

    if out.exists() and not out.is_dir():
        raise ValueError(f"--out: {out} is a file, expected a folder (or a path to create one)")
    if predictor is not None and "img" not in predictor.modalities:
        raise ValueError(f"--checkpoint {checkpoint}: a model of modalities {list(predictor.modalities)}; "
                         "--vfm model needs one with the camera ('img')")
    for folder in folders:
        seq = load_sequence(folder)
        missing = [c for c in cfg.cameras or () if c not in seq.cameras]
        if missing:
            raise ValueError(f"--cameras: {missing} not in {folder} (it has {list(seq.cameras)})")
    return {folders[0]: seq} if len(folders) == 1 else {}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m sam4d_lite.engine", description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a sequence folder or a folder of them")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--cameras", default=None, help="comma-separated cameras (default: all of each sequence)")
    ap.add_argument("--vfm", choices=("oracle", "model"), default="oracle",
                    help="the noisy oracle, or the kit's camera model prompted by the oracle's boxes")
    ap.add_argument("--checkpoint", default=None, help="checkpoint of --vfm model (default: the shipped one)")
    ap.add_argument("--keyframe-interval", type=int, default=5)
    ap.add_argument("--voxel-size", type=float, default=0.1)
    ap.add_argument("--error-scale", type=float, default=1.0, help="the oracle's error rates times this (0 = truth)")
    ap.add_argument("--min-vote-rate", type=float, default=FusionConfig.min_vote_rate)
    ap.add_argument("--merge-threshold", type=float, default=FusionConfig.merge_threshold)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-report", action="store_true", help="do not score against the truth")
    a = ap.parse_args(argv)
    with one_line_errors(ap.prog):
        _run(a)


def _run(a: argparse.Namespace) -> None:
    """Label every sequence of ``--data`` into ``--out`` and print the report's headline numbers."""
    import torch

    from data_synth import load_sequence

    torch.set_num_threads(max(1, torch.get_num_threads()))
    cfg = EngineConfig(cameras=tuple(a.cameras.split(",")) if a.cameras else None,
                       keyframe_interval=a.keyframe_interval, voxel_size=a.voxel_size,
                       errors=OracleErrors().scaled(a.error_scale), seed=a.seed,
                       fusion=FusionConfig(min_vote_rate=a.min_vote_rate, merge_threshold=a.merge_threshold))
    folders = _folders(Path(a.data))
    predictor = None
    if a.vfm == "model":
        from ..predictor import SAM4DPredictor

        predictor = SAM4DPredictor.from_checkpoint(a.checkpoint)
    loaded = _check_inputs(folders, cfg, Path(a.out), predictor, a.checkpoint or "(the shipped one)")
    for folder in folders:
        seq = loaded.pop(folder, None) or load_sequence(folder)
        vfm = None
        if predictor is not None:
            oracle = NoisyOracle(seq, errors=cfg.errors, min_pixels=cfg.min_pixels, seed=cfg.seed)
            vfm = ModelVFM(predictor, seq, detector=oracle)
        result = run_engine(seq, config=cfg, vfm=vfm, progress=True)
        report = None if a.no_report else evaluate_engine(seq, result)
        out = Path(a.out) if len(folders) == 1 else Path(a.out) / folder.name
        write_output(seq, result, out, report=report)
        n = len(result.fusion.masklets)
        print(f"{folder} -> {out}: {n} masklets, {seq.num_frames / result.timings['total_s']:.1f} frames/s")
        if report is not None:
            head = {k: round(report[k]["mean_iou"], 3) for k in ("naive_lidar", "fused_lidar", "naive_lidar_kept",
                                                                 "fused_lidar_kept")}
            head["step1_image"] = {c: round(v["mean_iou"], 3) for c, v in report["step1_image"].items()}
            head["mean_score"] = round(report["self_score"]["mean_score"], 3)
            print(json.dumps(head))


if __name__ == "__main__":
    main(sys.argv[1:])
