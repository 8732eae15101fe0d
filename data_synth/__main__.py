"""Command line: ``python -m data_synth generate|view|snapshot``.

    python -m data_synth generate --seed 3 --frames 20 --out out/seq3 --cameras all
    python -m data_synth generate --split train --out data/train --shard 0/4   # DIR/seed_XXXX
    python -m data_synth view out/seq3 --save out/seq3.rrd
    python -m data_synth snapshot --seed 3 --out docs/synth_frame.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from .config import PRESETS, SceneConfig
from .generate import SceneBuilder
from .io import begin_sequence_folder, save_frame, save_meta
from .sensors import BEAM_MODELS
from .sequence import CAMERA_NAMES
from .splits import SPLITS, get_split


def parse_cameras(text: str) -> tuple[str, ...]:
    """``front``, ``all`` or a comma-separated list of camera names."""
    if text.lower() == "front":
        return ("FRONT",)
    if text.lower() == "all":
        return CAMERA_NAMES
    names = tuple(t.strip().upper() for t in text.split(",") if t.strip())
    for n in names:
        if n not in CAMERA_NAMES:
            raise ValueError(f"--cameras: unknown camera {n!r}; use front, all or names from {list(CAMERA_NAMES)}")
    return names


def parse_seeds(text: str) -> list[int]:
    """``1,2,5`` or ``10-19`` (inclusive) or a mix."""
    seeds: list[int] = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            seeds += list(range(int(a), int(b) + 1))
        elif part.strip():
            seeds.append(int(part))
    return seeds


def parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard: expected i/n such as 0/4, got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--shard: need 0 <= i < n, got {text!r}")
    return i, n


def write_sequence(cfg: SceneConfig, out: Path, bar: tqdm) -> None:
    """Generate and write frame by frame (memory stays one frame), meta.json last."""
    builder = SceneBuilder(cfg)
    seq = builder.empty_sequence()
    begin_sequence_folder(out)
    names = list(seq.cameras)
    for i in range(cfg.num_frames):
        frame = builder.frame(i)
        save_frame(frame, out, names)
        bar.update(1)
    save_meta(seq, out, num_frames=cfg.num_frames)


def cmd_generate(args) -> int:
    cameras = parse_cameras(args.cameras)
    if args.split:
        split = get_split(args.split)
        seeds, preset = list(split.seeds), args.preset or split.preset
        frames = split.num_frames if args.frames is None else args.frames
    else:
        seeds = parse_seeds(args.seeds) if args.seeds else [args.seed if args.seed is not None else 0]
        preset, frames = args.preset or "default", 20 if args.frames is None else args.frames
    overrides = dict(num_frames=frames, cameras=cameras)
    if args.lidar:
        overrides["lidar"] = args.lidar
    if args.size:
        try:
            w, h = (int(x) for x in args.size.lower().split("x"))
        except ValueError:
            raise ValueError(f"--size: expected WxH such as 256x256, got {args.size!r}") from None
        overrides.update(image_width=w, image_height=h)
    many = len(seeds) > 1 or args.split is not None
    i, n = parse_shard(args.shard) if args.shard else (0, 1)
    seeds = seeds[i::n]
    configs = [SceneConfig.from_preset(preset, seed=s, **overrides).validate() for s in seeds]
    out = Path(args.out)
    jobs = []
    for cfg in configs:
        folder = out / f"seed_{cfg.seed:04d}" if many else out
        if folder.exists() and not folder.is_dir():
            raise ValueError(f"--out: {folder} is a file, expected a folder (or a path to create one)")
        if (folder / "meta.json").exists() and not args.overwrite:
            continue  # complete already (meta.json is written last): resume a killed shard
        jobs.append((cfg, folder))
    with tqdm(total=sum(c.num_frames for c, _ in jobs), unit="frame", disable=args.quiet) as bar:
        for cfg, folder in jobs:
            bar.set_description(f"seed {cfg.seed}")
            write_sequence(cfg, folder, bar)
    print(f"wrote {len(jobs)} sequence(s) under {out} ({len(configs) - len(jobs)} already complete)")
    return 0


def cmd_view(args) -> int:
    import rerun as rr

    from .io import load_sequence
    from .view import log_sequence

    seq = load_sequence(args.dir)
    rr.script_setup(args, "data_synth_view")
    rr.log("description", rr.TextDocument(f"# {args.dir}\n{seq.num_frames} frames, cameras {list(seq.cameras)}, "
                                          f"LiDAR {seq.lidar.name}, {len(seq.instances)} instances.\n"
                                          "LiDAR points and semantic maps are coloured by class; boxes carry track ids.",
                                          media_type=rr.MediaType.MARKDOWN), static=True)
    log_sequence(seq, frames=range(min(seq.num_frames, args.max_frames)) if args.max_frames else None)
    rr.script_teardown(args)
    return 0


def cmd_snapshot(args) -> int:
    from .generate import generate_sequence
    from .io import load_sequence
    from .snapshot import save_snapshot

    if args.dir:
        seq = load_sequence(args.dir, frames=[args.frame])
        idx = 0
    else:
        cfg = SceneConfig.from_preset(args.preset, seed=args.seed, num_frames=args.frame + 1,
                                      cameras=parse_cameras(args.cameras))
        seq, idx = generate_sequence(cfg), args.frame
    print(save_snapshot(seq, args.out, frame_index=idx))
    return 0


def build_parser() -> argparse.ArgumentParser:
    import rerun as rr

    p = argparse.ArgumentParser(prog="python -m data_synth", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="generate sequences to folders")
    src = g.add_mutually_exclusive_group()
    src.add_argument("--seed", type=int, help="one sequence, written to --out itself")
    src.add_argument("--seeds", help="several, e.g. 1,2,5 or 10-19: written to OUT/seed_XXXX")
    src.add_argument("--split", choices=sorted(SPLITS), help="a named split: OUT/seed_XXXX")
    g.add_argument("--frames", type=int, help="frames per sequence (default 20, or the split's)")
    g.add_argument("--out", required=True)
    g.add_argument("--cameras", default="front", help="front | all | comma-separated names")
    g.add_argument("--lidar", choices=sorted(BEAM_MODELS), help="beam model (default: the preset's)")
    g.add_argument("--preset", choices=sorted(PRESETS), help="default, or the split's preset")
    g.add_argument("--size", help="image WxH, e.g. 256x256 (default: the preset's)")
    g.add_argument("--shard", help="i/n: take every n-th sequence starting at i")
    g.add_argument("--overwrite", action="store_true", help="regenerate complete sequences too")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.set_defaults(func=cmd_generate)

    v = sub.add_parser("view", help="log a sequence folder to Rerun")
    v.add_argument("dir")
    v.add_argument("--max-frames", type=int, default=0, help="log only the first N frames (0: all)")
    rr.script_add_args(v)
    v.set_defaults(func=cmd_view)

    s = sub.add_parser("snapshot", help="a PNG of one frame: all images and a LiDAR bird's-eye view")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--preset", choices=sorted(PRESETS), default="default")
    s.add_argument("--cameras", default="all")
    s.add_argument("--frame", type=int, default=0)
    s.add_argument("--dir", help="take the frame from this sequence folder instead of generating")
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_snapshot)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run a subcommand; bad input (a ``ValueError`` or ``OSError`` naming the argument or file)
    is one line on stderr and exit code 2, argparse's code for a usage error."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as e:
        print(f"{parser.prog} {args.cmd}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
