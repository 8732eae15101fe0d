"""The model and the interactive predictor on a small generated sequence (an untrained tiny model:
these tests check shapes, plumbing and errors; quality is the evaluate command's job)."""

import numpy as np
import pytest
import torch

from data_synth import SceneConfig, generate_sequence
from sam4d_lite import mask_transfer
from sam4d_lite.mask_carry import BOUND_GROUND
from sam4d_lite.memory import MemoryBank
from sam4d_lite.model import FrameInput, SAM4DLite
from sam4d_lite.predictor import FILL_LOGIT, SAM4DPredictor
from sam4d_lite.prompts import ModalityPrompt, ObjectPrompt
from sam4d_lite.train import tiny_config


@pytest.fixture(scope="module")
def seq():
    return generate_sequence(SceneConfig(seed=3, num_frames=6, image_width=96, image_height=64, lidar_columns=256))


@pytest.fixture(scope="module")
def predictor():
    torch.manual_seed(0)
    return SAM4DPredictor(SAM4DLite(tiny_config()))


def _some_instance(seq, frame=0, camera="FRONT"):
    inst = seq.frames[frame].instance_maps[camera]
    ids, counts = np.unique(inst[inst > 0], return_counts=True)
    oid = int(ids[np.argmax(counts)])
    v, u = np.argwhere(inst == oid)[0]
    return oid, float(u) + 0.5, float(v) + 0.5


def test_click_in_image_gives_masks_in_both_modalities(seq, predictor):
    state = predictor.init_state(seq)
    oid, u, v = _some_instance(seq)
    f, ids, out = predictor.add_new_points_or_box(state, 0, oid, points=[[u, v]], labels=[1])
    H, W = seq.frames[0].images["FRONT"].shape[:2]
    assert f == 0 and ids == [oid]
    assert out["img"].shape == (1, H, W)
    assert out["pts"].shape == (1, len(seq.frames[0].points))
    assert torch.isfinite(out["img"]).all() and torch.isfinite(out["pts"]).all()


def test_lidar_click_and_box_and_mask(seq, predictor):
    state = predictor.init_state(seq)
    fr = seq.frames[1]
    i = int(np.argmax(fr.point_instance > 0))
    p = fr.points[i]
    predictor.add_new_points_or_box(state, 1, 7, points=[p], labels=[1], modality="pts")
    _, _, out = predictor.add_new_points_or_box(state, 1, 7, box=[[p[0] - 1, p[1] - 1], [p[0] + 1, p[1] + 1]],
                                                modality="pts", clear_old_points=False)
    assert out["img"].shape[0] == 1
    _, ids, out = predictor.add_new_mask(state, 1, 8, fr.point_instance == fr.point_instance[i], modality="pts")
    assert ids == [7, 8]
    # a mask prompt is kept as that modality's output (SAM2 behaviour)
    assert torch.equal(out["pts"][1] > 0, torch.as_tensor(fr.point_instance == fr.point_instance[i]))


def test_propagation_forward_reverse_and_late_object(seq, predictor):
    state = predictor.init_state(seq)
    oid, u, v = _some_instance(seq)
    predictor.add_new_points_or_box(state, 0, oid, points=[[u, v]], labels=[1])
    frames = [f for f, _, _ in predictor.propagate_in_video(state)]
    assert frames == list(range(seq.num_frames))
    # a second object added mid-sequence is tracked from there on
    oid2, u2, v2 = _some_instance(seq, frame=3)
    predictor.add_new_points_or_box(state, 3, 1000 + oid2, points=[[u2, v2]], labels=[1])
    seen = {}
    for f, ids, out in predictor.propagate_in_video(state):
        seen[f] = (ids, out)
    assert sorted(seen) == list(range(seq.num_frames))
    ids, out = seen[1]
    assert ids == [oid, 1000 + oid2]
    assert (out["img"][1] < -100).all(), "an object is not tracked before its first prompt"
    assert state.objects[1000 + oid2].results.keys() >= {3, 4, 5}
    rev = [f for f, _, _ in predictor.propagate_in_video(state, start_frame_idx=5, reverse=True)]
    assert rev == list(range(5, -1, -1))
    assert 2 in state.objects[1000 + oid2].results, "reverse propagation tracks the late object backwards"


def test_memory_bank_is_bounded_and_selects_neighbours():
    bank = MemoryBank(max_unprompted=2, max_prompted=1, keep=4)

    class E:
        def __init__(self, f, p):
            self.frame_idx, self.is_prompted = f, p

    bank.add(E(0, True))
    for f in range(1, 12):
        bank.add(E(f, False))
    assert len(bank) <= 1 + 5
    sel = bank.select(12)
    assert [e.frame_idx for e in sel] == [0, 11, 10]
    assert [e.frame_idx for e in bank.select(9, reverse=True)] == [0, 10, 11]


