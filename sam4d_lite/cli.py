"""The ``sam4d-lite`` command.

    sam4d-lite demo                       generate a test scene, click once on a car, propagate,
                                          print per-frame IoU, write a Rerun recording and a PNG
    sam4d-lite train ...                  = python -m sam4d_lite.train ...
    sam4d-lite evaluate ...               = python -m sam4d_lite.evaluate ...
    sam4d-lite engine ...                 = python -m sam4d_lite.engine ...
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def pick_click(instance_map: np.ndarray, inst_id: int) -> tuple[float, float]:
    """The pixel deepest inside an instance's mask (largest distance to its border): where a
    person would click, and never on an edge that the resize to the model image could blur."""
    import cv2

    m = (instance_map == inst_id).astype(np.uint8)
    dist = cv2.distanceTransform(np.pad(m, 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
    v, u = np.unravel_index(np.argmax(dist), dist.shape)
    return float(u), float(v)  # integer pixel centres (OpenCV)


def choose_car(seq, camera: str, frame_idx: int = 0, min_pixels: int = 150, min_points: int = 30) -> int:
    """The largest car seen by both the camera and the LiDAR in a frame."""
    from data_synth.classes import CAR

    fr = seq.frames[frame_idx]
    inst = fr.instance_maps[camera]
    best, best_area = None, 0
    for info in seq.instances:
        if info.class_id != CAR:
            continue
        area = int((inst == info.id).sum())
        pts = int((fr.point_instance == info.id).sum())
        if area >= min_pixels and pts >= min_points and area > best_area:
            best, best_area = info.id, area
    if best is None:
        raise RuntimeError(f"no car with >= {min_pixels} pixels and >= {min_points} LiDAR points in frame {frame_idx}")
    return best


def demo(argv: list[str]) -> int:
    import rerun as rr
    import torch

    from data_synth import SceneConfig, generate_sequence
    from data_synth.splits import split_seeds

    from .metrics import iou
    from .predictor import SAM4DPredictor
    from .viz import bev_image, log_masks, mask_annotation_context, overlay_masks, save_strip

    p = argparse.ArgumentParser(prog="sam4d-lite demo", description="One click on a car, tracked in camera and LiDAR.")
    p.add_argument("--seed", type=int, default=None, help="scene seed (default: the first test-split seed)")
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--checkpoint", default=None, help="default: the checkpoint shipped in the package")
    p.add_argument("--out", default="out/demo", help="folder for demo.png (and demo.rrd with no Rerun flag)")
    p.add_argument("--device", default="cpu")
    rr.script_add_args(p)
    a = p.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if not (a.save or a.serve or a.connect or getattr(a, "stdout", False)):
        a.save = str(out / "demo.rrd")  # headless by default: a recording to open with `rerun demo.rrd`
    seed = a.seed if a.seed is not None else split_seeds("test")[0]

    t0 = time.perf_counter()
    print(f"generating test scene seed={seed}, {a.frames} frames ...")
    seq = generate_sequence(SceneConfig(seed=seed, num_frames=a.frames))
    t_gen = time.perf_counter() - t0
    predictor = SAM4DPredictor.from_checkpoint(a.checkpoint, device=a.device)
    camera = "FRONT"
    car = choose_car(seq, camera)
    u, v = pick_click(seq.frames[0].instance_maps[camera], car)
    print(f"clicking on car instance {car} at pixel ({u:.0f}, {v:.0f}) in the {camera} image of frame 0")

    rr.script_setup(a, "sam4d_lite_demo")
    from data_synth.view import log_sequence

    log_sequence(seq)  # world, ego poses, cameras with their images, LiDAR by class, boxes
    rr.log(f"world/ego/{camera}/image/pred_mask", mask_annotation_context(rr, [car]), static=True)

    t1 = time.perf_counter()
    state = predictor.init_state(seq, camera=camera)
    predictor.add_new_points_or_box(state, frame_idx=0, obj_id=car, points=[[u, v]], labels=[1], modality="img")
    rows, tiles, labels = [], [], []
    for t, obj_ids, logits in predictor.propagate_in_video(state):
        fr = seq.frames[t]
        img_m = (logits["img"] > 0).numpy()
        pts_m = (logits["pts"] > 0).numpy()
        gt_img = fr.instance_maps[camera] == car
        gt_pts = fr.point_instance == car
        rows.append((t, iou(img_m[0], gt_img), iou(pts_m[0], gt_pts), int(gt_img.sum()), int(gt_pts.sum())))
        log_masks(rr, seq, t, camera, obj_ids, img_m, pts_m)
        if t % max(1, a.frames // 6) == 0 and len(tiles) < 12:
            tiles.append(overlay_masks(fr.images[camera], img_m, gt=gt_img[None]))
            tiles.append(bev_image(fr.points, pts_m, gt=gt_pts[None], size=fr.images[camera].shape[0]))
            labels += [f"frame {t} camera", f"frame {t} LiDAR BEV"]
    t_track = time.perf_counter() - t1
    rr.script_teardown(a)

    print(f"\n{'frame':>5} {'image IoU':>10} {'LiDAR IoU':>10} {'gt px':>7} {'gt pts':>7}")
    for t, ii, pi, npx, npt in rows:
        print(f"{t:>5} {100 * ii:>9.1f}% {100 * pi:>9.1f}% {npx:>7} {npt:>7}")
    vis = [r for r in rows if r[3] > 0]
    vis_p = [r for r in rows if r[4] > 0]
    print(f"\nmean IoU over frames where the car is visible: image {100 * np.mean([r[1] for r in vis]):.1f}%"
          f" ({len(vis)} frames), LiDAR {100 * np.mean([r[2] for r in vis_p]):.1f}% ({len(vis_p)} frames)")
    save_strip(out / "demo.png", tiles, ncols=4, labels=labels)
    print(f"generation {t_gen:.1f} s, tracking {t_track:.1f} s ({1000 * t_track / len(rows):.0f} ms/frame incl. encoders)")
    print(f"wrote {out / 'demo.png'}" + (f" and {a.save} (open with: rerun {a.save})" if a.save else ""))
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"demo": demo}
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd == "train":
        from .train import main as train_main

        train_main(rest)
        return 0
    if cmd == "engine":
        from .engine.__main__ import main as engine_main

        return engine_main(rest) or 0
    if cmd == "evaluate":
        from .evaluate import main as eval_main

        return eval_main(rest) or 0
    if cmd not in commands:
        print(f"unknown command {cmd!r}; try: sam4d-lite --help", file=sys.stderr)
        return 2
    return commands[cmd](rest)


if __name__ == "__main__":
    sys.exit(main())
