"""The exercise checker: every reference passes, an independently written correct answer passes, a
wrong answer fails for each rule of each exercise (with the hint where the checker knows the
mistake), and nothing a student writes can crash a notebook.

The correct answers below are written from the notebooks' instructions with numpy (or torch), never
by calling the library function they are graded against. Most take keyword switches that break one
rule each: a switched answer is the same code with exactly one mistake, so its failure shows that
the exercise's inputs reach that rule.
"""

import ast
import math
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch

from sam4d_lite import exercises as E
from sam4d_lite.exercises import check

ALL = sorted(E.EXERCISES)
MISTAKES = [(name, i) for name in ALL for i in range(len(E.EXERCISES[name].mistakes))]
PACKAGE = Path(E.__file__).parent


# ------------------------------------------------------------------------------- correct answers


def my_iou(pred, gt, *, both_empty=1.0):
    p, g = np.asarray(pred, bool), np.asarray(gt, bool)
    union = np.count_nonzero(p | g)
    return both_empty if union == 0 else np.count_nonzero(p & g) / union


def my_project(xyz, K, c2l, *, invert=True, divide=True, z_depth=True):
    xyz, K, c2l = np.asarray(xyz, float), np.asarray(K, float), np.asarray(c2l, float)
    R, t = c2l[:3, :3], c2l[:3, 3]
    cam = (xyz - t) @ R if invert else xyz @ R.T + t  # camera_to_lidar inverted: R^T (x - t)
    pix = cam @ K.T
    z = cam[:, 2] if z_depth else np.linalg.norm(cam, axis=1)
    return (pix[:, :2] / pix[:, 2:] if divide else pix[:, :2]), z


