"""``SceneConfig``: every knob of the generator, with its defaults and the named presets.

A config plus its ``seed`` fully determines a sequence: same config, byte-identical files.
Presets (``PRESETS``) are plain dicts of overrides; ``SceneConfig.from_preset`` applies one:

- ``default``: a Waymo-like rig (``waymo64`` LiDAR, 256x256 cameras, 50 deg FOV), 2-4 lanes,
  low to mid-rise buildings in a cool concrete/brick palette.
- ``nuscenes-like``: another domain for zero-shot experiments: ``hdl32`` LiDAR at 1.84 m,
  320x180 cameras with a wider FOV and other mounts, narrower 2-3 lane streets, narrower
  sidewalks, taller buildings in a warm sandstone palette, lower sun.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from .sensors import BEAM_MODELS, CAMERA_RIGS
from .sequence import CAMERA_NAMES

STYLES = ("default", "nuscenes-like")
MIN_STREET_LENGTH_M = 120.0


@dataclass(kw_only=True)
class SceneConfig:
    """Configuration of one synthetic sequence.

    Arguments:
      seed: the street, its agents, colours and sensor noise all follow from it.
      num_frames: frames to record, at ``frame_rate_hz``.
      frame_rate_hz: sensor rate (10 Hz like Waymo and nuScenes key frames).
      cameras: camera names from ``FRONT, FRONT_LEFT, FRONT_RIGHT, SIDE_LEFT, SIDE_RIGHT``.
      camera_rig: mounts and FOVs, a key of ``sensors.CAMERA_RIGS`` ("waymo" or "nuscenes").
      image_width, image_height: pixels, the same for every camera.
      lidar: beam model, a key of ``sensors.BEAM_MODELS`` ("waymo64", "hdl64", "hdl32").
      lidar_columns: azimuth samples per revolution (1024 keeps the downstream model cheap).
      lidar_height_m: sensor height above the ground; the LiDAR (= ego) frame's origin.
      lidar_range_noise_m: std of the Gaussian noise added to each range.
      lidar_drop_prob: probability that a return is dropped at random.
      street_length_m: length of the built-up street (>= 120 m); it grows with long sequences
        so that the ego never runs out of street.
      lanes: (min, max) number of travel lanes, drawn per seed; both directions are present.
      lane_width_m, sidewalk_width_m: cross-section of the street.
      building_height_m: (min, max) building height.
      style: colour palette / city look, one of ``STYLES``.
      ego_speed_mps: ego speed along the street; it weaves gently inside its lane.
      moving_cars_per_100m, parked_cars_per_100m, pedestrians_per_100m, cyclists_per_100m,
      cones_per_100m: agent densities along the street.
      crossing_fraction: share of pedestrians that cross the road on a crosswalk.
      sun_azimuth_deg, sun_elevation_deg: sun direction for shading (world frame, azimuth from +x).
    """

    seed: int = 0
    num_frames: int = 20
    frame_rate_hz: float = 10.0
    cameras: tuple[str, ...] = ("FRONT",)
    camera_rig: str = "waymo"
    image_width: int = 256
    image_height: int = 256
    lidar: str = "waymo64"
    lidar_columns: int = 1024
    lidar_height_m: float = 2.0
    lidar_range_noise_m: float = 0.02
    lidar_drop_prob: float = 0.03
    street_length_m: float = 160.0
    lanes: tuple[int, int] = (2, 4)
    lane_width_m: float = 3.5
    sidewalk_width_m: float = 4.0
    building_height_m: tuple[float, float] = (6.0, 24.0)
    style: str = "default"
    ego_speed_mps: float = 8.0
    moving_cars_per_100m: float = 8.0
    parked_cars_per_100m: float = 7.0
    pedestrians_per_100m: float = 10.0
    cyclists_per_100m: float = 2.0
    cones_per_100m: float = 3.0
    crossing_fraction: float = 0.25
    sun_azimuth_deg: float = 35.0
    sun_elevation_deg: float = 50.0

    @classmethod
    def from_preset(cls, name: str = "default", **overrides) -> SceneConfig:
        """The config of preset ``name`` with ``overrides`` applied (e.g. ``seed=3``)."""
        if name not in PRESETS:
            raise ValueError(f"preset: unknown preset {name!r}; choose from {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})

    def replace(self, **changes) -> SceneConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """JSON-native dict (lists for tuples), as stored in ``Sequence.extra["config"]``."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> SceneConfig:
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(d) - set(fields)
        if unknown:
            raise ValueError(f"config: unknown fields {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    @property
    def duration_s(self) -> float:
        return self.num_frames / self.frame_rate_hz

    def validate(self) -> SceneConfig:
        """Raise ``ValueError`` naming the field for any bad value; return self."""

        def bad(field: str, why: str):
            raise ValueError(f"SceneConfig.{field}: {why} (got {getattr(self, field)!r})")

        if not isinstance(self.seed, int) or self.seed < 0:
            bad("seed", "must be a non-negative int")
        if not isinstance(self.num_frames, int) or self.num_frames <= 0:
            bad("num_frames", "must be a positive int")
        if not self.frame_rate_hz > 0:
            bad("frame_rate_hz", "must be > 0")
        if isinstance(self.cameras, str) or len(self.cameras) == 0:
            bad("cameras", "must be a non-empty tuple of camera names")
        for c in self.cameras:
            if c not in CAMERA_NAMES:
                bad("cameras", f"unknown camera {c!r}; choose from {list(CAMERA_NAMES)}")
        if len(set(self.cameras)) != len(self.cameras):
            bad("cameras", "has duplicates")
        if self.camera_rig not in CAMERA_RIGS:
            bad("camera_rig", f"unknown rig; choose from {sorted(CAMERA_RIGS)}")
        for f in ("image_width", "image_height"):
            v = getattr(self, f)
            if not isinstance(v, int) or not 0 < v <= 4096:
                bad(f, "must be an int in 1..4096")
        if self.lidar not in BEAM_MODELS:
            bad("lidar", f"unknown beam model; choose from {sorted(BEAM_MODELS)}")
        if not isinstance(self.lidar_columns, int) or not 16 <= self.lidar_columns <= 8192:
            bad("lidar_columns", "must be an int in 16..8192")
        if not 0.5 <= self.lidar_height_m <= 4.0:
            bad("lidar_height_m", "must be in 0.5..4 m (above the ego's roof)")
        if not self.lidar_range_noise_m >= 0:
            bad("lidar_range_noise_m", "must be >= 0")
        if not 0 <= self.lidar_drop_prob < 1:
            bad("lidar_drop_prob", "must be in [0, 1)")
        if not self.street_length_m >= MIN_STREET_LENGTH_M:
            bad("street_length_m", f"must be >= {MIN_STREET_LENGTH_M:g} m")
        lo, hi = self.lanes
        if not (isinstance(lo, int) and isinstance(hi, int) and 2 <= lo <= hi <= 6):
            bad("lanes", "must be (min, max) ints with 2 <= min <= max <= 6")
        if not 2.5 <= self.lane_width_m <= 5:
            bad("lane_width_m", "must be in 2.5..5 m")
        if not 2 <= self.sidewalk_width_m <= 8:
            bad("sidewalk_width_m", "must be in 2..8 m")
        hlo, hhi = self.building_height_m
        if not 3 <= hlo <= hhi <= 150:
            bad("building_height_m", "must be (min, max) with 3 <= min <= max <= 150")
        if self.style not in STYLES:
            bad("style", f"unknown style; choose from {list(STYLES)}")
        if not 0 <= self.ego_speed_mps <= 30:
            bad("ego_speed_mps", "must be in 0..30 m/s")
        for f in ("moving_cars_per_100m", "parked_cars_per_100m", "pedestrians_per_100m",
                  "cyclists_per_100m", "cones_per_100m"):
            if not 0 <= getattr(self, f) <= 50:
                bad(f, "must be in 0..50")
        if not 0 <= self.crossing_fraction <= 1:
            bad("crossing_fraction", "must be in [0, 1]")
        if not 5 <= self.sun_elevation_deg <= 90:
            bad("sun_elevation_deg", "must be in 5..90")
        return self


PRESETS: dict[str, dict] = {
    "default": {},
    "nuscenes-like": dict(
        camera_rig="nuscenes",
        image_width=320,
        image_height=180,
        lidar="hdl32",
        lidar_height_m=1.84,
        lanes=(2, 3),
        lane_width_m=3.2,
        sidewalk_width_m=3.0,
        building_height_m=(12.0, 40.0),
        style="nuscenes-like",
        ego_speed_mps=6.0,
        pedestrians_per_100m=14.0,
        cyclists_per_100m=3.0,
        sun_azimuth_deg=120.0,
        sun_elevation_deg=30.0,
    ),
}
