"""Motion-aware Cross-modal Memory Attention, MCMA (Sec. 4.4, Eq. 6-9 of the paper).

Each layer does, for every modality m present (one code path over a dict of modalities):

    F'_m      = SelfAttn(F_m + P_m)                                   Eq. 6
    F''_m     = CrossAttn(F'_m, F'_o + P_o)  for the other modality o  Eq. 7
    F_final_m = CrossAttn(F''_m, (M_m^{t<-t'}, O_m^{t'}))              Eq. 9
    then a feed-forward block.

All attentions are pre-norm with a residual, dropout 0, and add positional encodings to
queries and keys but not to values (SAM2 / DETR). Eq. 7 uses F' of *both* modalities (they are
computed simultaneously). With one modality (the camera-only and LiDAR-only variants of
Table 4) the cross-modal step is skipped.

Memory (Eq. 8). A memory token stored at frame t' keeps its LiDAR-frame position x; at frame t
it is moved by the ego-motion T_{t<-t'} and re-encoded with the *current* UMPE:
M^{t<-t'} = M^{t'} + Phi(T_{t<-t'} x). Memory features are ``mem_dim`` wide while Phi is
``d_model`` wide, so instead of adding Phi to the features before the key projection we add it
right after: key = W_k M + Phi(T x) + tpos, value = W_v M. This is Eq. 8 read in the attention
space and avoids squeezing Phi through a D -> mem_dim projection. ``tpos`` is a learned
encoding per temporal slot (SAM2's ``maskmem_tpos_enc``); object pointers (Eq. 9's O) have no
position and carry a learned temporal encoding only. ``use_ego_motion=False`` leaves positions
where they were recorded: the "w/o ego-motion" row of Table 6.

Frames without memory (the first, prompted frame) skip memory attention and add a learned
``no_mem_embed`` instead, as SAM2 does.

Lazy broadcast. The current frame's tokens are the same for every object until memory makes
them differ, so ``tokens`` and ``pos`` may have batch 1 while memory has batch B: the first
layer's self- and cross-modal attention then run once, and the batch grows to B at the first
memory attention (projections run at batch 1 and are broadcast). This is exact, not an
approximation: every op is independent per batch element.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .geometry import relative_pose, transform_points

if TYPE_CHECKING:  # pragma: no cover
    from .frame import TokenGeometry
    from .memory import MemoryEntry
    from .umpe import UMPE

__all__ = ["MCMA", "Attention", "MemoryTokens", "ModalityBlock", "align_memory", "encode_memory_positions",
           "interleave_heads"]


def align_memory(xyz: Tensor, T_t_from_src, use_ego_motion: bool) -> Tensor:
    """Eq. 8's T_{t<-t'}(x): memory positions ``xyz`` (..., 3) moved into the current frame.

    ``T_t_from_src`` (4, 4) is ``geometry.relative_pose(L_t, L_t')``. With ``use_ego_motion``
    False the positions are returned unchanged (the Table 6 ablation). The transform runs in
    float64 when the pose is float64 (world-scale translations); the result is float32.
    """
    if not isinstance(xyz, Tensor) or xyz.ndim < 1 or xyz.shape[-1] != 3:
        raise ValueError(f"`xyz` must be a tensor of shape (..., 3), got {getattr(xyz, 'shape', type(xyz))}")
    if not use_ego_motion:
        return xyz.float()
    T = torch.as_tensor(T_t_from_src, device=xyz.device)
    if tuple(T.shape) != (4, 4):
        raise ValueError(f"`T_t_from_src` must be a 4x4 matrix, got shape {tuple(T.shape)}")
    work = torch.float64 if T.dtype == torch.float64 else torch.float32
    return transform_points(T.to(work), xyz.to(work)).float()


def encode_memory_positions(
    umpe: UMPE, geometry: TokenGeometry, T_t_from_src, use_ego_motion: bool
) -> Tensor:
    """Phi(T_{t<-t'} x) of Eq. 8 for one stored frame's tokens -> (S, D).

    ``geometry`` holds ``xyz`` (S, 3) for LiDAR tokens, or ``xyz`` (S, K, 3) lifted at the depth
    bins with ``uv_norm`` (S, 2) and ``weights`` (S, K) for image tokens. Image tokens keep the
    SinPE2D of the pixel they had at t' (the 2D prior describes where the feature came from in
    its own image) and get the shared MLP term of their *moved* 3D bins; LiDAR tokens are
    re-encoded entirely at their moved position. The temporal encoding is added by the caller.
    """
    xyz = align_memory(geometry.xyz, T_t_from_src, use_ego_motion)
    if geometry.uv_norm is None:
        return umpe.encode_pts(xyz)
    return umpe.encode_img(geometry.uv_norm, xyz, geometry.weights)


@dataclass
class MemoryTokens:
    """Memory of one modality for B objects, as memory attention consumes it (Eq. 9).

    Attributes:
      feats: (B, S, mem_dim) spatial memory tokens followed by object-pointer tokens.
      pos: (B, S, D) added to the keys after projection: Phi(T x) + temporal encoding for
        spatial tokens, temporal encoding only for pointers.
      key_padding_mask: (B, S) bool, True = padding to ignore (objects have different memory
        lengths), or None when nothing is padded. A row that is all True means "this object has
        no memory yet": it gets ``no_mem_embed`` like a first frame.
    """

    feats: Tensor
    pos: Tensor
    key_padding_mask: Tensor | None = None

    def __post_init__(self):
        if self.feats.ndim != 3:
            raise ValueError(f"`feats` must be (B, S, mem_dim), got {tuple(self.feats.shape)}")
        B, S, _ = self.feats.shape
        if self.pos.ndim != 3 or self.pos.shape[:2] != (B, S):
            raise ValueError(f"`pos` must be ({B}, {S}, D) like feats, got {tuple(self.pos.shape)}")
        m = self.key_padding_mask
        if m is not None and (m.dtype != torch.bool or tuple(m.shape) != (B, S)):
            raise ValueError(
                f"`key_padding_mask` must be a bool ({B}, {S}) tensor, got {m.dtype} {tuple(m.shape)}"
            )

    @property
    def num_tokens(self) -> int:
        return int(self.feats.shape[1])

    def has_memory(self) -> Tensor:
        """(B,) bool: whether each object has at least one real memory token."""
        if self.key_padding_mask is None:
            return torch.full(
                self.feats.shape[:1], self.num_tokens > 0, dtype=torch.bool, device=self.feats.device
            )
        return ~self.key_padding_mask.all(dim=1)


class Attention(nn.Module):
    """Multi-head attention with separate query and key/value input widths.

    Arguments:
      d_model: query width and the width attention runs at.
      num_heads: number of heads (must divide d_model).
      kv_dim: width of the key/value inputs (``mem_dim`` for memory); defaults to d_model.
    """

    def __init__(self, *, d_model: int, num_heads: int, kv_dim: int | None = None):
        super().__init__()
        if d_model % num_heads:
            raise ValueError(f"`num_heads` ({num_heads}) must divide `d_model` ({d_model})")
        kv_dim = d_model if kv_dim is None else kv_dim
        self.num_heads = num_heads
        self.q_proj = nn.Linear(d_model, d_model)
        self.k_proj = nn.Linear(kv_dim, d_model)
        self.v_proj = nn.Linear(kv_dim, d_model)
        self.out_proj = nn.Linear(d_model, d_model)

    def forward(
        self,
        q: Tensor,
        k: Tensor,
        v: Tensor,
        *,
        q_pos: Tensor | None = None,
        k_pos: Tensor | None = None,
        key_padding_mask: Tensor | None = None,
    ) -> Tensor:
        """``q`` (Bq, L, d_model), ``k``/``v`` (Bk, S, kv_dim) -> (max(Bq, Bk), L, d_model).

        Batch 1 broadcasts against B *after* the projections, so a shared input is projected
        once. ``q_pos`` (., L, d_model) and ``k_pos`` (., S, d_model) are added to the projected
        queries and keys; ``key_padding_mask`` (B, S) is True where a key must be ignored.
        """
        q, k, v = self.q_proj(q), self.k_proj(k), self.v_proj(v)
        if q_pos is not None:
            q = q + q_pos
        if k_pos is not None:
            k = k + k_pos
        B = max(q.shape[0], k.shape[0], 1 if key_padding_mask is None else key_padding_mask.shape[0])
        H = self.num_heads

        def heads(x: Tensor) -> Tensor:  # (b, n, D) -> (B, H, n, D/H)
            return x.expand(B, -1, -1).unflatten(-1, (H, -1)).transpose(1, 2)

        mask = None if key_padding_mask is None else ~key_padding_mask[:, None, None, :]  # True = attend
        out = F.scaled_dot_product_attention(heads(q), heads(k), heads(v), attn_mask=mask)
        return self.out_proj(out.transpose(1, 2).flatten(2))


def interleave_heads(pos: Tensor, num_heads: int) -> Tensor:
    """Positions (..., D) with channel c moved to head c mod H (of H contiguous head slices).

    UMPE lays its channels out axis by axis and frequency by frequency, so cut into H contiguous
    slices each head of an attention that adds positions after its projections would see one
    axis, or one band: every token of an image row then matches a query equally well, and a
    token's attention on its own place from positions alone stays under 1/16. Interleaved, every
    head sees both axes and every band (own place: 39% instead of 7% at gain 3)."""
    return pos.unflatten(-1, (-1, num_heads)).transpose(-1, -2).flatten(-2)


class ModalityBlock(nn.Module):
    """One MCMA layer's weights for one modality: self-attn, cross-modal attn, memory attn, FFN.

    Arguments:
      d_model: token width D.
      num_heads: attention heads.
      mem_dim: memory feature width.
      ffn_dim: hidden width of the feed-forward block.
      cross_modal: whether to build the cross-modal attention (only with > 1 modality).
    """

    def __init__(self, *, d_model: int, num_heads: int, mem_dim: int, ffn_dim: int, cross_modal: bool):
        super().__init__()
        self.norm_self = nn.LayerNorm(d_model)
        self.self_attn = Attention(d_model=d_model, num_heads=num_heads)
        if cross_modal:
            self.norm_cross_q = nn.LayerNorm(d_model)
            self.norm_cross_kv = nn.LayerNorm(d_model)  # the other modality's residual stream
            self.cross_attn = Attention(d_model=d_model, num_heads=num_heads)
        self.norm_mem = nn.LayerNorm(d_model)
        self.mem_attn = Attention(d_model=d_model, num_heads=num_heads, kv_dim=mem_dim)
        # A learned gain g on both positions (q = W_q x + g P_t, k = W_k M + g Phi): the product
        # P_t . Phi scales by g^2. With the heads' channels interleaved (``interleave_heads``), a
        # token's attention on its own stored place from positions alone is 3% over 256 image
        # tokens at g = 1, 22% at 2 and 39% at the initial 3 (56% within one token).
        self.pos_gain = nn.Parameter(torch.tensor(3.0))
        self.no_mem_embed = nn.Parameter(torch.randn(d_model) * 0.02)
        self.norm_ffn = nn.LayerNorm(d_model)
        self.ffn = nn.Sequential(nn.Linear(d_model, ffn_dim), nn.ReLU(), nn.Linear(ffn_dim, d_model))

    def self_attend(self, x: Tensor, pos: Tensor) -> Tensor:
        """Eq. 6."""
        h = self.norm_self(x)
        return x + self.self_attn(h + pos, h + pos, h)

    def cross_attend(self, x: Tensor, pos: Tensor, others: Tensor, others_pos: Tensor) -> Tensor:
        """Eq. 7: queries of this modality, keys/values the other modalities' tokens (concatenated)."""
        h = self.norm_cross_kv(others)
        return x + self.cross_attn(self.norm_cross_q(x) + pos, h + others_pos, h)

    def attend_memory(self, x: Tensor, pos: Tensor, memory: MemoryTokens | None) -> Tensor:
        """Eq. 9; objects without memory get ``no_mem_embed`` instead of an attention update.

        Queries and keys carry their positions in one form, added after the projections: the
        query is W_q x + P_t, the key W_k M + Phi(T x'). Eq. 8 moves memory into the current
        frame so that a token finds what was stored at its own place; with both positions
        outside the projections the term P_t . Phi(T x') matches places from the first step
        instead of being learned through W_q (SAM2 rotates queries and keys alike with RoPE for
        the same reason). Both positions are scaled by the learned ``pos_gain``."""
        if memory is None:
            return x + self.no_mem_embed
        has = memory.has_memory()
        mask = memory.key_padding_mask
        if mask is not None:
            # All-masked rows would give NaN; let them attend to anything and discard the result.
            mask = mask & has[:, None]
        H = self.mem_attn.num_heads
        upd = self.mem_attn(
            self.norm_mem(x), memory.feats, memory.feats, q_pos=self.pos_gain * interleave_heads(pos, H),
            k_pos=self.pos_gain * interleave_heads(memory.pos, H), key_padding_mask=mask,
        )
        return x + torch.where(has[:, None, None], upd, self.no_mem_embed)

    def feed_forward(self, x: Tensor) -> Tensor:
        return x + self.ffn(self.norm_ffn(x))


class MCMA(nn.Module):
    """Motion-aware Cross-modal Memory Attention (Sec. 4.4): conditions the current
    frame's tokens of each modality on the other modality and on ego-motion-aligned memory.

    Arguments:
      d_model: token width D.
      num_layers: number of layers, each Eq. 6 -> 7 -> 9 -> FFN.
      num_heads: attention heads.
      mem_dim: memory feature width (must divide d_model: a D-wide object pointer becomes
        d_model / mem_dim memory tokens, as SAM2 splits its pointers).
      ffn_dim: hidden width of the feed-forward blocks.
      modalities: the modality names, e.g. ("img", "pts"); weights are kept per modality.
      num_time_slots: learned temporal encodings: slot 0 for prompted frames, slot k for an
        unprompted frame k frames away (clamped to the last slot).
      use_ego_motion: default of ``build_memory``: move memory by T_{t<-t'} (Eq. 8) or not.
    """

    def __init__(
        self,
        *,
        d_model: int = 64,
        num_layers: int = 2,
        num_heads: int = 4,
        mem_dim: int = 32,
        ffn_dim: int = 128,
        modalities: tuple[str, ...] = ("img", "pts"),
        num_time_slots: int = 8,
        use_ego_motion: bool = True,
    ):
        super().__init__()
        if d_model % mem_dim:
            raise ValueError(
                f"`mem_dim` ({mem_dim}) must divide `d_model` ({d_model}) to split object pointers"
            )
        if num_time_slots < 2:
            raise ValueError(f"`num_time_slots` must be >= 2 (prompted + unprompted), got {num_time_slots}")
        self.d_model, self.mem_dim = d_model, mem_dim
        self.modalities = tuple(modalities)
        self.use_ego_motion = use_ego_motion
        self.num_time_slots = num_time_slots
        cross = len(self.modalities) > 1
        self.layers = nn.ModuleList(
            nn.ModuleDict(
                {
                    m: ModalityBlock(
                        d_model=d_model,
                        num_heads=num_heads,
                        mem_dim=mem_dim,
                        ffn_dim=ffn_dim,
                        cross_modal=cross,
                    )
                    for m in self.modalities
                }
            )
            for _ in range(num_layers)
        )
        self.final_norm = nn.ModuleDict({m: nn.LayerNorm(d_model) for m in self.modalities})
        self.mem_tpos = nn.ParameterDict(
            {m: nn.Parameter(torch.randn(num_time_slots, d_model) * 0.02) for m in self.modalities}
        )
        self.ptr_tpos = nn.ParameterDict(
            {m: nn.Parameter(torch.randn(num_time_slots, d_model) * 0.02) for m in self.modalities}
        )

    # -- Eq. 6, 7, 9 ----------------------------------------------------------------------------
    def forward(
        self,
        tokens: dict[str, Tensor],
        pos: dict[str, Tensor],
        memory: dict[str, MemoryTokens | None] | None = None,
    ) -> dict[str, Tensor]:
        """Condition the current frame's tokens.

        ``tokens[m]`` (B or 1, T_m, D) and ``pos[m]`` (B or 1, T_m, D) for each modality present
        (a subset of ``self.modalities``); ``memory[m]`` a ``MemoryTokens`` with batch B, or None /
        absent for no memory. Returns (B, T_m, D) per modality, B the largest batch seen; outputs
        that do not depend on the object are broadcast views (``expand``).
        """
        memory = memory or {}
        mods = [m for m in self.modalities if m in tokens]
        if not mods or set(tokens) - set(mods):
            raise ValueError(
                f"`tokens` keys {sorted(tokens)} must be a non-empty subset of {self.modalities}"
            )
        for m in mods:
            t, p = tokens[m], pos.get(m)
            if t.ndim != 3 or t.shape[-1] != self.d_model:
                raise ValueError(f"`tokens['{m}']` must be (B, T, {self.d_model}), got {tuple(t.shape)}")
            if p is None or p.ndim != 3 or p.shape[1:] != t.shape[1:] or p.shape[0] not in (1, t.shape[0]):
                raise ValueError(
                    f"`pos['{m}']` must be (B or 1, {t.shape[1]}, {self.d_model}), "
                    f"got {None if p is None else tuple(p.shape)}"
                )
        # An empty memory still says how many objects there are.
        B = max(
            [tokens[m].shape[0] for m in mods]
            + [memory[m].feats.shape[0] for m in mods if memory.get(m) is not None]
        )
        mem = {m: self._check_memory(m, memory.get(m)) for m in mods}

        x = {m: tokens[m] for m in mods}
        for layer in self.layers:
            x = {m: layer[m].self_attend(x[m], pos[m]) for m in mods}  # Eq. 6
            if len(mods) > 1:  # Eq. 7, from F' of all modalities at once
                x = {m: layer[m].cross_attend(x[m], pos[m], *self._others(m, mods, x, pos)) for m in mods}
            x = {m: layer[m].attend_memory(x[m], pos[m], mem[m]) for m in mods}  # Eq. 9
            x = {m: layer[m].feed_forward(x[m]) for m in mods}
        return {m: self.final_norm[m](x[m]).expand(B, -1, -1) for m in mods}

    @staticmethod
    def _others(
        m: str, mods: list[str], x: dict[str, Tensor], pos: dict[str, Tensor]
    ) -> tuple[Tensor, Tensor]:
        """Tokens and positions of every modality but m, concatenated along tokens."""
        others = [o for o in mods if o != m]
        b = max(max(x[o].shape[0], pos[o].shape[0]) for o in others)
        feats = torch.cat([x[o].expand(b, -1, -1) for o in others], dim=1)
        ps = torch.cat([pos[o].expand(b, -1, -1) for o in others], dim=1)
        return feats, ps

    def _check_memory(self, m: str, mm: MemoryTokens | None) -> MemoryTokens | None:
        if mm is None or mm.num_tokens == 0 or not bool(mm.has_memory().any()):
            return None  # first frame: skip memory attention entirely
        if mm.feats.shape[-1] != self.mem_dim or mm.pos.shape[-1] != self.d_model:
            raise ValueError(
                f"`memory['{m}']` must have feats (B, S, {self.mem_dim}) and pos (B, S, "
                f"{self.d_model}), got {tuple(mm.feats.shape)} and {tuple(mm.pos.shape)}"
            )
        return mm

    # -- Eq. 8: memory tokens from stored entries ------------------------------------------------
    def time_slot(self, entry: MemoryEntry, frame_idx: int) -> int:
        """Temporal slot of an entry: 0 if prompted, else its frame distance (>= 1, clamped)."""
        if entry.is_prompted:
            return 0
        return min(max(abs(frame_idx - entry.frame_idx), 1), self.num_time_slots - 1)

    def build_memory(
        self,
        modality: str,
        entries: Sequence[Sequence[MemoryEntry]],
        *,
        umpe: UMPE,
        frame_idx: int,
        lidar_to_world,
        use_ego_motion: bool | None = None,
    ) -> MemoryTokens | None:
        """Memory of ``modality`` for B objects from their selected entries (``memory.MemoryEntry``).

        ``entries[b]`` lists object b's entries (``MemoryBank.select``); ``lidar_to_world`` is the
        current ego pose, from which each entry's T_{t<-t'} = relative_pose(L_t, entry pose)
        follows. Per object: every entry's spatial tokens (features, Phi(T x) + tpos[slot]), then
        every entry's object pointer split into d_model / mem_dim tokens (tpos only). Objects are
        padded to a common length; returns None if no object has any memory. Entries sharing a
        geometry tensor (the same frame, seen by several objects) are encoded once.
        """
        if modality not in self.modalities:
            raise ValueError(f"`modality` must be one of {self.modalities}, got {modality!r}")
        ego = self.use_ego_motion if use_ego_motion is None else use_ego_motion
        tpos, ptr_tpos = self.mem_tpos[modality], self.ptr_tpos[modality]
        cache: dict[tuple, Tensor] = {}
        feats, poss = [], []
        for obj_entries in entries:
            spatial_f, spatial_p, ptr_f, ptr_p = [], [], [], []
            for e in obj_entries:
                if modality not in e.feats:
                    continue
                slot = self.time_slot(e, frame_idx)
                geom = e.geometry[modality]
                # Same frame (and shared tensors) -> same Phi; the frame index keeps a per-camera
                # constant grid reused across frames from hitting the cache with another pose.
                key = (e.frame_idx, id(geom.xyz), id(geom.weights))
                if key not in cache:
                    T = relative_pose(lidar_to_world, e.lidar_to_world) if ego else None
                    cache[key] = encode_memory_positions(umpe, geom, T, ego)
                spatial_f.append(e.feats[modality])
                spatial_p.append(cache[key] + tpos[slot])
                ptr = e.obj_ptr.get(modality) if e.obj_ptr is not None else None
                if ptr is not None:
                    split = ptr.reshape(-1, self.mem_dim)  # (d_model / mem_dim, mem_dim)
                    ptr_f.append(split)
                    ptr_p.append(ptr_tpos[slot].expand(split.shape[0], -1))
            feats.append(
                torch.cat(spatial_f + ptr_f) if spatial_f or ptr_f else tpos.new_zeros(0, self.mem_dim)
            )
            poss.append(
                torch.cat(spatial_p + ptr_p) if spatial_p or ptr_p else tpos.new_zeros(0, self.d_model)
            )
        S = max((f.shape[0] for f in feats), default=0)
        if S == 0:
            return None
        lengths = torch.tensor([f.shape[0] for f in feats], device=tpos.device)
        mask = torch.arange(S, device=tpos.device)[None, :] >= lengths[:, None]  # True = padding
        return MemoryTokens(
            torch.stack([_pad_rows(f, S) for f in feats]),
            torch.stack([_pad_rows(p, S) for p in poss]),
            mask if bool(mask.any()) else None,
        )


def _pad_rows(t: Tensor, n: int) -> Tensor:
    """(s, C) -> (n, C) with zero rows appended (masked out by key_padding_mask)."""
    return F.pad(t, (0, 0, 0, n - t.shape[0]))
