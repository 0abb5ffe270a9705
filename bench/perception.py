"""Open-vocabulary teacher benchmark: IoU (trained and zero-shot words), merging, latency.

For each dataset (CamVid val; held-out simulator worlds when an export is given with --sim):
- mIoU over all classes queried by their training caption words, raw regions and merged
  objects; the same with held-out words that never appeared in training captions (zero-shot);
- segments per ground-truth object for the raw proposals and after merging;
- free-space IoU (the dataset's free-space classes: CamVid road + pavement);
- the baseline in the same run: the same architecture untrained (random weights, seed 0);
- on simulator worlds, object recognition as the perception process sees it: with its default
  vocabulary (``perception.node.DEFAULT_VOCABULARY``, door colours included) and its filters
  (score >= 0.3, not a ground/stuff label), the fraction of ground-truth object instances that
  get a published object of the right class covering at least half of them, per class, and for
  doors whose colour is in the vocabulary, the fraction labelled with the right colour.
Latency: the whole teacher (proposals + network + merging) per 640x480 frame on this CPU, and its
parts. Prints a table; with --json the last line is a JSON object of the figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

# Run as a script, this file's folder comes first on sys.path and its name would shadow the
# ``perception`` package: put the repository root there instead.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402
from scipy import ndimage  # noqa: E402
from tqdm import tqdm  # noqa: E402

from perception.data import LabelledDataset, SimExportDataset, open_dataset  # noqa: E402
from perception.evaluate import (  # noqa: E402
    class_queries,
    confusion_matrix,
    iou_from_confusion,
    predict_frame,
    segments_per_object,
)
from perception.merge import merge_regions, segment_objects  # noqa: E402
from perception.text import embed_vocabulary, load_text_encoder  # noqa: E402
from perception.vlm import Teacher, load_teacher  # noqa: E402
from stack.paths import data_root  # noqa: E402


def gt_objects(ds: LabelledDataset, sample, size_hw: tuple[int, int]) -> np.ndarray:
    """GT object ids at the working size: instances where present, else class components."""
    h, w = size_hw
    sem = np.asarray(Image.fromarray(sample.semantic.astype(np.int32)).resize((w, h), 0))
    inst = None
    if sample.instance is not None:
        inst = np.asarray(Image.fromarray(sample.instance.astype(np.int32)).resize((w, h), 0))
    obj = np.zeros((h, w), np.int64)
    nxt = 1
    for c in np.unique(sem):
        if int(c) in ds.ignore_ids:
            continue
        mask = sem == c
        if inst is not None and (inst[mask] > 0).any():
            for i in np.unique(inst[mask & (inst > 0)]):
                obj[mask & (inst == i)] = nxt
                nxt += 1
            mask = mask & (inst == 0)
        comp, n = ndimage.label(mask)
        obj[comp > 0] = comp[comp > 0] + nxt - 1
        nxt += n
    return obj


OBJECT_CLASSES = (
    "door",
    "window",
    "bench",
    "tree",
    "lamp post",
    "bollard",
    "sign",
    "parking barrier",
    "safety barrier",
)


def _label_class(label: str, names: set[str]) -> str:
    """Class of a query label: its longest suffix that is a class name ("red door" -> door)."""
    words = label.split()
    for k in range(len(words)):
        tail = " ".join(words[k:])
        if tail in names:
            return tail
    return {"person": "pedestrian"}.get(label, label)


def bench_objects(
    model: Teacher, ds: SimExportDataset, limit: int, label: str, min_px: int = 60
) -> dict:
    """Object recognition with the perception process's vocabulary and filters (see top)."""
    from perception.node import DEFAULT_VOCABULARY, NOT_OBJECTS

    enc = load_text_encoder()
    vocab = list(DEFAULT_VOCABULARY)
    emb = embed_vocabulary(enc, vocab)
    names = {c.name for c in ds.classes}
    door_colors = {v.split()[0] for v in vocab if v.endswith(" door")}
    seen: dict[str, int] = {c: 0 for c in OBJECT_CLASSES}
    found: dict[str, int] = {c: 0 for c in OBJECT_CLASSES}
    col_n = col_ok = 0
    count = min(limit, len(ds)) if limit else len(ds)
    for i in tqdm(range(count), file=sys.stderr, desc=f"{label} objects"):
        s = ds[i]
        if s.instance is None:
            continue
        objects, _ = segment_objects(model, s.image, vocab, emb)
        h, w = objects[0].mask.shape
        inst = np.asarray(Image.fromarray(s.instance.astype(np.int32)).resize((w, h), 0))
        pub = [o for o in objects if o.label not in NOT_OBJECTS and o.score >= 0.3]
        for rec in s.objects:
            cls = rec["class"]
            m = inst == int(rec["instance"])
            if cls not in seen or m.sum() < min_px:
                continue
            seen[cls] += 1
            hits = [
                o
                for o in pub
                if _label_class(o.label, names) == cls and (o.mask & m).sum() >= 0.5 * m.sum()
            ]
            if not hits:  # also count an object whose union of same-class pieces covers it
                cover = np.zeros_like(m)
                for o in pub:
                    if _label_class(o.label, names) == cls:
                        cover |= o.mask
                if (cover & m).sum() >= 0.5 * m.sum():
                    hits = [o for o in pub if _label_class(o.label, names) == cls]
            if hits:
                found[cls] += 1
            if cls == "door" and rec.get("color") in door_colors:
                col_n += 1
                best = max(hits, key=lambda o: (o.mask & m).sum()) if hits else None
                col_ok += int(best is not None and best.label == f"{rec['color']} door")
    rec_cls = {c: found[c] / seen[c] for c in OBJECT_CLASSES if seen[c]}
    tot = sum(seen.values())
    return {
        "frames": count,
        "instances": {c: seen[c] for c in OBJECT_CLASSES if seen[c]},
        "recall_per_class": rec_cls,
        "object_recall": sum(found.values()) / tot if tot else float("nan"),
        "object_recall_class_mean": float(np.mean(list(rec_cls.values())))
        if rec_cls
        else float("nan"),
        "door_color_instances": col_n,
        "door_color_accuracy": col_ok / col_n if col_n else float("nan"),
    }