def test_batched_objects_equal_one_at_a_time(seq):
    """B objects tracked together (memory padded across objects) equal each tracked alone."""
    torch.manual_seed(0)
    model = SAM4DLite(tiny_config()).eval()
    with torch.no_grad():
        f0 = model.encode_frame(FrameInput.from_sequence(seq, 0))
        f1 = model.encode_frame(FrameInput.from_sequence(seq, 1))
        prompts = [ObjectPrompt({"img": ModalityPrompt(points=torch.tensor([[10.0, 20.0]]), labels=torch.tensor([1]))}),
                   ObjectPrompt({"pts": ModalityPrompt(points=torch.tensor([[8.0, 1.0, -1.0]]), labels=torch.tensor([1]))})]
        out0 = model.track_step(f0, prompts, [[], []])
        mem = model.encode_memory(f0, out0, is_prompted=True)
        # object 0 remembers one frame, object 1 two (different memory lengths -> padding)
        out_extra = model.track_step(f1, [prompts[1]], [[mem[1]]])
        mem_b1 = [mem[1], model.encode_memory(f1, out_extra, is_prompted=True)[0]]
        together = model.track_step(f1, [None, None], [[mem[0]], mem_b1])
        alone = [model.track_step(f1, [None], [[mem[0]]]), model.track_step(f1, [None], [mem_b1])]
    for m in ("img", "pts"):
        for b in range(2):
            torch.testing.assert_close(together.masks[m][b], alone[b].masks[m][0], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("kwargs, match", [
    (dict(points=[[1e6, 5]], labels=[1]), "outside"),
    (dict(points=[[np.nan, 5]], labels=[1]), "NaN"),
    (dict(points=[[5, 5]], labels=[2]), "labels"),
    (dict(points=[[5, 5], [6, 6]], labels=[1]), "labels"),
    (dict(box=[50, 40, 10, 10]), "swapped"),
    (dict(points=[[5, 5, 1]], labels=[1]), "points"),
    (dict(), "points"),
])
def test_bad_prompts_raise_clear_errors(seq, predictor, kwargs, match):
    state = predictor.init_state(seq)
    with pytest.raises(ValueError, match=match):
        predictor.add_new_points_or_box(state, 0, 1, **kwargs)


def test_bad_frame_and_modality(seq, predictor):
    state = predictor.init_state(seq)
    with pytest.raises(ValueError, match="frame_idx"):
        predictor.add_new_points_or_box(state, seq.num_frames, 1, points=[[5, 5]], labels=[1])
    with pytest.raises(ValueError, match="modality"):
        predictor.add_new_points_or_box(state, 0, 1, points=[[5, 5]], labels=[1], modality="radar")
    with pytest.raises(ValueError, match="prompt"):
        list(predictor.propagate_in_video(state))


def test_bad_sequences_rejected(seq, predictor):
    import copy

    bad = copy.deepcopy(seq)
    bad.frames[2].points = np.zeros((0, 3), np.float32)
    with pytest.raises(ValueError, match="empty point cloud"):
        predictor.init_state(bad)
    bad = copy.deepcopy(seq)
    bad.frames[1].lidar_to_world = bad.frames[1].lidar_to_world @ np.diag([2.0, 1, 1, 1])
    with pytest.raises(ValueError, match="lidar_to_world"):
        predictor.init_state(bad)


@pytest.mark.parametrize("carry", [True, False])
def test_propagated_frames_get_the_carried_masks(seq, carry, monkeypatch):
    """With ``carry_masks`` every tracked frame's prompt is the previous frame's result, moved
    (mask_carry.py); with it off, tracking sees memory alone (the paper's design). Without the
    second image pass (cross_refine, test_mask_transfer.py), whose prompts are this pass's masks."""
    torch.manual_seed(0)
    pred = SAM4DPredictor(SAM4DLite(tiny_config(carry_masks=carry)), cross_refine=())
    state = pred.init_state(seq)
    fr = seq.frames[0]
    inst = fr.point_instance[np.argmax(fr.point_instance > 0)]
    pred.add_new_mask(state, 0, 1, fr.point_instance == inst, modality="pts")
    seen = []
    real = pred.model.decode
    monkeypatch.setattr(pred.model, "decode", lambda f, prompts, mem, **kw: seen.append(prompts) or real(f, prompts, mem, **kw))
    list(pred.propagate_in_video(state, max_frame_num_to_track=2))
    assert len(seen) == 2
    if not carry:
        assert all(p == [None] for p in seen)
        return
    first = seen[0][0].by_modality["pts"].mask  # frame 1 carries frame 0's mask prompt
    assert first.shape == (len(seq.frames[1].points),) and first.max() > 0.99
    assert (first > 0.5).sum() > 0.5 * (seq.frames[1].point_instance == inst).sum()


@pytest.mark.parametrize("found_in_lidar", [True, False])
def test_a_correction_click_refines_both_modalities(seq, found_in_lidar, monkeypatch):
    """A corrective image click (clear_old_points=False) sends the frame's previous masks of every
    modality the object was found in as dense prompts, as the trainer's corrective prompts do;
    a modality where it was judged absent gets none. (Without lifting the image clicks into the
    LiDAR, which adds LiDAR clicks: test_mask_transfer.py.)"""
    torch.manual_seed(0)
    pred = SAM4DPredictor(SAM4DLite(tiny_config()), lift_clicks=False)
    state = pred.init_state(seq)
    oid, u, v = _some_instance(seq)
    pred.add_new_points_or_box(state, 0, oid, points=[[u, v]], labels=[1])
    res = state.objects[oid].results[0]
    res.object_score["pts"] = 3.0 if found_in_lidar else -3.0
    seen = []
    real = pred.model.decode
    monkeypatch.setattr(pred.model, "decode", lambda f, prompts, mem, **kw: seen.append(prompts) or real(f, prompts, mem, **kw))
    pred.add_new_points_or_box(state, 0, oid, points=[[u + 2, v]], labels=[0], clear_old_points=False)
    call = seen[0][0]
    assert len(call.by_modality["img"].points) == 2
    assert torch.allclose(call.by_modality["img"].mask, torch.sigmoid(res.logits["img"].float()))
    if found_in_lidar:
        assert torch.allclose(call.by_modality["pts"].mask, torch.sigmoid(res.logits["pts"].float()))
        assert call.by_modality["pts"].points is None
    else:
        assert "pts" not in call.by_modality
    assert "pts" not in state.objects[oid].prompts[0].by_modality  # the stored prompt is only what was given


def test_a_click_on_a_tracked_frame_refines_a_single_mask(seq, monkeypatch):
    """SAM's rule: several candidates only for a lone click with nothing else; a click that refines
    a tracked frame comes with that frame's masks, so it gets one output (as in training). Without
    the cross-modal rounds, which decode the frame again with masks, and the lifted clicks, which
    make one click two (test_mask_transfer.py)."""
    torch.manual_seed(0)
    pred = SAM4DPredictor(SAM4DLite(tiny_config()), cross_rounds=0, lift_clicks=False)
    state = pred.init_state(seq)
    oid, u, v = _some_instance(seq)
    calls = []
    real = pred.model.decode
    monkeypatch.setattr(pred.model, "decode",
                        lambda f, prompts, mem, multimask=False: calls.append(multimask) or real(f, prompts, mem, multimask=multimask))
    pred.add_new_points_or_box(state, 0, oid, points=[[u, v]], labels=[1])
    assert calls == [True]  # a lone first click
    list(pred.propagate_in_video(state, max_frame_num_to_track=1))
    calls.clear()
    pred.add_new_points_or_box(state, 1, oid, points=[[u, v]], labels=[1], clear_old_points=False)
    assert calls == [False]


def test_non_overlapping_matches_a_plain_loop():
    from sam4d_lite.predictor import non_overlapping

    g = torch.Generator().manual_seed(0)
    logits = torch.randn(4, 6, 5, generator=g) * 8
    present = torch.tensor([True, False, True, True])
    got = non_overlapping(logits, present)
    want = logits.clone()
    for i in range(6):
        for j in range(5):
            best = max((b for b in range(4) if present[b]), key=lambda b: float(logits[b, i, j]))
            for b in range(4):
                if present[b] and b != best:
                    want[b, i, j] = min(float(logits[b, i, j]), -10.0)
    torch.testing.assert_close(got, want)
    assert ((got[present] > 0).sum(0) <= 1).all()  # one present owner at most
    torch.testing.assert_close(non_overlapping(logits, torch.tensor([True, False, False, False])), logits)


@pytest.mark.parametrize("non_overlap", [True, "output", False])
def test_objects_tracked_together_share_no_point(seq, non_overlap):
    """``True`` ("track"): what is stored (carried, remembered) and returned shares nothing;
    ``"output"``: only what is returned; ``False``: both overlap (the untrained model's masks do)."""
    torch.manual_seed(0)
    pred = SAM4DPredictor(SAM4DLite(tiny_config()), non_overlap=non_overlap)
    state = pred.init_state(seq)
    inst = seq.frames[0].instance_maps["FRONT"]
    ids, counts = np.unique(inst[inst > 0], return_counts=True)
    for oid in ids[np.argsort(-counts)][:3]:
        v, u = np.argwhere(inst == oid)[0]
        pred.add_new_points_or_box(state, 0, int(oid), points=[[float(u), float(v)]], labels=[1])
    shared_out = shared_stored = 0
    for t, obj_ids, out in pred.propagate_in_video(state):
        if t == 0:
            continue
        shared_out += int(((out["pts"] > 0).sum(0) > 1).sum())
        for m in out:  # the stored stride-4 cells and per-point logits of the objects judged present
            cells = torch.stack([state.objects[o].results[t].logits[m].float() for o in obj_ids])
            scores = torch.tensor([state.objects[o].results[t].object_score[m] for o in obj_ids])
            shared_stored += int(((cells[scores > 0] > 0).sum(0) > 1).sum())
    assert (shared_out == 0) == (non_overlap is not False)
    assert (shared_stored == 0) == (non_overlap is True), "the untrained model's masks overlap, else this is vacuous"
    with pytest.raises(ValueError, match="non_overlap"):
        SAM4DPredictor(SAM4DLite(tiny_config()), non_overlap="sometimes")


def test_the_predictor_runs_the_model_at_its_test_resolution(seq):
    """``test_image_size``: a model trained at 64 px runs at 96; every stride-4 map, the carry's flow
    and the prompts' pixels follow the frame's side, and masks still come back at the camera's size."""
    torch.manual_seed(0)
    model = SAM4DLite(tiny_config(test_image_size=96))
    pred = SAM4DPredictor(model)
    assert pred.image_size == 96 and SAM4DPredictor(model, image_size=80).image_size == 80
    state = pred.init_state(seq)
    oid, u, v = _some_instance(seq)
    pred.add_new_points_or_box(state, 0, oid, points=[[u, v]], labels=[1])
    frames = list(pred.propagate_in_video(state))
    feats = pred.frame_features(state, 1)
    assert feats.camera.image_size == 96 and feats.image.s4.shape[-2:] == (24, 24)
    H, W = seq.frames[0].images["FRONT"].shape[:2]
    assert len(frames) == seq.num_frames and frames[-1][2]["img"].shape[-2:] == (H, W)
    # The click lands on the same camera pixel at either side: model pixels scale with the side.
    at_64 = SAM4DPredictor(SAM4DLite(tiny_config()))._to_model_pixels(np.array([[u, v]]), state, "points")
    assert torch.allclose(pred._to_model_pixels(np.array([[u, v]]), state, "points") + 0.5, (at_64 + 0.5) * 1.5)
    with pytest.raises(ValueError, match="test_image_size"):
        tiny_config(test_image_size=90)
    with pytest.raises(ValueError, match="carry_warp"):
        tiny_config(carry_warp="optical")
    with pytest.raises(ValueError, match="image_size"):
        SAM4DPredictor(model, image_size=90)


def test_blend_carry_matches_its_formula_and_leaves_objects_without_a_carry():
    from sam4d_lite.predictor import CARRY_PROB_CLAMP, blend_carry

    g = torch.Generator().manual_seed(0)
    masks = {"img": torch.randn(4, 6, 6, generator=g) * 5, "pts": torch.randn(4, 10, generator=g) * 5}
    before = {m: v.clone() for m, v in masks.items()}
    holds = torch.rand(6, 6, generator=g)
    holds[0, 0] = 0.9
    carried = [
        ObjectPrompt({"img": ModalityPrompt(mask=holds), "pts": ModalityPrompt(mask=torch.rand(10, generator=g))}),
        None,  # no result on the previous frame
        ObjectPrompt({"img": ModalityPrompt(mask=torch.full((6, 6), 0.2)), "pts": ModalityPrompt(mask=torch.ones(10))}),
        ObjectPrompt({"pts": ModalityPrompt(mask=torch.ones(10))}),  # no image carry at all
    ]
    blend_carry(masks, carried, {"img": 0.3})
    for b in range(4):
        c = carried[b].by_modality.get("img") if carried[b] is not None else None
        if c is not None and float(c.mask.max()) > 0.5:  # by hand: (1 - w) decoded + w logit(carried)
            p = c.mask.clamp(CARRY_PROB_CLAMP, 1 - CARRY_PROB_CLAMP)
            want = 0.7 * before["img"][b] + 0.3 * torch.log(p / (1 - p))
        else:  # an empty carry (judged absent there) or none keeps the decoder's logits
            want = before["img"][b]
        torch.testing.assert_close(masks["img"][b], want)
    torch.testing.assert_close(masks["pts"], before["pts"])  # share 0: untouched


def test_carry_blend_is_checked_and_changes_only_tracked_frames(seq):
    with pytest.raises(ValueError, match="carry_blend"):
        SAM4DPredictor(SAM4DLite(tiny_config()), carry_blend={"img": 1.0})
    with pytest.raises(ValueError, match="carry_blend"):
        SAM4DPredictor(SAM4DLite(tiny_config()), carry_blend={"rgb": 0.3})
    torch.manual_seed(0)
    model = SAM4DLite(tiny_config())
    oid, u, v = _some_instance(seq)
    outs = []
    for blend in ({}, {"img": 0.5}):
        pred = SAM4DPredictor(model, carry_blend=blend)
        state = pred.init_state(seq)
        pred.add_new_points_or_box(state, 0, oid, points=[[u, v]], labels=[1])
        outs.append([out for _, _, out in pred.propagate_in_video(state)])
    plain, blended = outs
    torch.testing.assert_close(plain[0]["img"], blended[0]["img"])  # the prompted frame keeps its result
    assert any(not torch.equal(a["img"], b["img"]) for a, b in zip(plain[1:], blended[1:]))


def test_lidar_support_is_checked_and_moves_only_tracked_image_logits(seq, monkeypatch):
    for bad in (-0.1, "0.5", True):
        with pytest.raises(ValueError, match="lidar_support"):
            SAM4DPredictor(SAM4DLite(tiny_config()), lidar_support=bad)
    assert SAM4DPredictor(SAM4DLite(tiny_config(modalities=("img",))), lidar_support=0.5).lidar_support == 0
    torch.manual_seed(0)
    model = SAM4DLite(tiny_config())
    oid, u, v = _some_instance(seq)
    # An untrained model's LiDAR masks may hold nothing: make every object present and its LiDAR
    # mask hold half the points, so that the rule has something to add.
    real = model.decode

    def decode(frame, prompts, cond, **kw):
        out = real(frame, prompts, cond, **kw)
        n = out.masks["pts"].shape[-1]
        out.masks["pts"] = torch.where(torch.arange(n) % 2 == 0, 5.0, -5.0).expand_as(out.masks["pts"]).clone()
        for m in out.object_score:
            out.object_score[m] = torch.full_like(out.object_score[m], 3.0)
        return out

    monkeypatch.setattr(model, "decode", decode)
    outs = []
    for w in (0.0, 0.5):
        pred = SAM4DPredictor(model, lidar_support=w, carry_blend={})
        state = pred.init_state(seq)
        pred.add_new_points_or_box(state, 0, oid, points=[[u, v]], labels=[1])
        list(pred.propagate_in_video(state, max_frame_num_to_track=2))
        outs.append(state.objects[oid].results)
    plain, supported = outs
    assert torch.equal(plain[0].logits["img"], supported[0].logits["img"])  # the prompted frame: untouched
    for t in (1, 2):
        assert torch.equal(plain[t].logits["pts"], supported[t].logits["pts"])  # the LiDAR: untouched
    # Frame 1 is decoded from the same carry in both runs (frame 2 from each run's own frame 1).
    probs = torch.sigmoid(plain[1].logits["pts"].float())[None]
    want = plain[1].logits["img"].float() + 0.5 * mask_transfer.lidar_support(probs, pred.frame_features(state, 1))[0]
    assert not torch.allclose(want, plain[1].logits["img"].float())
    torch.testing.assert_close(supported[1].logits["img"].float(), want, atol=2e-2, rtol=1e-3)  # float16 results


def test_still_geometry_adds_a_still_objects_moved_mask_to_the_returned_masks_only(seq):
    """A still object prompted by its masks on frame 0: with ``still_geometry`` the returned image
    logits are the plain ones raised to STILL_LOGIT exactly on ``mask_carry.still_mask`` of the given
    mask (and lowered to -STILL_LOGIT everywhere else for an object under STILL_THIN cells wide);
    what is tracked (the stored results) does not change."""
    from sam4d_lite.mask_carry import mask_width, still_mask
    from sam4d_lite.predictor import STILL_LOGIT, STILL_THIN

    with pytest.raises(ValueError, match="still_geometry"):
        SAM4DPredictor(SAM4DLite(tiny_config()), still_geometry="yes")
    still = {c.id for c in seq.classes if c.name in ("pole", "building", "vegetation")}
    f0 = seq.frames[0]
    cands = [i.id for i in seq.instances if i.class_id in still
             and (f0.instance_maps["FRONT"] == i.id).sum() >= 20 and (f0.point_instance == i.id).sum() >= 5]
    cam = seq.cameras["FRONT"]
    K, c2l = torch.as_tensor(cam.K), torch.as_tensor(cam.camera_to_lidar)

    def moved(oid, t):
        fr = seq.frames[t]
        return still_mask(f0.instance_maps["FRONT"] == oid, torch.as_tensor(f0.points[f0.point_instance == oid]),
                          torch.as_tensor(f0.lidar_to_world), torch.as_tensor(fr.lidar_to_world),
                          torch.as_tensor(fr.points), K, c2l)

    # The test scene's LiDAR is coarse (256 columns): a still surface is resampled up to ~0.5 m away,
    # so only some still objects pass for still on some frames. Take one that does.
    oid = next((o for o in cands if any(moved(o, t) is not None for t in range(1, seq.num_frames))), None)
    assert oid is not None, "the test scene needs a still object seen by both sensors"
    torch.manual_seed(0)
    model = SAM4DLite(tiny_config())
    runs, states = {}, {}
    for on in (False, True):
        pred = SAM4DPredictor(model, still_geometry=on)
        state = pred.init_state(seq)
        pred.add_new_mask(state, 0, oid, f0.instance_maps["FRONT"] == oid, modality="img")
        pred.add_new_mask(state, 0, oid, f0.point_instance == oid, modality="pts")
        runs[on] = ({t: out["img"][0] for t, _, out in pred.propagate_in_video(state)}, state.objects[oid].results)
        states[on] = (pred, state)
    (plain, res_plain), (geo, res_geo) = runs[False], runs[True]
    thin = mask_width(f0.instance_maps["FRONT"] == oid) < STILL_THIN * 4 * cam.width / pred.image_size
    changed_somewhere = False
    for t in range(1, seq.num_frames):
        for m in ("img", "pts"):
            assert torch.equal(res_plain[t].logits[m], res_geo[t].logits[m])  # tracking untouched
        mv = moved(oid, t)
        rest = plain[t].clamp(max=-STILL_LOGIT) if thin else plain[t]
        want = plain[t] if mv is None else torch.where(mv, plain[t].clamp(min=STILL_LOGIT), rest)
        assert torch.equal(geo[t], want)
        changed_somewhere |= not torch.equal(geo[t], plain[t])
    assert changed_somewhere
    # A frame the user corrects (a negative click) shows what the user's prompts give, not the moved mask.
    t = next(t for t in range(1, seq.num_frames) if not torch.equal(geo[t], plain[t]))
    ys, xs = np.nonzero(seq.frames[t].instance_maps["FRONT"] == oid)
    click = dict(points=[[float(xs[0]), float(ys[0])]], labels=[0], clear_old_points=False)
    outs = [p.add_new_points_or_box(st, t, oid, **click)[2]["img"][0] for p, st in (states[False], states[True])]
    assert torch.equal(outs[0], outs[1])


def test_still_geometry_anchors_an_image_only_prompt_on_the_points_its_mask_shows(seq):
    """Prompted by its image mask alone, a still object's anchor holds the LiDAR points that mask
    shows (``mask_carry.mask_points``), not the decoder's LiDAR guess; with a LiDAR mask given too,
    that mask's points."""
    from sam4d_lite.mask_carry import mask_points

    f0 = seq.frames[0]
    cam = seq.cameras["FRONT"]
    ids, counts = np.unique(f0.point_instance[f0.point_instance > 0], return_counts=True)
    oid = next(int(i) for i in ids[np.argsort(-counts)] if (f0.instance_maps["FRONT"] == i).sum() >= 20)
    torch.manual_seed(0)
    pred = SAM4DPredictor(SAM4DLite(tiny_config()))
    state = pred.init_state(seq)
    pred.add_new_mask(state, 0, oid, f0.instance_maps["FRONT"] == oid, modality="img")
    want = mask_points(f0.instance_maps["FRONT"] == oid, torch.as_tensor(f0.points), torch.as_tensor(cam.K),
                       torch.as_tensor(cam.camera_to_lidar))
    anchor = state.objects[oid].anchor
    assert anchor is not None and anchor[0] == 0 and len(want) >= 3 and torch.equal(anchor[2], want)
    pred.add_new_mask(state, 0, oid, f0.point_instance == oid, modality="pts")  # the anchor is set on image masks
    pred.add_new_mask(state, 0, oid, f0.instance_maps["FRONT"] == oid, modality="img")
    assert torch.equal(state.objects[oid].anchor[2], torch.as_tensor(f0.points[f0.point_instance == oid]))


def test_cluster_bound_drops_a_neighbour_the_tracked_lidar_mask_spreads_onto(seq, monkeypatch):
    """A car tracked from frame 0 whose decoded LiDAR mask on later frames spreads onto a second car
    apart from it: with ``cluster_bound`` the second car's points are switched off (their logits at
    most -10), the first car's and the prompted frame's are the decoder's."""
    with pytest.raises(ValueError, match="cluster_bound"):
        SAM4DPredictor(SAM4DLite(tiny_config()), cluster_bound="yes")
    assert not SAM4DPredictor(SAM4DLite(tiny_config(modalities=("pts",))), cluster_bound=True).cluster_bound
    car_ids = {i.id for i in seq.instances if i.class_id == next(c.id for c in seq.classes if c.name == "car")}
    frames = range(3)

    def car_points(t, oid):
        return seq.frames[t].point_instance == oid

    a = max(car_ids, key=lambda oid: int(car_points(0, oid).sum()))
    apart = [oid for oid in car_ids if oid != a and all(
        car_points(t, oid).sum() >= 10 and np.linalg.norm(
            seq.frames[t].points[car_points(t, oid)][:, None] - seq.frames[t].points[car_points(t, a)][None], axis=-1).min() > 2
        for t in frames)]
    b = max(apart, key=lambda oid: int(car_points(1, oid).sum()))
    # The decoder: car a on the prompted frame; a and b once tracked.
    model = _scripted_lidar_decoder(monkeypatch, lambda t: car_points(t, a) | (car_points(t, b) if t else False))
    plain, bounded = (_track_lidar(model, seq, a, len(frames), cluster_bound=on, cluster_fill=False) for on in (False, True))
    assert torch.equal(plain[0].logits["pts"], bounded[0].logits["pts"])  # the prompted frame: untouched
    for t in frames[1:]:
        lg, ref = bounded[t].logits["pts"].float(), plain[t].logits["pts"].float()
        on_a, on_b = torch.as_tensor(car_points(t, a)), torch.as_tensor(car_points(t, b))
        assert (ref[on_b] > 0).all()  # the neighbour: in the decoder's mask,
        z = torch.as_tensor(seq.frames[t].points[:, 2])
        body = on_b & (z > z[on_b].min() + 2 * BOUND_GROUND)  # (its lowest points count as ground and stay)
        assert (lg[body] <= -10).all() and int(body.sum()) > 0.6 * int(on_b.sum())  # bounded off
        assert torch.equal(lg[on_a], ref[on_a])  # the tracked car: as decoded


def test_a_corrective_image_click_keeps_the_lidar_mask_on_its_surfaces(seq, monkeypatch):
    """A car tracked to frame 2, then corrected there with an image click. The decoder's re-decoded
    LiDAR mask spreads onto a second car apart from it and leaves a hole in the first: with the
    bound and the fill, seeded by the frame's LiDAR mask before the click, the second car is off and
    the hole is back; without them, or when the correction is a LiDAR click, the mask is the
    decoder's."""
    car_ids = {i.id for i in seq.instances if i.class_id == next(c.id for c in seq.classes if c.name == "car")}
    fr = seq.frames[2]

    def car_points(oid):
        return fr.point_instance == oid

    a = max(car_ids, key=lambda oid: int(car_points(oid).sum()))
    apart = [oid for oid in car_ids if oid != a and car_points(oid).sum() >= 10 and np.linalg.norm(
        fr.points[car_points(oid)][:, None] - fr.points[car_points(a)][None], axis=-1).min() > 2]
    b = max(apart, key=lambda oid: int(car_points(oid).sum()))
    on_a, on_b = torch.as_tensor(car_points(a)), torch.as_tensor(car_points(b))
    hole = torch.zeros_like(on_a)
    hole[torch.nonzero(on_a).flatten()[::4]] = True  # every fourth of car a's points
    corrected = {"now": False}
    model = _scripted_lidar_decoder(monkeypatch, lambda t: (car_points(a) & ~hole.numpy()) | car_points(b)
                                    if t == 2 and corrected["now"] else seq.frames[t].point_instance == a)
    z = torch.as_tensor(fr.points[:, 2])
    body_b = on_b & (z > z[on_b].min() + 2 * BOUND_GROUND)  # (the lowest points count as ground and stay)
    body_hole = hole & (z > z[on_a].min() + 2 * BOUND_GROUND)
    for rules, click in (({}, "img"), ({"cluster_bound": False, "cluster_fill": False}, "img"), ({}, "pts")):
        corrected["now"] = False
        pred = SAM4DPredictor(model, **rules)
        state = pred.init_state(seq)
        f0 = seq.frames[0]
        pred.add_new_points_or_box(state, 0, a, points=f0.points[f0.point_instance == a][:1], labels=[1],
                                   modality="pts")
        list(pred.propagate_in_video(state, max_frame_num_to_track=2))
        assert state.objects[a].results[2].is_prompted is False
        corrected["now"] = True
        if click == "img":
            pred.add_new_points_or_box(state, 2, a, points=[[40.0, 30.0]], labels=[1], modality="img",
                                       clear_old_points=False)
        else:
            pred.add_new_points_or_box(state, 2, a, points=fr.points[on_a.numpy()][:1], labels=[1], modality="pts",
                                       clear_old_points=False)
        lg = state.objects[a].results[2].logits["pts"].float()
        assert (lg[on_a & ~hole] > 0).all()
        if rules or click == "pts":  # the decoder's
            assert (lg[on_b] > 0).all() and (lg[hole] < 0).all()
        else:
            assert int(body_b.sum()) > 0.6 * int(on_b.sum()) and (lg[body_b] <= -10).all()
            assert int(body_hole.sum()) > 0 and (lg[body_hole] >= FILL_LOGIT - 1e-2).all()


def _scripted_lidar_decoder(monkeypatch, on_points):
    """A tiny model whose decoder returns, on frame t, the LiDAR mask ``on_points(t)`` (N,) bool as
    logits +-5, an empty image mask (no image seeds: the LiDAR carry alone) and present scores."""
    torch.manual_seed(0)
    model = SAM4DLite(tiny_config())
    real = model.decode

    def decode(frame, prompts, cond, **kw):
        out = real(frame, prompts, cond, **kw)
        on = torch.as_tensor(on_points(frame.frame_idx))
        out.masks["pts"] = torch.where(on, 5.0, -5.0).expand_as(out.masks["pts"]).clone()
        out.masks["img"] = torch.full_like(out.masks["img"], -5.0)
        for m in out.object_score:
            out.object_score[m] = torch.full_like(out.object_score[m], 3.0)
        return out

    monkeypatch.setattr(model, "decode", decode)
    return model


def _track_lidar(model, seq, oid, frames, **rules):
    """Object ``oid`` clicked once in the LiDAR on frame 0 and tracked over ``frames`` frames with the
    predictor ``rules``: its results per frame."""
    pred = SAM4DPredictor(model, **rules)
    state = pred.init_state(seq)
    f0 = seq.frames[0]
    pred.add_new_points_or_box(state, 0, oid, points=f0.points[f0.point_instance == oid][:1], labels=[1], modality="pts")
    list(pred.propagate_in_video(state, max_frame_num_to_track=frames - 1))
    return state.objects[oid].results


def test_cluster_fill_completes_a_hole_the_decoder_leaves_in_a_tracked_car(seq, monkeypatch):
    """The decoder leaves out the far third of a tracked car's points (along its length) on every
    tracked frame. With ``cluster_fill`` those points come back, at a logit of at least
    ``FILL_LOGIT``; without it they stay out; no other car's points come in either way."""
    with pytest.raises(ValueError, match="cluster_fill"):
        SAM4DPredictor(SAM4DLite(tiny_config()), cluster_fill=1)
    car = next(c.id for c in seq.classes if c.name == "car")
    cars = [i.id for i in seq.instances if i.class_id == car]
    a = max(cars, key=lambda oid: int((seq.frames[0].point_instance == oid).sum()))
    frames = 3

    def hole(t):  # the third of car a's points farthest along its main axis
        on = seq.frames[t].point_instance == a
        p = seq.frames[t].points[on]
        axis = np.linalg.svd(p - p.mean(0), full_matrices=False)[2][0]
        along = (p - p.mean(0)) @ axis
        out = np.zeros_like(on)
        out[np.flatnonzero(on)[along > np.quantile(along, 2 / 3)]] = True
        return out

    model = _scripted_lidar_decoder(monkeypatch, lambda t: (seq.frames[t].point_instance == a) & (~hole(t) if t else True))
    plain, filled = (_track_lidar(model, seq, a, frames, cluster_fill=on) for on in (False, True))
    for t in range(1, frames):
        lg, ref = filled[t].logits["pts"].float(), plain[t].logits["pts"].float()
        h = torch.as_tensor(hole(t))
        z = torch.as_tensor(seq.frames[t].points[:, 2])
        body = h & (z > z[h].min() + 2 * BOUND_GROUND)  # (the lowest points count as ground and stay)
        assert (ref[h] < 0).all() and int(body.sum()) > 0.5 * int(h.sum())
        back = lg[body] >= FILL_LOGIT - 1e-2  # (float16 results)
        assert float(back.float().mean()) > 0.9, float(back.float().mean())  # a stray point may be a cluster alone
        others = torch.as_tensor(np.isin(seq.frames[t].point_instance, [c for c in cars if c != a]))
        assert (lg[others] < 0).all() and (ref[others] < 0).all()


def test_image_window_lowers_a_tracked_image_mask_spread_far_from_its_carry(seq, monkeypatch):
    """The decoder returns a 2 x 2 cell blob on every frame and, on tracked frames, a second block
    across the image as well. With ``image_window`` that block's cells are lowered (their logits at
    most -10 before the carry blend, negative after it) and the blob stays as the plain run has it;
    without it the block stays. The prompted frame is the decoder's either way."""
    with pytest.raises(ValueError, match="image_window"):
        SAM4DPredictor(SAM4DLite(tiny_config()), image_window="yes")
    assert not SAM4DPredictor(SAM4DLite(tiny_config(modalities=("pts",))), image_window=True).image_window
    torch.manual_seed(0)
    model = SAM4DLite(tiny_config())
    real = model.decode
    blob, block = (slice(2, 4), slice(2, 4)), (slice(10, 16), slice(10, 16))

    def decode(frame, prompts, cond, **kw):
        out = real(frame, prompts, cond, **kw)
        img = torch.full_like(out.masks["img"], -5.0)
        img[(slice(None), *blob)] = 5.0
        if frame.frame_idx > 0:
            img[(slice(None), *block)] = 5.0
        out.masks["img"] = img
        out.masks["pts"] = torch.full_like(out.masks["pts"], -5.0)
        out.object_score = {m: torch.full_like(s, 3.0) for m, s in out.object_score.items()}
        return out

    monkeypatch.setattr(model, "decode", decode)
    given = np.zeros(seq.frames[0].instance_maps["FRONT"].shape, bool)  # 64 x 96 camera, 64 px model image
    given[8:16, 12:24] = True  # the blob's cells
    oid, runs = 1, {}
    for on in (False, True):
        pred = SAM4DPredictor(model, image_window=on)
        state = pred.init_state(seq)
        pred.add_new_mask(state, 0, oid, given, modality="img")
        list(pred.propagate_in_video(state, max_frame_num_to_track=2))
        runs[on] = {t: r.logits["img"].float() for t, r in state.objects[oid].results.items()}
    assert torch.equal(runs[False][0], runs[True][0])
    for t in (1, 2):
        assert (runs[False][t][block] > 0).all()
        assert (runs[True][t][block] < 0).all()
        assert torch.equal(runs[True][t][blob], runs[False][t][blob]) and (runs[True][t][blob] > 0).all()
