"""The evaluation command end to end on a tiny sequence with a tiny untrained checkpoint: the
protocols run and write the fixed JSON keys; object selection and SAM2+Project by their definitions."""

import json

import numpy as np
import pytest
import torch

from data_synth import SceneConfig, generate_sequence, save_sequence
from sam4d_lite import evaluate as E
from sam4d_lite.checkpoint import save_model
from sam4d_lite.model import SAM4DLite
from sam4d_lite.predictor import LIDAR_SUPPORT, SAM4DPredictor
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


@pytest.mark.parametrize("protocol, extra", [("semi", ["--prompts", "1-click", "box", "mask"]),
                                             ("cross-modal", ["--prompts", "1-click", "3-click"]),
                                             ("offline", ["--max-prompted", "2"]),
                                             ("online", ["--max-prompted", "2"])])
def test_protocols_write_the_fixed_json(setup, protocol, extra, capsys):
    root, _ = setup
    out = root / f"{protocol}.json"
    E.main(["--data", str(root / "data"), "--checkpoint", str(root / "tiny.pt"), "--protocol", protocol,
            "--max-objects", "2", "--min-pixels", "20", "--min-points", "5", "--json", str(out), "--quiet", *extra])
    res = json.loads(out.read_text())
    assert res["rows"] and all(KEYS <= set(r) for r in res["rows"])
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


def test_all_writes_every_table_and_the_findings(setup, tmp_path):
    """--all with every ablation model given (tiny, untrained): each paper table gets a section,
    RESULTS.md lists them with the figure, and every finding is checked (True/False), none left
    unmeasured."""
    root, _ = setup
    ckpts = {}
    for name, kw in {"camera-only": dict(modalities=("img",)), "lidar-only": dict(modalities=("pts",)),
                     "nuscenes": {}, "low-res": dict(image_size=48)}.items():
        torch.manual_seed(1)
        ckpts[name] = tmp_path / f"{name}.pt"
        save_model(ckpts[name], SAM4DLite(tiny_config(**kw)))
    args = ["--all", "--data", str(root / "data"), "--data-nuscenes", str(root / "data"), "--checkpoint",
            str(root / "tiny.pt"), "--max-objects", "2", "--min-pixels", "20", "--min-points", "5",
            "--max-prompted", "2", "--results-dir", str(tmp_path / "docs"), "--quiet"]
    for name, path in ckpts.items():
        args += [f"--checkpoint-{name}", str(path)]
    assert E.main(args) == 0
    md = (tmp_path / "docs" / "RESULTS.md").read_text()
    for table in ("Table 1", "Table 2", "Table 3", "Table 4", "Table 5", "Table 6", "Fig. 6"):
        assert f"## {table}" in md
    assert (tmp_path / "docs" / "fig6_interactive.png").stat().st_size > 1000
    res = json.loads((tmp_path / "docs" / "results.json").read_text())
    variants = {r["variant"] for r in res["sections"]["modality"]["rows"]}
    assert variants == {"sam4d", "camera-only", "lidar-only", "sam2-project"}
    assert len(res["sections"]["generalization"]["rows"]) == 2 and len(res["sections"]["resolution"]["rows"]) == 2
    assert all(f["holds"] in (True, False) for f in res["findings"]), res["findings"]
    assert len(res["findings"]) >= 10


@pytest.mark.parametrize("mode", ["offline", "online"])
def test_interactive_objects_together_score_as_one_at_a_time(setup, mode):
    """run_interactive tracks a sequence's objects together; each object's figures must be those of
    running it alone (mIoU is a mean over objects, so the mean of the single runs) when objects do
    not interact (``non_overlap=False``)."""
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
    assert any(r["image_miou"] or r["lidar_miou"] for r in together), "all-zero scores would make this vacuous"


def test_the_cli_hands_its_predictor_rules_on(setup, monkeypatch):
    root, _ = setup
    seen = []
    build = E.build_predictor

    def spy(*args, **kwargs):
        seen.append(kwargs)
        return build(*args, **kwargs)

    monkeypatch.setattr(E, "build_predictor", spy)
    common = ["--data", str(root / "data"), "--checkpoint", str(root / "tiny.pt"), "--protocol", "semi",
              "--prompts", "1-click", "--max-objects", "1", "--min-pixels", "20", "--min-points", "5", "--quiet"]
    made = []
    monkeypatch.setattr(E, "build_predictor", lambda *a, **k: made.append(spy(*a, **k)) or made[-1])
    E.main([*common, "--carry-blend", "img=0.5", "pts=0", "--non-overlap", "output", "--lidar-support", "0",
            "--carry-warp", "still", "--no-still-geometry", "--no-cluster-bound", "--no-cluster-fill",
            "--image-window"])
    E.main([*common, "--carry-blend"])
    E.main(common)
    assert seen[0]["carry_blend"] == {"img": 0.5, "pts": 0.0} and seen[0]["non_overlap"] == "output"
    assert seen[0]["lidar_support"] == 0 and not seen[0]["still_geometry"] and seen[2]["still_geometry"]
    assert not seen[0]["cluster_bound"] and seen[2]["cluster_bound"] and made[2].cluster_bound
    assert not seen[0]["cluster_fill"] and seen[2]["cluster_fill"] and made[2].cluster_fill
    assert seen[0]["image_window"] and made[0].image_window and not made[2].image_window
    assert made[0].model.config.carry_warp == "still" and made[2].model.config.carry_warp == "flow"
    assert seen[1]["carry_blend"] == {}  # the decoder's logits alone
    assert seen[2]["carry_blend"] is None and seen[2]["non_overlap"] == "track"  # the predictor's defaults
    assert seen[2]["lidar_support"] == LIDAR_SUPPORT
    with pytest.raises(SystemExit):
        E.main([*common, "--carry-blend", "img"])
