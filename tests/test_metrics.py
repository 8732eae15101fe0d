"""Metrics against plain references written out here (micrograd style).

The library uses vectorised numpy and cv2.dilate; the references use python loops and a
Euclidean distance transform, which is the DAVIS definition read literally: a boundary pixel is
matched if the other boundary has a pixel within `tol` pixels. For an integer tolerance r,
dilating by the disk {dy^2 + dx^2 <= r^2} and thresholding the distance at <= r select the same
pixels (squared distances between pixels are integers), so the two must agree exactly.
"""

import json
import math

import numpy as np
import pytest
import torch
from scipy import ndimage

from sam4d_lite import metrics
from sam4d_lite.metrics import StreamScores, boundary_f, boundary_map, boundary_tolerance, iou, is_mismatch

# --------------------------------------------------------------------------- references


def ref_iou(pred, gt):
    inter = union = 0
    for p, g in zip(np.asarray(pred).ravel().tolist(), np.asarray(gt).ravel().tolist()):
        inter += bool(p) and bool(g)
        union += bool(p) or bool(g)
    return 1.0 if union == 0 else inter / union


def ref_boundary_map(mask):
    # DAVIS seg2bmap, one pixel at a time: differs from an existing right/bottom/bottom-right pixel.
    h, w = mask.shape
    b = np.zeros((h, w), bool)
    for y in range(h):
        for x in range(w):
            for dy, dx in ((0, 1), (1, 0), (1, 1)):
                if y + dy < h and x + dx < w and mask[y, x] != mask[y + dy, x + dx]:
                    b[y, x] = True
    return b


def ref_boundary_map_padded(mask):
    # The same rule without loops, for large images: pad by edge replication. A missing
    # neighbour then copies one that is already compared (or the pixel itself), adding nothing.
    m = np.pad(mask, ((0, 1), (0, 1)), mode="edge")
    h, w = mask.shape
    return (mask != m[:h, 1:]) | (mask != m[1:, :w]) | (mask != m[1:, 1:])


def ref_boundary_f(pred, gt, bound_th=0.008):
    pb, gb = ref_boundary_map_padded(pred), ref_boundary_map_padded(gt)
    n_p, n_g = pb.sum(), gb.sum()
    # DAVIS f_measure's empty cases.
    if n_p == 0 and n_g == 0:
        return 1.0
    if n_p == 0 or n_g == 0:
        return 0.0
    tol = math.ceil(bound_th * math.sqrt(pred.shape[0] ** 2 + pred.shape[1] ** 2))
    # Distance from every pixel to the nearest boundary pixel of the other map.
    dist_to_g = ndimage.distance_transform_edt(~gb)
    dist_to_p = ndimage.distance_transform_edt(~pb)
    precision = (pb & (dist_to_g <= tol)).sum() / n_p
    recall = (gb & (dist_to_p <= tol)).sum() / n_g
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def blob(rng, shape, sigma=3.0, fill=0.3):
    """A random smooth blob mask (thresholded smoothed noise), several components possible."""
    noise = ndimage.gaussian_filter(rng.standard_normal(shape), sigma)
    return noise > np.quantile(noise, 1 - fill)


def perturb(rng, mask, p=0.15):
    """A plausible prediction: the mask grown or shrunk a little, with a few stray pixels."""
    out = ndimage.binary_dilation(mask) if rng.random() < 0.5 else ndimage.binary_erosion(mask)
    out ^= rng.random(mask.shape) < p * 0.05
    return out


# --------------------------------------------------------------------------- IoU


@pytest.mark.parametrize("shape", [(7,), (300,), (13, 17), (30, 40)])
def test_iou_matches_loop(shape):
    rng = np.random.default_rng(0)
    for _ in range(5):
        p, g = rng.random(shape) < 0.4, rng.random(shape) < 0.4
        assert iou(p, g) == pytest.approx(ref_iou(p, g), abs=1e-12)


