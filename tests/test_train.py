"""Training: prompt simulation, losses, the loop (loss goes down, resume is exact, DDP keeps ranks equal),
recipes and the command line."""

import os
import platform
import socket
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from sam4d_lite import train as T
from sam4d_lite.data import ClipDataset
from sam4d_lite.modeling.model import SAM4DLite


def tiny_train_config(**kw):
    base = dict(steps=4, lr=3e-3, clip_len=3, max_objects=2, ckpt_every=2, image_size=64, min_pixels=10, min_points=5)
    base.update(kw)
    return T.TrainConfig(**base)


def test_clicks_fall_in_the_error_region():
    rng = np.random.default_rng(0)
    gt = torch.zeros(20, 20, dtype=torch.bool)
    gt[5:15, 5:15] = True
    pred = torch.zeros_like(gt)
    pred[5:15, 5:10] = True  # right half missed
    pred[0:3, 0:3] = True  # a false positive
    for _ in range(200):
        idx, label = T.sample_click(gt, pred, rng)
        y, x = divmod(idx, 20)
        if label == 1:
            assert gt[y, x] and not pred[y, x], "a positive click lands on a missed pixel"
        else:
            assert pred[y, x] and not gt[y, x], "a negative click lands on a false positive"
    idx, label = T.sample_click(gt, None, rng)
    assert label == 1 and gt.reshape(-1)[idx]


def test_boxes_enclose_the_object():
    rng = np.random.default_rng(0)
    gt = torch.zeros(32, 32, dtype=torch.bool)
    gt[4:10, 12:30] = True
    box = T.image_box(gt, rng, noise=0.0)
    ys, xs = torch.nonzero(gt, as_tuple=True)
    assert box[0, 0] <= xs.min() and box[0, 1] <= ys.min() and box[1, 0] >= xs.max() and box[1, 1] >= ys.max()
    pts = torch.randn(100, 3) * 5
    mask = pts[:, 0] > 2
    b = T.lidar_box(pts, mask, rng, noise=0.0)
    inside = ((pts[:, :2] >= b[0]) & (pts[:, :2] <= b[1])).all(1)
    assert inside[mask].all()
    noisy = T.image_box(gt, rng, noise=0.1)
    assert (noisy[1] > noisy[0]).all()


def test_losses_match_their_definitions():
    logits = torch.tensor([[2.0, -1.0, 0.5]])
    target = torch.tensor([[1.0, 0.0, 1.0]])
    p = torch.sigmoid(logits)
    ce = -(target * p.log() + (1 - target) * (1 - p).log())
    pt = p * target + (1 - p) * (1 - target)
    alpha = 0.25 * target + 0.75 * (1 - target)
    torch.testing.assert_close(T.sigmoid_focal(logits, target), (alpha * ce * (1 - pt) ** 2).mean(-1))
    torch.testing.assert_close(T.dice(logits, target),
                               1 - (2 * (p * target).sum(-1) + 1) / (p.sum(-1) + target.sum(-1) + 1))


def test_a_few_steps_lower_the_loss_on_a_fixed_clip(seq_dir):
    torch.manual_seed(0)
    model = SAM4DLite(T.tiny_config(image_size=64))
    ds = ClipDataset([seq_dir], clip_len=3, max_objects=2, image_size=64, augment=False)
    clip = ds.sample(np.random.default_rng(0))
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    sim = T.SimConfig(first_prompt_probs=(0.0, 1.0, 0.0), second_prompt_prob=0.0, correct_prob=0.0)
    losses = []
    for _ in range(12):
        loss, _ = T.run_clip(model, clip, np.random.default_rng(1), sim, T.LossWeights())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-3:]) < 0.85 * np.mean(losses[:3]), losses


def test_resume_equals_uninterrupted(seq_dir, tmp_path):
    kw = dict(data=str(seq_dir), model_config=T.tiny_config(image_size=64), rerun=False, progress=False)
    _, full = T.train(tiny_train_config(), tmp_path / "full", **kw)
    T.train(tiny_train_config(), tmp_path / "cut", stop_after=2, **kw)
    _, resumed = T.train(tiny_train_config(), tmp_path / "cut", resume=True, **kw)
    for (k, a), b in zip(full.state_dict().items(), resumed.state_dict().values()):
        torch.testing.assert_close(a, b, msg=f"{k} differs after resume")
    ck = torch.load(tmp_path / "cut" / "last.pt", weights_only=False)
    assert ck["step"] == 4
    assert not list((tmp_path / "cut").glob(".*.tmp")), "no temporary files are left behind"
    lines = (tmp_path / "cut" / "train_log.csv").read_text().splitlines()
    assert len(lines) == 1 + 4, "the log has one row per step, across the interruption"


