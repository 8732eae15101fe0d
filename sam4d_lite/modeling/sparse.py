"""Sparse voxel tensors and sparse 3D convolution in plain PyTorch, the TorchSparse way.

SAM4D's LiDAR encoder is a MinkUNet built with TorchSparse (paper Sec. 4.1, supp. A). A sparse
convolution only visits occupied voxels. It is computed in two steps:

1. **Kernel map.** For every output voxel and kernel offset ``d``, the input voxel it reads
   (or none). Coordinates are hashed: into a direct-address table over their bounding box when
   that is small (a perfect hash), else into sorted int64 keys answered by ``torch.searchsorted``.
   All queries of a layer go in one batched lookup (no python loop over voxels). Maps depend only
   on coordinates, so they are cached on the coordinate set and an encoder forward builds each
   map once.
2. **Gather-matmul-scatter.** For each offset: gather the input rows, multiply by that
   offset's ``(C_in, C_out)`` weight, and ``index_add_`` into the output rows. For small layers
   the same sum runs as one gather and one GEMM ("implicit GEMM", TorchSparse++), which has far
   fewer ops; ``apply_kernel_map`` picks by size, and the tests run both.

Offset convention (the same for every op here, and the one the dense tests use): with kernel
size ``k`` the offsets are ``d in [-p, k-1-p]^3``, ``p = (k-1)//2``, enumerated in the order of
a dense weight's ``(kx, ky, kz)``.

- ``SparseConv3d(stride=1)`` (submanifold): ``out[o] = sum_d W_d x[o + d]``, output coords =
  input coords. Equals dense ``conv3d(padding=p)`` read at the occupied voxels.
- ``SparseConv3d(stride=s)``: output coords ``unique(coords // s)``; ``out[o] = sum_d W_d x[s o + d]``.
  Equals dense ``conv3d(stride=s, padding=p)`` at the output coords (k=2: the 2x2x2 children).
- ``SparseConvTranspose3d``: ``out[i] += W_d x[o]`` for ``i = s o + d``, written only on the
  finer ``target`` coords. Equals dense ``conv_transpose3d(stride=s, padding=p)`` there.

Features are ``(V, C)`` or ``(V, *B, C)``: the extra middle dims (objects tracked together)
ride through every op unchanged, which lets the memory encoder run B objects over one scan.
Normalisation is LayerNorm over channels, never BatchNorm, so that objects (and voxels) stay
independent of each other.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import torch
from torch import nn

__all__ = [
    "KernelMap",
    "SparseActivation",
    "SparseConv3d",
    "SparseConvTranspose3d",
    "SparseLayerNorm",
    "SparseLinear",
    "SparseTensor",
    "apply_kernel_map",
    "kernel_offsets",
    "pool_to_voxels",
    "sparse_gather_parent",
]

# Hash: 21 bits per axis after shifting by 2^20, so coords in [-2^20, 2^20) are exact.
_BITS = 21
_SHIFT = 1 << (_BITS - 1)


def _hash(coords: torch.Tensor) -> torch.Tensor:
    """One int64 key per (x, y, z); monotone in lexicographic order."""
    c = coords + _SHIFT
    return (c[..., 0] << (2 * _BITS)) | (c[..., 1] << _BITS) | c[..., 2]


def kernel_offsets(kernel_size: int, device=None) -> torch.Tensor:
    """Offsets ``(k^3, 3)`` in ``[-p, k-1-p]^3``, ``p=(k-1)//2``, ordered like a dense (kx,ky,kz) weight."""
    p = (kernel_size - 1) // 2
    r = range(-p, kernel_size - p)
    return torch.tensor(list(itertools.product(r, r, r)), dtype=torch.long, device=device)


# ---------------------------------------------------------------------------- sparse tensor


