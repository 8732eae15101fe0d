"""Quality guard: the shipped checkpoint, through the public predictor (the paper's, no extras), on
two held-out sequences of the test split, stays within ``MARGIN`` points of the figures README.md
reports. The README's own results table is the reference, so the two cannot drift apart: a change
that lowers the model's figures fails here, and so does a retrained checkpoint shipped without
its new figures in the README.

Two sequences are not the README's eight: their figures scatter around the README's by a few
points (the guard prints its own, with ``-s``), and ``MARGIN`` holds that scatter and not a real
loss. Rows at 0 (the one-click rows of a model that does not segment from a click) still guard:
a retrained model that does better fails there until the README has its figures.
"""

import re
from pathlib import Path

import pytest

from sam4d_lite import SAM4DPredictor
from sam4d_lite.evaluate import CAMERA, MIN_PIXELS, MIN_POINTS, load_sequences, run_cross_modal, run_semi, select_objects

README = Path(__file__).resolve().parents[1] / "README.md"
# mIoU points, either way. The guard's two sequences scattered 1.4 and 3.0 points from the README's
# eight on the cross-modal rows; 6 holds twice that and fails a halving of either figure.
MARGIN = 6.0
ROWS = {  # README row (protocol, metric) -> (guard row, key)
    ("semi-supervised, first-frame mask", "image mIoU"): (("semi", "mask", "img"), "image_miou"),
    ("semi-supervised, first-frame mask", "LiDAR mIoU"): (("semi", "mask", "img"), "lidar_miou"),
    ("cross-modal, one image click", "LiDAR mIoU"): (("cross-modal", "1-click", "img"), "lidar_miou"),
    ("cross-modal, one LiDAR click", "image mIoU"): (("cross-modal", "1-click", "pts"), "image_miou"),
}


def readme_figures() -> dict:
    """The sam4d-lite column of README.md's results table, keyed by (protocol, metric)."""
    figures = {}
    for line in README.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and (cells[0], cells[1]) in ROWS:
            if not re.fullmatch(r"\d+(\.\d+)?", cells[3]):
                raise AssertionError(f"README.md results row {cells[:2]} has no figure: {cells[3]!r}")
            figures[(cells[0], cells[1])] = float(cells[3])
    return figures


def test_the_readme_table_has_every_guarded_row():
    assert set(readme_figures()) == set(ROWS)


@pytest.fixture(scope="module")
def guard_rows():
    seqs = load_sequences("test", frames=20, max_sequences=2, progress=False)
    seqs = [(s, select_objects(s, CAMERA, MIN_PIXELS, MIN_POINTS)) for s in seqs]  # every object, as the README
    pred = SAM4DPredictor.from_checkpoint()
    out = {("semi", "mask", "img"): run_semi(pred, seqs, CAMERA, ("mask",), progress=False)[0]}
    for r in run_cross_modal(pred, seqs, CAMERA, ("1-click",), progress=False):
        out[("cross-modal", r["prompt"], r["prompt_modality"])] = r
    return out


def test_the_shipped_checkpoint_stays_near_the_readme_figures(guard_rows):
    reported = readme_figures()
    lines, bad = [], []
    for key, (row_key, metric) in ROWS.items():
        got = guard_rows[row_key][metric]
        lines.append(f"{key[0]}, {key[1]}: README {reported[key]:.1f}, guard {got:.1f}")
        print(lines[-1])
        if abs(got - reported[key]) > MARGIN:
            bad.append(lines[-1])
    assert not bad, f"more than {MARGIN} points from README.md: " + "; ".join(bad)
