"""Step 3 of the data engine: cross-modal masklet fusion (paper Sec. 5.1; supp. B.1, "Step 3").

1. **Masks to voxels.** Through each frame's pixel <-> voxel table (step 2) every visible voxel
   reads the video masklet id of its pixel. Per video (camera) and voxel this counts how often
   the voxel was observed and how often it was mapped to each masklet; the **vote rate** is
   their ratio (``vote_rate``).
2. **Denoising.** The voxels of a masklet are clustered by DBSCAN on their bird's-eye-view (BEV)
   positions, and the cluster with the highest mean vote rate is kept, the rest dropped as noise:
   identity swaps leave a second cluster on the other object, ragged edges and pixel-voxel
   errors leave stray voxels, light spots leave scattered voxels (supp. B.1, Fig. A3's three
   problems). BEV positions are world positions on the frame where the masklet maps the most
   voxels (an object's voxels placed by its box there). This kit also drops voxels whose vote
   rate is below ``min_vote_rate`` before clustering (0 turns that off and is the paper's rule
   alone): the edge voxels of a masklet are mapped in a minority of their observations.
3. **Merging across videos.** Masklets of different cameras whose voxel sets overlap strongly
   (same class, ``|A & B| / min(|A|, |B|) >= merge_threshold``; the overlap coefficient, since two
   cameras see different sides of an object) become one masklet; a merged voxel's vote rate is
   the sum of its mapped counts over the sum of its observations in those videos. A voxel claimed
   by several final masklets goes to the one with the highest vote rate there.
4. **Voxels to points.** Each LiDAR point of each frame takes the masklet of its voxel (the one
   holding it, i.e. the nearest voxel centre, ``Reconstruction4D.voxel_of_points``).
5. **Score and volume.** A masklet's score is the paper's cross-modal IoU: on every image where
   it is visible, the IoU of the voxels its image mask maps with the visible part of its voxel
   masklet, averaged over those images. Its volume is its number of voxels. The paper trains on
   volume > 10 and score > 0.3 and tests on volume > 50 and score > 0.5 (supp. C.1): ``min_score``
   and ``min_volume`` of ``FusionConfig`` are those options (``FusedMasklet.keep``).

``project_masklets`` is the baseline without steps 2-3: LiDAR labels by projecting each point
into the video masks (SAM2 + projection).
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..modeling.geometry import project

__all__ = ["FusedMasklet", "FusionConfig", "FusionResult", "dbscan", "fuse_masklets", "project_masklets",
           "select_main_cluster", "vote_rate"]



def dbscan(points: np.ndarray, *, eps: float, min_samples: int, weights: np.ndarray | None = None) -> np.ndarray:
    """DBSCAN (Ester et al., 1996): (n,) cluster labels, -1 for noise.

    A point is a core point when the weight of its ``eps``-neighbourhood (itself included) is at
    least ``min_samples``; clusters are the connected components of core points, and a border
    point joins the cluster of its lowest-index core neighbour. Clusters are numbered in order of
    their lowest-index point, so the labels are deterministic.

    Arguments:
      points: (n, d) positions.
      eps: neighbourhood radius.
      min_samples: neighbourhood weight of a core point.
      weights: (n,) weight of each point (a BEV cell standing for several voxels); default 1.
    """
    X = np.asarray(points, np.float64)
    n = len(X)
    if not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps!r}")
    if min_samples < 1:
        raise ValueError(f"min_samples must be >= 1, got {min_samples!r}")
    if n == 0:
        return np.zeros(0, np.int64)
    w = np.ones(n) if weights is None else np.asarray(weights, np.float64)
    pairs = cKDTree(X).query_pairs(eps, output_type="ndarray")
    i, j = (pairs[:, 0], pairs[:, 1]) if len(pairs) else (np.zeros(0, np.int64), np.zeros(0, np.int64))
    density = w + np.bincount(i, weights=w[j], minlength=n) + np.bincount(j, weights=w[i], minlength=n)
    core = density >= min_samples
    cc = core[i] & core[j]
    graph = coo_matrix((np.ones(int(cc.sum())), (i[cc], j[cc])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    labels = np.where(core, comp, -1)
    # border points: the lowest-index core neighbour
    ii, jj = np.concatenate([i, j]), np.concatenate([j, i])
    b = ~core[ii] & core[jj]
    if b.any():
        order = np.lexsort((jj[b], ii[b]))
        bi, bj = ii[b][order], jj[b][order]
        first = np.unique(bi, return_index=True)[1]
        labels[bi[first]] = labels[bj[first]]
    # renumber by lowest-index member
    out = np.full(n, -1, np.int64)
    member = labels >= 0
    if member.any():
        comps, first = np.unique(labels[member], return_index=True)
        rank = np.empty(len(comps), np.int64)
        rank[np.argsort(first)] = np.arange(len(comps))
        out[member] = rank[np.searchsorted(comps, labels[member])]
    return out


def vote_rate(voxel_ids: np.ndarray, in_mask: np.ndarray, num_voxels: int) -> np.ndarray:
    """The vote rate of supp. B.1 "Step 3": per voxel, times mapped to the object / times observed.

    Arguments:
      voxel_ids: (n,) int, the voxel of each observation (one visible voxel in one image).
      in_mask: (n,) bool, whether that observation's pixel is in the object's mask.
      num_voxels: V, the length of the result.

    Returns (V,) float64 in [0, 1]; 0 for a voxel never observed.
    """
    v = np.asarray(voxel_ids)
    m = np.asarray(in_mask)
    if v.ndim != 1 or m.shape != v.shape:
        raise ValueError(f"voxel_ids and in_mask must be 1-D of the same length, got {v.shape} and {m.shape}")
    if len(v) and (v.min() < 0 or v.max() >= num_voxels):
        raise ValueError(f"voxel_ids must be in [0, num_voxels={num_voxels}), got range [{v.min()}, {v.max()}]")
    observed = np.bincount(v, minlength=num_voxels).astype(np.float64)
    mapped = np.bincount(v, weights=m.astype(np.float64), minlength=num_voxels)
    return np.divide(mapped, observed, out=np.zeros(num_voxels), where=observed > 0)


def select_main_cluster(xy: np.ndarray, rates: np.ndarray, *, eps: float, min_samples: int) -> np.ndarray:
    """(n,) bool: the voxels of the DBSCAN cluster (on BEV positions ``xy``) with the highest mean
    vote rate. Voxels sharing a BEV cell (a vertical column) are clustered once, weighted.

    Arguments:
      xy: (n, 2) BEV positions of a masklet's voxels.
      rates: (n,) their vote rates.
      eps: DBSCAN radius in metres.
      min_samples: DBSCAN core weight in voxels.
    """
    xy = np.asarray(xy, np.float64)
    rates = np.asarray(rates, np.float64)
    if len(xy) != len(rates):
        raise ValueError(f"xy and rates must have the same length, got {len(xy)} and {len(rates)}")
    keep = np.zeros(len(xy), bool)
    if len(xy) == 0:
        return keep
    cells, inverse, counts = np.unique(np.round(xy, 4), axis=0, return_inverse=True, return_counts=True)
    lab = dbscan(cells, eps=eps, min_samples=min_samples, weights=counts)[inverse.ravel()]
    if (lab < 0).all():
        return keep
    ok = lab >= 0
    k = int(lab.max()) + 1
    mean = np.bincount(lab[ok], weights=rates[ok], minlength=k) / np.maximum(np.bincount(lab[ok], minlength=k), 1)
    return lab == int(np.argmax(mean))


@dataclass(kw_only=True)
class FusionConfig:
    """Options of step 3.

    Arguments:
      min_vote_rate: voxels mapped to a masklet in fewer than this share of their observations
        are dropped before clustering (0 = the paper's cluster selection alone).
      dbscan_eps: DBSCAN radius on BEV positions, metres.
      dbscan_min_samples: DBSCAN core weight, in voxels.
      merge_threshold: overlap coefficient above which masklets of two cameras are merged.
      min_score, min_volume: the paper's filter (supp. C.1: train 0.3 / 10, test 0.5 / 50); the
        engine labels every masklet and records these so that consumers filter (``keep``).
    """

    min_vote_rate: float = 0.5
    dbscan_eps: float = 1.0
    dbscan_min_samples: int = 3
    merge_threshold: float = 0.5
    min_score: float = 0.3
    min_volume: int = 10

    def __post_init__(self):
        for name in ("min_vote_rate", "merge_threshold", "min_score"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"FusionConfig.{name} must be in [0, 1], got {getattr(self, name)!r}")
        if not self.dbscan_eps > 0 or self.dbscan_min_samples < 1 or self.min_volume < 0:
            raise ValueError("FusionConfig: dbscan_eps must be > 0, dbscan_min_samples >= 1, min_volume >= 0")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class FusedMasklet:
    """One final masklet: its id, class, the video masklets merged into it, its voxels (the
    ones it owns) and the paper's score and volume, and the frames where it has pixels / points."""

    id: int
    class_id: int
    members: list[int]
    cameras: list[str]
    voxels: np.ndarray
    score: float
    volume: int
    dynamic: bool
    frames_img: list[int] = field(default_factory=list)
    frames_pts: list[int] = field(default_factory=list)
    voxels_before_filter: int = 0

    def keep(self, *, min_score: float = 0.3, min_volume: int = 10) -> bool:
        """The paper's filter (supp. C.1): score and volume at least these."""
        return self.score >= min_score and self.volume >= min_volume

    def to_json(self) -> dict:
        frames = sorted(set(self.frames_img) | set(self.frames_pts))
        return {"id": int(self.id), "class_id": int(self.class_id), "score": round(float(self.score), 4),
                "volume": int(self.volume), "frames": frames, "frames_img": list(self.frames_img),
                "frames_pts": list(self.frames_pts), "cameras": list(self.cameras),
                "members": [int(m) for m in self.members], "dynamic": bool(self.dynamic)}


@dataclass
class FusionResult:
    """Step 3's output: the final masklets, the owner of every voxel (0 = none), the final id of
    every video masklet, and per frame the LiDAR point labels."""

    masklets: list[FusedMasklet]
    voxel_owner: np.ndarray
    image_to_fused: dict[int, int]
    point_labels: list[np.ndarray]

    def by_id(self) -> dict[int, FusedMasklet]:
        return {m.id: m for m in self.masklets}


class _UnionFind:
    def __init__(self, n: int):
        self.p = list(range(n))

    def find(self, a: int) -> int:
        while self.p[a] != a:
            self.p[a] = self.p[self.p[a]]
            a = self.p[a]
        return a

    def union(self, a: int, b: int) -> None:
        a, b = self.find(a), self.find(b)
        if a != b:
            self.p[max(a, b)] = min(a, b)


def _observations(videos: dict, tables: dict, V: int) -> tuple[dict, dict]:
    """Step 3.1 of Sec. 5.1 (masks to voxels): per camera, every observation of a visible voxel as
    (voxel, video masklet id at its pixel, frame), and per voxel how often that camera observed it.

    Returns ``({camera: (voxels, ids, frames)}, {camera: (V,) observation counts})``.
    """
    obs: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    observed: dict[str, np.ndarray] = {}
    for c in videos:
        vids, labs, tt = [], [], []
        for tab in tables[c]:
            vids.append(tab.voxel_ids)
            labs.append(videos[c].labels[tab.frame].ravel()[tab.pixels])
            tt.append(np.full(len(tab.voxel_ids), tab.frame, np.int32))
        obs[c] = (np.concatenate(vids), np.concatenate(labs), np.concatenate(tt))
        observed[c] = np.bincount(obs[c][0], minlength=V)
    return obs, observed


def _mapped_voxels(obs: dict, V: int, num_frames: int) -> dict[int, tuple[np.ndarray, np.ndarray, int]]:
    """Step 3.1 of Sec. 5.1 (masks to voxels): per video masklet, the voxels it was mapped to, how
    often each, and its reference frame for step 3.2 (the frame where it maps the most voxels).

    Returns ``{masklet id: (voxels, mapped counts, reference frame)}`` for the masklets mapped at least once.
    """
    grouped = {}
    for vids, labs, tt in obs.values():
        sel = labs > 0
        key = labs[sel].astype(np.int64) * max(V, 1) + vids[sel]
        uk, cnt = np.unique(key, return_counts=True)
        mid = uk // max(V, 1)
        bounds = np.searchsorted(mid, np.unique(mid))
        bounds = np.append(bounds, len(mid))
        ref_frames = {}
        if sel.any():
            fk = labs[sel].astype(np.int64) * (num_frames + 1) + tt[sel]
            ufk, fcnt = np.unique(fk, return_counts=True)
            for m in np.unique(ufk // (num_frames + 1)):
                s = ufk // (num_frames + 1) == m
                ref_frames[int(m)] = int(ufk[s][np.argmax(fcnt[s])] % (num_frames + 1))
        for a, b in itertools.pairwise(bounds):
            m = int(mid[a])
            grouped[m] = (uk[a:b] % max(V, 1), cnt[a:b], ref_frames[m])
    return grouped


def _denoise(ids: list[int], grouped: dict, observed: dict, camera_of: dict, recon, cfg: FusionConfig,
             progress: bool) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], dict[int, int]]:
    """Step 3.2 of Sec. 5.1 (denoising): per video masklet, the voxels whose vote rate reaches
    ``min_vote_rate`` (this kit's addition; 0 is the paper's rule alone), then the DBSCAN cluster of
    their BEV positions, on its reference frame, with the highest mean vote rate.

    Returns ``({masklet id: (voxels, mapped counts)}, {masklet id: voxels before the filter})``.
    """
    voxel_sets: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    before: dict[int, int] = {}
    it = ids
    if progress:
        from tqdm import tqdm

        it = tqdm(ids, desc="step 3 fusion", unit="masklet")
    for m in it:
        if m not in grouped:
            voxel_sets[m] = (np.zeros(0, np.int64), np.zeros(0, np.int64))
            before[m] = 0
            continue
        vox, cnt, t_ref = grouped[m]
        before[m] = len(vox)
        rate = cnt / observed[camera_of[m]][vox]
        ok = rate >= cfg.min_vote_rate
        vox, cnt, rate = vox[ok], cnt[ok], rate[ok]
        xy = recon.world_positions(vox, t_ref)[:, :2]
        main = select_main_cluster(xy, rate, eps=cfg.dbscan_eps, min_samples=cfg.dbscan_min_samples)
        voxel_sets[m] = (vox[main], cnt[main])
    return voxel_sets, before