@dataclass(eq=False)
class SparseTensor:
    """Features on a set of occupied voxels at one level of a voxel pyramid.

    Attributes:
      coords: LongTensor (V,3), grid indices at this level (base index // stride).
      feats: Tensor (V,C) or (V,*B,C); the middle dims are object-batch dims.
      stride: how many base voxels one voxel of this level spans per axis.
      voxel_size: base voxel edge in metres.
      origin: Tensor (3,), metric corner of base voxel (0,0,0).
      cache: kernel maps and coordinate tables of this coordinate set. It is shared by every
        tensor with the same coords (``replace`` passes it on), so a map is built once.
    """

    coords: torch.Tensor
    feats: torch.Tensor
    stride: int = 1
    voxel_size: float = 1.0
    origin: torch.Tensor = field(default_factory=lambda: torch.zeros(3))
    cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        if self.coords.ndim != 2 or self.coords.shape[1] != 3 or self.coords.dtype != torch.long:
            raise ValueError(
                f"`coords` must be a LongTensor (V,3), got {self.coords.dtype} {tuple(self.coords.shape)}"
            )
        if self.feats.ndim < 2 or self.feats.shape[0] != self.coords.shape[0]:
            raise ValueError(
                f"`feats` must be (V,C) or (V,B,C) with V={self.coords.shape[0]}, "
                f"got {tuple(self.feats.shape)}"
            )
        self.origin = torch.as_tensor(self.origin, dtype=torch.float32, device=self.coords.device)

    @classmethod
    def from_voxels(cls, voxels, feats: torch.Tensor) -> SparseTensor:
        """Stride-1 tensor on the voxels of ``geometry.voxelize``."""
        return cls(voxels.coords, feats, 1, voxels.voxel_size, voxels.origin)

    @property
    def num_voxels(self) -> int:
        return int(self.coords.shape[0])

    @property
    def num_channels(self) -> int:
        return int(self.feats.shape[-1])

    def centres(self) -> torch.Tensor:
        """(V,3) voxel centres in metres (LiDAR frame)."""
        return self.origin + (self.coords.to(torch.float32) + 0.5) * (self.stride * self.voxel_size)

    def replace(self, feats: torch.Tensor) -> SparseTensor:
        """Same coords (and cached maps), new features."""
        return SparseTensor(self.coords, feats, self.stride, self.voxel_size, self.origin, self.cache)

    def to_dense(self, shape: tuple[int, int, int]) -> torch.Tensor:
        """(C, X, Y, Z) dense grid, zero where unoccupied; for (V,C) features. For teaching and tests."""
        if self.feats.ndim != 2:
            raise ValueError("`to_dense` needs (V,C) features")
        out = self.feats.new_zeros((*shape, self.num_channels))
        out[self.coords[:, 0], self.coords[:, 1], self.coords[:, 2]] = self.feats
        return out.permute(3, 0, 1, 2)

    # -- coordinate tables and kernel maps (all cached in self.cache) --

    def _table(self) -> dict:
        if "table" not in self.cache:
            if self.num_voxels:
                lo = self.coords.min(0).values - _PAD
                ext = self.coords.max(0).values + _PAD - lo + 1
            else:
                lo, ext = self.coords.new_zeros(3), self.coords.new_ones(3)
            if int(ext.prod()) <= DENSE_TABLE_MAX:
                # Small bounding box: a direct-address table (the perfect hash) beats binary search.
                # The _PAD margin lets neighbour queries skip bounds checks (lookup_offsets).
                steps = torch.stack([ext[1] * ext[2], ext[2], ext.new_ones(())])
                lin = ((self.coords - lo) * steps).sum(1)
                table = torch.full((int(ext.prod()),), -1, dtype=torch.int32, device=self.coords.device)
                table[lin] = torch.arange(self.num_voxels, dtype=torch.int32, device=self.coords.device)
                self.cache["table"] = {"lo": lo, "ext": ext, "steps": steps, "lin": lin, "dense": table}
            else:
                sorted_keys, perm = torch.sort(_hash(self.coords))
                self.cache["table"] = {"keys": sorted_keys, "perm": perm}
        return self.cache["table"]

    def lookup(self, query: torch.Tensor) -> torch.Tensor:
        """Row of each query coordinate (...,3) in ``coords``, -1 where absent."""
        t = self._table()
        if "dense" in t:
            q = query - t["lo"]
            inside = ((q >= 0) & (q < t["ext"])).all(-1)
            lin = (q * t["steps"]).sum(-1)
            found = t["dense"][torch.where(inside, lin, torch.zeros_like(lin))].long()
            return torch.where(inside, found, torch.full_like(found, -1))
        keys, perm = t["keys"], t["perm"]
        q = _hash(query)
        if keys.numel() == 0:
            return torch.full_like(q, -1)
        pos = torch.searchsorted(keys, q).clamp_(max=keys.numel() - 1)
        return torch.where(keys[pos] == q, perm[pos], torch.full_like(pos, -1))

    def lookup_offsets(self, offsets: torch.Tensor) -> torch.Tensor:
        """(V, K) row of ``coords[v] + offsets[k]`` (-1 where absent): the submanifold neighbours."""
        t = self._table()
        if "dense" in t and int(offsets.abs().max()) <= _PAD:
            # Inside the padded box a neighbour's linear index is just base + offset index.
            return t["dense"][t["lin"][:, None] + (offsets * t["steps"]).sum(1)[None, :]].long()
        return self.lookup(self.coords[:, None, :] + offsets[None, :, :])

    def coarse(self, stride: int) -> tuple[torch.Tensor, dict]:
        """Coords ``unique(coords // stride)`` (lexicographic) and their shared cache."""
        key = ("coarse", stride)
        if key not in self.cache:
            # Sorting the hash keys sorts lexicographically, so the order is deterministic.
            parent = torch.div(self.coords, stride, rounding_mode="floor")
            ukeys, inverse = torch.unique(_hash(parent), sorted=True, return_inverse=True)
            mask = (1 << _BITS) - 1
            c = torch.stack([ukeys >> (2 * _BITS), (ukeys >> _BITS) & mask, ukeys & mask], 1) - _SHIFT
            self.cache[key] = (c, {})
            self.cache[("parent_row", stride)] = inverse
        return self.cache[key]