def test_weight_average_is_the_mean_then_the_decayed_sum_of_each_steps_weights_and_survives_resume(seq_dir, tmp_path):
    """ema 0.6 over 4 steps: the mean of w1, w2, then two decays of 0.6, so OUT/ema.pt holds
    0.18 w1 + 0.18 w2 + 0.24 w3 + 0.4 w4 (w_t: the weights after step t, from checkpoints taken one
    step at a time, each a resume; the start's weights have no share); an uninterrupted run's
    average is the same, and last.pt keeps the raw weights."""
    from sam4d_lite.checkpoint import load_checkpoint

    kw = dict(data=str(seq_dir), model_config=T.tiny_config(image_size=64), rerun=False, progress=False)
    tc = tiny_train_config(ckpt_every=1, ema=0.6)
    w = [None]
    for t in range(4):
        T.train(tc, tmp_path / "steps", resume=t > 0, stop_after=1, **kw)
        w.append(load_checkpoint(tmp_path / "steps" / "last.pt")["model"])
    T.train(tc, tmp_path / "full", **kw)
    for run in ("steps", "full"):
        avg = load_checkpoint(tmp_path / run / "ema.pt")
        assert avg["ema_decay"] == 0.6 and avg["step"] == 4
        for k, v in avg["model"].items():
            if not v.is_floating_point():
                assert torch.equal(v, w[4][k]), k
                continue
            want = 0.18 * w[1][k] + 0.18 * w[2][k] + 0.24 * w[3][k] + 0.4 * w[4][k]
            torch.testing.assert_close(v, want, msg=f"{run}: {k} is not the average")
    last = load_checkpoint(tmp_path / "full" / "last.pt")["model"]
    assert all(torch.equal(last[k], w[4][k]) for k in last), "last.pt keeps the raw weights"
    assert any(not torch.equal(avg["model"][k], last[k]) for k in last)
    T.train(tiny_train_config(), tmp_path / "plain", stop_after=2, **kw)
    with pytest.raises(ValueError, match="without a weight average"):
        T.train(tc, tmp_path / "plain", resume=True, **kw)


def test_export_ships_two_stages_as_one_run(seq_dir, tmp_path):
    """export_checkpoint(stage 2, earlier=[stage 1], weights="ema.pt"): the shipped weights are the
    averaged ones, the log holds both stages' rows numbered on, the summary adds their times and
    keeps the larger peak."""
    import json

    from sam4d_lite.checkpoint import load_checkpoint, load_model

    kw = dict(data=str(seq_dir), model_config=T.tiny_config(image_size=64), rerun=False, progress=False)
    T.train(tiny_train_config(steps=3), tmp_path / "s1", **kw)
    T.train(tiny_train_config(steps=2, ema=0.5), tmp_path / "s2", init=tmp_path / "s1" / "last.pt", **kw)
    path = T.export_checkpoint(tmp_path / "s2", tmp_path / "ship", weights="ema.pt", earlier=[tmp_path / "s1"],
                               recipe="two stages")
    shipped, avg = load_model(path).state_dict(), load_checkpoint(tmp_path / "s2" / "ema.pt")["model"]
    assert all(torch.equal(shipped[k], avg[k]) for k in avg)
    rows = (tmp_path / "ship" / "train_log.csv").read_text().splitlines()
    assert rows[0].endswith(",stage")
    assert [(r.split(",")[0], r.split(",")[-1]) for r in rows[1:]] == [("1", "1"), ("2", "1"), ("3", "1"),
                                                                         ("4", "2"), ("5", "2")]
    summary = json.loads((tmp_path / "ship" / "training.json").read_text())
    s1, s2 = (load_checkpoint(tmp_path / r / "last.pt") for r in ("s1", "s2"))
    assert summary["step"] == 5 and summary["recipe"] == "two stages" and summary["ema_decay"] == 0.5
    assert summary["train_seconds"] == pytest.approx(s1["train_seconds"] + s2["train_seconds"], abs=0.1)
    assert summary["peak_rss_mb"] == max(s1["peak_rss_mb"], s2["peak_rss_mb"])
    assert [st["steps"] for st in summary["stages"]] == [3, 2]
    assert (tmp_path / "ship" / "train_curves.png").stat().st_size > 0
    assert not list((tmp_path / "ship").glob("*.tmp"))
    T.export_checkpoint(tmp_path / "s1", tmp_path / "one")  # one run: its log ships as it is
    assert (tmp_path / "one" / "train_log.csv").read_text() == (tmp_path / "s1" / "train_log.csv").read_text()
    with pytest.raises(FileNotFoundError, match="train_log.csv"):
        T.export_checkpoint(tmp_path / "s2", tmp_path / "ship", earlier=[tmp_path])


