"""Fixtures shared by the training tests (test_train.py, test_kill.py)."""

import pytest

from data_synth import SceneConfig, generate_sequence, save_sequence


@pytest.fixture(scope="session")
def seq_dir(tmp_path_factory):
    """A 5-frame sequence folder small enough to train the tiny model on in seconds."""
    d = tmp_path_factory.mktemp("train_data") / "seq"
    save_sequence(generate_sequence(SceneConfig(seed=1000, num_frames=5, image_width=96, image_height=64,
                                                lidar_columns=256)), d)
    return d
