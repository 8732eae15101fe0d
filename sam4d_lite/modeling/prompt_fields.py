"""Prompt fields: clicks and boxes of either modality rasterised into both modalities.

**This is sam4d-lite's addition, not the paper's.** SAM4D encodes sparse prompts only as
positional-encoding tokens (Sec. 4.3) and starts from SAM2's pretrained weights. Trained from
scratch on a CPU budget (a few hundred steps), a decoder that must learn to localise a click
through attention alone does not get there: in our runs neither modality's masks depended on
the prompt after 200 steps. Interactive-segmentation models trained from scratch (e.g. RITM)
feed clicks as dense maps instead; we do both. Each click becomes a dense *field*, computed by
geometry in the shared 3D space that UMPE is about:

- an image click at pixel c: image pixels get ``exp(-|p - c|^2 / 2 s^2)``; LiDAR points get the
  same function of the distance between their projection into the image and c (points behind
  the camera get 0);
- a LiDAR click at x: points get ``exp(-|q - x|^2 / 2 r^2)``; image pixels get the Gaussian around
  x's projection;
- a box (image corners, or LiDAR BEV corners): 1 inside and 0 outside, carried across the same way
  (a BEV box's points, projected, span the image rectangle).

- a mask (a user's mask prompt, or the previous logits of a correction): its probabilities
  on its own modality at full resolution
  (the stride-16 dense prompt embedding alone cannot hold an object smaller than a token, which
  most of a street's objects are at 256x256); an image mask reaches the LiDAR points through
  their projection, a LiDAR mask the image cells its points project into.

Channels: positive clicks, negative clicks, boxes, masks (max over prompts of each kind). The decoder
adds a learned projection of the fields to its per-pixel / per-point embeddings and, pooled, to
the stride-16 tokens. ``SAM4DConfig(prompt_fields=False)`` gives the paper's design exactly.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from .geometry import project
from .prompts import LABEL_NEG, LABEL_POS, MODALITIES, ObjectPrompt
from .sparse import pool_to_voxels

if TYPE_CHECKING:  # pragma: no cover
    from .frame import FrameFeatures

NUM_FIELDS = 4  # positive clicks, negative clicks, boxes, masks
MASK = 3
SIGMA_PX = 8.0  # image-plane click radius, model pixels
SIGMA_M = 1.0  # 3D click radius, metres


def projected_points(frame: "FrameFeatures") -> tuple[torch.Tensor, torch.Tensor]:
    """LiDAR points projected into the model image: uv (N, 2) model pixels, camera depth z (N,)."""
    def make():
        cam = frame.camera
        uv, z = project(frame.points.double(), cam.K.double(), cam.camera_to_lidar.double())
        return uv.float(), z.float()
    return frame.cache("points_uv", make)


def _points_uv(frame: "FrameFeatures") -> tuple[torch.Tensor, torch.Tensor]:
    """LiDAR points projected into the model image: uv (N, 2), in front (N,) bool."""
    uv, z = projected_points(frame)
    return uv, z > 0.1


def _pixel_grid(frame: "FrameFeatures") -> torch.Tensor:
    """Centres (L, 2) of the stride-4 mask cells in model pixels (integer-centred pixels)."""
    def make():
        h4, w4 = frame.image.s4.shape[-2:]
        S = frame.camera.image_size
        sy, sx = S / h4, S / w4
        ys, xs = torch.meshgrid(torch.arange(h4) * sy + (sy - 1) / 2, torch.arange(w4) * sx + (sx - 1) / 2,
                                indexing="ij")
        return torch.stack([xs, ys], -1).reshape(-1, 2).to(frame.points.device)
    return frame.cache("pixel_grid", make)


def _gauss(d2: torch.Tensor, sigma: float) -> torch.Tensor:
    return torch.exp(-d2 / (2 * sigma * sigma))


def object_fields(prompt: ObjectPrompt | None, frame: "FrameFeatures", modalities) -> dict[str, torch.Tensor]:
    """One object's fields per modality: (L_img, 4) over stride-4 cells, (N, 4) over points."""
    return {m: f[0] for m, f in prompt_fields([prompt], frame, modalities).items()}