def test_tracked_frames_are_decoded_from_memory_alone_and_teacher_forcing_writes_the_truth(seq_dir, monkeypatch):
    """A tracked frame is decoded with no prompt for any object, as at inference; with
    teacher_forcing 1 its memory is written from the frame's true masks, without it from the output."""
    torch.manual_seed(0)
    model = SAM4DLite(T.tiny_config(image_size=64))
    clip = ClipDataset([seq_dir], clip_len=4, max_objects=2, image_size=64, augment=False).sample(np.random.default_rng(0))
    f = [cf.input.frame_idx for cf in clip.frames]
    track, encode = model.track_step, model.encode_memory
    calls, memories = [], []
    monkeypatch.setattr(model, "track_step", lambda feats, prompts, *a, **k:
                        calls.append((feats.frame_idx, prompts)) or track(feats, prompts, *a, **k))
    monkeypatch.setattr(model, "encode_memory", lambda feats, out, is_prompted, masks=None:
                        memories.append((feats.frame_idx, masks)) or encode(feats, out, is_prompted, masks))
    for forcing in (1.0, 0.0):
        calls.clear(), memories.clear()
        sim = T.SimConfig(second_prompt_prob=0.0, correct_prob=0.0, teacher_forcing=forcing)
        with torch.no_grad():
            T.run_clip(model, clip, np.random.default_rng(1), sim, T.LossWeights())
        assert [i for i, _ in calls] == f and [i for i, _ in memories] == f[:-1], "the last memory is never read"
        assert all(pr is None for _, prompts in calls[1:] for pr in prompts), "tracked frames get no prompt"
        for cf, (_, masks) in zip(clip.frames[1:-1], memories[1:]):
            if forcing:
                assert torch.equal(masks["pts"] > 0, cf.pts_gt), "the memory holds the true LiDAR masks"
                assert masks["img"].shape[-2:] == (16, 16)  # the truth at the decoder's stride 4
            else:
                assert masks is None


# ---------------------------------------------------------------------------------- recipes and the command line


def test_every_recipe_builds_and_overrides_reach_their_stages():
    for name in T.RECIPES:
        assert all(isinstance(tc, T.TrainConfig) for tc in T.recipe_configs(name))
    s1, s2, s3 = T.recipe_configs("lite-v3")  # the shipped checkpoint's recipe
    assert (s1.model, s1.steps, s1.clip_len, s1.curriculum, s1.max_objects, s1.lr, s1.pct_start, s1.decode_points,
            s1.recompute_heads, s1.ema, s1.num_sequences) == ("lite", 1500, 1, 0.0, 16, 3e-3, 0.1, 0.5, False, 0.0, 48)
    assert (s2.steps, s2.clip_len, s2.curriculum, s2.lr, s2.seed, s2.sim.teacher_forcing, s2.sim.first_prompt_probs,
            s2.ema) == (300, 3, 0.0, 1e-3, 1, 1.0, (1.0, 0.0, 0.0), 0.0)
    assert (s3.steps, s3.clip_len, s3.curriculum, s3.max_objects, s3.lr, s3.seed, s3.ema, s3.sim.teacher_forcing,
            s3.sim.first_prompt_probs) == (400, 4, 0.0, 8, 5e-4, 2, 0.99, 1.0, (0.5, 0.25, 0.25))
    a, b, _ = T.recipe_configs("lite-v3", ["seed=7", "stage2.sim.teacher_forcing=0.5", "stage1.recompute_heads=true",
                                           "sim.first_prompt_probs=1,0,0", "weights.depth=0"])
    assert (a.seed, b.seed) == (7, 7) and (a.sim.teacher_forcing, b.sim.teacher_forcing) == (0.0, 0.5)
    assert (a.recompute_heads, b.recompute_heads) == (True, False)
    assert a.sim.first_prompt_probs == b.sim.first_prompt_probs == (1.0, 0.0, 0.0) and b.weights.depth == 0.0


@pytest.mark.parametrize("item, named", [("stepz=3", "unknown key 'stepz'"), ("steps=many", "steps takes an integer"),
                                         ("recompute_heads=maybe", "true or false"), ("stage4.lr=1e-3", "stage4"),
                                         ("sim.teacher_forcing=2", "TrainConfig.sim.teacher_forcing must be")])
