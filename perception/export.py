"""ONNX export of the free-space students and the onnxruntime runner the perception node uses.

The exported graph takes ``image`` (B, 3, H, W) float RGB in [0, 1], with B, H and W dynamic,
and returns ``logits`` (B, C, H, W). :class:`OnnxStudent` wraps an onnxruntime session on the
CPU execution provider: ``run(rgb_uint8 HxWx3)`` -> (free-space probability HxW float32, class
probabilities CxHxW float32). The class list and free indices travel in the ONNX metadata, so
the runner needs no other file.
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from pydantic import Field

from perception.student import FreeSpaceStudent, load_student
from stack.config import Section
from stack.paths import MODELS_DIR

__all__ = [
    "ExportCheck",
    "OnnxRunnerConfig",
    "OnnxStudent",
    "export_onnx",
    "main",
    "onnx_bytes",
    "onnx_latency_ms",
    "to_network_input",
    "upsample_bilinear",
    "verify_onnx",
]

log = logging.getLogger(__name__)

OPSET = 17


class OnnxRunnerConfig(Section):
    """onnxruntime settings of the perception node's student."""

    model_path: str = str(MODELS_DIR / "student_trimmed.onnx")
    intra_op_threads: int = Field(2, ge=1)
    inter_op_threads: int = Field(1, ge=1)
    #: Resize frames to this width (aspect kept, PIL bilinear as in training) before the
    #: network, and the free-space map back, in ``run``. The shipped students were trained at
    #: 160x120, so the perception node uses 160 for a 640x480 camera. None = frame's own size.
    work_width_px: int | None = Field(None, ge=16)
    #: Upsample the class probabilities returned by ``run`` to the frame size too (8 channels:
    #: several ms at 640x480); by default they stay at the network's resolution and only the
    #: free-space map is upsampled.
    full_res_class_probs: bool = False


@dataclass(frozen=True)
class ExportCheck:
    """Agreement of the ONNX model with torch on one input."""

    max_abs_logit_diff: float
    max_abs_prob_diff: float
    argmax_agreement: float


