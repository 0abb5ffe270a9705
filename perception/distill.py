"""Distil the open-vocabulary teacher into the free-space student (paper section IV, eq. 8).

``curbside perception distill`` trains the student on *unlabelled* frames (the simulator export
and the CamVid train images; their labels are never read in this mode) to match the teacher's
per-pixel distribution over the free-space prompts:

    L_dist = 1/N sum_i KL(Y_VL,i || Y_light,i)

over the N pixels of a batch. Teacher targets are computed once (the teacher sees each frame at
its native size; its probabilities are resized to the training resolution), kept in memory as
float16 probability arrays and optionally cached in an npz (``--targets-cache``), so the
(expensive) teacher runs once per frame rather than once per step. ``--mode supervised`` trains
the same network on the labels of the same frames (CamVid train, and the simulator exports'
semantic images) mapped onto the prompt classes, the supervised reference of the benchmark.

The teacher is any callable ``images (B,3,H,W) float [0,1] -> logits (B,C,H,W)`` over the same
prompts; :func:`load_teacher` builds one from ``data/models/teacher.pt`` through
``perception.vlm`` (``Teacher.pixel_logits`` with the prompts' text embeddings).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from pydantic import Field
from tqdm import tqdm

from perception.student import (
    FreeSpaceStudent,
    StudentConfig,
    build_student,
    frame_stride,
    free_space_probability,
    load_student,
    save_student,
    student_prompts,
    subsample_frame,
)
from stack.config import Section
from stack.paths import MODELS_DIR, data_root

__all__ = [
    "CAMVID_FREE_IDS",
    "CAMVID_IGNORE_ID",
    "DistillConfig",
    "FrameSet",
    "TeacherFn",
    "camvid_to_prompt_labels",
    "compute_teacher_targets",
    "eval_main",
    "evaluate_free_space",
    "free_space_iou",
    "kl_distillation_loss",
    "load_camvid",
    "load_sim_export",
    "load_teacher",
    "main",
    "predict_free",
    "sim_to_prompt_labels",
    "to_tensor",
    "train_student",
]

log = logging.getLogger(__name__)

TeacherFn = Callable[[torch.Tensor], torch.Tensor]

#: CamVid ids (see shared data README): 0 sky, 1 building, 2 pole, 3 road, 4 pavement, 5 tree,
#: 6 sign, 7 fence, 8 car, 9 pedestrian, 10 bicyclist, 11 unlabelled.
CAMVID_FREE_IDS: tuple[int, ...] = (3, 4)
CAMVID_IGNORE_ID = 11
#: CamVid id -> candidate prompt names, first one present in the prompt list wins.
_CAMVID_TO_PROMPT: dict[int, tuple[str, ...]] = {
    0: ("sky", "obstacle"),
    1: ("building", "obstacle"),
    2: ("obstacle",),
    3: ("road",),
    4: ("walkway", "sidewalk", "pavement"),
    5: ("obstacle",),
    6: ("obstacle",),
    7: ("obstacle",),
    8: ("obstacle",),
    9: ("person", "obstacle"),
    10: ("person", "obstacle"),
}
#: Simulator class name -> candidate prompt names (first one present wins); any other named
#: class is an obstacle, class 0 (unlabelled) is ignored.
_SIM_TO_PROMPT: dict[str, tuple[str, ...]] = {
    "road": ("road",),
    "crossing": ("road",),
    "sidewalk": ("walkway", "sidewalk", "pavement"),
    "curb": ("curb line", "obstacle"),
    "grass": ("grass", "obstacle"),
    "building": ("building", "obstacle"),
    "wall": ("building", "obstacle"),
    "door": ("building", "obstacle"),
    "window": ("building", "obstacle"),
    "pedestrian": ("person", "obstacle"),
    "sky": ("sky", "obstacle"),
}


class DistillConfig(Section):
    """Training settings shared by distillation, supervised training and trimming fine-tunes."""

    train_height_px: int = Field(120, ge=16)
    train_width_px: int = Field(160, ge=16)
    batch_size: int = Field(8, ge=1)
    steps: int = Field(300, ge=0)
    lr: float = Field(3e-3, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    temperature: float = Field(1.0, gt=0)
    hflip: bool = True
    seed: int = 0
    teacher_batch_size: int = Field(4, ge=1)
    #: The teacher sees each frame at its native size (it resizes to its own working width,
    #: 240 px) and its probabilities are resized to the training size; "train" feeds it the
    #: already shrunk training frame (faster, but blurrier: CamVid val free-space IoU of the
    #: shipped teacher 0.83 instead of 0.88 on 30 frames).
    teacher_input: Literal["native", "train"] = "native"
    #: How the student's frames are brought to the training size: "stride" subsamples the
    #: native frame by an integer stride (``perception.student.subsample_frame``: what the
    #: deployed runner does, because it costs ~0.1 ms against ~1.8 ms for an antialiased
    #: resize at 640x480); "bilinear" is a PIL bilinear resize (the students before v3).
    input_resize: Literal["stride", "bilinear"] = "stride"


@dataclass
class FrameSet:
    """Frames at one resolution: uint8 RGB (N,H,W,3), optional free-space truth and validity."""

    images: np.ndarray
    free: np.ndarray | None = None  # bool (N,H,W)
    valid: np.ndarray | None = None  # bool (N,H,W)
    labels: np.ndarray | None = None  # int64 (N,H,W) prompt-class labels, -1 ignored
    names: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.images.shape[0])


# ----------------------------------------------------------------------------- losses and metrics


def kl_distillation_loss(
    student_logits: torch.Tensor, teacher_probs: torch.Tensor, temperature: float = 1.0
) -> torch.Tensor:
    """Mean over pixels of KL(teacher || student) over the class axis (dim 1).

    ``teacher_probs`` are (B,C,H,W) probabilities (rows sum to 1); the student's logits are
    divided by ``temperature`` before the log-softmax. Zero teacher probabilities contribute 0.
    """
    if student_logits.shape != teacher_probs.shape:
        raise ValueError(f"shape mismatch {student_logits.shape} vs {teacher_probs.shape}")
    p = teacher_probs.float()
    log_q = F.log_softmax(student_logits / temperature, dim=1)
    kl = torch.special.xlogy(p, p) - p * log_q
    return kl.sum(dim=1).mean()


def free_space_iou(pred_free: np.ndarray, gt_free: np.ndarray, valid: np.ndarray | None) -> float:
    """Intersection over union of the free class over valid pixels (NaN if both are empty)."""
    pred = np.asarray(pred_free, dtype=bool)
    gt = np.asarray(gt_free, dtype=bool)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        pred, gt = pred & v, gt & v
    union = np.count_nonzero(pred | gt)
    if union == 0:
        return float("nan")
    return float(np.count_nonzero(pred & gt) / union)


def to_tensor(images: np.ndarray) -> torch.Tensor:
    """uint8 (N,H,W,3) -> float (N,3,H,W) in [0,1]."""
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0


@torch.no_grad()
def predict_free(
    model: Callable[[torch.Tensor], torch.Tensor],
    images: np.ndarray,
    free_indices: Sequence[int],
    batch_size: int = 4,
) -> np.ndarray:
    """Free-space probability (N,H,W) float32 of a logits model (student or teacher)."""
    out = []
    for i in range(0, len(images), batch_size):
        logits = model(to_tensor(images[i : i + batch_size]))
        out.append(free_space_probability(logits, free_indices).numpy().astype(np.float32))
    return np.concatenate(out) if out else np.zeros((0, *images.shape[1:3]), np.float32)


def evaluate_free_space(
    model: Callable[[torch.Tensor], torch.Tensor],
    frames: FrameSet,
    free_indices: Sequence[int],
    batch_size: int = 4,
) -> float:
    """Dataset-level free-space IoU (pixels pooled over frames) at threshold 0.5."""
    if frames.free is None:
        raise ValueError("frames carry no free-space truth")
    was_training = getattr(model, "training", False)
    if hasattr(model, "eval"):
        model.eval()
    prob = predict_free(model, frames.images, free_indices, batch_size)
    if was_training and hasattr(model, "train"):
        model.train()
    return free_space_iou(prob > 0.5, frames.free, frames.valid)


# ----------------------------------------------------------------------------- data


Resample = Literal["stride", "bilinear"]


def _stride_to(arr: np.ndarray, size_wh: tuple[int, int], path: Path) -> np.ndarray:
    """Subsample ``arr`` (H, W, ...) by the integer stride that gives exactly ``size_wh``."""
    out = subsample_frame(arr, frame_stride(arr.shape[1], size_wh[0]))
    if (out.shape[1], out.shape[0]) != tuple(size_wh):
        raise ValueError(
            f"{path}: {arr.shape[1]}x{arr.shape[0]} has no integer stride to "
            f"{size_wh[0]}x{size_wh[1]}; use resample='bilinear'"
        )
    return np.ascontiguousarray(out)


def _load_rgb(
    path: Path, size_wh: tuple[int, int] | None, resample: Resample = "bilinear"
) -> np.ndarray:
    img = Image.open(path).convert("RGB")
    if size_wh is None or img.size == tuple(size_wh):
        return np.asarray(img, dtype=np.uint8)
    if resample == "stride":
        return _stride_to(np.asarray(img, dtype=np.uint8), size_wh, path)
    return np.asarray(img.resize(size_wh, Image.BILINEAR), dtype=np.uint8)


def _load_ids(
    path: Path, size_wh: tuple[int, int] | None, resample: Resample = "bilinear"
) -> np.ndarray:
    img = Image.open(path)
    if size_wh is None or img.size == tuple(size_wh):
        return np.asarray(img).astype(np.int64)
    if resample == "stride":  # the label of the very pixel the image sample was taken from
        return _stride_to(np.asarray(img), size_wh, path).astype(np.int64)
    return np.asarray(img.resize(size_wh, Image.NEAREST)).astype(np.int64)


def camvid_to_prompt_labels(labels: np.ndarray, prompts: Sequence[str]) -> np.ndarray:
    """Map CamVid ids onto prompt indices (road -> "road", pavement -> "walkway", ...).

    Unlabelled pixels, and classes with no matching prompt, become -1 (ignored).
    """
    lut = np.full(256, -1, dtype=np.int64)
    index = {p: i for i, p in enumerate(prompts)}
    for cid, names in _CAMVID_TO_PROMPT.items():
        for n in names:
            if n in index:
                lut[cid] = index[n]
                break
    return lut[np.asarray(labels, dtype=np.int64).clip(0, 255)]


def load_camvid(
    split: str,
    size_wh: tuple[int, int] | None,
    prompts: Sequence[str] | None = None,
    limit: int | None = None,
    root: Path | None = None,
    resample: Resample = "bilinear",
) -> FrameSet:
    """CamVid frames of ``split`` (train/val) at ``size_wh`` (None = native 480x360).

    ``resample``: "bilinear" (PIL resize; labels nearest) or "stride" (integer subsampling,
    labels at the same pixels). Free-space truth is road + pavement; unlabelled is invalid.
    """
    base = (root or data_root()) / "camvid" / split
    paths = sorted((base / "images").glob("*.jpg"))[:limit]
    if not paths:
        raise FileNotFoundError(f"no CamVid images under {base / 'images'}")
    images = np.stack([_load_rgb(p, size_wh, resample) for p in paths])
    ids = np.stack([_load_ids(base / "labels" / f"{p.stem}.png", size_wh, resample) for p in paths])
    return FrameSet(
        images=images,
        free=np.isin(ids, CAMVID_FREE_IDS),
        valid=ids != CAMVID_IGNORE_ID,
        labels=camvid_to_prompt_labels(ids, prompts) if prompts is not None else None,
        names=tuple(p.stem for p in paths),
    )


def sim_to_prompt_labels(
    ids: np.ndarray, classes: Sequence[dict[str, Any]], prompts: Sequence[str]
) -> np.ndarray:
    """Map simulator semantic ids (``classes.json`` entries) onto prompt indices.

    road and crossing -> "road", sidewalk -> "walkway", curb -> "curb line", wall, door and
    window -> "building", pedestrian -> "person", the other named classes -> "obstacle";
    unlabelled (id 0) and classes with no matching prompt become -1 (ignored).
    """
    lut = np.full(256, -1, dtype=np.int64)
    index = {p: i for i, p in enumerate(prompts)}
    for c in classes:
        cid = int(c["id"])
        if cid == 0:
            continue
        for n in _SIM_TO_PROMPT.get(str(c["name"]), ("obstacle",)):
            if n in index:
                lut[cid] = index[n]
                break
    return lut[np.asarray(ids, dtype=np.int64).clip(0, 255)]


def _sim_frame_names(root: Path) -> list[str]:
    return sorted(p.stem for p in (root / "images").glob("*.png"))


def load_sim_export(
    root: str | Path,
    size_wh: tuple[int, int] | None,
    limit: int | None = None,
    prompts: Sequence[str] | None = None,
    resample: Resample = "bilinear",
) -> FrameSet:
    """A simulator export (layout agreed in the team): frames and free-space truth.

    ``resample`` as in :func:`load_camvid`.

    Free pixels are those whose semantic class has ``free_space`` true in classes.json; class 0
    (unlabelled) is invalid. With ``prompts``, prompt-class labels are filled too
    (:func:`sim_to_prompt_labels`), for the supervised reference.
    """
    root = Path(root)
    classes = json.loads((root / "classes.json").read_text())
    free_ids = [int(c["id"]) for c in classes if c.get("free_space")]
    names = _sim_frame_names(root)[:limit]
    if not names:
        raise FileNotFoundError(f"no frames under {root / 'images'}")
    images = np.stack([_load_rgb(root / "images" / f"{n}.png", size_wh, resample) for n in names])
    ids = np.stack([_load_ids(root / "semantic" / f"{n}.png", size_wh, resample) for n in names])
    return FrameSet(
        images=images,
        free=np.isin(ids, free_ids),
        valid=ids != 0,
        labels=sim_to_prompt_labels(ids, classes, prompts) if prompts is not None else None,
        names=tuple(names),
    )


# ----------------------------------------------------------------------------- teacher


def load_teacher(path: str | Path, prompts: Sequence[str]) -> TeacherFn:
    """A callable images -> logits over ``prompts`` built from a teacher checkpoint.

    Uses ``perception.vlm.load_teacher`` and the project's text encoder (template-averaged
    prompt embeddings, computed once).
    """
    from perception import vlm
    from perception.text import embed_vocabulary, load_text_encoder

    loaded = vlm.load_teacher(path)
    teacher = loaded[0] if isinstance(loaded, tuple) else loaded
    teacher.eval()
    text_emb = torch.from_numpy(embed_vocabulary(load_text_encoder(), list(prompts)))

    @torch.no_grad()
    def fn(images: torch.Tensor) -> torch.Tensor:
        return teacher.pixel_logits(images, text_emb)

    return fn


@torch.no_grad()
def compute_teacher_targets(
    teacher: TeacherFn,
    images: np.ndarray,
    batch_size: int = 4,
    temperature: float = 1.0,
    progress: bool = False,
    out_hw: tuple[int, int] | None = None,
) -> np.ndarray:
    """Teacher class probabilities for every frame: float16 (N,C,H,W), in memory.

    Teacher logits are resized (bilinear) to ``out_hw`` (default: the frame size) before the
    softmax.
    """
    out: list[np.ndarray] = []
    h, w = out_hw if out_hw is not None else images.shape[1:3]
    it = range(0, len(images), batch_size)
    for i in tqdm(it, desc="teacher targets", disable=not progress, unit="batch"):
        logits = teacher(to_tensor(images[i : i + batch_size]))
        if logits.shape[-2:] != (h, w):
            logits = F.interpolate(logits, size=(h, w), mode="bilinear", align_corners=False)
        out.append(torch.softmax(logits.float() / temperature, dim=1).numpy().astype(np.float16))
    return np.concatenate(out)


# ----------------------------------------------------------------------------- training


def train_student(
    model: FreeSpaceStudent,
    images: np.ndarray,
    cfg: DistillConfig,
    teacher_probs: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    steps: int | None = None,
    lr: float | None = None,
    progress: bool = False,
) -> list[float]:
    """Train in place: KL to ``teacher_probs`` (distillation) or CE on ``labels`` (supervised).

    Exactly one of ``teacher_probs`` / ``labels`` is given. Batches are sampled with the config
    seed; horizontal flips are applied to images and targets alike. Returns per-step losses.
    """
    if (teacher_probs is None) == (labels is None):
        raise ValueError("give exactly one of teacher_probs or labels")
    n_steps = cfg.steps if steps is None else steps
    if n_steps == 0 or len(images) == 0:
        return []
    rng = np.random.default_rng(cfg.seed)
    opt = torch.optim.AdamW(model.parameters(), lr=lr or cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=lr or cfg.lr, total_steps=n_steps, pct_start=0.15
    )
    model.train()
    losses: list[float] = []
    bar = tqdm(range(n_steps), desc="train", disable=not progress, unit="step")
    for _ in bar:
        idx = rng.choice(len(images), size=min(cfg.batch_size, len(images)), replace=False)
        x = to_tensor(images[idx])
        if teacher_probs is not None:
            target = torch.from_numpy(teacher_probs[idx].astype(np.float32))
        else:
            target = torch.from_numpy(labels[idx])
        if cfg.hflip and rng.random() < 0.5:
            x, target = x.flip(-1), target.flip(-1)
        logits = model(x)
        if teacher_probs is not None:
            loss = kl_distillation_loss(logits, target, cfg.temperature)
        else:
            loss = F.cross_entropy(logits, target, ignore_index=-1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        bar.set_postfix(loss=f"{losses[-1]:.4f}")
    model.eval()
    return losses


# ----------------------------------------------------------------------------- CLI


def gather_unlabelled(
    cfg: DistillConfig, sim_dirs: Sequence[Path], camvid_limit: int | None
) -> FrameSet:
    """Unlabelled training frames: every sim export given plus the CamVid train images."""
    size = (cfg.train_width_px, cfg.train_height_px)
    parts = []
    r = cfg.input_resize
    for d in sim_dirs:
        parts.append(load_sim_export(d, size, resample=r).images)
    parts.append(load_camvid("train", size, limit=camvid_limit, resample=r).images)
    return FrameSet(images=np.concatenate(parts))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="curbside perception distill", description=__doc__)
    p.add_argument("--mode", choices=("distill", "supervised"), default="distill")
    p.add_argument("--teacher", type=Path, default=MODELS_DIR / "teacher.pt")
    p.add_argument("--sim-dir", type=Path, action="append", default=[], help="sim export(s)")
    p.add_argument("--camvid-limit", type=int, default=None, help="use the first N train frames")
    p.add_argument("--init", type=Path, default=None, help="start from this student checkpoint")
    p.add_argument("--backbone", choices=("plain", "resnet50"), default="plain")
    p.add_argument("--steps", type=int, default=DistillConfig().steps)
    p.add_argument("--batch-size", type=int, default=DistillConfig().batch_size)
    p.add_argument("--lr", type=float, default=DistillConfig().lr)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--input-resize",
        choices=("stride", "bilinear"),
        default=DistillConfig().input_resize,
        help="how frames are brought to the training size (see DistillConfig.input_resize)",
    )
    p.add_argument(
        "--targets-cache",
        type=Path,
        default=None,
        help="npz of teacher targets: read if present, else written after computing",
    )
    p.add_argument("--out", type=Path, default=None, help="checkpoint path")
    return p


def load_or_compute_targets(
    args: argparse.Namespace, cfg: DistillConfig, frames: FrameSet, prompts: Sequence[str]
) -> np.ndarray:
    """Teacher targets for ``frames``, from ``--targets-cache`` when it matches, else computed."""
    cache = args.targets_cache
    if cache is not None and cache.exists():
        data = np.load(cache)
        mode = str(data["teacher_input"]) if "teacher_input" in data else "train"
        if (
            data["probs"].shape[0] == len(frames)
            and data["probs"].shape[2:] == (cfg.train_height_px, cfg.train_width_px)
            and mode == cfg.teacher_input
        ):
            log.info("teacher targets from %s", cache)
            return data["probs"]
        log.warning("%s does not match the frames; recomputing", cache)
    teacher = load_teacher(args.teacher, prompts)
    hw = (cfg.train_height_px, cfg.train_width_px)
    if cfg.teacher_input == "train":
        sources = [frames.images]
    else:  # same frames and order as gather_unlabelled, at their native sizes
        sources = [load_sim_export(d, None).images for d in args.sim_dir]
        sources.append(load_camvid("train", None, limit=args.camvid_limit).images)
    probs = np.concatenate(
        [
            compute_teacher_targets(
                teacher, imgs, cfg.teacher_batch_size, cfg.temperature, True, out_hw=hw
            )
            for imgs in sources
        ]
    )
    if len(probs) != len(frames):
        raise ValueError(f"{len(probs)} teacher targets for {len(frames)} frames")
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cache, probs=probs, teacher_input=np.array(cfg.teacher_input))
    return probs


def main(argv: list[str] | None = None) -> int:
    """Train a student by distillation (default) or on labels (``--mode supervised``)."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    cfg = DistillConfig(
        steps=args.steps,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        input_resize=args.input_resize,
    )
    prompts, free = student_prompts()
    if args.init is not None:
        model, _ = load_student(args.init)
    else:
        model = build_student(prompts, StudentConfig(backbone=args.backbone), free)
    size = (cfg.train_width_px, cfg.train_height_px)
    t0 = time.perf_counter()
    if args.mode == "distill":
        if not args.teacher.exists() and not (args.targets_cache and args.targets_cache.exists()):
            log.error("teacher checkpoint %s not found", args.teacher)
            return 2
        frames = gather_unlabelled(cfg, args.sim_dir, args.camvid_limit)
        probs = load_or_compute_targets(args, cfg, frames, prompts)
        t_targets = time.perf_counter() - t0
        losses = train_student(model, frames.images, cfg, teacher_probs=probs, progress=True)
        default_out = MODELS_DIR / "student_distilled.pt"
    else:
        r = cfg.input_resize
        parts = [load_sim_export(d, size, prompts=prompts, resample=r) for d in args.sim_dir]
        parts.append(
            load_camvid("train", size, prompts=prompts, limit=args.camvid_limit, resample=r)
        )
        frames = FrameSet(
            images=np.concatenate([f.images for f in parts]),
            labels=np.concatenate([f.labels for f in parts]),
        )
        t_targets = 0.0
        losses = train_student(model, frames.images, cfg, labels=frames.labels, progress=True)
        default_out = MODELS_DIR / "student_supervised.pt"
    train_s = time.perf_counter() - t0 - t_targets
    val = load_camvid("val", size, resample=cfg.input_resize)
    iou = evaluate_free_space(model, val, model.free_indices)
    meta: dict[str, Any] = {
        "kind": args.mode,
        "frames": len(frames),
        "sim_dirs": [str(d) for d in args.sim_dir],
        "teacher": str(args.teacher) if args.mode == "distill" else None,
        "config": cfg.model_dump(),
        "student": model.cfg.model_dump(),
        "threads": args.threads,
        "teacher_targets_s": round(t_targets, 1),
        "train_s": round(train_s, 1),
        "final_loss": float(np.mean(losses[-20:])) if losses else None,
        "camvid_val_iou_train_res": iou,
    }
    out = args.out or default_out
    save_student(model, out, meta)
    print(json.dumps({"checkpoint": str(out), **meta}))
    return 0


