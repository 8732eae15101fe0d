"""Cross-modal mask transfer (mask_transfer.py): against plain loops over the points, the depth
window and coverage rule by their written definition, and the predictor's use of it."""

import numpy as np
import pytest
import torch

from data_synth import SceneConfig, generate_sequence
from sam4d_lite import mask_transfer as T
from sam4d_lite.geometry import project
from sam4d_lite.model import FrameInput, SAM4DLite, TrackOutput
from sam4d_lite.predictor import SAM4DPredictor
from sam4d_lite.prompts import ModalityPrompt, ObjectPrompt
from sam4d_lite.train import tiny_config


@pytest.fixture(scope="module")
def seq():
    return generate_sequence(SceneConfig(seed=3, num_frames=4, image_width=96, image_height=64, lidar_columns=256))


@pytest.fixture(scope="module")
def frame(seq):
    model = SAM4DLite(tiny_config())
    with torch.no_grad():
        return model.encode_frame(FrameInput.from_sequence(seq, 0))


def _point_cells_loop(frame):
    """Per point: (row, col) of the stride-4 cell it projects into (pixel centres at integers, so
    cell j holds the pixels whose centre u has 4j - 0.5 <= u < 4j + 3.5), its depth, and whether
    it lands in the image in front of the camera."""
    cam = frame.camera
    h4, w4 = frame.image.s4.shape[-2:]
    S = cam.image_size
    uv, z = project(frame.points.double().numpy(), cam.K.double().numpy(), cam.camera_to_lidar.double().numpy())
    uv, z = np.asarray(uv), np.asarray(z)
    out = []
    for (u, v), d in zip(uv, z):
        c, r = int(np.floor((u + 0.5) * w4 / S)), int(np.floor((v + 0.5) * h4 / S))
        out.append((r, c, float(d), bool(d > 0.1 and 0 <= c < w4 and 0 <= r < h4)))
    return out


def _visible_object(seq, frame, min_points=15):
    """A car with at least ``min_points`` LiDAR points projecting into the image."""
    cells = _point_cells_loop(frame)
    inst = seq.frames[0].point_instance
    car = {c.id for c in seq.classes if c.name == "car"}
    cars = [i.id for i in seq.instances if i.class_id in car]
    ids, counts = np.unique(inst[np.isin(inst, cars)], return_counts=True)
    for oid in ids[np.argsort(-counts)]:
        sel = [i for i in np.flatnonzero(inst == oid) if cells[i][3]]
        if len(sel) >= min_points:
            return int(oid), sel
    pytest.skip("no object seen by both modalities in this scene")


def test_lidar_to_image_is_the_max_over_the_points_of_each_cell(frame):
    g = torch.Generator().manual_seed(0)
    probs = torch.rand(2, frame.num_points, generator=g)
    got = T.lidar_to_image(probs, frame)
    h4, w4 = frame.image.s4.shape[-2:]
    want = np.zeros((2, h4, w4), np.float32)
    for i, (r, c, _, ok) in enumerate(_point_cells_loop(frame)):
        if ok:
            want[:, r, c] = np.maximum(want[:, r, c], probs[:, i].numpy())
    assert got.shape == (2, h4, w4)
    assert np.allclose(got.numpy(), want) and want.sum() > 0


def test_lidar_support_is_the_logit_of_the_mean_over_the_points_of_each_cell(frame):
    g = torch.Generator().manual_seed(1)
    probs = torch.rand(2, frame.num_points, generator=g)
    probs[1] = (probs[1] > 0.5).float()  # 0 / 1 probabilities hit both clamps
    got = T.lidar_support(probs, frame)
    h4, w4 = frame.image.s4.shape[-2:]
    total, count = np.zeros((2, h4, w4)), np.zeros((h4, w4))
    for i, (r, c, _, ok) in enumerate(_point_cells_loop(frame)):
        if ok:
            total[:, r, c] += probs[:, i].numpy()
            count[r, c] += 1
    c = T.SUPPORT_CLAMP
    mean = np.clip(total / np.maximum(count, 1), c, 1 - c)
    want = np.where(count > 0, np.log(mean / (1 - mean)), 0.0)  # no point in a cell: no say
    assert got.shape == (2, h4, w4) and (count > 0).any() and (count == 0).any()
    assert np.allclose(got.numpy(), want, atol=1e-5)
    assert got.abs().max() <= np.log((1 - c) / c) + 1e-5