def _print_objects(r: dict, base: dict) -> None:
    print(
        f"objects (node vocabulary, score >= 0.3): {'class':<16}{'instances':>9}"
        f"{'recall':>8}{'untrained':>10}"
    )
    for c, n in r["instances"].items():
        print(
            f"{'':<41}{c:<16}{n:>9}{r['recall_per_class'][c]:>8.3f}"
            f"{base['recall_per_class'][c]:>10.3f}"
        )
    print(
        f"{'object recall, all / class mean':<44}{r['object_recall']:>8.3f} / "
        f"{r['object_recall_class_mean']:.3f}  (untrained {base['object_recall']:.3f} / "
        f"{base['object_recall_class_mean']:.3f})"
    )
    print(
        f"{'door colour correct (doors of a vocab colour)':<44}"
        f"{r['door_color_accuracy']:>8.3f}  ({r['door_color_instances']} doors; untrained "
        f"{base['door_color_accuracy']:.3f})"
    )


def _miou(cm: np.ndarray, ids: list[int]) -> tuple[float, dict[int, float]]:
    iou = iou_from_confusion(cm)
    per = {i: float(iou[i]) for i in ids}
    vals = [v for v in per.values() if np.isfinite(v)]
    return (float(np.mean(vals)) if vals else float("nan")), per


