"""ONNX export agrees with torch; the onnxruntime runner gives probabilities."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from perception.export import (
    OnnxRunnerConfig,
    OnnxStudent,
    export_onnx,
    onnx_bytes,
    onnx_latency_ms,
    verify_onnx,
)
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
    model = _model(False)
    path = export_onnx(model, tmp_path / "s.onnx", height_px=64, width_px=64)
    runner = OnnxStudent(OnnxRunnerConfig(model_path=str(path), work_width_px=40))
    img = np.random.default_rng(1).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    free, probs = runner.run(img)
    # class probabilities stay at the network's 40x30, the free-space map is at 80x60
    assert free.shape == (60, 80) and probs.shape == (len(CLASSES), 30, 40)
    np.testing.assert_allclose(probs.sum(0), 1.0, atol=1e-5)
    assert float(free.min()) >= 0.0 and float(free.max()) <= 1.0 + 1e-6
    # the free map is the bilinear upsampling of the low-resolution free mass
    low = torch.from_numpy(probs[0] + probs[1])[None, None]
    up = torch.nn.functional.interpolate(low, size=(60, 80), mode="bilinear", align_corners=False)
    np.testing.assert_allclose(free, up[0, 0].numpy(), atol=1e-6)
    full = OnnxStudent(
        OnnxRunnerConfig(model_path=str(path), work_width_px=40, full_res_class_probs=True)
    )
    free2, probs2 = full.run(img)
    assert probs2.shape == (len(CLASSES), 60, 80)
    np.testing.assert_allclose(free2, free, atol=1e-6)


def test_in_memory_export_and_latency() -> None:
    import onnxruntime as ort

    model = _model(True)
    sess = ort.InferenceSession(onnx_bytes(model, 32, 48), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(2).random((1, 3, 40, 56), dtype=np.float32)
    with torch.no_grad():
        ref = model(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(sess.run(None, {"image": x})[0], ref, atol=1e-3)
    ms = onnx_latency_ms(model, 32, 48, repeats=3)
    assert np.isfinite(ms) and ms > 0