def _sparse_fields(prompt: ObjectPrompt | None, frame: "FrameFeatures", modalities) -> dict[str, torch.Tensor]:
    """One object's click and box channels (a few prompts each, one at a time); the mask channel
    is left at 0 for ``_add_mask_fields``, which does every object's mask at once."""
    has_img, has_pts = "img" in modalities, "pts" in modalities
    dev = frame.points.device
    out = {}
    if has_img:
        grid = _pixel_grid(frame)
        out["img"] = torch.zeros(grid.shape[0], NUM_FIELDS, device=dev)
    if has_pts:
        out["pts"] = torch.zeros(frame.num_points, NUM_FIELDS, device=dev)
    if prompt is None:
        return out
    cross = has_img and has_pts and frame.camera is not None
    if cross:
        puv, front = _points_uv(frame)
    for m, mp in prompt.by_modality.items():
        if mp.points is not None and len(mp.points):
            for xy, lab in zip(mp.points.to(dev).float(), mp.labels.tolist()):
                ch = 0 if lab == LABEL_POS else 1 if lab == LABEL_NEG else None
                if ch is None:
                    continue
                if m == "img":
                    if has_img:
                        out["img"][:, ch] = torch.maximum(out["img"][:, ch], _gauss(((grid - xy) ** 2).sum(1), SIGMA_PX))
                    if cross:
                        f = _gauss(((puv - xy) ** 2).sum(1), SIGMA_PX) * front
                        out["pts"][:, ch] = torch.maximum(out["pts"][:, ch], f)
                else:
                    if has_pts:
                        f = _gauss(((frame.points - xy) ** 2).sum(1), SIGMA_M)
                        out["pts"][:, ch] = torch.maximum(out["pts"][:, ch], f)
                    if cross:
                        cam = frame.camera
                        uv, z = project(xy[None].double(), cam.K.double(), cam.camera_to_lidar.double())
                        if float(z[0]) > 0.1:
                            g = _gauss(((grid - uv.float()) ** 2).sum(1), SIGMA_PX)
                            out["img"][:, ch] = torch.maximum(out["img"][:, ch], g)
        if mp.box is not None:
            box = mp.box.to(dev).float()
            lo, hi = box.min(0).values, box.max(0).values
            if m == "img":
                if has_img:
                    inside = ((grid >= lo) & (grid <= hi)).all(1).float()
                    out["img"][:, 2] = torch.maximum(out["img"][:, 2], inside)
                if cross:
                    inside = (((puv >= lo) & (puv <= hi)).all(1) & front).float()
                    out["pts"][:, 2] = torch.maximum(out["pts"][:, 2], inside)
            else:
                inside_pts = ((frame.points[:, :2] >= lo[:2]) & (frame.points[:, :2] <= hi[:2])).all(1)
                if has_pts:
                    out["pts"][:, 2] = torch.maximum(out["pts"][:, 2], inside_pts.float())
                if cross and (inside_pts & front).any():
                    sel = puv[inside_pts & front]
                    rect = ((grid >= sel.min(0).values) & (grid <= sel.max(0).values)).all(1).float()
                    out["img"][:, 2] = torch.maximum(out["img"][:, 2], rect)
    return out


