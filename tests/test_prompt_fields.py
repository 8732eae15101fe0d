"""Prompt fields (prompt_fields.py): each prompt kind lands where its geometry says, in both modalities."""

import pytest
import torch

from data_synth import SceneConfig, generate_sequence
from sam4d_lite.modeling.geometry import project
from sam4d_lite.modeling.frame import FrameInput
from sam4d_lite.modeling.model import SAM4DLite
from sam4d_lite.modeling.prompt_fields import MASK, object_fields
from sam4d_lite.modeling.prompts import ModalityPrompt, ObjectPrompt
from sam4d_lite.train import tiny_config


@pytest.fixture(scope="module")
def frame():
    seq = generate_sequence(SceneConfig(seed=3, num_frames=1, image_width=96, image_height=64, lidar_columns=256))
    model = SAM4DLite(tiny_config())
    with torch.no_grad():
        return model.encode_frame(FrameInput.from_sequence(seq, 0)), model


def _cells(frame):
    """Stride-4 cell (row, col) of every point, and whether it projects into the image."""
    cam = frame.camera
    uv, z = project(frame.points.double(), cam.K.double(), cam.camera_to_lidar.double())
    h4, w4 = frame.image.s4.shape[-2:]
    # Integer pixel centres: cell j holds the pixels whose centre u has 4j - 0.5 <= u < 4j + 3.5.
    cu = torch.floor((uv[:, 0] + 0.5) * w4 / cam.image_size).long()
    cv = torch.floor((uv[:, 1] + 0.5) * h4 / cam.image_size).long()
    ok = (z > 0.1) & (cu >= 0) & (cu < w4) & (cv >= 0) & (cv < h4)
    return cv, cu, ok


def test_image_mask_prompt_fills_its_cells_and_the_points_behind_them(frame):
    frame, model = frame
    h4, w4 = frame.image.s4.shape[-2:]
    mask = torch.zeros(h4, w4)
    mask[4:9, 3:10] = 1.0
    f = object_fields(ObjectPrompt({"img": ModalityPrompt(mask=mask)}), frame, model.modalities)
    assert torch.equal(f["img"][:, MASK].reshape(h4, w4), mask)
    assert not f["img"][:, :MASK].any()  # a mask is neither a click nor a box
    cv, cu, ok = _cells(frame)
    expect = torch.zeros(frame.num_points)
    expect[ok] = mask[cv[ok], cu[ok]]
    assert torch.equal(f["pts"][:, MASK], expect) and expect.sum() > 0
    # A mask at the model image's resolution is averaged down to the same cells.
    S = frame.camera.image_size
    big = torch.nn.functional.interpolate(mask[None, None], size=(S, S), mode="nearest")[0, 0]
    f2 = object_fields(ObjectPrompt({"img": ModalityPrompt(mask=big)}), frame, model.modalities)
    assert torch.allclose(f2["img"][:, MASK], f["img"][:, MASK])


def test_lidar_mask_prompt_marks_its_points_and_their_image_cells(frame):
    frame, model = frame
    cv, cu, ok = _cells(frame)
    sel = torch.zeros(frame.num_points)
    idx = torch.nonzero(ok).flatten()[:40]
    sel[idx] = 0.8
    f = object_fields(ObjectPrompt({"pts": ModalityPrompt(mask=sel)}), frame, model.modalities)
    assert torch.equal(f["pts"][:, MASK], sel)
    h4, w4 = frame.image.s4.shape[-2:]
    expect = torch.zeros(h4 * w4)
    expect[cv[idx] * w4 + cu[idx]] = 0.8
    assert torch.allclose(f["img"][:, MASK], expect)


def test_click_gaussian_peaks_at_the_click(frame):
    frame, model = frame
    S = frame.camera.image_size
    f = object_fields(ObjectPrompt({"img": ModalityPrompt(points=torch.tensor([[S / 2, S / 2]]), labels=torch.tensor([1]))}),
                      frame, model.modalities)
    h4, w4 = frame.image.s4.shape[-2:]
    peak = int(torch.argmax(f["img"][:, 0]))
    assert abs(peak // w4 - h4 / 2) <= 1 and abs(peak % w4 - w4 / 2) <= 1
    assert not f["img"][:, 1:].any()


def test_a_batch_of_objects_gets_the_fields_each_object_gets_alone(frame):
    """prompt_fields batches every object's mask prompts (per modality and resolution): the same
    fields as each object alone, whatever mix of prompt kinds and mask resolutions the batch holds."""
    from sam4d_lite.modeling.prompt_fields import prompt_fields

    frame, model = frame
    h4, w4 = frame.image.s4.shape[-2:]
    S = frame.camera.image_size
    g = torch.Generator().manual_seed(0)
    prompts = [
        ObjectPrompt({"img": ModalityPrompt(mask=torch.rand(h4, w4, generator=g)),
                      "pts": ModalityPrompt(mask=torch.rand(frame.num_points, generator=g))}),
        None,
        ObjectPrompt({"img": ModalityPrompt(points=torch.tensor([[S / 3, S / 2]]), labels=torch.tensor([1]))}),
        ObjectPrompt({"img": ModalityPrompt(mask=(torch.rand(S, S, generator=g) > 0.7).float())}),  # model side
        ObjectPrompt({"pts": ModalityPrompt(mask=torch.rand(frame.num_points, generator=g),
                                            points=frame.points[:1], labels=torch.tensor([0]))}),
        ObjectPrompt({"img": ModalityPrompt(mask=torch.rand(h4, w4, generator=g),
                                            box=torch.tensor([[2.0, 3.0], [S / 2, S / 2]]))}),
    ]
    batch = prompt_fields(prompts, frame, model.modalities)
    for b, p in enumerate(prompts):
        alone = object_fields(p, frame, model.modalities)
        for m in model.modalities:
            torch.testing.assert_close(batch[m][b], alone[m], msg=f"object {b}, {m}")
    assert batch["img"][0, :, MASK].max() > 0 and batch["pts"][3, :, MASK].max() > 0  # masks crossed over