def _merge_across_videos(ids: list[int], voxel_sets: dict, camera_of: dict, class_of: dict, V: int,
                         num_cameras: int, merge_threshold: float) -> list[list[int]]:
    """Step 3.3 of Sec. 5.1 (merging across videos): masklets of different cameras and the same
    class whose voxel sets overlap by ``|A & B| / min(|A|, |B|) >= merge_threshold`` become one.

    Returns the groups of video masklet ids, ordered by their smallest member (final ids 1, 2, ...).
    """
    idx = {m: k for k, m in enumerate(ids)}
    rows = np.concatenate([np.full(len(voxel_sets[m][0]), idx[m]) for m in ids]) if ids else np.zeros(0, int)
    cols = np.concatenate([voxel_sets[m][0] for m in ids]) if ids else np.zeros(0, int)
    uf = _UnionFind(len(ids))
    if len(rows) and num_cameras > 1:
        A = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(ids), V))
        inter = (A @ A.T).tocoo()
        size = np.asarray(A.sum(1)).ravel()
        for a, b, n in zip(inter.row, inter.col, inter.data):
            ma, mb = ids[a], ids[b]
            if (a < b and camera_of[ma] != camera_of[mb] and class_of[ma] == class_of[mb]
                    and n / min(size[a], size[b]) >= merge_threshold):
                uf.union(a, b)
    groups: dict[int, list[int]] = {}
    for m in ids:
        groups.setdefault(uf.find(idx[m]), []).append(m)
    return [groups[r] for r in sorted(groups)]


