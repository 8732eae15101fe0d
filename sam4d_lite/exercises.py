"""The notebooks' exercise checker: grade a student's function against the library's own code.

    from sam4d_lite.exercises import check
    def my_sine_encoding(x, num_feats, temperature=10000.0): ...
    check("sine_encoding", my_sine_encoding)      # prints what passed or what is wrong

Every exercise in ``notebooks/`` asks for a function that the library already has (the answer is
the library: ``sam4d_lite.modeling.umpe.sine_encoding``, ``sam4d_lite.modeling.mcma.align_memory``,
``sam4d_lite.metrics.boundary_f`` ...). ``check`` calls the student's function and the reference on
the same random inputs (the first one small enough to read) and compares the outputs: first
their structure and shapes, then their values to a tolerance. A failure names the first wrong
entry, the input that produced it, the expected and the received numbers, and, when the answer
matches a known mistake (the SAM4D public code's sine-frequency precedence bug, an ego-motion
transform applied inverted, a boundary F without its tolerance ...), says which one.

``check`` never raises for the student's sake: a stub that raises ``NotImplementedError`` prints
``exercise NAME: not done yet`` and a crashing answer prints the error, so a notebook always runs
to its end. It returns a ``CheckResult`` that is truthy when the answer passed.

The registry ``EXERCISES`` maps a name to an ``Exercise``: the reference function, a generator of
random inputs and the tolerance. ``register`` adds one (the data-engine notebook registers
``vote_rate``, reserved below).
"""

from __future__ import annotations

import copy
import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

__all__ = ["EXERCISES", "RESERVED", "CheckResult", "Exercise", "check", "register"]

Inputs = tuple[tuple, dict]  # (args, kwargs)


@dataclass
class Exercise:
    """One gradable exercise.

    Arguments:
      name: the name ``check`` is called with.
      reference: the library's answer; called with the generated inputs.
      make_inputs: ``(rng, trial) -> (args, kwargs)``; trial 0 should be small enough to print.
      summary: one line: what the function computes and its signature.
      notebook: where the exercise is set.
      rtol, atol: value tolerance (``np.isclose``); integer and boolean outputs compare exactly.
      mistakes: known wrong answers ``(function, explanation)``; when the student's output equals
        one of them, the explanation is added to the failure message.
      trials: random inputs tried (the first failure stops).
    """

    name: str
    reference: Callable
    make_inputs: Callable[[np.random.Generator, int], Inputs]
    summary: str
    notebook: str = ""
    rtol: float = 1e-5
    atol: float = 1e-6
    mistakes: tuple[tuple[Callable, str], ...] = ()
    trials: int = 6


@dataclass
class CheckResult:
    """What ``check`` found. ``bool(result)`` is ``passed``; ``done`` is False for a stub."""

    name: str
    passed: bool
    done: bool
    message: str = ""
    details: dict = field(default_factory=dict)

    def __bool__(self) -> bool:
        return self.passed


EXERCISES: dict[str, Exercise] = {}

# Names kept for exercises whose reference lives in a part written elsewhere; ``register`` fills them.
RESERVED: dict[str, str] = {
    # ------------------------------------------------------------------ vote_rate (notebook 06)
    # The data-engine notebook (notebooks/06_data_engine.py) grades the fusion step's vote rate
    # against the reference in sam4d_lite/engine/fusion.py. Register it here when that file lands:
    #     register(Exercise("vote_rate", reference=fusion.<vote rate function>,
    #                       make_inputs=<random inputs>, summary="...", notebook="06_data_engine"))
    "vote_rate": "notebooks/06_data_engine.py (reference: sam4d_lite/engine/fusion.py)",
}


def register(exercise: Exercise, *, replace: bool = False) -> Exercise:
    """Add ``exercise`` to the registry (a reserved name is free to take; others need ``replace``)."""
    if exercise.name in EXERCISES and not replace:
        raise ValueError(f"exercise {exercise.name!r} is already registered (pass replace=True to override)")
    EXERCISES[exercise.name] = exercise
    RESERVED.pop(exercise.name, None)
    return exercise


# ---------------------------------------------------------------------------------- comparing