def bench_dataset(
    model: Teacher,
    baseline: Teacher,
    ds: LabelledDataset,
    limit: int,
    label: str,
    trained_words: list[str],
) -> dict:
    """All accuracy figures for one labelled dataset."""
    enc = load_text_encoder()
    n = max(c.id for c in ds.classes) + 1
    vocab = {}
    for words in ("train", "heldout"):
        pairs = class_queries(ds.classes, words, trained_words)
        vocab[words] = (
            np.array([c for c, _ in pairs]),
            embed_vocabulary(enc, [w for _, w in pairs]),
            pairs,
        )
    cms = {k: np.zeros((n, n), np.int64) for k in ("raw", "merged", "heldout", "baseline")}
    fs = np.zeros((2, 2), np.int64)
    seg_raw, seg_merged = [], []
    free = list(ds.free_space_ids)
    count = min(limit, len(ds)) if limit else len(ds)
    for i in tqdm(range(count), file=sys.stderr, desc=label):
        s = ds[i]
        keep = ~np.isin(s.semantic, ds.ignore_ids)
        q_cls, q_emb, _ = vocab["train"]
        p = predict_frame(model, s.image, q_emb, q_cls)
        cms["raw"] += confusion_matrix(p.class_map, s.semantic, n, ds.ignore_ids)
        cms["merged"] += confusion_matrix(p.merged_class_map, s.semantic, n, ds.ignore_ids)
        fs += confusion_matrix(
            np.isin(p.class_map, free)[keep].astype(np.int64),
            np.isin(s.semantic, free)[keep].astype(np.int64),
            2,
        )
        obj = gt_objects(ds, s, p.regions.labels.shape)
        seg_raw.append(segments_per_object(p.regions.labels, obj))
        seg_merged.append(segments_per_object(p.object_map, obj))
        hq_cls, hq_emb, _ = vocab["heldout"]
        if len(hq_cls):
            ph = predict_frame(model, s.image, hq_emb, hq_cls, labels=p.regions.labels)
            cms["heldout"] += confusion_matrix(ph.class_map, s.semantic, n, ds.ignore_ids)
        pb = predict_frame(baseline, s.image, q_emb, q_cls, labels=p.regions.labels)
        cms["baseline"] += confusion_matrix(pb.class_map, s.semantic, n, ds.ignore_ids)
    ids = [c.id for c in ds.eval_classes]
    held_ids = sorted(set(vocab["heldout"][0].tolist()))
    names = {c.id: c.name for c in ds.classes}
    out: dict = {"frames": count}
    for k in ("raw", "merged", "baseline"):
        m, per = _miou(cms[k], ids)
        out[f"miou_{k}"] = m
        if k == "raw":
            out["iou_per_class"] = {names[i]: per[i] for i in ids}
    m, per = _miou(cms["heldout"], held_ids)
    out["miou_zero_shot"] = m
    out["iou_zero_shot_per_class"] = {names[i]: per[i] for i in held_ids}
    out["train_words"] = {names[c]: w for c, w in vocab["train"][2]}
    held: dict[str, list[str]] = {}
    for c, w in vocab["heldout"][2]:
        held.setdefault(names[c], []).append(w)
    out["heldout_words"] = {k: ", ".join(v) for k, v in held.items()}
    out["free_space_iou"] = float(iou_from_confusion(fs)[1])
    out["segments_per_object_raw"] = float(np.nanmean(seg_raw))
    out["segments_per_object_merged"] = float(np.nanmean(seg_merged))
    return out


def bench_latency(model: Teacher, ds: LabelledDataset, frames: int) -> dict:
    """ms per 640x480 frame: the whole teacher and its parts (proposals, network, merging)."""
    enc = load_text_encoder()
    pairs = class_queries(ds.classes, "train")
    q_emb = embed_vocabulary(enc, [w for _, w in pairs])
    names = [w for _, w in pairs]
    t_all, t_prop, t_net, t_merge = [], [], [], []
    for i in tqdm(range(min(frames, len(ds))), file=sys.stderr, desc="latency"):
        img = np.asarray(Image.fromarray(ds[i].image).resize((640, 480), Image.BILINEAR))
        t0 = time.perf_counter()
        pred = model.predict_regions(img, q_emb)
        merge_regions(pred.labels, pred.logits, pred.embeddings, names)
        t1 = time.perf_counter()
        small = np.asarray(Image.fromarray(img).resize(pred.labels.shape[::-1], Image.BILINEAR))
        t2 = time.perf_counter()
        model.proposer.propose(small)
        t3 = time.perf_counter()
        model.predict_regions(img, q_emb, pred.labels)
        t4 = time.perf_counter()
        merge_regions(pred.labels, pred.logits, pred.embeddings, names)
        t5 = time.perf_counter()
        if i == 0:
            continue  # warm-up
        t_all.append(t1 - t0)
        t_prop.append(t3 - t2)
        t_net.append(t4 - t3)
        t_merge.append(t5 - t4)

    def ms(x: list[float], q: float) -> float:
        return float(np.percentile(np.array(x) * 1e3, q))

    return {
        "frames": len(t_all),
        "threads": torch.get_num_threads(),
        "teacher_frame_ms_p50": ms(t_all, 50),
        "teacher_frame_ms_p99": ms(t_all, 99),
        "proposals_ms_p50": ms(t_prop, 50),
        "network_ms_p50": ms(t_net, 50),
        "merge_ms_p50": ms(t_merge, 50),
        "teacher_hz_p50": 1e3 / ms(t_all, 50),
    }


