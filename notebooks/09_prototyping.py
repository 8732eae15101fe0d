"""09 · Prototyping a new component: swap in your own memory rule or LiDAR encoder, and benchmark it.

The kit is small so that you can change it. Each paper component is one file with a narrow
interface (docs/ARCHITECTURE.md), so a new idea is a subclass and a line to plug it in; the
evaluation functions (`sam4d_lite.evaluate`) then score it exactly as the default. Two examples:

1. a memory *selection rule*: SAM4D attends to the N most recent unprompted frames (plus M
   prompted ones). A strided rule (every other frame, as SAM2's `memory_temporal_stride`) reaches
   twice as far back for the same attention cost; "prompted only" shows what recent memory buys.
   Selection happens at test time, so it is benchmarked on the trained weights directly. The
   predictor decodes a tracked frame from memory-conditioned tokens alone (no prompt), so what a
   rule lets the model see is what it tracks with.
2. a LiDAR *encoder*: a lighter MinkUNet (no residual blocks). Encoders are learned, so each
   variant must be trained; here a tiny model for a few steps with the library's training step.

    python notebooks/09_prototyping.py [--quick] [--checkpoint CKPT] [--save F | --serve | --connect]

With no Rerun flag the recording goes to out/notebooks/09_prototyping.rrd (headless machines): open
it with `rerun out/notebooks/09_prototyping.rrd`.
"""

# %% Setup: the model and a small evaluation set. Prototypes are compared on the dev split: choices
# are made on dev and val, and the test split is measured once, for what ships (quick: one short
# sequence).
import time

import numpy as np
import rerun as rr
import torch

from data_synth import SceneConfig, generate_sequence
from data_synth.splits import get_split, split_seeds
from sam4d_lite import notebook as nb
from sam4d_lite import train as T
from sam4d_lite.data import ClipDataset
from sam4d_lite.evaluate import markdown_table, run_semi, select_objects
from sam4d_lite.exercises import check
from sam4d_lite.modeling.lidar_encoder import LidarEncoder, LidarFeatures
from sam4d_lite.modeling.memory import MemoryBank
from sam4d_lite.modeling.model import SAM4DLite
from sam4d_lite.predictor import SAM4DPredictor

args = nb.start("09_prototyping", __doc__)
NUM_SEQ, NUM_FRAMES, MAX_OBJ, TRAIN_STEPS = (1, 6, 2, 2) if args.quick else (2, 20, 4, 40)
predictor, trained = nb.load_predictor(args.checkpoint)
THINGS = ("car", "pedestrian", "cyclist", "traffic_cone", "pole")
raw = [generate_sequence(c) for c in get_split("dev").configs(num_frames=NUM_FRAMES)[:NUM_SEQ]]
seqs = [
    (
        s,
        sorted(
            select_objects(s, "FRONT"),
            key=lambda o, s=s: s.class_name(s.instance(o.obj_id).class_id) not in THINGS,
        )[:MAX_OBJ],
    )
    for s in raw
]
print(
    f"evaluation set (dev split): {sum(len(o) for _, o in seqs)} objects in {len(seqs)} sequences of {NUM_FRAMES} frames"
)

# %% A new memory rule. `MemoryBank.select(frame_idx, reverse)` returns the entries a frame attends
# to. Subclass it and change only that. The strided rule keeps the default's budget (N unprompted,
# M prompted), so attention costs the same and only *which* frames it sees differs; the other two
# are ablations that see less.


class StridedMemoryBank(MemoryBank):
    """The previous frame, then every `stride`-th frame before it (SAM2's memory_temporal_stride)."""

    stride: int = 2

    def select(self, frame_idx, reverse=False):
        prompted = [e for e in super().select(frame_idx, reverse) if e.is_prompted]
        step = 1 if reverse else -1
        wanted = [frame_idx + step] + [
            frame_idx + step * (1 + k * self.stride) for k in range(1, self.max_unprompted)
        ]
        unprompted = [
            self.entries[f] for f in wanted if f in self.entries and not self.entries[f].is_prompted
        ]
        return prompted + unprompted[: self.max_unprompted]


