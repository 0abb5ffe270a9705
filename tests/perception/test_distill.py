"""Distillation loss, metrics, label mapping and a short real training run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from perception.distill import (
    DistillConfig,
    FrameSet,
    camvid_to_prompt_labels,
    compute_teacher_targets,
    evaluate_free_space,
    free_space_iou,
    kl_distillation_loss,
    load_camvid,
    sim_to_prompt_labels,
    train_student,
)
from perception.student import FreeSpaceStudent, StudentConfig
from stack.paths import data_root

PROMPTS = ["walkway", "road", "curb line", "grass", "obstacle", "building", "person", "sky"]


def test_kl_hand_case() -> None:
    p = torch.tensor([0.5, 0.5]).view(1, 2, 1, 1)
    s = torch.tensor([0.0, math.log(3.0)]).view(1, 2, 1, 1)  # q = [0.25, 0.75]
    want = 0.5 * math.log(0.5 / 0.25) + 0.5 * math.log(0.5 / 0.75)
    assert kl_distillation_loss(s, p).item() == pytest.approx(want, rel=1e-6)


def test_kl_mean_over_pixels_zero_probs_and_identity() -> None:
    # pixel 1: teacher one-hot [1, 0], student q = [0.5, 0.5] -> ln 2; pixel 2: identical -> 0
    p = torch.tensor([[1.0, 0.2], [0.0, 0.8]]).view(1, 2, 1, 2)  # [class, pixel]
    s = torch.tensor([[0.0, math.log(0.2)], [0.0, math.log(0.8)]]).view(1, 2, 1, 2)
    assert kl_distillation_loss(s, p).item() == pytest.approx(math.log(2.0) / 2, rel=1e-6)
    logits = torch.randn(2, 5, 3, 4)
    assert kl_distillation_loss(logits, torch.softmax(logits, 1)).item() == pytest.approx(
        0.0, abs=1e-6
    )
    with pytest.raises(ValueError):
        kl_distillation_loss(logits, torch.softmax(logits, 1)[:, :4])


def test_free_space_iou_hand_case() -> None:
    pred = np.array([[1, 1, 0, 0]], bool)
    gt = np.array([[1, 0, 1, 0]], bool)
    assert free_space_iou(pred, gt, None) == pytest.approx(1 / 3)
    valid = np.array([[1, 1, 0, 1]], bool)
    assert free_space_iou(pred, gt, valid) == pytest.approx(1 / 2)
    assert math.isnan(free_space_iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool), None))


def test_camvid_label_mapping() -> None:
    ids = np.array([[3, 4, 11, 0, 9, 8]])
    got = camvid_to_prompt_labels(ids, PROMPTS)
    assert got.tolist() == [[1, 0, -1, 7, 6, 4]]
    got = camvid_to_prompt_labels(ids, ["walkway", "road", "obstacle"])
    assert got.tolist() == [[1, 0, -1, 2, 2, 2]]


def test_sim_label_mapping() -> None:
    classes = [
        {"id": 0, "name": "unlabelled", "free_space": False},
        {"id": 1, "name": "road", "free_space": True},
        {"id": 2, "name": "sidewalk", "free_space": True},
        {"id": 3, "name": "crossing", "free_space": True},
        {"id": 4, "name": "curb", "free_space": False},
        {"id": 7, "name": "wall", "free_space": False},
        {"id": 12, "name": "bollard", "free_space": False},
        {"id": 17, "name": "pedestrian", "free_space": False},
        {"id": 19, "name": "sky", "free_space": False},
    ]
    ids = np.array([[0, 1, 2, 3, 4, 7, 12, 17, 19, 30]])
    got = sim_to_prompt_labels(ids, classes, PROMPTS)
    assert got.tolist() == [[-1, 1, 0, 1, 2, 5, 4, 6, 7, -1]]
    got = sim_to_prompt_labels(ids, classes, ["walkway", "road", "obstacle"])
    assert got.tolist() == [[-1, 1, 0, 1, 2, 2, 2, 2, 2, -1]]


def _stripe_teacher(images: torch.Tensor) -> torch.Tensor:
    """A fixed, fully specified teacher: 'sky' above the image middle, 'road' below."""
    b, _, h, w = images.shape
    logits = torch.full((b, len(PROMPTS), h // 2, w // 2), -4.0)
    logits[:, 7, : h // 4] = 4.0
    logits[:, 1, h // 4 :] = 4.0
    return logits


def test_teacher_targets_resized_and_normalised() -> None:
    images = np.random.default_rng(0).integers(0, 255, (3, 16, 24, 3), dtype=np.uint8)
    probs = compute_teacher_targets(_stripe_teacher, images, batch_size=2)
    assert probs.shape == (3, len(PROMPTS), 16, 24) and probs.dtype == np.float16
    np.testing.assert_allclose(probs.astype(np.float32).sum(1), 1.0, atol=2e-3)
    assert probs[0, 7, 0, 0] > 0.99 and probs[0, 1, -1, 0] > 0.99
    # native-size frames, targets at the (smaller) training size
    small = compute_teacher_targets(_stripe_teacher, images, batch_size=2, out_hw=(8, 12))
    assert small.shape == (3, len(PROMPTS), 8, 12)
    assert small[0, 7, 0, 0] > 0.99 and small[0, 1, -1, 0] > 0.99


def test_short_distillation_learns_the_teacher() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (16, 32, 32, 3), dtype=np.uint8)
    images[:, 16:] //= 3  # a darker lower half, so the task is learnable from pixels
    probs = compute_teacher_targets(_stripe_teacher, images)
    model = FreeSpaceStudent(PROMPTS, StudentConfig(widths=(8, 16, 16, 16), decoder_width=16))
    cfg = DistillConfig(batch_size=4, steps=60, lr=1e-2, hflip=True)
    losses = train_student(model, images, cfg, teacher_probs=probs)
    assert len(losses) == 60
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:5])
    free = np.zeros((16, 32, 32), bool)
    free[:, 16:] = True
    iou = evaluate_free_space(model, FrameSet(images=images, free=free), [0, 1])
    assert iou > 0.8


def test_train_student_needs_one_target_kind() -> None:
    model = FreeSpaceStudent(PROMPTS, StudentConfig(widths=(4, 4, 4, 4), decoder_width=4))
    images = np.zeros((2, 16, 16, 3), np.uint8)
    with pytest.raises(ValueError):
        train_student(model, images, DistillConfig(steps=1))


def test_camvid_loader_and_supervised_labels() -> None:
    if not (data_root() / "camvid" / "val").exists():
        pytest.skip(f"CamVid sample not found under {data_root()} (set CURBSIDE_DATA)")
    frames = load_camvid("val", (160, 120), prompts=PROMPTS, limit=2)
    assert frames.images.shape == (2, 120, 160, 3)
    assert frames.free.shape == frames.valid.shape == frames.labels.shape == (2, 120, 160)
    assert 0.1 < frames.free.mean() < 0.9
    assert set(np.unique(frames.labels)) <= set(range(-1, len(PROMPTS)))
    free_lab = np.isin(frames.labels, [0, 1])
    np.testing.assert_array_equal(free_lab, frames.free)


def test_stride_loader_takes_the_native_pixels_and_their_labels(tmp_path) -> None:
    from PIL import Image

    from perception.distill import load_sim_export
    from perception.student import subsample_frame

    rng = np.random.default_rng(3)
    root = tmp_path / "export"
    (root / "images").mkdir(parents=True)
    (root / "semantic").mkdir()
    classes = [
        {"id": 0, "name": "unlabelled"},
        {"id": 1, "name": "sidewalk", "free_space": True},
        {"id": 2, "name": "wall"},
    ]
    (root / "classes.json").write_text(json.dumps(classes))
    img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    ids = rng.integers(0, 3, (48, 64), dtype=np.uint8)
    Image.fromarray(img).save(root / "images" / "000000.png")
    Image.fromarray(ids).save(root / "semantic" / "000000.png")
    got = load_sim_export(root, (16, 12), prompts=PROMPTS, resample="stride")
    np.testing.assert_array_equal(got.images[0], subsample_frame(img, 4))
    sub_ids = subsample_frame(ids, 4)
    np.testing.assert_array_equal(got.free[0], sub_ids == 1)
    np.testing.assert_array_equal(got.valid[0], sub_ids != 0)
    assert got.labels[0][sub_ids == 2].tolist() == [PROMPTS.index("building")] * int(
        (sub_ids == 2).sum()
    )
    # the bilinear loader gives a resized image of the same size, not the same pixels
    bil = load_sim_export(root, (16, 12), resample="bilinear")
    assert bil.images.shape == got.images.shape
    assert not np.array_equal(bil.images, got.images)
    with pytest.raises(ValueError, match="integer stride"):
        load_sim_export(root, (20, 15), resample="stride")
