"""Tests of sam4d_lite.modeling.mcma: Eq. 6-9 attention against per-object loops, padding, the lazy
broadcast, ego-motion alignment of memory positions (Eq. 8) and gradient flow."""

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from sam4d_lite.modeling.geometry import lift, relative_pose, se3_inverse, transform_points
from sam4d_lite.modeling.mcma import MCMA, MemoryTokens, align_memory, encode_memory_positions
from sam4d_lite.modeling.umpe import UMPE

D, MEM = 32, 16
MODS = ("img", "pts")


@dataclass
class Geometry:  # the fields of memory.TokenGeometry
    xyz: torch.Tensor
    uv_norm: torch.Tensor | None = None
    weights: torch.Tensor | None = None


@dataclass
class Entry:  # the fields of memory.MemoryEntry that memory attention reads
    frame_idx: int
    is_prompted: bool
    lidar_to_world: np.ndarray
    feats: dict
    geometry: dict
    obj_ptr: dict


def small_mcma(**kw) -> MCMA:
    torch.manual_seed(0)
    return MCMA(d_model=D, num_layers=2, num_heads=4, mem_dim=MEM, ffn_dim=48, **kw).eval()


def frame_inputs(batch: int = 1, T: dict | None = None):
    T = T or {"img": 12, "pts": 9}
    g = torch.Generator().manual_seed(1)
    tokens = {m: torch.randn(batch, n, D, generator=g) for m, n in T.items()}
    pos = {m: torch.randn(1, n, D, generator=g) for m, n in T.items()}
    return tokens, pos


