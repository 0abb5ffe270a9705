"""Lightweight free-space student: an encoder-decoder that segments the free-space prompts.

Section IV of the paper distils the open-vocabulary teacher into a small segmentation network
that predicts, for every pixel, a distribution over a fixed list of prompts ("walkway", "road",
"curb line", ...); the free-space probability is the mass on the free prompts. The paper's
student is a ResNet-50; here ResNet-50 (torchvision, random init) is available by config, and
the default is a plain convolutional encoder-decoder sized for a small CPU.

The default network is deliberately *wide*: Algorithm 1 then removes filters from every layer,
and plain 3x3 convolutions on a wide net lose FLOPs quadratically with width, which is what lets
the trimmed student reach a large latency ratio. All convolutions are dense (no depthwise ones),
because dense convolutions keep a high arithmetic intensity on a CPU even when narrow.

The network takes (B, 3, H, W) float RGB in [0, 1] (normalisation is inside the graph so the
exported ONNX model needs no pre-processing beyond a division by 255) and returns (B, C, H, W)
logits at the input resolution. Any H and W work: decoder upsampling is to the skip feature's
exact size, so the ONNX export keeps H and W dynamic.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
import torch_pruning as tp
from pydantic import Field
from torch import nn

from stack.config import Section

__all__ = [
    "FreeSpaceStudent",
    "StudentConfig",
    "build_student",
    "frame_stride",
    "free_space_probability",
    "load_student",
    "save_student",
    "student_prompts",
    "subsample_frame",
]

log = logging.getLogger(__name__)

#: Input normalisation (ImageNet statistics), applied inside the network.
MEAN_RGB = (0.485, 0.456, 0.406)
STD_RGB = (0.229, 0.224, 0.225)
CHECKPOINT_FORMAT = "curbside-student-v1"


def student_prompts() -> tuple[list[str], list[int]]:
    """The free-space prompt list and the indices of its free classes (perception.text)."""
    from perception.text import FREE_SPACE_INDICES, FREE_SPACE_PROMPTS

    return list(FREE_SPACE_PROMPTS), list(FREE_SPACE_INDICES)


def frame_stride(width_px: int, work_width_px: int | None) -> int:
    """Integer subsampling stride that brings a frame ``width_px`` wide to ~``work_width_px``.

    The students see frames subsampled by an integer stride (every s-th pixel of every s-th
    row), not resized: a strided view costs ~0.1 ms at 640x480, an antialiased resize ~1.8 ms,
    which is more than the whole trimmed network. None (or a wider work width) gives 1.
    """
    if work_width_px is None or work_width_px >= width_px:
        return 1
    return max(1, round(width_px / work_width_px))


def subsample_frame(image: np.ndarray, stride: int) -> np.ndarray:
    """Every ``stride``-th pixel of an (H, W, ...) array, starting at ``stride // 2``.

    The offset puts each sample at the centre of its stride x stride block, so that block
    (rows ``i*s .. i*s+s-1``) is what the sample stands for when the output is upsampled back
    by repetition. Returns a view (no copy); training frames, labels and the deployed runner
    all go through this one function.
    """
    if stride <= 1:
        return image
    o = stride // 2
    return image[o::stride, o::stride]


class StudentConfig(Section):
    """Architecture of the student.

    ``widths`` are the output channels of the four encoder stages (strides 2, 4, 8, 16) of the
    plain backbone; ``decoder_width`` is the width of the two decoder blocks (strides 8 and 4).
    """

    backbone: Literal["plain", "resnet50"] = "plain"
    widths: tuple[int, int, int, int] = (32, 160, 160, 160)
    decoder_width: int = Field(160, gt=0)
    convs_per_stage: int = Field(2, ge=1, le=4)


def _cbr(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class _PlainEncoder(nn.Module):
    """Four stages of dense 3x3 conv-BN-ReLU; returns the stride 4, 8 and 16 features."""

    def __init__(self, widths: Sequence[int], convs_per_stage: int) -> None:
        super().__init__()
        w0, w1, w2, w3 = widths
        self.stem = _cbr(3, w0, stride=2)
        stages = []
        for cin, cout in ((w0, w1), (w1, w2), (w2, w3)):
            layers = [_cbr(cin, cout, stride=2)]
            layers += [_cbr(cout, cout) for _ in range(convs_per_stage - 1)]
            stages.append(nn.Sequential(*layers))
        self.stage4, self.stage8, self.stage16 = stages
        self.channels = (w1, w2, w3)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.stem(x)
        f4 = self.stage4(x)
        f8 = self.stage8(f4)
        f16 = self.stage16(f8)
        return f4, f8, f16


class _ResNet50Encoder(nn.Module):
    """torchvision ResNet-50 (random init): stride 8, 16, 32 features (layer2..layer4)."""

    def __init__(self) -> None:
        super().__init__()
        from torchvision.models import resnet50

        net = resnet50(weights=None)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1)
        self.layer2, self.layer3, self.layer4 = net.layer2, net.layer3, net.layer4
        self.channels = (512, 1024, 2048)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.stem(x)
        f8 = self.layer2(x)
        f16 = self.layer3(f8)
        f32 = self.layer4(f16)
        return f8, f16, f32


class FreeSpaceStudent(nn.Module):
    """Encoder-decoder segmentation over the free-space prompts.

    Decoder: the deepest feature is reduced by a 1x1 conv, upsampled x2 and fused (concat +
    3x3 conv) with the middle feature, then again with the shallow feature; a 1x1 head gives
    the logits, which are bilinearly upsampled to the input size.
    """

    def __init__(
        self,
        classes: Sequence[str],
        cfg: StudentConfig | None = None,
        free_indices: Sequence[int] = (0, 1),
    ) -> None:
        super().__init__()
        self.cfg = cfg or StudentConfig()
        self.classes = list(classes)
        self.free_indices = [int(i) for i in free_indices]
        if not self.classes:
            raise ValueError("the student needs at least one class")
        if any(not 0 <= i < len(self.classes) for i in self.free_indices):
            raise ValueError(f"free indices {self.free_indices} out of range for {self.classes}")
        if self.cfg.backbone == "plain":
            self.encoder: nn.Module = _PlainEncoder(self.cfg.widths, self.cfg.convs_per_stage)
            self.stride = 16
        else:
            self.encoder = _ResNet50Encoder()
            self.stride = 32
        c_lo, c_mid, c_hi = self.encoder.channels
        d = self.cfg.decoder_width
        self.reduce = _cbr(c_hi, d, k=1)
        self.fuse_mid = _cbr(d + c_mid, d)
        self.fuse_lo = _cbr(d + c_lo, d)
        self.head = nn.Conv2d(d, len(self.classes), 1)
        self.register_buffer("mean", torch.tensor(MEAN_RGB).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(STD_RGB).view(1, 3, 1, 1), persistent=False)

    def head_logits(self, x_normalised: torch.Tensor) -> torch.Tensor:
        """Normalised (B, 3, H, W) input -> (B, C, H/4, W/4) logits at the head's resolution.

        (H/8 for ResNet-50.) ``forward`` upsamples these to the input size; the deployed graph
        (``perception.export.DeployGraph``) takes the softmax here instead and upsamples only
        the one-channel free-space mass, which costs far less than resizing C channels.
        """
        f_lo, f_mid, f_hi = self.encoder(x_normalised)
        y = self.reduce(f_hi)
        y = F.interpolate(y, size=f_mid.shape[-2:], mode="bilinear", align_corners=False)
        y = self.fuse_mid(torch.cat([y, f_mid], dim=1))
        y = F.interpolate(y, size=f_lo.shape[-2:], mode="bilinear", align_corners=False)
        y = self.fuse_lo(torch.cat([y, f_lo], dim=1))
        return self.head(y)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) RGB in [0, 1] -> (B, C, H, W) logits."""
        size = x.shape[-2:]
        y = self.head_logits((x - self.mean) / self.std)
        return F.interpolate(y, size=size, mode="bilinear", align_corners=False)


