"""The model and the interactive predictor on a small generated sequence (an untrained tiny model:
these tests check shapes, plumbing and errors; quality is the evaluate command's job and the
quality guard of tests/test_quality.py)."""

import numpy as np
import pytest
import torch

from data_synth import SceneConfig, generate_sequence
from sam4d_lite.extras import Extras, lift_clicks
from sam4d_lite.modeling.geometry import project
from sam4d_lite.modeling.memory import MemoryBank
from sam4d_lite.modeling.frame import FrameInput
from sam4d_lite.modeling.model import SAM4DLite, mask_to_logits
from sam4d_lite.predictor import SAM4DPredictor, non_overlapping
from sam4d_lite.modeling.prompts import ModalityPrompt, ObjectPrompt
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


@pytest.mark.parametrize("found_in_lidar", [True, False])
def test_a_correction_click_refines_both_modalities(seq, found_in_lidar, monkeypatch):
    """A corrective image click (clear_old_points=False) sends the frame's previous masks of every
    modality the object was found in as dense prompts, as the trainer's corrective prompts do;
    a modality where it was judged absent gets none. (Without lifting the image clicks into the
    LiDAR, an extra that is off by default.)"""
    torch.manual_seed(0)
    pred = SAM4DPredictor(SAM4DLite(tiny_config()))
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
    a tracked frame comes with that frame's masks, so it gets one output (as in training)."""
    torch.manual_seed(0)
    pred = SAM4DPredictor(SAM4DLite(tiny_config()))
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


def _track_with_decoder_spy(pred, state, monkeypatch, frames=2):
    seen = []
    real = pred.model.decode
    monkeypatch.setattr(pred.model, "decode",
                        lambda f, prompts, cond, **kw: seen.append((f.frame_idx, prompts, cond)) or real(f, prompts, cond, **kw))
    list(pred.propagate_in_video(state, max_frame_num_to_track=frames))
    return seen


def test_a_tracked_frame_is_decoded_from_memory_alone(seq, monkeypatch):
    """The paper's predictor: a tracked frame has no prompt; its tokens are MCMA's output over the
    object's memory bank, which holds the prompted frame and then every tracked one."""
    torch.manual_seed(0)
    pred = SAM4DPredictor(SAM4DLite(tiny_config()))
    assert pred.extras.enabled() == [] and pred.options()["extras"]["lift_clicks"] is False
    state = pred.init_state(seq)
    fr = seq.frames[0]
    inst = fr.point_instance[np.argmax(fr.point_instance > 0)]
    pred.add_new_mask(state, 0, 1, fr.point_instance == inst, modality="pts")
    conditioned = []
    real_condition = pred.model.condition
    monkeypatch.setattr(pred.model, "condition",
                        lambda f, memories: conditioned.append([len(m) for m in memories]) or real_condition(f, memories))
    seen = _track_with_decoder_spy(pred, state, monkeypatch)
    assert [t for t, _, _ in seen] == [1, 2]
    assert all(prompts == [None] for _, prompts, _ in seen)
    assert conditioned == [[1], [2]], "frame 1 reads the prompted frame; frame 2 that and frame 1"
    bank = state.objects[1].bank
    assert sorted(bank.entries) == [0, 1, 2] and bank.entries[0].is_prompted and not bank.entries[1].is_prompted


def test_memory_changes_what_a_tracked_frame_decodes(seq):
    """Memory reaches the decoder: the same tracked frame decoded over a bank holding another
    object's mask gives other logits than over an empty one (the tiny model is untrained)."""
    torch.manual_seed(0)
    model = SAM4DLite(tiny_config()).eval()
    fr = seq.frames[0]
    with torch.no_grad():
        f0 = model.encode_frame(FrameInput.from_sequence(seq, 0))
        f1 = model.encode_frame(FrameInput.from_sequence(seq, 1))
        ids = [i for i in np.unique(fr.point_instance) if i > 0][:2]
        outs = []
        for oid in ids:
            mask = torch.as_tensor(fr.point_instance == oid).float()
            p = ObjectPrompt({"pts": ModalityPrompt(mask=mask)})
            out = model.track_step(f0, [p], [[]])
            given = {"pts": mask_to_logits("pts", mask, f0)[None]}  # a mask prompt is stored as given (SAM2)
            outs.append(model.encode_memory(f0, out, is_prompted=True, masks=given)[0])
        a = model.track_step(f1, [None], [[outs[0]]]).masks["pts"]
        b = model.track_step(f1, [None], [[outs[1]]]).masks["pts"]
        empty = model.track_step(f1, [None], [[]]).masks["pts"]
    assert not torch.allclose(a, b) and not torch.allclose(a, empty)


