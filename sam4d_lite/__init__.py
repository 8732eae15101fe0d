"""sam4d-lite: a compact, readable SAM4D (ICCV 2025) for teaching and prototyping on a CPU."""

import os

__version__ = "0.1.0"

# MKL, the CPU build of torch's BLAS, promises bit-equal results from one run to the next only in
# its conditional numerical reproducibility mode; otherwise a matrix product may take another code
# path when its operands sit at another memory alignment (numpy arrays, 16-byte aligned, can reach
# torch without a copy, at addresses that differ between processes). Two processes of one training command
# parted in the loss's last bits at step 25 of 300 (docs/HISTORY.md, session 26). MKL reads this at
# its first call, so it is set before this package runs one; a value already set is kept. Measured
# cost: none (a stage-2 step 2.93-3.01 s without it, 2.79-3.08 s with it, session 27).
os.environ.setdefault("MKL_CBWR", "AUTO")


def __getattr__(name):
    # Lazy so that `import sam4d_lite.metrics` does not pay for building the model's imports.
    if name == "SAM4DPredictor":
        from .predictor import SAM4DPredictor

        return SAM4DPredictor
    raise AttributeError(name)
