"""Three measurements of what limits the figures, printed as JSON.

    python bench/decoder_diagnostics.py [--checkpoint CKPT] [--sequences 3]

1. ``stride4_ceiling``: the mean IoU that *perfect* logits at the decoder's output resolution
   (stride 4 of the model image) reach after bilinear upsampling, on the test split's evaluated
   objects; the same at stride 2; and at stride 4 with the guided upsampling of
   ``Extras(guided_upsampling=True)`` (``guided_upsampling.py``). No model involved: it bounds
   every image mIoU.
2. ``redecode``: the decoder as a refiner of its own masks. On one frame, with the true masks as
   mask prompts and no memory, the output is fed back as the next mask prompt on the *same*
   frame (as a corrective click's dense prompt is), six times. A stable refiner keeps its IoU.
   Also the mean image centroid offset (pixels, +y is down) per pass.
3. ``memory_only``: what the memory attention alone gives. Frame 3 is decoded as the predictor
   decodes a tracked frame, with no prompt at all, attending to a memory of the objects' true
   masks on frame 0 (``bank``, what tracking from a first-frame mask starts from), to no memory
   (``empty``), and to a memory of frame 3's own true masks (``own``: the easiest retrieval
   there is, the same tokens at the same places). Mean IoU of the raw masks (the object score
   not applied) and the share of objects scored present. A memory that tracks has ``bank`` well
   above ``empty`` and ``own`` near 1; a new memory rule or training recipe (notebook 09) can be
   read off here.
4. ``memory_attention``: how memory attention reads the bank of ``memory_only`` (frame 0's true
   masks) from frame 3, per layer and modality: the share of attention on the object-pointer
   tokens (a "sink": a memory read as a constant), the attention's entropy over log(S) (1 is
   uniform), and ``object_share``, the spread of the conditioned tokens across objects over their
   spread across tokens (how much of what the decoder sees differs from object to object).
5. ``dense_prompt_identity``: for the true masks of frame 3 as mask prompts, the spread across
   objects of the decoder's per-pixel / per-point embeddings over their spread across pixels /
   points: how much of a stride-16 dense embedding reaches the pixels and points. A tracked
   frame's object identity reaches the decoder the same way, through stride-16 tokens.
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
    from sam4d_lite.extras import Extras
    from sam4d_lite.metrics import iou
    from sam4d_lite.modeling.frame import FrameInput
    from sam4d_lite.predictor import SAM4DPredictor

    pred = E.build_predictor(a.checkpoint, "sam4d", "cpu")
    model = pred.model.eval()
    guided_pred = SAM4DPredictor(model, extras=Extras(guided_upsampling=True))
    S = pred.image_size
    seqs = [E.within_lidar_range(s, model.config.point_range)
            for s in E.load_sequences("test", 20, a.sequences, progress=False)]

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
                    if guided:  # the extra's upsampling, with the frame's camera image as the guide
                        key = (id(s), t)
                        if key not in frames:
                            with torch.inference_mode():
                                frames[key] = model.encode_frame(FrameInput.from_sequence(s, t), image_size=S)
                        up = guided_pred.upsample_image_logits(((lo - 0.5) * 20)[None], frames[key])[0].numpy() > 0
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
                out = model.track_step(feats, _mask_prompts(logits, scores), [[] for _ in ids])
                logits, scores = dict(out.masks), dict(out.object_score)
            n += len(ids)
    memory_only = _memory_only(pred, seqs, S)
    attention, identity = _memory_attention(pred, seqs)
    res = {"checkpoint": str(a.checkpoint or "shipped"), "stride4_ceiling": ceiling, "memory_only": memory_only,
           "memory_attention": attention, "dense_prompt_identity": identity,
           "redecode": {"objects": n, "image_iou_per_pass": np.round(hist["img"] / max(n, 1), 3).tolist(),
                        "lidar_iou_per_pass": np.round(hist["pts"] / max(n, 1), 3).tolist(),
                        "image_centroid_dy_px_per_pass": np.round(dy / max(n, 1), 2).tolist()}}
    print(json.dumps(res, indent=2))
    return res


def _mask_prompts(logits: dict, scores: dict) -> list:
    """Per object, its logits of every modality as a mask prompt (probabilities; empty where the
    object was scored absent), as the predictor hands a frame's previous logits to a correction."""
    from sam4d_lite.modeling.prompts import ModalityPrompt, ObjectPrompt

    n = len(next(iter(logits.values())))
    return [ObjectPrompt({m: ModalityPrompt(mask=torch.sigmoid(lg[b].float()) * float(scores[m][b] > 0))
                          for m, lg in logits.items()}) for b in range(n)]