class PromptedOnlyBank(MemoryBank):
    """No recent memory at all: every frame looks only at the prompted frames (an ablation)."""

    def select(self, frame_idx, reverse=False):
        return [e for e in super().select(frame_idx, reverse) if e.is_prompted]


class EmptyBank(MemoryBank):
    """No memory at all: what the memory attention adds is the difference to the default."""

    def select(self, frame_idx, reverse=False):
        return []


# %% Plugging it in. The predictor takes the bank class as an argument (`bank_cls`); everything
# else - prompts, propagation, memory attention - is unchanged. `keep` (how many frames back the
# bank stores unprompted entries) is raised to 32, so that a rule reaching further back than the
# default's 16 frames finds them stored.


def with_bank(bank_cls, base: SAM4DPredictor) -> SAM4DPredictor:
    keep32 = type(bank_cls.__name__, (bank_cls,), {"__init__": lambda self, **kw: bank_cls.__init__(self, keep=32, **kw)})
    return SAM4DPredictor(base.model, device=base.device, bank_cls=keep32)


# %% Benchmark against the default with the evaluation functions: the semi-supervised protocol of
# Table 2 (mask prompts on the first frame, then propagation), on the same objects and the same
# weights; only `bank_cls` differs.
nb.section("memory rules")
rows = []
for name, p in (
    ("default (N most recent)", predictor),
    ("strided x2", with_bank(StridedMemoryBank, predictor)),
    ("prompted only", with_bank(PromptedOnlyBank, predictor)),
    ("no memory", with_bank(EmptyBank, predictor)),
):
    t0 = time.perf_counter()
    row = run_semi(p, seqs, "FRONT", kinds=("mask",), progress=False)[0]
    rows.append({**row, "variant": name, "bank_cls": p.options()["bank_cls"]})
    print(f"{name} ({p.options()['bank_cls']}): {time.perf_counter() - t0:.1f} s")
print(markdown_table("variant", rows, "sam4d"))
rr.log(
    "tables/memory_rules",
    rr.TextDocument(markdown_table("variant", rows, "sam4d"), media_type=rr.MediaType.MARKDOWN),
    static=True,
)

# %% How far each rule moves the figure: its mIoU minus the default's, in points, per modality. The
# bottom row is the reference for every other: with no memory a tracked frame sees only
# `no_mem_embed`, so the gap between it and the default is all that memory attention is worth to
# this checkpoint; a rule is worth what it adds to, or takes from, that gap. A checkpoint whose
# memory attention has not learned to retrieve the object shows no gap, and then no rule can move
# the figure: train one that does first (notebook 07, `python -m sam4d_lite.train`). On a handful of
# objects a point or two is noise: score a rule that looks good on more of them. `run_semi` takes
# any predictor, so `run_semi(with_bank(MyBank, predictor), seqs, "FRONT")` scores yours on as many
# dev sequences as you generate (the full mode, without --quick, already takes more).
base = rows[0]
nb.print_table(
    [
        {
            "variant": r["variant"],
            "image mIoU": r["image_miou"],
            "LiDAR mIoU": r["lidar_miou"],
            "image vs default": f"{r['image_miou'] - base['image_miou']:+.1f}",
            "LiDAR vs default": f"{r['lidar_miou'] - base['lidar_miou']:+.1f}",
        }
        for r in rows
    ],
    fmt=".1f",
)
if not trained:
    print("(untrained model: the numbers are chance level; run it with the trained checkpoint)")

# %% A new LiDAR encoder. Any module whose `forward(points)` returns `LidarFeatures` (strides 16, 8
# and 4 on the voxel pyramid of the config's voxel size, per-point features) fits. First check
# the contract against the default encoder on a real scan, and compare size and speed.
nb.section("a lighter LiDAR encoder")


class LighterLidarEncoder(LidarEncoder):
    """MinkUNet without residual blocks: only the strided convs and the decoder."""

    def __init__(self, **kw):
        super().__init__(blocks=(0, 0, 0, 0, 0), **kw)


