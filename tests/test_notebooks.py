"""Every notebook runs top to bottom in --quick mode and writes its Rerun recording."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.py"))


def test_the_notebooks_are_there():
    names = {p.stem[:2] for p in NOTEBOOKS}
    assert {"00", "01", "02", "03", "04", "05", "07", "08", "09"} <= names


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_in_quick_mode(path, tmp_path):
    rrd = tmp_path / "x.rrd"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run(
        [sys.executable, str(path), "--quick", "--save", str(rrd), "--out", str(tmp_path)],
        check=False,
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    tail = (proc.stdout + proc.stderr)[-4000:]
    assert proc.returncode == 0, f"{path.name} failed:\n{tail}"
    assert rrd.is_file() and rrd.stat().st_size > 1000, f"{path.name} wrote no recording:\n{tail}"
    # Unfinished exercises are reported and skipped, never fatal.
    assert "Traceback" not in proc.stderr, tail
    assert "exercise " in proc.stdout, f"{path.name} ends without an exercise"


def test_without_a_rerun_flag_the_recording_defaults_to_a_file(tmp_path):
    code = (
        f"from sam4d_lite import notebook as nb; a = nb.start('99_probe', 'probe', argv=['--out', {str(tmp_path)!r}]); "
        "import rerun as rr; rr.log('x', rr.Points3D([[0, 0, 0]])); nb.finish(a); print('SAVE', a.save)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], check=False, cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert f"SAVE {tmp_path / '99_probe.rrd'}" in proc.stdout
    assert (tmp_path / "99_probe.rrd").is_file()
