"""The free-space student network and its checkpoints."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from perception.student import (
    FreeSpaceStudent,
    StudentConfig,
    build_student,
    free_space_probability,
    load_student,
    save_student,
    student_prompts,
)
from perception.trim import count_macs, trim_round


def test_forward_shapes_any_size() -> None:
    model = FreeSpaceStudent(["a", "b", "c"], StudentConfig(widths=(8, 8, 8, 8), decoder_width=8))
    model.eval()
    for h, w in ((48, 64), (37, 53)):
        with torch.no_grad():
            y = model(torch.rand(2, 3, h, w))
        assert y.shape == (2, 3, h, w)
        p = free_space_probability(y, [0, 1])
        assert p.shape == (2, h, w) and float(p.min()) >= 0 and float(p.max()) <= 1


def test_default_is_the_agreed_prompt_list_and_wide() -> None:
    prompts, free = student_prompts()
    model = build_student()
    assert model.classes == prompts and model.free_indices == free
    assert model.head.out_channels == len(prompts)
    macs, params = count_macs(model, 480, 640)
    assert macs > 10e9 and params > 1e6  # wide on purpose: trimming removes the width


def test_bad_free_indices_rejected() -> None:
    with pytest.raises(ValueError):
        FreeSpaceStudent(["a"], StudentConfig(), free_indices=[3])


def test_resnet50_backbone_builds_and_runs() -> None:
    model = FreeSpaceStudent(["a", "b"], StudentConfig(backbone="resnet50", decoder_width=16))
    model.eval()
    n_params = sum(p.numel() for p in model.encoder.parameters())
    assert 23e6 < n_params < 24e6  # ResNet-50 without its fc layer
    with torch.no_grad():
        assert model(torch.rand(1, 3, 64, 64)).shape == (1, 2, 64, 64)


def test_checkpoint_round_trip_of_a_trimmed_model(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = FreeSpaceStudent(
        ["walkway", "road", "obstacle"], StudentConfig(widths=(12, 16, 16, 16), decoder_width=16)
    ).eval()
    trim_round(model, torch.zeros(1, 3, 32, 32), filters_per_round=3, min_channels=4)
    save_student(model, tmp_path / "s.pt", {"kind": "test"})
    loaded, meta = load_student(tmp_path / "s.pt")
    assert meta == {"kind": "test"}
    assert loaded.encoder.stem[0].out_channels == 9
    x = torch.rand(1, 3, 40, 56)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), model(x))
    (tmp_path / "bad.pt").write_bytes(b"")
    torch.save({"x": 1}, tmp_path / "bad.pt")
    with pytest.raises(ValueError):
        load_student(tmp_path / "bad.pt")


def test_frame_stride_and_subsampling_hand_cases() -> None:
    import numpy as np

    from perception.student import frame_stride, subsample_frame

    assert frame_stride(640, 160) == 4 and frame_stride(1280, 160) == 8
    assert frame_stride(480, 160) == 3 and frame_stride(160, 160) == 1
    assert frame_stride(100, None) == 1 and frame_stride(100, 400) == 1
    img = np.arange(8 * 12).reshape(8, 12)
    sub = subsample_frame(img, 4)
    # every 4th pixel, starting at the centre (offset 2) of each 4x4 block
    np.testing.assert_array_equal(sub, img[2::4, 2::4])
    assert sub.shape == (2, 3) and sub[1, 2] == img[6, 10]
    assert np.shares_memory(sub, img)  # a view, no copy
    assert subsample_frame(img, 1) is img
    assert subsample_frame(np.zeros((360, 480, 3)), 3).shape == (120, 160, 3)


def test_forward_is_the_upsampled_head() -> None:
    model = FreeSpaceStudent(["a", "b", "c"], StudentConfig(widths=(8, 8, 8, 8), decoder_width=8))
    model.eval()
    x = torch.rand(1, 3, 48, 64)
    with torch.no_grad():
        low = model.head_logits((x - model.mean) / model.std)
        full = model(x)
    assert low.shape == (1, 3, 12, 16)  # stride 4 of the input
    up = torch.nn.functional.interpolate(low, size=(48, 64), mode="bilinear", align_corners=False)
    torch.testing.assert_close(full, up)
