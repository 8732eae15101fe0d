"""The interactive predictor: SAM2's API, for camera and LiDAR streams (paper Sec. 3, the PMS task).

    predictor = SAM4DPredictor.from_checkpoint()          # the shipped checkpoint
    state = predictor.init_state(sequence)                 # a generated or loaded sequence
    predictor.add_new_points_or_box(state, frame_idx=0, obj_id=1, points=[[120, 140]], labels=[1])
    for frame_idx, obj_ids, logits in predictor.propagate_in_video(state):
        logits["img"]  # (n_obj, H, W) camera-pixel logits
        logits["pts"]  # (n_obj, N) per-LiDAR-point logits

Prompts come in either modality (``modality="img"``: pixels of the camera image; ``"pts"``: metres
in the LiDAR frame, a box as two bird's-eye-view corners) and always return masks in every
modality. Both modalities of one object on one frame are given by two calls (the second call's
``clear_old_points`` only clears prompts of its own modality). An object not visible in a
modality on a frame gets a low object score there and its logits are set to ``NO_OBJ_LOGIT``.

The state is a typed ``InferenceState`` (SAM2's ``inference_state`` is a dict of some twenty
untyped keys). The encoders run once per frame; their features are cached (LRU).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
import torch.nn.functional as F

from . import geometry
from .mask_carry import bound_clusters, carry_window, mask_points, mask_width, still_mask
from .mask_transfer import MIN_SOURCE, holds_object, holds_objects, lidar_support, lift_clicks, other, transfer
from .memory import MemoryBank
from .model import NO_OBJ_LOGIT, FrameFeatures, FrameInput, SAM4DLite, TrackOutput, camera_to_model_pixels, mask_to_logits
from .prompts import ModalityPrompt, ObjectPrompt, check_modality

DEFAULT_CHECKPOINT = Path(__file__).parent / "checkpoints" / "sam4d_lite.pt"
# Decoder passes with the other modality's mask moved across (see SAM4DPredictor); at most, the
# rounds stop when the moved masks repeat. Round 1 moves the prompted modality's mask into the
# unprompted one only; from round 2 both move. (Moving both in round 1 carried the decoder's blind
# guess in the unprompted modality into the prompted one: two val cars beyond the LiDAR's range,
# prompted by one image click, tracked at 81 / 89 and 76 / 89 with no rounds went to 0 / 0; with
# this rule they track again.) Image / LiDAR mIoU at 320 px, both moving in round 1 -> this rule,
# 3 rounds; semi box, semi 1 click, one image click, one LiDAR click (image only):
#   val (36 objects)  59.9 / 61.7, 51.3 / 55.4, 60.4 / 55.0, 66.1 -> 58.8 / 60.3, 55.8 / 60.8, 61.4 / 56.2, 67.4
#   val seqs 6-7 (12) 58.3 / 61.3, 58.2 / 61.8, 57.2 / 48.9, 67.4 -> 58.0 / 61.2, 58.4 / 61.7, 61.1 / 52.5, 67.2
#   dev (72)          52.0 / 63.1, 49.4 / 56.3, 52.8 / 47.7, 61.6 -> 52.6 / 62.7, 50.0 / 57.3, 53.6 / 47.5, 61.7
#   test (18)         70.0 / 72.7, 69.1 / 70.7, 50.9 / 47.8, 71.0 -> 64.8 / 67.0, 64.4 / 65.0, 52.6 / 47.9, 70.3
# (dev: the ``dev`` split of data_synth.splits; evaluate --split dev --frames 20 --max-sequences 12 --max-objects 6.)
# The test semi rows fall on one sequence's two neighbouring cars whose own prompted masks are the
# same either way: tracked alone (non_overlap=False) both are lost under either rule; tracked with
# the others, the non-overlap contest kept them under the old rule and not under this one. More
# rounds help the image click row (dev, 12 rounds: 57.1 / 48.8; test 64.2 / 51.3) but cost the
# semi box row on dev (50.4 / 60.3: of the 26 objects that moved by 2 points or more, 24 lost;
# val and test within 0.6), so 3 stays.
CROSS_ROUNDS = 3
CROSS_REFINE = ("img",)  # modalities re-decoded on tracked frames with the other's mask moved across
# How far below 0 a picked-up modality's object score may be and still take the object
# (SAM4DPredictor pickup_margin). Semi-supervised, first-frame mask, image / LiDAR mIoU, margin 0 ->
# 1 -> 2, for three trainings of the shipped recipe (session 26; chosen on dev, 12 sequences):
#   dev   shipped 72.4 / 78.1 -> 72.2 / 77.9 -> 72.3 / 78.0
#         s25a    72.6 / 75.6 -> 72.8 / 79.1 -> 72.3 / 78.0
#         s25b    70.0 / 67.5 -> 71.9 / 74.5 -> 72.0 / 74.9
#   test  shipped 80.1 / 86.8 -> 80.1 / 86.8 -> 80.1 / 86.8
#         s25a    77.4 / 72.5 -> 78.5 / 80.8 -> 78.5 / 80.8
#         s25b    78.5 / 71.7 -> 79.1 / 76.9 -> 79.4 / 77.6
# It changes the models whose LiDAR did not pick up the cars the camera saw first and leaves the
# one that did; the three draws' dev LiDAR spread 67.5-78.1 narrows to 74.5-79.1.
PICKUP_MARGIN = 1.0
# Share of the carried mask in a tracked frame's logits, per modality (SAM4DPredictor carry_blend).
# Semi-supervised image / LiDAR mIoU, 320 px, image share 0 -> 0.3 (first-frame mask; box):
#   dev (72 objects)  59.1 / 74.2, 52.6 / 62.7 -> 61.0 / 74.3, 53.9 / 61.6   (0.5: 60.9 / 74.4, 54.3 / 62.1)
#   val (48)          64.5 / 68.7, 58.7 / 60.5 -> 66.2 / 69.6, 61.2 / 60.8
#   test (18)         72.4 / 79.0, 64.8 / 67.0 -> 73.5 / 80.2, 67.2 / 67.6   (1 click 64.4 / 65.0 -> 65.5 / 67.7)
# The LiDAR's carry is moved by the ego-motion only, not by the object's own: a LiDAR share of 0.3
# as well lowered the LiDAR (dev 61.3 / 72.2, 53.6 / 58.0), so it keeps 0.
CARRY_BLEND = {"img": 0.3, "pts": 0.0}
CARRY_PROB_CLAMP = 1e-3  # carried probabilities as logits: within +-6.9
# Share of the LiDAR's say (mask_transfer.lidar_support) added to a tracked frame's image logits
# (SAM4DPredictor lidar_support). Semi-supervised image / LiDAR mIoU, 320 px, with the carry blend,
# share 0 -> 0.5 (first-frame mask; box):
#   dev (72 objects)  61.0 / 74.3, 53.9 / 61.6 -> 62.0 / 74.4, 55.7 / 62.1   (1.0: 61.7 / 74.7, 55.6 / 62.3)
#   val (48)          66.2 / 69.6, 61.2 / 60.8 -> 67.1 / 69.3, 61.7 / 61.4
# The same rule the other way (the image's say, through image_to_lidar, at 0.3 on the LiDAR logits)
# lowered the LiDAR on dev (62.2 / 74.1, 54.8 / 60.0 with both): the image masks drift more.
LIDAR_SUPPORT = 0.5
STILL_LOGIT = 5.0  # what a still object's moved mask gives its returned logits (SAM4DPredictor still_geometry)
# A still object narrower than this many stride-4 cells of the model image (a post) returns its moved
# mask alone: the decoder's output around a post is what it bled onto. Prototype on dev: posts 0.50
# added, 0.65 replacing; cars 0.74 added, 0.67 replacing. Semi mask, image mIoU (anchors as now):
# dev 67.0 -> 70.5 (posts 0.42 -> 0.60), val 68.9 -> 70.3; 6 px instead of 1 cell (3.2 px at 320)
# also replaced a car half out of view at the image's edge (0.87 -> 0.66) and a cone (0.95 -> 0.91);
# 1.5 cells: dev 70.5, val 70.2; 2 cells: dev 68.6.
STILL_THIN = 1.0
# A point cluster_fill adds to a tracked LiDAR mask gets a logit of at least this (p = 0.73): inside
# the mask, carried and remembered as the decoder's less sure points are.
FILL_LOGIT = 1.0


@dataclass
class FrameResult:
    """One object's prediction on one frame: stride-4 image logits (4h, 4w), per-point logits
    (N,), both float16 to keep long sequences small, and the object score logit per modality."""

    logits: dict[str, torch.Tensor]
    object_score: dict[str, float]
    is_prompted: bool


@dataclass
class ObjectState:
    """Everything the predictor knows of one object: its prompts per frame, memory and results."""

    obj_id: int
    bank: MemoryBank
    prompts: dict[int, ObjectPrompt] = field(default_factory=dict)
    results: dict[int, FrameResult] = field(default_factory=dict)
    given_img: dict[int, torch.Tensor] = field(default_factory=dict)  # image mask prompts, camera resolution
    # still_geometry: (frame, given camera-resolution image mask, LiDAR points of the object there,
    # whether it is thin) of its latest frame prompted with an image mask
    anchor: tuple[int, torch.Tensor, torch.Tensor, bool] | None = None

    def first_prompted(self) -> int | None:
        return min(self.prompts) if self.prompts else None


@dataclass
class InferenceState:
    """The predictor's state for one sequence."""

    sequence: object
    camera: str
    num_frames: int
    objects: "OrderedDict[int, ObjectState]" = field(default_factory=OrderedDict)
    features: "OrderedDict[int, FrameFeatures]" = field(default_factory=OrderedDict)
    cache_size: int = 8

    @property
    def obj_ids(self) -> list[int]:
        return list(self.objects)


