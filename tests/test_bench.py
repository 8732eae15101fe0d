"""bench/decoder_diagnostics.py and bench/fingerprint.py on one sequence: their numbers obey their
definitions; train_step's forecast; the machine the benchmarks record."""

import importlib.util
from pathlib import Path


def _bench_module(name: str):
    path = Path(__file__).resolve().parents[1] / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_decoder_diagnostics_by_definition(capsys):
    mod = _bench_module("decoder_diagnostics")
    res = mod.main(["--sequences", "1", "--passes", "1"])
    c = res["stride4_ceiling"]
    assert 0 < c["stride_4"]["mean_iou"] < c["stride_2"]["mean_iou"] <= 1  # finer output, higher ceiling
    assert c["stride_4"]["mean_iou_under_300_px"] <= c["stride_4"]["mean_iou"]  # small objects suffer most
    r = res["redecode"]
    assert r["objects"] > 0 and len(r["image_iou_per_pass"]) == 2
    assert r["lidar_iou_per_pass"][0] == 1.0  # pass 0 is the truth itself (per point: no resampling)
    assert 0 < r["image_iou_per_pass"][0] < 1  # the truth at stride 4, upsampled
    mem = res["memory_only"]
    assert mem["objects"] > 0 and set(mem) == {"objects", "frame", "bank", "empty", "own"}
    for key in ("bank", "empty", "own"):
        assert all(0 <= v <= 1 for v in mem[key].values()), mem[key]
    assert '"stride4_ceiling"' in capsys.readouterr().out


def test_train_step_forecasts_the_recipe_from_its_step_times(capsys):
    mod = _bench_module("train_step")
    res = mod.main(["--steps", "1", "--sequences", "1", "--decode-points", "0.5", "--no-recompute-heads",
                    "--stage-steps", "300", "220", "100"])
    for name, steps in zip(mod.STAGES, (300, 220, 100)):
        r = res[name]
        assert r["sec_per_step"] > 0 and r["recipe_steps"] == steps
        # Both figures are rounded (seconds to 3 places, minutes to 1), so they agree within
        # half a unit of each rounding: 0.05 min plus 0.0005 s times the steps.
        slack = 0.05 + 0.0005 * steps / 60 + 1e-9
        assert abs(r["stage_minutes"] - r["sec_per_step"] * steps / 60) <= slack
    assert abs(res["recipe_minutes"] - sum(res[f"stage{k}"]["stage_minutes"] for k in (1, 2, 3))) <= 0.015
    assert res["peak_rss_mb"] > 0 and '"recipe_minutes"' in capsys.readouterr().out


def test_machine_info_says_what_a_timing_ran_on():
    import json
    import os

    from sam4d_lite.utils import machine_info

    info = machine_info()
    assert info["cpu_count"] == os.cpu_count() and info["cpu"] and info["torch"].startswith("2.")
    assert info["torch_threads"] >= 1
    json.dumps(info)  # goes into the benchmarks' JSON as is


def test_fingerprint_hashes_each_stage_and_tells_rounding_from_results(capsys):
    import numpy as np
    import torch

    mod = _bench_module("fingerprint")
    x = np.array([0.25, -2.5], np.float32)
    d = mod.digest([x, torch.tensor([1, 2])])
    assert d["abs_sum"] == 5.75 and d["count"] == 4 and len(d["sha"]) == 16  # |0.25| + |-2.5| + 1 + 2
    assert mod.digest([torch.from_numpy(x)]) == mod.digest([x])  # a tensor hashes as its array
    # The last bit changes the hash and not the 7-digit sum: rounding is told apart from a result.
    y = np.nextafter(x, np.float32(1))
    assert mod.digest([y])["sha"] != mod.digest([x])["sha"] and mod.digest([y])["abs_sum"] == 2.75
    assert mod.digest([x.reshape(2, 1)])["sha"] != mod.digest([x])["sha"]  # the shape counts
    res = mod.main(["--frames", "3"])
    assert set(res) >= {"data", "encoders", "tracking", "packages", "machine"} and "flow" not in res
    assert set(res["data"]) == {"images", "depths", "instance_maps", "points", "point_labels", "poses"}
    assert res["data"]["images"]["count"] == 3 * 256 * 256 * 3  # three frames of the 256 px FRONT camera
    assert res["tracking"]["objects"] > 0 and 0 < res["tracking"]["mean_iou"] <= 1
    assert '"tracking"' in capsys.readouterr().out


def test_long_sequence_reads_memory_at_its_marks(capsys):
    """The 1,000-frame memory bench, at 12 frames looped from 3 (the shipped checkpoint)."""
    mod = _bench_module("long_sequence")
    res = mod.main(["--frames", "12", "--base-frames", "3"])
    assert [r["frame"] for r in res["marks"]] == [12]
    assert res["marks"][0]["rss_mb"] > 0 and res["marks"][0]["peak_rss_mb"] >= res["marks"][0]["rss_mb"]
    assert '"peak_growth"' in capsys.readouterr().out
