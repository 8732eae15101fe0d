"""What every notebook in ``notebooks/`` shares: its arguments, its Rerun recording, its figures.

    from sam4d_lite import notebook as nb
    args = nb.start("03_umpe", __doc__)          # --quick, --checkpoint, --out and Rerun's flags
    ...
    nb.figure(fig, "sinpe")                        # out/notebooks/03_umpe_sinpe.png, and in Rerun
    nb.finish(args)

Rerun's script flags come from ``rr.script_add_args``: ``--save FILE``, ``--serve`` (web viewer),
``--connect`` (a running viewer), ``--stdout``. With none of them a notebook saves
``out/notebooks/NN_name.rrd`` instead of spawning a viewer (the machines this kit runs on are
headless); open it with ``rerun out/notebooks/NN_name.rrd``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

__all__ = ["figure", "finish", "image", "load_predictor", "matplotlib", "out_path", "print_table", "section", "start"]

DEFAULT_OUT = Path("out/notebooks")
_state: dict = {}


def start(
    name: str, doc: str | None = None, argv: list[str] | None = None, add_arguments=None
) -> argparse.Namespace:
    """Parse the notebook's arguments, open its Rerun recording and log ``doc`` as its description.

    ``add_arguments(parser)`` may add the notebook's own flags. Returns the parsed arguments; the
    notebook's name is ``args.name`` and its output folder ``args.out`` (created).
    """
    import rerun as rr

    first = (doc or name).strip().splitlines()[0]
    p = argparse.ArgumentParser(prog=f"python notebooks/{name}.py", description=first)
    p.add_argument("--quick", action="store_true", help="small sizes, a few seconds (what CI runs)")
    p.add_argument("--checkpoint", default=None, help="model checkpoint (default: the shipped one)")
    p.add_argument("--out", default=str(DEFAULT_OUT), help="folder for PNGs (and the default recording)")
    if add_arguments is not None:
        add_arguments(p)
    rr.script_add_args(p)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    args.name = name
    args.out = Path(args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    if not (args.save or args.serve or args.connect or args.stdout):
        args.save = str(args.out / f"{name}.rrd")  # headless machines: a file, not a spawned viewer
    if args.save:
        Path(args.save).parent.mkdir(parents=True, exist_ok=True)
    rr.script_setup(args, f"sam4d_lite_{name}")
    if doc:
        rr.log("notebook", rr.TextDocument(doc.strip(), media_type=rr.MediaType.MARKDOWN), static=True)
    _state.update(name=name, out=args.out)
    mode = "quick" if args.quick else "full"
    print(f"{name} ({mode} mode); recording -> {args.save or 'the Rerun viewer'}")
    return args


def finish(args: argparse.Namespace) -> None:
    """Close the recording (``--serve`` keeps serving until Ctrl-C) and say where it is."""
    import rerun as rr

    if args.save:
        print(f"\nrecording: {args.save}   (open it with: rerun {args.save})")
    rr.script_teardown(args)


def section(title: str) -> None:
    """A visible header in the notebook's printed output."""
    print(f"\n── {title} " + "─" * max(0, 74 - len(title)))


def print_table(rows: list[dict] | list[list], headers: list[str] | None = None, fmt: str = ".3g") -> None:
    """Print rows (dicts sharing keys, or lists under ``headers``) as an aligned table."""
    if rows and isinstance(rows[0], dict):
        headers = headers or list(rows[0])
        rows = [[r.get(h) for h in headers] for r in rows]

    def cell(v):
        if v is None:
            return "-"
        if isinstance(v, (float, np.floating)):
            return format(float(v), fmt)
        return str(v)

    cells = [[cell(v) for v in r] for r in rows]
    widths = [
        max(len(str(h)), *(len(r[i]) for r in cells)) if cells else len(str(h)) for i, h in enumerate(headers)
    ]
    print("  ".join(str(h).rjust(w) for h, w in zip(headers, widths)))
    for r in cells:
        print("  ".join(c.rjust(w) for c, w in zip(r, widths)))


def out_path(suffix: str) -> Path:
    """``out/notebooks/NN_name_<suffix>`` (the current notebook's output folder)."""
    return Path(_state.get("out", DEFAULT_OUT)) / f"{_state.get('name', 'notebook')}_{suffix}"


def figure(fig, name: str, entity: str | None = None) -> Path:
    """Save a matplotlib figure as ``out/notebooks/NN_name_<name>.png`` and log it to Rerun."""
    import matplotlib.pyplot as plt

    path = out_path(f"{name}.png")
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    image(path, entity or f"figures/{name}")
    return path


def image(path_or_array, entity: str) -> None:
    """Log a PNG file (or an RGB array) to Rerun as an image; print where a PNG is."""
    import rerun as rr

    if isinstance(path_or_array, (str, Path)):
        import cv2

        rgb = cv2.imread(str(path_or_array), cv2.IMREAD_COLOR)[..., ::-1]
        print(f"figure: {path_or_array}")
    else:
        rgb = path_or_array
    rr.log(entity, rr.Image(np.ascontiguousarray(rgb)), static=True)


def matplotlib():
    """pyplot with the headless backend."""
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def load_predictor(checkpoint: str | Path | None = None, device: str = "cpu"):
    """The trained predictor, or an untrained one with a warning when there is no checkpoint.

    Returns ``(predictor, trained)``. The untrained fallback lets a notebook run to its end (and
    a student who deleted the file keep going), but its masks are meaningless.
    """
    import torch

    from .modeling.model import SAM4DLite
    from .predictor import DEFAULT_CHECKPOINT, SAM4DPredictor

    path = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
    if path.is_file():
        predictor = SAM4DPredictor.from_checkpoint(path, device=device)
        print(f"model: trained checkpoint {path}")
        return predictor, True
    print(
        f"WARNING: no checkpoint at {path}; using an untrained SAM4DLite(): the masks below will be "
        "meaningless.\n         Train one with `python -m sam4d_lite.train --out runs/lite` and pass "
        "--checkpoint runs/lite/last.pt."
    )
    torch.manual_seed(0)
    return SAM4DPredictor(SAM4DLite(), device=device), False
