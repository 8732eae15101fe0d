"""The evaluation command end to end on a tiny sequence with a tiny untrained checkpoint: the
protocols run and write the fixed JSON keys; object selection and SAM2+Project by their definitions."""

import hashlib

import json

import numpy as np
import pytest
import torch

from data_synth import SceneConfig, generate_sequence, save_sequence
from sam4d_lite import evaluate as E
from sam4d_lite.checkpoint import save_model
from sam4d_lite.extras import Extras
from sam4d_lite.modeling.model import SAM4DLite
from sam4d_lite.predictor import SAM4DPredictor
from sam4d_lite.train import tiny_config

KEYS = {"prompt", "prompt_modality", "image_miou", "image_jf", "image_nmp", "lidar_miou", "lidar_nmp"}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    seq = generate_sequence(SceneConfig(seed=3001, num_frames=4, image_width=96, image_height=64, lidar_columns=256))
    save_sequence(seq, root / "data" / "s0")
    torch.manual_seed(0)
    save_model(root / "tiny.pt", SAM4DLite(tiny_config()))
    return root, seq


@pytest.fixture(autouse=True)
def small_selection(monkeypatch):
    """The tiny sequence's objects are small: select them with lower thresholds, prompt 2 frames."""
    monkeypatch.setattr(E, "MIN_PIXELS", 20)
    monkeypatch.setattr(E, "MIN_POINTS", 5)
    monkeypatch.setattr(E, "MAX_PROMPTED", 2)


@pytest.mark.parametrize("protocol, extra", [("semi", ["--prompts", "1-click", "box", "mask"]),
                                             ("cross-modal", ["--prompts", "1-click", "3-click"]),
                                             ("offline", []),
                                             ("online", [])])
def test_protocols_write_the_fixed_json(setup, protocol, extra, capsys):
    root, _ = setup
    out = root / f"{protocol}.json"
    E.main(["--data", str(root / "data"), "--checkpoint", str(root / "tiny.pt"), "--protocol", protocol,
            "--max-objects", "2", "--json", str(out), *extra])
    res = json.loads(out.read_text())
    assert res["rows"] and all(KEYS <= set(r) for r in res["rows"])
    assert res["lidar_scope"] == "sensor" and res["extras"] == [] and res["num_objects"] >= 1
    for r in res["rows"]:
        for k in ("image_miou", "lidar_miou"):
            assert r[k] is None or 0 <= r[k] <= 100
    assert "|" in capsys.readouterr().out, "a markdown table is printed"


def test_object_selection_follows_supp_c1(setup):
    _, seq = setup
    objs = E.select_objects(seq, min_pixels=20, min_points=5)
    ground = {c.id for c in seq.classes if c.name in E.GROUND_CLASSES}
    cls = {i.id: i.class_id for i in seq.instances}
    assert objs
    for o in objs:
        assert cls[o.obj_id] not in ground
        both = [(int((f.instance_maps["FRONT"] == o.obj_id).sum()) >= 20 and int((f.point_instance == o.obj_id).sum()) >= 5)
                for f in seq.frames]
        assert any(both) and both[o.best_frame]


def test_sam2_project_matches_a_per_point_loop(setup):
    _, seq = setup
    fr, cam = seq.frames[0], seq.cameras["FRONT"]
    mask = np.zeros((cam.height, cam.width), bool)
    mask[20:50, 10:60] = True
    got = E.project_image_mask(seq, 0, "FRONT", mask)
    l2c = np.linalg.inv(cam.camera_to_lidar)
    want = np.zeros(len(fr.points), bool)
    for i, p in enumerate(fr.points.astype(np.float64)):
        x = l2c[:3, :3] @ p + l2c[:3, 3]
        if x[2] <= 0:
            continue
        u, v, w = cam.K @ x
        u, v = int(np.floor(u / w + 0.5)), int(np.floor(v / w + 0.5))
        if 0 <= u < cam.width and 0 <= v < cam.height:
            want[i] = mask[v, u]
    assert (got == want).mean() > 0.999


