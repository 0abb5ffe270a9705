"""Merge over-segmented proposals that agree on the same query into holistic objects.

Paper section III-B, inference: SAM (or superpixel) proposals split one object into many
pieces. Each region is scored against the query vocabulary; *adjacent* regions whose best query
is the same (and whose embeddings agree, ``min_embedding_cos``) are joined, with a graph
connected-components pass over the region adjacency graph. Every object keeps:

- its label (best-matching query) and a score (area-weighted mean of the region probabilities);
  with ``group_specialisations``, a query and its specialisations in the vocabulary ("door" and
  "red door", "blue door") count as one class: a region's class probability is their summed
  softmax mass, and it takes the specific label only when that one holds at least
  ``min_specific_share`` of the mass (the colour is clear), else the generic one;
- its embedding (area-weighted mean of the region embeddings in the text encoder's space,
  re-normalised), so any text embedded later with the same encoder can be matched against it
  (``match_text``) without re-running the image.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import Field
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from stack.config import Section

__all__ = [
    "MergeConfig",
    "MergedObject",
    "ground_free_image",
    "ground_free_probability",
    "group_scores",
    "match_text",
    "merge_regions",
    "region_adjacency",
    "segment_objects",
    "softmax",
    "specialisations",
]


class MergeConfig(Section):
    """Merging thresholds."""

    min_embedding_cos: float = Field(0.0, ge=-1, le=1)  # adjacent regions must agree this much
    min_area_px: int = Field(1, ge=1)  # smaller objects are dropped from the list (not the map)
    group_specialisations: bool = True  # "door" + "red door" + ... score as one class
    min_specific_share: float = Field(0.5, gt=0, le=1)  # of the class mass, for "red door"


@dataclass
class MergedObject:
    """One holistic object at the resolution of the partition it came from."""

    id: int
    label: str
    label_index: int
    score: float
    embedding: np.ndarray  # (Dt,) unit vector in the text encoder's space
    mask: np.ndarray  # (h, w) bool
    bbox_xyxy: tuple[int, int, int, int]  # exclusive upper corner
    area_px: int
    n_regions: int


def softmax(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """Numerically stable softmax."""
    z = x - x.max(axis=axis, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=axis, keepdims=True)


def region_adjacency(labels: np.ndarray) -> np.ndarray:
    """Pairs (a, b), a < b, of regions that touch (4-connectivity): int64 (E, 2)."""
    pairs = []
    for a, b in ((labels[:, :-1], labels[:, 1:]), (labels[:-1, :], labels[1:, :])):
        diff = a != b
        lo = np.minimum(a[diff], b[diff])
        hi = np.maximum(a[diff], b[diff])
        pairs.append(np.stack([lo, hi], 1))
    allp = np.concatenate(pairs, 0) if pairs else np.zeros((0, 2), np.int64)
    return np.unique(allp, axis=0).astype(np.int64) if len(allp) else allp.astype(np.int64)


def specialisations(vocabulary: Sequence[str]) -> dict[int, list[int]]:
    """Generic query index -> indices of the queries that specialise it ("red door" of "door")."""
    out: dict[int, list[int]] = {}
    for j, g in enumerate(vocabulary):
        spec = [k for k, q in enumerate(vocabulary) if k != j and q.endswith(" " + g)]
        if spec:
            out[j] = spec
    return out


def group_scores(
    prob: np.ndarray, vocabulary: Sequence[str], min_specific_share: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Best query and its class probability per row of ``prob`` (R, C), grouping each generic
    query with its specialisations (see the module docstring): ((R,) int64, (R,) float64)."""
    groups = specialisations(vocabulary)
    eff = prob.copy()
    for j, spec in groups.items():
        eff[:, j] = prob[:, j] + prob[:, spec].sum(1)
        eff[:, spec] = 0.0  # represented by their generic query
    best = eff.argmax(1)
    score = eff[np.arange(len(best)), best]
    for j, spec in groups.items():
        rows = np.nonzero(best == j)[0]
        if not len(rows):
            continue
        sub = prob[np.ix_(rows, spec)]
        k = sub.argmax(1)
        clear = sub[np.arange(len(rows)), k] >= min_specific_share * score[rows]
        best[rows[clear]] = np.asarray(spec)[k[clear]]
    return best.astype(np.int64), score


