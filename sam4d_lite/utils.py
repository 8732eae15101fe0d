"""Small helpers shared across sam4d-lite."""

from __future__ import annotations

import os
import platform

from torch import nn

__all__ = ["count_parameters", "machine_info"]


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
