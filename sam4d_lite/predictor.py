"""The interactive predictor: SAM2's API, for camera and LiDAR streams (paper Sec. 3, the PMS task).

    predictor = SAM4DPredictor.from_checkpoint()          # the shipped checkpoint
    state = predictor.init_state(sequence)                 # a generated or loaded sequence
    predictor.add_new_points_or_box(state, frame_idx=0, obj_id=1, points=[[120, 140]], labels=[1])
    for frame_idx, obj_ids, logits in predictor.propagate_in_video(state):
        logits["img"]  # (n_obj, H, W) camera-pixel logits
        logits["pts"]  # (n_obj, N) per-LiDAR-point logits

This is the paper's predictor (Sec. 4.2, run as SAM2's video predictor). A prompted frame is
decoded from its prompt, on tokens conditioned by the object's memory; a given mask is that
frame's output, as in SAM2. A tracked frame has no prompt: it is decoded from MCMA's
memory-conditioned tokens alone (Eq. 6-9), and the decoder's masks are returned, upsampled to
the camera's resolution, with SAM2's non-overlap constraint between objects. Each result goes
into the object's memory bank. What the kit adds beyond the paper is passed as one
``extras.Extras`` object, every rule off unless asked for.

Prompts come in either modality (``modality="img"``: pixels of the camera image; ``"pts"``:
metres in the LiDAR frame, a box as two bird's-eye-view corners) and always return masks in
every modality. Both modalities of one object on one frame are given by two calls (the second
call's ``clear_old_points`` only clears prompts of its own modality). An object not visible in a
modality on a frame gets a low object score there and its logits are ``NO_OBJ_LOGIT``.

The state is a typed ``InferenceState`` (SAM2's ``inference_state`` is a dict of some twenty
untyped keys). The encoders run once per frame; their features are kept in an LRU cache.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
import torch.nn.functional as F

from .modeling import geometry
from .extras import Extras, lifted_prompt
from .guided_upsampling import GuidedFilter
from .modeling.memory import MemoryBank
from .modeling.frame import NO_OBJ_LOGIT, FrameFeatures, FrameInput, TrackOutput, camera_to_model_pixels
from .modeling.model import SAM4DLite, mask_to_logits
from .modeling.prompts import ModalityPrompt, ObjectPrompt, check_modality

DEFAULT_CHECKPOINT = Path(__file__).parent / "checkpoints" / "sam4d_lite.pt"
# Tracked frames this far behind the newest keep their logits as int8 (``FrameResult.compact``):
# past the memory bank's window nothing reads them but a later query of that frame.
RESULT_WINDOW = 16


@dataclass
class FrameResult:
    """One object's prediction on one frame: stride-4 image logits (4h, 4w), per-point logits
    (N,), both float16 to keep long sequences small, and the object score logit per modality."""

    logits: dict[str, torch.Tensor]
    object_score: dict[str, float]
    is_prompted: bool

    def compact(self) -> None:
        """The logits as int8, each rounded away from zero and clamped to +-20: the stored mask (the
        sign of every stride-4 cell and point) is kept, in half the float16 size; a later query
        upsamples the rounded image logits, so its boundary pixels may differ. A 1,000-frame sequence then holds ~60 KB a frame
        per object instead of ~120 KB (``bench/long_sequence.py``)."""
        for m, lg in self.logits.items():
            if lg.dtype != torch.int8:
                x = lg.float()
                self.logits[m] = (torch.sign(x) * x.abs().round().clamp(1, 20)).to(torch.int8)


@dataclass
class ObjectState:
    """Everything the predictor knows of one object: its prompts per frame, memory and results."""

    obj_id: int
    bank: MemoryBank
    prompts: dict[int, ObjectPrompt] = field(default_factory=dict)
    results: dict[int, FrameResult] = field(default_factory=dict)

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
        memory rule; notebook 09).
      non_overlap: SAM2's non-overlap constraint on the returned masks (each pixel / point
        positive for at most one object).
      extras: the kit's additions to the paper (``extras.Extras``); None: the paper's predictor.
    """

    def __init__(self, model: SAM4DLite, device: str | torch.device = "cpu", bank_cls: type[MemoryBank] = MemoryBank,
                 non_overlap: bool = True, extras: Extras | None = None):
        if extras is not None and not isinstance(extras, Extras):
            raise ValueError(f"extras must be an extras.Extras (or None), got {type(extras).__name__}")
        if not isinstance(non_overlap, (bool, np.bool_)):
            raise ValueError(f"non_overlap must be a bool, got {non_overlap!r}")
        self.extras = extras or Extras()
        self.non_overlap = bool(non_overlap)
        self.bank_cls = bank_cls
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.modalities = model.modalities
        self.image_size = model.config.image_size

    @classmethod
    def from_checkpoint(cls, path: str | Path | None = None, device: str = "cpu", **kwargs) -> "SAM4DPredictor":
        """Load a checkpoint written by ``sam4d_lite.train`` (the shipped one when ``path`` is None);
        ``kwargs`` go to the constructor."""
        from .checkpoint import load_model

        return cls(load_model(path or DEFAULT_CHECKPOINT, device=device), device=device, **kwargs)

    def options(self) -> dict:
        """Every option of this predictor and its value (what ``evaluate --json`` records)."""
        return {"non_overlap": self.non_overlap, "bank_cls": self.bank_cls.__name__,
                "image_size": self.image_size, "extras": self.extras.to_dict()}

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
        feats = self.model.encode_frame(FrameInput.from_sequence(state.sequence, frame_idx, state.camera))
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
        if modality not in self.modalities:
            raise ValueError(f"modality {modality!r} is not handled by this model (it has {self.modalities})")
        self._check_frame(state, frame_idx)
        m = torch.as_tensor(np.asarray(mask)).float()
        fr = state.sequence.frames[frame_idx]
        if modality == "img":
            cam = state.sequence.cameras[state.camera]
            if tuple(m.shape) != (cam.height, cam.width):
                raise ValueError(f"`mask` must be ({cam.height}, {cam.width}) for img, got {tuple(m.shape)}")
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
        """Decode a prompted frame and store it in the object's memory as a prompted entry."""
        frame = self.frame_features(state, frame_idx)
        prompt = obj.prompts[frame_idx]
        call = ObjectPrompt({m: ModalityPrompt(p.points, p.labels, p.box, p.mask) for m, p in prompt.by_modality.items()})
        if refine and frame_idx in obj.results:
            # A correction click: the frame's previous logits are the dense prompt (SAM's iterative
            # refinement), in every modality the object was found in, so that a click in one
            # modality refines the other's mask instead of replacing it.
            res = obj.results[frame_idx]
            for m in self.modalities:
                mp = call.by_modality.get(m)
                if (mp is not None and mp.mask is not None) or (mp is None and res.object_score[m] <= 0):
                    continue
                call.get(m).mask = torch.sigmoid(res.logits[m].float().to(self.device))
        if self.extras.lift_clicks and "pts" in self.modalities:
            call = lifted_prompt(call, frame)
        cond = self.model.condition(frame, [obj.bank.select(frame_idx)])
        out = self.model.decode(frame, [call], cond, multimask=_single_click(call))
        given = {}
        for m, mp in prompt.by_modality.items():
            if mp.mask is not None and mp.points is None and mp.box is None:
                given[m] = mask_to_logits(m, mp.mask, frame)[None]
                out.masks[m] = given[m]
                out.object_score[m] = torch.full_like(out.object_score[m], 10.0 if bool(mp.mask.any()) else -10.0)
        obj.bank.add(self.model.encode_memory(frame, out, is_prompted=True, masks=given or None)[0])
        obj.results[frame_idx] = _result(out, 0, is_prompted=True)
        return self._frame_outputs(state, frame_idx)

    # ------------------------------------------------------------------------------ tracking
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
                if any((f <= t) if not reverse else (f >= t) for f in obj.prompts):
                    todo.append(obj)
                else:
                    obj.results.pop(t, None)
            if todo:
                self._track(frame, t, todo, reverse)
            yield self._frame_outputs(state, t)

    def _track(self, frame: FrameFeatures, t: int, objs: list[ObjectState], reverse: bool) -> None:
        """One tracked frame for several objects: memory attention, then the decoder with no prompt."""
        cond = self.model.condition(frame, [o.bank.select(t, reverse) for o in objs])
        out = self.model.decode(frame, [None] * len(objs), cond)
        if self.extras.memory_non_overlap:
            out.masks = {m: non_overlapping(lg, out.object_score[m] > 0) for m, lg in out.masks.items()}
        for b, (obj, entry) in enumerate(zip(objs, self.model.encode_memory(frame, out, is_prompted=False))):
            obj.bank.add(entry)
            obj.results[t] = _result(out, b, is_prompted=False)
            old = obj.results.get(t + RESULT_WINDOW if reverse else t - RESULT_WINDOW)
            if old is not None and not old.is_prompted:
                old.compact()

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
                if self.non_overlap:
                    lg = non_overlapping(lg, torch.ones(len(rows), dtype=torch.bool, device=lg.device))
                if m == "img":
                    lg = self.upsample_image_logits(lg, frame)
                full[[r for r, _ in rows]] = lg.cpu()
            out[m] = full
        return frame_idx, obj_ids, out

    def upsample_image_logits(self, logits: torch.Tensor, frame: FrameFeatures) -> torch.Tensor:
        """(B, 4h, 4w) stride-4 logits -> (B, H, W) at the camera's resolution: bilinear (SAM2), or
        with ``Extras.guided_upsampling`` the probabilities guided-filtered along the image's edges
        and returned as logits."""
        H, W = frame.camera.orig_hw
        up = F.interpolate(logits[:, None], size=(H, W), mode="bilinear", align_corners=False)[:, 0]
        ex = self.extras
        if not ex.guided_upsampling or frame.guide is None or len(up) == 0:
            return up
        filt = frame.cache("guided_filter", lambda: GuidedFilter(frame.guide, ex.guided_radius, ex.guided_eps))
        q = filt(torch.sigmoid(up).cpu(), support=1e-3).to(up.device)
        return torch.logit(q.clamp(1e-4, 1 - 1e-4))


