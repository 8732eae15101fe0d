"""Albedo palettes of the two city looks (RGB in [0, 1]); the renderer shades them.

Objects draw a base colour from a list and jitter it, so no two buildings or cars look alike.
"""

from __future__ import annotations

import numpy as np

PALETTES: dict[str, dict] = {
    "default": dict(
        road=(0.22, 0.22, 0.24), marking=(0.92, 0.92, 0.9), centre_line=(0.95, 0.78, 0.15),
        sidewalk=(0.62, 0.61, 0.58), curb=(0.75, 0.75, 0.73), terrain=(0.33, 0.45, 0.22),
        buildings=[(0.72, 0.70, 0.66), (0.55, 0.32, 0.26), (0.80, 0.76, 0.62), (0.45, 0.47, 0.52),
                   (0.62, 0.55, 0.48), (0.85, 0.84, 0.82), (0.38, 0.42, 0.45)],
        window=(0.16, 0.2, 0.27), trunk=(0.36, 0.25, 0.16),
        foliage=[(0.20, 0.42, 0.14), (0.28, 0.50, 0.18), (0.16, 0.34, 0.12)],
        pole=(0.38, 0.40, 0.42), lamp=(0.95, 0.93, 0.8),
        cars=[(0.92, 0.92, 0.92), (0.08, 0.08, 0.09), (0.6, 0.62, 0.65), (0.65, 0.08, 0.07),
              (0.1, 0.2, 0.55), (0.12, 0.3, 0.18), (0.9, 0.7, 0.1)],
        sky_zenith=(0.30, 0.50, 0.85), sky_horizon=(0.78, 0.86, 0.95),
    ),
    "nuscenes-like": dict(
        road=(0.34, 0.33, 0.31), marking=(0.95, 0.95, 0.95), centre_line=(0.95, 0.95, 0.95),
        sidewalk=(0.72, 0.62, 0.52), curb=(0.58, 0.56, 0.52), terrain=(0.45, 0.48, 0.28),
        buildings=[(0.82, 0.66, 0.46), (0.72, 0.50, 0.36), (0.90, 0.85, 0.72), (0.60, 0.64, 0.60),
                   (0.78, 0.74, 0.66), (0.52, 0.36, 0.30)],
        window=(0.25, 0.3, 0.3), trunk=(0.30, 0.22, 0.14),
        foliage=[(0.30, 0.45, 0.16), (0.40, 0.52, 0.20)],
        pole=(0.25, 0.27, 0.26), lamp=(0.9, 0.85, 0.65),
        cars=[(0.85, 0.85, 0.8), (0.2, 0.2, 0.22), (0.5, 0.5, 0.5), (0.55, 0.15, 0.1),
              (0.2, 0.35, 0.4), (0.75, 0.65, 0.45)],
        sky_zenith=(0.45, 0.58, 0.78), sky_horizon=(0.92, 0.86, 0.76),
    ),
}


def jitter(rng: np.random.Generator, color, amount: float = 0.08) -> tuple[float, float, float]:
    """``color`` with a small brightness and hue perturbation, clipped to [0, 1]."""
    c = np.asarray(color, np.float64) * rng.uniform(1 - amount, 1 + amount) + rng.normal(0, amount / 3, 3)
    return tuple(np.clip(c, 0, 1).tolist())


def pick(rng: np.random.Generator, colors, amount: float = 0.08) -> tuple[float, float, float]:
    return jitter(rng, colors[rng.integers(len(colors))], amount)