def test_a_bad_set_is_a_one_line_error(tmp_path, capsys, item, named):
    with pytest.raises(SystemExit) as e:
        T.main(["--recipe", "tiny", "--out", str(tmp_path / "run"), "--set", item])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and named in err[0], err
    assert not (tmp_path / "run").exists(), "nothing is written"


@pytest.fixture(scope="module")
def tiny_recipe(seq_dir, tmp_path_factory):
    """The two-stage tiny recipe, once, through the command line; stage 2 at a vanishing learning
    rate, so that its weights stay where it started."""
    out = tmp_path_factory.mktemp("recipe") / "run"
    args = ["--recipe", "tiny", "--out", str(out), "--data", str(seq_dir), "--no-rerun",
            "--set", "stage2.lr=1e-9", "--set", "stage2.sim.correct_clicks=2"]
    T.main(args)
    return out, args


def test_a_two_stage_recipe_starts_its_second_stage_from_the_first(tiny_recipe):
    import json

    from sam4d_lite.checkpoint import load_checkpoint

    out, _ = tiny_recipe
    s1, s2 = (load_checkpoint(out / s / "last.pt") for s in ("stage1", "stage2"))
    assert s1["step"] == s2["step"] == 2 and (out / "stage2" / "ema.pt").is_file()
    torch.manual_seed(1)  # what stage 2 (seed 1) would have started from on its own
    fresh = SAM4DLite(T.tiny_config(image_size=64)).state_dict()
    assert any(not torch.allclose(s1["model"][k], fresh[k]) for k in fresh)
    for k, v in s2["model"].items():
        torch.testing.assert_close(v, s1["model"][k], atol=1e-6, rtol=0, msg=k)
    for k, st in enumerate((s1, s2), 1):
        assert (st["recipe"], st["stage"], st["overrides"]) == ("tiny", k, ["stage2.lr=1e-9", "stage2.sim.correct_clicks=2"])
    assert s1["init"] is None and s2["init"] == str(out / "stage1" / "last.pt")
    assert (s1["train_config"]["sim"]["correct_clicks"], s2["train_config"]["sim"]["correct_clicks"]) == (1, 2)
    summary = json.loads((out / "training.json").read_text())
    assert summary["recipe"] == "tiny" and [s["steps"] for s in summary["stages"]] == [2, 2]
    assert summary["train_seconds"] == pytest.approx(s1["train_seconds"] + s2["train_seconds"], abs=0.1)
    assert summary["stages"][1]["train_config"]["lr"] == 1e-9


def test_running_a_recipe_again_skips_its_finished_stages(tiny_recipe, tmp_path, capsys):
    import shutil

    from sam4d_lite.checkpoint import load_checkpoint

    out, args = tiny_recipe
    capsys.readouterr()
    files = {p: p.read_bytes() for p in out.rglob("*.pt")}
    T.main(args)
    assert capsys.readouterr().out.count("skipped") == 2
    assert {p: p.read_bytes() for p in out.rglob("*.pt")} == files, "nothing is trained again"
    # killed between the stages: stage 1 is skipped, stage 2 trained from it as before
    cut = tmp_path / "cut"
    shutil.copytree(out, cut)
    shutil.rmtree(cut / "stage2")
    T.main([*args[:3], str(cut), *args[4:]])
    assert capsys.readouterr().out.count("skipped") == 1
    assert (cut / "stage1" / "last.pt").read_bytes() == files[out / "stage1" / "last.pt"]
    a, b = (load_checkpoint(d / "stage2" / "last.pt")["model"] for d in (out, cut))
    for k in a:
        torch.testing.assert_close(b[k], a[k], msg=k)
    # another config over a finished run, or --resume of nothing: a one-line error, nothing written
    for extra, named in ((["--set", "seed=5"], "another config"), (["--resume"], "no run to continue")):
        target = cut if extra[0] == "--set" else tmp_path / "empty"
        with pytest.raises(SystemExit) as e:
            T.main([*args[:3], str(target), *args[4:], *extra])
        err = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and len(err) == 1 and named in err[0], err
    assert not (tmp_path / "empty").exists()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, seq_dir, out):
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    _, model = T.train(tiny_train_config(steps=2), Path(out), data=str(seq_dir),
                       model_config=T.tiny_config(image_size=64), rerun=False, progress=False)
    torch.save(model.state_dict(), Path(out) / f"rank{rank}.pt")
    import torch.distributed as dist

    dist.destroy_process_group()