def _as_float_array(x, name: str, last_dim: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] not in last_dim:
        raise ValueError(f"`{name}` must have shape (P, {' or '.join(map(str, last_dim))}), got {np.shape(x)}")
    if not np.isfinite(a).all():
        raise ValueError(f"`{name}` contains NaN or infinite coordinates")
    return a


class SAM4DPredictor:
    """Interactive promptable segmentation over a camera + LiDAR sequence.

    Arguments:
      model: a ``SAM4DLite``.
      device: where to run it ("cpu" or "cuda").
      bank_cls: the memory bank class of each object (subclass ``MemoryBank`` to prototype a new
        memory rule, e.g. another ``select``; notebook 09 does).
      non_overlap: objects tracked together do not share a pixel or a point (SAM2's
        ``non_overlap_masks``, ``non_overlapping``): on a propagated frame only the object with
        the highest logit keeps a cell or point. ``"track"`` (or True): the constrained masks are
        what is stored, carried and put in memory, so two neighbouring cars that start to merge are
        pulled apart on the next frame, and a cell lost once is not carried on.
        ``"output"``: only what the predictor returns is constrained; each object is tracked,
        carried and remembered as if alone (SAM2's video predictor with ``non_overlap_masks``,
        whose memory encoder sees the unconstrained masks by default). ``"off"`` (or False): no
        constraint at all. Measured on the dev split (72 objects, semi-supervised, image / LiDAR
        mIoU): "track" first-frame mask 59.1 / 74.2, "output" 47.9 / 60.6 (box 52.6 / 62.7 ->
        40.9 / 48.5, 1 click 50.0 / 57.3 -> 42.1 / 46.1). It acts through the carry: with the
        memory encoded from the unconstrained masks the figures stay 59.1 / 74.2, with only the
        carry unconstrained they fall to 47.9 / 60.6 (the shipped model tracks by its carry,
        ``docs/ARCHITECTURE.md``).
      cross_rounds: on a frame freshly prompted in one modality only (not a correction), up to this
        many more decoder passes, each with the other modality's mask moved across by the calibration
        as a dense prompt (``mask_transfer.py``; our addition, 0 is the paper's predictor; the sweep
        is at ``CROSS_ROUNDS``).
      cross_pickup: on a propagated frame, a modality where the object was judged absent takes the
        other modality's carried mask moved across (our addition; False is the paper's predictor).
      pickup_margin: on a frame where ``cross_pickup`` gave a modality its carry, that modality's
        first-pass object score is raised by this margin before anything reads it: the object is
        picked up where the decoder, prompted with the other modality's mask, scores it above
        -margin (our addition; 0 is the decoder's own threshold). A modality that takes a second
        pass (``cross_refine``, the image by default) keeps that pass's own score, as measured: the
        margin acts there only through the first pass's presence, which gates the moved masks. A car first seen by the camera that drives into
        the LiDAR scores -0.2 to -0.8 there in some trained models (test 1:65, 2:76; an absent object
        -3 to -4), so their LiDAR never picks it up, and the image, whose mask of a small car does
        not grow as it comes closer, loses the LiDAR's help (``cross_refine``) as well.
        ``PICKUP_MARGIN`` has the sweep.
      cross_refine: the modalities whose tracked masks come from a second decoder pass, in which each
        modality's dense prompt is its own first-pass mask or the other modality's moved across,
        whichever is higher (our addition; ``()`` is the paper's predictor). The image only by
        default: measured on the val split, the second pass raised the image and lowered the LiDAR
        when both took it (semi mask 43.7 / 57.8 -> 48.3 / 56.7), and raised both when only the
        image did (-> 47.9 / 60.5; one click 35.5 / 51.3 -> 40.4 / 51.5). It costs one more decoder
        pass per tracked frame.
      carry_blend: per modality, the share w of the carried mask in a tracked frame's logits:
        ``(1 - w) * decoded + w * logit(carried)``, for an object whose carry there holds it (our
        addition; ``{}`` or zeros is the plain decoder output). The decoder is not a stable refiner
        of its own masks (re-decoding one frame from its own output loses ~9 image IoU points in
        the first pass, ``bench/decoder_diagnostics.py``), and tracking compounds that every frame;
        the image carry is moved by the optical flow between the two camera images, so it is
        already a good guess of the frame's mask, and averaging the two damps the drift (a running
        average of the logits along the flow). Image 0.3, LiDAR 0 by default (``CARRY_BLEND`` has
        the measurements).
      lidar_support: the share of the LiDAR's say added to a tracked frame's image logits, for an
        object judged present in both modalities whose LiDAR mask holds it: each stride-4 cell that
        LiDAR points project into moves towards the object if they are in its LiDAR mask, away if
        they are not (``mask_transfer.lidar_support``; our addition, 0 is the decoder's output).
        Applied after ``cross_refine`` and before ``carry_blend``; ``LIDAR_SUPPORT`` has the sweep.
      lift_clicks: an image click on a frame where the object has no LiDAR click or box also reaches
        the decoder as a LiDAR click on the surface the LiDAR sees at that pixel, with its label
        (``mask_transfer.lift_clicks``; our addition, False is the paper's predictor). The prompt
        fields carry an image click into the LiDAR as a ray (every point projecting near it); the
        lifted click says which depth. With it, a single image click is two clicks and is decoded
        with one output, not SAM's three candidates.
      still_geometry: an object given an image mask prompt that stands still (its LiDAR points on
        that frame, moved by the ego-motion, lie on the current scan) gets the given mask, moved by
        the ego-motion alone at the camera's resolution, added to its returned image mask, less what
        a LiDAR point in front hides (``mask_carry.still_mask``; our addition, on by default; False
        is the decoder's output). Its LiDAR points: its given LiDAR mask there, else the points its
        image mask shows (``mask_carry.mask_points``). An object narrower than ``STILL_THIN``
        stride-4 cells (a post) returns the moved mask alone. The returned masks only: what is
        tracked, carried and remembered stays the decoder's.
        The decoder thins posts narrower than its stride-4 cells within a frame or two; the ego-motion
        keeps a still post whole. Only given masks: the decoder's own mask of a box- or click-prompted
        frame, moved so, lowered the box row (val 61.7 -> 60.8). ``mask_carry.STILL_OCCLUSION`` has
        the measurements. Costs ~15 ms per frame and still object (a 2-core CPU, 256 px camera).
      cluster_bound: a tracked frame's LiDAR mask keeps only the points on surfaces (clusters of the
        scan, the ground left out) that its carry reaches: the carried LiDAR mask, or the carried
        image mask moved into the LiDAR (``mask_carry.bound_clusters``; our addition, on by default;
        False is the decoder's output). A tracked mask spreads onto an untracked car that comes
        alongside, and the carry then keeps the spread for good; the image follows it through
        ``lidar_support``. Applied to the first decoder pass, before ``cross_refine`` (the image's
        second pass is prompted with the bounded LiDAR mask; since session 16, with ``cluster_fill``:
        dev 72.4 / 78.0 -> 72.6 / 78.3, val 72.7 / 74.8 -> 72.9 / 74.9 against after it), so what is
        stored, carried and remembered is the bounded mask. Semi-supervised, first-frame mask,
        image / LiDAR mIoU: dev 70.5 / 74.4 -> 71.1 / 75.7, val 70.3 / 69.3 -> 71.8 / 72.0;
        without the image mask's seeds dev 70.5 / 73.3, val 71.7 / 70.6 (a LiDAR carry that lay on
        a neighbour while the object had no points kept the neighbour and dropped the object);
        linking at 0.35 or 0.7 m instead of 0.5: within 0.2. Costs ~10 ms per frame for one object
        (``bench/predictor.py``: 175 -> 184 ms; a close car's dense points up to 80 ms alone).
      cluster_fill: in the same step, on the same clusters, a tracked LiDAR mask that holds at least
        ``mask_carry.FILL_SHARE`` of a seeded cluster takes the rest of it, at a logit of at least
        ``FILL_LOGIT`` (``mask_carry.bound_clusters``; our addition, on by default). The decoder's
        holes in a well-tracked car are where the image says nothing, most of all the points of a
        car entering the camera's view, and those are the points that tell the image where the car
        is (``lidar_support``, ``cross_pickup``). Semi-supervised, first-frame mask, image / LiDAR
        mIoU: dev 71.1 / 75.7 -> 72.4 / 78.0, val 71.8 / 72.0 -> 72.7 / 74.8, bounded after
        ``cross_refine`` (72.6 / 78.3 and 72.9 / 74.9 before it, as now; dev 0:74, a car entering
        the image at its edge: 0.15 / 0.70 -> 0.84 / 0.95). Loses where a neighbour touches
        the object (dev 0:66, a parked car with a bush against it: LiDAR 0.90 -> 0.76, the bush joins).
        Both also act on a corrected frame whose prompt gives nothing in the LiDAR, seeded by the
        frame's LiDAR mask before the correction (``_bound_correction``, session 17).
      image_window: a tracked frame's image mask keeps only the cells inside a window around its
        carried image mask (the carry's box widened by half its longer side and 2 cells,
        ``mask_carry.carry_window``); the rest are lowered to at most -10 (our addition, off by
        default). Applied to both decoder passes, before ``carry_blend``, so what is stored, carried
        and remembered is the windowed mask. It stops a far object's fading mask from spreading onto
        the road around it (test 1:65 of a retrained model: 10 cells, then 136 and 545), but not the
        fading itself. Semi-supervised, first-frame mask, image / LiDAR mIoU: session 19's retrained
        model dev 71.0 / 79.4 -> 71.8 / 80.2 (its objects first seen by the camera alone 58.7 / 64.0 ->
        60.7 / 66.2), test 76.2 / 86.2 -> 77.2 / 86.9; session 17's stage 1 with session 19's stage 2 dev
        71.5 / 77.9 -> 71.7 / 78.3; session 5's weights dev 72.6 / 78.3 -> 72.7 /
        78.2, test 80.5 / 87.8 -> 79.9 / 87.3. Not a help to session 5's weights, so off.
      carry_returned: a tracked frame's image carry is the previous frame's image mask as the
        predictor returned it (the stride-4 logits upsampled along the image's edges,
        ``guided_upsampling.py``), taken back to stride 4 as a given mask prompt is stored
        (``model.mask_to_logits``), instead of the decoder's stride-4 logits (our addition, off by
        default). Why: a small car coming closer grows by a few per cent of its size a frame, under
        a stride-4 cell, and the decoder keeps a small mask's size (test 1:65: the mask stays at
        70-100 pixels while the car grows to 230), while the guided filter moves a boundary a pixel
        or two to where the colour changes; carried, that growth could add up frame by frame
        instead of being lost in the next decode. Measured (session 27, semi mask,
        image / LiDAR mIoU, off -> on): test (3 sequences) shipped 81.1 / 86.9 -> 81.3 / 90.3, a new
        run of the recipe 80.4 / 86.9 -> 81.5 / 89.0; but dev (12 sequences, the split options are
        chosen on) shipped 69.1 / 74.9 -> 69.1 / 73.9, the new run 68.9 / 75.6 -> 67.8 / 75.7. Not a
        gain where it is chosen, so off; the decoder, trained on its own stride-4 carries, reads a
        given-mask-like carry differently, and a model trained with it might not.
      image_size: the side of the square model image the predictor runs the model at (default: the
        config's ``test_image_size``, else its trained ``image_size``). Our addition: the camera image
        is resized to it, so a model trained at 256 can look at the 256 px camera at 320, where each
        object covers 1.56x as many tokens and mask cells. Session 5's weights, on val, semi-supervised
        image / LiDAR mIoU: first-frame mask 59.0 / 62.8 at 256 -> 65.0 / 69.0 at 320, box 55.3 / 59.3
        -> 59.9 / 61.7, 1 click 49.0 / 53.4 -> 51.3 / 55.4 (``model.TEST_SCALE`` has the sweep).
    """

    def __init__(self, model: SAM4DLite, device: str | torch.device = "cpu", bank_cls: type[MemoryBank] = MemoryBank,
                 non_overlap: bool | str = True, cross_rounds: int = CROSS_ROUNDS, cross_pickup: bool = True,
                 cross_refine: tuple[str, ...] = CROSS_REFINE, carry_blend: dict[str, float] | None = None,
                 lidar_support: float = LIDAR_SUPPORT, lift_clicks: bool = True, still_geometry: bool = True,
                 cluster_bound: bool = True, cluster_fill: bool = True, image_window: bool = False,
                 image_size: int | None = None, pickup_margin: float = PICKUP_MARGIN, carry_returned: bool = False):
        if isinstance(pickup_margin, bool) or not isinstance(pickup_margin, (int, float)) or not pickup_margin >= 0:
            raise ValueError(f"pickup_margin must be a number >= 0, got {pickup_margin!r}")
        if not isinstance(cross_rounds, (int, np.integer)) or cross_rounds < 0:
            raise ValueError(f"cross_rounds must be an int >= 0, got {cross_rounds!r}")
        both = all(m in model.modalities for m in ("img", "pts"))  # transfer needs both modalities
        self.bank_cls = bank_cls
        modes = {True: "track", False: "off", "track": "track", "output": "output", "off": "off"}
        if not isinstance(non_overlap, (bool, str)) or non_overlap not in modes:
            raise ValueError(f"non_overlap must be 'track', 'output', 'off' or a bool, got {non_overlap!r}")
        self.non_overlap = modes[non_overlap]
        self.cross_rounds = int(cross_rounds) if both else 0
        self.cross_pickup = bool(cross_pickup) and both
        self.pickup_margin = float(pickup_margin) if self.cross_pickup else 0.0
        bad = [m for m in cross_refine if m not in ("img", "pts")]
        if bad or isinstance(cross_refine, str):
            raise ValueError(f"cross_refine must be a tuple of modalities ('img', 'pts'), got {cross_refine!r}")
        self.cross_refine = tuple(cross_refine) if both else ()
        blend = dict(CARRY_BLEND if carry_blend is None else carry_blend)
        bad = {m: w for m, w in blend.items() if m not in ("img", "pts") or not 0 <= float(w) < 1}
        if bad:
            raise ValueError(f"carry_blend must map 'img' / 'pts' to a share in [0, 1), got {carry_blend!r}")
        self.carry_blend = {m: float(w) for m, w in blend.items() if m in model.modalities and w > 0}
        if isinstance(lidar_support, bool) or not isinstance(lidar_support, (int, float)) or not lidar_support >= 0:
            raise ValueError(f"lidar_support must be a share >= 0, got {lidar_support!r}")
        self.lidar_support = float(lidar_support) if both else 0.0
        if not isinstance(still_geometry, (bool, np.bool_)):
            raise ValueError(f"still_geometry must be a bool, got {still_geometry!r}")
        self.still_geometry = bool(still_geometry) and both
        if not isinstance(cluster_bound, (bool, np.bool_)):
            raise ValueError(f"cluster_bound must be a bool, got {cluster_bound!r}")
        self.cluster_bound = bool(cluster_bound) and both
        if not isinstance(cluster_fill, (bool, np.bool_)):
            raise ValueError(f"cluster_fill must be a bool, got {cluster_fill!r}")
        self.cluster_fill = bool(cluster_fill) and both
        if not isinstance(image_window, (bool, np.bool_)):
            raise ValueError(f"image_window must be a bool, got {image_window!r}")
        self.image_window = bool(image_window) and "img" in model.modalities
        if not isinstance(carry_returned, (bool, np.bool_)):
            raise ValueError(f"carry_returned must be a bool, got {carry_returned!r}")
        self.carry_returned = bool(carry_returned) and "img" in model.modalities
        self.lift_clicks = bool(lift_clicks) and both
        cfg = model.config
        self.image_size = int(image_size or cfg.test_image_size or cfg.image_size)
        if self.image_size <= 0 or self.image_size % 16:
            raise ValueError(f"image_size must be a positive multiple of 16, got {image_size}")
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.modalities = model.modalities

    @classmethod
    def from_checkpoint(cls, path: str | Path | None = None, device: str = "cpu", **kwargs) -> "SAM4DPredictor":
        """Load a checkpoint written by ``sam4d_lite.train`` (the shipped one when ``path`` is None);
        ``kwargs`` go to the constructor."""
        from .checkpoint import load_model

        return cls(load_model(path or DEFAULT_CHECKPOINT, device=device), device=device, **kwargs)

    # ------------------------------------------------------------------------------ state
    def init_state(self, sequence, camera: str = "FRONT", cache_size: int = 8) -> InferenceState:
        if "img" in self.modalities and camera not in sequence.cameras:
            raise ValueError(f"camera must be one of {list(sequence.cameras)}, got {camera!r}")
        if sequence.num_frames == 0:
            raise ValueError("sequence has no frames")
        for f in sequence.frames:
            geometry.check_rigid(f.lidar_to_world, f"frames[{f.index}].lidar_to_world")
            if len(f.points) == 0:
                raise ValueError(f"frames[{f.index}].points is an empty point cloud")
        if "img" in self.modalities:
            geometry.check_rigid(sequence.cameras[camera].camera_to_lidar, f"cameras[{camera!r}].camera_to_lidar")
        return InferenceState(sequence=sequence, camera=camera, num_frames=sequence.num_frames, cache_size=cache_size)

    def reset_state(self, state: InferenceState) -> None:
        """Forget every object, prompt and result (the frame features stay cached)."""
        state.objects.clear()

    def remove_object(self, state: InferenceState, obj_id: int) -> None:
        if obj_id not in state.objects:
            raise ValueError(f"obj_id {obj_id} is not tracked; tracked: {state.obj_ids}")
        del state.objects[obj_id]

    @torch.inference_mode()
    def frame_features(self, state: InferenceState, frame_idx: int) -> FrameFeatures:
        """The encoders' output for a frame, computed once and kept in an LRU cache."""
        self._check_frame(state, frame_idx)
        if frame_idx in state.features:
            state.features.move_to_end(frame_idx)
            return state.features[frame_idx]
        feats = self.model.encode_frame(FrameInput.from_sequence(state.sequence, frame_idx, state.camera),
                                        image_size=self.image_size)
        state.features[frame_idx] = feats
        while len(state.features) > state.cache_size:
            state.features.popitem(last=False)
        return feats

    # ------------------------------------------------------------------------------ prompts
    def _check_frame(self, state: InferenceState, frame_idx: int) -> None:
        if not isinstance(frame_idx, (int, np.integer)) or not 0 <= frame_idx < state.num_frames:
            raise ValueError(f"frame_idx must be an int in [0, {state.num_frames - 1}], got {frame_idx!r}")

    def _object(self, state: InferenceState, obj_id: int) -> ObjectState:
        if obj_id not in state.objects:
            cfg = self.model.config
            state.objects[obj_id] = ObjectState(obj_id, self.bank_cls(max_unprompted=cfg.max_unprompted,
                                                                      max_prompted=cfg.max_prompted))
        return state.objects[obj_id]

    def _to_model_pixels(self, uv: np.ndarray, state: InferenceState, name: str) -> torch.Tensor:
        cam = state.sequence.cameras[state.camera]
        W, H = cam.width, cam.height
        if (uv[:, 0] < -0.5).any() or (uv[:, 0] > W - 0.5).any() or (uv[:, 1] < -0.5).any() or (uv[:, 1] > H - 0.5).any():
            raise ValueError(f"`{name}` has pixels outside the {W}x{H} {state.camera} image: {uv.tolist()}")
        S = self.image_size
        return camera_to_model_pixels(torch.tensor(uv, dtype=torch.float32), S / W, S / H)

    def add_new_points_or_box(self, state: InferenceState, frame_idx: int, obj_id: int, points=None, labels=None,
                              box=None, modality: str = "img", clear_old_points: bool = True):
        """Add clicks and/or a box for one object on one frame and segment that frame.

        ``points``: (P, 2) pixels for img, (P, 3) metres for pts; ``labels``: (P,) 1 positive, 0
        negative; ``box``: img ``[x_min, y_min, x_max, y_max]`` pixels, pts two BEV corners
        ``[[x_min, y_min], [x_max, y_max]]`` metres. Returns ``(frame_idx, obj_ids, logits)`` for
        every object on that frame, like SAM2.
        """
        check_modality(modality)
        if modality not in self.modalities:
            raise ValueError(f"modality {modality!r} is not handled by this model (it has {self.modalities})")
        self._check_frame(state, frame_idx)
        if points is None and box is None:
            raise ValueError("give `points` (with `labels`) or `box`")
        mp = ModalityPrompt()
        if points is not None:
            pts = _as_float_array(points, "points", (2,) if modality == "img" else (3,))
            if labels is None:
                raise ValueError("`labels` is required with `points`")
            lab = np.asarray(labels).reshape(-1)
            if lab.shape[0] != pts.shape[0]:
                raise ValueError(f"`labels` must have one entry per point ({pts.shape[0]}), got {lab.shape[0]}")
            if not np.isin(lab, (0, 1)).all():
                raise ValueError(f"`labels` must be 0 (negative) or 1 (positive), got {np.unique(lab).tolist()}")
            mp.points = self._to_model_pixels(pts, state, "points") if modality == "img" else torch.tensor(pts, dtype=torch.float32)
            mp.labels = torch.as_tensor(lab, dtype=torch.long)
        if box is not None:
            b = _as_float_array(np.asarray(box, dtype=np.float64).reshape(2, 2), "box", (2,))
            if (b[1] < b[0]).any():
                raise ValueError(f"`box` corners are swapped: expected [[x_min, y_min], [x_max, y_max]], got {b.tolist()}")
            mp.box = self._to_model_pixels(b, state, "box") if modality == "img" else torch.tensor(b, dtype=torch.float32)
        obj = self._object(state, obj_id)
        prompt = obj.prompts.get(frame_idx) or ObjectPrompt()
        old = prompt.by_modality.get(modality)
        if not clear_old_points and old is not None and old.points is not None:
            if mp.points is not None:
                mp.points, mp.labels = torch.cat([old.points, mp.points]), torch.cat([old.labels, mp.labels])
            else:
                mp.points, mp.labels = old.points, old.labels
            mp.box = mp.box if mp.box is not None else old.box
        prompt.by_modality[modality] = mp
        obj.prompts[frame_idx] = prompt
        return self._segment_prompted(state, frame_idx, obj, refine=not clear_old_points)

    def add_new_mask(self, state: InferenceState, frame_idx: int, obj_id: int, mask, modality: str = "img"):
        """Add a mask prompt: (H, W) bool for img (camera pixels), (N,) bool per point for pts.
        As in SAM2, the given mask is kept as that modality's output on this frame."""
        check_modality(modality)
        self._check_frame(state, frame_idx)
        m = torch.as_tensor(np.asarray(mask)).float()
        fr = state.sequence.frames[frame_idx]
        if modality == "img":
            cam = state.sequence.cameras[state.camera]
            if tuple(m.shape) != (cam.height, cam.width):
                raise ValueError(f"`mask` must be ({cam.height}, {cam.width}) for img, got {tuple(m.shape)}")
            if self.still_geometry:  # kept only for still_geometry's anchor
                self._object(state, obj_id).given_img[frame_idx] = m > 0.5
            S = self.image_size
            m = F.interpolate(m[None, None], size=(S, S), mode="bilinear", align_corners=False)[0, 0]
        elif tuple(m.shape) != (len(fr.points),):
            raise ValueError(f"`mask` must be ({len(fr.points)},) for pts, got {tuple(m.shape)}")
        obj = self._object(state, obj_id)
        prompt = obj.prompts.get(frame_idx) or ObjectPrompt()
        prompt.by_modality[modality] = ModalityPrompt(mask=m)
        obj.prompts[frame_idx] = prompt
        return self._segment_prompted(state, frame_idx, obj, refine=False)

    @torch.inference_mode()
    def _segment_prompted(self, state: InferenceState, frame_idx: int, obj: ObjectState, refine: bool):
        frame = self.frame_features(state, frame_idx)
        prompt = obj.prompts[frame_idx]
        # The decoder's prompt for this call: the stored prompt, plus (for a correction click) the
        # previous logits of this frame as a dense prompt, as SAM does — in every modality the
        # object was found in, not only the clicked one (a click in the image must refine the LiDAR
        # mask too, not replace it with what the click alone implies; the trainer's corrective
        # prompts do the same). Not stored: the next click must see the newest logits, not these.
        call = _copy_prompt(prompt)
        if refine and frame_idx in obj.results:
            res = obj.results[frame_idx]
            for m in self.modalities:
                mp = call.by_modality.get(m)
                if mp is not None and mp.mask is not None:
                    continue  # a given mask stays as given
                if mp is None and res.object_score[m] <= 0:
                    continue  # judged absent there: nothing to refine
                call.get(m).mask = self._prev_mask_prompt(m, res.logits[m].float().to(self.device), frame)
        cond = self.model.condition(frame, [obj.bank.select(frame_idx)])  # shared by every pass below
        out, override = self._decode_prompted(frame, prompt, call, cond)
        # Cross-modal rounds for a fresh prompt in one modality only. A correction of a frame that
        # already has masks refines those (above) and keeps its other modality's mask: measured, the
        # rounds there replaced a good tracked mask by the moved one (Fig. 6 online fell 42 -> 33).
        unprompted = self._unprompted(prompt)
        fresh = not (refine and frame_idx in obj.results)
        last = None
        for r in range(self.cross_rounds if unprompted and fresh else 0):
            call = self._cross_prompt(prompt, out, frame, into=None if r else unprompted)
            if call is None or (last is not None and _same_masks(call, last)):
                break  # nothing to move, or the same input again (a given mask moves the same each round)
            out, override = self._decode_prompted(frame, prompt, call, cond)
            last = call
        if not fresh and (self.cluster_bound or self.cluster_fill):
            self._bound_correction(frame, prompt, out, obj.results[frame_idx])
        entry = self.model.encode_memory(frame, out, is_prompted=True, masks=override or None)[0]
        obj.bank.add(entry)
        obj.results[frame_idx] = self._result(out, 0, is_prompted=True)
        if self.still_geometry and frame_idx in obj.given_img:
            self._set_anchor(state, obj, frame_idx)
        return self._frame_outputs(state, frame_idx)

    def _set_anchor(self, state: InferenceState, obj: ObjectState, frame_idx: int) -> None:
        """``still_geometry``: remember the object's given image mask on this prompted frame, its
        LiDAR points there (its given LiDAR mask, else the points the image mask shows,
        ``mask_carry.mask_points``) and whether it is narrower than ``STILL_THIN`` cells."""
        points = torch.as_tensor(np.asarray(state.sequence.frames[frame_idx].points))
        given = obj.given_img[frame_idx].cpu()
        lidar = obj.prompts[frame_idx].by_modality.get("pts")
        if lidar is not None and lidar.mask is not None:
            pts = points[lidar.mask.cpu() > 0.5]
        else:
            cam = state.sequence.cameras[state.camera]
            pts = mask_points(given, points, torch.as_tensor(np.asarray(cam.K)),
                              torch.as_tensor(np.asarray(cam.camera_to_lidar)))
        cell = 4 * given.shape[1] / self.image_size  # a stride-4 cell of the model image, in camera pixels
        obj.anchor = (frame_idx, given, pts, mask_width(given) < STILL_THIN * cell)

    def _decode_prompted(self, frame: FrameFeatures, prompt: ObjectPrompt, call: ObjectPrompt, cond):
        """One decoder pass of a prompted frame on its conditioned tokens ``cond``; a mask prompt is
        the output, as SAM2 does. Returns the output and those given masks as logits (what the
        memory encoder must see)."""
        if self.lift_clicks:
            call = self._lifted(call, frame)
        out = self.model.decode(frame, [call], cond, multimask=self._multimask(call))
        override = {}
        for m in self.modalities:
            mp = prompt.by_modality.get(m)
            if mp is not None and mp.mask is not None and mp.points is None and mp.box is None:
                override[m] = mask_to_logits(m, mp.mask, frame)[None]
        for m, v in override.items():
            out.masks[m] = v
            out.object_score[m] = torch.full_like(out.object_score[m], 10.0)
        return out, override

    def _lifted(self, call: ObjectPrompt, frame: FrameFeatures) -> ObjectPrompt:
        """``lift_clicks``: ``call`` plus its image clicks lifted to LiDAR clicks, when it has no LiDAR
        click or box of its own (a copy; ``call`` itself as it is otherwise)."""
        img, pts = call.by_modality.get("img"), call.by_modality.get("pts")
        if img is None or img.points is None or (pts is not None and (pts.points is not None or pts.box is not None)):
            return call
        xyz, which = lift_clicks(img.points, frame)
        if not len(which):
            return call
        call = _copy_prompt(call)
        call.get("pts").points, call.get("pts").labels = xyz, img.labels[which]
        return call

    def _unprompted(self, prompt: ObjectPrompt) -> tuple[str, ...]:
        """The modalities ``prompt`` gives nothing in (no click, box or mask)."""
        return tuple(m for m in self.modalities if prompt.by_modality.get(m) is None or prompt.by_modality[m].is_empty())

    def _cross_prompt(self, prompt: ObjectPrompt, out: TrackOutput, frame: FrameFeatures,
                      into: tuple[str, ...] | None = None) -> ObjectPrompt | None:
        """The user's prompt plus, as the dense prompt of each modality in ``into`` (all if None),
        the other modality's mask in ``out`` moved across (``mask_transfer.py``); a given mask
        stays. None if nothing moves."""
        call, moved = _copy_prompt(prompt), False
        for m in self.modalities if into is None else into:
            src = other(m)
            if call.get(m).mask is not None or float(out.object_score[src][0]) <= 0:
                continue
            probs = torch.sigmoid(out.masks[src][:1].float())
            if holds_object(probs):
                call.get(m).mask = transfer(probs, src, m, frame)[0]
                moved = True
        return call if moved else None

    def _multimask(self, prompt: ObjectPrompt) -> bool:
        # SAM: a single click is ambiguous, so return the best of several candidates.
        clicks = sum(len(p.points) for p in prompt.by_modality.values() if p.points is not None)
        others = any(p.box is not None or p.mask is not None for p in prompt.by_modality.values())
        return clicks == 1 and not others

    def _prev_mask_prompt(self, m: str, logits: torch.Tensor, frame: FrameFeatures) -> torch.Tensor:
        """Previous logits as a dense prompt (the mask downsamplers accept any resolution)."""
        return torch.sigmoid(logits)

    def _result(self, out: TrackOutput, b: int, is_prompted: bool) -> FrameResult:
        return FrameResult(logits={m: out.masks[m][b].detach().to("cpu", torch.float16) for m in self.modalities},
                           object_score={m: float(out.object_score[m][b]) for m in self.modalities},
                           is_prompted=is_prompted)

    # ------------------------------------------------------------------------------ outputs
    def _frame_outputs(self, state: InferenceState, frame_idx: int):
        """(frame_idx, obj_ids, {m: logits}) at the camera's resolution / per point, for every object."""
        frame = self.frame_features(state, frame_idx)
        obj_ids = state.obj_ids
        out = {}
        for m in self.modalities:
            shape = frame.camera.orig_hw if m == "img" else (frame.num_points,)
            full = torch.full((len(obj_ids), *shape), NO_OBJ_LOGIT)  # no result, or judged absent here
            rows = [(r, state.objects[oid].results.get(frame_idx)) for r, oid in enumerate(obj_ids)]
            rows = [(r, res) for r, res in rows if res is not None and res.object_score[m] > 0]
            if rows:
                lg = torch.stack([res.logits[m].float() for _, res in rows]).to(self.device)
                if self.non_overlap == "output":  # the propagated objects, as "track" constrains them
                    tracked = torch.tensor([not res.is_prompted for _, res in rows], device=self.device)
                    lg = non_overlapping(lg, tracked)
                if m == "img":  # all objects at once: the guided filter's image terms are shared
                    lg = self.model.upsample_image_logits(lg, frame)
                full[[r for r, _ in rows]] = lg.cpu()
            if m == "img" and self.still_geometry:
                self._add_still(state, frame, obj_ids, full)
            out[m] = full
        return frame_idx, obj_ids, out

    def _add_still(self, state: InferenceState, frame: FrameFeatures, obj_ids: list[int], full: torch.Tensor) -> None:
        """``still_geometry``: each still object's anchored image mask moved onto this frame, added to
        its camera-resolution logits ``full`` (B, H, W); in place. Not on a frame the user prompted
        that object on: there the user's prompt says what the object is (a negative click must be
        able to take pixels away)."""
        cam = state.sequence.cameras[state.camera]
        K, c2l = torch.as_tensor(np.asarray(cam.K)), torch.as_tensor(np.asarray(cam.camera_to_lidar))
        for r, oid in enumerate(obj_ids):
            a = state.objects[oid].anchor
            if a is None or frame.frame_idx in state.objects[oid].prompts or not len(a[2]):
                continue
            pose0 = torch.as_tensor(np.asarray(state.sequence.frames[a[0]].lidar_to_world))
            moved = still_mask(a[1].numpy(), a[2], pose0, frame.lidar_to_world.cpu(), frame.points.cpu(), K, c2l)
            if moved is None:
                continue
            if a[3]:  # a post: its moved mask alone
                full[r] = torch.where(moved, full[r].clamp(min=STILL_LOGIT), full[r].clamp(max=-STILL_LOGIT))
            else:
                full[r][moved] = torch.clamp(full[r][moved], min=STILL_LOGIT)

    def _carried(self, state: InferenceState, prev_idx: int, objs: list[ObjectState], frame: FrameFeatures):
        """The previous tracked frame's masks of ``objs`` carried onto ``frame`` (``mask_carry.py``);
        None for an object without a result there."""
        have = [o for o in objs if prev_idx in o.results]
        prompts = {}
        if have:  # a result on prev_idx means it is a frame of the sequence
            prev = self.frame_features(state, prev_idx)
            res = [o.results[prev_idx] for o in have]
            masks = {m: torch.stack([r.logits[m].float() for r in res]).to(self.device) for m in self.modalities}
            scores = {m: torch.tensor([r.object_score[m] for r in res], device=self.device) for m in self.modalities}
            if self.carry_returned:  # the image masks as returned, re-expressed as a given mask is stored
                masks["img"] = mask_to_logits("img", self.model.upsample_image_logits(masks["img"], prev) > 0, prev)
            prompts = dict(zip((o.obj_id for o in have), self.model.carry_prompts(prev, masks, scores, frame)))
        carried = [prompts.get(o.obj_id) for o in objs]
        picked = [self._pick_up(p, frame) if self.cross_pickup else () for p in carried]
        return carried, picked

    def _pick_up(self, carried: ObjectPrompt | None, frame: FrameFeatures) -> tuple[str, ...]:
        """An empty carry (judged absent there on the previous frame) takes the other modality's
        carried mask moved across, when that one holds the object (``mask_transfer.py``); in place.
        Returns the modalities that took one."""
        if carried is None:
            return ()
        took = []
        for m in self.modalities:
            mine, theirs = carried.by_modality[m].mask, carried.by_modality[other(m)].mask
            if float(mine.max()) <= 0.5 and holds_object(theirs):
                carried.by_modality[m].mask = transfer(theirs[None], other(m), m, frame)[0]
                took.append(m)
        return tuple(took)

    def _accept_pickup(self, out: TrackOutput, picked: list[tuple[str, ...]]) -> None:
        """``pickup_margin``: the first-pass object score of a modality whose carry was picked up
        from the other modality, raised by the margin; in place."""
        for b, mods in enumerate(picked):
            for m in mods:
                out.object_score[m][b] = out.object_score[m][b] + self.pickup_margin

    def _cross_refine(self, frame: FrameFeatures, out: TrackOutput, cond) -> TrackOutput:
        """A tracked frame decoded a second time, each modality's dense prompt the max of its own
        first-pass mask and the other modality's moved across (``mask_transfer.py``); the modalities
        in ``cross_refine`` take the second pass's output, the others keep the first."""
        present = {m: out.object_score[m] > 0 for m in self.modalities}
        probs = {m: torch.sigmoid(out.masks[m].float()) * _rows(present[m], out.masks[m]) for m in self.modalities}
        dense = {}
        for m in self.modalities:
            src = other(m)
            holds = holds_objects(probs[src])
            dense[m] = torch.maximum(probs[m], transfer(probs[src], src, m, frame) * _rows(holds, probs[m]))
        B = out.object_score[self.modalities[0]].shape[0]
        prompts = [ObjectPrompt({m: ModalityPrompt(mask=dense[m][b]) for m in self.modalities}) for b in range(B)]
        again = self.model.decode(frame, prompts, cond)  # memory attention does not depend on the prompts
        for m in self.modalities:
            if m not in self.cross_refine:
                for name in ("masks", "all_masks", "iou", "best", "object_score", "obj_ptr"):
                    getattr(again, name)[m] = getattr(out, name)[m]
        return again

    def _bound_lidar(self, frame: FrameFeatures, out: TrackOutput, carried: list[ObjectPrompt | None]) -> None:
        """``cluster_bound`` and ``cluster_fill``: each tracked LiDAR mask less its points on surfaces
        its carry does not reach, lowered to at most -10 as ``non_overlapping`` lowers a lost point,
        and plus the rest of the surfaces it mostly holds, raised to at least ``FILL_LOGIT``
        (``mask_carry.bound_clusters``); in place. The seeds: the carried LiDAR mask's points and
        the carried image mask moved into the LiDAR; an object with fewer than ``MIN_SOURCE`` of
        them, or judged absent from the LiDAR, keeps its mask."""
        for b, c in enumerate(carried):
            if c is None or float(out.object_score["pts"][b]) <= 0:
                continue
            seeds = c.by_modality["pts"].mask > 0.5
            img = c.by_modality["img"].mask
            if holds_object(img):
                seeds = seeds | (transfer(img[None].float(), "img", "pts", frame)[0] > 0.5)
            self._bound_row(frame, out.masks["pts"][b], seeds)

    def _bound_image(self, out: TrackOutput, carried: list[ObjectPrompt | None]) -> None:
        """``image_window``: each tracked image mask's cells outside its carry's window
        (``mask_carry.carry_window``) lowered to at most -10, as ``_bound_lidar`` lowers a dropped
        point; in place. An object whose carry holds no cell over 0.5 keeps its mask."""
        for b, c in enumerate(carried):
            if c is None:
                continue
            window = carry_window(c.by_modality["img"].mask)
            if window is not None:
                lg = out.masks["img"][b]
                lg[~window] = lg[~window].clamp(max=-10.0)

    def _bound_row(self, frame: FrameFeatures, lg: torch.Tensor, seeds: torch.Tensor) -> None:
        """One object's LiDAR logits ``lg`` (N,), bounded and filled from ``seeds`` (N,) bool; in
        place, and not at all from fewer than ``MIN_SOURCE`` seeds."""
        if int(seeds.sum()) < MIN_SOURCE:
            return
        drop, fill = bound_clusters(lg > 0, seeds, frame.points)
        if self.cluster_bound:
            lg[drop] = lg[drop].clamp(max=-10.0)
        if self.cluster_fill:
            lg[fill] = lg[fill].clamp(min=FILL_LOGIT)

    def _bound_correction(self, frame: FrameFeatures, prompt: ObjectPrompt, out: TrackOutput,
                          before: FrameResult) -> None:
        """``cluster_bound`` and ``cluster_fill`` on a corrected frame (one that had masks) whose
        prompt gives nothing in the LiDAR: the re-decoded LiDAR mask, bounded and filled from the
        frame's LiDAR mask ``before`` the correction, as a tracked mask is from its carry; in place.

        An image click there refines the LiDAR mask through its dense prompt (the mask before), and
        the re-decoded mask spread onto the surfaces around the object as a tracked one does. On the
        offline protocol (Fig. 6: a click on the worst frame, 6 sequences, 36 objects), image / LiDAR
        mIoU at 2, 3 and 4 prompted frames: val 63.5 / 62.8, 65.6 / 64.0, 67.1 / 64.6 -> 64.7 / 65.7,
        66.8 / 66.9, 68.3 / 67.4; dev 60.4 / 69.1, 61.9 / 72.4, 63.3 / 73.6 -> 60.6 / 69.0, 62.0 /
        72.4, 63.4 / 73.7. Bounding only the stored result (the memory encoding the decoder's mask)
        gave the same at 4 frames."""
        if "pts" not in self._unprompted(prompt) or before.object_score["pts"] <= 0:
            return
        if float(out.object_score["pts"][0]) <= 0:
            return
        lg = out.masks["pts"][0]
        self._bound_row(frame, lg, before.logits["pts"].to(lg.device) > 0)

    def _add_lidar_support(self, frame: FrameFeatures, out: TrackOutput) -> None:
        """``lidar_support``: the image logits of the objects present in both modalities, whose LiDAR
        mask holds the object, plus the share of ``mask_transfer.lidar_support``; in place."""
        probs = torch.sigmoid(out.masks["pts"].float())
        rows = (out.object_score["img"] > 0) & (out.object_score["pts"] > 0) & holds_objects(probs)
        if bool(rows.any()):
            say = lidar_support(probs[rows], frame).to(out.masks["img"].dtype)
            out.masks["img"][rows] = out.masks["img"][rows] + self.lidar_support * say

    @torch.inference_mode()
    def propagate_in_video(self, state: InferenceState, start_frame_idx: int | None = None, reverse: bool = False,
                           max_frame_num_to_track: int | None = None) -> Iterator[tuple[int, list[int], dict]]:
        """Track every prompted object through the sequence, yielding each frame's outputs.

        Starts at the earliest prompted frame (the latest when ``reverse``). An object is tracked
        from its first prompt on; prompted frames keep their prompted result, as in SAM2.
        """
        if not state.objects or all(not o.prompts for o in state.objects.values()):
            raise ValueError("add a prompt (add_new_points_or_box or add_new_mask) before propagating")
        firsts = [o.first_prompted() for o in state.objects.values() if o.prompts]
        lasts = [max(o.prompts) for o in state.objects.values() if o.prompts]
        if start_frame_idx is None:
            start_frame_idx = max(lasts) if reverse else min(firsts)
        self._check_frame(state, start_frame_idx)
        step = -1 if reverse else 1
        end = -1 if reverse else state.num_frames
        if max_frame_num_to_track is not None:
            end = max(-1, min(state.num_frames, start_frame_idx + step * (max_frame_num_to_track + 1)))
        for t in range(start_frame_idx, end, step):
            frame = self.frame_features(state, t)
            todo = []
            for obj in state.objects.values():
                if t in obj.prompts:
                    continue  # keeps its prompted result
                started = any((f <= t) if not reverse else (f >= t) for f in obj.prompts)
                if started:
                    todo.append(obj)
                else:
                    obj.results.pop(t, None)
            if todo:
                prompts, picked = self._carried(state, t - step, todo, frame)
                cond = self.model.condition(frame, [o.bank.select(t, reverse) for o in todo])
                out = self.model.decode(frame, prompts, cond)
                if self.pickup_margin:
                    self._accept_pickup(out, picked)
                bound = self.cluster_bound or self.cluster_fill
                if bound:  # first: the image's second pass is prompted with the bounded LiDAR mask
                    self._bound_lidar(frame, out, prompts)
                if self.image_window:  # and with the windowed image mask
                    self._bound_image(out, prompts)
                if self.cross_refine:
                    out = self._cross_refine(frame, out, cond)
                    if bound and "pts" in self.cross_refine:  # the LiDAR took its second pass: bound that
                        self._bound_lidar(frame, out, prompts)
                    if self.image_window and "img" in self.cross_refine:
                        self._bound_image(out, prompts)
                if self.lidar_support:
                    self._add_lidar_support(frame, out)
                if self.carry_blend:
                    blend_carry(out.masks, prompts, self.carry_blend)
                if self.non_overlap == "track":
                    out.masks = {m: non_overlapping(lg, out.object_score[m] > 0) for m, lg in out.masks.items()}
                entries = self.model.encode_memory(frame, out, is_prompted=False)
                for b, (obj, entry) in enumerate(zip(todo, entries)):
                    obj.bank.add(entry)
                    obj.results[t] = self._result(out, b, is_prompted=False)
            yield self._frame_outputs(state, t)


