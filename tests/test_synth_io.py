"""Config, presets, splits, save/load, determinism, atomic writes, bad input and the CLI."""

import json
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest

import data_synth as ds
from data_synth.__main__ import main as cli_main


def tiny(**kw):
    base = dict(seed=3, num_frames=2, image_width=64, image_height=48, lidar_columns=256)
    return ds.SceneConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def seq():
    return ds.generate_sequence(tiny(cameras=("FRONT", "SIDE_RIGHT")))


def files_bytes(folder):
    return {p.name: p.read_bytes() for p in sorted(Path(folder).iterdir())}


def test_round_trip_is_equal(seq, tmp_path):
    ds.save_sequence(seq, tmp_path / "s")
    back = ds.load_sequence(tmp_path / "s")
    assert back == seq and ds.sequences_equal(back, seq)
    assert back.extra["config"]["seed"] == 3
    # The folder is readable with numpy and json alone, with the names of DESIGN.md.
    meta = json.loads((tmp_path / "s" / "meta.json").read_text())
    assert meta["format"] == "sam4d-lite-sequence" and meta["version"] == 1 and meta["num_frames"] == 2
    assert set(meta["cameras"]) == {"FRONT", "SIDE_RIGHT"} and meta["classes"][0] == {"id": 0, "name": "unlabeled"}
    z = np.load(tmp_path / "s" / "frame_0001.npz")
    assert z["lidar_to_world"].dtype == np.float64 and z["points"].dtype == np.float32
    assert z["image_FRONT"].shape == (48, 64, 3) and z["depth_SIDE_RIGHT"].dtype == np.float32
    assert z["instance_FRONT"].dtype == np.int32 and z["boxes"].shape[1] == 9


def test_same_seed_gives_byte_identical_files(seq, tmp_path):
    ds.save_sequence(seq, tmp_path / "a")
    ds.save_sequence(ds.generate_sequence(tiny(cameras=("FRONT", "SIDE_RIGHT"))), tmp_path / "b")
    assert files_bytes(tmp_path / "a") == files_bytes(tmp_path / "b")


def test_different_seeds_give_different_streets(seq):
    other = ds.generate_sequence(tiny(seed=4, cameras=("FRONT", "SIDE_RIGHT")))
    assert other.extra["street"] != seq.extra["street"]
    assert not np.array_equal(other.frames[0].images["FRONT"], seq.frames[0].images["FRONT"])
    assert len(other.frames[0].points) != len(seq.frames[0].points) or not np.array_equal(
        other.frames[0].points, seq.frames[0].points)


def test_scene_content():
    for seed in range(3):
        b = ds.SceneBuilder(tiny(seed=seed, num_frames=1))
        s = b.street
        assert s.x_max - s.x_min >= 120 and 2 <= s.num_lanes <= 4
        assert {1, -1} <= set(s.lane_dir.tolist())
        classes = {i.class_id for i in b.instances}
        for name in ("road", "lane_marking", "sidewalk", "curb", "building", "vegetation", "pole", "car",
                     "pedestrian", "cyclist"):
            assert ds.CLASS_IDS[name] in classes, (seed, name)
        cars = [a for a in b.actors if a.class_id == ds.CLASS_IDS["car"] and a.dynamic]
        assert {np.sign(a.trajectory.velocity[0]) for a in cars} == {1.0, -1.0}  # both directions
        assert len({abs(a.trajectory.velocity[0]) for a in cars}) >= 2  # varied speeds
        assert any(a.class_id == ds.CLASS_IDS["car"] and not a.dynamic for a in b.actors)  # parked
        assert sum(1 for i in b.instances if i.class_id == ds.CLASS_IDS["road"]) == 1
    crossing = sum(a.name == "crossing pedestrian" for seed in range(3)
                   for a in ds.SceneBuilder(tiny(seed=seed)).actors)
    assert crossing > 0


def test_class_table():
    assert ds.CLASSES[0].id == 0 and ds.CLASSES[0].name == "unlabeled"
    assert [c.id for c in ds.CLASSES] == list(range(len(ds.CLASSES)))
    names = {ds.classes.CLASS_NAMES[i] for i in ds.MOVABLE_CLASS_IDS}
    assert names == {"car", "pedestrian", "cyclist", "traffic_cone"}


