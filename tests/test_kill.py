"""Training survives kill -9: two processes of one command end with the same weights, bit for bit;
a run killed between checkpoints, or in the middle of writing one, resumes to the weights and the
log of an uninterrupted run, and leaves no half-written file behind."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from sam4d_lite.checkpoint import load_checkpoint

STEPS = 6  # per stage of the tiny recipe, a checkpoint every 2
ROOT = Path(__file__).resolve().parents[1]


def _command(seq_dir, out, resume=False):
    return ["--recipe", "tiny", "--out", str(out), "--data", str(seq_dir), "--no-rerun",
            "--set", f"steps={STEPS}", "--set", "ckpt_every=2", *(["--resume"] if resume else [])]


def _train(seq_dir, out, resume=False, prelude=""):
    """One training process; ``prelude`` runs in it before the command (to sabotage it)."""
    code = f"{prelude}\nfrom sam4d_lite.train import main\nmain({_command(seq_dir, out, resume)!r})"
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env={**os.environ, "PYTHONHASHSEED": "0"})


def _finish(proc) -> None:
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err.decode()[-2000:]


def _weights(out) -> dict:
    return load_checkpoint(Path(out) / "stage2" / "last.pt")["model"]


def _log(out, stage) -> list[list[str]]:
    """The training log without its timing column (seconds differ between runs)."""
    with open(Path(out) / stage / "train_log.csv", newline="") as f:
        rows = list(csv.reader(f))
    drop = rows[0].index("sec_per_step")
    return [[v for i, v in enumerate(r) if i != drop] for r in rows]


def _assert_same_run(a, b) -> None:
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), f"{k} differs by {float((wa[k].float() - wb[k].float()).abs().max()):.3g}"
    for stage in ("stage1", "stage2"):
        assert _log(a, stage) == _log(b, stage), f"{stage}'s log differs"


def _no_temporaries(out) -> None:
    left = [p.name for p in Path(out).rglob("*.tmp")]
    assert not left, f"half-written files left: {left}"


@pytest.fixture(scope="module")
def reference(seq_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("kill") / "reference"
    _finish(_train(seq_dir, out))
    return out


def test_two_processes_of_one_command_train_the_same_weights(seq_dir, reference, tmp_path):
    _finish(_train(seq_dir, tmp_path / "again"))
    _assert_same_run(reference, tmp_path / "again")


def test_killed_between_checkpoints_resumes_to_the_uninterrupted_run(seq_dir, reference, tmp_path):
    out = tmp_path / "killed"
    proc = _train(seq_dir, out)
    log = out / "stage1" / "train_log.csv"
    deadline = time.monotonic() + 240
    # step 3 logged: its checkpoint (at step 4) not yet written, the one of step 2 on disk
    while not (log.is_file() and len(log.read_text().splitlines()) >= 4) and time.monotonic() < deadline:
        assert proc.poll() is None, "the run ended before it could be killed"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    state = load_checkpoint(out / "stage1" / "last.pt")
    assert state["step"] % 2 == 0 and state["step"] < STEPS, "killed mid-stage, after a checkpoint"
    _finish(_train(seq_dir, out, resume=True))
    _assert_same_run(reference, out)
    _no_temporaries(out)


def test_killed_while_writing_a_checkpoint_leaves_the_last_one_whole(seq_dir, reference, tmp_path):
    """The second checkpoint's write dies half way: the file it would replace is untouched (the
    first checkpoint loads), the resumed run removes the half-written temporary and ends as the
    uninterrupted one."""
    out = tmp_path / "killed_in_save"
    prelude = (
        "import os, signal, torch\n"
        "_save, _n = torch.save, [0]\n"
        "def _dying(obj, f, *a, **k):\n"
        "    _n[0] += 1\n"
        "    if _n[0] == 2:\n"
        "        f.write(b'half a checkpoint'); f.flush(); os.kill(os.getpid(), signal.SIGKILL)\n"
        "    return _save(obj, f, *a, **k)\n"
        "torch.save = _dying\n"
    )
    proc = _train(seq_dir, out, prelude=prelude)
    proc.communicate(timeout=300)
    assert proc.returncode == -signal.SIGKILL
    assert list((out / "stage1").glob(".last.pt.*.tmp")), "the kill came during the write"
    assert load_checkpoint(out / "stage1" / "last.pt")["step"] == 2
    _finish(_train(seq_dir, out, resume=True))
    _assert_same_run(reference, out)
    _no_temporaries(out)


def test_a_killed_generator_leaves_no_sequence_and_its_rerun_completes(tmp_path):
    """`python -m data_synth generate` killed after its first frames: the folder has no meta.json
    (readers refuse it by name, never read half a sequence); the same command then writes it whole
    and leaves no temporary."""
    from data_synth import load_sequence

    out = tmp_path / "seq"
    cmd = [sys.executable, "-m", "data_synth", "generate", "--seed", "3", "--frames", "40", "--size", "64x48",
           "--out", str(out), "--quiet"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while len(list(out.glob("frame_*.npz"))) < 2 and time.monotonic() < deadline:
        assert proc.poll() is None, "the generator ended before it could be killed"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "meta.json").exists()
    with pytest.raises(ValueError, match="no meta.json"):
        load_sequence(out)
    assert subprocess.run(cmd, cwd=ROOT, capture_output=True).returncode == 0
    assert load_sequence(out).num_frames == 40
    _no_temporaries(out)