def test_extras_are_named_off_by_default_and_checked():
    assert Extras().enabled() == []
    assert Extras.from_names("lift_clicks, memory_non_overlap").enabled() == ["lift_clicks", "memory_non_overlap"]
    assert Extras.from_names("").enabled() == []
    assert set(Extras.names()) == {"guided_upsampling", "lift_clicks", "memory_non_overlap"}
    with pytest.raises(ValueError, match="extras must be names from"):
        Extras.from_names("cross_rounds")
    with pytest.raises(ValueError, match="extras"):
        SAM4DPredictor(SAM4DLite(tiny_config()), extras={"lift_clicks": True})


def test_lift_clicks_matches_a_brute_force_search(seq):
    """Each image click lifts to the point nearest it in the image among those within LIFT_RADIUS
    that lie at most LIFT_DEPTH_SPAN behind the nearest such point; a click in the sky lifts to nothing."""
    from sam4d_lite.extras import LIFT_DEPTH_SPAN, LIFT_RADIUS

    torch.manual_seed(0)
    model = SAM4DLite(tiny_config()).eval()
    with torch.no_grad():
        f = model.encode_frame(FrameInput.from_sequence(seq, 0))
    uv, z = project(f.points, f.camera.K, f.camera.camera_to_lidar)
    seen = (z > 0.1) & (uv[:, 0] > 4) & (uv[:, 1] > 4) & (uv[:, 0] < 60) & (uv[:, 1] < 60)
    clicks = torch.cat([uv[seen][:: max(1, int(seen.sum()) // 5)][:5] + 0.7, torch.tensor([[-50.0, -50.0]])])
    got, which = lift_clicks(clicks, f)
    want, want_which = [], []
    for i, c in enumerate(clicks):
        cand = [j for j in range(len(z)) if z[j] > 0.1 and float((uv[j] - c).norm()) < LIFT_RADIUS]
        if not cand:
            continue
        zmin = min(float(z[j]) for j in cand)
        cand = [j for j in cand if float(z[j]) <= zmin + LIFT_DEPTH_SPAN]
        want.append(f.points[min(cand, key=lambda j: float((uv[j] - c).norm()))])
        want_which.append(i)
    assert which.tolist() == want_which and len(want_which) >= 3 and len(clicks) - 1 not in want_which
    torch.testing.assert_close(got, torch.stack(want))


def test_lift_clicks_extra_adds_lidar_clicks_only_when_on(seq, monkeypatch):
    for on in (False, True):
        torch.manual_seed(0)
        pred = SAM4DPredictor(SAM4DLite(tiny_config()), extras=Extras(lift_clicks=on))
        state = pred.init_state(seq)
        oid, u, v = _some_instance(seq)
        seen = []
        real = pred.model.decode
        monkeypatch.setattr(pred.model, "decode", lambda f, prompts, c, **kw: seen.append(prompts) or real(f, prompts, c, **kw))
        pred.add_new_points_or_box(state, 0, oid, points=[[u, v]], labels=[1])
        lidar = seen[0][0].by_modality.get("pts")
        assert (lidar is not None and lidar.points is not None) == on
        assert "pts" not in state.objects[oid].prompts[0].by_modality  # the stored prompt is what was given


def test_guided_upsampling_changes_only_the_returned_image_masks(seq):
    outs = {}
    for on in (False, True):
        torch.manual_seed(0)
        pred = SAM4DPredictor(SAM4DLite(tiny_config()), extras=Extras(guided_upsampling=on))
        state = pred.init_state(seq)
        oid, u, v = _some_instance(seq)
        pred.add_new_mask(state, 0, oid, seq.frames[0].instance_maps["FRONT"] == oid)
        outs[on] = (list(pred.propagate_in_video(state, max_frame_num_to_track=1)), state.objects[oid])
    (plain, obj_plain), (guided, obj_guided) = outs[False], outs[True]
    assert not torch.allclose(plain[0][2]["img"], guided[0][2]["img"])
    torch.testing.assert_close(plain[0][2]["pts"], guided[0][2]["pts"])
    for t in (0, 1):  # what is stored and remembered is the same
        torch.testing.assert_close(obj_plain.results[t].logits["img"], obj_guided.results[t].logits["img"])


def test_returned_masks_share_no_point_and_memory_non_overlap_constrains_what_is_stored(seq):
    """SAM2's non-overlap on the returned masks (default); ``memory_non_overlap`` also on what is
    stored and remembered; ``non_overlap=False`` returns the overlapping masks. The untrained
    model's mask offset is raised so that its tracked masks cover most points, and overlap."""
    shared = {}
    for name, kw in {"default": {}, "memory": dict(extras=Extras(memory_non_overlap=True)),
                     "off": dict(non_overlap=False)}.items():
        torch.manual_seed(0)
        model = SAM4DLite(tiny_config())
        with torch.no_grad():  # and its object scores, so that every object is present in the LiDAR
            model.mask_decoder.mask_bias["pts"].fill_(5.0)
            model.mask_decoder.score_head["pts"].layers[-1].bias.fill_(5.0)
        pred = SAM4DPredictor(model, **kw)
        state = pred.init_state(seq)
        inst = seq.frames[0].instance_maps["FRONT"]
        ids, counts = np.unique(inst[inst > 0], return_counts=True)
        for oid in ids[np.argsort(-counts)][:3]:
            v, u = np.argwhere(inst == oid)[0]
            pred.add_new_points_or_box(state, 0, int(oid), points=[[float(u), float(v)]], labels=[1])
        out_n = stored_n = 0
        for t, obj_ids, out in pred.propagate_in_video(state):
            if t == 0:
                continue
            out_n += int(((out["pts"] > 0).sum(0) > 1).sum())
            cells = torch.stack([state.objects[o].results[t].logits["pts"].float() for o in obj_ids])
            scores = torch.tensor([state.objects[o].results[t].object_score["pts"] for o in obj_ids])
            stored_n += int(((cells[scores > 0] > 0).sum(0) > 1).sum())
        shared[name] = (out_n, stored_n)
    assert shared["default"][0] == 0 and shared["default"][1] > 0, "the stored masks overlap, else this is vacuous"
    assert shared["memory"] == (0, 0)
    assert shared["off"][0] > 0
    with pytest.raises(ValueError, match="non_overlap"):
        SAM4DPredictor(SAM4DLite(tiny_config()), non_overlap="sometimes")


def test_old_results_are_compacted_with_their_masks_kept(seq, monkeypatch):
    """Tracked frames more than ``RESULT_WINDOW`` behind the newest keep int8 logits whose sign (the
    stored mask: stride-4 image cells, LiDAR points) is the float16 one's; prompted frames and the
    recent window stay float16."""
    from sam4d_lite import predictor as P

    x = torch.tensor([-30.0, -2.6, -0.2, 0.0, 0.3, 1.5, 40.0], dtype=torch.float16)
    r = P.FrameResult(logits={"pts": x.clone()}, object_score={"pts": 1.0}, is_prompted=False)
    r.compact()
    assert r.logits["pts"].dtype == torch.int8 and r.logits["pts"].tolist() == [-20, -3, -1, 0, 1, 2, 20]
    monkeypatch.setattr(P, "RESULT_WINDOW", 2)
    torch.manual_seed(0)
    pred = SAM4DPredictor(SAM4DLite(tiny_config()))
    state = pred.init_state(seq)
    inst = seq.frames[0].instance_maps["FRONT"]
    oid = int(np.unique(inst[inst > 0])[0])
    pred.add_new_mask(state, 0, oid, inst == oid)
    signs, res = {}, state.objects[oid].results
    for t, _, out in pred.propagate_in_video(state):
        signs[t] = {m: res[t].logits[m].float() > 0 for m in res[t].logits}  # as stored when returned
    last = seq.num_frames - 1
    assert res[0].logits["img"].dtype == torch.float16, "the prompted frame stays float16"
    for t in range(1, seq.num_frames):
        want = torch.int8 if t <= last - 2 else torch.float16
        assert all(v.dtype == want for v in res[t].logits.values()), t
    for t in range(seq.num_frames):  # every stored mask (stride-4 image cells, LiDAR points) is kept
        for m, lg in res[t].logits.items():
            assert torch.equal(lg.float() > 0, signs[t][m]), (t, m)