def test_presets_and_sensors():
    nu = ds.SceneConfig.from_preset("nuscenes-like", seed=1, num_frames=1, cameras=ds.CAMERA_NAMES)
    b = ds.SceneBuilder(nu)
    assert b.lidar.name == "hdl32" and b.lidar.channels == 32
    assert (b.cameras["FRONT"].width, b.cameras["FRONT"].height) == (320, 180)
    assert b.street.num_lanes in (2, 3)
    for name, m in ds.BEAM_MODELS.items():
        assert m.channels in (32, 64)
    for cam in b.cameras.values():  # extrinsics are rigid, cameras right-handed (x right, y down, z fwd)
        R = cam.camera_to_lidar[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        assert R[2, 1] < -0.9  # camera y (down) points down in the LiDAR frame


def test_splits_are_fixed_and_disjoint():
    all_seeds = [s for sp in ds.SPLITS.values() for s in sp.seeds]
    assert len(all_seeds) == len(set(all_seeds))
    assert ds.split_seeds("val")[:2] == (2000, 2001)
    cfgs = ds.split_configs("test-nuscenes", num_frames=1)
    assert cfgs[0].lidar == "hdl32" and cfgs[0].seed == 4000
    with pytest.raises(ValueError, match="split"):
        ds.get_split("nope")


@pytest.mark.parametrize("field,value", [
    ("cameras", ("FRONT", "REAR")), ("lidar", "vlp16"), ("num_frames", 0), ("num_frames", -1),
    ("image_width", 0), ("image_height", 0), ("lidar_columns", 0), ("street_length_m", 50.0),
])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ds.generate_sequence(tiny(**{field: value}))


def test_bad_folders(seq, tmp_path):
    folder = tmp_path / "s"
    ds.save_sequence(seq, folder)
    meta = json.loads((folder / "meta.json").read_text())
    (folder / "meta.json").write_text(json.dumps({**meta, "version": 2}))
    with pytest.raises(ValueError, match="version"):
        ds.load_sequence(folder)
    (folder / "meta.json").write_text(json.dumps({**meta, "format": "kitti"}))
    with pytest.raises(ValueError, match="format"):
        ds.load_sequence(folder)
    (folder / "meta.json").write_text(json.dumps(meta))
    data = (folder / "frame_0001.npz").read_bytes()
    (folder / "frame_0001.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="frame_0001.npz"):
        ds.load_sequence(folder)
    with pytest.raises(ValueError, match="meta.json"):
        ds.load_sequence(tmp_path / "empty")


def test_interrupted_write_leaves_no_partial_frame(seq, tmp_path, monkeypatch):
    folder = tmp_path / "s"
    ds.save_sequence(seq, folder)
    before = files_bytes(folder)
    calls = {"n": 0}
    real = np.lib.format.write_array

    def dying(*a, **k):  # the process "dies" half-way through the second frame file
        calls["n"] += 1
        if calls["n"] == 16:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(np.lib.format, "write_array", dying)
    changed = ds.generate_sequence(tiny(seed=9, cameras=("FRONT", "SIDE_RIGHT")))
    with pytest.raises(KeyboardInterrupt):
        ds.save_sequence(changed, folder)
    after = files_bytes(folder)
    # no temp files left, no new names; meta.json went first, so the half-rewritten folder is no
    # sequence (never a mix of two sequences that a reader would take for one)
    assert set(after) == set(before) - {"meta.json"}
    assert after["frame_0001.npz"] == before["frame_0001.npz"]  # the old frame is intact
    with pytest.raises(ValueError, match="no meta.json"):
        ds.load_sequence(folder)
    for name in after:  # every file under a final name is complete
        if name.endswith(".npz"):
            zipfile.ZipFile(folder / name).testzip()
    # A fresh folder interrupted the same way has no frame 1 and no meta.json.
    calls["n"] = 0
    with pytest.raises(KeyboardInterrupt):
        ds.save_sequence(changed, tmp_path / "fresh")
    assert sorted(os.listdir(tmp_path / "fresh")) == ["frame_0000.npz"]


def test_cli_generate_shards_and_view(tmp_path):
    out = tmp_path / "many"
    args = ["generate", "--seeds", "1-4", "--frames", "1", "--out", str(out), "--size", "32x24", "--quiet"]
    assert cli_main(args + ["--shard", "1/2"]) == 0
    assert sorted(os.listdir(out)) == ["seed_0002", "seed_0004"]
    assert cli_main(args + ["--shard", "0/2"]) == 0
    assert sorted(os.listdir(out)) == [f"seed_000{i}" for i in range(1, 5)]
    s = ds.load_sequence(out / "seed_0003")
    assert s.num_frames == 1 and s.extra["config"]["seed"] == 3
    assert cli_main(["generate", "--seed", "1", "--frames", "0", "--out", str(tmp_path / "x")]) == 2
    rrd = tmp_path / "v.rrd"
    assert cli_main(["view", str(out / "seed_0001"), "--save", str(rrd)]) == 0
    assert rrd.stat().st_size > 1000