def test_ddp_two_gloo_ranks_hold_the_same_weights(seq_dir, tmp_path):
    """Both ranks end equal, and trained (moved from the weights they were built with)."""
    import torch.multiprocessing as mp

    mp.start_processes(_ddp_worker, args=(2, _free_port(), str(seq_dir), str(tmp_path)), nprocs=2,
                       start_method="spawn")
    a = torch.load(tmp_path / "rank0.pt")
    b = torch.load(tmp_path / "rank1.pt")
    torch.manual_seed(tiny_train_config().seed)  # train() builds its model right after seeding
    init = SAM4DLite(T.tiny_config(image_size=64)).state_dict()
    moved = False
    for k in a:
        torch.testing.assert_close(a[k], b[k], msg=f"{k} differs between ranks")
        moved |= not torch.allclose(a[k], init[k])
    assert moved, "the weights were trained"


def test_half_checkpoint_and_variant_init_from_the_full_model(tmp_path):
    """Ablation models ship as float16 and load back as float32; a camera-only model started from
    the full one takes every shared tensor as is and reports the rest as fresh."""
    from sam4d_lite.checkpoint import load_matching, load_model, save_model
    from sam4d_lite.modeling.model import SAM4DLite, build_sam4d

    torch.manual_seed(0)
    full = SAM4DLite(T.tiny_config())
    save_model(tmp_path / "h.pt", full, half=True)
    back = load_model(tmp_path / "h.pt")
    for (k, a), b in zip(full.state_dict().items(), back.state_dict().values()):
        assert b.dtype == a.dtype and torch.allclose(a, b, atol=1e-2, rtol=1e-2), k
    cam = build_sam4d(T.tiny_config(), variant="camera-only")
    fresh = load_matching(cam, full.state_dict())
    assert "mask_decoder.output_tokens" in fresh  # one object-score token fewer
    assert not any("lidar" in k for k in cam.state_dict())
    shared = [k for k in cam.state_dict() if k.startswith("image_encoder.")]
    assert shared and all(torch.equal(cam.state_dict()[k], full.state_dict()[k]) for k in shared)


def test_init_at_another_image_side_resizes_the_position_embedding():
    """``--init`` a model trained at one side into a model at another: the position embedding grid
    is resized the way the image encoder resizes it when run at another side, so the new model's
    encoder reproduces the old one's features at that side; nothing else is left fresh."""
    from dataclasses import replace

    from sam4d_lite.checkpoint import load_matching
    from sam4d_lite.modeling.model import SAM4DLite

    torch.manual_seed(0)
    small = SAM4DLite(T.tiny_config()).eval()
    side = small.config.image_size + 32
    big = SAM4DLite(replace(T.tiny_config(), image_size=side)).eval()
    assert big.image_encoder.pos_embed.shape != small.image_encoder.pos_embed.shape
    assert load_matching(big, small.state_dict()) == ["image_encoder.pos_embed (resized)"]
    x = torch.rand(1, 3, side, side)
    with torch.no_grad():
        a, b = small.image_encoder(x), big.image_encoder(x)  # the small one resizes at run time
    for name in ("s16", "s8", "s4"):
        torch.testing.assert_close(getattr(b, name), getattr(a, name), msg=name)


def _pts_step(present: bool, logits: torch.Tensor, gt: torch.Tensor, iou_pred: torch.Tensor):
    """step_loss on one LiDAR object with the given candidates (1, K, N), by hand-made inputs."""
    from types import SimpleNamespace

    from sam4d_lite.modeling.frame import TrackOutput

    model = SimpleNamespace(modalities=("pts",), config=SimpleNamespace(image_size=8))
    frame = SimpleNamespace(pts_present=torch.tensor([present]), pts_gt=gt[None])
    feats = SimpleNamespace(lidar=SimpleNamespace(point_valid=torch.ones(gt.shape[0], dtype=torch.bool)))
    out = TrackOutput(masks={"pts": logits[:, 0]}, all_masks={"pts": logits}, iou={"pts": iou_pred},
                      best={"pts": torch.zeros(1, dtype=torch.long)}, object_score={"pts": torch.zeros(1)},
                      obj_ptr={})
    return T.step_loss(model, out, frame, feats, T.LossWeights(focal=0.0, dice=0.0, iou=1.0, score=0.0))


