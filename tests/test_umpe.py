"""Tests of sam4d_lite.modeling.umpe: sine encodings, the shared 3D MLP (Eq. 1-5), lifting and depth bins."""

import math

import numpy as np
import pytest
import torch

from sam4d_lite.modeling.geometry import project
from sam4d_lite.modeling.umpe import UMPE, SinPE2D, SinPE3D, sine_encoding


def front_camera() -> tuple[np.ndarray, np.ndarray]:
    K = np.array([[120.0, 0.0, 64.0], [0.0, 110.0, 60.0], [0.0, 0.0, 1.0]])
    c2l = np.eye(4)
    # camera z forward = LiDAR x, camera x right = LiDAR -y, camera y down = LiDAR -z
    c2l[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c2l[:3, 3] = [1.5, 0.1, 1.6]
    return K, c2l


def precedence_bug_encoding(x: torch.Tensor, num_feats: int, temperature: float = 10000.0) -> torch.Tensor:
    """The public code's slip, written out: ``t ** 2 * (i // 2) / n``, not ``t ** (2 * (i // 2) / n)``."""
    i = torch.arange(num_feats, dtype=x.dtype)
    dim_t = temperature**2 * (i // 2) / num_feats
    dim_t[dim_t == 0] = 1.0  # i = 0, 1 would divide by zero; be generous to the buggy version
    angles = x[..., None] * 2 * math.pi / dim_t
    return torch.stack((angles[..., 0::2].sin(), angles[..., 1::2].cos()), dim=-1).flatten(-3)


def sine_checks(enc_fn, num_feats: int) -> dict:
    """What a sine encoding with distinct frequencies must show, measured from its outputs only."""
    h = 1e-6
    x0 = torch.zeros(1, 1, dtype=torch.float64)
    # d/dx sin(f x) at 0 is f: the sin channels' slopes are the frequencies.
    freqs = (enc_fn(x0 + h, num_feats) - enc_fn(x0, num_feats))[0, 0::2] / h
    ratios = freqs[:-1] / freqs[1:]
    sweep = torch.linspace(0, 1, 512, dtype=torch.float64)[:, None]
    s = torch.linalg.svdvals(enc_fn(sweep, num_feats))
    tokens = (torch.arange(64, dtype=torch.float64)[:, None] + 0.5) / 64  # a 64-token row
    adjacent = (enc_fn(tokens[1:], num_feats) - enc_fn(tokens[:-1], num_feats)).abs().amax(-1)
    return {
        "freqs": freqs,
        "geometric": bool(
            torch.allclose(ratios, torch.full_like(ratios, 10000.0 ** (2 / num_feats)), rtol=1e-3)
        ),
        "useful": int((freqs > 1e-3).sum()),  # frequencies that vary at all over [0, 1]
        # Over [0, 1] the slowest sinusoids are locally polynomial, so the numerical rank is
        # ~num_feats/2 + 1 rather than num_feats, even with every frequency distinct.
        "rank": int((s > 1e-8 * s[0]).sum()),
        "adjacent_min": float(adjacent.min()),
    }


def test_sine_frequencies_are_distinct_and_geometric():
    n = 16
    c = sine_checks(sine_encoding, n)
    f = c["freqs"]
    assert torch.all(f[1:] < f[:-1]), "frequencies must strictly decrease"
    assert c["geometric"] and f[0] == pytest.approx(2 * math.pi, rel=1e-4)
    assert c["useful"] == n // 2 and c["rank"] >= n // 2
    assert c["adjacent_min"] > 0.05  # neighbouring tokens differ at the finest scale

    # The same checks catch the operator-precedence bug: one frequency left, low rank.
    bug = sine_checks(precedence_bug_encoding, n)
    assert not bug["geometric"] and bug["useful"] == 1 and bug["rank"] <= 4


def test_sine_encoding_layout_and_bounds():
    x = torch.rand(5, 3)
    enc = sine_encoding(x, 8)
    assert enc.shape == (5, 24) and enc.abs().max() <= 1.0
    # axis i owns channels [8 i, 8 i + 8): changing only y leaves x's and z's channels alone
    x2 = x.clone()
    x2[:, 1] += 0.3
    diff = (sine_encoding(x2, 8) - enc).abs().amax(0)
    assert diff[:8].max() == 0 and diff[16:].max() == 0 and diff[8:16].max() > 0
    with pytest.raises(ValueError, match="num_feats"):
        sine_encoding(x, 7)


def test_sinpe_pads_odd_widths_with_zeros():
    pe2, pe3 = SinPE2D(d_model=50), SinPE3D(d_model=50, point_range=((-40, 40), (-40, 40), (-3, 5)))
    a, b = pe2(torch.rand(4, 2)), pe3(torch.randn(4, 3) * 10)
    assert a.shape == (4, 50) and b.shape == (4, 50)
    assert a[:, 48:].abs().max() == 0 and b[:, 48:].abs().max() == 0  # 2*24 and 3*16 used
    assert SinPE3D(d_model=64, point_range=((-40, 40), (-40, 40), (-3, 5)))(torch.zeros(1, 3)).shape == (
        1,
        64,
    )


def test_pixel_and_point_that_it_sees_get_the_same_3d_encoding():
    K, c2l = front_camera()
    xyz = torch.tensor([[14.3, -2.1, 0.7]])
    uv, z = project(xyz, K, c2l)
    assert 0 < uv[0, 0] < 128 and 0 < uv[0, 1] < 120 and z[0] > 0
    torch.manual_seed(0)
    umpe = UMPE(depth_range=(float(z[0]), 60.0))  # bin 0 is the point's true depth
    xyz_bins = umpe.lift_pixels(uv, K, c2l)  # (1, K, 3)
    assert torch.allclose(xyz_bins[0, 0], xyz[0], atol=1e-5)
    # Same 3D point -> the same input to the ONE shared MLP ...
    assert torch.allclose(umpe.mlp_3d.featurise(xyz_bins[:, 0]), umpe.mlp_3d.featurise(xyz), atol=1e-5)
    onehot = torch.zeros(1, umpe.num_bins)
    onehot[0, 0] = 1.0
    uv_norm = uv / torch.tensor([128.0, 120.0])
    img_3d = umpe.encode_img(uv_norm, xyz_bins, onehot) - umpe.sin_pe_2d(uv_norm)
    pts_3d = umpe.encode_pts(xyz) - umpe.sin_pe_3d(xyz)
    # ... and the same 3D term of the encoding, in both modalities.
    assert torch.allclose(img_3d, pts_3d, atol=1e-5)
    assert torch.allclose(img_3d, umpe.mlp_3d(xyz), atol=1e-5)
    # A wrong depth is a different 3D position, hence a different encoding.
    wrong = torch.roll(onehot, 3, dims=1)
    assert (umpe.encode_img(uv_norm, xyz_bins, wrong) - umpe.sin_pe_2d(uv_norm) - pts_3d).abs().max() > 1e-3


def test_lift_grid_then_project_returns_token_centres():
    K, c2l = front_camera()
    umpe = UMPE()
    h, w, H, W = 4, 6, 64, 96
    uv_norm, xyz_bins = umpe.lift_grid(h, w, K, c2l, (H, W))
    assert uv_norm.shape == (h * w, 2) and xyz_bins.shape == (h * w, umpe.num_bins, 3)
    rows, cols = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    centres = torch.stack([(cols + 0.5) * W / w, (rows + 0.5) * H / h], -1).reshape(-1, 2).double()
    uv, z = project(xyz_bins.double(), K, c2l)
    assert torch.allclose(uv, centres[:, None].expand_as(uv), atol=1e-3)
    assert torch.allclose(z, umpe.depth_values.expand_as(z), rtol=1e-5)
    assert torch.allclose(uv_norm.double() * torch.tensor([W, H]), centres, atol=1e-4)


def test_encodings_bounded_and_deterministic():
    torch.manual_seed(3)
    a = UMPE()
    torch.manual_seed(3)
    b = UMPE()
    xyz = torch.cat([torch.randn(100, 3) * 20, torch.randn(20, 3) * 1e4])  # in and far out of range
    ea = a.encode_pts(xyz)
    assert torch.equal(ea, b.encode_pts(xyz)) and torch.equal(ea, a.encode_pts(xyz))
    # Rigorous bound: |features| <= 2, so |MLP| <= |W2| (2 |W1| 1 + |b1|) + |b2|, and |sin| <= 1.
    lin1, lin2 = a.mlp_3d.net[0], a.mlp_3d.net[2]
    hidden = 2 * lin1.weight.abs().sum(1) + lin1.bias.abs()
    bound = lin2.weight.abs() @ hidden + lin2.bias.abs() + 1.0
    assert torch.isfinite(ea).all() and (ea.abs() <= bound + 1e-5).all()
    K, c2l = front_camera()
    feats = torch.randn(1, 64, 3, 4)
    pa, *_ = a.encode_image_tokens(feats, K, c2l, 64)
    pb, *_ = b.encode_image_tokens(feats, K, c2l, 64)
    assert pa.shape == (1, 12, 64) and torch.equal(pa, pb) and torch.isfinite(pa).all()


def test_depth_weights_and_bilinear_sampling():
    torch.manual_seed(1)
    umpe = UMPE(d_model=32, depth_bins=5)
    feats = torch.randn(2, 32, 3, 4)
    w0 = umpe.depth_weights(feats)
    assert torch.allclose(w0, torch.full_like(w0, 0.2))  # zero-initialised head: uniform
    torch.nn.init.normal_(umpe.depth_head.weight)
    w = umpe.depth_weights(feats)
    assert w.shape == (2, 12, 5) and torch.allclose(w.sum(-1), torch.ones(2, 12))
    uv_norm, _ = umpe.lift_grid(3, 4, *front_camera(), (48, 64))
    assert torch.allclose(umpe.sample_depth_weights(w, (3, 4), uv_norm), w, atol=1e-6)
    mid = (uv_norm[0] + uv_norm[1]) / 2  # halfway between tokens (0,0) and (0,1)
    s = umpe.sample_depth_weights(w, (3, 4), mid[None])
    assert torch.allclose(s[:, 0], (w[:, 0] + w[:, 1]) / 2, atol=1e-6)
    assert torch.equal(umpe.depth_bin_targets(umpe.depth_values), torch.arange(5))


def test_bad_shapes_name_the_argument():
    umpe = UMPE()
    with pytest.raises(ValueError, match="xyz"):
        umpe.encode_pts(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="weights"):
        umpe.encode_img(torch.zeros(4, 2), torch.zeros(4, 8, 3), torch.zeros(4, 7))
    with pytest.raises(ValueError, match="uv_norm"):
        umpe.encode_img(torch.zeros(4, 3), torch.zeros(4, 8, 3), torch.zeros(4, 8))
    with pytest.raises(ValueError, match="point_range"):
        UMPE(point_range=((1, 0), (0, 1), (0, 1)))
    with pytest.raises(ValueError, match="feats"):
        umpe.depth_weights(torch.zeros(1, 32, 2, 2))