def test_iou_empty_cases():
    empty, full = np.zeros((4, 5), bool), np.ones((4, 5), bool)
    assert iou(empty, empty) == 1.0  # DAVIS J of empty/empty
    assert iou(empty, full) == 0.0
    assert iou(full, empty) == 0.0
    assert iou(np.zeros(0, bool), np.zeros(0, bool)) == 1.0  # a scan with no points


def test_inputs_torch_and_int():
    rng = np.random.default_rng(1)
    p, g = rng.random((9, 11)) < 0.5, rng.random((9, 11)) < 0.5
    want = iou(p, g)
    assert iou(torch.from_numpy(p), torch.from_numpy(g)) == want
    assert iou(p.astype(np.uint8), g.astype(np.int64)) == want
    assert iou(torch.from_numpy(p).float(), g.astype(np.float32)) == want
    assert boundary_f(torch.from_numpy(p), g) == boundary_f(p, g)


def test_errors_name_the_argument():
    a = np.zeros((4, 4), bool)
    with pytest.raises(ValueError, match="pred and gt.*shape"):
        iou(a, np.zeros((4, 5), bool))
    with pytest.raises(ValueError, match="gt must be a binary mask"):
        iou(a, np.full((4, 4), 2))
    with pytest.raises(ValueError, match="pred must be a binary mask"):
        iou(np.full((4, 4), 0.5), a)
    with pytest.raises(ValueError, match="pred must be a binary mask"):
        iou(torch.randn(4, 4), a)  # logits: threshold them first
    with pytest.raises(ValueError, match="2-D"):
        boundary_f(np.zeros(16, bool), np.zeros(16, bool))
    s = StreamScores()
    with pytest.raises(ValueError, match="modality"):
        s.add(1, 0, "lidar", a, a)
    with pytest.raises(ValueError, match="1-D"):
        s.add(1, 0, "pts", a, a)  # an image mask under the LiDAR key
    s.add(1, 0, "img", a, a)
    with pytest.raises(ValueError, match="already added"):
        s.add(1, 0, "img", a, a)
    with pytest.raises(ValueError, match=r"masks\['img'\].*one mask per object"):
        s.add_frame(1, [1, 2], {"img": np.zeros((1, 4, 4), bool)}, {"img": np.zeros((4, 4), int)})


# --------------------------------------------------------------------------- boundary F


def test_boundary_map_matches_seg2bmap_loop():
    rng = np.random.default_rng(2)
    for shape in [(1, 1), (1, 6), (6, 1), (9, 13), (20, 16)]:
        for fill in (0.2, 0.5):
            m = rng.random(shape) < fill
            np.testing.assert_array_equal(boundary_map(m), ref_boundary_map(m))
            np.testing.assert_array_equal(ref_boundary_map_padded(m), ref_boundary_map(m))
    # The image border is not a boundary: a full mask has none.
    assert not boundary_map(np.ones((5, 7), bool)).any()


def test_tolerance_and_disk():
    assert boundary_tolerance((480, 854)) == 8  # DAVIS 480p: ceil(0.008 * 979.6)
    assert boundary_tolerance((64, 64)) == 1
    assert boundary_tolerance((256, 256)) == 3
    assert boundary_tolerance((10, 10), bound_th=2) == 2  # >= 1 means pixels, as in DAVIS
    r = 3
    ys, xs = np.nonzero(metrics.disk(r))
    assert set(zip(ys - r, xs - r)) == {
        (y, x) for y in range(-r, r + 1) for x in range(-r, r + 1) if y * y + x * x <= r * r
    }


def test_boundary_f_tolerance_is_inclusive():
    # 256x256: tolerance 3 px. A square shifted by 3 px still matches fully, by 4 px it does not.
    gt = np.zeros((256, 256), bool)
    gt[100:150, 100:150] = True
    assert boundary_f(np.roll(gt, 3, axis=1), gt) == 1.0
    assert boundary_f(np.roll(gt, 4, axis=1), gt) < 1.0
    # A diagonal shift (2, 2) moves every boundary pixel at most sqrt(8) < 3 away.
    assert boundary_f(np.roll(gt, (2, 2), axis=(0, 1)), gt) == 1.0