def _single_click(prompt: ObjectPrompt) -> bool:
    """SAM: a single click is ambiguous, so the best of several candidates is returned."""
    clicks = sum(len(p.points) for p in prompt.by_modality.values() if p.points is not None)
    return clicks == 1 and not any(p.box is not None or p.mask is not None for p in prompt.by_modality.values())


def _result(out: TrackOutput, b: int, is_prompted: bool) -> FrameResult:
    return FrameResult(logits={m: out.masks[m][b].detach().to("cpu", torch.float16) for m in out.masks},
                       object_score={m: float(out.object_score[m][b]) for m in out.masks},
                       is_prompted=is_prompted)


def non_overlapping(logits: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
    """B objects' logits (B, ...) with every cell / point left positive for at most one object.

    Among the objects judged present (``present`` (B,) bool), the one with the highest logit keeps
    each element; the others' logits there are clamped to at most -10 (SAM2's
    ``_apply_non_overlapping_constraints``). Absent objects are returned unchanged.
    """
    if logits.shape[0] < 2 or int(present.sum()) < 2:
        return logits
    shape = (-1, *[1] * (logits.ndim - 1))
    contest = logits.masked_fill(~present.view(shape), float("-inf"))
    winner = contest.argmax(dim=0, keepdim=True)
    keep = torch.arange(logits.shape[0], device=logits.device).view(shape) == winner
    keep = keep | ~present.view(shape)
    return torch.where(keep, logits, logits.clamp(max=-10.0))


__all__ = ["SAM4DPredictor", "InferenceState", "ObjectState", "FrameResult", "non_overlapping", "DEFAULT_CHECKPOINT"]
