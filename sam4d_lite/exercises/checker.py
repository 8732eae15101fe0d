"""The exercise checker: the ``Exercise`` record, the registry, ``check`` and its helpers.

``check(name, fn)`` calls the student's ``fn`` and the exercise's reference on the same random
inputs (the first one small enough to read) and compares the outputs: first their structure and
shapes, then their values to the exercise's tolerance (integer and boolean outputs exactly). A
failure names the first wrong entry, the input that produced it, the expected and the received
numbers and, when the answer equals one of the exercise's known mistakes, that mistake's hint.

The input generators shared by several notebooks' exercises live here too: random rotations and
poses, camera intrinsics and extrinsics, and pairs of true and predicted masks.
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

# Names a notebook checks whose exercise is registered by one of the topic modules: ``check`` reports
# a name still listed here as reserved (not done yet, never an error), and ``register`` takes it out.
# ``vote_rate`` (notebook 06, reference ``sam4d_lite.engine.fusion.vote_rate``) is registered by
# ``nb06_data_engine``, so once the package is imported the name is an ordinary exercise.
RESERVED: dict[str, str] = {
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
