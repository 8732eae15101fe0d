"""SAM4DLite's step-level behaviour: variants, prompts of either modality, memory with ego-motion."""

import numpy as np
import pytest
import torch

from data_synth import SceneConfig, generate_sequence
from sam4d_lite.modeling.frame import FrameInput
from sam4d_lite.modeling.model import SAM4DConfig, SAM4DLite, build_sam4d
from sam4d_lite.modeling.prompts import ModalityPrompt, ObjectPrompt
from sam4d_lite.train import tiny_config


@pytest.fixture(scope="module")
def seq():
    return generate_sequence(SceneConfig(seed=4, num_frames=3, image_width=80, image_height=64, lidar_columns=256))


def click(m):
    pt = torch.tensor([[20.0, 30.0]]) if m == "img" else torch.tensor([[10.0, 2.0, -1.0]])
    return ObjectPrompt({m: ModalityPrompt(points=pt, labels=torch.tensor([1]))})


@pytest.mark.parametrize("variant, mods", [("sam4d", ("img", "pts")), ("camera-only", ("img",)),
                                           ("lidar-only", ("pts",)), ("no-ego", ("img", "pts"))])
def test_variants_walk_one_code_path(seq, variant, mods):
    torch.manual_seed(0)
    model = build_sam4d(tiny_config(), variant=variant).eval()
    assert model.modalities == mods
    with torch.no_grad():
        f0 = model.encode_frame(FrameInput.from_sequence(seq, 0))
        out = model.track_step(f0, [click(mods[0])], [[]], multimask=True)
        assert set(out.masks) == set(mods)
        assert all(v.shape[1] == 3 for v in out.all_masks.values()), "multimask gives 3 candidates"
        mem = model.encode_memory(f0, out, is_prompted=True)
        f1 = model.encode_frame(FrameInput.from_sequence(seq, 1))
        out1 = model.track_step(f1, [None], [mem])
    if "pts" in mods:
        assert out1.masks["pts"].shape == (1, len(seq.frames[1].points))
    if "img" in mods:
        assert out1.masks["img"].shape[-2:] == (tiny_config().image_size // 4,) * 2


def test_prompt_in_one_modality_gives_both_and_placeholder_is_used(seq):
    torch.manual_seed(0)
    model = SAM4DLite(tiny_config()).eval()
    with torch.no_grad():
        f0 = model.encode_frame(FrameInput.from_sequence(seq, 0))
        sparse = model.prompt_encoder.encode_sparse([click("img"), click("pts"), None], f0)
    # one click + the other modality's placeholder (no position), for each object
    assert sparse.shape[:2] == (3, 2)
    torch.testing.assert_close(sparse[0, 1], model.prompt_encoder.placeholder["pts"])
    torch.testing.assert_close(sparse[1, 0], model.prompt_encoder.placeholder["img"])
    torch.testing.assert_close(sparse[2, 0], model.prompt_encoder.placeholder["img"])


def test_image_click_and_lidar_point_share_positional_space(seq):
    """The prompt encoder gives an image click lifted at the right depth the same shared-MLP term
    as the LiDAR point it sees (UMPE, Eq. 3 and 5)."""
    from sam4d_lite.modeling.geometry import project

    model = SAM4DLite(tiny_config()).eval()
    with torch.no_grad():
        f0 = model.encode_frame(FrameInput.from_sequence(seq, 0))
        cam = f0.camera
        bins = model.umpe.depth_values
        d = float(bins[3])
        # a point straight ahead of the camera at bin 3's depth
        uv = torch.tensor([[cam.image_size / 2, cam.image_size / 2]], dtype=torch.float64)
        from sam4d_lite.modeling.geometry import lift

        xyz = lift(uv, torch.tensor([d], dtype=torch.float64), cam.K.double(), cam.camera_to_lidar.double()).float()
        uv_back, z = project(xyz.double(), cam.K.double(), cam.camera_to_lidar.double())
        torch.testing.assert_close(uv_back, uv)
        lifted = model.umpe.lift_pixels(uv.float(), cam.K, cam.camera_to_lidar)[0, 3]
        torch.testing.assert_close(model.umpe.mlp_3d(lifted), model.umpe.mlp_3d(xyz[0]), atol=1e-4, rtol=1e-4)


def test_ego_motion_switch_changes_memory_positions(seq):
    torch.manual_seed(0)
    cfg = tiny_config()
    a = SAM4DLite(cfg).eval()
    b = build_sam4d(cfg, variant="no-ego").eval()
    b.load_state_dict(a.state_dict())
    with torch.no_grad():
        f0 = a.encode_frame(FrameInput.from_sequence(seq, 0))
        out = a.track_step(f0, [click("img")], [[]])
        mem = a.encode_memory(f0, out, is_prompted=True)
        f2 = a.encode_frame(FrameInput.from_sequence(seq, 2))
        ma, mb = a.memory_tokens(f2, [mem]), b.memory_tokens(f2, [mem])
    # the ego moved between frames 0 and 2, so the moved positions differ from the stored ones
    assert not torch.allclose(ma["pts"].pos, mb["pts"].pos)
    torch.testing.assert_close(ma["pts"].feats, mb["pts"].feats)


def test_config_validation_and_parameter_counts():
    with pytest.raises(ValueError, match="modalities"):
        SAM4DConfig(modalities=("img", "radar"))
    with pytest.raises(ValueError, match="image_size"):
        SAM4DConfig(image_size=100)
    counts = SAM4DLite(tiny_config()).parameter_counts()
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")
    assert {"image_encoder", "lidar_encoder", "mcma", "mask_decoder", "memory_encoder"} <= set(counts)


def test_lidar_box_prompt_lifts_bev_corners(seq):
    from sam4d_lite.modeling.prompt_encoder import lidar_box_corners

    pts = torch.tensor([[0.0, 0.0, -1.0], [1.0, 1.0, 0.5], [5.0, 5.0, 3.0]])
    c = lidar_box_corners(torch.tensor([[-0.5, -0.5], [1.5, 1.5]]), pts)
    assert c.shape == (2, 3) and float(c[0, 2]) in (-1.0, 0.5)
    c = lidar_box_corners(torch.tensor([[10.0, 10.0], [11.0, 11.0]]), pts)
    assert float(c[0, 2]) == 0.0


def test_a_given_image_mask_becomes_cells_by_their_covered_fraction():
    from types import SimpleNamespace

    from sam4d_lite.modeling.model import MASK_CELL_COVER, mask_to_logits

    rng = np.random.default_rng(0)
    mask = torch.zeros(64, 64)
    mask[:, 5:8] = 1  # a pole 3 pixels wide: 3/4 of cell column 1
    mask[:, 22:24] = 1  # 2 pixels: 1/2 of cell column 5
    mask[:, 40] = 1  # 1 pixel: 1/4 of cell column 10
    mask[rng.random((64, 64)) < 0.05] = 1
    frame = SimpleNamespace(image=SimpleNamespace(s4=torch.zeros(1, 1, 16, 16)), points=torch.zeros(1, 3))
    logits = mask_to_logits("img", mask, frame)
    cover = mask.numpy().reshape(16, 4, 16, 4).mean(axis=(1, 3))  # the definition: each cell's covered fraction
    np.testing.assert_array_equal(logits.numpy() > 0, cover > MASK_CELL_COVER)
    np.testing.assert_allclose(logits.numpy(), (cover - MASK_CELL_COVER) * 20.0, atol=1e-5)
    assert (logits[:, 1] > 0).all() and not (logits[:, 10] > 0).all()
    np.testing.assert_array_equal(mask_to_logits("pts", torch.tensor([1.0, 0.0]), frame).numpy(), [10.0, -10.0])


def test_recomputed_mask_heads_give_the_same_gradients(seq):
    """``MaskDecoder.recompute_heads`` (training's activation checkpointing of the mask logits)
    changes what is kept for the backward pass, not the result: same logits, same gradients."""
    torch.manual_seed(0)
    model = SAM4DLite(tiny_config()).train()
    prompts = [click("img"), click("pts"), ObjectPrompt({"img": ModalityPrompt(mask=torch.rand(16, 16))})]
    grads = []
    for recompute in (False, True):
        model.zero_grad()
        model.mask_decoder.recompute_heads = recompute
        f0 = model.encode_frame(FrameInput.from_sequence(seq, 0))
        out = model.track_step(f0, prompts, [[], [], []], multimask=False)
        loss = sum((torch.sigmoid(v) * torch.linspace(0, 1, v.numel()).reshape(v.shape)).sum() for v in out.masks.values())
        loss.backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and any(k.startswith("mask_decoder.hyper") for k in grads[0])
    for k in grads[0]:
        # float32 sums taken in another order (the recomputed pass): the encoder's first weights,
        # ten layers down, differ in the 4th digit
        torch.testing.assert_close(grads[1][k], grads[0][k], rtol=1e-3, atol=1e-4, msg=lambda s, k=k: f"{k}: {s}")