def test_iou_head_learns_every_candidate():
    gt = torch.tensor([True, True, False, False])
    # candidate 0: points {0} (IoU 1/2), 1: {0, 1} (IoU 1), 2: {0, 1, 2, 3} (IoU 1/2)
    logits = torch.tensor([[[5.0, -5, -5, -5], [5, 5, -5, -5], [5, 5, 5, 5]]])
    iou_pred = torch.tensor([[0.9, 0.2, 0.4]], requires_grad=True)
    loss, parts = _pts_step(True, logits, gt, iou_pred)
    actual = torch.tensor([0.5, 1.0, 0.5])
    torch.testing.assert_close(loss, (iou_pred[0].detach() - actual).abs().mean())
    loss.backward()
    assert (iou_pred.grad != 0).all(), "every candidate's IoU gets a gradient, not only the best mask's"
    assert parts["pts_iou"] == 0.5  # the logged IoU is the best mask's (mask weights 0: all tie, the first)
    iou_pred.grad = None
    loss, _ = _pts_step(False, logits, gt, iou_pred)  # absent: no IoU supervision
    assert float(loss.detach()) == 0.0


def test_first_prompt_stays_in_the_modalities_of_its_category():
    from types import SimpleNamespace

    from sam4d_lite.modeling.frame import FrameInput

    pts = torch.randn(50, 3).numpy()
    cf = SimpleNamespace(img_present=torch.tensor([True]), pts_present=torch.tensor([True]),
                         img_gt=torch.zeros(1, 8, 8, dtype=torch.bool), pts_gt=torch.zeros(1, 50, dtype=torch.bool),
                         input=FrameInput(0, np.eye(4), pts))
    cf.img_gt[0, 2:5, 2:5] = True
    cf.pts_gt[0, :10] = True
    sim = T.SimConfig()
    for cat, allowed in (("img", {"img"}), ("pts", {"pts"}), ("both", {"img", "pts"})):
        seen = set()
        for i in range(40):
            seen |= set(T.first_prompt(cf, 0, np.random.default_rng(i), sim, ("img", "pts"), 8, cat).by_modality)
        assert seen == allowed, cat


def test_decode_subset_cuts_every_per_point_tensor_to_the_same_points(seq_dir):
    torch.manual_seed(0)
    model = SAM4DLite(T.tiny_config(image_size=64)).eval()
    cf = ClipDataset([seq_dir], clip_len=1, max_objects=4, image_size=64, augment=False,
                     visible_points=1).sample(np.random.default_rng(0)).frames[0]
    with torch.no_grad():
        feats = model.encode_frame(cf.input)
    same = T.decode_subset(feats, cf, 1.0, np.random.default_rng(0))
    assert same[0] is feats and same[1] is cf, "a share of 1 decodes the whole scan"
    sub, csub = T.decode_subset(feats, cf, 0.3, np.random.default_rng(3))
    n, k = feats.num_points, sub.num_points
    assert abs(k - 0.3 * n) < 4 * np.sqrt(n * 0.3 * 0.7), (k, n)
    # Find each kept point among the scan's by its coordinates (an independent route to the rows).
    rows = {tuple(p): i for i, p in enumerate(np.asarray(cf.input.points).tolist())}
    idx = torch.tensor([rows[tuple(p)] for p in np.asarray(csub.input.points).tolist()])
    assert len(idx) == k and bool((idx[1:] > idx[:-1]).all()), "distinct rows, in the scan's order"
    torch.testing.assert_close(sub.points, feats.points[idx])
    for name in ("point_feats", "point_valid", "point_to_s16", "point_to_s4"):
        assert torch.equal(getattr(sub.lidar, name), getattr(feats.lidar, name)[idx]), name
    assert torch.equal(csub.pts_gt, cf.pts_gt[:, idx]) and torch.equal(csub.img_gt, cf.img_gt)
    assert sub.lidar.s4 is feats.lidar.s4 and sub.tokens is feats.tokens, "voxel and token tensors stay whole"
    assert torch.equal(csub.pts_present, cf.pts_present & cf.pts_gt[:, idx].any(1))
    # The decoder's per-point embeddings are point-local: on the subset they are the whole scan's, cut.
    up = model.mask_decoder.upscale["pts"]
    tokens = torch.randn(2, feats.lidar.s16.num_voxels, model.config.d_model)
    with torch.no_grad():
        torch.testing.assert_close(up(tokens, sub), up(tokens, feats)[:, idx])


def test_a_clip_decoded_on_a_share_of_its_points_trains(seq_dir):
    torch.manual_seed(0)
    model = SAM4DLite(T.tiny_config(image_size=64))
    clip = ClipDataset([seq_dir], clip_len=3, max_objects=2, image_size=64, augment=False).sample(np.random.default_rng(0))
    calls = []
    encode = model.encode_memory
    model.encode_memory = lambda *a, **k: calls.append(1) or encode(*a, **k)
    loss, _ = T.run_clip(model, clip, np.random.default_rng(1), T.SimConfig(), T.LossWeights(), decode_points=0.5)
    loss.backward()
    assert torch.isfinite(loss) and len(calls) == 2, "frames 0 and 1 are remembered, the last is not"
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for n, p in model.named_parameters()
               if n.startswith("mask_decoder.upscale.pts"))