def test_clicks_are_deterministic_and_inside():
    gt = np.zeros((30, 30), bool)
    gt[5:25, 10:20] = True
    u, v = E.deepest_pixel(gt)
    assert gt[int(v), int(u)]
    pred = gt.copy()
    pred[5:25, 15:20] = False
    pts, lab = E.corrective_click(None, 0, "img", gt, pred)
    assert lab[0] == 1 and gt[int(pts[0, 1]), int(pts[0, 0])] and not pred[int(pts[0, 1]), int(pts[0, 0])]


def test_all_writes_every_table_and_the_findings(setup, tmp_path, monkeypatch):
    """--all with every ablation model present (tiny, untrained): each paper table and the extras
    get a section, RESULTS.md lists them with the figure, and every finding is checked
    (True/False), none left unmeasured."""
    root, _ = setup
    ckpts = {}
    for name, kw in {"camera-only": dict(modalities=("img",)), "lidar-only": dict(modalities=("pts",)),
                     "nuscenes": {}, "low-res": dict(image_size=48)}.items():
        torch.manual_seed(1)
        ckpts[name] = tmp_path / f"{name}.pt"
        save_model(ckpts[name], SAM4DLite(tiny_config(**kw)))
    monkeypatch.setattr(E, "VARIANT_CHECKPOINTS", ckpts)
    args = ["--all", str(tmp_path / "docs"), "--data", str(root / "data"), "--checkpoint", str(root / "tiny.pt"),
            "--max-objects", "2", "--frames", "2", "--max-sequences", "1"]  # Table 3 generates 1 sequence of 2 frames
    assert E.main(args) == 0
    md = (tmp_path / "docs" / "RESULTS.md").read_text()
    for table in ("Table 1", "Table 2", "Table 3", "Table 4", "Table 5", "Table 6", "Fig. 6", "Beyond the paper"):
        assert f"## {table}" in md
    assert (tmp_path / "docs" / "fig6_interactive.png").stat().st_size > 1000
    res = json.loads((tmp_path / "docs" / "results.json").read_text())
    assert res["extras"] == [] and res["predictor"]["extras"] == Extras().to_dict()
    assert res["checkpoint_sha256"] == hashlib.sha256((root / "tiny.pt").read_bytes()).hexdigest()
    variants = {r["variant"] for r in res["sections"]["modality"]["rows"]}
    assert variants == {"sam4d", "camera-only", "lidar-only", "sam2-project"}
    assert len(res["sections"]["generalization"]["rows"]) == 2 and len(res["sections"]["resolution"]["rows"]) == 2
    assert [r["variant"] for r in res["sections"]["ego_motion"]["rows"]] == ["no-ego", "sam4d"]
    ext = res["sections"]["extras"]["rows"]
    names = ["paper", *(f"paper + {n}" for n in Extras.names()), "paper + all extras"]
    assert [r["variant"] for r in ext if r["protocol"] == "semi"] == names
    assert {(r["variant"], r["prompt_modality"]) for r in ext if r["protocol"] == "cross-modal"} == \
        {(n, m) for n in names for m in ("img", "pts")}
    paper_semi = next(r for r in ext if r["variant"] == "paper" and r["protocol"] == "semi")
    mask = next(r for r in res["sections"]["semi"]["rows"] if r["prompt"] == "mask")
    assert all(paper_semi[k] == mask[k] for k in E.KEYS), "the paper row is the main table's own"
    assert next(r for r in ext if r["variant"] == "paper + all extras")["extras"] == list(Extras.names())
    assert all(f["holds"] in (True, False) for f in res["findings"]), res["findings"]
    assert len(res["findings"]) >= 10


@pytest.mark.parametrize("mode", ["offline", "online"])
def test_interactive_objects_together_score_as_one_at_a_time(setup, mode):
    """run_interactive tracks a sequence's objects together; each object's figures must be those of
    running it alone (mIoU is a mean over objects, so the mean of the single runs) when objects do
    not interact (``non_overlap=False``), and its NMP (a count over objects and frames) the sum of
    the single runs'. An untrained tiny model's tracked masks can all be empty (memory-only
    tracking), so the mIoU may be 0; the NMP keeps the comparison from being vacuous."""
    _, seq = setup
    torch.manual_seed(0)
    pred = SAM4DPredictor(SAM4DLite(tiny_config()), non_overlap=False)
    objs = E.select_objects(seq, min_pixels=20, min_points=5)[:3]
    assert len(objs) >= 2
    together = E.run_interactive(pred, [(seq, objs)], "FRONT", mode, max_prompted=2, threshold=0.99, progress=False)
    alone = [E.run_interactive(pred, [(seq, [o])], "FRONT", mode, max_prompted=2, threshold=0.99, progress=False)
             for o in objs]
    for k, row in enumerate(together):
        for key in ("image_miou", "lidar_miou"):
            vals = [a[k][key] for a in alone if a[k][key] is not None]
            assert row[key] == pytest.approx(float(np.mean(vals)), abs=0.5)
        for key in ("image_nmp", "lidar_nmp"):
            assert row[key] == sum(a[k][key] or 0 for a in alone)
    assert any(r["image_nmp"] or r["lidar_nmp"] or r["image_miou"] or r["lidar_miou"] for r in together), \
        "nothing scored would make this vacuous"