def check_contract(enc, ref: LidarFeatures, points) -> None:
    out = enc(points)
    assert isinstance(out, LidarFeatures), "forward must return LidarFeatures"
    for level in ("s16", "s8", "s4"):
        a, b = getattr(out, level), getattr(ref, level)
        assert torch.equal(a.coords, b.coords) and a.num_channels == b.num_channels, f"{level} differs"
    assert out.point_feats.shape == ref.point_feats.shape and torch.equal(out.point_valid, ref.point_valid)


cfg = T.tiny_config(image_size=64)
points = torch.from_numpy(raw[0].frames[0].points)
kw = dict(
    d_model=cfg.d_model, voxel_size=cfg.voxel_size, point_range=cfg.point_range, channels=cfg.lidar_channels
)
encoders = {"default": LidarEncoder(**kw), "lighter": LighterLidarEncoder(**kw)}
with torch.no_grad():
    ref = encoders["default"](points)
    stats = []
    for name, enc in encoders.items():
        check_contract(enc, ref, points)
        t0 = time.perf_counter()
        enc(points)
        stats.append(
            {
                "encoder": name,
                "parameters": sum(p.numel() for p in enc.parameters()),
                "forward ms": 1000 * (time.perf_counter() - t0),
            }
        )
nb.print_table(stats)
print("contract: same voxel levels, channels and per-point features as the default")

# %% Train and compare. Both encoders go into the same tiny model (`model.lidar_encoder = ...`), start
# from the same seed and take the same training steps (`train.run_clip`: one clip with simulated
# prompts, as `python -m sam4d_lite.train` does), then face the same evaluation. A real comparison
# trains each to convergence: add a config switch in model.py, `python -m sam4d_lite.train --out
# runs/mine`, then `python -m sam4d_lite.evaluate --data DIR --checkpoint runs/mine/last.pt --protocol semi`.
nb.section(f"train each for {TRAIN_STEPS} steps, then evaluate")
train_seq = generate_sequence(SceneConfig(seed=split_seeds("train")[0], num_frames=4 if args.quick else 12))
ds = ClipDataset(
    [train_seq], clip_len=3, max_objects=2, image_size=cfg.image_size, min_pixels=100, min_points=20
)
rows = []
for name, enc_cls in (("default", LidarEncoder), ("lighter", LighterLidarEncoder)):
    torch.manual_seed(0)
    model = SAM4DLite(cfg)
    model.lidar_encoder = enc_cls(**kw)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.01)
    t0 = time.perf_counter()
    losses = []
    model.train()
    for step in range(TRAIN_STEPS):
        rng = np.random.default_rng((0, step))  # the same clips and prompts for both
        loss, _ = T.run_clip(model, ds.sample(rng), rng, T.SimConfig(), T.LossWeights())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        losses.append(float(loss.detach()))
        rr.set_time("step", sequence=step)
        rr.log(f"train/{name}/loss", rr.Scalars(float(loss)))
    t_train = time.perf_counter() - t0
    row = run_semi(SAM4DPredictor(model), seqs, "FRONT", kinds=("mask",), progress=False)[0]
    rows.append({**row, "variant": f"{name} encoder"})
    print(f"{name}: {TRAIN_STEPS} steps in {t_train:.1f} s, loss {losses[0]:.2f} -> {losses[-1]:.2f}")
print(markdown_table("variant", rows, "sam4d"))
print("(a few steps of a tiny model: this shows the mechanics, not which encoder is better)")

# %% Exercise: the default memory rule. Reproduce `MemoryBank.select` from frame indices alone:
# given the prompted and unprompted frames stored, return the frames `frame_idx` attends to: up to
# `max_prompted` prompted frames other than frame_idx, closest first (ties: the earlier frame),
# then up to `max_unprompted` unprompted ones found walking back from frame_idx - 1 (forward from
# frame_idx + 1 when `reverse`), looking at most `keep` frames away. Then change it and benchmark!
nb.section("exercises")


def my_memory_select(
    prompted, unprompted, frame_idx, max_unprompted=4, max_prompted=2, keep=16, reverse=False
):
    # prompted, unprompted: sorted lists of frame indices; return a list of frame indices
    raise NotImplementedError


check("memory_select", my_memory_select)

nb.finish(args)
