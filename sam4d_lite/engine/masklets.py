"""Step 1 of the data engine: VFM-based video masklets (paper Sec. 5.1; supp. B.1, "Step 1").

The paper detects objects on keyframes with Grounding-DINO + SAM and propagates the masks with
SAM2. No foundation-model weights can be loaded here, so the vision foundation model (VFM) is an
interface, ``VFM``, with two implementations:

- ``NoisyOracle``: detections and masks taken from the generator's truth and corrupted with the
  error modes the paper names in supp. B.1 "Step 3": identity swaps between similar nearby
  objects during propagation, ragged mask edges, spurious blobs (light spots misread as
  objects) and missed detections, each with a rate (``OracleErrors``). All rates at 0
  (``OracleErrors.scaled(0)``) reproduce the true instance masks exactly.
- ``ModelVFM``: the kit's own camera model (``SAM4DPredictor``), prompted on keyframes with the
  noisy detector's boxes (SAM's role) and propagating masks between keyframes (SAM2's role).

``video_masklets`` is the keyframe loop of supp. B.1: keyframes every ``K`` frames; on each, detect,
match the detections to the masks propagated from the last keyframe (Hungarian on mask IoU),
take the fresh detection mask for a matched object and keep its id, give an unmatched detection a
new id and propagate it backward to the start, then propagate every object forward to the next
keyframe. So every object keeps one id for the whole sequence.

What is labelled: the paper labels everything the VFM detects. Here the oracle detects the thing
classes and the stuff instances (buildings, trees) but not the ground (road, lane marking,
sidewalk, curb, terrain), which the paper leaves out of training and evaluation (supp. C.1).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, fields, replace

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from data_synth.classes import CLASSES, THING_CLASS_IDS

from ..evaluate import GROUND_CLASSES

__all__ = [
    "VFM",
    "Detection",
    "ModelVFM",
    "NoisyOracle",
    "OracleErrors",
    "VideoMasklets",
    "labelled_class_ids",
    "mask_box",
    "mask_iou_matrix",
    "video_masklets",
]


def labelled_class_ids(exclude: tuple[str, ...] = GROUND_CLASSES) -> tuple[int, ...]:
    """Class ids the engine labels: every class but "unlabeled" and ``exclude`` (the ground)."""
    return tuple(c.id for c in CLASSES if c.id != 0 and c.name not in exclude)


def mask_box(mask: np.ndarray) -> np.ndarray:
    """``[x_min, y_min, x_max, y_max]`` pixels of a non-empty (H,W) mask (pixel centres at integers)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise ValueError("mask: empty mask has no box")
    return np.array([xs.min(), ys.min(), xs.max(), ys.max()], np.float64)


def mask_iou_matrix(a: list[np.ndarray], b: list[np.ndarray]) -> np.ndarray:
    """(len(a), len(b)) IoU of every pair of (H,W) bool masks, by one matrix product."""
    if not a or not b:
        return np.zeros((len(a), len(b)))
    A = np.stack([m.ravel() for m in a]).astype(np.float32)
    B = np.stack([m.ravel() for m in b]).astype(np.float32)
    inter = A @ B.T
    union = A.sum(1)[:, None] + B.sum(1)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


@dataclass
class Detection:
    """One keyframe detection: box ``[x0, y0, x1, y1]`` pixels, (H,W) bool mask, class and score."""

    box: np.ndarray
    mask: np.ndarray
    class_id: int
    score: float = 1.0


class VFM:
    """The two calls the keyframe loop needs from a vision foundation model.

    ``detect(camera, frame_idx)`` -> detections on a keyframe (Grounding-DINO + SAM).
    ``propagate(camera, frame_idx, seeds, frames)`` -> ``{t: {obj_id: (H,W) bool}}`` for each
    ``t`` in ``frames`` (ordered away from ``frame_idx``, forward or backward), given each
    object's mask on ``frame_idx`` in ``seeds`` (SAM2). An empty seed means "not visible on the
    keyframe": a VFM with a memory of the object may still find it later.
    """

    def detect(self, camera: str, frame_idx: int) -> list[Detection]:
        raise NotImplementedError

    def propagate(self, camera: str, frame_idx: int, seeds: dict[int, np.ndarray],
                  frames: list[int]) -> dict[int, dict[int, np.ndarray]]:
        raise NotImplementedError


# ------------------------------------------------------------------------------ the noisy oracle