def _to_numpy(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return x


def _is_array(x: Any) -> bool:
    return isinstance(x, (np.ndarray, torch.Tensor))


def _fmt_num(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    v = float(v)
    return "nan" if math.isnan(v) else f"{v:.6g}"


def _fmt_array(a: np.ndarray, max_size: int = 24) -> str:
    if a.size <= max_size:
        return np.array2string(a, precision=4, separator=", ", suppress_small=True).replace("\n", "")
    return f"array of shape {a.shape}, dtype {a.dtype}"


def _describe(x: Any) -> str:
    x = _to_numpy(x)
    if isinstance(x, np.ndarray):
        return f"{type(x).__name__} {x.dtype} {x.shape}"
    if isinstance(x, (tuple, list)):
        return f"{type(x).__name__} of {len(x)}: (" + ", ".join(_describe(v) for v in x) + ")"
    return type(x).__name__


def _compare(expected: Any, got: Any, rtol: float, atol: float, path: str = "output") -> dict | None:
    """None when ``got`` matches ``expected``; else a dict describing the first difference."""
    if isinstance(expected, (tuple, list)):
        if not isinstance(got, (tuple, list)):
            return {
                "path": path,
                "why": f"{path} should be a {type(expected).__name__} of {len(expected)} values "
                f"({_describe(expected)}), got {_describe(got)}",
            }
        if len(got) != len(expected):
            return {"path": path, "why": f"{path} should hold {len(expected)} values, got {len(got)}"}
        for i, (e, g) in enumerate(zip(expected, got)):
            d = _compare(e, g, rtol, atol, f"{path}[{i}]")
            if d is not None:
                return d
        return None
    if got is None:
        return {"path": path, "why": f"{path} is None: did you forget to `return` the result?"}
    e = np.asarray(_to_numpy(expected))
    try:
        g = np.asarray(_to_numpy(got))
    except Exception:  # noqa: BLE001 - anything not array-like
        return {"path": path, "why": f"{path} should be {_describe(expected)}, got {type(got).__name__}"}
    if g.dtype == object or g.dtype.kind not in "biuf":
        return {
            "path": path,
            "why": f"{path} should hold numbers ({_describe(expected)}), got {_describe(got)}",
        }
    if e.shape != g.shape:
        why = f"{path} has shape {g.shape}, expected {e.shape}"
        if e.ndim == 1 and e.size <= 24 and g.ndim == 1 and g.size <= 24:
            why += f": expected {_fmt_array(e)}, got {_fmt_array(g)}"
        return {"path": path, "why": why, "kind": "shape"}
    exact = e.dtype.kind in "biu"
    ef, gf = e.astype(np.float64), g.astype(np.float64)
    if exact:
        bad = ef != gf
    else:
        bad = ~np.isclose(gf, ef, rtol=rtol, atol=atol, equal_nan=True)
    if not bad.any():
        return None
    idx = tuple(int(i) for i in np.argwhere(bad)[0]) if bad.ndim else ()
    err = np.abs(gf - ef)
    finite = np.isfinite(err)
    max_err = float(err[finite].max()) if finite.any() else float("nan")
    where = f" at index {idx}" if idx else ""
    n_bad, n = int(bad.sum()), int(bad.size)
    why = f"{path}{where}: expected {_fmt_num(e[idx])}, got {_fmt_num(g[idx])}" + (
        f" ({n_bad} of {n} values differ, largest difference {max_err:.3g})" if n > 1 else ""
    )
    if np.isnan(gf).any() and not np.isnan(ef).any():
        why += "; your output contains NaN"
    if e.ndim == 1 and e.size <= 24:
        why += f"\n    expected {_fmt_array(e)}\n    got      {_fmt_array(g)}"
    return {"path": path, "why": why, "index": idx, "kind": "value"}


def _argument_names(fn: Callable, n: int) -> list[str]:
    try:
        params = [
            p.name
            for p in inspect.signature(fn).parameters.values()
            if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)
        ]
    except (TypeError, ValueError):
        params = []
    return (params + [f"arg{i}" for i in range(len(params), n)])[:n]


def _describe_inputs(ex: Exercise, args: tuple, kwargs: dict, index: tuple = ()) -> str:
    names = _argument_names(ex.reference, len(args))
    lines = []
    for name, a in [*zip(names, args), *kwargs.items()]:
        a = _to_numpy(a)
        if (
            isinstance(a, np.ndarray)
            and a.dtype == bool
            and a.ndim == 2
            and a.shape[0] <= 16
            and a.shape[1] <= 40
        ):
            art = "\n".join("      " + "".join("#" if v else "." for v in row) for row in a)
            lines.append(f"    {name} = (H, W) = {a.shape}, # = True\n{art}")
        elif isinstance(a, np.ndarray):
            s = _fmt_array(a)
            if a.size > 24 and index and a.ndim >= 1 and index[0] < a.shape[0]:
                s += f"; {name}[{index[0]}] = {_fmt_array(np.asarray(a[index[0]]), 48)}"
            lines.append(f"    {name} = {s}")
        elif isinstance(a, (float, np.floating)):
            lines.append(f"    {name} = {float(a):.6g}")
        else:
            lines.append(f"    {name} = {a!r}")
    return "\n".join(lines)


def _matches(a: Any, b: Any, ex: Exercise) -> bool:
    return _compare(a, b, ex.rtol, ex.atol) is None


# ---------------------------------------------------------------------------------- checking


def check(
    name: str, fn: Callable, *, trials: int | None = None, seed: int = 0, quiet: bool = False
) -> CheckResult:
    """Grade ``fn`` against exercise ``name``'s reference on random inputs; print and return the result.

    Arguments:
      name: a key of ``EXERCISES``.
      fn: the student's function, called like the reference.
      trials: how many random inputs (default: the exercise's).
      seed: seed of the input generator (the same inputs every run).
      quiet: do not print.
    """

    def done(result: CheckResult) -> CheckResult:
        if not quiet:
            print(result.message)
        return result

    if name not in EXERCISES:
        if name in RESERVED:
            return done(
                CheckResult(
                    name,
                    False,
                    False,
                    f"exercise {name}: no reference registered yet (reserved for {RESERVED[name]})",
                )
            )
        raise KeyError(f"no exercise named {name!r}; known: {sorted(EXERCISES)}")
    ex = EXERCISES[name]
    rng = np.random.default_rng(seed)
    n = trials or ex.trials
    for trial in range(n):
        args, kwargs = ex.make_inputs(rng, trial)
        expected = ex.reference(*copy.deepcopy(args), **copy.deepcopy(kwargs))
        try:
            got = fn(*copy.deepcopy(args), **copy.deepcopy(kwargs))
        except NotImplementedError:
            return done(CheckResult(name, False, False, f"exercise {name}: not done yet ({ex.summary})"))
        except Exception as exc:  # noqa: BLE001 - report any crash of the student's code
            msg = (
                f"exercise {name}: FAILED, your function raised {type(exc).__name__}: {exc}\n"
                f"  on the input\n{_describe_inputs(ex, args, kwargs)}"
            )
            return done(CheckResult(name, False, True, msg, {"trial": trial, "error": exc}))
        diff = _compare(expected, got, ex.rtol, ex.atol)
        if diff is None:
            continue
        msg = [
            f"exercise {name}: FAILED on input {trial + 1} of {n}",
            f"  {diff['why']}",
            "  on the input",
            _describe_inputs(ex, args, kwargs, diff.get("index", ())),
        ]
        for wrong, explanation in ex.mistakes:
            try:
                if _matches(wrong(*copy.deepcopy(args), **copy.deepcopy(kwargs)), got, ex):
                    msg.append(f"  hint: {explanation}")
                    break
            except Exception:  # noqa: BLE001, S112 - a mistake that does not apply to this input
                continue
        return done(CheckResult(name, False, True, "\n".join(msg), {"trial": trial, **diff}))
    return done(
        CheckResult(name, True, True, f"exercise {name}: passed ({n} random inputs match the library)")
    )


# ---------------------------------------------------------------------------------- input helpers


def _rotation(rng: np.random.Generator, full: bool = True) -> np.ndarray:
    """A random rotation (any axis when ``full``, else about z with a little tilt)."""
    if full:
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
    a = rng.uniform(-np.pi, np.pi)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pose(rng: np.random.Generator, scale: float = 20.0, full: bool = True) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rotation(rng, full)
    T[:3, 3] = rng.uniform(-scale, scale, 3)
    return T


def _intrinsics(rng: np.random.Generator, W: int = 256, H: int = 192) -> np.ndarray:
    f = rng.uniform(150, 400)
    return np.array(
        [[f, 0, (W - 1) / 2 + rng.uniform(-5, 5)], [0, f * rng.uniform(0.95, 1.05), (H - 1) / 2], [0, 0, 1]]
    )


def _camera_to_lidar(rng: np.random.Generator) -> np.ndarray:
    """A forward-looking camera (OpenCV axes) at a random yaw on a roof."""
    yaw = rng.uniform(-np.pi, np.pi)
    forward = np.array([np.cos(yaw), np.sin(yaw), rng.uniform(-0.1, 0.1)])
    forward /= np.linalg.norm(forward)
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.cross(forward, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, forward], 1)
    T[:3, 3] = [rng.uniform(-1, 2), rng.uniform(-1, 1), rng.uniform(-0.3, 0.0)]
    return T