def test_boundary_f_empty_cases():
    empty = np.zeros((32, 32), bool)
    some = empty.copy()
    some[10:20, 5:15] = True
    full = np.ones((32, 32), bool)
    assert boundary_f(empty, empty) == 1.0  # both boundaries empty: P = R = 1
    assert boundary_f(empty, some) == 0.0  # P = 1, R = 0
    assert boundary_f(some, empty) == 0.0  # P = 0, R = 1
    assert boundary_f(full, full) == 1.0  # full masks have empty boundaries too (DAVIS seg2bmap)
    assert boundary_f(full, some) == 0.0


# Tolerances 1, 1, 2, 3 and 8 pixels (DAVIS 480p).
@pytest.mark.parametrize("shape", [(48, 64), (64, 48), (90, 160), (256, 256), (480, 854)])
def test_boundary_f_matches_distance_transform(shape):
    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    for sigma in (1.0, 3.0, 6.0):
        gt = blob(rng, shape, sigma)
        shifted = np.roll(gt, boundary_tolerance(shape) + 1, axis=1)  # just past the tolerance
        for pred in (perturb(rng, gt), blob(rng, shape, sigma), np.roll(gt, 2, axis=0), shifted):
            assert boundary_f(pred, gt) == pytest.approx(ref_boundary_f(pred, gt), abs=1e-12)


# --------------------------------------------------------------------------- NMP


def test_nmp_hand_made():
    gt = np.zeros((10, 10), bool)
    gt[:, :] = True  # 100 pixels
    one_px = np.zeros((10, 10), bool)
    one_px[0, 0] = True
    assert not is_mismatch(gt, gt)
    assert not is_mismatch(one_px, gt)  # IoU = 1/100 = 0.01 exactly: not below the threshold
    assert is_mismatch(np.zeros_like(gt), gt)  # nothing predicted for a present object
    assert not is_mismatch(one_px, np.zeros_like(gt))  # object absent from the truth: not counted

    # Object 7 in 4 LiDAR frames: hit, miss (disjoint), absent with a false positive, empty prediction.
    pts_gt = np.zeros(200, bool)
    pts_gt[:100] = True
    s = StreamScores()
    s.add(7, 0, "pts", pts_gt, pts_gt)
    s.add(7, 1, "pts", ~pts_gt, pts_gt)
    s.add(7, 2, "pts", pts_gt, np.zeros(200, bool))
    s.add(7, 3, "pts", np.zeros(200, bool), pts_gt)
    out = s.summary()
    assert out["lidar_nmp"] == 2
    assert out["lidar_miou"] == pytest.approx(100 / 3)  # frames 0, 1, 3; frame 2 is not counted
    assert out["image_miou"] is None and out["image_jf"] is None and out["image_nmp"] is None


# --------------------------------------------------------------------------- StreamScores


def rect(shape, y0, y1, x0, x1):
    m = np.zeros(shape, bool)
    m[y0:y1, x0:x1] = True
    return m


