"""sam4d-lite: a compact, readable SAM4D (ICCV 2025) for teaching and prototyping on a CPU."""

import os

__version__ = "0.3.0"

# MKL, the CPU build of torch's BLAS, promises bit-equal results from one run to the next only in
# its conditional numerical reproducibility mode; otherwise a matrix product may take another code
# path when its operands sit at another memory alignment, and two processes of one training
# command part in the loss's last bits. MKL reads this at its first call, so it is set before this
# package runs one; a value already set is kept.
os.environ.setdefault("MKL_CBWR", "AUTO")


def __getattr__(name):
    # Lazy so that `import sam4d_lite.metrics` does not pay for building the model's imports.
    if name == "SAM4DPredictor":
        from .predictor import SAM4DPredictor

        return SAM4DPredictor
    raise AttributeError(name)