def test_the_cli_hands_its_extras_on(setup, monkeypatch):
    root, _ = setup
    made = []
    build = E.build_predictor
    monkeypatch.setattr(E, "build_predictor", lambda *a, **k: made.append(build(*a, **k)) or made[-1])
    common = ["--data", str(root / "data"), "--checkpoint", str(root / "tiny.pt"), "--protocol", "semi",
              "--prompts", "mask", "--max-objects", "1"]
    E.main([*common, "--extras", "guided_upsampling,lift_clicks"])
    E.main(common)
    assert made[0].extras == Extras(guided_upsampling=True, lift_clicks=True)
    assert made[1].extras == Extras() and made[1].non_overlap  # the paper's predictor


def test_a_bad_extras_name_is_a_one_line_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        E.main(["--extras", "guided_upsampling,bogus"])
    assert e.value.code == 2
    err = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
    assert len(err) == 1 and "bogus" in err[0] and all(n in err[0] for n in Extras.names())


def test_the_json_records_the_predictor_and_the_checkpoint(setup, tmp_path):
    root, _ = setup
    out = tmp_path / "semi.json"
    E.main(["--data", str(root / "data"), "--checkpoint", str(root / "tiny.pt"), "--protocol", "semi",
            "--prompts", "mask", "--max-objects", "1", "--extras", "memory_non_overlap",
            "--json", str(out)])
    res = json.loads(out.read_text())
    assert res["extras"] == ["memory_non_overlap"]
    assert res["predictor"]["non_overlap"] is True and res["predictor"]["extras"]["memory_non_overlap"] is True
    assert res["checkpoint_sha256"] == hashlib.sha256((root / "tiny.pt").read_bytes()).hexdigest()
    assert res["lidar_scope"] == "sensor" and res["num_sequences"] == 1 and res["num_objects"] == 1
    assert {r["variant"] for r in res["rows"]} == {"sam4d"} and all(KEYS <= set(r) for r in res["rows"])


def test_the_shipped_checkpoint_is_hashed_when_none_is_given():
    from sam4d_lite.predictor import DEFAULT_CHECKPOINT

    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip("no shipped checkpoint in this checkout")
    assert E.checkpoint_sha256(None) == hashlib.sha256(DEFAULT_CHECKPOINT.read_bytes()).hexdigest()


def test_data_takes_a_folder_or_a_split_name(tmp_path, monkeypatch):
    """--data NAME generates the split NAME (its first seeds); a folder of that name, where one
    exists, is read instead; anything else is a one-line error naming the splits."""
    from data_synth.splits import get_split

    gen = E.load_sequences("dev", frames=1, max_sequences=1, progress=False)
    want = generate_sequence(SceneConfig.from_preset(get_split("dev").preset, seed=get_split("dev").seeds[0], num_frames=1))
    assert len(gen) == 1 and gen[0].num_frames == 1
    np.testing.assert_array_equal(gen[0].frames[0].points, want.frames[0].points)
    save_sequence(generate_sequence(SceneConfig(seed=5, num_frames=1, image_width=32, image_height=24)), tmp_path / "dev")
    monkeypatch.chdir(tmp_path)
    got = E.load_sequences("dev", frames=1, max_sequences=None, progress=False)
    assert len(got) == 1 and got[0].cameras["FRONT"].width == 32, "an existing folder wins over the split's name"
    with pytest.raises(ValueError, match="no such folder, and not a split .*test"):
        E.load_sequences(str(tmp_path / "nowhere"), frames=1, max_sequences=None)