def merge_regions(
    labels: np.ndarray,
    logits: np.ndarray,
    embeddings: np.ndarray,
    vocabulary: Sequence[str],
    cfg: MergeConfig | None = None,
) -> tuple[list[MergedObject], np.ndarray]:
    """Join adjacent regions with the same best query into objects.

    labels (h, w) partition 0..R-1; logits (R, C) region-query logits; embeddings (R, Dt) unit
    region embeddings; vocabulary: the C query strings. Returns (objects, object map (h, w)
    int64 with the object id of every pixel).
    """
    cfg = cfg or MergeConfig()
    r = logits.shape[0]
    if logits.shape[1] != len(vocabulary):
        raise ValueError(f"{logits.shape[1]} logit columns for {len(vocabulary)} queries")
    if int(labels.max()) >= r:
        raise ValueError("partition has more regions than logits rows")
    prob = softmax(logits.astype(np.float64), axis=1)
    if cfg.group_specialisations:
        best, region_score = group_scores(prob, vocabulary, cfg.min_specific_share)
    else:
        best = prob.argmax(1)
        region_score = prob[np.arange(r), best]
    area = np.bincount(labels.ravel(), minlength=r).astype(np.float64)
    edges = region_adjacency(labels)
    if len(edges):
        a, b = edges[:, 0], edges[:, 1]
        emb = embeddings.astype(np.float64)
        cos = np.einsum("ij,ij->i", emb[a], emb[b])
        keep = (best[a] == best[b]) & (cos >= cfg.min_embedding_cos)
        a, b = a[keep], b[keep]
    else:
        a = b = np.zeros(0, np.int64)
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(r, r))
    _, comp = connected_components(graph, directed=False)
    # object ids in order of first region, areas and area-weighted aggregates (vectorised)
    _, obj_of_region = np.unique(comp, return_inverse=True)
    n_obj = int(obj_of_region.max()) + 1 if r else 0
    obj_area = np.bincount(obj_of_region, weights=area, minlength=n_obj)
    obj_label = np.zeros(n_obj, dtype=np.int64)
    obj_label[obj_of_region] = best
    score_num = np.bincount(obj_of_region, weights=area * region_score, minlength=n_obj)
    emb_sum = np.zeros((n_obj, embeddings.shape[1]))
    np.add.at(emb_sum, obj_of_region, embeddings.astype(np.float64) * area[:, None])
    emb_obj = emb_sum / np.maximum(np.linalg.norm(emb_sum, axis=1, keepdims=True), 1e-12)
    n_regions = np.bincount(obj_of_region[area > 0], minlength=n_obj)
    obj_map = obj_of_region[labels]
    objects = []
    for o in range(n_obj):
        if obj_area[o] < cfg.min_area_px:
            continue
        mask = obj_map == o
        ys, xs = np.nonzero(mask)
        objects.append(
            MergedObject(
                id=o,
                label=str(vocabulary[obj_label[o]]),
                label_index=int(obj_label[o]),
                score=float(score_num[o] / max(obj_area[o], 1.0)),
                embedding=emb_obj[o].astype(np.float32),
                mask=mask,
                bbox_xyxy=(int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1),
                area_px=int(obj_area[o]),
                n_regions=int(n_regions[o]),
            )
        )
    return objects, obj_map.astype(np.int64)


def segment_objects(
    model: Any,
    image: np.ndarray,
    vocabulary: Sequence[str],
    vocab_emb: np.ndarray,
    cfg: MergeConfig | None = None,
    labels: np.ndarray | None = None,
) -> tuple[list[MergedObject], float]:
    """Teacher + merging for one (H, W, 3) uint8 image: the objects of ``/perception/objects``.

    ``model`` is a ``perception.vlm.Teacher``; ``vocab_emb`` (C, Dt) the text-encoder rows of
    ``vocabulary`` (``perception.text.embed_vocabulary``). Masks are at the teacher's working
    resolution; the returned float is that resolution's scale relative to the input (multiply
    pixel coordinates by 1 / scale to get input pixels).
    """
    pred = model.predict_regions(image, vocab_emb, labels)
    objects, _ = merge_regions(pred.labels, pred.logits, pred.embeddings, vocabulary, cfg)
    return objects, pred.scale


def ground_free_probability(
    logits: np.ndarray,
    vocabulary: Sequence[str],
    free_words: Sequence[str],
    ground_words: Sequence[str],
) -> np.ndarray:
    """P(free) of each region the teacher calls ground, NaN for the others: (R,).

    ``logits`` (R, C) region-query logits over ``vocabulary``. A region whose best query is
    one of ``ground_words`` (sidewalk, road, curb, grass) gets the softmax mass of
    ``free_words`` (sidewalk, road) among the ground words; regions of objects, buildings and
    sky get NaN (the teacher says nothing about the ground there).
    """
    index = {w: i for i, w in enumerate(vocabulary)}
    ground = [index[w] for w in ground_words if w in index]
    free = [index[w] for w in free_words if w in index]
    out = np.full(logits.shape[0], np.nan, np.float32)
    if not ground or not free or logits.shape[0] == 0:
        return out
    prob = softmax(logits.astype(np.float64), axis=1)
    is_ground = np.isin(prob.argmax(1), ground)
    mass = prob[:, ground].sum(1)
    p = prob[:, free].sum(1) / np.maximum(mass, 1e-12)
    out[is_ground] = p[is_ground].astype(np.float32)
    return out


def ground_free_image(
    prediction: Any,
    vocabulary: Sequence[str],
    shape_hw: tuple[int, int],
    free_words: Sequence[str],
    ground_words: Sequence[str],
) -> np.ndarray:
    """``ground_free_probability`` of a teacher ``prediction`` (``predict_regions``) painted on
    the input image's pixels (``shape_hw``, nearest region): (H, W), NaN off the ground."""
    per_region = ground_free_probability(prediction.logits, vocabulary, free_words, ground_words)
    h, w = shape_hw
    lab = prediction.labels
    ys = np.minimum((np.arange(h) * prediction.scale).astype(int), lab.shape[0] - 1)
    xs = np.minimum((np.arange(w) * prediction.scale).astype(int), lab.shape[1] - 1)
    return per_region[lab[np.ix_(ys, xs)]]


def match_text(embeddings: np.ndarray, text_emb: np.ndarray) -> np.ndarray:
    """Cosine similarity (N, Q) between object embeddings (N, Dt) and text rows (Q, Dt)."""
    e = embeddings / np.maximum(np.linalg.norm(embeddings, axis=-1, keepdims=True), 1e-12)
    t = text_emb / np.maximum(np.linalg.norm(text_emb, axis=-1, keepdims=True), 1e-12)
    return (e @ t.T).astype(np.float32)
