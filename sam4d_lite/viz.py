"""Pictures: mask overlays, bird's-eye views of LiDAR masks, PNG strips, and Rerun logging.

Shared by the demo, the notebooks and the evaluation so that every figure looks the same. The
Rerun side follows Rerun's own examples: a right-handed z-up world, the ego pose as a
``Transform3D``, the camera as a ``Pinhole`` under it so images and points line up, masks as
segmentation images and as coloured points, on a ``frame`` timeline.
"""

from __future__ import annotations

import numpy as np

# Distinct colours for object ids (tab10-like), as uint8 RGB.
PALETTE = np.array([
    [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
    [140, 86, 75], [227, 119, 194], [188, 189, 34], [23, 190, 207], [127, 127, 127],
], dtype=np.uint8)


def obj_color(i: int) -> np.ndarray:
    return PALETTE[i % len(PALETTE)]


def overlay_masks(image: np.ndarray, masks: np.ndarray, alpha: float = 0.5,
                  gt: np.ndarray | None = None) -> np.ndarray:
    """Image (H,W,3) uint8 with boolean masks (n,H,W) tinted per object; ``gt`` (n,H,W) outlines."""
    import cv2

    out = image.astype(np.float32).copy()
    for i, m in enumerate(masks):
        c = obj_color(i).astype(np.float32)
        out[m] = (1 - alpha) * out[m] + alpha * c
    out = out.clip(0, 255).astype(np.uint8)
    if gt is not None:
        for i, g in enumerate(gt):
            contours, _ = cv2.findContours(g.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(out, contours, -1, (255, 255, 255), 1)
    return out


def bev_image(points: np.ndarray, masks: np.ndarray | None = None, *, extent: float = 40.0, size: int = 256,
              gt: np.ndarray | None = None, background: np.ndarray | None = None) -> np.ndarray:
    """Bird's-eye view (size, size, 3) of LiDAR points (x forward = up in the picture), grey for
    unmasked points, the object colour where ``masks`` (n,N) is set, white rings where only ``gt``."""
    img = np.full((size, size, 3), 20, np.uint8)
    scale = size / (2 * extent)
    col = ((points[:, 1] * -scale) + size / 2).astype(int)  # y left -> picture left
    row = ((points[:, 0] * -scale) + size / 2).astype(int)  # x forward -> picture up
    ok = (col >= 0) & (col < size) & (row >= 0) & (row < size)
    base = np.full((len(points), 3), 110, np.uint8) if background is None else background
    img[row[ok], col[ok]] = base[ok]
    if gt is not None:
        for g in gt:
            sel = ok & g
            img[row[sel], col[sel]] = 255
    if masks is not None:
        for i, m in enumerate(masks):
            sel = ok & m
            img[row[sel], col[sel]] = obj_color(i)
    return img


def save_strip(path, tiles: list[np.ndarray], ncols: int = 6, labels: list[str] | None = None) -> None:
    """Tiles (equal-size RGB images) laid out in a grid and written as a PNG, with optional labels."""
    import cv2

    h, w = tiles[0].shape[:2]
    tiles = [cv2.resize(t, (w, h), interpolation=cv2.INTER_NEAREST) if t.shape[:2] != (h, w) else t for t in tiles]
    if labels:
        tiles = [t.copy() for t in tiles]
        font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.4
        for t, s in zip(tiles, labels):
            # White on a dark box: an outline drawn as thicker text is laid out wider than the text.
            (tw, th), base = cv2.getTextSize(s, font, scale, 1)
            cv2.rectangle(t, (0, 0), (tw + 7, th + base + 6), (0, 0, 0), -1)
            cv2.putText(t, s, (4, th + 3), font, scale, (255, 255, 255), 1, cv2.LINE_AA)
    rows = []
    for r in range(0, len(tiles), ncols):
        row = tiles[r: r + ncols]
        row += [np.zeros_like(tiles[0])] * (ncols - len(row))
        rows.append(np.concatenate(row, axis=1))
    grid = np.concatenate(rows, axis=0)
    if not cv2.imwrite(str(path), grid[..., ::-1]):
        raise OSError(f"could not write {path}")


def log_masks(rr, seq, frame_idx: int, camera: str, obj_ids: list[int], img_masks: np.ndarray | None,
              pts_masks: np.ndarray | None, prefix: str = "world") -> None:
    """Log one frame's predicted masks to Rerun: a segmentation image under the camera's pinhole
    (``data_synth.view``'s layout: ``world/ego/NAME/image``) and the masked LiDAR points, coloured
    per object (class id = object slot + 1, see ``mask_annotation_context``)."""
    fr = seq.frames[frame_idx]
    rr.set_time("frame", sequence=frame_idx)
    if img_masks is not None and len(obj_ids):
        seg = np.zeros(img_masks.shape[1:], np.uint16)
        for i, m in enumerate(img_masks):
            seg[m] = i + 1
        rr.log(f"{prefix}/ego/{camera}/image/pred_mask", rr.SegmentationImage(seg))
    if pts_masks is not None and len(obj_ids):
        any_m = pts_masks.any(0)
        colors = np.stack([obj_color(int(np.argmax(pts_masks[:, j]))) for j in np.nonzero(any_m)[0]]) if any_m.any() else None
        rr.log(f"{prefix}/ego/pred_points", rr.Points3D(fr.points[any_m], colors=colors, radii=0.08))


def mask_annotation_context(rr, obj_ids: list[int]):
    return rr.AnnotationContext([(i + 1, f"obj {oid}", tuple(int(c) for c in obj_color(i))) for i, oid in enumerate(obj_ids)])