def _voxel_owners(fused_members: list[list[int]], voxel_sets: dict, observed: dict, camera_of: dict,
                  V: int) -> np.ndarray:
    """Step 3.3 of Sec. 5.1 (merging across videos): a merged masklet's vote rate per voxel (its
    mapped counts over its observations in the merged videos); a voxel claimed by several final
    masklets goes to the one with the highest rate there (ties: the lowest id).

    Returns (V,) int64, the final id owning each voxel, 0 for none.
    """
    fid, fvox, frate = [], [], []
    for f, members in enumerate(fused_members, start=1):
        vs = np.concatenate([voxel_sets[m][0] for m in members])
        if len(vs) == 0:
            continue
        cs = np.concatenate([voxel_sets[m][1] for m in members])
        u, inv = np.unique(vs, return_inverse=True)
        mapped = np.bincount(inv.ravel(), weights=cs, minlength=len(u))
        seen = sum(observed[c][u] for c in sorted({camera_of[m] for m in members}))
        fid.append(np.full(len(u), f))
        fvox.append(u)
        frate.append(mapped / np.maximum(seen, 1))
    owner = np.zeros(V, np.int64)
    if fid:
        fid_a, fvox_a, frate_a = np.concatenate(fid), np.concatenate(fvox), np.concatenate(frate)
        order = np.lexsort((fid_a, -frate_a, fvox_a))
        first = np.unique(fvox_a[order], return_index=True)[1]
        owner[fvox_a[order][first]] = fid_a[order][first]
    return owner