def test_stream_scores_two_objects_known_answer():
    H, W = 40, 40
    N = 8

    def pts(idx):
        return np.isin(np.arange(N), idx)

    a = rect((H, W), 5, 15, 5, 15)
    a_half = rect((H, W), 5, 15, 5, 10)
    b = rect((H, W), 20, 30, 20, 30)
    s = StreamScores()
    # Object 1: image IoU 1 and 0.5; LiDAR IoU 0.25 in frame 0, absent from the truth in frame 1.
    s.add(1, 0, "img", a, a)
    s.add(1, 1, "img", a_half, a)
    s.add(1, 0, "pts", pts([0, 1, 2, 3]), pts([0]))
    s.add(1, 1, "pts", pts([4]), pts([]))
    # Object 2: image frame 0 predicted elsewhere (IoU 0, a mismatch); frame 1 absent, nothing predicted.
    # LiDAR IoU 1 in both frames.
    s.add(2, 0, "img", a, b)
    s.add(2, 1, "img", np.zeros((H, W), bool), np.zeros((H, W), bool))
    s.add(2, 0, "pts", pts([5, 6]), pts([5, 6]))
    s.add(2, 1, "pts", pts([7]), pts([7]))
    out = s.summary()
    assert list(out) == ["image_miou", "image_jf", "image_nmp", "lidar_miou", "lidar_nmp"]
    assert json.loads(json.dumps(out)) == out  # goes into the evaluation JSON as is
    # Per object then over objects: (mean(1, 0.5) + mean(0)) / 2, not the frame-pooled 50.
    assert out["image_miou"] == pytest.approx(37.5)
    assert out["lidar_miou"] == pytest.approx((0.25 + 1.0) / 2 * 100)
    assert out["image_nmp"] == 1 and out["lidar_nmp"] == 0
    # DAVIS J over all frames added (object 2's absent frame scores J = F = 1).
    j = ((1 + 0.5) / 2 + (0 + 1) / 2) / 2
    f = ((1 + ref_boundary_f(a_half, a)) / 2 + (0 + 1) / 2) / 2
    assert out["image_jf"] == pytest.approx(100 * (j + f) / 2)
    per = s.per_object()
    assert per["img"][2]["frames"] == 1 and per["img"][2]["j"] == 0.5


def test_stream_scores_jf_random_blobs():
    # J&F of a few objects over a few frames against the references, averaged as DAVIS does.
    rng = np.random.default_rng(5)
    shape = (48, 64)
    s = StreamScores()
    j_obj, f_obj, iou_obj = [], [], []
    for obj in range(3):
        js, fs = [], []
        for t in range(5):
            gt = blob(rng, shape, sigma=2.5 + obj)
            pred = perturb(rng, gt) if t % 4 else blob(rng, shape, sigma=3.0)
            s.add(("seq0", obj), t, "img", pred, gt)
            js.append(ref_iou(pred, gt))
            fs.append(ref_boundary_f(pred, gt))
        j_obj.append(np.mean(js))
        f_obj.append(np.mean(fs))
        iou_obj.append(np.mean(js))  # every frame has the object here, so mIoU uses the same frames
    out = s.summary()
    assert out["image_jf"] == pytest.approx(100 * (np.mean(j_obj) + np.mean(f_obj)) / 2, abs=1e-9)
    assert out["image_miou"] == pytest.approx(100 * np.mean(iou_obj), abs=1e-9)
    assert out["lidar_miou"] is None and out["lidar_nmp"] is None


def test_add_frame_matches_add():
    # The predictor's shapes: stacks of masks per modality, truth as instance id maps.
    rng = np.random.default_rng(6)
    H, W, N = 24, 32, 50
    ids_img = rng.integers(0, 4, (H, W))
    ids_pts = rng.integers(0, 4, N)
    obj_ids = [1, 3]
    masks = {
        "img": torch.from_numpy(rng.random((2, H, W)) < 0.3),
        "pts": torch.from_numpy(rng.random((2, N)) < 0.3),
    }
    a, b = StreamScores(), StreamScores()
    a.add_frame(0, obj_ids, masks, {"img": ids_img, "pts": torch.from_numpy(ids_pts)})
    for k, o in enumerate(obj_ids):
        b.add(o, 0, "img", masks["img"][k], ids_img == o)
        b.add(o, 0, "pts", masks["pts"][k], ids_pts == o)
    assert a.summary() == b.summary()
    # A modality without truth is skipped, not an error.
    c = StreamScores()
    c.add_frame(0, obj_ids, masks, {"pts": ids_pts})
    assert c.summary()["image_miou"] is None and c.summary()["lidar_miou"] is not None