def build_student(
    classes: Sequence[str] | None = None,
    cfg: StudentConfig | None = None,
    free_indices: Sequence[int] | None = None,
) -> FreeSpaceStudent:
    """A freshly initialised student; classes default to the agreed free-space prompts."""
    if classes is None:
        classes, default_free = student_prompts()
        free_indices = default_free if free_indices is None else free_indices
    return FreeSpaceStudent(classes, cfg, free_indices if free_indices is not None else (0, 1))


def free_space_probability(logits: torch.Tensor, free_indices: Sequence[int]) -> torch.Tensor:
    """(B, C, H, W) logits -> (B, H, W) probability mass on the free classes."""
    probs = torch.softmax(logits, dim=1)
    return probs[:, list(free_indices)].sum(dim=1)


def save_student(model: FreeSpaceStudent, path: str | Path, meta: dict[str, Any]) -> None:
    """Write a student checkpoint (works for trimmed models: layer shapes are stored too)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "format": CHECKPOINT_FORMAT,
            "classes": model.classes,
            "free_indices": model.free_indices,
            "config": model.cfg.model_dump(),
            "pruned_state": tp.state_dict(model),
            "meta": meta,
        },
        path,
    )


def load_student(path: str | Path) -> tuple[FreeSpaceStudent, dict[str, Any]]:
    """Read a checkpoint written by :func:`save_student`; returns (model in eval mode, meta)."""
    ckpt = torch.load(Path(path), map_location="cpu", weights_only=False)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a curbside student checkpoint")
    cfg = StudentConfig.model_validate(ckpt["config"])
    model = FreeSpaceStudent(ckpt["classes"], cfg, ckpt["free_indices"])
    tp.load_state_dict(model, state_dict=ckpt["pruned_state"])
    model.eval()
    return model, dict(ckpt.get("meta", {}))