def _cross_modal_scores(videos: dict, tables: dict, lut: np.ndarray, owner: np.ndarray, nf: int,
                        num_frames: int) -> tuple[np.ndarray, list[set]]:
    """Step 3.5 of Sec. 5.1 (score): per final masklet, the IoU of the voxels its image mask maps
    with the visible part of its voxel masklet, averaged over the images where it is visible.

    ``lut`` maps a video masklet id to its final id. Returns ``((nf + 1,) scores, per final id the
    frames where it has pixels)``; index 0 is the background.
    """
    iou_sum, iou_n = np.zeros(nf + 1), np.zeros(nf + 1)
    frames_img: list[set] = [set() for _ in range(nf + 1)]
    for c in videos:
        for tab in tables[c]:
            fl = lut[videos[c].labels[tab.frame].ravel()[tab.pixels]]
            ow = owner[tab.voxel_ids]
            a = np.bincount(fl, minlength=nf + 1)
            b = np.bincount(ow, minlength=nf + 1)
            ab = np.bincount(fl[fl == ow], minlength=nf + 1)
            union = a + b - ab
            vis = union > 0
            vis[0] = False
            iou_sum[vis] += ab[vis] / union[vis]
            iou_n[vis] += 1
        for t in range(num_frames):
            for f in np.unique(lut[np.unique(videos[c].labels[t])]):
                frames_img[int(f)].add(t)
    return np.divide(iou_sum, iou_n, out=np.zeros(nf + 1), where=iou_n > 0), frames_img


