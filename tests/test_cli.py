"""The README's first command: the demo runs end to end with the shipped checkpoint."""

import subprocess
import sys

import pytest

from sam4d_lite.predictor import DEFAULT_CHECKPOINT


def test_shipped_checkpoint_is_small_and_loads():
    assert DEFAULT_CHECKPOINT.is_file(), "the package ships a trained checkpoint"
    shipped = sum(f.stat().st_size for f in DEFAULT_CHECKPOINT.parent.rglob("*.pt"))
    assert shipped < 20 * 2**20, "all shipped checkpoints together stay under 20 MiB"
    from sam4d_lite.predictor import SAM4DPredictor

    p = SAM4DPredictor.from_checkpoint()
    assert p.modalities == ("img", "pts")


def test_demo_runs_and_writes_its_outputs(tmp_path):
    r = subprocess.run([sys.executable, "-m", "sam4d_lite.cli", "demo", "--frames", "4", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "image IoU" in r.stdout and "LiDAR IoU" in r.stdout
    assert (tmp_path / "demo.png").stat().st_size > 10_000
    assert (tmp_path / "demo.rrd").stat().st_size > 10_000


def test_unknown_command_fails_cleanly():
    r = subprocess.run([sys.executable, "-m", "sam4d_lite.cli", "nonsense"], capture_output=True, text=True)
    assert r.returncode == 2 and "unknown command" in r.stderr


@pytest.mark.parametrize("args", [["--help"]])
def test_help(args):
    r = subprocess.run([sys.executable, "-m", "sam4d_lite.cli", *args], capture_output=True, text=True)
    assert r.returncode == 0 and "demo" in r.stdout
