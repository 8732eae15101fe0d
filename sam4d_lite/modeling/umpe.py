"""Unified Multi-modal Positional Encoding, UMPE (Sec. 4.3, Eq. 1-5 of the paper).

Both modalities get a *modality-specific* sinusoidal prior plus a *shared* 3D encoding:

    P_img(u, v) = SinPE2D(u, v) + sum_k w_k(u, v) MLP(x_k),  x_k = T_c^l K^-1 [u d_k, v d_k, d_k, 1]^T
    P_pts(x)    = SinPE3D(x)    + MLP(x)

The MLP is one module, ``UMPE.mlp_3d``, applied to both (Eq. 3 and Eq. 5): an image token and the
LiDAR point it sees get the same 3D term, which is what lets cross-modal attention (Eq. 7) and
cross-modal prompts match positions across sensors.

"A set of depths D(u, v)" (Eq. 2): as in Lift-Splat-Shoot, each image token is lifted at K fixed
depth bins d_1..d_K and a 1x1 conv on the stride-16 image features (``depth_head``) predicts a
softmax distribution ``w`` over the bins; the 3D term is the expectation of the MLP's output
under that distribution. Bins are log-spaced in depth (default 8 bins from 2 to 60 m): a token's
footprint grows linearly with depth, so a constant *relative* depth step spends the bins evenly
over what an image can resolve, whereas uniform-in-depth bins waste most of them far away and
uniform-in-inverse-depth bins crowd them within a few metres of the camera.

Pixel conventions: ``uv`` are pixels of the model's (resized) image, pixel column j covering
[j, j+1) so its centre is j + 0.5; ``uv_norm = uv / (W, H)`` lies in [0, 1]. Stride-16 token
(r, c) is centred at ((c + 0.5) * W / w, (r + 0.5) * H / h) and tokens are flattened row-major,
matching ``feats.flatten(2)`` of a (B, D, h, w) map. Depths are camera z-depths (what
``geometry.project`` returns), not ray lengths.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .geometry import lift

__all__ = ["MLP3D", "UMPE", "SinPE2D", "SinPE3D", "log_depth_bins", "sine_encoding"]

PointRange = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]


def _check_last_dim(x: Tensor, k: int, name: str) -> None:
    if not isinstance(x, Tensor) or x.ndim < 1 or x.shape[-1] != k:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ValueError(f"`{name}` must be a tensor of shape (..., {k}), got {shape}")


def sine_encoding(
    x: Tensor, num_feats: int, temperature: float = 10000.0, *, scale: float = 2 * math.pi
) -> Tensor:
    """Sinusoidal encoding of each of the k coordinates of ``x`` (..., k) -> (..., k * num_feats).

    Coordinate ``x_i`` (normalised to [0, 1]) gets ``num_feats`` channels: interleaved
    ``sin(f_j x_i), cos(f_j x_i)`` for ``j = 0 .. num_feats/2 - 1`` at geometrically spaced
    frequencies ``f_j = scale / temperature ** (2 j / num_feats)`` (DETR / SAM2 convention: the
    fastest makes one period over the normalised range). Axis i's channels are contiguous.

    The exponent is ``(2 j / num_feats)`` as a whole. The public SAM4D code writes the
    equivalent of ``temperature ** 2 * j / num_feats``, which makes every "frequency" a
    vanishing ~1e-8 multiple of x: all channels then carry one (flat) frequency.
    """
    if num_feats <= 0 or num_feats % 2:
        raise ValueError(f"`num_feats` must be a positive even number, got {num_feats}")
    if not temperature > 1:
        raise ValueError(f"`temperature` must be > 1 so that frequencies decrease, got {temperature}")
    dtype = x.dtype if x.is_floating_point() else torch.float32
    j = torch.arange(num_feats // 2, dtype=dtype, device=x.device)
    freqs = scale / temperature ** (2 * j / num_feats)  # strictly decreasing
    angles = x.to(dtype)[..., None] * freqs  # (..., k, num_feats/2)
    enc = torch.stack((angles.sin(), angles.cos()), dim=-1)  # (..., k, num_feats/2, 2)
    return enc.flatten(-3)


def log_depth_bins(num_bins: int, near: float, far: float) -> Tensor:
    """``num_bins`` depths from ``near`` to ``far`` (both included), evenly spaced in log depth."""
    if num_bins < 1:
        raise ValueError(f"`num_bins` must be >= 1, got {num_bins}")
    if not 0 < near <= far:
        raise ValueError(f"depth range must satisfy 0 < near <= far, got ({near}, {far})")
    if num_bins == 1:
        return torch.tensor([math.sqrt(near * far)], dtype=torch.float64)
    return torch.logspace(math.log10(near), math.log10(far), num_bins, dtype=torch.float64)


class SinPE2D(nn.Module):
    """Eq. 1: sinusoidal prior of image tokens over ``uv_norm`` (..., 2) -> (..., d_model).

    Each axis gets ``2 * (d_model // 4)`` channels (u first, then v); when ``d_model`` is not a
    multiple of 4 the remaining 1-3 channels are zeros. Zero padding keeps this a fixed,
    parameter-free function (a projection would make the "prior" learned); the padded channels
    are still covered by the MLP term, which always fills all d_model channels.
    """

    def __init__(self, *, d_model: int, temperature: float = 10000.0, scale: float = 2 * math.pi):
        super().__init__()
        if d_model < 4:
            raise ValueError(f"`d_model` must be >= 4 for SinPE2D, got {d_model}")
        self.d_model, self.temperature, self.scale = d_model, temperature, scale
        self.num_feats = 2 * (d_model // 4)

    def forward(self, uv_norm: Tensor) -> Tensor:
        _check_last_dim(uv_norm, 2, "uv_norm")
        enc = sine_encoding(uv_norm.float(), self.num_feats, self.temperature, scale=self.scale)
        return F.pad(enc, (0, self.d_model - enc.shape[-1]))


class SinPE3D(nn.Module):
    """Eq. 4: sinusoidal prior of LiDAR tokens over ``xyz`` (..., 3) metres -> (..., d_model).

    Coordinates are normalised by ``point_range`` to [0, 1] (outside the range they extrapolate,
    still bounded). Each axis gets ``2 * (d_model // 6)`` channels (x, y, z); the remaining
    ``d_model % 6`` channels are zeros, for the reason given in ``SinPE2D``.
    """

    def __init__(self, *, d_model: int, point_range: PointRange, temperature: float = 10000.0,
                 scale: float = 2 * math.pi):
        super().__init__()
        if d_model < 6:
            raise ValueError(f"`d_model` must be >= 6 for SinPE3D, got {d_model}")
        self.d_model, self.temperature, self.scale = d_model, temperature, scale
        self.num_feats = 2 * (d_model // 6)
        lo, span = _range_buffers(point_range)
        self.register_buffer("lo", lo, persistent=False)
        self.register_buffer("span", span, persistent=False)

    def forward(self, xyz: Tensor) -> Tensor:
        _check_last_dim(xyz, 3, "xyz")
        xn = (xyz.float() - self.lo) / self.span
        enc = sine_encoding(xn, self.num_feats, self.temperature, scale=self.scale)
        return F.pad(enc, (0, self.d_model - enc.shape[-1]))


def _range_buffers(point_range: PointRange) -> tuple[Tensor, Tensor]:
    r = torch.as_tensor(point_range, dtype=torch.float32)
    if r.shape != (3, 2) or not bool((r[:, 1] > r[:, 0]).all()):
        raise ValueError(
            f"`point_range` must be ((x0,x1),(y0,y1),(z0,z1)) with x0 < x1 etc., got {point_range}"
        )
    return r[:, 0].clone(), (r[:, 1] - r[:, 0]).clone()


class MLP3D(nn.Module):
    """Eq. 3 and Eq. 5: the shared 3D positional MLP, ``xyz`` (..., 3) metres -> (..., d_model).

    Its input is not raw xyz but a Fourier featurisation of the range-normalised point: the
    normalised coordinate itself plus sin/cos at ``num_octaves`` octaves (NeRF's gamma(p)).
    A ReLU MLP on 3 raw numbers has a spectral bias: it learns smooth functions of position
    first and barely separates tokens a few metres apart in an 80 m scene, which is what an
    attention key must do. The octave features put those high frequencies in the input.
    """

    def __init__(self, *, d_model: int, point_range: PointRange, hidden: int, num_octaves: int):
        super().__init__()
        if num_octaves < 1:
            raise ValueError(f"`num_octaves` must be >= 1, got {num_octaves}")
        self.num_octaves = num_octaves
        lo, span = _range_buffers(point_range)
        self.register_buffer("lo", lo, persistent=False)
        self.register_buffer("span", span, persistent=False)
        self.net = nn.Sequential(
            nn.Linear(3 + 6 * num_octaves, hidden), nn.ReLU(), nn.Linear(hidden, d_model)
        )

    def featurise(self, xyz: Tensor) -> Tensor:
        """(..., 3) metres -> (..., 3 + 6 * num_octaves) bounded features (the MLP's input)."""
        _check_last_dim(xyz, 3, "xyz")
        xn = (xyz.float() - self.lo) / self.span  # [0, 1] inside the range
        L = self.num_octaves
        # Frequencies 2pi * 2^(L-1), ..., 2pi: sine_encoding's geometric ladder with ratio 2.
        fourier = sine_encoding(xn, 2 * L, temperature=2.0**L, scale=2 * math.pi * 2 ** (L - 1))
        # Clamp the linear term so that far-away lifted points (60 m bins) stay bounded.
        return torch.cat([(2 * xn - 1).clamp(-2.0, 2.0), fourier], dim=-1)

    def forward(self, xyz: Tensor) -> Tensor:
        return self.net(self.featurise(xyz))


class UMPE(nn.Module):
    """Unified Multi-modal Positional Encoding (Sec. 4.3): the Phi of Eq. 8 for both modalities.

    Arguments:
      d_model: output width D of every encoding.
      point_range: ((x0,x1),(y0,y1),(z0,z1)) metres in the LiDAR frame, used to normalise xyz
        for SinPE3D and the MLP's Fourier features.
      depth_bins: K, the number of depths each image token is lifted at (Eq. 2).
      depth_range: (near, far) metres of the log-spaced bins (camera z-depth).
      mlp_hidden: hidden width of the shared MLP.
      num_octaves: octaves of the MLP's Fourier input; the fastest has period
        range / 2^(num_octaves-1) (5 m in x for the default 80 m range).
      temperature: temperature of the sinusoidal priors (Eq. 1, Eq. 4).
      periods_2d: (fastest, slowest) period of SinPE2D in image widths. DETR's convention
        (fastest = one period per image) cannot tell neighbouring stride-16 tokens apart well:
        trained from scratch, a click then takes hundreds of steps to localise. The default
        puts the fastest period at 1/8 of the image (two tokens at 256 px / stride 16).
      periods_3d: (fastest, slowest) period of SinPE3D in metres (default 5 m to ~200 m: a
        car is 4.5 m long, a stride-16 voxel 4 m).
    """

    def __init__(
        self,
        *,
        d_model: int = 64,
        point_range: PointRange = ((-40.0, 40.0), (-40.0, 40.0), (-3.0, 5.0)),
        depth_bins: int = 8,
        depth_range: tuple[float, float] = (2.0, 60.0),
        mlp_hidden: int = 128,
        num_octaves: int = 5,
        temperature: float | None = None,
        periods_2d: tuple[float, float] = (1 / 8, 4.0),
        periods_3d: tuple[float, float] = (5.0, 200.0),
    ):
        super().__init__()
        self.d_model = d_model
        span_x = float(point_range[0][1] - point_range[0][0])

        def ladder(fast: float, slow: float, num_feats: int) -> tuple[float, float]:
            # f_j = scale / T^(2j/n), j < n/2: fastest = scale, slowest = scale / T^((n-2)/n).
            scale = 2 * math.pi / fast
            T = temperature or (slow / fast) ** (num_feats / max(num_feats - 2, 1))
            return float(T), scale

        t2, s2 = ladder(periods_2d[0], periods_2d[1], 2 * (d_model // 4))
        t3, s3 = ladder(periods_3d[0] / span_x, periods_3d[1] / span_x, 2 * (d_model // 6))
        self.sin_pe_2d = SinPE2D(d_model=d_model, temperature=t2, scale=s2)
        self.sin_pe_3d = SinPE3D(d_model=d_model, point_range=point_range, temperature=t3, scale=s3)
        self.mlp_3d = MLP3D(
            d_model=d_model, point_range=point_range, hidden=mlp_hidden, num_octaves=num_octaves
        )
        self.register_buffer("depth_values", log_depth_bins(depth_bins, *depth_range), persistent=False)
        self.depth_head = nn.Conv2d(d_model, depth_bins, kernel_size=1)
        # Zero init: training starts from a uniform depth distribution instead of arbitrary depths.
        nn.init.zeros_(self.depth_head.weight)
        nn.init.zeros_(self.depth_head.bias)

    @property
    def num_bins(self) -> int:
        return int(self.depth_values.shape[0])

    # -- encodings (Eq. 1-5) ----------------------------------------------------------------------
    def encode_pts(self, xyz: Tensor) -> Tensor:
        """Eq. 4-5: ``SinPE3D(x) + MLP(x)`` for LiDAR tokens or 3D prompts, (..., 3) -> (..., D)."""
        _check_last_dim(xyz, 3, "xyz")
        return self.sin_pe_3d(xyz) + self.mlp_3d(xyz)

    def encode_img(self, uv_norm: Tensor, xyz_bins: Tensor, weights: Tensor) -> Tensor:
        """Eq. 1-3: ``SinPE2D(uv) + sum_k w_k MLP(x_k)`` for image tokens or image prompts.

        ``uv_norm`` (..., 2), ``xyz_bins`` (..., K, 3) the pixel lifted at the K depth bins,
        ``weights`` (..., K) its depth distribution. Leading dims broadcast, so a frame's
        (h*w, 2) grid with (h*w, K, 3) bins and (B, h*w, K) weights gives (B, h*w, D).
        """
        _check_last_dim(uv_norm, 2, "uv_norm")
        _check_last_dim(xyz_bins, 3, "xyz_bins")
        if xyz_bins.ndim < 2 or weights.ndim < 1 or weights.shape[-1] != xyz_bins.shape[-2]:
            raise ValueError(
                f"`weights` (..., K) must match `xyz_bins` (..., K, 3) in K, got "
                f"{tuple(weights.shape)} and {tuple(xyz_bins.shape)}"
            )
        mlp = self.mlp_3d(xyz_bins)  # (..., K, D)
        lifted = (weights.float().unsqueeze(-1) * mlp).sum(-2)  # expectation over depth bins
        return self.sin_pe_2d(uv_norm) + lifted

    # -- lifting (Eq. 2) --------------------------------------------------------------------------
    def lift_pixels(self, uv_pixels: Tensor, K, camera_to_lidar) -> Tensor:
        """Eq. 2 at every depth bin: ``uv_pixels`` (..., 2) model pixels -> xyz_bins (..., K, 3).

        ``K`` (3, 3) is the intrinsic matrix of the model's image and ``camera_to_lidar`` (4, 4)
        the extrinsic; numpy or torch. Lifting runs in float64, the result is float32.
        """
        uv = torch.as_tensor(uv_pixels, device=self.depth_values.device)
        _check_last_dim(uv, 2, "uv_pixels")
        shape = (*uv.shape[:-1], self.num_bins)
        uv_b = uv.to(torch.float64)[..., None, :].expand(*shape, 2)
        xyz = lift(uv_b, self.depth_values.expand(shape), K, camera_to_lidar)
        return xyz.float()

    def lift_grid(self, h: int, w: int, K, camera_to_lidar, image_size_hw) -> tuple[Tensor, Tensor]:
        """The h x w stride-16 token centres: ``uv_norm`` (h*w, 2) and ``xyz_bins`` (h*w, K, 3).

        ``image_size_hw``: (H, W) of the model image (or an int for a square one); token (r, c)
        sits at pixel ((c + 0.5) W / w, (r + 0.5) H / h); rows are flattened row-major.
        """
        H, W = (image_size_hw, image_size_hw) if isinstance(image_size_hw, int) else image_size_hw
        if h < 1 or w < 1:
            raise ValueError(f"`h` and `w` must be positive, got {h} x {w}")
        dev = self.depth_values.device
        rows, cols = torch.meshgrid(
            torch.arange(h, dtype=torch.float64, device=dev),
            torch.arange(w, dtype=torch.float64, device=dev),
            indexing="ij",
        )
        uv = torch.stack(((cols + 0.5) * (W / w), (rows + 0.5) * (H / h)), dim=-1).reshape(h * w, 2)
        uv_norm = uv / torch.tensor([W, H], dtype=torch.float64, device=dev)
        return uv_norm.float(), self.lift_pixels(uv, K, camera_to_lidar)

    # -- depth distribution -----------------------------------------------------------------------
    def depth_weights(self, feats: Tensor) -> Tensor:
        """Softmax over depth bins from stride-16 image features (B, D, h, w) -> (B, h*w, K)."""
        if feats.ndim != 4 or feats.shape[1] != self.d_model:
            raise ValueError(f"`feats` must be (B, {self.d_model}, h, w), got {tuple(feats.shape)}")
        return self.depth_head(feats).softmax(dim=1).flatten(2).transpose(1, 2)

    @staticmethod
    def sample_depth_weights(weights: Tensor, hw: tuple[int, int], uv_norm: Tensor) -> Tensor:
        """Bilinear read of a token grid's depth distributions at arbitrary points (prompt clicks).

        ``weights`` (B, h*w, K) from ``depth_weights``; ``uv_norm`` (P, 2) or (B, P, 2) -> (B, P, K).
        Interpolating probabilities (not logits) keeps each row a distribution; beyond the
        outermost token centres the border value is used.
        """
        h, w = hw
        if weights.ndim != 3 or weights.shape[1] != h * w:
            raise ValueError(f"`weights` must be (B, {h}*{w}, K), got {tuple(weights.shape)}")
        _check_last_dim(uv_norm, 2, "uv_norm")
        B, _, Kb = weights.shape
        grid = (
            uv_norm.to(weights).expand(B, *uv_norm.shape[-2:]) if uv_norm.ndim == 2 else uv_norm.to(weights)
        )
        maps = weights.transpose(1, 2).reshape(B, Kb, h, w)
        # align_corners=False: -1 / +1 are the image edges, so token centres are at (c+0.5)/w.
        out = F.grid_sample(
            maps, grid[:, :, None, :] * 2 - 1, mode="bilinear", padding_mode="border", align_corners=False
        )  # (B, K, P, 1)
        return out[..., 0].transpose(1, 2)

    def depth_bin_targets(self, depth: Tensor) -> Tensor:
        """Index of the nearest bin in log depth, e.g. to supervise ``depth_head`` with LiDAR depths."""
        d = torch.as_tensor(depth, dtype=torch.float64, device=self.depth_values.device).clamp_min(1e-6)
        return (d.log()[..., None] - self.depth_values.log()).abs().argmin(-1)

    def encode_image_tokens(self, feats: Tensor, K, camera_to_lidar, image_size_hw):
        """Convenience for a frame: P_img (B, h*w, D) and the geometry a memory entry stores.

        Returns ``(pos, uv_norm (h*w, 2), xyz_bins (h*w, K, 3), weights (B, h*w, K))``.
        """
        h, w = feats.shape[-2:]
        uv_norm, xyz_bins = self.lift_grid(h, w, K, camera_to_lidar, image_size_hw)
        weights = self.depth_weights(feats)
        return self.encode_img(uv_norm, xyz_bins, weights), uv_norm, xyz_bins, weights
