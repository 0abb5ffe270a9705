"""ONNX export of the free-space students and the onnxruntime runner the perception node uses.

The exported graph is the deployed path, not just the network. It takes ``frame``: uint8 RGB
(B, h, w, 3), HWC as a camera delivers it, already subsampled to the working size by an integer
stride (``perception.student.subsample_frame``: a strided view, ~0.1 ms at 640x480). The graph
casts and normalises it (one multiply-add), runs the network up to its head, takes the class
softmax at the head's resolution and returns ``free`` (B, h, w), the free-space mass upsampled
to the working size, and ``probs`` (B, C, h/4, w/4), the class probabilities at the head's
resolution (:class:`DeployGraph`); B, h and w are dynamic. The class list, free indices and
training size travel in the ONNX metadata, so the runner needs no other file.

Why: at 640x480 an antialiased resize of the frame (PIL, 1.8 ms) and a bilinear upsampling of
the output (0.5 ms) cost more than the whole trimmed network, which capped the
trimmed/distilled latency ratio end to end at 4.6x. The students are therefore trained on
stride-subsampled frames (``DistillConfig.input_resize``), and :class:`OnnxStudent` brings the
free-space map to the frame size by repeating each value over its stride x stride block
(nearest by integer strides, ~0.2 ms), or leaves it at the working size with its stride
(:meth:`OnnxStudent.run_lowres`) for a consumer that indexes it directly. Graphs exported
before (float ``image`` in, ``logits`` out) still run, through their old numpy path.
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
import torch.nn.functional as F
from pydantic import Field
from torch import nn

from perception.student import (
    MEAN_RGB,
    STD_RGB,
    FreeSpaceStudent,
    frame_stride,
    load_student,
    subsample_frame,
)
from stack.config import Section
from stack.paths import MODELS_DIR

__all__ = [
    "DeployGraph",
    "ExportCheck",
    "LowResFreeSpace",
    "OnnxRunnerConfig",
    "OnnxStudent",
    "export_onnx",
    "main",
    "onnx_bytes",
    "onnx_latency_ms",
    "upsample_bilinear",
    "upsample_nearest",
    "verify_onnx",
]

log = logging.getLogger(__name__)

OPSET = 17


class OnnxRunnerConfig(Section):
    """onnxruntime settings of the perception node's student."""

    model_path: str = str(MODELS_DIR / "student_trimmed.onnx")
    intra_op_threads: int = Field(2, ge=1)
    inter_op_threads: int = Field(1, ge=1)
    #: Subsample frames by the integer stride round(W / work_width_px) before the network
    #: (``perception.student.frame_stride``), and repeat the output back over each
    #: stride x stride block in ``run``. The shipped students were trained at 160x120 on frames
    #: subsampled this way, so the perception node uses 160 (stride 4 for a 640x480 camera).
    #: None = the frame's own size (stride 1).
    work_width_px: int | None = Field(None, ge=16)
    #: Repeat the class probabilities returned by ``run`` up to the frame size too; by default
    #: they stay at the network's resolution and only the free-space map is brought back.
    full_res_class_probs: bool = False


@dataclass(frozen=True)
class ExportCheck:
    """Agreement of the ONNX graph with torch (:class:`DeployGraph`) on random frames."""

    max_abs_free_diff: float
    max_abs_prob_diff: float
    argmax_agreement: float


@dataclass(frozen=True)
class LowResFreeSpace:
    """The student's output at its working resolution.

    Frame pixel (row r, column c) maps to ``free[r // stride, c // stride]`` (clipped to the
    array): each value stands for the stride x stride block it was sampled at the centre of.
    ``probs`` are at the head's resolution, ``probs_stride`` frame pixels per value.
    """

    free: np.ndarray  # (h, w) float32 probability of free space
    probs: np.ndarray  # (C, h', w') float32 class probabilities
    stride: int
    probs_stride: int
    frame_hw: tuple[int, int]