def _masks(
    rng: np.random.Generator, shape: tuple[int, ...], kind: str = "blobs"
) -> tuple[np.ndarray, np.ndarray]:
    """A true mask and an imperfect prediction of it: a shifted, grown or shrunk rectangle pair."""
    if len(shape) == 1:
        gt = rng.random(shape) < rng.uniform(0.1, 0.6)
        pred = gt ^ (rng.random(shape) < rng.uniform(0.0, 0.3))
        return pred, gt
    H, W = shape
    gt = np.zeros(shape, bool)
    y0, x0 = rng.integers(0, H // 2), rng.integers(0, W // 2)
    y1, x1 = rng.integers(y0 + 2, H + 1), rng.integers(x0 + 2, W + 1)
    gt[y0:y1, x0:x1] = True
    if kind == "blobs" and rng.random() < 0.5:  # a second blob, so boundaries are not all straight
        cy, cx, r = rng.integers(0, H), rng.integers(0, W), rng.uniform(1, max(2, min(H, W) / 4))
        yy, xx = np.mgrid[:H, :W]
        gt |= (yy - cy) ** 2 + (xx - cx) ** 2 <= r * r
    dy, dx = rng.integers(-2, 3, size=2)
    pred = np.roll(gt, (int(dy), int(dx)), axis=(0, 1))
    if rng.random() < 0.3:
        pred[rng.integers(0, H), :] ^= True  # a stray line of errors
    return pred, gt


# ---------------------------------------------------------------------------------- the exercises
# Imports are local so that `import sam4d_lite.exercises` stays light.


def _register_all() -> None:
    from data_synth.sensors import BeamModel
    from data_synth.sensors import lidar_rays as _lidar_rays

    from . import metrics
    from .modeling import geometry, sparse, umpe
    from .modeling.geometry import lift, project, relative_pose
    from .guided_upsampling import box_mean
    from .modeling.mcma import align_memory as _align_memory
    from .modeling.memory import MemoryBank, MemoryEntry
    from .modeling.frame import camera_to_model_pixels
    from .projection import ego_sources, mask_points

    # -- 00 tour ---------------------------------------------------------------------------------
    def iou_inputs(rng, trial):
        shape = (
            (4, 5)
            if trial == 0
            else [(rng.integers(5, 40), rng.integers(5, 40)), (rng.integers(10, 500),)][trial % 2]
        )
        pred, gt = _masks(rng, tuple(int(s) for s in shape))
        if trial == 2:  # both empty: nothing to find, nothing found
            pred, gt = np.zeros_like(pred), np.zeros_like(gt)
        return (pred, gt), {}

    def iou_zero_when_empty(pred, gt):
        u = np.logical_or(pred, gt).sum()
        return float(np.logical_and(pred, gt).sum() / u) if u else 0.0

    register(
        Exercise(
            "iou",
            metrics.iou,
            iou_inputs,
            notebook="00_tour",
            summary="iou(pred, gt) -> float: |pred & gt| / |pred | gt| of two boolean masks, 1.0 when both are empty",
            mistakes=(
                (
                    iou_zero_when_empty,
                    "when both masks are empty the union is 0: the IoU is defined as 1 "
                    "(nothing to find, nothing found), as DAVIS's db_eval_iou does",
                ),
                (
                    lambda p, g: float(np.logical_and(p, g).sum() / max(1, np.sum(g))),
                    "that is the recall |pred & gt| / |gt|; the IoU divides by the union |pred | gt|",
                ),
            ),
        )
    )

    # -- 01 synthetic scenes ---------------------------------------------------------------------
    def project_inputs(rng, trial):
        K, c2l = _intrinsics(rng), _camera_to_lidar(rng)
        n = 3 if trial == 0 else int(rng.integers(10, 200))
        cam = np.stack([rng.uniform(-8, 8, n), rng.uniform(-3, 3, n), rng.uniform(2, 60, n)], 1)
        xyz = cam @ c2l[:3, :3].T + c2l[:3, 3]
        return (xyz, K, c2l), {}

    def project_wrong_extrinsic(xyz, K, c2l):
        cam = xyz @ c2l[:3, :3].T + c2l[:3, 3]  # camera_to_lidar used as if it were lidar_to_camera
        pix = cam @ K.T
        return pix[:, :2] / pix[:, 2:3], cam[:, 2]

    register(
        Exercise(
            "project",
            project,
            project_inputs,
            notebook="01_synthetic_scenes",
            rtol=1e-6,
            atol=1e-6,
            summary="project(xyz_lidar (N,3), K (3,3), camera_to_lidar (4,4)) -> (uv (N,2) pixels, z (N,) depth)",
            mistakes=(
                (
                    project_wrong_extrinsic,
                    "camera_to_lidar maps camera coordinates to the LiDAR frame; to go "
                    "from the LiDAR into the camera use its inverse (geometry.se3_inverse)",
                ),
            ),
        )
    )

    def rays_inputs(rng, trial):
        if trial == 0:
            return (2, (-10.0, 2.0), 4), {}
        lo = rng.uniform(-30, -5)
        return (int(rng.integers(2, 64)), (lo, rng.uniform(lo + 5, 12)), int(rng.integers(4, 256))), {}

    def rays_reference(channels, elevation_deg, columns):
        return _lidar_rays(BeamModel("exercise", channels, tuple(elevation_deg), 100.0), columns)

    def rays_bottom_first(channels, elevation_deg, columns):
        lo, hi = np.radians(elevation_deg)
        el, az = np.meshgrid(
            np.linspace(lo, hi, channels),
            np.pi - 2 * np.pi * (np.arange(columns) + 0.5) / columns,
            indexing="ij",
        )
        return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)

    register(
        Exercise(
            "lidar_rays",
            rays_reference,
            rays_inputs,
            notebook="01_synthetic_scenes",
            summary="lidar_rays(channels, (elev_low_deg, elev_high_deg), columns) -> (channels*columns, 3) unit "
            "directions: top beam first, azimuth pi - 2 pi (c + 0.5) / columns",
            mistakes=(
                (rays_bottom_first, "rows go from the top beam (highest elevation) down, like a range image"),
            ),
        )
    )

    # -- 02 LiDAR encoder ------------------------------------------------------------------------
    def offsets_inputs(rng, trial):
        return ((2, 3, 1, 4, 5)[trial % 5],), {}

    def offsets_symmetric(k):
        r = range(-(k // 2), k // 2 + 1)
        return torch.tensor([(a, b, c) for a in r for b in r for c in r])

    register(
        Exercise(
            "kernel_offsets",
            sparse.kernel_offsets,
            offsets_inputs,
            notebook="02_lidar_encoder",
            trials=5,
            summary="kernel_offsets(kernel_size) -> (k^3, 3) ints in [-p, k-1-p]^3, p = (k-1)//2, z fastest",
            mistakes=(
                (
                    offsets_symmetric,
                    "for an even kernel the range is not symmetric: d in [-p, k-1-p] with "
                    "p = (k-1)//2 (k=2 gives 0 and 1), as dense conv3d's padding p reads it",
                ),
                (
                    lambda k: sparse.kernel_offsets(k).flip(1),
                    "the order must follow a dense weight's (kx, ky, kz): x slowest, z fastest",
                ),
            ),
        )
    )

    def voxel_inputs(rng, trial):
        n = 6 if trial == 0 else int(rng.integers(20, 400))
        vs = 1.0 if trial == 0 else float(rng.choice([0.25, 0.5, 1.0]))
        rng_ = ((-4.0, 4.0), (-4.0, 4.0), (-2.0, 2.0))
        xyz = rng.uniform(-5, 5, (n, 3)).astype(np.float32)
        xyz[:, 2] /= 2
        return (torch.from_numpy(xyz), vs, rng_), {}

    def voxel_reference(xyz, voxel_size, point_range):
        v = geometry.voxelize(xyz, voxel_size, point_range)
        return v.coords, v.point_to_voxel

    def voxel_round(xyz, voxel_size, point_range):
        lo = torch.tensor([r[0] for r in point_range], dtype=torch.float64)
        hi = torch.tensor([r[1] for r in point_range], dtype=torch.float64)
        f = (xyz.double() - lo) / voxel_size
        inside = ((xyz.double() >= lo) & (xyz.double() < hi)).all(1)
        idx = torch.round(f).long()[inside]
        coords, inv = torch.unique(idx, dim=0, return_inverse=True)
        p2v = torch.full((len(xyz),), -1, dtype=torch.long)
        p2v[inside] = inv
        return coords, p2v

    register(
        Exercise(
            "voxelize",
            voxel_reference,
            voxel_inputs,
            notebook="02_lidar_encoder",
            summary="voxelize(xyz (N,3), voxel_size, point_range) -> (coords (V,3) unique, lexicographic; "
            "point_to_voxel (N,), -1 outside the half-open range)",
            mistakes=((voxel_round, "a voxel index is floor((x - lo) / voxel_size), not round(...)"),),
        )
    )

    def conv_inputs(rng, trial):
        k = 3 if trial % 2 == 0 else int(rng.choice([1, 3, 5]))
        n_side, V = (3, 5) if trial == 0 else (6, int(rng.integers(10, 120)))
        cells = rng.choice(n_side**3, size=min(V, n_side**3), replace=False)
        coords = np.stack(np.unravel_index(np.sort(cells), (n_side,) * 3), 1)
        cin, cout = (1, 1) if trial == 0 else (int(rng.integers(1, 6)), int(rng.integers(1, 6)))
        feats = torch.from_numpy(rng.normal(size=(len(coords), cin)).astype(np.float32))
        weight = torch.from_numpy(rng.normal(size=(k**3, cin, cout)).astype(np.float32))
        return (torch.from_numpy(coords).long(), feats, weight), {}

    def conv_reference(coords, feats, weight):
        k = round(weight.shape[0] ** (1 / 3))
        conv = sparse.SparseConv3d(weight.shape[1], weight.shape[2], kernel_size=k, bias=False)
        with torch.no_grad():
            conv.weight.copy_(weight)
            return conv(sparse.SparseTensor(coords, feats)).feats

    def conv_flipped(coords, feats, weight):
        return conv_reference(coords, feats, weight.flip(0))  # reads x[o - d]: a true convolution

    register(
        Exercise(
            "submanifold_conv",
            conv_reference,
            conv_inputs,
            notebook="02_lidar_encoder",
            rtol=1e-4,
            atol=1e-4,
            summary="submanifold_conv(coords (V,3), feats (V,C_in), weight (k^3,C_in,C_out)) -> (V,C_out): "
            "out[o] = sum_d feats[row of coords[o]+d] @ weight[d], d in kernel_offsets(k) order",
            mistakes=(
                (
                    conv_flipped,
                    "out[o] reads the voxel at o + d (cross-correlation, like dense conv3d), not o - d",
                ),
            ),
        )
    )

    # -- 03 UMPE ---------------------------------------------------------------------------------
    def sine_inputs(rng, trial):
        if trial == 0:
            return (torch.tensor([[0.0], [0.25], [1.0]]), 4), {}
        k = int(rng.integers(1, 4))
        x = torch.from_numpy(rng.random((int(rng.integers(2, 30)), k)).astype(np.float32))
        return (x, int(rng.choice([4, 6, 8, 16, 32]))), {"temperature": float(rng.choice([100.0, 10000.0]))}

    def sine_precedence_bug(x, num_feats, temperature=10000.0):
        # The SAM4D public code's dim_t: `temperature ** 2 * j / num_feats` (** binds first).
        j = torch.arange(num_feats // 2, dtype=torch.float32)
        freqs = 2 * math.pi / (temperature**2 * j / num_feats)
        a = x.float()[..., None] * freqs
        return torch.stack((a.sin(), a.cos()), -1).flatten(-3)

    def sine_not_interleaved(x, num_feats, temperature=10000.0):
        j = torch.arange(num_feats // 2, dtype=torch.float32)
        a = x.float()[..., None] * (2 * math.pi / temperature ** (2 * j / num_feats))
        return torch.cat((a.sin(), a.cos()), -1).flatten(-2)

    register(
        Exercise(
            "sine_encoding",
            umpe.sine_encoding,
            sine_inputs,
            notebook="03_umpe",
            rtol=1e-4,
            atol=1e-5,
            summary="sine_encoding(x (...,k) in [0,1], num_feats, temperature) -> (..., k*num_feats): per "
            "coordinate, interleaved sin/cos of x * 2pi / temperature ** (2j / num_feats)",
            mistakes=(
                (
                    sine_precedence_bug,
                    "that is the SAM4D public code's precedence bug: `temperature ** 2 * j / "
                    "num_feats` is (temperature**2) * j / num_feats; write "
                    "temperature ** (2 * j / num_feats)",
                ),
                (
                    sine_not_interleaved,
                    "channels interleave sin and cos per frequency: sin f0, cos f0, sin f1, "
                    "... (torch.stack(..., -1).flatten), not all sines then all cosines",
                ),
            ),
        )
    )

    def lift_inputs(rng, trial):
        K, c2l = _intrinsics(rng), _camera_to_lidar(rng)
        n = 3 if trial == 0 else int(rng.integers(5, 200))
        uv = np.stack([rng.uniform(0, 255, n), rng.uniform(0, 191, n)], 1)
        return (uv, rng.uniform(1, 60, n), K, c2l), {}

    def lift_no_depth(uv, depth, K, c2l):
        return lift(uv, np.ones_like(depth), K, c2l)

    def lift_inverse_extrinsic(uv, depth, K, c2l):
        return lift(uv, depth, K, geometry.se3_inverse(c2l))

    register(
        Exercise(
            "lift",
            lift,
            lift_inputs,
            notebook="03_umpe",
            rtol=1e-6,
            atol=1e-6,
            summary="lift(uv (N,2), depth (N,), K, camera_to_lidar) -> (N,3): Eq. 2, T_c^l K^-1 [u d, v d, d, 1]^T",
            mistakes=(
                (lift_no_depth, "the ray K^-1 [u, v, 1] is the point at depth 1: multiply by the depth d"),
                (
                    lift_inverse_extrinsic,
                    "camera_to_lidar already maps camera points into the LiDAR frame; do not invert it",
                ),
            ),
        )
    )

    # -- 04 MCMA ---------------------------------------------------------------------------------
    def rel_inputs(rng, trial):
        return (_pose(rng, full=trial % 2 == 0), _pose(rng, full=trial % 2 == 0)), {}

    register(
        Exercise(
            "relative_pose",
            relative_pose,
            rel_inputs,
            notebook="04_mcma",
            rtol=1e-7,
            atol=1e-7,
            summary="relative_pose(lidar_to_world_t, lidar_to_world_src) -> T_{t<-src} (4,4): maps points of "
            "frame src into frame t",
            mistakes=(
                (
                    lambda Lt, Ls: relative_pose(Ls, Lt),
                    "inverted: inv(L_src) @ L_t maps frame t into frame src; T_{t<-src} = inv(L_t) @ L_src",
                ),
                (
                    lambda Lt, Ls: Ls @ np.linalg.inv(Lt),
                    "order: first L_src (src -> world), then inv(L_t) (world -> t): inv(L_t) @ L_src",
                ),
            ),
        )
    )

    def align_inputs(rng, trial):
        n = 3 if trial == 0 else int(rng.integers(5, 300))
        xyz = torch.from_numpy(rng.uniform(-30, 30, (n, 3)).astype(np.float32))
        T = torch.from_numpy(relative_pose(_pose(rng, 50, full=False), _pose(rng, 50, full=False)))
        return (xyz, T), {}

    def align_reference(xyz, T_t_from_src):
        return _align_memory(xyz, T_t_from_src, use_ego_motion=True)

    register(
        Exercise(
            "align_memory",
            align_reference,
            align_inputs,
            notebook="04_mcma",
            rtol=1e-5,
            atol=1e-4,
            summary="align_memory(xyz (S,3) in frame t', T_t_from_src (4,4)) -> (S,3) in frame t: Eq. 8's "
            "T_{t<-t'}(x) = R x + t",
            mistakes=(
                (
                    lambda xyz, T: _align_memory(xyz, geometry.se3_inverse(T), True),
                    "the ego-motion is applied inverted: you moved the points by T_{t'<-t}; use T_{t<-t'} as given",
                ),
                (lambda xyz, T: xyz.double() @ T[:3, :3] + T[:3, 3], "rotate with R (x @ R.T), not R^T"),
                (lambda xyz, T: xyz.double() @ T[:3, :3].T, "the translation T[:3, 3] is missing"),
            ),
        )
    )

    # ego_sources is Eq. 8 for one pixel of known depth: lift, move by the ego-motion, project.
    def ego_inputs(rng, trial):
        K, c2l = _intrinsics(rng), _camera_to_lidar(rng)
        n = 3 if trial == 0 else int(rng.integers(5, 200))
        uv = torch.from_numpy(np.stack([rng.uniform(0, 255, n), rng.uniform(0, 191, n)], 1))
        depth = torch.from_numpy(rng.uniform(3, 60, n))
        # one frame's ego-motion: a few degrees of yaw and up to 2 m, so the points stay in view
        a = rng.uniform(-0.1, 0.1)
        T = np.eye(4)
        T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        T[:3, 3] = rng.uniform(-2, 2, 3) * [1, 1, 0.1]
        return (uv, depth, torch.from_numpy(K), torch.from_numpy(c2l), torch.from_numpy(T)), {}

    register(
        Exercise(
            "ego_sources",
            ego_sources,
            ego_inputs,
            notebook="04_mcma",
            rtol=1e-6,
            atol=1e-5,
            summary="ego_sources(uv (N,2), depth (N,), K, camera_to_lidar, T_prev_from_t) -> (N,2): where pixels "
            "of the current image that show something still were in the previous image",
            mistakes=(
                (
                    lambda uv, d, K, c2l, T: ego_sources(uv, d, K, c2l, geometry.se3_inverse(T)),
                    "the ego-motion is applied inverted: T_prev_from_t moves current LiDAR points into the "
                    "previous frame; use it as given",
                ),
                (
                    lambda uv, d, K, c2l, T: ego_sources(uv, torch.ones_like(d), K, c2l, T),
                    "lift each pixel at its own depth: the ray K^-1 [u, v, 1] is the point at depth 1",
                ),
            ),
        )
    )

    # -- 05 prompts and decoder ------------------------------------------------------------------
    def pix_inputs(rng, trial):
        n = 2 if trial == 0 else int(rng.integers(1, 50))
        W, H = (
            (256, 256) if trial == 0 else (int(rng.choice([96, 256, 320])), int(rng.choice([64, 180, 256])))
        )
        S = 128
        uv = torch.from_numpy(
            np.stack([rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n)], 1).astype(np.float32)
        )
        if trial == 0:
            uv = torch.tensor([[0.0, 0.0], [255.0, 127.5]])
        return (uv, S / W, S / H), {}

    register(
        Exercise(
            "model_pixels",
            camera_to_model_pixels,
            pix_inputs,
            notebook="05_prompts_decoder",
            summary="model_pixels(uv (P,2) camera pixels, sx, sy) -> (P,2) pixels of the resized model image, "
            "pixel centres at integer coordinates",
            mistakes=(
                (
                    lambda uv, sx, sy: uv * uv.new_tensor([sx, sy]),
                    "pixel centres sit at integer coordinates: pixel u covers [u - 0.5, u + 0.5], so it maps "
                    "to (u + 0.5) * s - 0.5, not u * s",
                ),
            ),
        )
    )

    # mask_points: from an image mask to the LiDAR (cross-modal), with a depth window.
    def dilate(mask, r):
        """A boolean mask grown by r pixels (a (2r+1)^2 max)."""
        if r == 0:
            return mask
        t = torch.from_numpy(mask).float()[None, None]
        return (torch.nn.functional.max_pool2d(t, 2 * r + 1, stride=1, padding=r)[0, 0] > 0).numpy()

    def mask_points_inputs(rng, trial):
        K, c2l = _intrinsics(rng), _camera_to_lidar(rng)
        W, H = 256, 192
        n, m = (12, 12) if trial == 0 else (int(rng.integers(40, 300)), int(rng.integers(50, 400)))
        d = rng.uniform(6, 20)  # camera frame: a small object at depth d, a wall 6-12 m behind it
        w = rng.uniform(0.3, 2.0)
        obj = np.stack([rng.uniform(-w / 2, w / 2, n), rng.uniform(-1, 1, n), d + rng.uniform(0, 0.5, n)], 1)
        wall = np.stack([rng.uniform(-w, w, m), rng.uniform(-1.5, 1.5, m), np.full(m, d + rng.uniform(6, 12))], 1)
        # points behind the camera on the object's own rays: they project into its mask too
        behind = -obj[: max(3, n // 4)] * rng.uniform(0.3, 1.0, (max(3, n // 4), 1))
        cam = np.concatenate([obj, wall, behind])[rng.permutation(n + m + max(3, n // 4))]
        lidar = cam @ c2l[:3, :3].T + c2l[:3, 3]
        uv = np.floor(obj[:, :2] / obj[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]] + 0.5).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        mask = np.zeros((H, W), bool)
        mask[uv[ok, 1], uv[ok, 0]] = True
        mask = dilate(mask, int(rng.integers(0, 3)))  # a loose mask: the wall shows through its edge
        return (mask, torch.from_numpy(lidar), torch.from_numpy(K), torch.from_numpy(c2l)), {}

    def projected_into(mask, points, K, c2l, front=True):
        """Which points project into the mask (nearest pixel), and their camera depths."""
        uv, z = project(points, K, c2l)
        u, v = torch.floor(uv[:, 0] + 0.5).long(), torch.floor(uv[:, 1] + 0.5).long()
        H, W = mask.shape
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H) & ((z > 0.1) if front else True)
        inside = torch.zeros(len(points), dtype=torch.bool)
        inside[ok] = torch.as_tensor(mask)[v[ok], u[ok]]
        return inside, z

    def no_window(mask, points, K, c2l):
        inside, _ = projected_into(mask, points, K, c2l)
        return points[inside]

    def behind_too(mask, points, K, c2l):
        inside, z = projected_into(mask, points, K, c2l, front=False)
        near = float(torch.quantile(z[inside], 0.1))
        return points[inside & (z >= near - 0.5) & (z <= near + 4.0)]

    register(
        Exercise(
            "mask_points",
            mask_points,
            mask_points_inputs,
            notebook="05_prompts_decoder",
            summary="mask_points(mask (H,W) bool, points (N,3), K, camera_to_lidar) -> (n,3): the LiDAR points "
            "the image mask shows (projecting into it, in front of the camera, in the depth window "
            "[z_near - 0.5, z_near + 4] m with z_near the 0.1 quantile of their depths; none if fewer than 3)",
            mistakes=(
                (no_window, "the wall behind the object projects into the mask too: keep only the depth window "
                            "from 0.5 m in front of the near surface (0.1 quantile of the depths) to 4 m behind it"),
                (behind_too, "points behind the camera (z <= 0.1) project into the image too (x / z keeps its "
                             "value when both change sign): they are not in view, keep only z > 0.1"),
            ),
        )
    )

    def box_inputs(rng, trial):
        C, H, W = (1, 4, 5) if trial == 0 else (int(rng.integers(1, 4)), int(rng.integers(3, 30)), int(rng.integers(3, 30)))
        return (torch.tensor(rng.random((C, H, W)), dtype=torch.float32), int(rng.integers(1, 4))), {}

    def box_mean_zero_padded(x, radius):
        k = 2 * radius + 1
        return torch.nn.functional.avg_pool2d(x[None], k, stride=1, padding=radius, count_include_pad=True)[0]

    register(
        Exercise(
            "box_mean",
            box_mean,
            box_inputs,
            notebook="05_prompts_decoder",
            rtol=1e-5,
            atol=1e-6,
            summary="box_mean(x (C,H,W), radius) -> (C,H,W): mean over the (2r+1)^2 window around each pixel, "
            "windows clipped at the border averaging the pixels they hold",
            mistakes=(
                (
                    box_mean_zero_padded,
                    "near the border the window holds fewer pixels: divide by how many it holds, not by "
                    "(2r+1)^2 (that averages in zeros from outside the image and darkens the edges)",
                ),
            ),
        )
    )

    # -- 07 training -----------------------------------------------------------------------------
    # The training module is imported when a loss is checked, not with the checker (it is heavy).
    def sigmoid_focal(logits, target):
        from .train import sigmoid_focal as reference

        return reference(logits, target)

    def dice(logits, target):
        from .train import dice as reference

        return reference(logits, target)

    def loss_inputs(rng, trial):
        shape = (1, 4) if trial == 0 else (int(rng.integers(1, 5)), int(rng.integers(2, 100)))
        logits = torch.from_numpy(rng.normal(0, 3, shape).astype(np.float32))
        target = torch.from_numpy((rng.random(shape) < 0.4).astype(np.float32))
        return (logits, target), {}

    def focal_no_alpha(logits, target):
        p = torch.sigmoid(logits)
        ce = torch.nn.functional.binary_cross_entropy_with_logits(logits, target, reduction="none")
        p_t = p * target + (1 - p) * (1 - target)
        return (ce * (1 - p_t) ** 2).mean(-1)

    register(
        Exercise(
            "focal_loss",
            sigmoid_focal,
            loss_inputs,
            notebook="07_training",
            rtol=1e-4,
            atol=1e-6,
            summary="focal_loss(logits (...,L), target (...,L)) -> (...,): mean over L of "
            "alpha_t (1 - p_t)^2 CE, alpha = 0.25 on positives, 0.75 on negatives",
            mistakes=(
                (focal_no_alpha, "the alpha weighting is missing: 0.25 for target 1, 0.75 for target 0"),
            ),
        )
    )

    def dice_no_smoothing(logits, target):
        p = torch.sigmoid(logits)
        return 1 - 2 * (p * target).sum(-1) / (p.sum(-1) + target.sum(-1))

    register(
        Exercise(
            "dice_loss",
            dice,
            loss_inputs,
            notebook="07_training",
            rtol=1e-4,
            atol=1e-6,
            summary="dice_loss(logits (...,L), target (...,L)) -> (...,): 1 - (2 sum(p t) + 1) / (sum p + sum t + 1)",
            mistakes=(
                (
                    dice_no_smoothing,
                    "add 1 to the numerator and the denominator: it keeps an empty target "
                    "finite and matches the library",
                ),
            ),
        )
    )

    # -- 08 evaluation ---------------------------------------------------------------------------
    def bmap_inputs(rng, trial):
        shape = (5, 6) if trial == 0 else (int(rng.integers(4, 40)), int(rng.integers(4, 40)))
        return (_masks(rng, shape)[1],), {}

    def bmap_4_neighbours(mask):
        m = np.asarray(mask, bool)
        b = np.zeros_like(m)
        b[:, :-1] |= m[:, :-1] != m[:, 1:]
        b[:-1, :] |= m[:-1, :] != m[1:, :]
        return b

    register(
        Exercise(
            "boundary_map",
            metrics.boundary_map,
            bmap_inputs,
            notebook="08_evaluation",
            summary="boundary_map(mask (H,W)) -> (H,W) bool: pixels that differ from their right, bottom or "
            "bottom-right neighbour (DAVIS seg2bmap)",
            mistakes=(
                (
                    bmap_4_neighbours,
                    "the bottom-right (diagonal) neighbour counts too, as in DAVIS's seg2bmap",
                ),
            ),
        )
    )

    def bf_inputs(rng, trial):
        shape = (12, 12) if trial == 0 else (int(rng.integers(20, 90)), int(rng.integers(20, 90)))
        pred, gt = _masks(rng, shape)
        if trial == 0:
            gt = np.zeros(shape, bool)
            gt[3:9, 3:9] = True
            pred = np.roll(gt, 1, axis=1)
        return (pred, gt), {}

    def bf_no_tolerance(pred, gt):
        return metrics.boundary_f(pred, gt, bound_th=0.0)  # a radius-0 disk: exact pixel matches only

    register(
        Exercise(
            "boundary_f",
            metrics.boundary_f,
            bf_inputs,
            notebook="08_evaluation",
            rtol=1e-6,
            atol=1e-6,
            summary="boundary_f(pred, gt) -> float: DAVIS boundary F; boundary pixels match within "
            "ceil(0.008 * image diagonal) pixels",
            mistakes=(
                (
                    bf_no_tolerance,
                    "the boundaries are compared without a tolerance: a boundary pixel counts as "
                    "matched when the other boundary lies within ceil(0.008 x diagonal) pixels "
                    "(dilate it with a disk of that radius, metrics.disk)",
                ),
            ),
        )
    )

    # -- 09 prototyping --------------------------------------------------------------------------
    def select_inputs(rng, trial):
        n = 5 if trial == 0 else int(rng.integers(3, 30))
        frames = rng.choice(40, size=n, replace=False)
        prompted = [int(f) for f in frames[: max(1, n // 5)]]
        unprompted = [int(f) for f in frames[max(1, n // 5) :]]
        t = int(rng.integers(0, 40))
        kw = dict(
            max_unprompted=int(rng.integers(1, 6)),
            max_prompted=int(rng.integers(1, 3)),
            keep=int(rng.integers(4, 17)),
            reverse=bool(trial % 3 == 2),
        )
        return (sorted(prompted), sorted(unprompted), t), kw

    def select_reference(
        prompted, unprompted, frame_idx, max_unprompted=4, max_prompted=2, keep=16, reverse=False
    ):
        bank = MemoryBank(max_unprompted=max_unprompted, max_prompted=max_prompted, keep=keep)
        for f in [*prompted, *unprompted]:  # straight into the store: selection is the exercise, not eviction
            bank.entries[f] = MemoryEntry(f, f in prompted, None, {}, {}, {})
        return np.array([e.frame_idx for e in bank.select(frame_idx, reverse)], dtype=np.int64)

    def select_no_window(
        prompted, unprompted, frame_idx, max_unprompted=4, max_prompted=2, keep=16, reverse=False
    ):
        return select_reference(prompted, unprompted, frame_idx, max_unprompted, max_prompted, 10**6, reverse)

    register(
        Exercise(
            "memory_select",
            select_reference,
            select_inputs,
            notebook="09_prototyping",
            summary="memory_select(prompted frames, unprompted frames, frame_idx, max_unprompted, max_prompted, keep, "
            "reverse) -> frame indices: up to M prompted (closest first, not frame_idx itself), then up to N "
            "unprompted walking back from frame_idx (forward when reverse), at most keep frames away",
            mistakes=(
                (
                    select_no_window,
                    "unprompted frames more than `keep` frames away from frame_idx are not looked at",
                ),
            ),
        )
    )

    # -- 06 data engine --------------------------------------------------------------------------
    from .engine import fusion

    def vote_inputs(rng, trial):
        V = int(rng.integers(3, 30))
        n = int(rng.integers(1, 200))
        return (rng.integers(0, V - 1, n), rng.random(n) < 0.5, V), {}  # V - 1: some voxels unseen

    def vote_counts(voxel_ids, in_mask, num_voxels):
        return np.bincount(voxel_ids[in_mask], minlength=num_voxels).astype(np.float64)

    def vote_over_n(voxel_ids, in_mask, num_voxels):
        return vote_counts(voxel_ids, in_mask, num_voxels) / len(voxel_ids)

    register(
        Exercise(
            "vote_rate",
            fusion.vote_rate,
            vote_inputs,
            notebook="06_data_engine",
            summary="vote_rate(voxel_ids (n,), in_mask (n,) bool, num_voxels) -> (V,) float: times a voxel was "
            "mapped to the object / times it was observed, 0 where never observed",
            mistakes=(
                (vote_counts, "divide the mapped count by how often each voxel was observed"),
                (vote_over_n, "the rate is per voxel: divide by that voxel's observations, not by all n"),
            ),
        )
    )


_register_all()
