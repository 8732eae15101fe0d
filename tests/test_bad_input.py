"""Bad input to every command ends in one line on stderr naming the file and what was expected,
exit code 2, no traceback, and nothing written.

The broken inputs are made from one tiny generated sequence and tiny checkpoints. Each row of
``CASES`` runs a command's ``main`` in-process (stderr captured); ``test_a_real_process_*``
runs two of them as ``python -m`` to check the exit code and stderr of a real process. The
browser apps (``annotate``, ``scene``) are checked only up to their server start, which a
monkeypatch turns into a test failure.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from data_synth import SceneConfig, generate_sequence, save_sequence
from data_synth.__main__ import main as synth_main
from sam4d_lite.checkpoint import save_model
from sam4d_lite.cli import main as cli_main
from sam4d_lite.modeling.model import build_sam4d
from sam4d_lite.train import tiny_config


def _edit_meta(folder: Path, **fields) -> None:
    meta = json.loads((folder / "meta.json").read_text())
    (folder / "meta.json").write_text(json.dumps({**meta, **fields}))


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _nan_pose(folder: Path) -> None:
    path = folder / "frame_0001.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["lidar_to_world"][0, 3] = np.nan
    np.savez(path, **arrays)


def _camera_without_K(folder: Path) -> None:
    meta = json.loads((folder / "meta.json").read_text())
    del meta["cameras"]["FRONT"]["K"]
    (folder / "meta.json").write_text(json.dumps(meta))


# name -> how the copy of the good sequence folder is broken
BROKEN_FOLDERS = {
    "format": lambda d: _edit_meta(d, format="other"),
    "version": lambda d: _edit_meta(d, version=99),
    "badjson": lambda d: (d / "meta.json").write_text("{not json"),
    "badcam": _camera_without_K,
    "trunc": lambda d: _truncate(d / "frame_0001.npz"),
    "noframe": lambda d: (d / "frame_0001.npz").unlink(),
    "nan": _nan_pose,
}


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """A good tiny sequence, a broken copy of it per ``BROKEN_FOLDERS``, and checkpoints."""
    root = tmp_path_factory.mktemp("bad_input")
    seq = generate_sequence(SceneConfig(seed=1, num_frames=2, image_width=32, image_height=24, lidar_columns=128))
    good = save_sequence(seq, root / "good")
    for name, brk in BROKEN_FOLDERS.items():
        shutil.copytree(good, root / name)
        brk(root / name)
    torch.manual_seed(0)
    save_model(root / "tiny.pt", build_sam4d(tiny_config()))
    save_model(root / "camera_only.pt", build_sam4d(tiny_config(), variant="camera-only"))
    save_model(root / "lidar_only.pt", build_sam4d(tiny_config(), variant="lidar-only"))
    shutil.copy(root / "tiny.pt", root / "trunc.pt")
    _truncate(root / "trunc.pt")
    (root / "garbage.pt").write_bytes(b"this is not a checkpoint")
    ckpt = torch.load(root / "tiny.pt", weights_only=False)
    torch.save({**ckpt, "config": {**ckpt["config"], "bogus": 1}}, root / "unknown.pt")
    torch.save({"weights": {}}, root / "notckpt.pt")
    (root / "afile").write_text("a file, not a folder")
    return root


def _folder_cases(cmd: str, argv: list[str], names: list[str]) -> list:
    """Rows for ``cmd`` given each broken folder of ``names`` where ``argv`` has ``{dir}``."""
    expect = {
        "missing": ("missing", "no such folder"),
        "format": ("format/meta.json", "expected 'sam4d-lite-sequence'"),
        "version": ("version/meta.json", "this reader supports version 1"),
        "badjson": ("badjson/meta.json", "not valid JSON"),
        "badcam": ("badcam/meta.json", "field 'cameras' is malformed"),
        "trunc": ("trunc/frame_0001.npz", "not a readable frame file"),
        "noframe": ("noframe/frame_0001.npz", "frame file missing"),
        "nan": ("nan/frame_0001.npz", "lidar_to_world is not a finite rigid 4x4"),
    }
    return [pytest.param(cmd, [a.replace("{dir}", "{root}/" + n) for a in argv], *expect[n], id=f"{cmd}-{n}")
            for n in names]


def _checkpoint_cases(cmd: str, argv: list[str], names: list[str], *, foreign: tuple | None = None) -> list:
    """Rows for ``cmd`` given each bad checkpoint of ``names`` where ``argv`` has ``{ckpt}``;
    ``foreign``: (file, message) of a checkpoint of another config."""
    expect = {
        "missing.pt": "not found",
        "trunc.pt": "not a readable checkpoint (truncated or corrupt",
        "garbage.pt": "not a readable checkpoint (truncated or corrupt",
        "unknown.pt": "checkpoint config has unknown fields ['bogus']",
        "notckpt.pt": "expected keys 'config' and 'model'",
    }
    rows = [(n, expect[n]) for n in names] + ([foreign] if foreign else [])
    return [pytest.param(cmd, [a.replace("{ckpt}", "{root}/" + n) for a in argv], n, msg, id=f"{cmd}-{n}")
            for n, msg in rows]


ALL_FOLDERS = ["missing", "format", "version", "badjson", "badcam", "trunc", "noframe", "nan"]
SOME_FOLDERS = ["missing", "version", "trunc", "nan"]
ALL_CKPTS = ["missing.pt", "trunc.pt", "garbage.pt", "unknown.pt", "notckpt.pt"]
NEEDS_BOTH = ("camera_only.pt", "expected both 'img' and 'pts'")

# (command, argv with {root} / {out} / {dir} / {ckpt}, the file the message names, what it says)
CASES = [
    *_folder_cases("synth-view", ["view", "{dir}", "--save", "{out}"], ALL_FOLDERS),
    pytest.param("synth-generate", ["generate", "--seed", "1", "--frames", "1", "--out", "{root}/afile"],
                 "afile", "is a file, expected a folder", id="synth-generate-out-is-a-file"),
    pytest.param("synth-generate", ["generate", "--seed", "1", "--size", "32by24", "--out", "{out}"],
                 "--size", "expected WxH", id="synth-generate-bad-size"),
    *_folder_cases("synth-snapshot", ["snapshot", "--dir", "{dir}", "--frame", "1", "--out", "{out}"],
                   ["trunc", "nan"]),
    *_folder_cases("engine", ["engine", "--data", "{dir}", "--out", "{out}", "--no-report"], SOME_FOLDERS + ["format"]),
    *_checkpoint_cases("engine", ["engine", "--data", "{root}/good", "--out", "{out}", "--vfm", "model",
                                  "--checkpoint", "{ckpt}"], ["trunc.pt", "unknown.pt"],
                       foreign=("lidar_only.pt", "--vfm model needs one with the camera")),
    *_folder_cases("train", ["train", "--data", "{dir}", "--out", "{out}", "--no-rerun"], SOME_FOLDERS),
    *_folder_cases("train", ["train", "--labels", "pseudo", "{dir}", "--out", "{out}", "--no-rerun"], ["badjson"]),
    *_checkpoint_cases("train", ["train", "--data", "{root}/good", "--init", "{ckpt}", "--out", "{out}", "--no-rerun"],
                       ["missing.pt", "trunc.pt", "unknown.pt"]),
    pytest.param("train", ["train", "--data", "{root}/good", "--out", "{out}", "--no-rerun"], "good",
                 "fewer than the recipe's clip_len", id="train-too-short"),
    *_folder_cases("evaluate", ["evaluate", "--data", "{dir}", "--checkpoint", "{root}/tiny.pt", "--json", "{out}"],
                   SOME_FOLDERS),
    *_checkpoint_cases("evaluate", ["evaluate", "--data", "{root}/good", "--checkpoint", "{ckpt}", "--json", "{out}"],
                       ALL_CKPTS, foreign=("camera_only.pt", "--variant sam4d needs ['img', 'pts']")),
    pytest.param("evaluate", ["evaluate", "--data", "{root}/good", "--checkpoint", "{root}/tiny.pt",
                              "--variant", "camera-only", "--json", "{out}"], "tiny.pt",
                 "--variant camera-only needs ['img']", id="evaluate-full-model-as-camera-only"),
    *_checkpoint_cases("demo", ["demo", "--checkpoint", "{ckpt}", "--frames", "2", "--out", "{out}"], ALL_CKPTS,
                       foreign=NEEDS_BOTH),
    *_folder_cases("annotate", ["annotate", "{dir}", "--checkpoint", "{root}/tiny.pt", "--out", "{out}"],
                   ["version", "badjson", "trunc", "nan"]),
    pytest.param("annotate", ["annotate", "{root}/missing", "--out", "{out}"], "missing", "does not exist",
                 id="annotate-missing"),
    *_checkpoint_cases("annotate", ["annotate", "{root}/good", "--checkpoint", "{ckpt}", "--out", "{out}"],
                       ["trunc.pt"], foreign=NEEDS_BOTH),
    *_folder_cases("scene", ["scene", "{dir}"], ["version", "trunc", "nan", "badcam"]),
]


@pytest.fixture
def no_servers(monkeypatch):
    """The browser apps fail the test instead of starting a server."""
    from sam4d_lite.apps import annotator, scene_viewer

    def refuse(*args, **kwargs):
        raise AssertionError("bad input reached the server start")

    monkeypatch.setattr(annotator, "AnnotatorApp", refuse)
    monkeypatch.setattr(scene_viewer.SceneViewer, "_start", refuse)


def _run(cmd: str, argv: list[str]) -> int:
    """``python -m data_synth`` or ``sam4d-lite`` on ``argv``: the return value, or the exit code."""
    try:
        return synth_main(argv) if cmd.startswith("synth-") else cli_main(argv)
    except SystemExit as e:
        return e.code


@pytest.mark.parametrize("cmd, argv, names, says", CASES)
def test_bad_input_is_one_line_and_exit_code_2(cmd, argv, names, says, root, tmp_path, capsys, no_servers):
    out = tmp_path / "out"
    rc = _run(cmd, [a.replace("{root}", str(root)).replace("{out}", str(out)) for a in argv])
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert rc == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "error:" in lines[0] and names in lines[0] and says in lines[0], lines[0]
    assert not out.exists(), f"{out} was written"


@pytest.mark.parametrize("argv, names, says", [
    (["data_synth", "view", "{root}/nan", "--save", "{out}"], "nan/frame_0001.npz", "not a finite rigid 4x4"),
    (["sam4d_lite.cli", "demo", "--checkpoint", "{root}/trunc.pt", "--out", "{out}"], "trunc.pt",
     "not a readable checkpoint"),
])
def test_a_real_process_exits_2_with_one_line(argv, names, says, root, tmp_path):
    out = tmp_path / "out"
    argv = [a.replace("{root}", str(root)).replace("{out}", str(out)) for a in argv]
    r = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.splitlines()) == 1 and names in r.stderr and says in r.stderr, r.stderr
    assert not out.exists()
