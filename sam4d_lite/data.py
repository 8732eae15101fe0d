"""Training clips from camera + LiDAR sequences, with true or pseudo labels (paper supp. A.2).

A ``Clip`` is what one training step of ``train.py`` consumes: ``clip_len`` consecutive frames
(8 in the paper) of one sequence, up to ``max_objects`` target objects, and for every frame the
model's input (``FrameInput``) with each object's ground truth in both modalities.

Target selection (supp. A.2). The data comes from 4D reconstruction, so an object need not be in
both modalities. Each object slot is filled with an object present in both the camera and the
LiDAR with probability 0.5, in the camera only with 0.25 and in the LiDAR only with 0.25
(at least ``min_pixels`` pixels / ``min_points`` points, judged on the clip's first frame, so that
the object can be prompted there); when a category has no candidate left, the
probabilities are renormalised over the categories that have one. Within a category a "thing"
(car, pedestrian, cyclist, cone, pole) is preferred with probability ``things_prob``, otherwise a
stuff instance (a building, a tree, a sidewalk); when the preferred kind is missing the other is
taken. Instances covering more than ``max_coverage`` (60%) of the first frame's image or points
are never targets: in a street scene that is the road, a mask too easy to teach anything and large
enough to swamp the losses (the paper likewise leaves out instances near the ground, supp. C.1).
With ``labels="pseudo"`` (the data engine's output, supp. B) only masklets with
``score >= min_score`` and ``volume >= min_volume`` are targets: the paper trains on volume > 10
and score > 0.3 (supp. C.1). Per frame, a modality in which an object has fewer than
``visible_pixels`` / ``visible_points`` is marked not present: no mask supervision, object score
target 0. These are lower than the prompting thresholds on purpose: evaluation scores every frame
an object has a pixel in, and a model taught that a 60-pixel car is "absent" (as it was when one
threshold served both) never picks that car up when it comes closer.

Augmentations (supp. A.2, Table A1: image hflip and colour jitter; LiDAR rotation about z by up
to 45 degrees, hflip and vflip) are drawn once per clip and keep every geometric relation exact.
One orthogonal 3x3 matrix ``A`` acts on the LiDAR frame, a rotation about z optionally composed
with a reflection y -> -y (hflip) and/or x -> -x (vflip)::

    points'          = A p                      (boxes: centres by A, headings by A)
    lidar_to_world'  = M L M^-1,  M = [[A, 0], [0, 1]]
    camera_to_lidar' = M C G,     G = diag(-1, 1, 1, 1) if det(A) < 0, else identity

The world is transformed with the LiDAR frame, so every pose stays a proper rigid transform and
relative poses are conjugated, ``inv(L_t') L_s' = M inv(L_t) L_s M^-1``. The camera moves rigidly
with the LiDAR, so a rotation leaves the image unchanged. A reflection (det(A) < 0) would make the
camera left-handed; ``G`` mirrors its x axis back, and in camera coordinates the net effect is
``x_c -> -x_c``: the mirrored world is exactly the horizontally flipped image. So the image and
its instance map are flipped and the principal point moves to ``cx' = (W - 1) - cx``: this kit
puts pixel centres at integer coordinates (the generator casts its rays through u = 0..W-1 with
cx = (W-1)/2), so column j goes to column W-1-j. ``fx`` is unchanged (a skew, if any, changes
sign). Colour jitter (brightness, contrast, saturation, in that order) touches the image only.
All randomness of a clip comes from the ``rng`` it is built with, in a fixed order, so a clip is
a pure function of the rng state.

Image masks are given at the model's resolution, S x S (``image_size``): a nearest resize of the
(augmented) instance map, sampling source pixel ``floor((i + 0.5) * H / S)``, the same as
``F.interpolate(mode="nearest-exact")``. ``min_pixels`` counts pixels at the camera's resolution.
"""

from __future__ import annotations

