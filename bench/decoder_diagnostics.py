"""Two measurements of what limits the image figures, printed as JSON.

    python bench/decoder_diagnostics.py [--checkpoint CKPT] [--sequences 3]

1. ``stride4_ceiling``: the mean IoU that *perfect* logits at the decoder's output resolution
   (stride 4 of the model image, at the side the predictor runs it at) reach after bilinear
   upsampling, on the test split's evaluated objects; the same at stride 2; and at stride 4 with
   the predictor's guided upsampling (``guided_upsampling.py``). No model involved: it bounds every
   image mIoU.
2. ``redecode``: the decoder as a refiner of its own masks. On one frame, with the true masks as
   the first carried prompt and no memory, the output is fed back as the next carried prompt on
   the *same* frame, six times. A stable refiner keeps its IoU; tracking compounds whatever is
   lost per pass. Also the mean image centroid offset (pixels, +y is down) per pass.
3. ``memory_only``: what the memory attention alone gives. The true masks of frame 0 go into the
   memory; frame 3 is decoded with no prompt at all (no click, no carried mask), attending to that
   memory (``bank``), to none (``empty``), and to a memory of frame 3's own true masks (``own``:
   the easiest retrieval there is, the same tokens at the same places); ``carry``, for scale, is the
   decoder's first pass of a tracked frame (frame 0's true masks carried, the same memory). Mean IoU of
   the raw masks (the object score not applied) and the share of objects scored present. A memory
   that tracks has ``bank`` near ``carry`` and ``own`` near 1; a new memory rule or training recipe
   (notebook 09) can be read off here.
4. ``carry_ceiling``: the mask carry alone, per warp of ``mask_carry.WARPS`` (``SAM4DConfig.carry_warp``).
   Each object's true masks on frame t-1, as the predictor stores a given mask (``mask_to_logits``), are
   carried onto frame t and brought to the camera's resolution as the predictor's output is; mean IoU
   with the true masks of frame t, per class. It bounds what a tracked frame starts from; a new carry
   rule can be read off here before any decoder sees it.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
import torch.nn.functional as F


def _area(mask: np.ndarray, size: int) -> torch.Tensor:
    return F.interpolate(torch.tensor(mask, dtype=torch.float32)[None, None], size=(size, size), mode="area")[0, 0]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser()
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--sequences", type=int, default=3)
    p.add_argument("--passes", type=int, default=6)
    a = p.parse_args(argv)
    from sam4d_lite import evaluate as E
    from sam4d_lite.metrics import iou
    from sam4d_lite.model import FrameInput

    pred = E.build_predictor(a.checkpoint, "sam4d", "cpu")
    model = pred.model.eval()
    S = pred.image_size  # the side the predictor runs the model at (test_image_size)
    seqs = [E.within_lidar_range(s, model.config.point_range)
            for s in E.load_sequences(None, "test", 20, a.sequences, progress=False)]

    ceiling, frames = {}, {}
    for stride, guided in ((4, False), (2, False), (4, True)):
        vals, small = [], []
        for s in seqs:
            for o in E.select_objects(s, "FRONT"):
                for t in range(0, len(s.frames), 4):
                    g = s.frames[t].instance_maps["FRONT"] == o.obj_id
                    if g.sum() < 20:
                        continue
                    lo = _area(_area(g, S).numpy(), S // stride)
                    if guided:  # the predictor's own upsampling, with the frame's camera image as the guide
                        key = (id(s), t)
                        if key not in frames:
                            with torch.inference_mode():
                                frames[key] = model.encode_frame(FrameInput.from_sequence(s, t), image_size=S)
                        up = model.upsample_image_logits(((lo - 0.5) * 20)[None], frames[key])[0].numpy() > 0
                    else:
                        up = F.interpolate(((lo - 0.5) * 20)[None, None], size=g.shape, mode="bilinear")[0, 0].numpy() > 0
                    vals.append(iou(up, g))
                    if g.sum() < 300:
                        small.append(iou(up, g))
        ceiling[f"stride_{stride}" + ("_guided" if guided else "")] = {
            "mean_iou": round(float(np.mean(vals)), 3), "mean_iou_under_300_px": round(float(np.mean(small)), 3),
            "n": len(vals)}

    hist = {m: np.zeros(a.passes + 1) for m in ("img", "pts")}
    dy = np.zeros(a.passes + 1)
    n = 0
    with torch.inference_mode():
        for s in seqs:
            t = min(3, len(s.frames) - 1)
            fr = s.frames[t]
            ids = [o.obj_id for o in E.select_objects(s, "FRONT")[:8]
                   if (fr.instance_maps["FRONT"] == o.obj_id).sum() > 100 and (fr.point_instance == o.obj_id).sum() > 20]
            if not ids:
                continue
            feats = model.encode_frame(FrameInput.from_sequence(s, t), image_size=S)
            h4 = feats.image.s4.shape[-1]
            gi = [fr.instance_maps["FRONT"] == i for i in ids]
            gp = [fr.point_instance == i for i in ids]
            logits = {"img": (torch.stack([_area(g, h4) for g in gi]) - 0.5) * 20,
                      "pts": (torch.stack([torch.tensor(g, dtype=torch.float32) for g in gp]) - 0.5) * 20}
            scores = {m: torch.full((len(ids),), 5.0) for m in logits}
            for k in range(a.passes + 1):
                up = F.interpolate(logits["img"][:, None], size=gi[0].shape, mode="bilinear")[:, 0].numpy() > 0
                for b in range(len(ids)):
                    hist["img"][k] += iou(up[b], gi[b])
                    hist["pts"][k] += iou(logits["pts"][b].numpy() > 0, gp[b])
                    if up[b].any():
                        dy[k] += np.nonzero(up[b])[0].mean() - np.nonzero(gi[b])[0].mean()
                if k == a.passes:
                    break
                out = model.track_step(feats, model.carry_prompts(feats, logits, scores, feats), [[] for _ in ids])
                logits, scores = dict(out.masks), dict(out.object_score)
            n += len(ids)
    memory_only = _memory_only(model, seqs, S)
    res = {"checkpoint": str(a.checkpoint or "shipped"), "stride4_ceiling": ceiling, "memory_only": memory_only,
           "carry_ceiling": _carry_ceiling(model, seqs, S),
           "redecode": {"objects": n, "image_iou_per_pass": np.round(hist["img"] / max(n, 1), 3).tolist(),
                        "lidar_iou_per_pass": np.round(hist["pts"] / max(n, 1), 3).tolist(),
                        "image_centroid_dy_px_per_pass": np.round(dy / max(n, 1), 2).tolist()}}
    print(json.dumps(res, indent=2))
    return res


def _memory_only(model, seqs, S: int, t: int = 3) -> dict:
    """Section 3 of the module docstring."""
    from sam4d_lite import evaluate as E
    from sam4d_lite.metrics import iou
    from sam4d_lite.model import FrameInput, mask_to_logits
    from sam4d_lite.prompts import ModalityPrompt, ObjectPrompt

    sums = {k: np.zeros(4) for k in ("carry", "bank", "empty", "own")}  # img IoU, pts IoU, img present, pts present
    n = 0
    with torch.inference_mode():
        for s in seqs:
            if len(s.frames) <= t:
                continue
            f0, ft = s.frames[0], s.frames[t]
            ids = [o.obj_id for o in E.select_objects(s, "FRONT")[:8]
                   if all((fr.instance_maps["FRONT"] == o.obj_id).sum() > 100 and (fr.point_instance == o.obj_id).sum() > 20
                          for fr in (f0, ft))]
            if not ids:
                continue
            feats = {k: model.encode_frame(FrameInput.from_sequence(s, k), image_size=S) for k in (0, t)}

            def truth_memory(k, fr):
                """Memory entries of the objects' true masks on frame k (a prompted frame, as the predictor stores it)."""
                given = [{"img": _area(fr.instance_maps["FRONT"] == i, S), "pts": torch.tensor(fr.point_instance == i)}
                         for i in ids]
                masks = {m: torch.stack([mask_to_logits(m, g[m], feats[k]) for g in given]) for m in ("img", "pts")}
                prompts = [ObjectPrompt({m: ModalityPrompt(mask=g[m].float()) for m in g}) for g in given]
                out = model.decode(feats[k], prompts, model.condition(feats[k], [[] for _ in ids]))
                out.object_score = {m: torch.full_like(v, 10.0) for m, v in out.object_score.items()}
                return model.encode_memory(feats[k], out, is_prompted=True, masks=masks), masks, out.object_score

            mem0, masks0, scores0 = truth_memory(0, f0)
            memt, _, _ = truth_memory(t, ft)
            carried = model.carry_prompts(feats[0], masks0, scores0, feats[t])
            runs = {"carry": (carried, [[e] for e in mem0]), "bank": ([None] * len(ids), [[e] for e in mem0]),
                    "empty": ([None] * len(ids), [[] for _ in ids]), "own": ([None] * len(ids), [[e] for e in memt])}
            for key, (prompts, memories) in runs.items():
                out = model.track_step(feats[t], prompts, memories)
                img = model.upsample_image_logits(out.masks["img"], feats[t]).numpy() > 0
                for b, i in enumerate(ids):
                    sums[key] += [iou(img[b], ft.instance_maps["FRONT"] == i),
                                  iou(out.masks["pts"][b].numpy() > 0, ft.point_instance == i),
                                  float(out.object_score["img"][b] > 0), float(out.object_score["pts"][b] > 0)]
            n += len(ids)
    names = ("image_iou", "lidar_iou", "image_present", "lidar_present")
    return {"objects": n, "frame": t,
            **{k: dict(zip(names, np.round(v / max(n, 1), 3).tolist())) for k, v in sums.items()}}