def _print_dataset(label: str, r: dict) -> None:
    print(f"\n== {label} ({r['frames']} frames) ==")
    print(f"{'class':<14}{'train word':<14}{'IoU':>7}  {'held-out word':<16}{'zero-shot IoU':>13}")
    for name, v in r["iou_per_class"].items():
        hw = r["heldout_words"].get(name, "-")
        hv = r["iou_zero_shot_per_class"].get(name, float("nan"))
        print(f"{name:<14}{r['train_words'][name]:<14}{v:>7.3f}  {hw:<16}{hv:>13.3f}")
    print(f"{'mIoU, trained words, raw regions':<44}{r['miou_raw']:>8.3f}")
    print(f"{'mIoU, trained words, merged objects':<44}{r['miou_merged']:>8.3f}")
    print(f"{'mIoU, held-out words (zero-shot)':<44}{r['miou_zero_shot']:>8.3f}")
    print(f"{'mIoU, baseline: untrained teacher':<44}{r['miou_baseline']:>8.3f}")
    print(f"{'free-space IoU (trained words)':<44}{r['free_space_iou']:>8.3f}")
    raw, mer = r["segments_per_object_raw"], r["segments_per_object_merged"]
    print(
        f"{'segments per GT object: raw / merged':<44}{raw:>8.2f} / {mer:.2f}"
        f"  ({raw / mer:.2f}x fewer)"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--model", default="teacher", help="name in data/models/ or a path")
    p.add_argument("--camvid", type=Path, default=None, help="CamVid val folder")
    p.add_argument("--sim", type=Path, action="append", default=[], help="held-out sim export")
    p.add_argument("--frames", type=int, default=0, help="frames per dataset (0 = all)")
    p.add_argument("--latency-frames", type=int, default=21)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model, meta = load_teacher(args.model)
    torch.manual_seed(0)
    baseline = Teacher(model.cfg).eval()
    trained = [w for ws in meta.get("train_words", []) for w in ws]
    results: dict = {"model": str(args.model), "train_time_s": meta.get("train_time_s")}
    camvid = args.camvid or data_root() / "camvid" / "val"
    print(f"teacher: {args.model}  trained on {meta.get('data')}  ({meta.get('train_time_s')} s)")
    if camvid.exists():
        ds = open_dataset(camvid)
        results["camvid_val"] = bench_dataset(
            model, baseline, ds, args.frames, "camvid val", trained
        )
        _print_dataset("CamVid val", results["camvid_val"])
        results["latency"] = bench_latency(model, ds, args.latency_frames)
    else:
        print(f"CamVid not found at {camvid}: skipped")
    for sim in args.sim:
        ds = open_dataset(sim)
        if not isinstance(ds, SimExportDataset):
            print(f"{sim}: not a simulator export, skipped")
            continue
        results[f"sim_{sim.name}"] = bench_dataset(
            model, baseline, ds, args.frames, sim.name, trained
        )
        _print_dataset(f"simulator world {sim.name}", results[f"sim_{sim.name}"])
        obj = bench_objects(model, ds, args.frames, sim.name)
        obj_base = bench_objects(baseline, ds, args.frames, f"{sim.name} untrained")
        results[f"sim_{sim.name}"]["objects"] = obj
        results[f"sim_{sim.name}"]["objects_untrained"] = obj_base
        _print_objects(obj, obj_base)
    if not args.sim:
        print("\nno held-out simulator export given (--sim DIR): sim rows not measured")
    if "latency" in results:
        lat = results["latency"]
        print(
            f"\n== latency per 640x480 frame, {lat['threads']} thread(s), {lat['frames']} frames =="
        )
        print(
            f"{'teacher total p50 / p99 [ms]':<36}{lat['teacher_frame_ms_p50']:>8.1f} / "
            f"{lat['teacher_frame_ms_p99']:.1f}  ({lat['teacher_hz_p50']:.1f} Hz)"
        )
        print(f"{'  proposals (felzenszwalb) p50 [ms]':<36}{lat['proposals_ms_p50']:>8.1f}")
        print(f"{'  network p50 [ms]':<36}{lat['network_ms_p50']:>8.1f}")
        print(f"{'  merging p50 [ms]':<36}{lat['merge_ms_p50']:>8.1f}")
    if args.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