def test_lift_clicks_picks_the_nearest_surface_projecting_near_each_click(frame):
    cells = _point_cells_loop(frame)
    cam = frame.camera
    uv, z = project(frame.points.double().numpy(), cam.K.double().numpy(), cam.camera_to_lidar.double().numpy())
    uv, z = np.asarray(uv), np.asarray(z)
    seen = [i for i, c in enumerate(cells) if c[3]]
    clicks = torch.tensor(np.stack([uv[seen[0]], uv[seen[len(seen) // 2]], [-50.0, -50.0]]), dtype=torch.float32)
    xyz, which = T.lift_clicks(clicks, frame)
    assert which.tolist() == [0, 1]  # the third click is off the image: nothing projects near it
    for q, i in zip(xyz, which):
        c = clicks[i].double().numpy()
        d = np.linalg.norm(uv - c, axis=1)
        near = [k for k in range(len(z)) if d[k] < T.LIFT_RADIUS and z[k] > 0.1]
        zmin = min(z[k] for k in near)
        front = [k for k in near if z[k] <= zmin + T.LIFT_DEPTH_SPAN]
        best = min(front, key=lambda k: d[k])
        assert torch.equal(q, frame.points[best])
    none_xyz, none_which = T.lift_clicks(clicks[2:], frame)
    assert none_xyz.shape == (0, 3) and none_which.numel() == 0


def test_an_image_click_reaches_the_decoder_lifted_into_the_lidar(seq, monkeypatch):
    """lift_clicks: the decoder's call for an image click holds a LiDAR click, the lifted point with
    the click's label; not when the user clicked in the LiDAR too, nor with lift_clicks off; the
    stored prompt stays the user's."""
    torch.manual_seed(0)
    model = SAM4DLite(tiny_config())
    oid = int(np.unique(seq.frames[0].instance_maps["FRONT"])[-1])
    v, u = np.argwhere(seq.frames[0].instance_maps["FRONT"] == oid)[0]
    for lift in (True, False):
        pred = SAM4DPredictor(model, lift_clicks=lift, cross_rounds=0)
        state = pred.init_state(seq)
        seen = []
        real = pred.model.decode
        monkeypatch.setattr(pred.model, "decode", lambda f, prompts, c, **kw: seen.append(prompts[0]) or real(f, prompts, c, **kw))
        pred.add_new_points_or_box(state, 0, oid, points=[[u, v], [2, 2]], labels=[1, 0])
        call, stored = seen[-1], state.objects[oid].prompts[0]
        assert "pts" not in stored.by_modality  # the user's prompt is left as given
        frame = pred.frame_features(state, 0)
        xyz, which = T.lift_clicks(call.by_modality["img"].points, frame)
        if lift and len(which):
            assert torch.equal(call.by_modality["pts"].points, xyz)
            assert torch.equal(call.by_modality["pts"].labels, torch.tensor([1, 0])[which])
        else:
            assert call.by_modality.get("pts") is None or call.by_modality["pts"].points is None
        # A LiDAR click of the user's own: nothing is lifted
        pred.add_new_points_or_box(state, 0, oid, points=[frame.points[0].tolist()], labels=[1], modality="pts",
                                   clear_old_points=False)
        assert torch.allclose(seen[-1].by_modality["pts"].points, frame.points[:1])
        monkeypatch.undo()
    assert len(which), "no click lifted: the check above was vacuous"


def test_image_to_lidar_keeps_the_points_of_the_mask_within_the_depth_window(seq, frame):
    _, sel = _visible_object(seq, frame)
    cells = _point_cells_loop(frame)
    h4, w4 = frame.image.s4.shape[-2:]
    mask = torch.zeros(h4, w4)
    for i in sel:
        mask[cells[i][0], cells[i][1]] = 1.0
    got = T.image_to_lidar(mask[None], frame)[0].numpy()
    # The written definition: in the mask, and within [near - before, near + span] of the
    # NEAR_QUANTILE depth of the points in the mask.
    inside = [i for i, (r, c, _, ok) in enumerate(cells) if ok and mask[r, c] > 0.5]
    near = float(np.quantile([cells[i][2] for i in inside], T.NEAR_QUANTILE))
    want = np.zeros(frame.num_points, np.float32)
    for i in inside:
        if near - T.DEPTH_BEFORE <= cells[i][2] <= near + T.DEPTH_SPAN:
            want[i] = 1.0
    assert np.allclose(got, want)
    assert got[sel].mean() > 0.5  # most of the object comes back
    far = [i for i in inside if cells[i][2] > near + T.DEPTH_SPAN]
    assert not got[far].any()  # what lies behind it does not


def test_image_to_lidar_moves_nothing_where_the_lidar_does_not_see_the_mask(seq, frame):
    h4, w4 = frame.image.s4.shape[-2:]
    cells = _point_cells_loop(frame)
    hit = np.zeros((h4, w4), bool)
    for r, c, _, ok in cells:
        if ok:
            hit[r, c] = True
    # A mask where most cells hold no point (the camera sees farther than the LiDAR's grid; a
    # loose mask around a far car) must not grab the few points it covers.
    empty = np.argwhere(~hit)
    full = np.argwhere(hit)
    if len(empty) < 20 or len(full) < T.MIN_SOURCE:
        pytest.skip("scene without enough empty cells")
    mask = torch.zeros(h4, w4)
    for r, c in empty[:20]:
        mask[r, c] = 1.0
    for r, c in full[: T.MIN_SOURCE]:
        mask[r, c] = 1.0
    assert T.MIN_SOURCE / (20 + T.MIN_SOURCE) < T.MIN_COVER
    assert not T.image_to_lidar(mask[None], frame).any()


def test_transfer_rejects_unknown_pairs_and_frames_without_a_camera(frame):
    with pytest.raises(ValueError, match="between 'img' and 'pts'"):
        T.transfer(torch.zeros(1, 3), "pts", "pts", frame)
    lidar_only = SAM4DLite(tiny_config(modalities=("pts",)))
    with torch.no_grad():
        f = lidar_only.encode_frame(FrameInput(0, np.eye(4), frame.points.numpy()))
    with pytest.raises(ValueError, match="needs a frame with a camera"):
        T.transfer(torch.zeros(1, f.num_points), "pts", "img", f)


def _recording(pred, monkeypatch):
    seen = []
    real = pred.model.decode
    monkeypatch.setattr(pred.model, "decode",
                        lambda f, prompts, mem, **kw: seen.append(prompts) or real(f, prompts, mem, **kw))
    return seen


def test_a_prompt_in_one_modality_is_decoded_again_with_the_other_moved_across(seq, monkeypatch):
    """cross_rounds: after a LiDAR mask, the image gets the LiDAR mask moved across as its dense
    prompt; the given mask stays the LiDAR output; prompts in both modalities get no rounds."""
    torch.manual_seed(0)
    pred = SAM4DPredictor(SAM4DLite(tiny_config()), cross_rounds=2)
    state = pred.init_state(seq)
    oid, sel = _visible_object(seq, pred.frame_features(state, 0))
    given = np.zeros(len(seq.frames[0].points), bool)
    given[sel] = True
    seen = _recording(pred, monkeypatch)
    _, _, out = pred.add_new_mask(state, 0, oid, given, modality="pts")
    assert len(seen) == 2  # the prompt and one round: a second would see the same input again
    frame = pred.frame_features(state, 0)
    want = T.lidar_to_image(torch.sigmoid(torch.as_tensor((given - 0.5) * 20.0, dtype=torch.float32))[None], frame)[0]
    assert torch.allclose(seen[1][0].by_modality["img"].mask, want)
    assert torch.equal(seen[1][0].by_modality["pts"].mask, seen[0][0].by_modality["pts"].mask)  # as given
    assert np.array_equal(out["pts"][0].numpy() > 0, given)
    # Both modalities prompted: nothing to move across.
    seen.clear()
    pred.add_new_mask(state, 0, oid, seq.frames[0].instance_maps["FRONT"] == oid, modality="img")
    assert len(seen) == 1
    # A correction of a frame that has masks refines them, with no rounds (its other modality keeps its mask).
    fresh = pred.init_state(seq)
    pred.add_new_mask(fresh, 0, oid, given, modality="pts")
    seen.clear()
    pred.add_new_points_or_box(fresh, 0, oid, points=[seq.frames[0].points[sel[0]]], labels=[1], modality="pts",
                               clear_old_points=False)
    assert len(seen) == 1 and "img" not in fresh.objects[oid].prompts[0].by_modality
    # The paper's predictor: no rounds.
    paper = SAM4DPredictor(pred.model, cross_rounds=0)
    seen.clear()
    paper.add_new_mask(paper.init_state(seq), 0, oid, given, modality="pts")
    assert len(seen) == 1


def test_an_empty_carry_picks_the_object_up_from_the_other_modality(seq, frame):
    pred = SAM4DPredictor(SAM4DLite(tiny_config()))
    _, sel = _visible_object(seq, frame)
    pts = torch.zeros(frame.num_points)
    pts[sel] = 0.9
    h4, w4 = frame.image.s4.shape[-2:]
    carried = ObjectPrompt({"img": ModalityPrompt(mask=torch.zeros(h4, w4)), "pts": ModalityPrompt(mask=pts.clone())})
    assert pred._pick_up(carried, frame) == ("img",)  # the modalities that took a carry
    assert torch.allclose(carried.by_modality["img"].mask, T.lidar_to_image(pts[None], frame)[0])
    assert torch.equal(carried.by_modality["pts"].mask, pts)  # the modality that holds the object is untouched
    # A carry that holds the object in both is left alone; so is one that holds it in neither.
    both = ObjectPrompt({"img": ModalityPrompt(mask=torch.full((h4, w4), 0.7)), "pts": ModalityPrompt(mask=pts.clone())})
    assert pred._pick_up(both, frame) == ()
    assert torch.equal(both.by_modality["img"].mask, torch.full((h4, w4), 0.7))
    none = ObjectPrompt({"img": ModalityPrompt(mask=torch.zeros(h4, w4)), "pts": ModalityPrompt(mask=torch.zeros(frame.num_points))})
    assert pred._pick_up(none, frame) == ()
    assert not none.by_modality["img"].mask.any()
    off = SAM4DPredictor(pred.model, cross_pickup=False)
    assert not off.cross_pickup


def test_a_picked_up_modality_takes_the_object_within_the_pickup_margin(seq, monkeypatch):
    """An object given an image mask whose LiDAR the decoder always scores at -0.5: the first
    tracked frame picks the LiDAR up from the image carry, and there the stored LiDAR score is
    -0.5 + margin (present at a margin of 1, absent at 0); the image score, whose carry was its
    own, is the same under both margins."""
    torch.manual_seed(0)
    model = SAM4DLite(tiny_config())
    got, picks = {}, {}
    for margin in (0.0, 1.0):
        pred = SAM4DPredictor(model, cross_rounds=0, cross_refine=(), pickup_margin=margin)
        state = pred.init_state(seq)
        oid, _ = _visible_object(seq, pred.frame_features(state, 0))
        real_decode, real_pick = pred.model.decode, pred._pick_up
        took = []

        def lowered(f, prompts, cond, real=real_decode, **kw):
            r = real(f, prompts, cond, **kw)
            r.object_score["pts"] = torch.full_like(r.object_score["pts"], -0.5)
            return r

        def pick(carried, frame, real=real_pick, took=took):
            took.append(real(carried, frame))
            return took[-1]

        monkeypatch.setattr(pred.model, "decode", lowered)
        monkeypatch.setattr(pred, "_pick_up", pick)
        pred.add_new_mask(state, 0, oid, seq.frames[0].instance_maps["FRONT"] == oid, modality="img")
        assert state.objects[oid].results[0].object_score["pts"] == pytest.approx(-0.5)  # absent: an empty carry
        list(pred.propagate_in_video(state, max_frame_num_to_track=1))
        monkeypatch.undo()
        got[margin], picks[margin] = state.objects[oid].results[1].object_score, took
    assert picks[0.0] == picks[1.0] == [("pts",)]
    assert got[0.0]["pts"] == pytest.approx(-0.5) and got[1.0]["pts"] == pytest.approx(0.5)
    assert got[0.0]["img"] == got[1.0]["img"]


def test_pickup_margin_must_be_a_number_at_least_zero():
    model = SAM4DLite(tiny_config())
    for bad in (-0.5, "1", True):
        with pytest.raises(ValueError, match="pickup_margin"):
            SAM4DPredictor(model, pickup_margin=bad)
    assert SAM4DPredictor(model, cross_pickup=False, pickup_margin=2.0).pickup_margin == 0.0  # nothing is picked up


def test_cross_rounds_must_be_a_count():
    with pytest.raises(ValueError, match="cross_rounds"):
        SAM4DPredictor(SAM4DLite(tiny_config()), cross_rounds=-1)
    assert SAM4DPredictor(SAM4DLite(tiny_config(modalities=("img",))), cross_rounds=3).cross_rounds == 0


def test_cross_refine_decodes_the_image_again_with_the_lidar_mask_moved_across(seq, monkeypatch):
    """cross_refine=("img",): a tracked frame is decoded twice; the second pass's dense prompts are
    the first pass's masks, each raised to the other modality's moved across; the LiDAR output is
    the first pass's (the same as without the refinement), the image output the second's."""
    torch.manual_seed(0)
    model = SAM4DLite(tiny_config())
    outs = {}
    for refine in ((), ("img",)):
        pred = SAM4DPredictor(model, cross_refine=refine, cross_rounds=0)
        state = pred.init_state(seq)
        oid, sel = _visible_object(seq, pred.frame_features(state, 0))
        given = np.zeros(len(seq.frames[0].points), bool)
        given[sel] = True
        pred.add_new_mask(state, 0, oid, given, modality="pts")
        pred.add_new_mask(state, 0, oid, seq.frames[0].instance_maps["FRONT"] == oid, modality="img")
        seen, results = [], []
        real = pred.model.decode

        def record(f, prompts, mem, real=real, seen=seen, results=results, **kw):
            r = real(f, prompts, mem, **kw)
            seen.append(prompts)
            results.append(r)
            return r

        monkeypatch.setattr(pred.model, "decode", record)
        list(pred.propagate_in_video(state, max_frame_num_to_track=1))
        monkeypatch.undo()
        outs[refine] = state.objects[oid].results[1]
        assert len(seen) == (2 if refine else 1)
    first, again = results
    frame = pred.frame_features(state, 1)
    p = {m: torch.sigmoid(first.masks[m][0].float()) * float(first.object_score[m][0] > 0) for m in ("img", "pts")}
    want_img = torch.maximum(p["img"], T.lidar_to_image(p["pts"][None], frame)[0]) if T.holds_object(p["pts"]) else p["img"]
    assert torch.allclose(seen[1][0].by_modality["img"].mask, want_img)
    assert torch.equal(outs[()].logits["pts"], outs[("img",)].logits["pts"])
    assert torch.equal(outs[("img",)].logits["img"], again.masks["img"][0].to(torch.float16))


def test_cross_refine_names_modalities():
    with pytest.raises(ValueError, match="cross_refine"):
        SAM4DPredictor(SAM4DLite(tiny_config()), cross_refine="img")
    with pytest.raises(ValueError, match="cross_refine"):
        SAM4DPredictor(SAM4DLite(tiny_config()), cross_refine=("rgb",))


def test_the_first_cross_round_moves_the_prompted_modality_only(seq, frame):
    """cross_rounds: the first round gives the unprompted modality the prompted one's mask moved
    across, not the other way: the unprompted modality's first-pass mask is the decoder's guess
    from a prompt it never saw (an object beyond the LiDAR's range still gets LiDAR points there),
    and moving that guess back into the prompted modality can pull it off the object. From the
    second round on both move."""
    pred = SAM4DPredictor(SAM4DLite(tiny_config()))
    _, sel = _visible_object(seq, frame)
    pts = torch.full((1, frame.num_points), -10.0)
    pts[0, sel] = 10.0
    img = torch.logit(T.lidar_to_image(torch.sigmoid(pts), frame).clamp(1e-4, 1 - 1e-4))
    out = TrackOutput(masks={"img": img, "pts": pts}, all_masks={}, iou={}, best={},
                      object_score={"img": torch.ones(1), "pts": torch.ones(1)}, obj_ptr={})
    click = ObjectPrompt({"img": ModalityPrompt(points=torch.tensor([[1.0, 1.0]]), labels=torch.tensor([1]))})
    first = pred._cross_prompt(click, out, frame, into=pred._unprompted(click))
    assert first.by_modality["img"].mask is None and first.by_modality["pts"].mask is not None
    later = pred._cross_prompt(click, out, frame)
    assert later.by_modality["img"].mask is not None and later.by_modality["pts"].mask is not None
    assert torch.equal(later.by_modality["img"].points, click.by_modality["img"].points)  # the user's prompt stays
    # A source the object score calls absent moves nothing.
    out.object_score["img"] = -torch.ones(1)
    assert pred._cross_prompt(click, out, frame, into=("pts",)) is None


def test_carry_returned_carries_the_image_mask_as_returned(seq, monkeypatch):
    """carry_returned: the image carry of a tracked frame is the previous frame's image mask as the
    predictor returned it (camera resolution, guided), taken back to stride 4 as a given mask is
    stored: each cell's covered share against MASK_CELL_COVER, x20. Camera 96 x 64 over stride-4
    cells 16 x 16: the share is the mean of a 6 x 4 block, computed here by a reshape."""
    torch.manual_seed(0)
    pred = SAM4DPredictor(SAM4DLite(tiny_config()), carry_returned=True, still_geometry=False, cross_rounds=0,
                          cross_refine=())
    state = pred.init_state(seq)
    oid, _ = _visible_object(seq, pred.frame_features(state, 0))
    real_decode, real_carry = pred.model.decode, pred.model.carry_prompts
    carried = []

    def present(f, prompts, cond, **kw):  # every object present, so that every carry holds its mask
        r = real_decode(f, prompts, cond, **kw)
        for m in r.object_score:
            r.object_score[m] = r.object_score[m].abs() + 1.0
        return r

    def record(prev, masks, scores, frame, **kw):
        carried.append(masks["img"].clone())
        return real_carry(prev, masks, scores, frame, **kw)

    monkeypatch.setattr(pred.model, "decode", present)
    monkeypatch.setattr(pred.model, "carry_prompts", record)
    pred.add_new_mask(state, 0, oid, seq.frames[0].instance_maps["FRONT"] == oid, modality="img")
    outs = {f: out for f, _, out in pred.propagate_in_video(state, max_frame_num_to_track=2)}
    returned = outs[1]["img"][0] > 0
    assert returned.shape == (64, 96) and returned.any()
    cover = returned.float().reshape(16, 4, 16, 6).mean((1, 3))
    assert len(carried) == 2 and torch.allclose(carried[1][0], (cover - 0.4) * 20.0, atol=1e-5)


def test_carry_returned_must_be_a_bool():
    with pytest.raises(ValueError, match="carry_returned"):
        SAM4DPredictor(SAM4DLite(tiny_config()), carry_returned="yes")