def _memory_only(pred, seqs, S: int, t: int = 3) -> dict:
    """Section 3 of the module docstring."""
    from sam4d_lite import evaluate as E
    from sam4d_lite.metrics import iou
    from sam4d_lite.modeling.frame import FrameInput
    from sam4d_lite.modeling.model import mask_to_logits
    from sam4d_lite.modeling.prompts import ModalityPrompt, ObjectPrompt

    model = pred.model
    sums = {k: np.zeros(4) for k in ("bank", "empty", "own")}  # img IoU, pts IoU, img present, pts present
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
                return model.encode_memory(feats[k], out, is_prompted=True, masks=masks)

            mem0, memt = truth_memory(0, f0), truth_memory(t, ft)
            runs = {"bank": [[e] for e in mem0], "empty": [[] for _ in ids], "own": [[e] for e in memt]}
            for key, memories in runs.items():
                out = model.track_step(feats[t], [None] * len(ids), memories)  # no prompt: a tracked frame
                img = pred.upsample_image_logits(out.masks["img"], feats[t]).numpy() > 0
                for b, i in enumerate(ids):
                    sums[key] += [iou(img[b], ft.instance_maps["FRONT"] == i),
                                  iou(out.masks["pts"][b].numpy() > 0, ft.point_instance == i),
                                  float(out.object_score["img"][b] > 0), float(out.object_score["pts"][b] > 0)]
            n += len(ids)
    names = ("image_iou", "lidar_iou", "image_present", "lidar_present")
    return {"objects": n, "frame": t,
            **{k: dict(zip(names, np.round(v / max(n, 1), 3).tolist())) for k, v in sums.items()}}



def _true_mask_prompts(fr, ids, S: int) -> list:
    from sam4d_lite.modeling.prompts import ModalityPrompt, ObjectPrompt

    return [ObjectPrompt({"img": ModalityPrompt(mask=_area(fr.instance_maps["FRONT"] == i, S)),
                          "pts": ModalityPrompt(mask=torch.tensor(fr.point_instance == i, dtype=torch.float32))})
            for i in ids]


def _memory_attention(pred, seqs, t: int = 3) -> tuple[dict, dict]:
    """Measurements 4 and 5 of the module docstring, on the first sequence with two objects or more."""
    from sam4d_lite import evaluate as E
    from sam4d_lite.modeling.frame import FrameInput

    model, S = pred.model, pred.image_size
    for s in seqs:
        f0, ft = s.frames[0], s.frames[min(t, len(s.frames) - 1)]
        ids = [o.obj_id for o in E.select_objects(s, "FRONT")[:6]
               if (f0.instance_maps["FRONT"] == o.obj_id).sum() > 50 and (ft.instance_maps["FRONT"] == o.obj_id).sum() > 50]
        if len(ids) >= 2:
            break
    else:
        return {}, {}
    with torch.inference_mode():
        feats0 = model.encode_frame(FrameInput.from_sequence(s, 0), image_size=S)
        featst = model.encode_frame(FrameInput.from_sequence(s, ft.index), image_size=S)
        out0 = model.track_step(feats0, _true_mask_prompts(f0, ids, S), [[] for _ in ids])
        bank = model.encode_memory(feats0, out0, is_prompted=True)
        seen = {}
        hooks = []
        for li, layer in enumerate(model.mcma.layers):
            for m, blk in layer.items():
                def hook(module, args, kwargs, out, key=f"layer{li}_{m}"):
                    q = module.q_proj(args[0]) + kwargs["q_pos"]
                    k = module.k_proj(args[1]) + kwargs["k_pos"]
                    H = module.num_heads
                    B = max(q.shape[0], k.shape[0])
                    qh, kh = (x.expand(B, -1, -1).unflatten(-1, (H, -1)).transpose(1, 2) for x in (q, k))
                    w = (qh @ kh.transpose(-1, -2) / qh.shape[-1] ** 0.5).softmax(-1)
                    n_ptr = model.mcma.d_model // model.mcma.mem_dim  # the one entry's pointer tokens, last
                    ent = -(w * w.clamp_min(1e-12).log()).sum(-1).mean() / np.log(w.shape[-1])
                    seen[key] = {"pointer_share": round(float(w[..., -n_ptr:].sum(-1).mean()), 3),
                                 "entropy": round(float(ent), 3)}
                hooks.append(blk.mem_attn.register_forward_hook(hook, with_kwargs=True))
        cond = model.condition(featst, [[e] for e in bank])
        for h in hooks:
            h.remove()
        share = {m: round(float(c.std(0).mean() / c.std(1).mean().clamp_min(1e-12)), 4) for m, c in cond.items()}
        attention = {"objects": len(ids), "layers": seen, "object_share": share}
        identity = {}
        prompts = _true_mask_prompts(ft, ids, S)
        plain = model.condition(featst, [[] for _ in ids])
        dec = model.mask_decoder
        sparse, dense = model.prompt_encoder(prompts, featst)
        B = len(ids)
        feat = torch.cat([plain[m] + dense[m] for m in model.modalities], 1)
        pe = torch.cat([featst.pos[m].expand(B, -1, -1) for m in model.modalities], 1)
        queries = torch.cat([dec.output_tokens.expand(B, -1, -1), sparse], 1)
        _, feat = dec.transformer(feat, pe, queries)
        lengths = [featst.tokens[m].shape[1] for m in model.modalities]
        for m, part in zip(model.modalities, feat.split(lengths, dim=1)):
            emb = dec.upscale[m](part, featst)
            identity[m] = round(float(emb.std(0).mean() / emb.std(1).mean().clamp_min(1e-12)), 4)
    return attention, identity


if __name__ == "__main__":
    main()