def _add_mask_fields(out: dict[str, torch.Tensor], rows: list[int], m: str, masks: torch.Tensor,
                     frame: "FrameFeatures") -> None:
    """The mask prompts ``masks`` (k, ...) of modality m of objects ``rows`` into the MASK channel of
    every modality in ``out`` ({modality: (B, L, 4)}), in place."""
    has_img, has_pts = "img" in out, "pts" in out
    cross = has_img and has_pts and frame.camera is not None
    if m == "img" and not has_img:
        return  # an image mask reaches the LiDAR only through the image
    if has_img:
        h4, w4 = frame.image.s4.shape[-2:]
    if m == "img":
        if masks.shape[-2:] != (h4, w4):  # any resolution (model image, camera, stride 4) -> stride-4 cells
            mode = "area" if masks.shape[-2] > h4 else "bilinear"
            masks = torch.nn.functional.interpolate(masks[:, None], size=(h4, w4), mode=mode)[:, 0]
        cells = masks.reshape(len(rows), -1)
        if has_img:
            out["img"][rows, :, MASK] = torch.maximum(out["img"][rows, :, MASK], cells)
        if cross:
            cell, ok = point_cells(frame)
            f = torch.zeros(len(rows), frame.num_points, device=masks.device)
            f[:, ok] = cells[:, cell[ok]]
            out["pts"][rows, :, MASK] = torch.maximum(out["pts"][rows, :, MASK], f)
    else:
        if has_pts:
            out["pts"][rows, :, MASK] = torch.maximum(out["pts"][rows, :, MASK], masks)
        if cross:
            cell, ok = point_cells(frame)
            idx = cell[ok].expand(len(rows), -1)
            cells = torch.zeros(len(rows), h4 * w4, device=masks.device).scatter_reduce(1, idx, masks[:, ok], "amax")
            out["img"][rows, :, MASK] = torch.maximum(out["img"][rows, :, MASK], cells)


def point_cells(frame: "FrameFeatures") -> tuple[torch.Tensor, torch.Tensor]:
    """The stride-4 cell (flat index) each LiDAR point projects into, and whether it does."""
    def make():
        puv, front = _points_uv(frame)
        h4, w4 = frame.image.s4.shape[-2:]
        S = frame.camera.image_size
        # Integer pixel centres: cell j holds the pixels whose centre u has 4j - 0.5 <= u < 4j + 3.5.
        cu, cv = torch.floor((puv[:, 0] + 0.5) * w4 / S).long(), torch.floor((puv[:, 1] + 0.5) * h4 / S).long()
        ok = front & (cu >= 0) & (cu < w4) & (cv >= 0) & (cv < h4)
        return cv.clamp(0, h4 - 1) * w4 + cu.clamp(0, w4 - 1), ok
    return frame.cache("point_cells", make)


def prompt_fields(prompts: list[ObjectPrompt | None], frame: "FrameFeatures", modalities) -> dict[str, torch.Tensor]:
    """Fields of B objects: ``{"img": (B, L_img, 4), "pts": (B, N, 4)}`` for the modalities present.

    Clicks and boxes object by object; masks (on a tracked frame every object's carry) in one
    batch per modality and resolution."""
    per = [_sparse_fields(p, frame, modalities) for p in prompts]
    out = {m: torch.stack([f[m] for f in per]) for m in modalities}
    dev = frame.points.device
    for m in MODALITIES:
        groups: dict[tuple, list[int]] = {}
        for b, p in enumerate(prompts):
            mp = p.by_modality.get(m) if p is not None else None
            if mp is not None and mp.mask is not None:
                groups.setdefault(tuple(mp.mask.shape), []).append(b)
        for rows in groups.values():
            masks = torch.stack([prompts[b].by_modality[m].mask for b in rows]).to(dev).float()
            _add_mask_fields(out, rows, m, masks, frame)
    return out


def pool_fields_to_tokens(fields: dict[str, torch.Tensor], frame: "FrameFeatures") -> dict[str, torch.Tensor]:
    """Fields averaged onto the stride-16 tokens: (B, T_m, 3)."""
    out = {}
    for m, f in fields.items():
        if m == "img":
            h4, w4 = frame.image.s4.shape[-2:]
            B = f.shape[0]
            g = f.transpose(1, 2).reshape(B, NUM_FIELDS, h4, w4)
            out[m] = torch.nn.functional.avg_pool2d(g, 4).flatten(2).transpose(1, 2)
        else:
            lid = frame.lidar
            valid = lid.point_valid
            pooled = pool_to_voxels(f[:, valid].transpose(0, 1).contiguous(), lid.point_to_s16[valid], lid.s16.num_voxels)
            out[m] = pooled.transpose(0, 1)
    return out
