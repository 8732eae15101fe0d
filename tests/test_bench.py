"""bench/decoder_diagnostics.py on one sequence: its numbers obey their definitions."""

import importlib.util
from pathlib import Path


def test_decoder_diagnostics_by_definition(capsys):
    path = Path(__file__).resolve().parents[1] / "bench" / "decoder_diagnostics.py"
    spec = importlib.util.spec_from_file_location("decoder_diagnostics", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.main(["--sequences", "1", "--passes", "1"])
    c = res["stride4_ceiling"]
    assert 0 < c["stride_4"]["mean_iou"] < c["stride_2"]["mean_iou"] <= 1  # finer output, higher ceiling
    assert c["stride_4"]["mean_iou_under_300_px"] <= c["stride_4"]["mean_iou"]  # small objects suffer most
    r = res["redecode"]
    assert r["objects"] > 0 and len(r["image_iou_per_pass"]) == 2
    assert r["lidar_iou_per_pass"][0] == 1.0  # pass 0 is the truth itself (per point: no resampling)
    assert 0 < r["image_iou_per_pass"][0] < 1  # the truth at stride 4, upsampled
    assert '"stride4_ceiling"' in capsys.readouterr().out
