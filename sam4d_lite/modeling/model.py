"""SAM4DLite: one tracking step of SAM4D for one frame and a batch of objects (paper Fig. 2).

    frame ──ImageEncoder / LidarEncoder (once per frame, cached)──► tokens + UMPE positions
    memory bank ──Eq. 8: move stored positions by T_{t<-t'}, re-encode with Φ──► memory tokens
    MCMA (Eq. 6-9) ──► conditioned tokens ──MaskDecoder(+ PromptEncoder)──► masks in both modalities
    MemoryEncoder(masks) ──► a new memory entry per object

Both modalities walk one code path: every component holds its per-modality parts in a
``ModuleDict`` keyed by ``"img"`` / ``"pts"`` and loops over the modalities present, so the
camera-only and LiDAR-only ablation models (Table 4) are the same class with one modality.

Sizes: ``SAM4DConfig.lite()`` is sized for a 2-core CPU (256x256 images, 0.25 m voxels, width
64, 4 + 2 memory frames); ``SAM4DConfig.base()`` is a larger preset (384x384, 0.15 m, width 128).
At 128x128 the street's cars and pedestrians shrink to a few stride-4 mask cells, too coarse to
segment; 256 keeps the generator's camera resolution.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import geometry
from .frame import (CameraGeometry, FrameFeatures, FrameInput, TokenGeometry, TrackOutput,
                    scale_intrinsics)
from .image_encoder import ImageEncoder, normalize_image
from .lidar_encoder import LidarEncoder
from .mask_decoder import MaskDecoder
from .mcma import MCMA, MemoryTokens
from .memory import MemoryEncoder, MemoryEntry, ObjectPointer
from .prompt_encoder import PromptEncoder
from .prompts import MODALITIES, ObjectPrompt
from .umpe import UMPE



@dataclass
class SAM4DConfig:
    """Model sizes and switches. ``modalities`` and ``use_ego_motion`` are the ablation knobs."""

    modalities: tuple[str, ...] = MODALITIES
    d_model: int = 64
    mem_dim: int = 32
    image_size: int = 256
    image_channels: tuple[int, ...] = (24, 48, 96, 128)
    image_global_blocks: int = 1
    voxel_size: float = 0.25
    point_range: tuple = ((-40.0, 40.0), (-40.0, 40.0), (-3.0, 5.0))
    lidar_channels: tuple[int, ...] = (16, 32, 48, 64, 96)
    num_depth_bins: int = 8
    mcma_layers: int = 2
    num_heads: int = 4
    decoder_depth: int = 2
    num_multimask: int = 3
    max_unprompted: int = 4
    max_prompted: int = 2
    use_ego_motion: bool = True

    def __post_init__(self):
        self.modalities = tuple(self.modalities)
        bad = [m for m in self.modalities if m not in MODALITIES]
        if bad or not self.modalities:
            raise ValueError(f"modalities must be a non-empty subset of {MODALITIES}, got {self.modalities}")
        if self.image_size % 16:
            raise ValueError(f"image_size must be a multiple of 16, got {self.image_size}")
        self.point_range = tuple(tuple(float(v) for v in r) for r in self.point_range)

    @classmethod
    def lite(cls, **overrides) -> "SAM4DConfig":
        """The shipped size."""
        return cls(**overrides)

    @classmethod
    def base(cls, **overrides) -> "SAM4DConfig":
        kw = dict(d_model=128, mem_dim=64, image_size=384, image_channels=(32, 64, 128, 192),
                  image_global_blocks=2, voxel_size=0.15, lidar_channels=(32, 32, 64, 128, 192),
                  mcma_layers=3, num_heads=8, max_unprompted=6, max_prompted=2)
        kw.update(overrides)
        return cls(**kw)

    def to_dict(self) -> dict:
        return asdict(self)


class SAM4DLite(nn.Module):
    """The SAM4D model. See the module docstring for the data flow.

    Arguments:
      config: a ``SAM4DConfig`` (``SAM4DConfig.lite()`` when left out).
    """

    def __init__(self, config: SAM4DConfig | None = None):
        super().__init__()
        cfg = self.config = config or SAM4DConfig.lite()
        D, mods = cfg.d_model, cfg.modalities
        self.modalities = mods
        self.umpe = UMPE(d_model=D, point_range=cfg.point_range, depth_bins=cfg.num_depth_bins)
        if "img" in mods:
            self.image_encoder = ImageEncoder(d_model=D, image_size=cfg.image_size, channels=cfg.image_channels,
                                              num_global_blocks=cfg.image_global_blocks)
        if "pts" in mods:
            self.lidar_encoder = LidarEncoder(d_model=D, voxel_size=cfg.voxel_size, point_range=cfg.point_range,
                                              channels=cfg.lidar_channels)
        self.mcma = MCMA(d_model=D, num_layers=cfg.mcma_layers, num_heads=cfg.num_heads, mem_dim=cfg.mem_dim,
                         ffn_dim=2 * D, modalities=mods, num_time_slots=cfg.max_unprompted + 1,
                         use_ego_motion=cfg.use_ego_motion)
        self.prompt_encoder = PromptEncoder(d_model=D, umpe=self.umpe, modalities=mods)
        self.mask_decoder = MaskDecoder(d_model=D, modalities=mods, num_multimask=cfg.num_multimask,
                                        depth=cfg.decoder_depth, num_heads=cfg.num_heads, mlp_dim=4 * D)
        self.memory_encoder = MemoryEncoder(d_model=D, mem_dim=cfg.mem_dim, modalities=mods)
        self.object_pointer = ObjectPointer(d_model=D, modalities=mods)
        # Added to the memory of an object judged absent in a modality (SAM2's no_obj_embed_spatial).
        self.no_obj_spatial = nn.ParameterDict({m: nn.Parameter(torch.zeros(cfg.mem_dim)) for m in mods})

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    # ------------------------------------------------------------------------------ encoders
    def encode_frame(self, frame: FrameInput, image_size: int | None = None) -> FrameFeatures:
        """Run the encoders of every modality once and compute the frame's UMPE positions.

        ``image_size``: the side S of the model image (default: the config's ``image_size``); every
        later step reads it from the frame (``FrameFeatures.camera.image_size``)."""
        dev, cfg = self.device, self.config

        L = torch.as_tensor(geometry.check_rigid(frame.lidar_to_world, "lidar_to_world"), dtype=torch.float64)
        points = torch.as_tensor(np.asarray(frame.points), dtype=torch.float32, device=dev)
        if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] == 0:
            raise ValueError(f"points must be a non-empty (N,3) array, got shape {tuple(points.shape)}")
        if not torch.isfinite(points).all():
            raise ValueError("points contain NaN or infinite coordinates")
        tokens, pos, geo = {}, {}, {}
        camera = image_feats = lidar_feats = depth_prob = guide = None
        if "img" in self.modalities:
            if frame.image is None or frame.K is None or frame.camera_to_lidar is None:
                raise ValueError("this model needs a camera: FrameInput.image, .K and .camera_to_lidar must be set")
            H, W = frame.image.shape[:2]
            S = cfg.image_size if image_size is None else int(image_size)
            if S <= 0 or S % 16:
                raise ValueError(f"image_size must be a positive multiple of 16, got {image_size}")
            c2l = torch.as_tensor(geometry.check_rigid(frame.camera_to_lidar, "camera_to_lidar"), dtype=torch.float32)
            K = scale_intrinsics(torch.as_tensor(np.asarray(frame.K), dtype=torch.float32), S / W, S / H)
            camera = CameraGeometry(frame.camera_name, K.to(dev), c2l.to(dev), S, (H, W))
            image_feats = self.image_encoder(normalize_image(frame.image, S).to(dev))
            guide = np.asarray(frame.image)
            h, w = image_feats.s16.shape[-2:]
            pos["img"], uv_norm, xyz_bins, weights = self.umpe.encode_image_tokens(
                image_feats.s16, camera.K, camera.camera_to_lidar, (S, S))
            weights = weights[0]  # (h*w, K): the frame's depth distribution per token
            depth_prob = weights.T.reshape(1, -1, h, w)
            tokens["img"] = image_feats.s16.flatten(2).transpose(1, 2)
            geo["img"] = TokenGeometry(xyz=xyz_bins, uv_norm=uv_norm, weights=weights)
        if "pts" in self.modalities:
            lidar_feats = self.lidar_encoder(points)
            xyz = lidar_feats.s16.centres()
            tokens["pts"] = lidar_feats.s16.feats[None]
            pos["pts"] = self.umpe.encode_pts(xyz)[None]
            geo["pts"] = TokenGeometry(xyz=xyz)
        return FrameFeatures(frame_idx=frame.frame_idx, lidar_to_world=L.to(dev), points=points, camera=camera,
                             image=image_feats, lidar=lidar_feats, depth_prob=depth_prob, tokens=tokens,
                             pos=pos, geometry=geo, guide=guide)

    # ------------------------------------------------------------------------------ memory
    def memory_tokens(self, frame: FrameFeatures, memories: list[list[MemoryEntry]]) -> dict[str, MemoryTokens]:
        """Eq. 8: every stored entry's positions moved into frame t by T_{t<-t'} and re-encoded with
        Φ (UMPE), plus the object pointers; padded across objects (see ``MCMA.build_memory``)."""
        out = {}
        for m in self.modalities:
            mm = self.mcma.build_memory(m, memories, umpe=self.umpe, frame_idx=frame.frame_idx,
                                        lidar_to_world=frame.lidar_to_world,
                                        use_ego_motion=self.config.use_ego_motion)
            if mm is not None:
                out[m] = mm
        return out

    # ------------------------------------------------------------------------------ one step
    def track_step(self, frame: FrameFeatures, prompts: list[ObjectPrompt | None],
                   memories: list[list[MemoryEntry]], multimask: bool = False) -> TrackOutput:
        """Segment B objects in one frame: memory attention, prompt encoding, mask decoding.

        ``prompts[b]`` is object b's prompt on this frame (None: tracking from memory alone);
        ``memories[b]`` the entries it attends to (``MemoryBank.select``).
        """
        if len(prompts) != len(memories):
            raise ValueError(f"prompts ({len(prompts)}) and memories ({len(memories)}) must list the same objects")
        return self.decode(frame, prompts, self.condition(frame, memories), multimask=multimask)

    def condition(self, frame: FrameFeatures, memories: list[list[MemoryEntry]]) -> dict[str, torch.Tensor]:
        """The frame's tokens after memory attention (MCMA), (B, T_m, D) per modality, for B objects.
        It does not depend on the prompts: several decoder passes of one frame share it."""
        memory = self.memory_tokens(frame, memories)
        B = len(memories)
        return {m: x.expand(B, -1, -1) for m, x in self.mcma(frame.tokens, frame.pos, memory).items()}

    def decode(self, frame: FrameFeatures, prompts: list[ObjectPrompt | None], cond: dict[str, torch.Tensor],
               multimask: bool = False) -> TrackOutput:
        """Prompt encoding and mask decoding of B objects on conditioned tokens (``condition``)."""
        B = len(prompts)
        sparse, dense = self.prompt_encoder(prompts, frame)
        dec = self.mask_decoder(cond, frame.pos, dense, sparse, frame, multimask=multimask)
        masks, all_masks, best, tok = {}, {}, {}, {}
        ar = torch.arange(B, device=sparse.device)
        for m in self.modalities:
            logits = dec.masks[m]
            best[m] = dec.iou[m].argmax(dim=1)
            all_masks[m] = logits
            masks[m] = logits[ar, best[m]]
            tok[m] = dec.mask_tokens[ar, best[m]]
        ptr = self.object_pointer(tok, dec.object_score)
        return TrackOutput(masks=masks, all_masks=all_masks, iou=dec.iou, best=best,
                           object_score=dec.object_score, obj_ptr=ptr)

    def encode_memory(self, frame: FrameFeatures, out: TrackOutput, is_prompted: list[bool] | bool,
                      masks: dict[str, torch.Tensor] | None = None) -> list[MemoryEntry]:
        """Memory entries of B objects from their masks on this frame (``out.masks`` by default;
        ``masks`` overrides, e.g. a user's mask prompt, which SAM2 also stores as-is)."""
        B = next(iter(out.masks.values())).shape[0]
        if isinstance(is_prompted, bool):
            is_prompted = [is_prompted] * B
        probs = {m: torch.sigmoid((masks or {}).get(m, out.masks[m])) for m in self.modalities}
        feats = self.memory_encoder(probs, frame)
        for m in self.modalities:
            absent = (out.object_score[m] <= 0).float()[:, None, None]
            feats[m] = feats[m] + absent * self.no_obj_spatial[m]
        return [
            MemoryEntry(frame_idx=frame.frame_idx, is_prompted=is_prompted[b], lidar_to_world=frame.lidar_to_world,
                        feats={m: feats[m][b] for m in self.modalities}, geometry=frame.geometry,
                        obj_ptr={m: out.obj_ptr[m][b] for m in self.modalities})
            for b in range(B)
        ]

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per component, as supp. A lists them (a shared module, the UMPE inside the
        prompt encoder, is counted once, under its first owner)."""
        seen: set[int] = set()
        counts = {}
        for name, mod in self.named_children():
            params = [p for p in mod.parameters() if id(p) not in seen]
            seen.update(id(p) for p in params)
            counts[name] = sum(p.numel() for p in params)
        counts["total"] = sum(p.numel() for p in self.parameters())
        return counts


# A stride-4 cell is inside a given image mask from half covered on (area average, then 0.5).
MASK_CELL_COVER = 0.5


def mask_to_logits(modality: str, mask: torch.Tensor, frame: FrameFeatures) -> torch.Tensor:
    """A given mask (prompt) as the decoder would output it: stride-4 logits for the image (a cell's
    covered fraction, area-averaged, against ``MASK_CELL_COVER``), per-point logits for LiDAR, about
    +-10 inside/outside. SAM2 keeps a mask prompt as the output of its frame and as what the memory
    encoder sees; the predictor and the trainer both use this."""
    mask = mask.float().to(frame.points.device)
    if modality == "img":  # (H, W), or (B, H, W) for B objects
        h4, w4 = frame.image.s4.shape[-2:]
        mode = "area" if mask.shape[-2] > h4 else "bilinear"
        cover = F.interpolate(mask.reshape(-1, 1, *mask.shape[-2:]), size=(h4, w4), mode=mode)
        return (cover.reshape(*mask.shape[:-2], h4, w4) - MASK_CELL_COVER) * 20.0
    return (mask - 0.5) * 20.0


def build_sam4d(config: SAM4DConfig | None = None, *, variant: str = "sam4d", **overrides) -> SAM4DLite:
    """The model of an ablation variant (Tables 4-6): ``sam4d``, ``camera-only``, ``lidar-only``, ``no-ego``."""
    cfg = config or SAM4DConfig.lite()
    variants = {
        "sam4d": {},
        "camera-only": {"modalities": ("img",)},
        "lidar-only": {"modalities": ("pts",)},
        "no-ego": {"use_ego_motion": False},
    }
    if variant not in variants:
        raise ValueError(f"variant must be one of {sorted(variants)}, got {variant!r}")
    return SAM4DLite(replace(cfg, **{**variants[variant], **overrides}))