def _point_labels(sequence, recon, owner: np.ndarray, nf: int) -> tuple[list[np.ndarray], list[set]]:
    """Step 3.4 of Sec. 5.1 (voxels to points): each LiDAR point of each frame takes the final
    masklet owning its voxel. Returns the (N,) int32 labels per frame and, per final id, the
    frames where it has points."""
    point_labels, frames_pts = [], [set() for _ in range(nf + 1)]
    for t, fr in enumerate(sequence.frames):
        vox = recon.point_voxels[t] if len(recon.point_voxels[t]) == len(fr.points) else \
            recon.voxel_of_points(t, fr.points, fr.boxes)
        lab = np.where(vox >= 0, owner[np.maximum(vox, 0)], 0).astype(np.int32)
        point_labels.append(lab)
        for f in np.unique(lab):
            frames_pts[int(f)].add(t)
    return point_labels, frames_pts


def fuse_masklets(sequence, recon, videos: dict, tables: dict, *, config: FusionConfig | None = None,
                  progress: bool = False) -> FusionResult:
    """Steps 3.1-3.5 of the module docstring (paper Sec. 5.1, supp. B.1 "Step 3").

    Arguments:
      sequence: the sequence (its LiDAR points and boxes give the point labels).
      recon: its ``Reconstruction4D`` (step 2).
      videos: ``{camera: VideoMasklets}`` (step 1); masklet ids are unique across cameras.
      tables: ``{camera: [MappingTable per frame]}`` (step 2).
      config: the fusion options.
      progress: show a progress bar.
    """
    cfg = config or FusionConfig()
    V = recon.num_voxels
    cams = list(videos)
    for c in cams:
        if c not in tables or len(tables[c]) != sequence.num_frames:
            raise ValueError(f"tables: need one MappingTable per frame for camera {c!r}")
    class_of = {i: k for v in videos.values() for i, k in v.class_of.items()}
    camera_of = {i: c for c, v in videos.items() for i in v.class_of}
    ids_all = sorted(class_of)
    obs, observed = _observations(videos, tables, V)
    grouped = _mapped_voxels(obs, V, sequence.num_frames)
    voxel_sets, before = _denoise(ids_all, grouped, observed, camera_of, recon, cfg, progress)
    fused_members = _merge_across_videos(ids_all, voxel_sets, camera_of, class_of, V, len(cams),
                                         cfg.merge_threshold)
    image_to_fused = {m: f + 1 for f, members in enumerate(fused_members) for m in members}
    owner = _voxel_owners(fused_members, voxel_sets, observed, camera_of, V)
    nf = len(fused_members)
    lut = np.zeros(max(ids_all, default=0) + 1, np.int64)
    for m, f in image_to_fused.items():
        lut[m] = f
    score, frames_img = _cross_modal_scores(videos, tables, lut, owner, nf, sequence.num_frames)
    point_labels, frames_pts = _point_labels(sequence, recon, owner, nf)
    # 3.5 volume, and a masklet is dynamic when most of its voxels lie on moving components
    volume = np.bincount(owner, minlength=nf + 1)
    dyn_comp = np.concatenate([[False], recon.dynamic])
    on_dyn = np.bincount(owner, weights=dyn_comp[recon.component].astype(np.float64), minlength=nf + 1)
    masklets = []
    for f, members in enumerate(fused_members, start=1):
        masklets.append(FusedMasklet(
            id=f, class_id=class_of[members[0]], members=list(members),
            cameras=sorted({camera_of[m] for m in members}), voxels=np.flatnonzero(owner == f),
            score=float(score[f]), volume=int(volume[f]), dynamic=bool(on_dyn[f] > 0.5 * max(volume[f], 1)),
            frames_img=sorted(frames_img[f]), frames_pts=sorted(frames_pts[f]),
            voxels_before_filter=int(sum(before[m] for m in members))))
    return FusionResult(masklets=masklets, voxel_owner=owner, image_to_fused=image_to_fused,
                        point_labels=point_labels)


def project_masklets(sequence, videos: dict, *, extrinsics: dict[str, np.ndarray] | None = None) -> list[np.ndarray]:
    """The baseline without 4D fusion: each LiDAR point takes the video masklet id of the pixel
    it projects to (the first camera that has one), with no occlusion test.

    Arguments:
      sequence: the sequence.
      videos: ``{camera: VideoMasklets}``.
      extrinsics: ``{camera: camera_to_lidar}`` to project with (default: the sequence's).
    """
    out = []
    for t, fr in enumerate(sequence.frames):
        pts = np.asarray(fr.points, np.float64)
        lab = np.zeros(len(pts), np.int32)
        for c, vid in videos.items():
            cam = sequence.cameras[c]
            c2l = cam.camera_to_lidar if extrinsics is None else extrinsics[c]
            uv, z = project(pts, cam.K, c2l)
            pix = np.rint(uv).astype(np.int64)
            ok = (z > 0) & (pix[:, 0] >= 0) & (pix[:, 0] < cam.width) & (pix[:, 1] >= 0) & (pix[:, 1] < cam.height)
            ok &= lab == 0
            lab[ok] = vid.labels[t][pix[ok, 1], pix[ok, 0]]
        out.append(lab)
    return out
