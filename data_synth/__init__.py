"""data_synth: procedural driving scenes with camera, LiDAR, ego poses and true labels."""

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
)