# ---------------------------------------------------------------------------- kernel maps

# Bounding boxes up to this many cells get a direct-address table (4 bytes a cell), padded by
# _PAD cells per side so that kernels up to 5^3 find neighbours without bounds checks.
_PAD = 2
DENSE_TABLE_MAX = 1 << 23
# Gathered matrices up to this many elements use the one-GEMM dataflow (see apply_kernel_map).
IMPLICIT_GEMM_MAX = 1 << 21


class KernelMap:
    """Which input row feeds each output row through each kernel offset.

    ``nbr`` (V_out, K) holds the input row (or -1) for output o and offset k. ``pairs()`` gives the
    same map in TorchSparse's per-offset form: for each k, ``(in_idx, out_idx)``.
    """

    def __init__(self, nbr: torch.Tensor, num_in: int):
        self.nbr, self.num_in = nbr, num_in
        self._pairs = None

    def pairs(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        if self._pairs is None:
            self._pairs = []
            for k in range(self.nbr.shape[1]):
                out_idx = torch.nonzero(self.nbr[:, k] >= 0).squeeze(1)
                self._pairs.append((self.nbr[out_idx, k], out_idx))
        return self._pairs

    def transposed(self) -> KernelMap:
        """The map read backwards (outputs become inputs), for transposed convolution."""
        nbr_t = torch.full((self.num_in, self.nbr.shape[1]), -1, dtype=torch.long, device=self.nbr.device)
        for k, (i, o) in enumerate(self.pairs()):
            nbr_t[i, k] = o
        return KernelMap(nbr_t, self.nbr.shape[0])


def _submanifold_map(x: SparseTensor, kernel_size: int) -> KernelMap:
    """Output coords = input coords; one batched lookup of every voxel's neighbours."""
    key = ("sub", kernel_size)
    if key not in x.cache:
        offs = kernel_offsets(kernel_size, x.coords.device)
        x.cache[key] = KernelMap(x.lookup_offsets(offs), x.num_voxels)
    return x.cache[key]


def _strided_map(
    fine: SparseTensor,
    coarse_coords: torch.Tensor,
    coarse_cache: dict,
    kernel_size: int,
    stride: int,
    transposed: bool = False,
) -> KernelMap:
    """Map between a fine set and a coarse set with fine = stride * coarse + d.

    Forward (strided conv): outputs are coarse voxels, inputs fine. ``transposed``: the reverse.
    Cached on the fine set, keyed by the identity of the coarse set's cache (kept alive in the entry).
    """
    key = ("strided", kernel_size, stride, transposed, id(coarse_cache))
    hit = fine.cache.get(key)
    if hit is None or hit[0] is not coarse_cache:
        if transposed:
            kmap = _strided_map(fine, coarse_coords, coarse_cache, kernel_size, stride).transposed()
        elif kernel_size == stride == 2 and fine.cache.get(("coarse", 2), (None, None))[1] is coarse_cache:
            # 2x2x2 children of our own parents: every fine voxel has exactly one slot, no lookup.
            parent = fine.cache[("parent_row", 2)]
            slot = (
                (fine.coords - 2 * coarse_coords[parent]) * torch.tensor([4, 2, 1], device=parent.device)
            ).sum(1)
            nbr = torch.full((coarse_coords.shape[0], 8), -1, dtype=torch.long, device=parent.device)
            nbr[parent, slot] = torch.arange(fine.num_voxels, device=parent.device)
            kmap = KernelMap(nbr, fine.num_voxels)
        else:
            offs = kernel_offsets(kernel_size, fine.coords.device)
            kmap = KernelMap(
                fine.lookup(stride * coarse_coords[:, None, :] + offs[None, :, :]), fine.num_voxels
            )
        hit = (coarse_cache, kmap)
        fine.cache[key] = hit
    return hit[1]


def apply_kernel_map(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    """``out[o] = sum_k feats[nbr[o, k]] @ weight[k]`` over the valid entries of ``kmap``.

    Two dataflows compute the same sum (TorchSparse++ chooses between them too):
    - gather-matmul-scatter (TorchSparse): per offset, gather its input rows, one matmul,
      ``index_add_`` into the outputs. Only occupied neighbours cost work.
    - implicit GEMM: gather every output's K neighbours at once (a zero row for empty ones),
      then one (V_out, K*C_in) @ (K*C_in, C_out) matmul. Wastes flops on empty neighbours but
      runs two ops instead of ~4K, so it wins while the gathered matrix is small.
    """
    num_out, K = kmap.nbr.shape
    mid, c_in = feats.shape[1:-1], feats.shape[-1]
    if num_out * K * c_in * max(1, math.prod(mid)) <= IMPLICIT_GEMM_MAX:
        padded = torch.cat([feats, feats.new_zeros((1, *mid, c_in))])
        idx = torch.where(kmap.nbr >= 0, kmap.nbr, torch.full_like(kmap.nbr, kmap.num_in))
        # index_select, not fancy indexing: its backward is a fast index_add_.
        cols = padded.index_select(0, idx.reshape(-1)).reshape(num_out, K, *mid, c_in).movedim(1, -2)
        return cols.reshape(num_out, *mid, K * c_in) @ weight.reshape(K * c_in, -1)
    out = feats.new_zeros((num_out, *mid, weight.shape[-1]))
    for k, (src, dst) in enumerate(kmap.pairs()):
        if src.numel():
            out.index_add_(0, dst, feats.index_select(0, src) @ weight[k])
    return out


# ---------------------------------------------------------------------------- layers


class _SparseConvBase(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int, bias: bool):
        super().__init__()
        if kernel_size < 1 or stride < 1:
            raise ValueError(f"`kernel_size` and `stride` must be >= 1, got {kernel_size}, {stride}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride = kernel_size, stride
        # weight[k] is the (C_in, C_out) matrix of offset k (kernel_offsets order).
        self.weight = nn.Parameter(torch.empty(kernel_size**3, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        bound = 1.0 / math.sqrt(in_channels * kernel_size**3)
        nn.init.uniform_(self.weight, -math.sqrt(3.0) * bound, math.sqrt(3.0) * bound)  # kaiming, gain 1
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def _check(self, x: SparseTensor) -> None:
        if x.num_channels != self.in_channels:
            raise ValueError(f"`x` has {x.num_channels} channels, expected {self.in_channels}")

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"stride={self.stride}, bias={self.bias is not None}"
        )


class SparseConv3d(_SparseConvBase):
    """Sparse 3D convolution: submanifold at ``stride=1``, strided (downsampling) otherwise.

    Arguments:
      in_channels: input feature channels.
      out_channels: output feature channels.
      kernel_size: edge of the cubic kernel (odd for submanifold; 2 or 3 for downsampling).
      stride: 1 keeps the coordinates; s > 1 outputs ``unique(coords // s)`` at stride ``x.stride*s``.
      bias: add a learned per-channel bias.
    """

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1, bias: bool = True
    ):
        super().__init__(in_channels, out_channels, kernel_size, stride, bias)
        if stride == 1 and kernel_size % 2 == 0:
            raise ValueError(f"`kernel_size` must be odd for a submanifold conv, got {kernel_size}")

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        if self.stride == 1:
            out = apply_kernel_map(x.feats, self.weight, _submanifold_map(x, self.kernel_size))
            coords, cache, stride = x.coords, x.cache, x.stride
        else:
            coords, cache = x.coarse(self.stride)
            kmap = _strided_map(x, coords, cache, self.kernel_size, self.stride)
            out = apply_kernel_map(x.feats, self.weight, kmap)
            stride = x.stride * self.stride
        if self.bias is not None:
            out = out + self.bias
        return SparseTensor(coords, out, stride, x.voxel_size, x.origin, cache)


class SparseConvTranspose3d(_SparseConvBase):
    """Transposed sparse conv (upsampling) onto the finer coordinates of ``target``.

    Arguments:
      in_channels: input feature channels.
      out_channels: output feature channels.
      kernel_size: edge of the cubic kernel (2 with stride 2: each fine voxel has one parent).
      stride: ratio ``x.stride / target.stride``.
      bias: add a learned per-channel bias.
    """

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int = 2, stride: int = 2, bias: bool = True
    ):
        super().__init__(in_channels, out_channels, kernel_size, stride, bias)

    def forward(self, x: SparseTensor, target: SparseTensor) -> SparseTensor:
        self._check(x)
        if x.stride != target.stride * self.stride:
            raise ValueError(
                f"`target` stride {target.stride} times {self.stride} must equal the input stride {x.stride}"
            )
        kmap = _strided_map(target, x.coords, x.cache, self.kernel_size, self.stride, transposed=True)
        out = apply_kernel_map(x.feats, self.weight, kmap)
        if self.bias is not None:
            out = out + self.bias
        return target.replace(out)


class SparseLinear(nn.Linear):
    """Per-voxel linear layer (a 1x1x1 conv) on the channel dim."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(super().forward(x.feats))


class SparseLayerNorm(nn.LayerNorm):
    """LayerNorm over channels of each voxel (and each object): no statistics cross voxels or objects."""

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(super().forward(x.feats))


class SparseActivation(nn.Module):
    """Apply a pointwise module (default ReLU) to the features."""

    def __init__(self, act: nn.Module | None = None):
        super().__init__()
        self.act = act if act is not None else nn.ReLU()

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(self.act(x.feats))


# ---------------------------------------------------------------------------- helpers


def sparse_gather_parent(fine: SparseTensor, coarse: SparseTensor) -> torch.Tensor:
    """(V_fine,) row of each fine voxel's parent in ``coarse`` (-1 if the parent is absent)."""
    if coarse.stride % fine.stride != 0:
        raise ValueError(f"`coarse` stride {coarse.stride} must be a multiple of `fine` stride {fine.stride}")
    key = ("parent", id(coarse.cache))
    hit = fine.cache.get(key)
    if hit is None or hit[0] is not coarse.cache:
        ratio = coarse.stride // fine.stride
        hit = (coarse.cache, coarse.lookup(torch.div(fine.coords, ratio, rounding_mode="floor")))
        fine.cache[key] = hit
    return hit[1]


def pool_to_voxels(values: torch.Tensor, index: torch.Tensor, num_voxels: int) -> torch.Tensor:
    """Scatter-mean of per-point ``values`` (N,...) into ``num_voxels`` rows by ``index`` (N,).

    Points with ``index == -1`` are ignored; voxels that receive no point are zero. Used to bring
    per-point masks onto voxels (memory encoder) and to average point features per voxel.
    """
    if index.ndim != 1 or index.shape[0] != values.shape[0]:
        raise ValueError(f"`index` must be (N,) with N={values.shape[0]}, got {tuple(index.shape)}")
    keep = index >= 0
    idx, vals = index[keep], values[keep]
    total = values.new_zeros((num_voxels, *values.shape[1:])).index_add(0, idx, vals)
    count = torch.zeros(num_voxels, dtype=values.dtype, device=values.device).index_add_(
        0, idx, torch.ones_like(idx, dtype=values.dtype)
    )
    return total / count.clamp(min=1).view(-1, *([1] * (values.ndim - 1)))
