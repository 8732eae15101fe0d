"""Checkpoints: the model's config and weights in one file, written atomically.

A checkpoint is a ``torch.save`` dict with ``config`` (``SAM4DConfig`` as a plain dict, so the
file rebuilds its own model), ``model`` (state dict) and, for training checkpoints, the
optimizer, scheduler, step and RNG states that ``--resume`` needs. Writing goes to a temporary
file in the same folder followed by ``os.replace``, so an interrupted write never leaves a
half-written checkpoint behind.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch
import torch.nn.functional as F

from .modeling.model import SAM4DConfig, SAM4DLite


def atomic_torch_save(obj, path: str | Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a checkpoint is an ordinary, shareable file
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def remove_partial_writes(folder: str | Path) -> list[Path]:
    """Delete the temporaries of ``atomic_torch_save`` calls that were killed (SIGKILL skips their
    clean-up) in ``folder``; returns what was removed. The checkpoints themselves are whole."""
    stale = sorted(Path(folder).glob(".*.pt.*.tmp"))
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


def config_from_dict(d: dict, source: str | Path | None = None) -> SAM4DConfig:
    """The ``SAM4DConfig`` of a checkpoint's ``config`` dict; ``source`` (the file) heads the
    message of the ``ValueError`` raised for fields this version does not know or bad values."""
    where = f"{source}: " if source is not None else ""
    if not isinstance(d, dict):
        # a bad file is a ValueError, whatever is wrong in it (the readers' one contract)
        raise ValueError(f"{where}checkpoint config must be a dict, got {type(d).__name__}")  # noqa: TRY004
    known = SAM4DConfig.__dataclass_fields__
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise ValueError(f"{where}checkpoint config has unknown fields {unknown}; was it written by a newer "
                         "sam4d-lite?")
    try:
        return SAM4DConfig(**d)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}checkpoint config is not a valid SAM4DConfig ({e})") from None


def save_model(path: str | Path, model: SAM4DLite, *, half: bool = False, **extra) -> None:
    """Weights-only checkpoint (what ships in the package), with optional metadata. ``half``
    stores floating-point tensors as float16 (half the size; loading casts them back to the
    model's float32), which is how the ablation models ship next to the main one."""
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    if half:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    atomic_torch_save({"config": model.config.to_dict(), "model": state, **extra}, path)


def _first_line(e: BaseException, limit: int = 160) -> str:
    """``Type: first line of the message`` of an exception, for a one-line error."""
    text = str(e).strip().splitlines()[0].split(". ")[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {text[:limit]}"


def load_checkpoint(path: str | Path) -> dict:
    """The dict of a checkpoint file, its config checked. A missing file raises
    ``FileNotFoundError``; a truncated or corrupt file, one that is no sam4d-lite checkpoint, or one
    whose config this version cannot build, a ``ValueError`` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"checkpoint {path} not found; train one with `python -m sam4d_lite.train --out DIR` "
            f"or pass --checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # a cut zip is a RuntimeError, a cut pickle an EOFError or UnpicklingError
        raise ValueError(f"{path}: not a readable checkpoint (truncated or corrupt: {_first_line(e)})") from e
    if not isinstance(ckpt, dict) or "config" not in ckpt or "model" not in ckpt:
        raise ValueError(f"{path} is not a sam4d-lite checkpoint (expected keys 'config' and 'model')")
    config_from_dict(ckpt["config"], source=path)
    return ckpt


def load_matching(model: torch.nn.Module, state: dict) -> list[str]:
    """Load every tensor of ``state`` whose name and shape the model shares; returns the names of
    the model's tensors left as initialised. Starting a variant from another model's weights
    (a camera-only model from the full one: its LiDAR branch is dropped, and the decoder's
    per-modality output tokens change count) needs this; a plain resume uses the strict load.
    An image position embedding of another grid is resized to the model's."""

    own = model.state_dict()
    take, resized = {}, []
    for k, v in state.items():
        if k not in own:
            continue
        if own[k].shape == v.shape:
            take[k] = v
        elif k.endswith("pos_embed") and own[k].ndim == 4 and own[k].shape[:2] == v.shape[:2]:
            # Another image side (``--init`` a 256 px model at ``--image-size 320``): the grid is
            # resized as the image encoder itself resizes it for another input (bicubic).
            take[k] = F.interpolate(v.float(), size=own[k].shape[-2:], mode="bicubic", align_corners=False)
            resized.append(k)
    model.load_state_dict(take, strict=False)
    return sorted(set(own) - set(take)) + [k + " (resized)" for k in resized]


def load_model(path: str | Path, device: str | torch.device = "cpu") -> SAM4DLite:
    """The model of a checkpoint file, in eval mode; weights that do not fit the file's own
    config raise a ``ValueError`` naming the file."""
    ckpt = load_checkpoint(path)
    model = SAM4DLite(config_from_dict(ckpt["config"], source=path))
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:  # missing, unexpected or mis-shaped tensors
        raise ValueError(f"{path}: weights do not match the checkpoint's own config "
                         f"({_first_line(e)})") from e
    return model.to(device).eval()
