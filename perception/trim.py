"""Trim the distilled student by the paper's Algorithm 1.

``curbside perception trim --target-flops-reduction R`` starts from the distilled weights and
repeats rounds until the FLOPs (multiply-accumulates at 640x480) have dropped by at least R:

1. score the filters of every prunable convolution by
   S_total = l1 + l2 + Euclidean distance + cosine distance (see :func:`filter_scores`),
2. remove the 3 lowest-scoring filters of every layer (structurally, through Torch-Pruning's
   dependency graph, so the consumers' input channels and the BatchNorms shrink with them),
3. fine-tune with the distillation loss L_dist, and recompute the FLOPs reduction.

After each fine-tune the BatchNorm running statistics are re-estimated on training frames
(:func:`recalibrate_batchnorm`): a short fine-tune after a surgery otherwise leaves them stale,
which made the per-round IoU swing. A longer fine-tune follows the last round. FLOPs are counted
at the working resolution (the distillation's training size, where the node runs the network).

The importance criterion is our own and is a pure numpy function. Normalisation: the four terms
have different scales (l1 grows with the filter length, cosine distance lies in [0, 2]), so
within a layer each term is divided by its mean over the layer's filters before they are
summed: every criterion then has mean 1 and weighs equally, and the score is invariant to the
layer's weight scale. The two similarity terms are *nearest-neighbour* distances (to the most
similar other filter of the layer), because what they measure is whether a filter can be
substituted by one that remains. A filter of zero norm has cosine distance 0 (it adds nothing
any other filter does not). The 3 filters of a round are chosen greedily: after each pick the
scores of the remaining filters are recomputed without it, so of two duplicates only one goes.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch_pruning as tp
from pydantic import Field
from torch import nn
from tqdm import tqdm

from perception.distill import (
    DistillConfig,
    FrameSet,
    evaluate_free_space,
    gather_unlabelled,
    load_camvid,
    load_or_compute_targets,
    train_student,
)
from perception.export import onnx_latency_ms
from perception.student import FreeSpaceStudent, load_student, save_student, student_prompts
from stack.config import Section
from stack.paths import MODELS_DIR

__all__ = [
    "RoundRecord",
    "TotalScoreImportance",
    "TrimConfig",
    "count_macs",
    "filter_scores",
    "group_filters",
    "importance_terms",
    "main",
    "prunable_groups",
    "recalibrate_batchnorm",
    "select_filters_to_remove",
    "trim",
    "trim_round",
]

log = logging.getLogger(__name__)

_EPS = 1e-12


class TrimConfig(Section):
    """Algorithm 1 settings."""

    target_flops_reduction: float = Field(0.9, gt=0, lt=1)
    filters_per_round: int = Field(3, ge=1)
    min_channels: int = Field(8, ge=1)
    finetune_steps: int = Field(16, ge=0)
    finetune_lr: float = Field(1e-3, gt=0)
    final_finetune_steps: int = Field(400, ge=0)
    final_finetune_lr: float = Field(1e-3, gt=0)
    #: After every fine-tune, BatchNorm running statistics are re-estimated on this many
    #: training frames (a short fine-tune leaves them stale after the surgery; 0 = off).
    bn_recalibration_frames: int = Field(64, ge=0)
    max_rounds: int = Field(200, ge=1)
    flops_height_px: int = Field(480, ge=16)
    flops_width_px: int = Field(640, ge=16)


# ----------------------------------------------------------------------------- the criterion


def importance_terms(filters: np.ndarray) -> dict[str, np.ndarray]:
    """The four raw criteria of every filter of a layer; ``filters`` is (N, M), one per row.

    ``l1``, ``l2``: norms of the filter; ``euclidean``: distance to the nearest other filter;
    ``cosine``: 1 - cosine similarity to the most similar other filter (0 for a zero filter).
    With a single filter the two distances are 0.
    """
    w = np.asarray(filters, dtype=np.float64).reshape(len(filters), -1)
    n = w.shape[0]
    l1 = np.abs(w).sum(axis=1)
    l2 = np.sqrt((w * w).sum(axis=1))
    if n < 2:
        zero = np.zeros(n)
        return {"l1": l1, "l2": l2, "euclidean": zero, "cosine": zero.copy()}
    sq = l2 * l2
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * (w @ w.T), 0.0)
    np.fill_diagonal(d2, np.inf)
    euclidean = np.sqrt(d2.min(axis=1))
    unit = w / np.maximum(l2, _EPS)[:, None]
    cos_dist = 1.0 - unit @ unit.T
    np.fill_diagonal(cos_dist, np.inf)
    cosine = np.clip(cos_dist.min(axis=1), 0.0, 2.0)
    cosine[l2 <= _EPS] = 0.0
    return {"l1": l1, "l2": l2, "euclidean": euclidean, "cosine": cosine}


def filter_scores(filters: np.ndarray) -> np.ndarray:
    """S_total per filter: sum of the four criteria, each divided by its layer mean.

    Low scores are the least important (small, or replaceable by another filter).
    """
    terms = importance_terms(filters)
    total = np.zeros(len(filters))
    for v in terms.values():
        mean = float(v.mean())
        if mean > _EPS:
            total += v / mean
    return total


def select_filters_to_remove(filters: np.ndarray, k: int) -> list[int]:
    """Indices (into ``filters``) of the ``k`` filters to remove, picked greedily.

    Each pick is the lowest S_total among the filters still kept; scores are then recomputed
    without it, so a filter's twin is not also judged redundant once the twin has gone.
    """
    w = np.asarray(filters, dtype=np.float64).reshape(len(filters), -1)
    keep = list(range(len(w)))
    removed: list[int] = []
    for _ in range(min(k, len(w) - 1)):
        scores = filter_scores(w[keep])
        j = keep[int(np.argmin(scores))]
        removed.append(j)
        keep.remove(j)
    return removed


# ----------------------------------------------------------------------------- Torch-Pruning glue


def group_filters(group: tp.Group) -> np.ndarray:
    """(N, M) filter matrix of a pruning group: per output channel, the concatenated weights
    of every convolution whose output channels the group prunes (one conv in a plain chain,
    all coupled convs across a residual sum)."""
    blocks: list[tuple[np.ndarray, np.ndarray]] = []
    for item in group:
        dep = item.dep
        layer = dep.target.module
        if dep.handler != tp.prune_conv_out_channels or not isinstance(layer, nn.Conv2d):
            continue
        idxs = [int(getattr(i, "idx", i)) for i in item.idxs]
        root = item.root_idxs if item.root_idxs is not None else range(len(idxs))
        root = np.asarray([int(getattr(i, "root_idx", i)) for i in root])
        w = layer.weight.detach().cpu().numpy()[idxs].reshape(len(idxs), -1)
        blocks.append((root, w))
    if not blocks:
        raise ValueError("group prunes no convolution output channels")
    n = max(int(root.max()) for root, _ in blocks) + 1
    cols = []
    for root, w in blocks:
        full = np.zeros((n, w.shape[1]))
        full[root] = w
        cols.append(full)
    return np.concatenate(cols, axis=1)


class TotalScoreImportance(tp.importance.Importance):
    """Torch-Pruning importance: S_total of :func:`filter_scores` per channel of a group."""

    def __call__(self, group: tp.Group) -> torch.Tensor:
        return torch.from_numpy(filter_scores(group_filters(group))).float()

    def select(self, group: tp.Group, k: int) -> list[int]:
        """The ``k`` channels of ``group`` to remove (greedy, see select_filters_to_remove)."""
        return select_filters_to_remove(group_filters(group), k)


def prunable_groups(
    model: FreeSpaceStudent, example: torch.Tensor
) -> tuple[tp.DependencyGraph, list[tp.Group]]:
    """Dependency graph of the student and one group per prunable convolution.

    Every convolution is prunable except the classifier head (its outputs are the classes).
    """
    dg = tp.DependencyGraph().build_dependency(model, example_inputs=example, verbose=False)
    groups = list(dg.get_all_groups(ignored_layers=[model.head], root_module_types=[nn.Conv2d]))
    return dg, groups


def trim_round(
    model: FreeSpaceStudent,
    example: torch.Tensor,
    filters_per_round: int = 3,
    min_channels: int = 8,
    importance: TotalScoreImportance | None = None,
) -> dict[str, list[int]]:
    """One pruning step of Algorithm 1, in place: remove the lowest-scoring filters per layer.

    All layers are scored on the weights before any is pruned. A layer that would fall below
    ``min_channels`` is left as it is. Returns {layer name: removed output channels}.
    """
    imp = importance or TotalScoreImportance()
    dg, groups = prunable_groups(model, example)
    names = {m: n for n, m in model.named_modules()}
    plan = []
    for g in groups:
        root = g[0].dep.target.module
        channels = root.out_channels
        k = min(filters_per_round, channels - min_channels)
        if k <= 0:
            continue
        plan.append((root, imp.select(g, k)))
    removed = {}
    for root, idxs in plan:
        dg.get_pruning_group(root, tp.prune_conv_out_channels, idxs).prune()
        removed[names[root]] = sorted(int(i) for i in idxs)
    return removed


@torch.no_grad()
def recalibrate_batchnorm(
    model: nn.Module, images: np.ndarray, batch_size: int = 16, seed: int = 0
) -> None:
    """Re-estimate every BatchNorm's running mean and variance on ``images`` (uint8 NHWC).

    Removing filters changes the inputs of the following layers, and a few fine-tune steps
    (momentum 0.1) leave the running statistics half way between the old and the new network,
    so an eval-mode forward pass would use stale statistics. Here they are reset and
    accumulated as an exact average over the given frames (weights are not touched).
    """
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if not bns or len(images) == 0:
        return
    saved = [(m, m.momentum) for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average
    was_training = model.training
    model.train()
    order = np.random.default_rng(seed).permutation(len(images))
    for i in range(0, len(order), batch_size):
        idx = np.sort(order[i : i + batch_size])
        x = torch.from_numpy(np.ascontiguousarray(images[idx])).permute(0, 3, 1, 2).float() / 255
        model(x)
    for m, mom in saved:
        m.momentum = mom
    model.train(was_training)


def count_macs(model: nn.Module, height_px: int = 480, width_px: int = 640) -> tuple[int, int]:
    """(multiply-accumulates, parameters) of one forward pass at the given size."""
    example = torch.zeros(1, 3, height_px, width_px)
    macs, params = tp.utils.count_ops_and_params(model, example)
    return int(macs), int(params)


# ----------------------------------------------------------------------------- Algorithm 1


@dataclass
class RoundRecord:
    """What one trimming round achieved (round 0 is the distilled model)."""

    round: int
    flops_reduction: float
    macs: int
    params: int
    iou: float
    latency_ms: float
    widths: dict[str, int]


def _conv_widths(model: nn.Module) -> dict[str, int]:
    return {n: m.out_channels for n, m in model.named_modules() if isinstance(m, nn.Conv2d)}


def trim(
    model: FreeSpaceStudent,
    cfg: TrimConfig,
    finetune: Callable[[FreeSpaceStudent, int], None],
    evaluate: Callable[[FreeSpaceStudent], float],
    latency_ms: Callable[[FreeSpaceStudent], float],
    progress: bool = False,
) -> tuple[FreeSpaceStudent, list[RoundRecord]]:
    """Algorithm 1 on a copy of ``model``: prune, fine-tune, re-measure, until the target.

    ``finetune(model, steps)`` trains with L_dist; ``evaluate`` returns free-space IoU;
    ``latency_ms`` times a forward pass. Stops early (with a warning) when no layer can lose
    more filters or ``max_rounds`` is reached.
    """
    model = copy.deepcopy(model).eval()
    example = torch.zeros(1, 3, 64, 64)
    macs0, params0 = count_macs(model, cfg.flops_height_px, cfg.flops_width_px)
    records = [
        RoundRecord(0, 0.0, macs0, params0, evaluate(model), latency_ms(model), _conv_widths(model))
    ]
    bar = tqdm(total=cfg.target_flops_reduction, desc="trim", disable=not progress)
    for r in range(1, cfg.max_rounds + 1):
        removed = trim_round(model, example, cfg.filters_per_round, cfg.min_channels)
        if not removed:
            log.warning("no layer can lose more filters; stopping at round %d", r - 1)
            break
        finetune(model, cfg.finetune_steps)
        macs, params = count_macs(model, cfg.flops_height_px, cfg.flops_width_px)
        red = 1.0 - macs / macs0
        rec = RoundRecord(
            r, red, macs, params, evaluate(model), latency_ms(model), _conv_widths(model)
        )
        records.append(rec)
        bar.n = min(red, cfg.target_flops_reduction)
        bar.set_postfix(iou=f"{rec.iou:.3f}", ms=f"{rec.latency_ms:.1f}")
        bar.refresh()
        if red >= cfg.target_flops_reduction:
            break
    else:
        log.warning("max_rounds reached before the target FLOPs reduction")
    bar.close()
    return model, records


def torch_latency_ms(
    model: nn.Module, height_px: int = 480, width_px: int = 640, repeats: int = 5
) -> float:
    """Fastest of ``repeats`` forward passes on one (1,3,H,W) frame, after one warm-up.

    The minimum rather than the median: on a CPU shared with other processes it is the figure
    least disturbed by their load, which makes the per-round curve comparable across rounds.
    """
    x = torch.rand(1, 3, height_px, width_px)
    model.eval()
    with torch.inference_mode():
        model(x)
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            model(x)
            ts.append(time.perf_counter() - t)
    return float(np.min(ts) * 1e3)


def save_curve(
    records: Sequence[RoundRecord],
    path: Path,
    iou_label: str = "free-space IoU (CamVid val)",
    latency_label: str = "latency (ms)",
    final_iou: float | None = None,
) -> None:
    """PNG of IoU and latency against FLOPs reduction, one point per round.

    ``final_iou`` (after the final fine-tune) is drawn as a separate marker at the last
    round's reduction.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [100 * r.flops_reduction for r in records]
    fig, ax1 = plt.subplots(figsize=(7, 4))
    ax1.plot(x, [r.iou for r in records], "o-", color="tab:blue", label="free-space IoU")
    ax1.set_xlabel("FLOPs reduction (%)")
    if final_iou is not None:
        ax1.plot([x[-1]], [final_iou], "*", ms=14, color="tab:green", label="after final fine-tune")
        ax1.legend(loc="lower left")
    ax1.set_ylabel(iou_label, color="tab:blue")
    ax2 = ax1.twinx()
    ax2.plot(x, [r.latency_ms for r in records], "s-", color="tab:red", label="latency")
    ax2.set_yscale("log")
    ax2.set_ylabel(latency_label, color="tab:red")
    ax1.set_title("Algorithm 1 trimming curve (one point per round)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _parser() -> argparse.ArgumentParser:
    d = TrimConfig()
    p = argparse.ArgumentParser(prog="curbside perception trim", description=__doc__)
    p.add_argument("--target-flops-reduction", type=float, default=d.target_flops_reduction)
    p.add_argument("--distilled", type=Path, default=MODELS_DIR / "student_distilled.pt")
    p.add_argument("--teacher", type=Path, default=MODELS_DIR / "teacher.pt")
    p.add_argument("--targets-cache", type=Path, default=None)
    p.add_argument("--sim-dir", type=Path, action="append", default=[])
    p.add_argument("--camvid-limit", type=int, default=None)
    p.add_argument("--finetune-steps", type=int, default=d.finetune_steps)
    p.add_argument("--final-finetune-steps", type=int, default=d.final_finetune_steps)
    p.add_argument("--eval-frames", type=int, default=None, help="CamVid val frames per round")
    p.add_argument("--latency-repeats", type=int, default=20)
    p.add_argument("--bn-frames", type=int, default=d.bn_recalibration_frames)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=MODELS_DIR / "student_trimmed.pt")
    p.add_argument("--curve", type=Path, default=MODELS_DIR / "student_trimming_curve.png")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run Algorithm 1 from the distilled checkpoint and save the trimmed student and curve."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    model, dmeta = load_student(args.distilled)
    dcfg = DistillConfig.model_validate(dmeta.get("config", {}))
    cfg = TrimConfig(
        target_flops_reduction=args.target_flops_reduction,
        finetune_steps=args.finetune_steps,
        final_finetune_steps=args.final_finetune_steps,
        bn_recalibration_frames=args.bn_frames,
        # FLOPs at the working resolution (the training size), where the network runs
        flops_height_px=dcfg.train_height_px,
        flops_width_px=dcfg.train_width_px,
    )
    prompts, _ = student_prompts()
    t0 = time.perf_counter()
    frames = gather_unlabelled(dcfg, args.sim_dir, args.camvid_limit)
    probs = load_or_compute_targets(args, dcfg, frames, prompts)
    size = (dcfg.train_width_px, dcfg.train_height_px)
    val: FrameSet = load_camvid("val", size, limit=args.eval_frames, resample=dcfg.input_resize)
    step_seed = [args.seed]
    n_bn = min(cfg.bn_recalibration_frames, len(frames))

    def finetune(m: FreeSpaceStudent, steps: int, lr: float = cfg.finetune_lr) -> None:
        step_seed[0] += 1
        c = dcfg.model_copy(update={"seed": step_seed[0]})
        train_student(m, frames.images, c, teacher_probs=probs, steps=steps, lr=lr)
        if n_bn:
            pick = np.random.default_rng(step_seed[0]).choice(len(frames), n_bn, replace=False)
            recalibrate_batchnorm(m, frames.images[np.sort(pick)], seed=step_seed[0])

    h, w = dcfg.train_height_px, dcfg.train_width_px
    trimmed, records = trim(
        model,
        cfg,
        finetune,
        lambda m: evaluate_free_space(m, val, m.free_indices),
        lambda m: onnx_latency_ms(m, h, w, repeats=args.latency_repeats, threads=1),
        progress=True,
    )
    if cfg.final_finetune_steps:
        finetune(trimmed, cfg.final_finetune_steps, cfg.final_finetune_lr)
    final_iou = evaluate_free_space(trimmed, val, trimmed.free_indices)
    elapsed = time.perf_counter() - t0
    meta = {
        "kind": "trimmed",
        "from": str(args.distilled),
        "trim_config": cfg.model_dump(),
        "distill_config": dcfg.model_dump(),
        "rounds": len(records) - 1,
        "flops_reduction": records[-1].flops_reduction,
        "final_iou_val": final_iou,
        "elapsed_s": round(elapsed, 1),
        "threads": args.threads,
        "records": [asdict(r) for r in records],
    }
    save_student(trimmed, args.out, meta)
    save_curve(
        records,
        args.curve,
        iou_label=f"free-space IoU (CamVid val, {len(val)} frames, {w}x{h})",
        latency_label=f"onnxruntime latency at {w}x{h}, median of {args.latency_repeats} (ms)",
        final_iou=final_iou,
    )
    summary = {k: v for k, v in meta.items() if k != "records"}
    print(json.dumps({"checkpoint": str(args.out), "curve": str(args.curve), **summary}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