def _carry_ceiling(model, seqs, S: int) -> dict:
    """Section 4 of the module docstring."""
    from sam4d_lite import evaluate as E
    from sam4d_lite.mask_carry import WARPS
    from sam4d_lite.metrics import iou
    from sam4d_lite.model import FrameInput, mask_to_logits

    was = model.config.carry_warp
    vals = {w: {} for w in WARPS}
    try:
        with torch.inference_mode():
            for s in seqs:
                names = {c.id: c.name for c in s.classes}
                cls = {i.id: names[i.class_id] for i in s.instances}
                ids = [o.obj_id for o in E.select_objects(s, "FRONT")]
                feats = [model.encode_frame(FrameInput.from_sequence(s, t), image_size=S) for t in range(len(s.frames))]
                for t in range(1, len(s.frames)):
                    prev, cur = s.frames[t - 1], s.frames[t]
                    keep = [i for i in ids if (prev.instance_maps["FRONT"] == i).sum() >= 20
                            and (cur.instance_maps["FRONT"] == i).sum() >= 20]
                    if not keep:
                        continue
                    masks = {"img": torch.stack([mask_to_logits("img", _area(prev.instance_maps["FRONT"] == i, S), feats[t - 1])
                                                 for i in keep]),
                             "pts": torch.stack([mask_to_logits("pts", torch.tensor(prev.point_instance == i), feats[t - 1])
                                                 for i in keep])}
                    scores = {m: torch.full((len(keep),), 10.0) for m in masks}
                    for w in WARPS:
                        model.config.carry_warp = w
                        carried = model.carry_prompts(feats[t - 1], masks, scores, feats[t])
                        prob = torch.stack([c.by_modality["img"].mask for c in carried]).clamp(1e-4, 1 - 1e-4)
                        up = model.upsample_image_logits(torch.logit(prob), feats[t]).numpy() > 0
                        for b, i in enumerate(keep):
                            vals[w].setdefault(cls[i], []).append(iou(up[b], cur.instance_maps["FRONT"] == i))
    finally:
        model.config.carry_warp = was
    out = {}
    for w, per in vals.items():
        every = [v for vs in per.values() for v in vs]
        out[w] = {"mean_iou": round(float(np.mean(every)), 3) if every else None, "n": len(every),
                  **{c: round(float(np.mean(v)), 3) for c, v in sorted(per.items())}}
    return out


if __name__ == "__main__":
    main()