import json
import math
import os
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from data_synth.classes import THING_CLASS_IDS
from data_synth.io import load_frame, load_sequence
from data_synth.sequence import Frame, Sequence

from .modeling.frame import FrameInput

__all__ = ["CATEGORIES", "Augmentation", "Clip", "ClipDataset", "ClipFrame", "nearest_resize"]

#: The presence categories of supp. A.2, in the order the selection draws them.
CATEGORIES = ("both", "img", "pts")


# ------------------------------------------------------------------------------ augmentation


@dataclass(frozen=True, eq=False)  # eq on arrays is ambiguous: compare .A explicitly
class Augmentation:
    """One clip's augmentation: the LiDAR-frame map ``A`` and the colour jitter factors.

    ``A`` (3,3) is orthogonal (a rotation about z, possibly with reflections); see the module
    docstring for how poses, extrinsics, intrinsics, images and masks follow it. Factors of 1.0
    leave the colours unchanged.
    """

    A: np.ndarray = field(default_factory=lambda: np.eye(3))
    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0

    @classmethod
    def make(cls, *, yaw_deg: float = 0.0, flip_y: bool = False, flip_x: bool = False,
             brightness: float = 1.0, contrast: float = 1.0, saturation: float = 1.0) -> Augmentation:
        """``A = Rz(yaw) @ diag(-1 if flip_x, -1 if flip_y, 1)``: flip first, then rotate."""
        c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        F = np.diag([-1.0 if flip_x else 1.0, -1.0 if flip_y else 1.0, 1.0])
        return cls(Rz @ F, float(brightness), float(contrast), float(saturation))

    @classmethod
    def sample(cls, rng: np.random.Generator, *, max_rotation_deg: float = 45.0, flip_prob: float = 0.5,
               color_jitter: float = 0.3) -> Augmentation:
        """Table A1's LiDAR rotation-Z, hflip, vflip and colour jitter, drawn in a fixed order."""
        yaw = rng.uniform(-max_rotation_deg, max_rotation_deg)
        flip_y, flip_x = rng.random() < flip_prob, rng.random() < flip_prob
        b, c, s = rng.uniform(1.0 - color_jitter, 1.0 + color_jitter, size=3)
        return cls.make(yaw_deg=yaw, flip_y=flip_y, flip_x=flip_x, brightness=b, contrast=c, saturation=s)

    @property
    def mirrored(self) -> bool:
        """True when ``A`` is a reflection: the image is then flipped horizontally."""
        return bool(np.linalg.det(self.A) < 0)

    @property
    def M(self) -> np.ndarray:
        """``A`` as a 4x4 homogeneous transform."""
        M = np.eye(4)
        M[:3, :3] = self.A
        return M

    def points(self, xyz: np.ndarray) -> np.ndarray:
        """LiDAR-frame points (N,3) -> ``A p``, keeping the dtype."""
        return (np.asarray(xyz, np.float64) @ self.A.T).astype(np.asarray(xyz).dtype, copy=False)

    def pose(self, lidar_to_world: np.ndarray) -> np.ndarray:
        """``M L M^-1`` (M^-1 = M^T: A is orthogonal); a rigid L stays rigid."""
        M = self.M
        return M @ np.asarray(lidar_to_world, np.float64) @ M.T

    def camera(self, K: np.ndarray, camera_to_lidar: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
        """``(K', camera_to_lidar')``: ``M C G``, and for a reflection ``cx' = (W - 1) - cx``."""
        K2 = np.array(K, np.float64)
        C2 = self.M @ np.asarray(camera_to_lidar, np.float64)
        if self.mirrored:
            C2[:, 0] *= -1.0  # right-multiplying by G = diag(-1,1,1,1) negates the first column
            K2[0, 2] = (width - 1) - K2[0, 2]
            K2[0, 1] = -K2[0, 1]
        return K2, C2

    def boxes(self, boxes: np.ndarray) -> np.ndarray:
        """(M,9) rows (track, class, cx, cy, cz, l, w, h, yaw): centre by A, heading by A."""
        b = np.array(boxes, np.float32, copy=True)
        if len(b) == 0:
            return b
        b[:, 2:5] = b[:, 2:5] @ self.A.T.astype(np.float32)
        heading = np.stack([np.cos(b[:, 8]), np.sin(b[:, 8]), np.zeros(len(b), np.float32)], 1) @ self.A.T
        b[:, 8] = np.arctan2(heading[:, 1], heading[:, 0])
        return b

    def label_map(self, m: np.ndarray) -> np.ndarray:
        """An (H,W) map of ids follows the image flip, nothing else."""
        return np.ascontiguousarray(m[:, ::-1]) if self.mirrored else m

    def image(self, img: np.ndarray) -> np.ndarray:
        """(H,W,3) uint8: flip if mirrored, then brightness, contrast, saturation."""
        out = self.label_map(img)
        if (self.brightness, self.contrast, self.saturation) == (1.0, 1.0, 1.0):
            return out
        x = out.astype(np.float32) * self.brightness
        gray = x @ np.array([0.299, 0.587, 0.114], np.float32)
        x = gray.mean() + self.contrast * (x - gray.mean())
        gray = x @ np.array([0.299, 0.587, 0.114], np.float32)
        x = gray[..., None] + self.saturation * (x - gray[..., None])
        return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def nearest_resize(label_map: np.ndarray, size: int) -> np.ndarray:
    """(H,W) -> (size,size) by nearest sampling of pixel centres (``nearest-exact``), for ids."""
    H, W = label_map.shape
    rows = np.minimum(((np.arange(size) + 0.5) * H / size).astype(np.int64), H - 1)
    cols = np.minimum(((np.arange(size) + 0.5) * W / size).astype(np.int64), W - 1)
    return label_map[rows[:, None], cols[None, :]]


# ------------------------------------------------------------------------------ clips


@dataclass
class ClipFrame:
    """One frame of a clip, augmented; O objects in the order of ``Clip.obj_ids``.

    ``img_gt`` (O,S,S) and ``pts_gt`` (O,N) bool masks; ``img_present`` / ``pts_present`` (O,)
    bool: at least ``visible_pixels`` / ``visible_points`` in this frame (False = no mask
    supervision for that modality here). ``boxes`` (M,9) are the frame's 3D boxes in the augmented LiDAR frame.
    """

    input: FrameInput
    img_gt: torch.Tensor
    pts_gt: torch.Tensor
    img_present: torch.Tensor
    pts_present: torch.Tensor
    boxes: np.ndarray


@dataclass
class Clip:
    """``clip_len`` consecutive frames of ``sequence_name`` from frame ``start``, and the targets.

    ``categories[o]`` is the presence category ("both", "img", "pts") object o was drawn from on
    the first frame, ``class_ids[o]`` its semantic class (-1 if unknown).
    """

    frames: list[ClipFrame]
    obj_ids: list[int]
    sequence_name: str
    start: int
    categories: list[str]
    class_ids: list[int]
    augmentation: Augmentation


@dataclass
class _Source:
    """One entry of ``sequences``: what is known before the sequence itself is loaded."""

    name: str
    num_frames: int
    cameras: tuple[str, ...]
    sequence: Sequence | None = None
    path: Path | None = None
    kept_ids: frozenset[int] | None = None  # pseudo labels: the masklets that pass the filters


class ClipDataset:
    """Training clips of supp. A.2 from a list of sequences (in memory or folders on disk).

    ``sample(rng)`` draws a clip from anywhere; ``dataset[i]`` is the clip starting at the i-th
    (sequence, start frame) pair, built with ``np.random.default_rng((seed, i))`` so that a
    ``DataLoader`` or a DDP sampler can shard it (collate with ``collate_fn=lambda b: b``; set
    ``dataset.seed`` per epoch for fresh targets and augmentations). The rng is seeded with the
    pair ``(seed, i)``, not ``seed + i``, so that seed 1 does not replay seed 0 shifted by one.

    Arguments:
      sequences: ``Sequence`` objects, or paths of sequence folders (read a frame at a time with
        ``data_synth.io.load_frame`` when first used, the last ``cache_size`` frames kept).
      clip_len: consecutive frames per clip (stride 1); 8 in the paper.
      max_objects: most target objects per clip.
      image_size: S, the side of the model's square image and of ``img_gt``.
      camera: the camera to use (the paper trains on the front camera).
      min_pixels: pixels (at camera resolution) for an object to be a target in the image on the
        clip's first frame (and to be prompted there).
      min_points: LiDAR points for the same in the scan.
      visible_pixels, visible_points: per frame, the pixels / points from which an object counts as
        present (mask supervision, object-score target 1); default: ``min_pixels`` / ``min_points``.
      max_coverage: instances over this fraction of the first frame's image or points (the road)
        are never targets.
      augment: apply the augmentations of the module docstring.
      max_rotation_deg: LiDAR rotation about z is uniform in +-this.
      flip_prob: probability of each LiDAR flip (y -> -y and x -> -x).
      color_jitter: brightness, contrast and saturation factors are uniform in 1 +- this.
      labels: ``"truth"`` or ``"pseudo"``; pseudo needs masklets: ``masklets.json`` in the
        folder or ``Sequence.extra["masklets"]``, a list of {"id", "score", "volume", ...}.
      min_score: pseudo labels: masklets scoring below this are not targets.
      min_volume: pseudo labels: masklets with fewer voxels than this are not targets.
      things_prob: probability of preferring a thing class over stuff for each slot.
      exclude_classes: class names never used as targets. Default: the ground classes, which the
        paper leaves out of training and evaluation (supp. C.1), as ``evaluate.py`` does.
      category_probs: probabilities of the categories "both", "img", "pts".
      seed: base seed of ``__getitem__``.
      cache_size: frames read from sequence folders kept in memory. A clip reads only its own
        frames: reading a whole 40-frame sequence for one clip took 0.6 s, a quarter of a
        single-frame training step.
    """

    def __init__(self, sequences: list, *, clip_len: int = 8, max_objects: int = 6, image_size: int = 128,
                 camera: str = "FRONT", min_pixels: int = 20, min_points: int = 5, max_coverage: float = 0.6,
                 augment: bool = True, max_rotation_deg: float = 45.0, flip_prob: float = 0.5,
                 color_jitter: float = 0.3, labels: str = "truth", min_score: float = 0.3,
                 min_volume: float = 10.0, things_prob: float = 0.75,
                 exclude_classes: tuple[str, ...] = ("road", "lane_marking", "sidewalk", "curb", "terrain"),
                 category_probs: tuple[float, float, float] = (0.5, 0.25, 0.25), seed: int = 0,
                 cache_size: int = 32, visible_pixels: int | None = None, visible_points: int | None = None):
        visible_pixels = min_pixels if visible_pixels is None else visible_pixels
        visible_points = min_points if visible_points is None else visible_points
        for name, v, lo in (("clip_len", clip_len, 1), ("max_objects", max_objects, 1), ("image_size", image_size, 1),
                            ("min_pixels", min_pixels, 1), ("min_points", min_points, 1),
                            ("visible_pixels", visible_pixels, 1), ("visible_points", visible_points, 1),
                            ("cache_size", cache_size, 1)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"`{name}` must be an integer >= {lo}, got {v!r}")
        for name, v in (("things_prob", things_prob), ("flip_prob", flip_prob), ("max_coverage", max_coverage)):
            if not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"`{name}` must be in [0, 1], got {v!r}")
        if not 0.0 <= float(color_jitter) < 1.0:
            raise ValueError(f"`color_jitter` must be in [0, 1), got {color_jitter!r}")
        if labels not in ("truth", "pseudo"):
            raise ValueError(f"`labels` must be 'truth' or 'pseudo', got {labels!r}")
        probs = np.asarray(category_probs, np.float64)
        if probs.shape != (3,) or (probs < 0).any() or probs.sum() <= 0:
            raise ValueError(f"`category_probs` must be 3 non-negative numbers (both, img, pts), got {category_probs!r}")
        if isinstance(sequences, (Sequence, str, os.PathLike)) or not len(sequences):
            raise ValueError("`sequences` must be a non-empty list of Sequence objects or sequence folder paths")
        self.clip_len, self.max_objects, self.image_size = int(clip_len), int(max_objects), int(image_size)
        self.camera, self.labels, self.augment = camera, labels, bool(augment)
        self.min_pixels, self.min_points, self.max_coverage = int(min_pixels), int(min_points), float(max_coverage)
        self.visible_pixels, self.visible_points = int(visible_pixels), int(visible_points)
        self.max_rotation_deg, self.flip_prob, self.color_jitter = float(max_rotation_deg), float(flip_prob), float(color_jitter)
        self.min_score, self.min_volume, self.things_prob = float(min_score), float(min_volume), float(things_prob)
        self.category_probs = probs / probs.sum()
        self.exclude_classes = tuple(exclude_classes)
        self.seed, self.cache_size = int(seed), int(cache_size)
        self._sources = [self._source(i, s) for i, s in enumerate(sequences)]
        for src in self._sources:
            if src.num_frames < self.clip_len:
                raise ValueError(f"sequence {src.name!r} has {src.num_frames} frames, fewer than "
                                 f"clip_len={self.clip_len}")
            if camera not in src.cameras:
                raise ValueError(f"`camera` {camera!r} is not in sequence {src.name!r} (cameras: {list(src.cameras)})")
        # Clip starts per sequence, flattened: index i -> (sequence, start) by a search.
        self._ends = np.cumsum([s.num_frames - self.clip_len + 1 for s in self._sources])
        self._headers: dict[int, Sequence] = {}  # a folder's sequence without its frames
        self._frames: OrderedDict[tuple[int, int], Frame] = OrderedDict()

    # -------------------------------------------------------------------------- sources

    def _source(self, i: int, item) -> _Source:
        if isinstance(item, Sequence):
            name = str(item.extra.get("name", f"sequences[{i}]"))
            src = _Source(name, item.num_frames, tuple(item.cameras), sequence=item)
            masklets = item.extra.get("masklets")
        elif isinstance(item, (str, os.PathLike)):
            path = Path(item)
            try:
                meta = json.loads((path / "meta.json").read_text())
            except (OSError, ValueError) as exc:
                raise ValueError(f"sequences[{i}] = {str(path)!r}: cannot read meta.json ({exc})") from exc
            src = _Source(path.name, int(meta["num_frames"]), tuple(meta["cameras"]), path=path)
            mpath = path / "masklets.json"
            masklets = json.loads(mpath.read_text()) if mpath.is_file() else None
        else:
            raise ValueError(  # noqa: TRY004 (the project reports every bad argument as a ValueError)
                f"`sequences[{i}]` must be a Sequence or a folder path, got {type(item).__name__}")
        if self.labels == "pseudo":
            src.kept_ids = self._filter_masklets(src.name, masklets)
        return src

    def _filter_masklets(self, name: str, masklets) -> frozenset[int]:
        """The paper's pseudo-label filter (supp. C.1): keep masklets with enough score and volume."""
        if isinstance(masklets, dict):
            masklets = masklets.get("masklets")
        if masklets is None:
            raise ValueError(f"labels='pseudo' needs masklets for sequence {name!r}: a masklets.json in its "
                             "folder or Sequence.extra['masklets']")
        try:
            return frozenset(int(m["id"]) for m in masklets
                             if float(m["score"]) >= self.min_score and float(m["volume"]) >= self.min_volume)
        except (KeyError, TypeError) as exc:
            raise ValueError(f"masklets of sequence {name!r}: every entry needs 'id', 'score' and 'volume'") from exc

    def header(self, index: int) -> Sequence:
        """The ``index``-th sequence's cameras, classes and instances (a folder's without its frames)."""
        src = self._sources[index]
        if src.sequence is not None:
            return src.sequence
        if index not in self._headers:
            self._headers[index] = load_sequence(src.path, frames=[])
        return self._headers[index]

    def frame(self, index: int, t: int) -> Frame:
        """Frame ``t`` of the ``index``-th sequence, read (and cached) if it was given as a folder."""
        src = self._sources[index]
        if src.sequence is not None:
            return src.sequence.frames[t]
        key = (index, int(t))
        if key in self._frames:
            self._frames.move_to_end(key)
            return self._frames[key]
        fr = load_frame(src.path, int(t), list(self.header(index).cameras))
        self._frames[key] = fr
        while len(self._frames) > self.cache_size:
            self._frames.popitem(last=False)
        return fr

    # -------------------------------------------------------------------------- sampling

    def __len__(self) -> int:
        return int(self._ends[-1])

    def locate(self, i: int) -> tuple[int, int]:
        """Clip index -> (sequence index, start frame)."""
        if not 0 <= i < len(self):
            raise IndexError(f"clip index {i} out of range for {len(self)} clips")
        s = int(np.searchsorted(self._ends, i, side="right"))
        return s, int(i - (self._ends[s - 1] if s else 0))

    def __getitem__(self, i: int) -> Clip:
        self.locate(int(i))  # IndexError past the end, which also ends plain iteration
        return self._clip_from(int(i), np.random.default_rng((self.seed, int(i))))

    def sample(self, rng: np.random.Generator) -> Clip:
        """A clip from a uniformly random (sequence, start), deterministic in the rng state."""
        return self._clip_from(int(rng.integers(len(self))), rng)

    def _clip_from(self, i: int, rng: np.random.Generator) -> Clip:
        # A start whose first frame has no target is useless for training: take the next one that has.
        for k in range(len(self)):
            s, start = self.locate((i + k) % len(self))
            cands = self.candidates(s, start)
            if any(cands.values()):
                return self.make_clip(s, start, rng, candidates=cands)
        raise ValueError("no clip start in `sequences` has a target object; lower `min_pixels` / `min_points` "
                         "(or `min_score` / `min_volume` for pseudo labels)")

    def candidates(self, sequence_index: int, start: int) -> dict[str, list[tuple[int, bool]]]:
        """Targets on frame ``start`` by category: ``{"both": [(id, is_thing), ...], "img": ..., "pts": ...}``."""
        src, seq = self._sources[sequence_index], self.header(sequence_index)
        fr = self.frame(sequence_index, start)
        imap, pinst = fr.instance_maps[self.camera], np.asarray(fr.point_instance)
        pix = dict(zip(*np.unique(imap, return_counts=True)))
        pts = dict(zip(*np.unique(pinst, return_counts=True)))
        classes = {inst.id: inst.class_id for inst in seq.instances}
        excluded = {c.id for c in seq.classes if c.name in self.exclude_classes}
        out: dict[str, list[tuple[int, bool]]] = {c: [] for c in CATEGORIES}
        for oid in sorted(set(pix) | set(pts)):
            npix, npts = int(pix.get(oid, 0)), int(pts.get(oid, 0))
            if oid <= 0 or (src.kept_ids is not None and int(oid) not in src.kept_ids):
                continue
            if classes.get(int(oid), -1) in excluded:
                continue
            if npix > self.max_coverage * imap.size or npts > self.max_coverage * max(len(pinst), 1):
                continue
            in_img, in_pts = npix >= self.min_pixels, npts >= self.min_points
            if in_img or in_pts:
                cat = "both" if in_img and in_pts else ("img" if in_img else "pts")
                out[cat].append((int(oid), classes.get(int(oid), -1) in THING_CLASS_IDS))
        return out

    def select(self, candidates: dict[str, list[tuple[int, bool]]], rng: np.random.Generator) -> list[tuple[int, str]]:
        """Supp. A.2's draw: per slot a category (0.5 / 0.25 / 0.25 over those with candidates left),
        then things or stuff (``things_prob``), then one object uniformly. Returns (id, category)."""
        left = {c: list(v) for c, v in candidates.items()}
        chosen = []
        while len(chosen) < self.max_objects:
            avail = [j for j, c in enumerate(CATEGORIES) if left[c]]
            if not avail:
                break
            p = self.category_probs[avail]
            if p.sum() == 0:  # only categories of probability 0 are left: use them evenly
                p = np.ones(len(avail))
            cat = CATEGORIES[avail[int(rng.choice(len(avail), p=p / p.sum()))]]
            want_thing = bool(rng.random() < self.things_prob)
            pool = [x for x in left[cat] if x[1] == want_thing] or left[cat]
            pick = pool[int(rng.integers(len(pool)))]
            left[cat].remove(pick)
            chosen.append((pick[0], cat))
        return chosen

    def make_clip(self, sequence_index: int, start: int, rng: np.random.Generator, *,
                  augmentation: Augmentation | None = None, candidates: dict | None = None) -> Clip:
        """The clip of ``clip_len`` frames from ``start``: targets drawn from ``rng``, then the
        augmentation (from ``rng`` too unless given; identity when ``augment`` is off). A start
        without candidates gives a clip with no objects."""
        if not 0 <= start <= self._sources[sequence_index].num_frames - self.clip_len:
            raise ValueError(f"`start` {start} leaves fewer than clip_len={self.clip_len} frames in "
                             f"sequence {self._sources[sequence_index].name!r}")
        seq = self.header(sequence_index)
        if candidates is None:
            candidates = self.candidates(sequence_index, start)
        chosen = self.select(candidates, rng)
        if augmentation is None:
            augmentation = (Augmentation.sample(rng, max_rotation_deg=self.max_rotation_deg, flip_prob=self.flip_prob,
                                                color_jitter=self.color_jitter) if self.augment else Augmentation())
        ids = np.array([c[0] for c in chosen], np.int64)
        cam = seq.cameras[self.camera]
        K, c2l = augmentation.camera(cam.K, cam.camera_to_lidar, cam.width)
        frames = [self._frame(self.frame(sequence_index, t), ids, K, c2l, augmentation)
                  for t in range(start, start + self.clip_len)]
        classes = {inst.id: inst.class_id for inst in seq.instances}
        return Clip(frames=frames, obj_ids=[int(x) for x in ids], sequence_name=self._sources[sequence_index].name,
                    start=int(start), categories=[c[1] for c in chosen],
                    class_ids=[int(classes.get(int(x), -1)) for x in ids], augmentation=augmentation)

    def _frame(self, fr, ids: np.ndarray, K: np.ndarray, c2l: np.ndarray, aug: Augmentation) -> ClipFrame:
        imap = aug.label_map(np.asarray(fr.instance_maps[self.camera]))
        pinst = np.asarray(fr.point_instance)
        small = nearest_resize(imap, self.image_size)
        img_gt = small[None] == ids[:, None, None]
        pts_gt = pinst[None] == ids[:, None]
        npix = (imap[None] == ids[:, None, None]).sum(axis=(1, 2))
        inp = FrameInput(frame_idx=int(fr.index), lidar_to_world=aug.pose(fr.lidar_to_world),
                         points=aug.points(np.asarray(fr.points, np.float32)),
                         image=aug.image(np.asarray(fr.images[self.camera])), camera_name=self.camera,
                         K=K, camera_to_lidar=c2l)
        return ClipFrame(input=inp, img_gt=torch.from_numpy(img_gt), pts_gt=torch.from_numpy(pts_gt),
                         img_present=torch.from_numpy(npix >= self.visible_pixels),
                         pts_present=torch.from_numpy(pts_gt.sum(axis=1) >= self.visible_points),
                         boxes=aug.boxes(fr.boxes))
