"""``curbside perception eval --data DIR --model NAME [--json]``: open-vocabulary IoU.

Reads a CamVid-layout folder or a simulator export, asks the teacher for every class by a
word (the caption words it was trained with, or with ``--words heldout`` the held-out
synonyms that never appeared in its training captions: zero-shot), labels each pixel with its
best query, and prints IoU per class, mIoU and free-space IoU (road + pavement/sidewalk, the
dataset's free-space classes). Ignored ids (CamVid "unlabelled", sim "unlabelled") do not count.
With ``--json`` the last line is one JSON object of the figures.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

from perception.data import ClassInfo, LabelledDataset, open_dataset
from perception.merge import MergeConfig, merge_regions
from perception.text import TextEncoder, embed_vocabulary, load_text_encoder
from perception.vlm import RegionPrediction, Teacher, load_teacher

__all__ = [
    "FramePrediction",
    "class_queries",
    "confusion_matrix",
    "evaluate",
    "iou_from_confusion",
    "main",
    "predict_frame",
    "segments_per_object",
]

log = logging.getLogger("perception.evaluate")


def class_queries(
    classes: Sequence[ClassInfo], words: str = "train", exclude: Sequence[str] = ()
) -> list[tuple[int, str]]:
    """(class id, query word) pairs: ``train`` caption words, ``heldout`` synonyms, or ``name``.

    In ``heldout`` mode words in ``exclude`` (the model's training words, from its metadata)
    are dropped, so what remains is true zero-shot; a class left with no word is skipped.
    """
    out = []
    for c in classes:
        if c.ignore:
            continue
        if words == "train":
            pool = c.train_names[:1]
        elif words == "heldout":
            pool = tuple(w for w in c.heldout_names if w not in set(exclude))
        elif words == "name":
            pool = (c.name,)
        else:
            raise ValueError(f"unknown word set {words!r}")
        out += [(c.id, w) for w in pool]
    return out


@dataclass
class FramePrediction:
    """Per-pixel class ids at the input resolution, and the region-level result."""

    class_map: np.ndarray  # (H, W) dataset class id (merged if asked for, else raw)
    raw_class_map: np.ndarray  # (H, W) from each region's best query
    merged_class_map: np.ndarray  # (H, W) from each merged object's label
    regions: RegionPrediction
    object_map: np.ndarray  # (h, w) merged object id per pixel (work resolution)
    n_objects: int


def predict_frame(
    model: Teacher,
    image: np.ndarray,
    query_emb: np.ndarray,
    query_class: np.ndarray,
    merge: bool = False,
    merge_cfg: MergeConfig | None = None,
    labels: np.ndarray | None = None,
) -> FramePrediction:
    """Label every pixel of ``image`` with the class of its best query (raw or merged)."""
    pred = model.predict_regions(image, query_emb, labels)
    names = [str(i) for i in range(query_emb.shape[0])]
    objects, obj_map = merge_regions(pred.labels, pred.logits, pred.embeddings, names, merge_cfg)
    obj_q = np.zeros(int(obj_map.max()) + 1, dtype=np.int64)
    for o in objects:
        obj_q[o.id] = o.label_index
    raw_q = pred.logits.argmax(1)[pred.labels]
    merged_q = obj_q[obj_map]
    h, w = image.shape[:2]

    def full(q_map: np.ndarray) -> np.ndarray:
        small = query_class[q_map].astype(np.int32)
        return np.asarray(Image.fromarray(small).resize((w, h), Image.NEAREST)).astype(np.int64)

    raw, merged = full(raw_q), full(merged_q)
    return FramePrediction(merged if merge else raw, raw, merged, pred, obj_map, len(objects))


def confusion_matrix(pred: np.ndarray, gt: np.ndarray, n: int, ignore: Sequence[int] = ()):
    """(n, n) counts, rows = ground truth, columns = prediction; ignored gt ids left out."""
    keep = np.ones(gt.shape, dtype=bool)
    for i in ignore:
        keep &= gt != i
    g, p = gt[keep].astype(np.int64), pred[keep].astype(np.int64)
    ok = (g >= 0) & (g < n) & (p >= 0) & (p < n)
    return np.bincount(g[ok] * n + p[ok], minlength=n * n).reshape(n, n)


def iou_from_confusion(cm: np.ndarray) -> np.ndarray:
    """IoU per class (NaN where the class is neither present nor predicted)."""
    tp = np.diag(cm).astype(np.float64)
    denom = cm.sum(0) + cm.sum(1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denom > 0, tp / denom, np.nan)


def segments_per_object(partition: np.ndarray, objects: np.ndarray, min_area_px: int = 50) -> float:
    """Mean number of segments per ground-truth object.

    ``partition`` (h, w) segment ids; ``objects`` (h, w) GT object ids (0 = none). A segment
    belongs to the GT object holding most of its pixels; objects smaller than ``min_area_px``
    are not counted.
    """
    from perception.regions import region_majority

    seg = np.unique(partition, return_inverse=True)[1].reshape(partition.shape)
    obj = np.unique(objects, return_inverse=True)
    ids, objs = obj[0], obj[1].reshape(objects.shape)
    maj, _ = region_majority(seg, objs)
    counts = np.bincount(maj, minlength=len(ids))
    area = np.bincount(objs.ravel(), minlength=len(ids))
    keep = (ids != 0) & (area >= min_area_px) & (counts > 0)
    return float(counts[keep].mean()) if keep.any() else float("nan")


def evaluate(
    model: Teacher,
    dataset: LabelledDataset,
    encoder: TextEncoder,
    words: str = "train",
    merge: bool = False,
    limit: int = 0,
    progress: bool = False,
    exclude_words: Sequence[str] = (),
) -> dict:
    """IoU per class, mIoU and free-space IoU of ``model`` on ``dataset``.

    ``exclude_words``: words the model was trained with, never used as held-out queries.
    """
    pairs = class_queries(dataset.classes, words, exclude_words)
    if not pairs:
        raise ValueError(f"no queries for word set {words!r}")
    q_class = np.array([c for c, _ in pairs], dtype=np.int64)
    q_emb = embed_vocabulary(encoder, [w for _, w in pairs])
    n = max(c.id for c in dataset.classes) + 1
    cm = np.zeros((n, n), dtype=np.int64)
    fs = np.zeros((2, 2), dtype=np.int64)
    free = np.array(dataset.free_space_ids, dtype=np.int64)
    count = len(dataset) if not limit else min(limit, len(dataset))
    from tqdm import tqdm

    for i in tqdm(range(count), file=sys.stderr, disable=not progress, desc="eval"):
        s = dataset[i]
        p = predict_frame(model, s.image, q_emb, q_class, merge=merge)
        cm += confusion_matrix(p.class_map, s.semantic, n, dataset.ignore_ids)
        keep = ~np.isin(s.semantic, dataset.ignore_ids)
        fs += confusion_matrix(
            np.isin(p.class_map, free)[keep].astype(np.int64),
            np.isin(s.semantic, free)[keep].astype(np.int64),
            2,
        )
    iou = iou_from_confusion(cm)
    evald = [c for c in dataset.classes if not c.ignore and c.id in set(q_class.tolist())]
    per_class = {c.name: float(iou[c.id]) for c in evald}
    vals = [v for v in per_class.values() if np.isfinite(v)]
    return {
        "words": words,
        "queries": {c.name: [w for cid, w in pairs if cid == c.id] for c in evald},
        "frames": count,
        "merged": merge,
        "iou_per_class": per_class,
        "miou": float(np.mean(vals)) if vals else float("nan"),
        "free_space_iou": float(iou_from_confusion(fs)[1]),
        "pixel_accuracy": float(np.diag(cm).sum() / max(cm.sum(), 1)),
    }


def format_table(res: dict) -> str:
    """A readable per-class table of an ``evaluate`` result."""
    lines = [f"words: {res['words']}  frames: {res['frames']}  merged: {res['merged']}"]
    lines.append(f"{'class':<14}{'query':<26}{'IoU':>8}")
    for name, v in res["iou_per_class"].items():
        q = ", ".join(res["queries"][name])
        lines.append(f"{name:<14}{q:<26}{v:>8.3f}")
    lines.append(f"{'mIoU':<40}{res['miou']:>8.3f}")
    lines.append(f"{'free-space IoU':<40}{res['free_space_iou']:>8.3f}")
    return "\n".join(lines)


#: ``--model`` values that name a free-space student rather than a teacher.
STUDENT_MODELS = ("distilled", "trimmed", "supervised")


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; returns the exit status.

    ``--model distilled|trimmed|supervised`` evaluates a shipped free-space student instead
    (``perception.distill.eval_main``: its deployed ONNX path, CamVid val and ``--sim-dir``).
    """
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--model", default="teacher")
    known, _ = pre.parse_known_args(argv)
    if known.model in STUDENT_MODELS:
        from perception.distill import eval_main

        return eval_main(argv)
    p = argparse.ArgumentParser(prog="curbside perception eval", description=__doc__)
    p.add_argument("--data", required=True, help="CamVid-layout folder or simulator export")
    p.add_argument("--model", default="teacher", help="model name in data/models/ or a path")
    p.add_argument("--words", choices=("train", "heldout", "name"), default="train")
    p.add_argument("--merge", action="store_true", help="label merged objects, not regions")
    p.add_argument("--limit", type=int, default=0, help="evaluate the first N frames only")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        ds = open_dataset(args.data)
        if not isinstance(ds, LabelledDataset):
            raise ValueError(f"{args.data}: evaluation needs per-pixel labels")
        model, meta = load_teacher(args.model)
    except (FileNotFoundError, ValueError) as exc:
        print(f"eval: {exc}", file=sys.stderr)
        return 2
    trained = [w for ws in meta.get("train_words", []) for w in ws]
    res = evaluate(
        model, ds, load_text_encoder(), args.words, args.merge, args.limit, True, trained
    )
    print(format_table(res))
    if args.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
