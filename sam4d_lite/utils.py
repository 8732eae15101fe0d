"""Small helpers shared across sam4d-lite."""

from __future__ import annotations

import os
import platform
import sys
from contextlib import contextmanager
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # only a type hint: the command line imports this module before torch
    from torch import nn

__all__ = ["count_parameters", "machine_info", "one_line_errors"]


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters of ``module`` (only those with ``requires_grad`` if ``trainable_only``)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def machine_info() -> dict:
    """What a timing was measured on, for benchmark JSON: 2-core CPUs here differ by up to ~2x in
    speed (the predictor bench measured 265 and 143 ms a frame on two of them, same code), so a
    timing is only comparable to one taken on the same CPU."""
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpu": cpu, "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__, "python": platform.python_version(),
            "load_average_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None}


@contextmanager
def one_line_errors(prog: str):
    """Bad input to a command as one line, ``PROG: error: MESSAGE`` on stderr, and exit code 2
    (argparse's code for a usage error), with no traceback.

    Covers ``ValueError`` and ``OSError`` (``FileNotFoundError`` among them): the library raises
    these for a bad argument, folder or file, and its messages name it and say what was expected.
    ``SAM4D_TRACEBACK=1`` in the environment lets the exception through, traceback and all (a bug
    that raises ``ValueError`` in the middle of a run looks like bad input otherwise).
    """
    try:
        yield
    except (ValueError, OSError) as e:
        if os.environ.get("SAM4D_TRACEBACK"):
            raise
        sys.stderr.write(f"{prog}: error: {' '.join(str(e).split()) or type(e).__name__}\n")
        sys.stderr.flush()
        raise SystemExit(2) from None