_HEAP_PROBE = """
import ctypes, sys
from sam4d_lite.train import cap_heap_growth
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_void_p]
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * 4096
if sys.argv[1] == "capped":
    assert cap_heap_growth()
n = 24 << 20
base = rss()
for _ in range(2):  # the second block of a size seen before comes from the heap unless capped
    p = libc.malloc(n)
    ctypes.memset(p, 1, n)
    libc.free(p)
print(rss() - base)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_capped_heap_gives_freed_large_blocks_back():
    import subprocess

    kept = {mode: int(subprocess.run([sys.executable, "-c", _HEAP_PROBE, mode], capture_output=True, text=True,
                                     check=True).stdout) for mode in ("default", "capped")}
    assert kept["default"] > 16 << 20, "glibc's default keeps a freed 24 MiB block once its size was seen"
    assert kept["capped"] < 4 << 20, kept


@pytest.mark.parametrize("field,value", [("steps", 0), ("lr", 0.0), ("pct_start", 1.0), ("clip_len", 0),
                                         ("curriculum", 1.5), ("max_objects", 0), ("grad_clip", -1.0),
                                         ("decode_points", 0.0), ("decode_points", 1.5), ("ema", 1.0), ("ema", -0.1),
                                         ("model", "huge"), ("variant", "radar-only"), ("split", "nowhere"),
                                         ("image_size", 100)])
def test_train_config_names_a_bad_value(field, value):
    with pytest.raises(ValueError, match=f"TrainConfig.{field} must be"):
        T.TrainConfig(**{field: value})
    with pytest.raises(ValueError, match=r"TrainConfig.sim.teacher_forcing must be in \[0, 1\]"):
        T.TrainConfig(sim=T.SimConfig(teacher_forcing=1.5))


def _lrs(tc):
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=tc.lr)
    sched = T.one_cycle(opt, tc)
    lrs = []
    for _ in range(tc.steps):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return lrs


def test_one_cycle_is_table_a1s_schedule_and_survives_a_few_steps():
    # A long run is torch's OneCycleLR as asked (the shipped recipe's stage 2).
    tc = T.TrainConfig(steps=220, pct_start=0.1, lr=2e-3)
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=tc.lr)
    ref = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=tc.lr, total_steps=220, pct_start=0.1,
                                              anneal_strategy="cos", div_factor=10.0, final_div_factor=100.0)
    want = []
    for _ in range(220):
        want.append(opt.param_groups[0]["lr"])
        opt.step()
        ref.step()
    assert _lrs(tc) == pytest.approx(want)
    # 10 steps at pct_start 0.1 end torch's warm-up at step 0 (a division by zero there): warm up over
    # 1.5 steps instead, from lr / 10 to about lr, then down.
    lrs = _lrs(T.TrainConfig(steps=10, pct_start=0.1, lr=1e-3))
    assert lrs[0] == pytest.approx(1e-4) and max(lrs) > 0.8e-3 and all(np.isfinite(lrs))
    assert lrs[1:] == sorted(lrs[1:], reverse=True)


def test_correct_clicks_accumulate_in_the_error_region_each_decode_supervised(seq_dir, monkeypatch):
    """SimConfig.correct_clicks 3: a corrected frame (the first with correct_prob 1, the second
    prompted one) takes three clicks in a row, each sampled from the error region of the output the
    click before it left, the clicks kept and the newest logits as the dense prompt; every decode
    has its loss. The default is one."""
    torch.manual_seed(0)
    model = SAM4DLite(T.tiny_config(image_size=64))
    clip = ClipDataset([seq_dir], clip_len=3, max_objects=2, image_size=64, augment=False).sample(np.random.default_rng(0))
    O = len(clip.obj_ids)
    calls, losses, outs = [], [], []
    real_prompt, real_loss, real_track = T.corrective_prompt, T.step_loss, model.track_step

    def in_error(out, cf, o, prev, new):
        """Whether the click ``new`` adds to ``prev`` falls where ``out``'s mask disagrees with the truth."""
        for m, mp in new.by_modality.items():
            old = prev.by_modality.get(m) if prev else None
            if mp.points is None or (old is not None and old.points is not None and len(old.points) == len(mp.points)):
                continue
            xy = mp.points[-1]
            if m == "img":
                S = model.config.image_size
                lg = torch.nn.functional.interpolate(out.masks["img"][o][None, None], size=(S, S), mode="bilinear",
                                                     align_corners=False)[0, 0]
                y, x = int(xy[1]), int(xy[0])
                return bool((lg[y, x] > 0) != cf.img_gt[o][y, x])
            i = int((torch.as_tensor(cf.input.points).float() - xy).norm(dim=1).argmin())
            return bool((out.masks["pts"][o][i] > 0) != cf.pts_gt[o][i])
        return None  # no click added (nothing wrong)

    def spy_prompt(model_, out, cf, o, prev, rng):
        new = real_prompt(model_, out, cf, o, prev, rng)
        n = lambda p: sum(len(mp.points) for mp in p.by_modality.values() if mp.points is not None) if p else 0
        calls.append((cf.input.frame_idx, o, n(prev), n(new), out is outs[-1], new, in_error(out, cf, o, prev, new)))
        return new

    monkeypatch.setattr(T, "corrective_prompt", spy_prompt)
    monkeypatch.setattr(T, "step_loss", lambda *a: losses.append(a[2].input.frame_idx) or real_loss(*a))
    monkeypatch.setattr(model, "track_step", lambda *a, **k: outs.append(real_track(*a, **k)) or outs[-1])
    f = [cf.input.frame_idx for cf in clip.frames]
    sim = T.SimConfig(first_prompt_probs=(0.0, 1.0, 0.0), second_prompt_prob=0.0, correct_prob=1.0, correct_clicks=3)
    with torch.no_grad():
        T.run_clip(model, clip, np.random.default_rng(1), sim, T.LossWeights())
    assert losses == [f[0]] * 4 + f[1:], "the first prompt and three corrections, then the tracked frames"
    assert [c[0] for c in calls] == [f[0]] * 3 * O and any(c[6] for c in calls), "clicks were added and checked"
    for o in range(O):
        mine = [c for c in calls if c[1] == o]
        # one first click; each correction adds at most one (none where nothing is wrong)
        assert [c[2] for c in mine[1:]] == [c[3] for c in mine[:-1]], "each correction starts from the last one's clicks"
        assert all(c[3] - c[2] in (0, 1) for c in mine) and mine[0][2] == 1
        assert all(c[4] for c in mine), "each click is sampled from the newest output"
        assert all(c[6] is (True if c[3] > c[2] else None) for c in mine), "each added click lies in its error region"
        for c in mine:
            assert all(mp.mask is not None for mp in c[5].by_modality.values() if mp.points is not None)
    calls.clear(), losses.clear()
    sim = T.SimConfig(first_prompt_probs=(1.0, 0.0, 0.0), second_prompt_prob=1.0, correct_prob=0.0, correct_clicks=2)
    with torch.no_grad():
        T.run_clip(model, clip, np.random.default_rng(3), sim, T.LossWeights())
    second = [c[0] for c in calls]
    assert len(set(second)) == 1 and second[0] in f[1:] and len(second) == 2 * O
    assert sorted(losses) == sorted(f + second[:1] * 2), "the second prompted frame: its tracked decode and two corrections"
    assert all(c[2] == 0 for c in calls[:O]), "the second prompted frame's first correction starts from no clicks"
    calls.clear(), losses.clear()
    sim = T.SimConfig(first_prompt_probs=(0.0, 1.0, 0.0), second_prompt_prob=0.0, correct_prob=1.0)
    with torch.no_grad():
        T.run_clip(model, clip, np.random.default_rng(1), sim, T.LossWeights())
    assert losses == [f[0]] * 2 + f[1:] and len(calls) == O, "the default: one correction"
    with pytest.raises(ValueError, match="TrainConfig.sim.correct_clicks"):
        T.TrainConfig(sim=T.SimConfig(correct_clicks=0))


@pytest.mark.skipif(not torch.backends.mkl.is_available(), reason="torch's BLAS here is not MKL")
def test_importing_the_package_puts_mkl_in_its_reproducible_mode_and_keeps_a_users_choice():
    """MKL_VERBOSE prints each BLAS call with its CNR (conditional numerical reproducibility) mode:
    after `import sam4d_lite` a matrix product runs in CNR:AUTO, unless MKL_CBWR was set already."""
    import subprocess

    code = "import sam4d_lite, torch; torch.randn(64, 48) @ torch.randn(48, 32)"
    for preset, mode in ((None, "AUTO"), ("COMPATIBLE", "COMPATIBLE")):
        env = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"}
        env.update({"MKL_VERBOSE": "1", **({"MKL_CBWR": preset} if preset else {})})
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout
        assert f"CNR:{mode} " in out, out[-400:]