def export_onnx(
    model: FreeSpaceStudent, path: str | Path, height_px: int = 480, width_px: int = 640
) -> Path:
    """Export ``model`` to ``path`` (opset 17, dynamic batch/H/W, classes in the metadata)."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    example = torch.rand(1, 3, height_px, width_px)
    torch.onnx.export(
        model,
        (example,),
        str(path),
        opset_version=OPSET,
        input_names=["image"],
        output_names=["logits"],
        dynamic_axes={
            "image": {0: "batch", 2: "height", 3: "width"},
            "logits": {0: "batch", 2: "height", 3: "width"},
        },
        dynamo=False,
    )
    proto = onnx.load(str(path))
    for key, value in (
        ("classes", json.dumps(model.classes)),
        ("free_indices", json.dumps(model.free_indices)),
    ):
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    return path


def _softmax(x: np.ndarray, axis: int) -> np.ndarray:
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


class OnnxStudent:
    """A student exported by :func:`export_onnx`, run with onnxruntime on the CPU."""

    def __init__(self, cfg: OnnxRunnerConfig | None = None, path: str | Path | None = None):
        import onnxruntime as ort

        self.cfg = cfg or OnnxRunnerConfig()
        self.path = Path(path or self.cfg.model_path)
        so = ort.SessionOptions()
        so.intra_op_num_threads = self.cfg.intra_op_threads
        so.inter_op_num_threads = self.cfg.inter_op_threads
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(str(self.path), so, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        self.classes: list[str] = json.loads(meta.get("classes", "[]"))
        self.free_indices: list[int] = json.loads(meta.get("free_indices", "[0, 1]"))

    def logits(self, images: np.ndarray) -> np.ndarray:
        """(B, 3, H, W) float32 in [0, 1] -> (B, C, H, W) logits."""
        return self.session.run(["logits"], {"image": np.ascontiguousarray(images, np.float32)})[0]

    def run(self, image_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """uint8 (H, W, 3) RGB -> (free-space probability (H, W), class probabilities).

        The frame is resized to ``work_width_px`` (if set), the network runs, the class
        softmax is taken at the network's resolution and the free-space mass is upsampled
        (bilinear) to (H, W). Class probabilities are (C, h, w) at the network's resolution,
        or (C, H, W) with ``full_res_class_probs``. This whole path is what the benchmark
        times as "640x480 input".
        """
        if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
            raise ValueError(f"expected an HxWx3 image, got shape {image_rgb.shape}")
        h, w = image_rgb.shape[:2]
        x = to_network_input(image_rgb, self.cfg.work_width_px)
        probs = _softmax(self.logits(x)[0], axis=0)
        free = probs[self.free_indices].sum(axis=0)
        if free.shape != (h, w):
            free = upsample_bilinear(free[None], h, w)[0]
            if self.cfg.full_res_class_probs:
                probs = upsample_bilinear(probs, h, w)
        return free.astype(np.float32, copy=False), probs.astype(np.float32, copy=False)


def to_network_input(image_rgb: np.ndarray, work_width_px: int | None) -> np.ndarray:
    """uint8 (H, W, 3) -> float32 (1, 3, h, w) in [0, 1], resized to ``work_width_px``.

    PIL bilinear (antialiased when shrinking), the same resize the training frames went
    through; None keeps the frame's size.
    """
    h, w = image_rgb.shape[:2]
    img = image_rgb
    if work_width_px is not None and work_width_px != w:
        from PIL import Image

        wh = max(8, round(h * work_width_px / w))
        img = np.asarray(Image.fromarray(image_rgb).resize((work_width_px, wh), Image.BILINEAR))
    chw = np.ascontiguousarray(img.transpose(2, 0, 1))[None]  # contiguous: no copy in the runtime
    return np.multiply(chw, np.float32(1.0 / 255.0), dtype=np.float32)


def upsample_bilinear(chw: np.ndarray, h: int, w: int) -> np.ndarray:
    """(C, h0, w0) -> (C, h, w), bilinear (half-pixel centres, as the network's own resize)."""
    t = torch.from_numpy(np.ascontiguousarray(chw, np.float32))[None]
    return torch.nn.functional.interpolate(t, size=(h, w), mode="bilinear", align_corners=False)[
        0
    ].numpy()


def onnx_bytes(model: FreeSpaceStudent, height_px: int = 120, width_px: int = 160) -> bytes:
    """The model as an in-memory ONNX graph (same settings as :func:`export_onnx`)."""
    import io

    buf = io.BytesIO()
    torch.onnx.export(
        model.eval(),
        (torch.rand(1, 3, height_px, width_px),),
        buf,
        opset_version=OPSET,
        input_names=["image"],
        output_names=["logits"],
        dynamic_axes={
            "image": {0: "batch", 2: "height", 3: "width"},
            "logits": {0: "batch", 2: "height", 3: "width"},
        },
        dynamo=False,
    )
    return buf.getvalue()


def onnx_latency_ms(
    model: FreeSpaceStudent,
    height_px: int = 120,
    width_px: int = 160,
    repeats: int = 20,
    threads: int = 1,
) -> float:
    """Median onnxruntime latency (ms) of one (1, 3, H, W) forward pass, after a warm-up.

    Used for the per-round trimming curve; exports in memory, nothing is written.
    """
    import time

    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(
        onnx_bytes(model, height_px, width_px), so, providers=["CPUExecutionProvider"]
    )
    x = np.random.default_rng(0).random((1, 3, height_px, width_px), dtype=np.float32)
    sess.run(None, {"image": x})
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        sess.run(None, {"image": x})
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1e3)


def verify_onnx(
    model: FreeSpaceStudent,
    path: str | Path,
    sizes: Sequence[tuple[int, int]] = ((480, 640), (240, 320)),
    seed: int = 0,
) -> ExportCheck:
    """Compare onnxruntime and torch outputs on random frames of the given (H, W) sizes."""
    runner = OnnxStudent(path=path)
    rng = np.random.default_rng(seed)
    d_logit = d_prob = 0.0
    agree = []
    model = model.eval()
    for h, w in sizes:
        x = rng.random((1, 3, h, w), dtype=np.float32)
        with torch.no_grad():
            ref = model(torch.from_numpy(x)).numpy()
        got = runner.logits(x)
        d_logit = max(d_logit, float(np.abs(ref - got).max()))
        d_prob = max(d_prob, float(np.abs(_softmax(ref, 1) - _softmax(got, 1)).max()))
        agree.append(float((ref.argmax(1) == got.argmax(1)).mean()))
    return ExportCheck(d_logit, d_prob, float(np.mean(agree)))


def main(argv: list[str] | None = None) -> int:
    """Export student checkpoints (default: distilled, trimmed, supervised) and verify them."""
    p = argparse.ArgumentParser(prog="curbside perception export", description=__doc__)
    p.add_argument("checkpoints", nargs="*", type=Path)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    paths = args.checkpoints or [
        MODELS_DIR / f"student_{k}.pt" for k in ("distilled", "trimmed", "supervised")
    ]
    for ckpt in paths:
        if not ckpt.exists():
            log.warning("%s: not found, skipped", ckpt)
            continue
        model, _ = load_student(ckpt)
        out = export_onnx(model, ckpt.with_suffix(".onnx"))
        check = verify_onnx(model, out)
        print(json.dumps({"onnx": str(out), **check.__dict__}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
