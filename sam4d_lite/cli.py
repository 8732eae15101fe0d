"""The ``sam4d-lite`` command.

    sam4d-lite demo                       generate a test scene, give a car's mask on frame 0,
                                          propagate, print per-frame IoU, write a Rerun recording
                                          and a PNG
    sam4d-lite train ...                  = python -m sam4d_lite.train ...
    sam4d-lite evaluate ...               = python -m sam4d_lite.evaluate ...
    sam4d-lite engine ...                 = python -m sam4d_lite.engine ...
    sam4d-lite annotate DIR               viser app on a sequence folder: click in LiDAR or image,
                                          propagate, correct, export labels (sam4d_lite.apps)
    sam4d-lite scene DIR                  meshcat view: street, ego trajectory, boxes, one LiDAR frame
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from .utils import one_line_errors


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


def _require_both_modalities(predictor, checkpoint: str | None, why: str) -> None:
    """A ``ValueError`` naming ``checkpoint`` unless its model handles the camera and the LiDAR."""
    if set(predictor.modalities) != {"img", "pts"}:
        raise ValueError(f"--checkpoint {checkpoint or '(the shipped one)'}: a model of modalities "
                         f"{list(predictor.modalities)}, expected both 'img' and 'pts' ({why})")


def demo(argv: list[str]) -> int:
    import rerun as rr
    import torch

    from data_synth import SceneConfig, generate_sequence
    from data_synth.splits import split_seeds

    from .metrics import iou
    from .predictor import SAM4DPredictor
    from .viz import bev_image, log_masks, mask_annotation_context, overlay_masks, save_strip

    p = argparse.ArgumentParser(prog="sam4d-lite demo", description="A car's mask on frame 0, tracked in camera and LiDAR.")
    p.add_argument("--seed", type=int, default=None, help="scene seed (default: the first test-split seed)")
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--checkpoint", default=None, help="default: the checkpoint shipped in the package")
    p.add_argument("--out", default="out/demo", help="folder for demo.png (and demo.rrd with no Rerun flag)")
    p.add_argument("--device", default="cpu")
    rr.script_add_args(p)
    a = p.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    out = Path(a.out)
    if not (a.save or a.serve or a.connect or getattr(a, "stdout", False)):
        a.save = str(out / "demo.rrd")  # headless by default: a recording to open with `rerun demo.rrd`
    seed = a.seed if a.seed is not None else split_seeds("test")[0]

    with one_line_errors(p.prog):  # the inputs are checked before anything is written
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out: {out} is a file, expected a folder (or a path to create one)")
        predictor = SAM4DPredictor.from_checkpoint(a.checkpoint, device=a.device)
        _require_both_modalities(predictor, a.checkpoint, "the demo tracks the car in the camera and the LiDAR")
        t0 = time.perf_counter()
        print(f"generating test scene seed={seed}, {a.frames} frames ...")
        seq = generate_sequence(SceneConfig(seed=seed, num_frames=a.frames))
        t_gen = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    camera = "FRONT"
    car = choose_car(seq, camera)
    # The car's mask on frame 0, as an annotator gives it (the semi-supervised protocol of Table 2):
    # the shipped model segments from a mask prompt, not yet from a click (README, Results).
    first = seq.frames[0].instance_maps[camera] == car
    print(f"giving the mask of car instance {car} ({int(first.sum())} px) in the {camera} image of frame 0")

    rr.script_setup(a, "sam4d_lite_demo")
    from data_synth.view import log_sequence

    log_sequence(seq)  # world, ego poses, cameras with their images, LiDAR by class, boxes
    rr.log(f"world/ego/{camera}/image/pred_mask", mask_annotation_context(rr, [car]), static=True)

    t1 = time.perf_counter()
    state = predictor.init_state(seq, camera=camera)
    predictor.add_new_mask(state, frame_idx=0, obj_id=car, mask=first, modality="img")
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


def _serve_until_interrupted(stop, banner: list[str], on_line=None) -> int:
    """Print ``banner`` and keep a server running until Ctrl+C (then ``stop()``); ``on_line(text)``
    gets each line typed on stdin."""
    import signal

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    # Ctrl+C and SIGTERM both stop the server, even where the parent ignored SIGINT (a process
    # started in the background inherits SIG_IGN, and Python then installs no handler of its own).
    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)
    try:
        for text in banner:  # inside the try: a Ctrl+C right after the address still stops cleanly
            print(text, flush=True)
        if on_line is not None:
            for line in sys.stdin:  # EOF (no terminal) falls through to the plain wait
                on_line(line.strip())
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        print("stopping")
    finally:
        stop()
    return 0


def _loopback_note(host: str) -> str:
    return "" if host in ("127.0.0.1", "localhost", "::1") else f" (listening on {host}: reachable from other machines)"


def _start_server(parser: argparse.ArgumentParser, seq_dir: str, start):
    """Check DIR, then ``start()`` the app, which reads its inputs before its server starts; bad
    input exits with one line ``PROG: error: ...`` and code 2."""
    from .apps import check_sequence_dir

    with one_line_errors(parser.prog):
        try:
            check_sequence_dir(seq_dir, "DIR")
        except ValueError as e:
            raise ValueError(f"argument {e}") from None
        return start()


def annotate(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="sam4d-lite annotate",
                                description="Click-to-prompt annotation of a sequence folder in the browser (viser).")
    p.add_argument("dir", metavar="DIR", help="a sequence folder (python -m data_synth generate --out DIR)")
    p.add_argument("--camera", default="FRONT", help="the camera to prompt and label")
    p.add_argument("--checkpoint", default=None, help="default: the checkpoint shipped in the package")
    p.add_argument("--device", default="cpu")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default: this machine only)")
    p.add_argument("--port", type=int, default=8080, help="port (the next free one if taken)")
    p.add_argument("--out", default=None, help="the export button's default folder (default: DIR_labels)")
    a = p.parse_args(argv)
    from .apps.annotator import serve_annotator

    def start():
        from .predictor import SAM4DPredictor

        predictor = SAM4DPredictor.from_checkpoint(a.checkpoint, device=a.device)
        _require_both_modalities(predictor, a.checkpoint, "the annotator labels the camera and the LiDAR")
        return serve_annotator(a.dir, host=a.host, port=a.port, camera=a.camera, predictor=predictor,
                               export_dir=a.out)

    app = _start_server(p, a.dir, start)
    banner = f"sam4d-lite annotate: open {app.url} (Ctrl+C to stop){_loopback_note(a.host)}"
    return _serve_until_interrupted(app.stop, [banner])


def scene(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="sam4d-lite scene",
                                description="The scene of a sequence folder in meshcat: static geometry, ego "
                                            "trajectory, 3D boxes and the LiDAR of one frame.")
    p.add_argument("dir", metavar="DIR", help="a sequence folder")
    p.add_argument("--frame", type=int, default=0, help="the frame whose LiDAR and boxes are shown")
    p.add_argument("--static", default="auto", choices=("auto", "mesh", "points", "none"),
                   help="static geometry: the generator's mesh (auto: when it can be rebuilt) or accumulated LiDAR")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default: this machine only)")
    p.add_argument("--port", type=int, default=7000, help="web server port")
    a = p.parse_args(argv)
    from .apps.scene_viewer import serve_scene

    viewer = _start_server(p, a.dir, lambda: serve_scene(a.dir, frame=a.frame, host=a.host, port=a.port,
                                                          static=a.static))

    def on_line(text: str) -> None:
        if not text:
            return
        try:
            viewer.show_frame(int(text))
        except ValueError as e:
            print(e if text.strip("-").isdigit() else f"not a frame number: {text!r}", flush=True)

    banner = [f"sam4d-lite scene: open {viewer.url} (Ctrl+C to stop){_loopback_note(a.host)}",
              f"type a frame number (0-{viewer.sequence.num_frames - 1}) and Enter to show its LiDAR and boxes"]
    rc = _serve_until_interrupted(viewer.stop, banner, on_line)
    # pyzmq terminates its global context at interpreter exit and waits there for every socket,
    # including the bridge thread's if a Ctrl+C cut a request short: leave without that wait.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"demo": demo, "annotate": annotate, "scene": scene}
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