def _rows(flags: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(B,) flags as a float tensor that broadcasts over ``like`` (B, ...)."""
    return flags.to(like.dtype).view(-1, *[1] * (like.ndim - 1))


def _copy_prompt(prompt: ObjectPrompt) -> ObjectPrompt:
    """A shallow copy whose per-modality prompts can be given another dense mask."""
    return ObjectPrompt({m: ModalityPrompt(p.points, p.labels, p.box, p.mask) for m, p in prompt.by_modality.items()})


def _same_masks(a: ObjectPrompt, b: ObjectPrompt) -> bool:
    """Whether two prompts carry the same dense masks in every modality."""
    if a.by_modality.keys() != b.by_modality.keys():
        return False
    for m, p in a.by_modality.items():
        q = b.by_modality[m]
        if (p.mask is None) != (q.mask is None) or (p.mask is not None and not torch.equal(p.mask, q.mask)):
            return False
    return True


def blend_carry(masks: dict[str, torch.Tensor], carried: list[ObjectPrompt | None], shares: dict[str, float]) -> None:
    """``masks[m][b] = (1 - w) * masks[m][b] + w * logit(carried mask)`` for ``w = shares[m]``, in
    place, for the objects whose carried mask in m holds the object (a probability above 0.5
    somewhere); the others (no carry, or judged absent on the previous frame) keep their logits.
    ``masks[m]`` (B, ...) logits, ``carried[b]`` object b's carried prompt (``_carried``)."""
    for m, w in shares.items():
        rows = [b for b, p in enumerate(carried)
                if p is not None and m in p.by_modality and p.by_modality[m].mask is not None
                and float(p.by_modality[m].mask.max()) > 0.5]
        if not rows:
            continue
        prob = torch.stack([carried[b].by_modality[m].mask for b in rows]).to(masks[m])
        prior = torch.logit(prob.clamp(CARRY_PROB_CLAMP, 1 - CARRY_PROB_CLAMP))
        masks[m][rows] = (1 - w) * masks[m][rows] + w * prior


def non_overlapping(logits: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
    """B objects' logits (B, ...) with every cell / point left positive for at most one object.

    Among the objects judged present (``present`` (B,) bool; an absent one's output is
    ``NO_OBJ_LOGIT`` anyway and does not compete), the one with the highest logit keeps each
    element; the others' logits there are clamped to at most -10 (SAM2's
    ``_apply_non_overlapping_constraints``). Absent objects are returned unchanged.
    """
    if logits.shape[0] < 2 or int(present.sum()) < 2:
        return logits
    contest = logits.masked_fill(~present.view(-1, *[1] * (logits.ndim - 1)), float("-inf"))
    winner = contest.argmax(dim=0, keepdim=True)
    keep = torch.arange(logits.shape[0], device=logits.device).view(-1, *[1] * (logits.ndim - 1)) == winner
    keep = keep | ~present.view(-1, *[1] * (logits.ndim - 1))
    return torch.where(keep, logits, logits.clamp(max=-10.0))
