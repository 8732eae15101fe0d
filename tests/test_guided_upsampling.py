"""Guided upsampling: the filter against its written definition (a ridge regression per window, by
plain loops), what it does at an edge, and how the model uses it for output masks."""

import numpy as np
import pytest
import torch

from sam4d_lite.guided_upsampling import GuidedFilter, box_mean


def reference_guided_filter(I: np.ndarray, p: np.ndarray, r: int, eps: float) -> np.ndarray:
    """He et al.'s definition, loop by loop: in every window w_k (clipped at the border) fit
    p ~ a_k . I + b_k by ridge regression; each pixel averages the fits of the windows holding it."""
    H, W, _ = I.shape
    a = np.zeros((H, W, 3))
    b = np.zeros((H, W))
    for y in range(H):
        for x in range(W):
            win = (slice(max(0, y - r), y + r + 1), slice(max(0, x - r), x + r + 1))
            X = I[win].reshape(-1, 3)
            t = p[win].reshape(-1)
            mu, tm = X.mean(0), t.mean()
            cov = (X - mu).T @ (X - mu) / len(X)
            a[y, x] = np.linalg.solve(cov + eps * np.eye(3), (X - mu).T @ (t - tm) / len(X))
            b[y, x] = tm - a[y, x] @ mu
    q = np.zeros((H, W))
    for y in range(H):
        for x in range(W):
            win = (slice(max(0, y - r), y + r + 1), slice(max(0, x - r), x + r + 1))
            q[y, x] = (a[win].reshape(-1, 3).mean(0) @ I[y, x]) + b[win].mean()
    return q


@pytest.mark.parametrize("r,eps", [(1, 1e-2), (2, 1e-4)])
def test_filter_matches_the_per_window_ridge_regression(r, eps):
    rng = np.random.default_rng(0)
    I = rng.random((7, 9, 3))
    p = rng.random((2, 7, 9))
    q = GuidedFilter(I.astype(np.float32), r, eps)(torch.from_numpy(p).float())
    for i in range(2):
        np.testing.assert_allclose(q[i].numpy(), reference_guided_filter(I, p[i], r, eps), atol=2e-4)


def test_box_mean_averages_the_pixels_each_clipped_window_holds():
    x = torch.arange(20, dtype=torch.float32).reshape(1, 4, 5)
    m = box_mean(x, 1)
    assert m[0, 0, 0] == pytest.approx(float(x[0, :2, :2].mean()))
    assert m[0, 2, 2] == pytest.approx(float(x[0, 1:4, 1:4].mean()))


def test_a_boundary_a_pixel_off_moves_to_the_colour_edge():
    H, W, edge = 12, 20, 10  # the object (white) starts at column 10
    I = np.zeros((H, W, 3), np.uint8)
    I[:, edge:] = 255
    cols = np.arange(W, dtype=np.float32)
    p = torch.from_numpy(np.tile(1 / (1 + np.exp(-(cols - 8.5) * 1.5)), (1, H, 1))).float()  # 1.5 px early
    assert (p[0, 0] > 0.5).nonzero()[0].item() == 9
    q = GuidedFilter(I, 3, 1e-4)(p)
    assert torch.equal(q[0] > 0.5, torch.from_numpy(np.tile(cols >= edge, (H, 1))))
    # nothing in, nothing out: no mask grows out of the image's edges alone
    assert torch.allclose(GuidedFilter(I, 3, 1e-4)(torch.zeros(1, H, W)), torch.zeros(1, H, W), atol=1e-6)


def test_bad_arguments_are_named():
    img = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="guide"):
        GuidedFilter(np.zeros((8, 8)), 2, 1e-4)
    with pytest.raises(ValueError, match="radius"):
        GuidedFilter(img, 0, 1e-4)
    with pytest.raises(ValueError, match="eps"):
        GuidedFilter(img, 2, 0.0)
    with pytest.raises(ValueError, match=r"p must be \(B, 8, 8\)"):
        GuidedFilter(img, 2, 1e-4)(torch.zeros(1, 8, 9))


def test_returned_masks_follow_the_image_with_the_extra_and_are_bilinear_without():
    import torch.nn.functional as F

    from sam4d_lite.extras import Extras
    from sam4d_lite.modeling.frame import FrameInput
    from sam4d_lite.modeling.model import SAM4DLite
    from sam4d_lite.predictor import SAM4DPredictor
    from sam4d_lite.train import tiny_config

    model = SAM4DLite(tiny_config(image_size=64))
    image = np.zeros((64, 64, 3), np.uint8)
    image[20:44, 26:42] = (200, 60, 60)  # a red box: rows 20-43, columns 26-41
    fi = FrameInput(frame_idx=0, lidar_to_world=np.eye(4), points=np.random.default_rng(0).normal(size=(50, 3)) * 5,
                    image=image, K=np.array([[64.0, 0, 32], [0, 64, 32], [0, 0, 1]]), camera_to_lidar=np.eye(4))
    with torch.no_grad():
        frame = model.encode_frame(fi)
    # A coarse stride-4 mask of the box, 2 pixels too far left (columns 24-39).
    coarse = torch.full((1, 16, 16), -10.0)
    coarse[0, 5:11, 6:10] = 10.0
    bilinear = F.interpolate(coarse[:, None], size=(64, 64), mode="bilinear", align_corners=False)[:, 0]
    assert torch.equal(SAM4DPredictor(model).upsample_image_logits(coarse, frame), bilinear)
    extras = Extras(guided_upsampling=True)
    guided = SAM4DPredictor(model, extras=extras).upsample_image_logits(coarse, frame)
    truth = torch.zeros(64, 64, dtype=torch.bool)
    truth[20:44, 26:42] = True

    def iou(a, b):
        return float((a & b).sum() / (a | b).sum())

    assert iou(guided[0] > 0, truth) > iou(bilinear[0] > 0, truth) + 0.05
    # the logits are the filter's output, clamped, with 0 at p = 0.5
    q = GuidedFilter(frame.guide, extras.guided_radius, extras.guided_eps)(torch.sigmoid(bilinear))
    torch.testing.assert_close(guided, torch.logit(q.clamp(1e-4, 1 - 1e-4)), atol=1e-3, rtol=0)
    assert "guided_filter" in frame._cache  # the image terms are computed once per frame
    assert SAM4DPredictor(model, extras=extras).upsample_image_logits(coarse[:0], frame).shape == (0, 64, 64)


def test_filtering_around_each_mask_only_is_exact():
    rng = np.random.default_rng(1)
    I = (rng.random((40, 50, 3)) * 255).astype(np.uint8)
    p = torch.zeros(3, 40, 50)
    p[0, 5:12, 30:41] = torch.rand(7, 11)  # one blob
    p[1, 0:4, 0:6] = 1.0  # one at the image corner
    f = GuidedFilter(I, 3, 1e-4)
    torch.testing.assert_close(f(p, support=1e-3), f(p), atol=1e-5, rtol=0)