def random_memory(lengths: list[int], seed: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    return [(torch.randn(n, MEM, generator=g), torch.randn(n, D, generator=g)) for n in lengths]


def padded(per_object, extra: int = 0, seed: int = 9) -> MemoryTokens:
    """Stack per-object memories with padding (garbage values, masked) up to max length + extra."""
    g = torch.Generator().manual_seed(seed)
    S = max(f.shape[0] for f, _ in per_object) + extra
    feats = torch.randn(len(per_object), S, MEM, generator=g) * 5
    pos = torch.randn(len(per_object), S, D, generator=g) * 5
    mask = torch.ones(len(per_object), S, dtype=torch.bool)
    for b, (f, p) in enumerate(per_object):
        feats[b, : len(f)], pos[b, : len(f)], mask[b, : len(f)] = f, p, False
    return MemoryTokens(feats, pos, mask)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(-np.pi, np.pi)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = rng.normal(size=3) * [500.0, 500.0, 1.0]  # world-scale translation
    return T


def front_camera():
    K = np.array([[120.0, 0.0, 64.0], [0.0, 110.0, 60.0], [0.0, 0.0, 1.0]])
    c2l = np.eye(4)
    c2l[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c2l[:3, 3] = [1.5, 0.1, 1.6]
    return K, c2l


# ---------------------------------------------------------------------------- Eq. 8


def test_align_memory_float64_and_switch():
    rng = np.random.default_rng(0)
    L_src, L_t = random_pose(rng), random_pose(rng)
    xyz = torch.randn(50, 3, dtype=torch.float32) * 20
    T = relative_pose(L_t, L_src)
    moved = align_memory(xyz, T, use_ego_motion=True)
    ref = (xyz.double().numpy() @ T[:3, :3].T) + T[:3, 3]
    assert moved.dtype == torch.float32 and np.allclose(moved.numpy(), ref, atol=1e-4)
    assert torch.equal(align_memory(xyz, T, use_ego_motion=False), xyz)
    with pytest.raises(ValueError, match="T_t_from_src"):
        align_memory(xyz, np.eye(3), use_ego_motion=True)
    with pytest.raises(ValueError, match="xyz"):
        align_memory(xyz[:, :2], T, use_ego_motion=True)


def test_moved_memory_positions_match_current_positions_of_static_scene():
    """Static world, moving ego: Phi(T_{t<-t'} x') equals the current frame's encoding of the
    same world points (Eq. 8); without ego-motion it does not."""
    rng = np.random.default_rng(1)
    L_src = random_pose(rng)
    motion = np.eye(4)
    c, s = np.cos(0.3), np.sin(0.3)
    motion[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    motion[:3, 3] = [8.0, 1.5, 0.0]  # the ego drove 8 m and turned 17 degrees
    L_t = L_src @ motion
    T = relative_pose(L_t, L_src)
    torch.manual_seed(0)
    umpe = UMPE(d_model=D, depth_bins=3, depth_range=(5.0, 45.0))  # bins 5, 15, 45 m

    # LiDAR tokens: world points seen from both frames.
    x_src = torch.tensor(rng.uniform(-20, 20, size=(30, 3)) * [1, 1, 0.1], dtype=torch.float32)
    x_world = transform_points(L_src, x_src.double())
    x_t = transform_points(se3_inverse(L_t), x_world).float()
    pts = encode_memory_positions(umpe, Geometry(xyz=x_src), T, use_ego_motion=True)
    assert torch.allclose(pts, umpe.encode_pts(x_t), atol=1e-4)
    still = encode_memory_positions(umpe, Geometry(xyz=x_src), T, use_ego_motion=False)
    assert (still - umpe.encode_pts(x_t)).abs().amax(-1).min() > 1e-2

    # Image tokens of frame t': pixels whose true depth is the middle bin (one-hot weights).
    K, c2l = front_camera()
    uv = torch.tensor(rng.uniform([10, 10], [118, 110], size=(20, 2)))
    xyz_bins = umpe.lift_pixels(uv, K, c2l)  # (20, 3, 3) in frame t'
    world_pts = transform_points(L_src, lift(uv, torch.full((20,), 15.0, dtype=torch.float64), K, c2l))
    here = transform_points(se3_inverse(L_t), world_pts).float()  # the same points, frame t
    geom = Geometry(
        xyz=xyz_bins, uv_norm=(uv / 128).float(), weights=torch.tensor([[0.0, 1.0, 0.0]]).expand(20, 3)
    )
    img = encode_memory_positions(umpe, geom, T, use_ego_motion=True) - umpe.sin_pe_2d(geom.uv_norm)
    assert torch.allclose(img, umpe.mlp_3d(here), atol=1e-4)
    img_still = encode_memory_positions(umpe, geom, T, use_ego_motion=False) - umpe.sin_pe_2d(geom.uv_norm)
    assert (img_still - umpe.mlp_3d(here)).abs().amax(-1).min() > 1e-2


# ---------------------------------------------------------------------------- Eq. 6, 7, 9


def test_batched_memory_attention_equals_per_object_loop():
    mcma = small_mcma()
    tokens, pos = frame_inputs()
    mems = {"img": random_memory([5, 12, 0], seed=2), "pts": random_memory([7, 3, 9], seed=3)}
    memory = {m: padded([(f, p) for f, p in mems[m]]) for m in MODS}
    with torch.no_grad():
        out = mcma(tokens, pos, memory)
        for b in range(3):
            one = {
                m: MemoryTokens(mems[m][b][0][None], mems[m][b][1][None]) if len(mems[m][b][0]) else None
                for m in MODS
            }
            ref = mcma(tokens, pos, one)
            for m in MODS:
                assert torch.allclose(out[m][b], ref[m][0], atol=1e-5), (m, b)
    assert out["img"].shape == (3, 12, D) and out["pts"].shape == (3, 9, D)


def test_padded_memory_entries_do_not_change_the_output():
    mcma = small_mcma()
    tokens, pos = frame_inputs()
    per_obj = random_memory([6, 4], seed=4)
    with torch.no_grad():
        a = mcma(tokens, pos, {"pts": padded(per_obj, extra=0, seed=5)})
        b = mcma(tokens, pos, {"pts": padded(per_obj, extra=7, seed=6)})  # more, different garbage
    for m in MODS:
        assert torch.allclose(a[m], b[m], atol=1e-6)


def test_lazy_broadcast_equals_naive_batched_path():
    mcma = small_mcma()
    tokens, pos = frame_inputs(batch=1)
    memory = {
        "img": padded(random_memory([5, 8, 2, 6], seed=7)),
        "pts": padded(random_memory([3, 3, 9, 1], seed=8)),
    }
    naive_tokens = {m: t.expand(4, -1, -1).clone() for m, t in tokens.items()}
    naive_pos = {m: p.expand(4, -1, -1).clone() for m, p in pos.items()}
    with torch.no_grad():
        lazy = mcma(tokens, pos, memory)
        naive = mcma(naive_tokens, naive_pos, memory)
    for m in MODS:
        assert lazy[m].shape == naive[m].shape == (4, tokens[m].shape[1], D)
        assert torch.allclose(lazy[m], naive[m], atol=1e-5)


def test_no_memory_uses_learned_embedding_and_cross_modal_attention():
    mcma = small_mcma()
    tokens, pos = frame_inputs()
    with torch.no_grad():
        first = mcma(tokens, pos)  # first, prompted frame
        empty = mcma(
            tokens,
            pos,
            {
                "img": MemoryTokens(
                    torch.zeros(2, 3, MEM), torch.zeros(2, 3, D), torch.ones(2, 3, dtype=torch.bool)
                )
            },
        )
        assert first["img"].shape == (1, 12, D) and empty["img"].shape == (2, 12, D)
        assert torch.allclose(empty["img"][1], first["img"][0], atol=1e-6)
        # Not a constant shift: every LayerNorm after it would remove one, so "+1 everywhere" left
        # the output equal up to rounding (and this check passed or failed with the CPU's rounding).
        mcma.layers[0]["img"].no_mem_embed.add_(torch.linspace(-1.0, 1.0, D))
        assert not torch.allclose(mcma(tokens, pos)["img"], first["img"], atol=1e-3)
        # Eq. 7: the camera tokens depend on the LiDAR tokens ...
        other = dict(tokens, pts=tokens["pts"] + 1)
        assert not torch.allclose(mcma(other, pos)["img"], mcma(tokens, pos)["img"])
        # ... and one modality alone (SAM4D-C / SAM4D-L) skips the cross-modal step.
        only = mcma({"img": tokens["img"]}, {"img": pos["img"]})
        assert set(only) == {"img"} and only["img"].shape == (1, 12, D)
        lidar_only = MCMA(d_model=D, mem_dim=MEM, modalities=("pts",))
        assert lidar_only({"pts": tokens["pts"]}, {"pts": pos["pts"]})["pts"].shape == (1, 9, D)


def test_bad_inputs_name_the_argument():
    mcma = small_mcma()
    tokens, pos = frame_inputs()
    with pytest.raises(ValueError, match="pos"):
        mcma(tokens, {"img": pos["img"], "pts": pos["pts"][:, :4]})
    with pytest.raises(ValueError, match="tokens"):
        mcma({"rgb": tokens["img"]}, pos)
    with pytest.raises(ValueError, match="memory"):
        mcma(tokens, pos, {"img": MemoryTokens(torch.zeros(1, 3, D), torch.zeros(1, 3, D))})
    with pytest.raises(ValueError, match="key_padding_mask"):
        MemoryTokens(torch.zeros(1, 3, MEM), torch.zeros(1, 3, D), torch.zeros(1, 3))
    with pytest.raises(ValueError, match="mem_dim"):
        MCMA(d_model=D, mem_dim=12)


# ---------------------------------------------------------------------------- from stored entries


def stored_entries(umpe: UMPE, rng: np.random.Generator, requires_grad: bool = False):
    """Three frames of memory for two objects (object 2 has none); geometry shared per frame."""
    K, c2l = front_camera()
    uv_norm, xyz_bins = umpe.lift_grid(3, 4, K, c2l, 64)
    frames = []
    for f in range(3):
        pose = random_pose(rng)
        geom = {
            "img": Geometry(xyz_bins, uv_norm, torch.softmax(torch.randn(12, umpe.num_bins), -1)),
            "pts": Geometry(torch.randn(5 + f, 3) * 10),
        }
        frames.append((f, pose, geom))

    def entry(f, pose, geom, prompted):
        feats = {
            "img": torch.randn(12, MEM, requires_grad=requires_grad),
            "pts": torch.randn(5 + f, MEM, requires_grad=requires_grad),
        }
        return Entry(
            f, prompted, pose, feats, geom, {m: torch.randn(D, requires_grad=requires_grad) for m in MODS}
        )

    objects = [
        [entry(*frames[0], True), entry(*frames[1], False), entry(*frames[2], False)],
        [entry(*frames[2], False)],
        [],
    ]
    return objects, random_pose(rng)


def test_build_memory_layout_and_positions():
    torch.manual_seed(0)
    umpe, mcma = UMPE(d_model=D), small_mcma()
    objects, L_t = stored_entries(umpe, np.random.default_rng(2))
    mem = mcma.build_memory("pts", objects, umpe=umpe, frame_idx=4, lidar_to_world=L_t)
    ptr_tokens = D // MEM
    lengths = [5 + 6 + 7 + 3 * ptr_tokens, 7 + ptr_tokens, 0]
    assert mem.feats.shape == (3, max(lengths), MEM) and mem.pos.shape == (3, max(lengths), D)
    assert mem.key_padding_mask.sum(1).tolist() == [max(lengths) - n for n in lengths]
    assert mem.has_memory().tolist() == [True, True, False]
    e = objects[0][1]  # unprompted, 3 frames before frame 4
    T = relative_pose(L_t, e.lidar_to_world)
    expect = umpe.encode_pts(align_memory(e.geometry["pts"].xyz, T, True)) + mcma.mem_tpos["pts"][3]
    assert torch.allclose(mem.pos[0, 5:11], expect, atol=1e-5)
    assert torch.equal(mem.feats[0, 5:11], e.feats["pts"])
    e0 = objects[0][0]  # prompted: temporal slot 0 whatever its distance
    T0 = relative_pose(L_t, e0.lidar_to_world)
    expect0 = umpe.encode_pts(align_memory(e0.geometry["pts"].xyz, T0, True)) + mcma.mem_tpos["pts"][0]
    assert torch.allclose(mem.pos[0, :5], expect0, atol=1e-5)
    # Pointers come after all spatial tokens, split into d_model / mem_dim tokens, temporal PE only.
    assert torch.equal(mem.feats[0, 18 : 18 + ptr_tokens].flatten(), objects[0][0].obj_ptr["pts"])
    assert torch.allclose(mem.pos[0, 18], mcma.ptr_tpos["pts"][0])
    # The image memory of object 1 equals the same entry encoded alone (shared-geometry cache).
    img = mcma.build_memory("img", objects, umpe=umpe, frame_idx=4, lidar_to_world=L_t)
    alone = mcma.build_memory("img", [objects[1]], umpe=umpe, frame_idx=4, lidar_to_world=L_t)
    n = alone.feats.shape[1]
    assert torch.allclose(img.pos[1, :n], alone.pos[0], atol=1e-6) and torch.equal(
        img.feats[1, :n], alone.feats[0]
    )
    no_ego = mcma.build_memory(
        "img", [objects[1]], umpe=umpe, frame_idx=4, lidar_to_world=L_t, use_ego_motion=False
    )
    assert not torch.allclose(no_ego.pos, alone.pos, atol=1e-3)
    assert mcma.build_memory("img", [[], []], umpe=umpe, frame_idx=4, lidar_to_world=L_t) is None


def test_gradients_reach_all_parameters():
    torch.manual_seed(0)
    umpe, mcma = UMPE(d_model=D), small_mcma()
    objects, L_t = stored_entries(umpe, np.random.default_rng(3), requires_grad=True)
    K, c2l = front_camera()
    pos_img, *_ = umpe.encode_image_tokens(torch.randn(1, D, 3, 4), K, c2l, 64)
    pts_xyz = torch.randn(1, 9, 3) * 10
    tokens = {
        "img": torch.randn(1, 12, D, requires_grad=True),
        "pts": torch.randn(1, 9, D, requires_grad=True),
    }
    pos = {"img": pos_img, "pts": umpe.encode_pts(pts_xyz)}
    memory = {m: mcma.build_memory(m, objects, umpe=umpe, frame_idx=3, lidar_to_world=L_t) for m in MODS}
    out = mcma(tokens, pos, memory)
    loss = sum((o * torch.randn_like(o)).sum() for o in out.values())
    loss.backward()
    missing = [
        n
        for n, p in list(mcma.named_parameters()) + list(umpe.named_parameters())
        if p.grad is None or p.grad.abs().sum() == 0
    ]
    assert not missing, missing
    assert all(t.grad is not None and t.grad.abs().sum() > 0 for t in tokens.values())
    assert (
        objects[0][0].feats["img"].grad.abs().sum() > 0 and objects[0][0].obj_ptr["pts"].grad.abs().sum() > 0
    )


def test_build_memory_reads_the_memory_banks_entries():
    from sam4d_lite.modeling.frame import TokenGeometry
    from sam4d_lite.modeling.memory import MemoryEntry

    torch.manual_seed(0)
    umpe, mcma = UMPE(d_model=D), small_mcma()
    pose = torch.eye(4, dtype=torch.float64)
    geom = {"pts": TokenGeometry(xyz=torch.randn(4, 3))}
    e = MemoryEntry(2, True, pose, {"pts": torch.randn(4, MEM)}, geom, {"pts": torch.randn(D)})
    mem = mcma.build_memory("pts", [[e]], umpe=umpe, frame_idx=5, lidar_to_world=pose)
    assert mem.feats.shape == (1, 4 + D // MEM, MEM) and mem.key_padding_mask is None
    assert torch.allclose(
        mem.pos[0, :4], umpe.encode_pts(geom["pts"].xyz) + mcma.mem_tpos["pts"][0], atol=1e-6
    )


def _attention_by_hand(attn, q_in, kv_in, q_pos=None, k_pos=None, mask=None, v_in=None):
    """softmax(Q K^T / sqrt(d)) V written out head by head and query by query, from the module's
    own projection weights: Q = W_q q_in (+ q_pos), K = W_k kv_in (+ k_pos), V = W_v v_in
    (``v_in`` defaults to ``kv_in``); keys where ``mask`` is True are left out."""
    Wq, bq = attn.q_proj.weight.double(), attn.q_proj.bias.double()
    Wk, bk = attn.k_proj.weight.double(), attn.k_proj.bias.double()
    Wv, bv = attn.v_proj.weight.double(), attn.v_proj.bias.double()
    Wo, bo = attn.out_proj.weight.double(), attn.out_proj.bias.double()
    Q = q_in.double() @ Wq.T + bq + (0 if q_pos is None else q_pos.double())
    K = kv_in.double() @ Wk.T + bk + (0 if k_pos is None else k_pos.double())
    V = (kv_in if v_in is None else v_in).double() @ Wv.T + bv
    H = attn.num_heads
    d = Q.shape[-1] // H
    out = torch.zeros_like(Q)
    for h in range(H):
        sl = slice(h * d, (h + 1) * d)
        for i in range(Q.shape[0]):
            logits = [float(Q[i, sl] @ K[j, sl]) / d ** 0.5 for j in range(K.shape[0])]
            keep = [j for j in range(K.shape[0]) if mask is None or not mask[j]]
            top = max(logits[j] for j in keep)
            w = {j: np.exp(logits[j] - top) for j in keep}
            total = sum(w.values())
            out[i, sl] = sum(w[j] / total * V[j, sl] for j in keep)
    return out @ Wo.T + bo


def test_one_layer_matches_eq_6_7_9_written_out():
    """One MCMA layer against Eq. 6-9 with explicit softmax(QK^T/sqrt(d))V loops: Eq. 6 self-attention
    (positions on queries and keys), Eq. 7 cross-modal attention on both modalities' F', Eq. 9
    memory attention with the query's UMPE and the key's moved position Phi(T x') added after
    the projections, padded memory keys ignored, then the feed-forward block."""
    torch.manual_seed(0)
    mcma = MCMA(d_model=D, num_layers=1, num_heads=2, mem_dim=MEM, ffn_dim=48, modalities=MODS).double().eval()
    T = {"img": 5, "pts": 4}
    x = {m: torch.randn(1, T[m], D, dtype=torch.float64) for m in MODS}
    pos = {m: torch.randn(1, T[m], D, dtype=torch.float64) for m in MODS}
    S = 6
    mem = {m: MemoryTokens(torch.randn(1, S, MEM, dtype=torch.float64), torch.randn(1, S, D, dtype=torch.float64),
                           torch.tensor([[False] * 4 + [True] * 2])) for m in MODS}
    with torch.no_grad():
        got = mcma(x, pos, mem)
        layer = mcma.layers[0]
        f1 = {}
        for m in MODS:  # Eq. 6: queries and keys LN(F) + P, values LN(F)
            a, h = layer[m].self_attn, layer[m].norm_self(x[m][0])
            f1[m] = x[m][0] + _attention_by_hand(a, h + pos[m][0], h + pos[m][0], v_in=h)
        f2 = {}
        for m in MODS:  # Eq. 7: queries LN(F'_m) + P_m, keys LN(F'_o) + P_o, values LN(F'_o)
            o = "pts" if m == "img" else "img"
            blk = layer[m]
            kv = blk.norm_cross_kv(f1[o])
            f2[m] = f1[m] + _attention_by_hand(blk.cross_attn, blk.norm_cross_q(f1[m]) + pos[m][0], kv + pos[o][0],
                                               v_in=kv)
        for m in MODS:  # Eq. 9 by hand, then the FFN and the final norm
            blk = layer[m]
            g, H = blk.pos_gain, blk.mem_attn.num_heads  # both positions: the same gain, channel c to head c % H
            il = [c for h in range(H) for c in range(h, D, H)]
            f3 = f2[m] + _attention_by_hand(blk.mem_attn, blk.norm_mem(f2[m]), mem[m].feats[0],
                                            q_pos=g * pos[m][0][:, il], k_pos=g * mem[m].pos[0][:, il],
                                            mask=mem[m].key_padding_mask[0])
            f4 = f3 + blk.ffn(blk.norm_ffn(f3))
            torch.testing.assert_close(got[m][0], mcma.final_norm[m](f4), atol=1e-9, rtol=1e-9)