@dataclass(kw_only=True)
class OracleErrors:
    """Error rates of the noisy oracle; the defaults are modest, ``scaled(0)`` is the truth.

    Arguments:
      swap_rate: probability, per tracked object and propagation call (one keyframe interval),
        that the propagated masklet jumps to a similar nearby object (same class, centroid within
        ``swap_radius``) from a random frame on: SAM2's identity swap.
      swap_radius: largest centroid distance of a swap partner, as a fraction of the image width.
      edge_rate: probability that each pixel of the ``edge_px`` band around a mask edge is
        flipped (added outside, removed inside): ragged mask edges.
      edge_px: width of that band in pixels.
      blob_rate: expected spurious blobs (light spots read as objects) per keyframe and camera
        (Poisson); each gets a random thing class and lives ``blob_life`` frames around its keyframe.
      blob_radius: (min, max) blob radius as a fraction of the image width.
      blob_life: frames a blob persists on either side of the keyframe that detected it.
      miss_rate: probability that a visible object is not detected on a keyframe.
    """

    swap_rate: float = 0.03
    swap_radius: float = 0.2
    edge_rate: float = 0.25
    edge_px: int = 1
    blob_rate: float = 0.3
    blob_radius: tuple[float, float] = (0.02, 0.06)
    blob_life: int = 3
    miss_rate: float = 0.1

    RATES = ("swap_rate", "edge_rate", "blob_rate", "miss_rate")

    def __post_init__(self):
        for name in ("swap_rate", "edge_rate", "miss_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"OracleErrors.{name} must be in [0, 1], got {getattr(self, name)!r}")
        if self.blob_rate < 0:
            raise ValueError(f"OracleErrors.blob_rate must be >= 0, got {self.blob_rate!r}")
        if self.edge_px < 0 or self.blob_life < 0:
            raise ValueError("OracleErrors.edge_px and blob_life must be >= 0")
        lo, hi = self.blob_radius
        if not 0 < lo <= hi:
            raise ValueError(f"OracleErrors.blob_radius must be (min, max) with 0 < min <= max, got {self.blob_radius!r}")

    def scaled(self, factor: float) -> OracleErrors:
        """Every rate times ``factor`` (clipped to 1): 0 is the truth, 1 the defaults, 2 twice as noisy."""
        if factor < 0:
            raise ValueError(f"factor must be >= 0, got {factor!r}")
        out = {n: getattr(self, n) * factor for n in self.RATES}
        return replace(self, **{n: (v if n == "blob_rate" else min(v, 1.0)) for n, v in out.items()})

    def to_dict(self) -> dict:
        return {f.name: (list(getattr(self, f.name)) if isinstance(getattr(self, f.name), tuple)
                         else getattr(self, f.name)) for f in fields(self)}


def _digest(mask: np.ndarray) -> bytes:
    return hashlib.blake2b(np.packbits(mask).tobytes(), digest_size=12).digest()


_BLOB = -1  # identity of a spurious blob in the oracle's bookkeeping


class NoisyOracle(VFM):
    """A VFM that reads the truth and makes the paper's mistakes at the rates of ``errors``.

    Identity of a seed mask (what "SAM2" is tracking): a mask the oracle emitted itself (a
    detection, found by its digest) has the source it was made from; otherwise the oracle's
    memory of that object id (SAM2's memory bank) wins while its instance still holds at least
    ``memory_share`` of the mask (ragged edges must not hand a thin pole to the wall behind it);
    otherwise the true instance holding at least half of the mask. An empty or unrecognised seed
    falls back to the memory, so an object hidden on one keyframe is found again under its id.

    Arguments:
      sequence: the sequence (a ``data_synth.Sequence``) whose truth the oracle reads.
      errors: the error rates.
      min_pixels: smallest visible area (pixels) of a detectable object.
      class_ids: classes it detects (default: all but the ground, see the module docstring).
      seed: all randomness follows from it and from (camera, frame, object), not from call order.
    """

    def __init__(self, sequence, *, errors: OracleErrors | None = None, min_pixels: int = 20,
                 class_ids: tuple[int, ...] | None = None, seed: int = 0):
        if min_pixels < 1:
            raise ValueError(f"min_pixels must be >= 1, got {min_pixels!r}")
        self.sequence = sequence
        self.errors = errors if errors is not None else OracleErrors()
        self.min_pixels = int(min_pixels)
        self.class_ids = tuple(class_ids) if class_ids is not None else labelled_class_ids()
        self.seed = int(seed)
        self._class = {inst.id: inst.class_id for inst in sequence.instances}
        self._cam_index = {n: i for i, n in enumerate(sequence.cameras)}
        self._emitted: dict[tuple[str, int, bytes], int | tuple] = {}
        self._memory: dict[tuple[str, int], int | tuple] = {}
        self._blob_classes = tuple(c for c in self.class_ids if c in THING_CLASS_IDS) or self.class_ids

    def _rng(self, tag: int, camera: str, frame_idx: int, key: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, tag, self._cam_index[camera], int(frame_idx), int(key) & 0x7FFFFFFF])

    def _truth(self, camera: str, frame_idx: int) -> np.ndarray:
        return np.asarray(self.sequence.frames[frame_idx].instance_maps[camera])

    def _visible(self, camera: str, frame_idx: int) -> dict[int, int]:
        """Detectable instances on a frame: id -> pixel count."""
        ids, counts = np.unique(self._truth(camera, frame_idx), return_counts=True)
        return {int(i): int(c) for i, c in zip(ids, counts)
                if i > 0 and c >= self.min_pixels and self._class.get(int(i), 0) in self.class_ids}

    def ragged(self, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Flip each pixel of the ``edge_px`` band around the edge with probability ``edge_rate``."""
        e = self.errors
        if e.edge_rate <= 0 or e.edge_px == 0 or not mask.any():
            return mask.copy()
        k = np.ones((2 * e.edge_px + 1,) * 2, np.uint8)
        m8 = mask.astype(np.uint8)
        band = (cv2.dilate(m8, k) != cv2.erode(m8, k))
        idx = np.flatnonzero(band)
        flip = idx[rng.random(len(idx)) < e.edge_rate]
        out = mask.copy().ravel()
        out[flip] = ~out[flip]
        return out.reshape(mask.shape)

    def detect(self, camera: str, frame_idx: int) -> list[Detection]:
        """Every detectable instance (minus misses), with ragged masks, then the spurious blobs."""
        truth = self._truth(camera, frame_idx)
        H, W = truth.shape
        dets = []
        for iid in sorted(self._visible(camera, frame_idx)):
            if self._rng(1, camera, frame_idx, iid).random() < self.errors.miss_rate:
                continue
            mask = self.ragged(truth == iid, self._rng(2, camera, frame_idx, iid))
            if not mask.any():
                continue
            self._emitted[(camera, frame_idx, _digest(mask))] = iid
            dets.append(Detection(box=mask_box(mask), mask=mask, class_id=self._class[iid]))
        rng = self._rng(3, camera, frame_idx, 0)
        yy, xx = np.mgrid[0:H, 0:W]
        for _ in range(int(rng.poisson(self.errors.blob_rate))):
            cx, cy = rng.uniform(0, W), rng.uniform(0, H)
            rx, ry = rng.uniform(*self.errors.blob_radius, size=2) * W
            mask = ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 <= 1.0
            cls = int(self._blob_classes[int(rng.integers(len(self._blob_classes)))])
            if mask.sum() < self.min_pixels:
                continue
            self._emitted[(camera, frame_idx, _digest(mask))] = (_BLOB, frame_idx, mask)
            dets.append(Detection(box=mask_box(mask), mask=mask, class_id=cls, score=0.5))
        return dets

    memory_share = 0.25

    def identify(self, camera: str, frame_idx: int, mask: np.ndarray, memory=None):
        """What a seed mask tracks: a true instance id, a blob record, or None (see the class docstring)."""
        if not mask.any():
            return None
        hit = self._emitted.get((camera, frame_idx, _digest(mask)))
        if hit is not None:
            return hit
        ids, counts = np.unique(self._truth(camera, frame_idx)[mask], return_counts=True)
        if isinstance(memory, int) and memory in ids and counts[ids == memory][0] >= self.memory_share * mask.sum():
            return memory
        j = int(np.argmax(counts))
        iid = int(ids[j])
        if iid > 0 and counts[j] * 2 >= mask.sum() and self._class.get(iid, 0) in self.class_ids:
            return iid
        return None

    def _swap_partner(self, camera: str, t: int, src: int) -> int | None:
        """The nearest other visible instance of the same class within ``swap_radius``, if any."""
        truth = self._truth(camera, t)
        vis = self._visible(camera, t)
        if src not in vis:
            return None
        W = truth.shape[1]

        def centroid(i):
            ys, xs = np.nonzero(truth == i)
            return np.array([xs.mean(), ys.mean()])

        c0 = centroid(src)
        best, best_d = None, self.errors.swap_radius * W
        for i in sorted(vis):
            if i != src and self._class[i] == self._class[src]:
                d = float(np.linalg.norm(centroid(i) - c0))
                if d <= best_d:
                    best, best_d = i, d
        return best

    def propagate(self, camera: str, frame_idx: int, seeds: dict[int, np.ndarray],
                  frames: list[int]) -> dict[int, dict[int, np.ndarray]]:
        out: dict[int, dict[int, np.ndarray]] = {t: {} for t in frames}
        for oid in sorted(seeds):
            remembered = self._memory.get((camera, oid))
            src = self.identify(camera, frame_idx, np.asarray(seeds[oid], bool), remembered)
            if src is None:
                src = remembered
            if src is None:
                continue
            if isinstance(src, tuple):  # a light spot stays where it was, for a few frames
                _, f0, blob = src
                for t in frames:
                    if abs(t - f0) <= self.errors.blob_life:
                        out[t][oid] = blob.copy()
                self._memory[(camera, oid)] = src
                continue
            rng = self._rng(4, camera, frame_idx, oid)
            swap_at = len(frames)
            if frames and rng.random() < self.errors.swap_rate:
                swap_at = int(rng.integers(len(frames)))
            cur = src
            for j, t in enumerate(frames):
                if j == swap_at:
                    cur = self._swap_partner(camera, t, cur) or cur
                mask = self.ragged(self._truth(camera, t) == cur, self._rng(5, camera, t, oid))
                if mask.any():
                    out[t][oid] = mask
            self._memory[(camera, oid)] = cur
        return out


# ------------------------------------------------------------------------------ the kit's own model


class ModelVFM(VFM):
    """The kit's trained camera model as the VFM: boxes from a detector, masks from the predictor.

    On a keyframe the detector's boxes (the noisy oracle's, standing in for Grounding-DINO)
    prompt the predictor (SAM's role); between keyframes the predictor propagates the masks given
    as mask prompts (SAM2's role). An object with an empty seed is not tracked further (the
    predictor's memory is reset between calls).

    Arguments:
      predictor: a ``SAM4DPredictor`` (``SAM4DPredictor.from_checkpoint()`` for the shipped model).
      sequence: the sequence to segment.
      detector: gives the boxes and classes (only those of its detections are used).
      threshold: logit threshold of a mask.
    """

    def __init__(self, predictor, sequence, *, detector: VFM, threshold: float = 0.0):
        self.predictor = predictor
        self.sequence = sequence
        self.detector = detector
        self.threshold = float(threshold)
        self._states: dict[str, object] = {}

    def _state(self, camera: str):
        if camera not in self._states:
            self._states[camera] = self.predictor.init_state(self.sequence, camera=camera)
        st = self._states[camera]
        self.predictor.reset_state(st)
        return st

    def detect(self, camera: str, frame_idx: int) -> list[Detection]:
        dets = self.detector.detect(camera, frame_idx)
        if not dets:
            return []
        st = self._state(camera)
        out = None
        for j, d in enumerate(dets):
            _, _, out = self.predictor.add_new_points_or_box(st, frame_idx, j + 1, box=np.asarray(d.box).tolist())
        masks = (out["img"] > self.threshold).numpy()
        return [Detection(box=d.box, mask=masks[j], class_id=d.class_id, score=d.score)
                for j, d in enumerate(dets) if masks[j].any()]

    def propagate(self, camera: str, frame_idx: int, seeds: dict[int, np.ndarray],
                  frames: list[int]) -> dict[int, dict[int, np.ndarray]]:
        out: dict[int, dict[int, np.ndarray]] = {t: {} for t in frames}
        live = {oid: m for oid, m in seeds.items() if np.asarray(m).any()}
        if not frames or not live:
            return out
        st = self._state(camera)
        for oid in sorted(live):
            self.predictor.add_new_mask(st, frame_idx, oid, np.asarray(live[oid], bool))
        wanted = set(frames)
        for t, ids, logits in self.predictor.propagate_in_video(st, start_frame_idx=frame_idx,
                                                                reverse=frames[0] < frame_idx,
                                                                max_frame_num_to_track=len(frames)):
            if t in wanted:
                masks = (logits["img"] > self.threshold).numpy()
                for j, oid in enumerate(ids):
                    if masks[j].any():
                        out[t][oid] = masks[j]
        return out


# ------------------------------------------------------------------------------ the keyframe loop


@dataclass
class VideoMasklets:
    """Step 1's output for one camera: ``labels`` (T,H,W) int32 masklet ids per pixel (0 = none),
    the class of each masklet, and the keyframes. Where masks overlap, the smaller one wins (it is
    usually in front)."""

    camera: str
    labels: np.ndarray
    class_of: dict[int, int]
    keyframes: list[int]

    @property
    def ids(self) -> list[int]:
        return sorted(self.class_of)


def _pack(mask: np.ndarray) -> np.ndarray:
    # Flat pixel indices: a sequence of masks costs about one image per frame, not one per object.
    return np.flatnonzero(mask).astype(np.int32)


def _unpack(idx: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    m = np.zeros(shape[0] * shape[1], bool)
    m[idx] = True
    return m.reshape(shape)


def _paint(masks: dict[int, np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    lab = np.zeros(shape[0] * shape[1], np.int32)
    for oid in sorted(masks, key=lambda i: (-len(masks[i]), i)):
        lab[masks[oid]] = oid
    return lab.reshape(shape)


def video_masklets(vfm: VFM, *, camera: str, num_frames: int, image_shape: tuple[int, int],
                   keyframe_interval: int = 5, match_iou: float = 0.3, first_id: int = 1,
                   progress: bool = False) -> VideoMasklets:
    """The keyframe loop of supp. B.1 "Step 1" (see the module docstring).

    Arguments:
      vfm: the vision foundation model.
      camera: the camera whose video is segmented.
      num_frames: frames of the video.
      image_shape: (H, W).
      keyframe_interval: K, frames between keyframes.
      match_iou: smallest mask IoU for a detection to continue a propagated masklet.
      first_id: the first masklet id given out (cameras get disjoint id ranges).
      progress: show a progress bar.
    """
    if keyframe_interval < 1:
        raise ValueError(f"keyframe_interval must be >= 1, got {keyframe_interval!r}")
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames!r}")
    if not 0.0 < match_iou <= 1.0:
        raise ValueError(f"match_iou must be in (0, 1], got {match_iou!r}")
    H, W = image_shape
    shape = (H, W)
    empty = np.zeros(shape, bool)
    masks: list[dict[int, np.ndarray]] = [{} for _ in range(num_frames)]  # packed masks
    class_of: dict[int, int] = {}
    next_id = int(first_id)
    keyframes = list(range(0, num_frames, keyframe_interval))
    it = keyframes
    if progress:
        from tqdm import tqdm

        it = tqdm(keyframes, desc=f"step 1 masklets {camera}", unit="keyframe")
    for k in it:
        dets = vfm.detect(camera, k)
        tracked = sorted(masks[k])
        prop = [_unpack(masks[k][i], shape) for i in tracked]
        cost = mask_iou_matrix([d.mask for d in dets], prop)
        matched: dict[int, int] = {}
        if cost.size:
            rows, cols = linear_sum_assignment(-cost)
            matched = {int(r): tracked[int(c)] for r, c in zip(rows, cols) if cost[r, c] >= match_iou}
        current = dict(zip(tracked, prop))
        new: dict[int, np.ndarray] = {}
        for j, d in enumerate(dets):
            if j in matched:
                current[matched[j]] = d.mask  # the fresh mask of the keyframe, under the old id
            else:
                new[next_id] = d.mask
                class_of[next_id] = int(d.class_id)
                next_id += 1
        current.update(new)
        masks[k] = {i: _pack(m) for i, m in current.items() if m.any()}
        if new and k > 0:  # a newcomer is propagated backward to the start first
            back = vfm.propagate(camera, k, new, list(range(k - 1, -1, -1)))
            for t, ms in back.items():
                masks[t].update({i: _pack(m) for i, m in ms.items()})
        stop = min(k + keyframe_interval, num_frames - 1)
        if stop > k:
            # Every object so far, hidden ones with an empty seed: a VFM with memory finds them again.
            seeds = {i: current.get(i, empty) for i in sorted(class_of)}
            fwd = vfm.propagate(camera, k, seeds, list(range(k + 1, stop + 1)))
            for t, ms in fwd.items():
                masks[t] = {i: _pack(m) for i, m in ms.items()}
    labels = np.stack([_paint(m, shape) for m in masks])
    return VideoMasklets(camera=camera, labels=labels, class_of=class_of, keyframes=keyframes)