class DeployGraph(nn.Module):
    """What is exported: uint8 (B, h, w, 3) frame -> (free (B, h, w), probs (B, C, h/4, w/4)).

    The cast and the normalisation are one multiply-add in the graph. The class softmax is
    taken at the head's own resolution (stride 4 of the input for the plain backbone, before
    ``FreeSpaceStudent.forward`` would upsample C channels of logits), written out as exp/sum
    (onnxruntime's Softmax on the class axis of an NCHW tensor cost ~10x the rest of the
    trimmed graph), and only the one-channel free-space mass is upsampled (bilinear) to
    (h, w). That differs from softmax-after-upsampling only where classes change within a
    head pixel; the benchmark's IoU is measured on this graph.
    """

    def __init__(self, model: FreeSpaceStudent) -> None:
        super().__init__()
        self.model = model
        self.register_buffer(
            "free_idx", torch.tensor(model.free_indices, dtype=torch.long), persistent=False
        )
        std = torch.tensor(STD_RGB).view(1, 3, 1, 1)
        self.register_buffer("scale", 1.0 / (255.0 * std), persistent=False)
        self.register_buffer(
            "shift", -torch.tensor(MEAN_RGB).view(1, 3, 1, 1) / std, persistent=False
        )

    def forward(self, frame: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = frame.permute(0, 3, 1, 2).to(torch.float32) * self.scale + self.shift
        logits = self.model.head_logits(x)
        e = torch.exp(logits - logits.amax(dim=1, keepdim=True))
        total = e.sum(dim=1, keepdim=True)
        probs = e / total
        free = e.index_select(1, self.free_idx).sum(dim=1, keepdim=True) / total
        free = F.interpolate(free, size=frame.shape[1:3], mode="bilinear", align_corners=False)
        return free[:, 0], probs


def _add_metadata(proto: object, model: FreeSpaceStudent, train_wh: tuple[int, int]) -> None:
    for key, value in (
        ("classes", json.dumps(model.classes)),
        ("free_indices", json.dumps(model.free_indices)),
        ("train_size_wh", json.dumps(list(train_wh))),
        ("input", "uint8 RGB (B,h,w,3), frame subsampled by an integer stride"),
    ):
        entry = proto.metadata_props.add()  # type: ignore[attr-defined]
        entry.key, entry.value = key, value


def export_onnx(
    model: FreeSpaceStudent, path: str | Path, height_px: int = 120, width_px: int = 160
) -> Path:
    """Export the deployed path of ``model`` (:class:`DeployGraph`) to ``path``.

    Opset 17, dynamic batch/h/w, classes, free indices and the training size (``width_px`` x
    ``height_px``, also the size of the example frame) in the metadata.
    """
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    graph = DeployGraph(model.eval()).eval()
    example = torch.randint(0, 256, (1, height_px, width_px, 3), dtype=torch.uint8)
    torch.onnx.export(
        graph,
        (example,),
        str(path),
        opset_version=OPSET,
        input_names=["frame"],
        output_names=["free", "probs"],
        dynamic_axes={
            "frame": {0: "batch", 1: "height", 2: "width"},
            "free": {0: "batch", 1: "height", 2: "width"},
            "probs": {0: "batch", 2: "head_height", 3: "head_width"},
        },
        dynamo=False,
    )
    proto = onnx.load(str(path))
    _add_metadata(proto, model, (width_px, height_px))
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
        self.input_name = self.session.get_inputs()[0].name
        #: True for graphs of :func:`export_onnx` (uint8 frame in, free and probs out); False
        #: for the older network-only graphs (float ``image`` in, ``logits`` out).
        self.takes_frame = self.input_name == "frame"

    def outputs(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """uint8 (B, h, w, 3) frames at the working size -> (free (B, h, w), probs).

        ``probs`` is (B, C, h', w') at the head's resolution (older graphs: at (h, w)).
        """
        frames = np.ascontiguousarray(frames, dtype=np.uint8)
        if self.takes_frame:
            free, probs = self.session.run(["free", "probs"], {"frame": frames})
            return free, probs
        x = np.multiply(frames.transpose(0, 3, 1, 2), np.float32(1.0 / 255.0), dtype=np.float32)
        probs = _softmax(self.logits(x), axis=1)
        return probs[:, self.free_indices].sum(axis=1), probs

    def logits(self, images: np.ndarray) -> np.ndarray:
        """Older network-only graphs: (B, 3, H, W) float32 in [0, 1] -> (B, C, H, W) logits."""
        if self.takes_frame:
            raise ValueError(f"{self.path}: a frame graph; use outputs() or run()")
        x = np.ascontiguousarray(images, np.float32)
        return self.session.run(["logits"], {self.input_name: x})[0]

    def run_lowres(self, image_rgb: np.ndarray) -> LowResFreeSpace:
        """uint8 (H, W, 3) RGB -> the free-space map at the working size, with its stride.

        The frame is subsampled by the integer stride for ``work_width_px`` (one strided
        copy, ~0.03 ms at 640x480) and the graph does everything else.
        """
        if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
            raise ValueError(f"expected an HxWx3 image, got shape {image_rgb.shape}")
        h, w = image_rgb.shape[:2]
        stride = frame_stride(w, self.cfg.work_width_px)
        small = _subsampled_copy(image_rgb, stride)
        free, probs = self.outputs(small[None])
        head = max(1, round(small.shape[0] / probs.shape[2]))
        return LowResFreeSpace(free[0], probs[0], stride, stride * head, (h, w))

    def run(self, image_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """uint8 (H, W, 3) RGB -> (free-space probability (H, W) float32, class probabilities).

        :meth:`run_lowres`, then each free-space value repeated over its stride x stride block
        (:func:`upsample_nearest`). Class probabilities stay at the head's resolution, or are
        repeated up to (C, H, W) with ``full_res_class_probs``. This whole path is what the
        benchmark times as "640x480 input". Older network-only graphs run their old path
        (PIL bilinear resize, softmax, bilinear upsampling), as they were trained.
        """
        if not self.takes_frame:
            return self._run_legacy(image_rgb)
        lo = self.run_lowres(image_rgb)
        h, w = lo.frame_hw
        free = upsample_nearest(lo.free, lo.stride, h, w)
        probs = lo.probs
        if self.cfg.full_res_class_probs:
            probs = upsample_nearest(probs, lo.probs_stride, h, w)
        return free, probs

    def _run_legacy(self, image_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
            raise ValueError(f"expected an HxWx3 image, got shape {image_rgb.shape}")
        h, w = image_rgb.shape[:2]
        img = image_rgb
        ww = self.cfg.work_width_px
        if ww is not None and ww != w:
            from PIL import Image

            wh = max(8, round(h * ww / w))
            img = np.asarray(Image.fromarray(image_rgb).resize((ww, wh), Image.BILINEAR))
        x = np.multiply(img.transpose(2, 0, 1)[None], np.float32(1.0 / 255.0), dtype=np.float32)
        probs = _softmax(self.logits(x)[0], axis=0)
        free = probs[self.free_indices].sum(axis=0)
        if free.shape != (h, w):
            free = upsample_bilinear(free[None], h, w)[0]
            if self.cfg.full_res_class_probs:
                probs = upsample_bilinear(probs, h, w)
        return free.astype(np.float32, copy=False), probs.astype(np.float32, copy=False)


def _subsampled_copy(image_rgb: np.ndarray, stride: int) -> np.ndarray:
    """Contiguous copy of ``subsample_frame(image_rgb, stride)`` for a uint8 (H, W, 3) frame.

    The copy is made with each pixel seen as one 3-byte item, which is 2.5x faster than
    numpy's copy of a strided array whose innermost axis has 3 one-byte items.
    """
    if stride > 1 and image_rgb.dtype == np.uint8 and image_rgb.flags.c_contiguous:
        pixels = image_rgb.view(np.dtype("V3"))[..., 0]  # (H, W) of 3-byte items
        small = np.ascontiguousarray(subsample_frame(pixels, stride))
        return small.view(np.uint8).reshape(*small.shape, 3)
    return np.ascontiguousarray(subsample_frame(image_rgb, stride))


def upsample_nearest(a: np.ndarray, stride: int, h: int, w: int) -> np.ndarray:
    """(..., h0, w0) -> (..., h, w): each value repeated over its stride x stride block.

    The inverse of :func:`perception.student.subsample_frame`: output pixel (r, c) takes
    ``a[..., r // stride, c // stride]`` (clipped to the array where the blocks do not cover
    (h, w)). Two ``np.repeat`` calls in the camera case (~0.07 ms for 160x120 -> 640x480).
    """
    h0, w0 = a.shape[-2:]
    if (h0, w0) == (h, w):
        return a
    if h0 * stride >= h and w0 * stride >= w:  # np.repeat: 4x faster than a broadcast copy
        out = np.repeat(np.repeat(a, stride, axis=-1), stride, axis=-2)
        return out if out.shape[-2:] == (h, w) else np.ascontiguousarray(out[..., :h, :w])
    rows = np.minimum(np.arange(h) // stride, h0 - 1)
    cols = np.minimum(np.arange(w) // stride, w0 - 1)
    return a[..., rows[:, None], cols[None, :]]


def upsample_bilinear(chw: np.ndarray, h: int, w: int) -> np.ndarray:
    """(C, h0, w0) -> (C, h, w), bilinear (half-pixel centres, as the network's own resize)."""
    t = torch.from_numpy(np.ascontiguousarray(chw, np.float32))[None]
    return torch.nn.functional.interpolate(t, size=(h, w), mode="bilinear", align_corners=False)[
        0
    ].numpy()


def onnx_bytes(model: FreeSpaceStudent, height_px: int = 120, width_px: int = 160) -> bytes:
    """The bare network as an in-memory ONNX graph: float ``image`` (B, 3, H, W) in [0, 1] in,
    ``logits`` out (opset 17, dynamic sizes). What the network-only latencies time."""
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
    sizes: Sequence[tuple[int, int]] = ((120, 160), (90, 160), (60, 80)),
    seed: int = 0,
) -> ExportCheck:
    """Compare onnxruntime and torch (:class:`DeployGraph`) on random uint8 (h, w) frames."""
    runner = OnnxStudent(path=path)
    graph = DeployGraph(model.eval()).eval()
    rng = np.random.default_rng(seed)
    d_prob = d_free = 0.0
    agree = []
    for h, w in sizes:
        frame = rng.integers(0, 256, (1, h, w, 3), dtype=np.uint8)
        with torch.no_grad():
            free, probs = (t.numpy() for t in graph(torch.from_numpy(frame)))
        got_free, got_probs = runner.outputs(frame)
        d_prob = max(d_prob, float(np.abs(probs - got_probs).max()))
        d_free = max(d_free, float(np.abs(free - got_free).max()))
        agree.append(float((probs.argmax(1) == got_probs.argmax(1)).mean()))
    return ExportCheck(d_free, d_prob, float(np.mean(agree)))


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
        model, meta = load_student(ckpt)
        cfg = meta.get("config") or meta.get("distill_config") or {}
        h, w = int(cfg.get("train_height_px", 120)), int(cfg.get("train_width_px", 160))
        out = export_onnx(model, ckpt.with_suffix(".onnx"), height_px=h, width_px=w)
        check = verify_onnx(model, out)
        print(json.dumps({"onnx": str(out), **check.__dict__}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
