"""sam4d-lite: a compact, readable SAM4D (ICCV 2025) for teaching and prototyping on a CPU."""

__version__ = "0.1.0"


def __getattr__(name):
    # Lazy so that `import sam4d_lite.metrics` does not pay for building the model's imports.
    if name == "SAM4DPredictor":
        from .predictor import SAM4DPredictor

        return SAM4DPredictor
    raise AttributeError(name)