def my_lidar_rays(channels, elevation_deg, columns, *, top_first=True, half=0.5, clockwise=True):
    lo, hi = (math.radians(e) for e in elevation_deg)
    rays = []
    for i in range(channels):
        s = i / (channels - 1)
        el = hi + (lo - hi) * s if top_first else lo + (hi - lo) * s
        for c in range(columns):
            turn = 2 * math.pi * (c + half) / columns
            az = math.pi - turn if clockwise else -math.pi + turn
            rays.append([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    return np.array(rays)


def my_kernel_offsets(k, *, symmetric=False, z_fastest=True):
    p = (k - 1) // 2
    r = range(-(k // 2), k // 2 + 1) if symmetric else range(-p, k - p)
    if z_fastest:
        return np.array([(x, y, z) for x in r for y in r for z in r])
    return np.array([(x, y, z) for z in r for y in r for x in r])


def my_voxelize(
    xyz, voxel_size, point_range, *, index=np.floor, lo_in=True, hi_in=False, whole=False, sort=True
):
    x = np.asarray(xyz, np.float64)
    lo, hi = np.array(point_range, np.float64).T
    if whole:  # (wrong) only whole voxels: cut the range at the last voxel face below hi
        hi = lo + np.floor((hi - lo) / voxel_size) * voxel_size
    inside = ((x >= lo) if lo_in else (x > lo)) & ((x <= hi) if hi_in else (x < hi))
    inside = inside.all(1)
    idx = index((x[inside] - lo) / voxel_size).astype(np.int64)
    coords, first, inverse = np.unique(idx, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    if not sort:  # (wrong) voxels numbered in order of their first point
        order = np.argsort(first)
        coords, inverse = coords[order], np.argsort(order)[inverse]
    p2v = np.full(len(x), -1)
    p2v[inside] = inverse
    return coords, p2v


def my_submanifold_conv(coords, feats, weight, *, sign=1, z_fastest=True):
    k = round(len(weight) ** (1 / 3))
    row = {tuple(c): i for i, c in enumerate(np.asarray(coords).tolist())}
    f, w = np.asarray(feats, np.float64), np.asarray(weight, np.float64)
    out = np.zeros((len(f), w.shape[2]))
    for o, c in enumerate(np.asarray(coords)):
        for i, d in enumerate(my_kernel_offsets(k, z_fastest=z_fastest)):
            j = row.get(tuple(c + sign * d))
            if j is not None:  # a neighbour that is not occupied adds nothing
                out[o] += f[j] @ w[i]
    return out


def _frequencies(j, num_feats, temperature):
    return 2 * np.pi / temperature ** (2 * j / num_feats)


def my_sine_encoding(x, num_feats, temperature=10000.0, *, freqs=_frequencies, layout="interleaved"):
    x = np.asarray(x, np.float64)
    j = np.arange(num_feats // 2)
    with np.errstate(divide="ignore", invalid="ignore"):  # the precedence bug divides by j = 0
        a = x[..., None] * freqs(j, num_feats, temperature)  # (..., k, num_feats / 2)
        s, c = np.sin(a), np.cos(a)
    if layout == "sines then cosines":
        enc = np.concatenate([s, c], -1)
    else:
        enc = np.stack([s, c], -1)  # (..., k, num_feats / 2, 2): sin f0, cos f0, sin f1, ...
        if layout == "axes mixed":
            enc = np.swapaxes(enc, -3, -2)
    return enc.reshape(*x.shape[:-1], -1)


def my_lift(uv, depth, K, c2l, *, use_depth=True, z_depth=True, invert=False):
    uv, d = np.asarray(uv, float), np.asarray(depth, float)
    K, c2l = np.asarray(K, float), np.asarray(c2l, float)
    rays = np.linalg.solve(K, np.stack([uv[:, 0], uv[:, 1], np.ones(len(uv))])).T  # z = 1
    if not z_depth:
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    cam = rays * (d[:, None] if use_depth else 1.0)
    T = np.linalg.inv(c2l) if invert else c2l
    return cam @ T[:3, :3].T + T[:3, 3]


def my_relative_pose(L_t, L_src):
    R, t = L_t[:3, :3], L_t[:3, 3]
    world_to_t = np.eye(4)
    world_to_t[:3, :3], world_to_t[:3, 3] = R.T, -R.T @ t
    return world_to_t @ L_src


def my_align_memory(xyz, T):
    x, T = np.asarray(xyz, np.float64), np.asarray(T, np.float64)
    return x @ T[:3, :3].T + T[:3, 3]


def my_ego_sources(uv, depth, K, c2l, T_prev_from_t, *, own_depth=True, invert=False):
    X = my_lift(uv, depth if own_depth else np.ones(len(depth)), K, c2l)
    T = np.asarray(T_prev_from_t, float)
    if invert:
        T = np.linalg.inv(T)
    return my_project(X @ T[:3, :3].T + T[:3, 3], K, c2l)[0]


def my_model_pixels(uv, sx, sy, *, centres=True, swap=False):
    if swap:
        sx, sy = sy, sx
    h = 0.5 if centres else 0.0  # pixel u covers [u - 0.5, u + 0.5]
    return torch.stack([(uv[:, 0] + h) * sx - h, (uv[:, 1] + h) * sy - h], 1)


def my_mask_points(
    mask,
    points,
    K,
    c2l,
    *,
    min_z=0.1,
    min_points=3,
    near=lambda z: np.quantile(z, 0.1),
    window=(0.5, 4.0),
    pixel=lambda uv: np.floor(uv + 0.5),
    clamp=False,
):
    mask = np.asarray(mask, bool)
    H, W = mask.shape
    uv, z = my_project(np.asarray(points), K, c2l)
    u, v = pixel(uv).astype(np.int64).T
    if clamp:  # (wrong) points off the image moved onto its border
        u, v = u.clip(0, W - 1), v.clip(0, H - 1)
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (z > min_z)
    inside = np.zeros(len(z), bool)
    inside[ok] = mask[v[ok], u[ok]]
    if inside.sum() < min_points:
        return points[:0]
    z_near = near(z[inside])
    keep = inside & (z >= z_near - window[0]) & (z <= z_near + window[1])
    return points[torch.from_numpy(keep)]


def my_box_mean(x, radius, *, pad=None):
    a = np.asarray(x, np.float64)
    r = radius
    if pad is not None:  # (wrong) the image padded, every window full
        a = np.pad(a, ((0, 0), (r, r), (r, r)), mode=pad)
    out = np.empty_like(a)
    for i in range(a.shape[1]):
        for j in range(a.shape[2]):
            out[:, i, j] = a[:, max(0, i - r) : i + r + 1, max(0, j - r) : j + r + 1].mean((1, 2))
    return out if pad is None else out[:, r:-r, r:-r]


def _sigmoid(x):
    return 1 / (1 + np.exp(-np.asarray(x, np.float64)))


def my_focal_loss(logits, target, *, alpha=0.25, gamma=2.0, mean=True):
    x, t = np.asarray(logits, np.float64), np.asarray(target, np.float64)
    p = _sigmoid(x)
    ce = np.maximum(x, 0) - x * t + np.log1p(np.exp(-np.abs(x)))  # BCE with logits, stable
    p_t = p * t + (1 - p) * (1 - t)
    alpha_t = 1.0 if alpha is None else alpha * t + (1 - alpha) * (1 - t)
    loss = alpha_t * (1 - p_t) ** gamma * ce
    return loss.mean(-1) if mean else loss.sum(-1)


def my_dice_loss(logits, target, *, smooth=1.0, sigmoid=True, squares=False):
    p = _sigmoid(logits) if sigmoid else np.asarray(logits, np.float64)
    t = np.asarray(target, np.float64)
    denominator = (p**2).sum(-1) + (t**2).sum(-1) if squares else p.sum(-1) + t.sum(-1)
    return 1 - (2 * (p * t).sum(-1) + smooth) / (denominator + smooth)


def _neighbour_differs(m, dy, dx, outside=None):
    """Where m differs from its neighbour (y + dy, x + dx); a neighbour off the image does not count,
    or (``outside`` given) counts as that value."""
    H, W = m.shape
    frame = np.zeros((H + 2, W + 2), bool)
    there = frame.copy()
    frame[1:-1, 1:-1], there[1:-1, 1:-1] = m, True
    nb = frame[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
    exists = there[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]
    differs = exists & (m != nb)
    if outside is not None:
        differs |= ~exists & (m != outside)
    return differs


def my_boundary_map(mask, *, neighbours=((0, 1), (1, 0), (1, 1)), outside=None):
    m = np.asarray(mask, bool)
    b = np.zeros_like(m)
    for dy, dx in neighbours:  # right, bottom, bottom-right
        b |= _neighbour_differs(m, dy, dx, outside)
    return b


def _grow(b, r, disk=True):
    """b dilated by every offset within r pixels (a disk), or (not ``disk``) within the square."""
    H, W = b.shape
    padded = np.pad(b, r)
    out = np.zeros_like(b)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if not disk or dy * dy + dx * dx <= r * r:
                out |= padded[r + dy : r + dy + H, r + dx : r + dx + W]
    return out


def my_boundary_f(
    pred,
    gt,
    *,
    tolerance=lambda diagonal: math.ceil(0.008 * diagonal),
    disk=True,
    both_empty=1.0,
    harmonic=True,
):
    pb, gb = my_boundary_map(pred), my_boundary_map(gt)
    if not pb.any() and not gb.any():
        return both_empty
    if not pb.any() or not gb.any():
        return 0.0
    r = tolerance(math.hypot(*pb.shape))
    precision = (pb & _grow(gb, r, disk)).sum() / pb.sum()
    recall = (gb & _grow(pb, r, disk)).sum() / gb.sum()
    if not harmonic:
        return (precision + recall) / 2
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def my_memory_select(
    prompted,
    unprompted,
    frame_idx,
    max_unprompted=4,
    max_prompted=2,
    keep=16,
    reverse=False,
    *,
    self_is_memory=False,
    later_first=False,
    first_step=1,
    reach=None,
):
    t = frame_idx
    candidates = [f for f in prompted if self_is_memory or f != t]
    chosen = sorted(candidates, key=lambda f: (abs(f - t), -f if later_first else f))[:max_prompted]
    step = 1 if reverse else -1
    walk = []
    for distance in range(first_step, (keep if reach is None else reach(keep)) + 1):
        if len(walk) == max_unprompted:
            break
        if t + step * distance in unprompted:
            walk.append(t + step * distance)
    return chosen + walk


def my_vote_rate(voxel_ids, in_mask, num_voxels, *, unseen=0.0, divide=True, over_all=False):
    rate = np.full(num_voxels, unseen)
    for v in range(num_voxels):
        seen = voxel_ids == v
        if seen.any():
            mapped = np.count_nonzero(in_mask[seen])
            rate[v] = mapped if not divide else mapped / (len(voxel_ids) if over_all else seen.sum())
    return rate


SOLUTIONS = {
    "iou": my_iou,
    "project": my_project,
    "lidar_rays": my_lidar_rays,
    "kernel_offsets": my_kernel_offsets,
    "voxelize": my_voxelize,
    "submanifold_conv": my_submanifold_conv,
    "sine_encoding": my_sine_encoding,
    "lift": my_lift,
    "relative_pose": my_relative_pose,
    "align_memory": my_align_memory,
    "ego_sources": my_ego_sources,
    "model_pixels": my_model_pixels,
    "mask_points": my_mask_points,
    "box_mean": my_box_mean,
    "focal_loss": my_focal_loss,
    "dice_loss": my_dice_loss,
    "boundary_map": my_boundary_map,
    "boundary_f": my_boundary_f,
    "memory_select": my_memory_select,
    "vote_rate": my_vote_rate,
}

# ------------------------------------------------------------------------------- wrong answers

# (exercise, the rule broken, the wrong answer, a piece of the hint the checker must give or None)
# fmt: off
WRONG = [
    ("iou", "both empty gives 1", partial(my_iou, both_empty=0.0), "defined as 1"),
    ("iou", "divide by the union", lambda p, g: np.sum(p & g) / max(1, np.sum(g)), "that is the recall"),
    ("iou", "the union, not the sum of sizes",
     lambda p, g: np.sum(p & g) / max(1, np.sum(p) + np.sum(g)), None),
    ("project", "invert camera_to_lidar", partial(my_project, invert=False), "use its inverse"),
    ("project", "divide by z", partial(my_project, divide=False), None),
    ("project", "z is the z-depth", partial(my_project, z_depth=False), "not its distance"),
    ("lidar_rays", "top beam first", partial(my_lidar_rays, top_first=False), "from the top beam"),
    ("lidar_rays", "column centres", partial(my_lidar_rays, half=0.0), "the column's centre"),
    ("lidar_rays", "azimuth turns clockwise", partial(my_lidar_rays, clockwise=False), None),
    ("kernel_offsets", "even kernels", partial(my_kernel_offsets, symmetric=True), "not symmetric"),
    ("kernel_offsets", "z fastest", partial(my_kernel_offsets, z_fastest=False), "x slowest, z fastest"),
    ("voxelize", "floor", partial(my_voxelize, index=np.round), "not round"),
    ("voxelize", "hi is outside", partial(my_voxelize, hi_in=True), "exactly at hi is outside"),
    ("voxelize", "lo is inside", partial(my_voxelize, lo_in=False), "exactly at lo is inside"),
    ("voxelize", "a partial last voxel", partial(my_voxelize, whole=True), "the last voxel reaches past hi"),
    ("voxelize", "lexicographic order", partial(my_voxelize, sort=False), None),
    ("submanifold_conv", "o + d", partial(my_submanifold_conv, sign=-1), "not o - d"),
    ("submanifold_conv", "offset order",
     partial(my_submanifold_conv, z_fastest=False), "x slowest, z fastest"),
    ("sine_encoding", "the exponent's parentheses",
     partial(my_sine_encoding, freqs=lambda j, n, T: 2 * np.pi / (T**2 * j / n)), "precedence bug"),
    ("sine_encoding", "interleaved", partial(my_sine_encoding, layout="sines then cosines"), "interleave"),
    ("sine_encoding", "each axis contiguous", partial(my_sine_encoding, layout="axes mixed"), "contiguous"),
    ("sine_encoding", "2 pi",
     partial(my_sine_encoding, freqs=lambda j, n, T: 1 / T ** (2 * j / n)), "one period"),
    ("sine_encoding", "the temperature argument",
     lambda x, n, temperature=1e4: my_sine_encoding(x, n), None),
    ("lift", "times the depth", partial(my_lift, use_depth=False), "multiply by the depth"),
    ("lift", "camera_to_lidar as given", partial(my_lift, invert=True), "do not invert it"),
    ("lift", "z-depth, not range", partial(my_lift, z_depth=False), "not the distance along the ray"),
    ("relative_pose", "direction", lambda Lt, Ls: my_relative_pose(Ls, Lt), "inverted"),
    ("relative_pose", "order", lambda Lt, Ls: Ls @ np.linalg.inv(Lt), "order: first L_src"),
    ("relative_pose", "a rigid inverse", lambda Lt, Ls: Lt.T @ Ls, None),
    ("align_memory", "direction", lambda x, T: my_align_memory(x, np.linalg.inv(T)), "applied inverted"),
    ("align_memory", "R, not R^T",
     lambda x, T: np.asarray(x, float) @ np.asarray(T)[:3, :3] + np.asarray(T)[:3, 3], "not R^T"),
    ("align_memory", "the translation", lambda x, T: np.asarray(x, float) @ np.asarray(T)[:3, :3].T,
     "translation T[:3, 3] is missing"),
    ("ego_sources", "ego-motion as given", partial(my_ego_sources, invert=True), "applied inverted"),
    ("ego_sources", "each pixel's own depth", partial(my_ego_sources, own_depth=False), "its own depth"),
    ("ego_sources", "the ego-motion",
     lambda uv, d, K, c2l, T: my_ego_sources(uv, d, K, c2l, np.eye(4)), None),
    ("model_pixels", "pixel centres", partial(my_model_pixels, centres=False), "pixel centres sit"),
    ("model_pixels", "sx for u, sy for v", partial(my_model_pixels, swap=True), "u (the column, x)"),
    ("mask_points", "the depth window", partial(my_mask_points, window=(np.inf, np.inf)), "the wall behind"),
    ("mask_points", "behind the camera", partial(my_mask_points, min_z=-np.inf), "points behind the camera"),
    ("mask_points", "z > 0.1, not z > 0", partial(my_mask_points, min_z=0.0), "not z > 0"),
    ("mask_points", "fewer than 3 points", partial(my_mask_points, min_points=0), "fewer than 3 points"),
    ("mask_points", "the 0.1 quantile", partial(my_mask_points, near=np.min), "not their minimum"),
    ("mask_points", "the 0.1 quantile, not the median", partial(my_mask_points, near=np.median), None),
    ("mask_points", "0.5 m in front", partial(my_mask_points, window=(0.0, 4.0)), None),
    ("mask_points", "4 m behind", partial(my_mask_points, window=(0.5, 3.0)), None),
    ("mask_points", "nearest pixel", partial(my_mask_points, pixel=np.floor), "nearest pixel"),
    ("mask_points", "the image's bounds", partial(my_mask_points, clamp=True), None),
    ("box_mean", "clipped windows", partial(my_box_mean, pad="constant"), "divide by how many it holds"),
    ("box_mean", "no padding", partial(my_box_mean, pad="edge"), "replicate padding"),
    ("box_mean", "2r + 1 pixels", lambda x, r: my_box_mean(x, r - 1), None),
    ("focal_loss", "alpha", partial(my_focal_loss, alpha=None), "alpha weighting is missing"),
    ("focal_loss", "alpha on positives", partial(my_focal_loss, alpha=0.75), "alpha_t is swapped"),
    ("focal_loss", "gamma 2", partial(my_focal_loss, gamma=1.0), None),
    ("focal_loss", "a mean", partial(my_focal_loss, mean=False), None),
    ("dice_loss", "the smoothing 1", partial(my_dice_loss, smooth=0.0), "add 1 to the numerator"),
    ("dice_loss", "the sigmoid", partial(my_dice_loss, sigmoid=False), "not the logits"),
    ("dice_loss", "plain sums", partial(my_dice_loss, squares=True), None),
    ("dice_loss", "per row",
     lambda lo, t: np.full(len(lo), my_dice_loss(lo.reshape(1, -1), t.reshape(1, -1))[0]), None),
    ("boundary_map", "the diagonal",
     partial(my_boundary_map, neighbours=((0, 1), (1, 0))), "(diagonal) neighbour"),
    ("boundary_map", "the border",
     partial(my_boundary_map, outside=False), "only neighbours inside the image"),
    ("boundary_map", "bottom-right, not bottom-left",
     partial(my_boundary_map, neighbours=((0, 1), (1, 0), (1, -1))), None),
    ("boundary_map", "right and bottom, not left and top",
     partial(my_boundary_map, neighbours=((0, -1), (-1, 0), (-1, -1))), None),
    ("boundary_f", "a tolerance",
     partial(my_boundary_f, tolerance=lambda diagonal: 0), "without a tolerance"),
    ("boundary_f", "ceil(0.008 x diagonal)",
     partial(my_boundary_f, tolerance=lambda diagonal: 1), "not a fixed 1 px"),
    ("boundary_f", "rounded up", partial(my_boundary_f, tolerance=lambda diagonal: round(0.008 * diagonal)),
     "ceil(0.008 x diagonal)"),  # 0 px on the first image: the hint without a tolerance
    ("boundary_f", "a disk", partial(my_boundary_f, disk=False), "not a square"),
    ("boundary_f", "both empty gives 1", partial(my_boundary_f, both_empty=0.0), "F = 1"),
    ("boundary_f", "2PR / (P + R)", partial(my_boundary_f, harmonic=False), None),
    ("memory_select", "keep frames away",
     partial(my_memory_select, reach=lambda keep: 10**6), "not looked at"),
    ("memory_select", "at most keep, inclusive",
     partial(my_memory_select, reach=lambda keep: keep - 1), None),
    ("memory_select", "not frame_idx itself",
     partial(my_memory_select, self_is_memory=True), "its own prompted entry"),
    ("memory_select", "ties: the earlier frame", partial(my_memory_select, later_first=True), None),
    ("memory_select", "the walk starts one frame away",
     partial(my_memory_select, first_step=0), "one frame away"),
    ("memory_select", "prompted frames are not unprompted",
     lambda p, u, t, **kw: my_memory_select(p, sorted(p + u), t, **kw), None),
    ("memory_select", "forward when reverse",
     lambda p, u, t, **kw: my_memory_select(p, u, t, **{**kw, "reverse": False}), None),
    ("vote_rate", "divide by the observations",
     partial(my_vote_rate, divide=False), "divide the mapped count"),
    ("vote_rate", "per voxel", partial(my_vote_rate, over_all=True), "not by all n"),
    ("vote_rate", "0 where never observed", partial(my_vote_rate, unseen=np.nan), "not 0 / 0 = NaN"),
]
# fmt: on


# ------------------------------------------------------------------------------- the registry


def test_the_notebooks_exercises_are_registered():
    expected = {
        "iou",
        "project",
        "lidar_rays",
        "kernel_offsets",
        "voxelize",
        "submanifold_conv",
        "sine_encoding",
        "lift",
        "relative_pose",
        "align_memory",
        "ego_sources",
        "mask_points",
        "model_pixels",
        "box_mean",
        "vote_rate",
        "focal_loss",
        "dice_loss",
        "boundary_map",
        "boundary_f",
        "memory_select",
    }
    assert expected <= set(E.EXERCISES)


def test_each_exercise_is_set_in_its_notebook():
    notebooks = Path(__file__).resolve().parents[1] / "notebooks"
    for name, ex in E.EXERCISES.items():
        assert ex.notebook, f"exercise {name} names no notebook"
        path = notebooks / f"{ex.notebook}.py"
        assert path.is_file(), f"exercise {name}: no notebook {path.name}"
        assert f'check("{name}"' in path.read_text(), f"exercise {name} is not checked in {path.name}"


def test_each_exercise_is_registered_by_its_notebooks_module():
    for name, ex in E.EXERCISES.items():
        module = ex.make_inputs.__module__.rsplit(".", 1)[-1]
        assert module.startswith(f"nb{ex.notebook[:2]}_"), f"exercise {name} is registered in {module}"


def test_no_function_of_the_checker_is_longer_than_80_lines():
    for path in sorted(PACKAGE.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                assert length <= 80, f"{path.name}: {node.name} has {length} lines"


def test_vote_rate_is_registered_by_the_data_engine_module():
    from sam4d_lite.engine import fusion

    assert "vote_rate" not in E.RESERVED
    ex = E.EXERCISES["vote_rate"]
    assert ex.reference is fusion.vote_rate and ex.notebook == "06_data_engine"


@pytest.fixture
def registry():
    """The registry as it is; restored after the test."""
    saved = dict(E.EXERCISES), dict(E.RESERVED)
    yield
    E.EXERCISES.clear()
    E.EXERCISES.update(saved[0])
    E.RESERVED.clear()
    E.RESERVED.update(saved[1])


def _mean_exercise(name):
    return E.Exercise(
        name,
        reference=lambda v: float(np.mean(v)),
        make_inputs=lambda rng, t: ((rng.random(5) < 0.5,), {}),
        summary="mean of votes",
    )


def test_a_reserved_name_is_not_done_yet_until_it_is_registered(registry, capsys):
    E.RESERVED["mean_vote"] = "notebooks/99_future.py"
    r = check("mean_vote", lambda v: 0.0)
    assert not r and not r.done
    assert "no reference registered yet (reserved for notebooks/99_future.py)" in capsys.readouterr().out
    E.register(_mean_exercise("mean_vote"))  # a reserved name is free to take
    assert "mean_vote" not in E.RESERVED
    assert check("mean_vote", lambda v: float(np.mean(v)), quiet=True)
    assert not check("mean_vote", lambda v: float(np.sum(v)), quiet=True)


def test_registering_a_taken_name_is_an_error_unless_replacing(registry):
    iou = E.EXERCISES["iou"]
    with pytest.raises(ValueError, match="'iou' is already registered"):
        E.register(_mean_exercise("iou"))
    assert E.EXERCISES["iou"] is iou
    replacement = E.register(_mean_exercise("iou"), replace=True)
    assert E.EXERCISES["iou"] is replacement


def test_unknown_names_are_an_error():
    with pytest.raises(KeyError):
        check("no_such_exercise", lambda: None)


# ------------------------------------------------------------------------------- grading


@pytest.mark.parametrize("name", ALL)
def test_the_reference_passes(name):
    r = check(name, E.EXERCISES[name].reference, quiet=True)
    assert r and r.done and "passed" in r.message


def test_every_exercise_has_an_independent_solution_and_wrong_answers():
    assert set(SOLUTIONS) == set(E.EXERCISES)
    assert {name for name, *_ in WRONG} == set(E.EXERCISES)


@pytest.mark.parametrize("name", sorted(SOLUTIONS))
def test_an_independently_written_solution_passes(name):
    r = check(name, SOLUTIONS[name], quiet=True)
    assert r, r.message


@pytest.mark.parametrize("name,rule,wrong,hint", WRONG, ids=[f"{n}: {rule}" for n, rule, *_ in WRONG])
def test_breaking_a_rule_fails(name, rule, wrong, hint):
    r = check(name, wrong, quiet=True)
    assert not r and r.done, f"a {name} that breaks '{rule}' passed"
    assert "FAILED" in r.message and "on the input" in r.message
    if hint is not None:
        assert "hint:" in r.message and hint in r.message, r.message


@pytest.mark.parametrize("name,i", MISTAKES)
def test_known_mistakes_fail_with_their_hint(name, i):
    wrong, explanation = E.EXERCISES[name].mistakes[i]
    r = check(name, wrong, quiet=True)
    assert not r and r.done
    assert "FAILED" in r.message and "on the input" in r.message
    assert f"hint: {explanation}" in r.message


def test_the_sam4d_sine_frequency_bug_is_named():
    def sam4d_public_code(x, num_feats, temperature=10000.0):
        dim_t = torch.arange(num_feats, dtype=torch.float32)
        dim_t = temperature**2 * (dim_t // 2) / num_feats  # the precedence bug
        pos = x[..., None] * 2 * math.pi / dim_t
        return torch.stack((pos[..., 0::2].sin(), pos[..., 1::2].cos()), -1).flatten(-3)

    r = check("sine_encoding", sam4d_public_code, quiet=True)
    assert not r
    assert "precedence" in r.message and "expected" in r.message and "got" in r.message
    assert "NaN" in r.message  # j = 0 divides by zero


def test_an_inverted_ego_motion_is_named():
    r = check("align_memory", lambda xyz, T: (xyz.double() - T[:3, 3]) @ T[:3, :3], quiet=True)
    assert not r and "inverted" in r.message
    r = check("relative_pose", lambda Lt, Ls: np.linalg.inv(Ls) @ Lt, quiet=True)
    assert not r and "inverted" in r.message


def test_a_boundary_f_without_tolerance_is_named_on_the_first_input():
    r = check("boundary_f", partial(my_boundary_f, tolerance=lambda diagonal: 0), quiet=True)
    assert not r and "tolerance" in r.message and "expected 1, got" in r.message
    assert "input 1 of" in r.message


# ------------------------------------------------------------------------------- never crashing


def test_a_stub_is_not_done_yet_and_does_not_raise(capsys):
    def stub(*args, **kwargs):
        raise NotImplementedError

    r = check("lift", stub)
    assert not r and not r.done
    assert "exercise lift: not done yet" in capsys.readouterr().out


def test_a_crash_is_reported_not_raised():
    r = check("iou", lambda pred, gt: 1 / 0, quiet=True)
    assert not r and r.done and "ZeroDivisionError" in r.message and "pred =" in r.message


def test_messages_name_shapes_values_and_missing_returns():
    r = check("sine_encoding", lambda x, n, temperature=1e4: torch.zeros(*x.shape[:-1], n // 2), quiet=True)
    assert "shape (3, 2), expected (3, 4)" in r.message
    r = check("dice_loss", lambda lo, t: torch.zeros(lo.shape[:-1]), quiet=True)
    assert "expected" in r.message and "got 0" in r.message and "logits =" in r.message
    r = check("iou", lambda pred, gt: None, quiet=True)
    assert "forget to `return`" in r.message
    r = check("project", lambda x, K, T: x[:, :2], quiet=True)
    assert "tuple of 2" in r.message


def test_other_array_types_and_dtypes_are_accepted():
    assert check("kernel_offsets", lambda k: my_kernel_offsets(k).astype(np.float32), quiet=True)
    assert check("iou", lambda p, g: torch.tensor(my_iou(p, g)), quiet=True)
    assert check("memory_select", lambda *a, **k: tuple(my_memory_select(*a, **k)), quiet=True)


def test_the_student_cannot_change_the_reference_inputs():
    def mutating(x, num_feats, temperature=10000.0):
        out = my_sine_encoding(x, num_feats, temperature)
        x.zero_()
        return out

    assert check("sine_encoding", mutating, quiet=True)
