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
