"""ONNX export agrees with torch; the onnxruntime runner's deployed path and its helpers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from perception.export import (
    DeployGraph,
    OnnxRunnerConfig,
    OnnxStudent,
    export_onnx,
    onnx_bytes,
    onnx_latency_ms,
    upsample_nearest,
    verify_onnx,
)
from perception.student import FreeSpaceStudent, StudentConfig, subsample_frame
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
    torch.set_num_threads(1)
    model = _model(trimmed)
    path = export_onnx(model, tmp_path / "s.onnx", height_px=48, width_px=64)
    check = verify_onnx(model, path, sizes=((48, 64), (36, 50), (30, 40)))
    assert check.max_abs_free_diff < 1e-4
    assert check.max_abs_prob_diff < 1e-4
    assert check.argmax_agreement > 0.999


def test_deploy_graph_is_the_network_with_its_softmax() -> None:
    model = _model(False)
    frame = np.random.default_rng(4).integers(0, 256, (2, 32, 48, 3), dtype=np.uint8)
    with torch.no_grad():
        free, probs = DeployGraph(model)(torch.from_numpy(frame))
        x = torch.from_numpy(frame).permute(0, 3, 1, 2).float() / 255
        ref = torch.softmax(model.head_logits((x - model.mean) / model.std), 1)
        full = torch.softmax(model(x), 1)[:, :2].sum(1)
    assert free.shape == (2, 32, 48) and probs.shape == (2, len(CLASSES), 8, 12)
    torch.testing.assert_close(probs, ref, atol=1e-5, rtol=1e-5)
    low = ref[:, :2].sum(1, keepdim=True)
    up = torch.nn.functional.interpolate(low, size=(32, 48), mode="bilinear", align_corners=False)
    torch.testing.assert_close(free, up[:, 0], atol=1e-5, rtol=1e-5)
    # softmax before or after the upsampling: the same map up to boundary pixels
    assert float((free - full).abs().mean()) < 0.05


def test_runner_outputs_and_metadata(tmp_path: Path) -> None:
    model = _model(True)
    path = export_onnx(model, tmp_path / "s.onnx", height_px=32, width_px=32)
    runner = OnnxStudent(OnnxRunnerConfig(model_path=str(path), intra_op_threads=1))
    assert runner.takes_frame and runner.classes == CLASSES and runner.free_indices == [0, 1]
    img = np.random.default_rng(0).integers(0, 255, (60, 90, 3), dtype=np.uint8)
    free, probs = runner.run(img)  # no work width: the network sees the frame itself
    assert free.shape == (60, 90) and free.dtype == np.float32
    assert probs.shape == (len(CLASSES), 15, 23)  # the head's resolution (stride 4, ceil)
    np.testing.assert_allclose(probs.sum(0), 1.0, atol=1e-5)
    with torch.no_grad():
        ref_free, ref_probs = DeployGraph(model)(torch.from_numpy(img)[None])
    np.testing.assert_allclose(free, ref_free[0].numpy(), atol=1e-5)
    np.testing.assert_allclose(probs, ref_probs[0].numpy(), atol=1e-5)
    with pytest.raises(ValueError):
        runner.run(img[..., 0])


def test_runner_work_resolution_by_integer_stride(tmp_path: Path) -> None:
    model = _model(False)
    path = export_onnx(model, tmp_path / "s.onnx", height_px=32, width_px=32)
    runner = OnnxStudent(OnnxRunnerConfig(model_path=str(path), work_width_px=40))
    img = np.random.default_rng(1).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    lo = runner.run_lowres(img)
    assert lo.stride == 4 and lo.frame_hw == (120, 160) and lo.probs_stride == 16
    assert lo.free.shape == (30, 40) and lo.probs.shape == (len(CLASSES), 8, 10)
    with torch.no_grad():
        ref, _ = DeployGraph(model)(
            torch.from_numpy(np.ascontiguousarray(subsample_frame(img, 4))[None])
        )
    np.testing.assert_allclose(lo.free, ref[0].numpy(), atol=1e-5)
    free, probs = runner.run(img)
    assert free.shape == (120, 160) and probs.shape == lo.probs.shape
    # every frame pixel carries the value of its 4x4 block
    np.testing.assert_array_equal(free[::4, ::4], lo.free)
    np.testing.assert_array_equal(free[3::4, 1::4], lo.free)
    assert float(free.min()) >= 0.0 and float(free.max()) <= 1.0 + 1e-6
    full = OnnxStudent(
        OnnxRunnerConfig(model_path=str(path), work_width_px=40, full_res_class_probs=True)
    )
    free2, probs2 = full.run(img)
    assert probs2.shape == (len(CLASSES), 120, 160)
    np.testing.assert_array_equal(probs2[:, ::16, ::16], lo.probs)
    np.testing.assert_allclose(free2, free, atol=1e-6)


def test_upsample_nearest_hand_cases() -> None:
    a = np.array([[1.0, 2.0], [3.0, 4.0]], np.float32)
    np.testing.assert_array_equal(
        upsample_nearest(a, 2, 4, 4),
        [[1, 1, 2, 2], [1, 1, 2, 2], [3, 3, 4, 4], [3, 3, 4, 4]],
    )
    # not a multiple of the stride: the last block is clipped / extended
    np.testing.assert_array_equal(
        upsample_nearest(a, 2, 3, 5), [[1, 1, 2, 2, 2]] * 2 + [[3, 3, 4, 4, 4]]
    )
    chw = np.stack([a, 10 * a])
    out = upsample_nearest(chw, 3, 6, 6)
    assert out.shape == (2, 6, 6) and out[1, 5, 5] == 40 and out[0, 2, 3] == 2
    assert upsample_nearest(a, 1, 2, 2) is a


def test_older_network_only_graphs_still_run(tmp_path: Path) -> None:
    model = _model(True)
    path = tmp_path / "old.onnx"
    path.write_bytes(onnx_bytes(model, 32, 32))
    runner = OnnxStudent(OnnxRunnerConfig(model_path=str(path), work_width_px=40))
    assert not runner.takes_frame
    img = np.random.default_rng(5).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    free, probs = runner.run(img)
    assert free.shape == (60, 80) and probs.shape == (len(CLASSES), 30, 40)
    np.testing.assert_allclose(probs.sum(0), 1.0, atol=1e-5)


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


def test_eval_cli_runs_a_student_through_its_onnx_path(tmp_path: Path, capsys) -> None:
    import json

    from perception.evaluate import main
    from stack.paths import data_root

    if not (data_root() / "camvid" / "val").exists():
        pytest.skip(f"CamVid sample not found under {data_root()} (set CURBSIDE_DATA)")
    path = export_onnx(_model(True), tmp_path / "s.onnx", height_px=32, width_px=32)
    assert main(["--model", "trimmed", "--onnx", str(path), "--limit", "2"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["camvid_val_frames"] == 2 and 0.0 <= out["camvid_val_iou"] <= 1.0
    assert main(["--model", "trimmed", "--onnx", str(tmp_path / "missing.onnx")]) == 2
