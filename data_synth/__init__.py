"""data_synth: procedural driving scenes with camera, LiDAR, ego poses and true labels.

    from data_synth import SceneConfig, generate_sequence, save_sequence, load_sequence
    seq = generate_sequence(SceneConfig(seed=3, num_frames=10, cameras=CAMERA_NAMES))
    save_sequence(seq, "out/seq3"); assert load_sequence("out/seq3") == seq

CLI: ``python -m data_synth generate|view|snapshot --help``.
"""

from . import classes, splits  # noqa: F401
from .classes import CLASS_IDS, CLASSES, MOVABLE_CLASS_IDS, THING_CLASS_IDS  # noqa: F401
from .config import PRESETS, SceneConfig  # noqa: F401
from .generate import SceneBuilder, generate_sequence  # noqa: F401
from .io import load_sequence, save_sequence  # noqa: F401
from .sensors import BEAM_MODELS, CAMERA_RIGS  # noqa: F401
from .sequence import (  # noqa: F401
    CAMERA_NAMES,
    FORMAT_NAME,
    FORMAT_VERSION,
    CameraInfo,
    ClassInfo,
    Frame,
    InstanceInfo,
    LidarInfo,
    Sequence,
    sequences_equal,
)
from .splits import SPLITS, get_split, split_configs, split_seeds  # noqa: F401
