"""Notebook 03 (UMPE): ``sine_encoding``, the sinusoidal position encoding, graded against
``umpe.sine_encoding``; ``lift``, pixels with depths into the LiDAR frame (Eq. 2), graded against
``geometry.lift``."""

from __future__ import annotations

import math

import numpy as np
import torch

from ..modeling import geometry, umpe
from ..modeling.geometry import lift
from .checker import Exercise, _camera_to_lidar, _intrinsics, register


def sine_inputs(rng, trial):
    """One to three coordinates per point (k = 1, 2, 3 in turn), both temperatures in turn."""
    if trial == 0:
        return (torch.tensor([[0.0], [0.25], [1.0]]), 4), {}
    k = 1 + trial % 3
    x = torch.from_numpy(rng.random((int(rng.integers(2, 30)), k)).astype(np.float32))
    return (x, int(rng.choice([4, 6, 8, 16, 32]))), {"temperature": (100.0, 10000.0)[trial % 2]}


def _sine(x, freqs, interleave=True, axes_contiguous=True):
    a = x.float()[..., None] * freqs  # (..., k, num_feats / 2)
    if not interleave:
        return torch.cat((a.sin(), a.cos()), -1).flatten(-2)
    enc = torch.stack((a.sin(), a.cos()), -1)  # (..., k, num_feats / 2, 2)
    return enc.flatten(-3) if axes_contiguous else enc.transpose(-3, -2).flatten(-3)


def _freqs(num_feats, temperature, scale=2 * math.pi):
    j = torch.arange(num_feats // 2, dtype=torch.float32)
    return scale / temperature ** (2 * j / num_feats)


def sine_precedence_bug(x, num_feats, temperature=10000.0):
    # The SAM4D public code's dim_t: `temperature ** 2 * j / num_feats` (** binds first).
    j = torch.arange(num_feats // 2, dtype=torch.float32)
    return _sine(x, 2 * math.pi / (temperature**2 * j / num_feats))


def sine_not_interleaved(x, num_feats, temperature=10000.0):
    return _sine(x, _freqs(num_feats, temperature), interleave=False)


def sine_axes_mixed(x, num_feats, temperature=10000.0):
    return _sine(x, _freqs(num_feats, temperature), axes_contiguous=False)


def sine_no_scale(x, num_feats, temperature=10000.0):
    return _sine(x, _freqs(num_feats, temperature, scale=1.0))


register(
    Exercise(
        "sine_encoding",
        umpe.sine_encoding,
        sine_inputs,
        notebook="03_umpe",
        rtol=1e-4,
        atol=1e-5,
        summary="sine_encoding(x (...,k) in [0,1], num_feats, temperature) -> (..., k*num_feats): per "
        "coordinate, interleaved sin/cos of x * 2pi / temperature ** (2j / num_feats)",
        mistakes=(
            (
                sine_precedence_bug,
                (
                    "that is the SAM4D public code's precedence bug: `temperature ** 2 * j / "
                    "num_feats` is (temperature**2) * j / num_feats; write "
                    "temperature ** (2 * j / num_feats)"
                ),
            ),
            (
                sine_not_interleaved,
                (
                    "channels interleave sin and cos per frequency: sin f0, cos f0, sin f1, "
                    "... (torch.stack(..., -1).flatten), not all sines then all cosines"
                ),
            ),
            (
                sine_axes_mixed,
                (
                    "each coordinate's num_feats channels are contiguous: all of x[..., 0]'s channels, then "
                    "x[..., 1]'s, not the coordinates interleaved per frequency"
                ),
            ),
            (
                sine_no_scale,
                (
                    "the frequencies are 2 pi / temperature ** (2j / num_feats): the fastest makes one period "
                    "over [0, 1]"
                ),
            ),
        ),
    )
)

# -- lift


def lift_inputs(rng, trial):
    K, c2l = _intrinsics(rng), _camera_to_lidar(rng)
    n = 3 if trial == 0 else int(rng.integers(5, 200))
    uv = np.stack([rng.uniform(0, 255, n), rng.uniform(0, 191, n)], 1)
    return (uv, rng.uniform(1, 60, n), K, c2l), {}


def lift_no_depth(uv, depth, K, c2l):
    return lift(uv, np.ones_like(depth), K, c2l)


def lift_inverse_extrinsic(uv, depth, K, c2l):
    return lift(uv, depth, K, geometry.se3_inverse(c2l))


def lift_range_depth(uv, depth, K, c2l):
    ray = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(K).T
    return lift(uv, depth / np.linalg.norm(ray, axis=1), K, c2l)  # the point at distance d on the ray


register(
    Exercise(
        "lift",
        lift,
        lift_inputs,
        notebook="03_umpe",
        rtol=1e-6,
        atol=1e-6,
        summary="lift(uv (N,2), depth (N,), K, camera_to_lidar) -> (N,3): Eq. 2, "
        "T_c^l K^-1 [u d, v d, d, 1]^T",
        mistakes=(
            (lift_no_depth, "the ray K^-1 [u, v, 1] is the point at depth 1: multiply by the depth d"),
            (
                lift_inverse_extrinsic,
                "camera_to_lidar already maps camera points into the LiDAR frame; do not invert it",
            ),
            (
                lift_range_depth,
                (
                    "depth is the camera z-depth, not the distance along the ray: K^-1 [u, v, 1] already has "
                    "z = 1, scale it by d without normalising it"
                ),
            ),
        ),
    )
)
