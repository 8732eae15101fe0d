"""The exercise checker: every reference passes, known wrong answers fail with a useful message,
and nothing a student writes can crash a notebook."""

import math

import numpy as np
import pytest
import torch

from sam4d_lite import exercises as E
from sam4d_lite.exercises import check

ALL = sorted(E.EXERCISES)
MISTAKES = [(name, i) for name in ALL for i in range(len(E.EXERCISES[name].mistakes))]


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
        "focal_loss",
        "dice_loss",
        "boundary_map",
        "boundary_f",
        "memory_select",
    }
    assert expected <= set(E.EXERCISES)


def test_each_exercise_is_set_in_its_notebook():
    from pathlib import Path

    notebooks = Path(__file__).resolve().parents[1] / "notebooks"
    for name, ex in E.EXERCISES.items():
        if not ex.notebook:
            continue
        path = notebooks / f"{ex.notebook}.py"
        assert path.is_file(), f"exercise {name}: no notebook {path.name}"
        assert f'check("{name}"' in path.read_text(), f"exercise {name} is not checked in {path.name}"


@pytest.mark.parametrize("name", ALL)
def test_the_reference_passes(name):
    r = check(name, E.EXERCISES[name].reference, quiet=True)
    assert r and r.done and "passed" in r.message


@pytest.mark.parametrize("name,i", MISTAKES)
def test_known_mistakes_fail_with_a_hint(name, i):
    wrong, explanation = E.EXERCISES[name].mistakes[i]
    r = check(name, wrong, quiet=True)
    assert not r and r.done
    assert "FAILED" in r.message and "on the input" in r.message
    assert explanation in r.message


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


def test_a_boundary_f_without_tolerance_is_named():
    import cv2

    from sam4d_lite.metrics import boundary_map

    def exact_match_f(pred, gt):
        pb, gb = boundary_map(pred), boundary_map(gt)
        if not pb.any() and not gb.any():
            return 1.0
        if not pb.any() or not gb.any():
            return 0.0
        p = (pb & gb).sum() / pb.sum()
        r = (gb & pb).sum() / gb.sum()
        return 0.0 if p + r == 0 else float(2 * p * r / (p + r))

    assert cv2 is not None
    r = check("boundary_f", exact_match_f, quiet=True)
    assert not r and "tolerance" in r.message and "expected 1, got" in r.message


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
    from sam4d_lite.modeling.sparse import kernel_offsets

    assert check("kernel_offsets", lambda k: kernel_offsets(k).numpy().astype(np.float32), quiet=True)
    assert check("iou", lambda p, g: torch.tensor(E.EXERCISES["iou"].reference(p, g)), quiet=True)
    assert check(
        "memory_select", lambda *a, **k: list(E.EXERCISES["memory_select"].reference(*a, **k)), quiet=True
    )


def test_the_student_cannot_change_the_reference_inputs():
    def mutating(x, num_feats, temperature=10000.0):
        out = E.EXERCISES["sine_encoding"].reference(x, num_feats, temperature)
        x.zero_()
        return out

    assert check("sine_encoding", mutating, quiet=True)


def test_vote_rate_is_reserved_and_can_be_registered():
    if "vote_rate" in E.EXERCISES:  # the data-engine reference has landed
        assert check("vote_rate", E.EXERCISES["vote_rate"].reference, quiet=True)
        return
    r = check("vote_rate", lambda *a: 0.0, quiet=True)
    assert not r and not r.done and "reserved" in r.message and "06_data_engine" in r.message
    saved = dict(E.EXERCISES), dict(E.RESERVED)
    try:
        E.register(
            E.Exercise(
                "vote_rate",
                reference=lambda v: float(np.mean(v)),
                make_inputs=lambda rng, t: ((rng.random(5) < 0.5,), {}),
                summary="mean of votes",
            )
        )
        assert check("vote_rate", lambda v: float(np.mean(v)), quiet=True)
        assert not check("vote_rate", lambda v: float(np.sum(v)), quiet=True)
        with pytest.raises(ValueError):
            E.register(E.EXERCISES["vote_rate"])
    finally:
        E.EXERCISES.clear()
        E.EXERCISES.update(saved[0])
        E.RESERVED.clear()
        E.RESERVED.update(saved[1])


def test_unknown_names_are_an_error():
    with pytest.raises(KeyError):
        check("no_such_exercise", lambda: None)