def eval_main(argv: list[str] | None = None) -> int:
    """``curbside perception eval --model distilled|trimmed|supervised``: free-space IoU.

    Evaluates a shipped student the way it is deployed: its ONNX graph through
    ``perception.export.OnnxStudent.run`` (integer-stride subsampling to ``--work-width``,
    free-space map repeated back), on CamVid val and on the sim exports given with
    ``--sim-dir`` (pixels pooled), at the frames' native resolution, as ``bench/free_space.py``
    does; prints one JSON line.
    """
    from perception.export import OnnxRunnerConfig, OnnxStudent

    p = argparse.ArgumentParser(prog="curbside perception eval")
    p.add_argument("--model", choices=("distilled", "trimmed", "supervised"), default="trimmed")
    p.add_argument("--onnx", type=Path, default=None, help="an exported student; overrides --model")
    p.add_argument("--sim-dir", type=Path, action="append", default=[])
    p.add_argument("--work-width", type=int, default=160, help="0 = the frame's own width")
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    path = args.onnx or MODELS_DIR / f"student_{args.model}.onnx"
    if not path.exists():
        log.error("%s not found", path)
        return 2
    runner = OnnxStudent(
        OnnxRunnerConfig(
            model_path=str(path),
            intra_op_threads=args.threads,
            work_width_px=args.work_width or None,
        )
    )

    def iou(frames: FrameSet) -> float:
        pred = np.stack([runner.run(img)[0] for img in frames.images])
        return free_space_iou(pred > 0.5, frames.free, frames.valid)

    result: dict[str, Any] = {"onnx": str(path), "work_width_px": args.work_width or None}
    val = load_camvid("val", None, limit=args.limit)
    result["camvid_val_iou"] = iou(val)
    result["camvid_val_frames"] = len(val)
    if args.sim_dir:
        parts = [load_sim_export(d, None, limit=args.limit) for d in args.sim_dir]
        sim = FrameSet(
            images=np.concatenate([f.images for f in parts]),
            free=np.concatenate([f.free for f in parts]),
            valid=np.concatenate([f.valid for f in parts]),
        )
        result["sim_iou"] = iou(sim)
        result["sim_frames"] = len(sim)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
