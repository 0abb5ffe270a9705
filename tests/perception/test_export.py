"""ONNX export agrees with torch; the onnxruntime runner gives probabilities."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from perception.export import OnnxRunnerConfig, OnnxStudent, export_onnx, verify_onnx
from perception.student import FreeSpaceStudent, StudentConfig
from perception.trim import trim_round

CLASSES = ["walkway", "road", "curb line", "obstacle", "sky"]


def _model(trimmed: bool) -> FreeSpaceStudent:
    torch.manual_seed(0)
    m = FreeSpaceStudent(CLASSES, StudentConfig(widths=(12, 24, 24, 32), decoder_width=16)).eval()
    # non-trivial BatchNorm statistics, so the folded graph is really checked
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
    if trimmed:
        trim_round(m, torch.zeros(1, 3, 32, 32), filters_per_round=3, min_channels=4)
    return m


@pytest.mark.parametrize("trimmed", [False, True])
def test_onnx_matches_torch(tmp_path: Path, trimmed: bool) -> None:
    model = _model(trimmed)
    path = export_onnx(model, tmp_path / "s.onnx", height_px=96, width_px=128)
    check = verify_onnx(model, path, sizes=((96, 128), (72, 100)))
    assert check.max_abs_logit_diff < 1e-3
    assert check.max_abs_prob_diff < 1e-4
    assert check.argmax_agreement > 0.999


def test_runner_outputs(tmp_path: Path) -> None:
    model = _model(True)
    path = export_onnx(model, tmp_path / "s.onnx", height_px=64, width_px=64)
    runner = OnnxStudent(OnnxRunnerConfig(model_path=str(path), intra_op_threads=1))
    assert runner.classes == CLASSES and runner.free_indices == [0, 1]
    img = np.random.default_rng(0).integers(0, 255, (60, 90, 3), dtype=np.uint8)
    free, probs = runner.run(img)
    assert free.shape == (60, 90) and free.dtype == np.float32
    assert probs.shape == (len(CLASSES), 60, 90)
    np.testing.assert_allclose(probs.sum(0), 1.0, atol=1e-5)
    np.testing.assert_allclose(free, probs[0] + probs[1], atol=1e-6)
    with torch.no_grad():
        ref = torch.softmax(model(torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255), 1)
    np.testing.assert_allclose(probs, ref[0].numpy(), atol=1e-4)
    with pytest.raises(ValueError):
        runner.run(img[..., 0])


def test_runner_work_resolution(tmp_path: Path) -> None:
    path = export_onnx(_model(False), tmp_path / "s.onnx", height_px=64, width_px=64)
    runner = OnnxStudent(OnnxRunnerConfig(model_path=str(path), work_width_px=40))
    img = np.random.default_rng(1).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    free, probs = runner.run(img)
    assert free.shape == (60, 80) and probs.shape == (len(CLASSES), 60, 80)
    np.testing.assert_allclose(probs.sum(0), 1.0, atol=1e-5)
