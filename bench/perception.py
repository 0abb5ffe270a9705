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
  doors whose colour is in the vocabulary, the fraction labelled with the right colour;
- the demo frame check (``--demo``): the first camera frame of ``demo_red_door`` (campus seed 7,
  never trained on), whether a published door / red door object covers the red door;
- the navigation targets (``--targets``): the first camera frame of each named scenario (crowd
  left out), what the published objects over each goal's target instance are labelled.
Several ``--model`` options measure each model on the same frames in one run and end with a
side-by-side summary.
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
from stack.drivers.sim.first_frames import first_frames  # noqa: E402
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


def _published(model: Teacher, rgb: np.ndarray, vocab: list[str], emb: np.ndarray):
    """The objects the perception process would publish for this frame, and the scale."""
    from perception.node import NOT_OBJECTS, PerceptionNodeConfig

    cfg = PerceptionNodeConfig()
    objects, scale = segment_objects(model, rgb, vocab, emb)
    out = []
    for o in objects:
        x0, y0, x1, y1 = o.bbox_xyxy
        area = (x1 - x0) * (y1 - y0) / scale**2
        if (
            o.label not in NOT_OBJECTS
            and o.score >= cfg.min_object_score
            and area >= cfg.min_object_area_px
        ):
            out.append(o)
    return out, objects, scale


def _at_work_size(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    h, w = shape
    return np.asarray(Image.fromarray(mask.astype(np.uint8)).resize((w, h), Image.NEAREST)) > 0


def bench_demo(model: Teacher, frame: dict) -> dict:
    """Demo frame check: the published door / red door object over the demo's red door."""
    from perception.node import DEFAULT_VOCABULARY
    from stack.drivers.sim.classes import class_id

    vocab = list(DEFAULT_VOCABULARY)
    emb = embed_vocabulary(load_text_encoder(), vocab)
    pub, objects, _ = _published(model, frame["rgb"], vocab, emb)
    gt = _at_work_size(frame["semantic"] == class_id("door"), objects[0].mask.shape)
    doors = [o for o in pub if o.label in ("door", "red door")]
    res = {"door_found": bool(doors), "label": "", "score": 0.0, "cover": 0.0, "precision": 0.0}
    if doors:
        best = max(doors, key=lambda o: (o.mask & gt).sum())
        inter = float((best.mask & gt).sum())
        res.update(
            label=best.label,
            score=float(best.score),
            cover=inter / max(float(gt.sum()), 1.0),
            precision=inter / max(float(best.mask.sum()), 1.0),
        )
    res["passed"] = bool(doors) and res["cover"] >= 0.6 and res["precision"] >= 0.6
    return res


def bench_targets(model: Teacher, frames: dict[str, dict]) -> list[dict]:
    """Per goal of each scenario: the published objects over the target, best cover first."""
    from perception.node import DEFAULT_VOCABULARY

    vocab = list(DEFAULT_VOCABULARY)
    emb = embed_vocabulary(load_text_encoder(), vocab)
    names = {c.name for c in open_dataset_classes()}
    rows = []
    for scen, fr in frames.items():
        pub, objects, _ = _published(model, fr["rgb"], vocab, emb)
        for tid, text, cls in zip(fr["goals"], fr["goal_texts"], fr["classes"], strict=True):
            if tid < 0:
                continue
            m = _at_work_size(fr["instance"] == tid, objects[0].mask.shape)
            hits = sorted(
                ((float((o.mask & m).sum()) / max(float(m.sum()), 1.0), o) for o in pub),
                key=lambda t: -t[0],
            )
            hits = [(c, o) for c, o in hits if c > 0.05][:3]
            right = [(c, o) for c, o in hits if _label_class(o.label, names) == str(cls)]
            rows.append(
                {
                    "scenario": scen,
                    "goal": str(text),
                    "target_class": str(cls),
                    "target_px": int(m.sum()),
                    "labels": [f"{o.label} {o.score:.2f} ({c:.0%})" for c, o in hits],
                    "right_class_cover": max((c for c, _ in right), default=0.0),
                }
            )
    return rows


def open_dataset_classes():
    """The simulator's class table (names of every object class)."""
    from stack.drivers.sim.classes import CLASSES

    return CLASSES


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


def bench_model(args: argparse.Namespace, name: str, frames: dict) -> dict:
    """Every figure of one model; prints its tables."""
    model, meta = load_teacher(name)
    torch.manual_seed(0)
    baseline = Teacher(model.cfg).eval()
    trained = [w for ws in meta.get("train_words", []) for w in ws]
    results: dict = {"model": str(name), "train_time_s": meta.get("train_time_s")}
    camvid = args.camvid or data_root() / "camvid" / "val"
    print(f"\n######## teacher: {name}  trained on {meta.get('data')}")
    print(f"({meta.get('train_time_s')} s, {meta.get('steps')} steps)")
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
    if "demo_red_door" in frames:
        d = results["demo"] = bench_demo(model, frames["demo_red_door"])
        print(
            f"\ndemo frame (demo_red_door): door found {d['door_found']}, label {d['label']!r} "
            f"score {d['score']:.2f}, covers {d['cover']:.0%} of the door at "
            f"{d['precision']:.0%} precision -> {'PASS' if d['passed'] else 'FAIL'}"
        )
    targets = {k: v for k, v in frames.items() if k in args.targets}
    if targets:
        rows = results["targets"] = bench_targets(model, targets)
        print("\nnavigation targets, first camera frame (no crowd): published objects over each")
        for r in rows:
            print(
                f"  {r['scenario']:<20}{r['goal']!r:<30}{r['target_class']:<16}"
                f"{r['target_px']:>5} px  {'; '.join(r['labels']) or '-'}"
            )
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
    return results


def _summary(all_results: list[dict]) -> None:
    """Side-by-side figures of several models measured in this run."""
    names = [r["model"] for r in all_results]
    width = max(12, *(len(n) + 2 for n in names))
    print("\n######## summary (same code, same frames, this run)")
    print(f"{'figure':<52}" + "".join(f"{n:>{width}}" for n in names))

    def row(label: str, get) -> None:
        vals = []
        for r in all_results:
            try:
                v = get(r)
            except (KeyError, TypeError):
                v = float("nan")
            vals.append(v)
        print(f"{label:<52}" + "".join(f"{v:>{width}.3f}" for v in vals))

    row("CamVid val mIoU trained words", lambda r: r["camvid_val"]["miou_raw"])
    row("CamVid val mIoU zero-shot words", lambda r: r["camvid_val"]["miou_zero_shot"])
    row("CamVid val free-space IoU", lambda r: r["camvid_val"]["free_space_iou"])
    sims = [k for k in all_results[0] if k.startswith("sim_")]
    for k in sims:
        w = k[4:]
        row(f"{w}: mIoU trained words", lambda r, k=k: r[k]["miou_raw"])
        row(f"{w}: free-space IoU", lambda r, k=k: r[k]["free_space_iou"])
        row(f"{w}: object recall all", lambda r, k=k: r[k]["objects"]["object_recall"])
        row(
            f"{w}: object recall class mean",
            lambda r, k=k: r[k]["objects"]["object_recall_class_mean"],
        )
        for c in all_results[0][k]["objects"]["recall_per_class"]:
            row(
                f"{w}:   recall {c}",
                lambda r, k=k, c=c: r[k]["objects"]["recall_per_class"][c],
            )
        row(f"{w}: door colour correct", lambda r, k=k: r[k]["objects"]["door_color_accuracy"])
    if "demo" in all_results[0]:
        row("demo frame: door cover", lambda r: r["demo"]["cover"])
        row("demo frame: door precision", lambda r: r["demo"]["precision"])
        row("demo frame: passed (1/0)", lambda r: float(r["demo"]["passed"]))
    if "targets" in all_results[0]:
        for i, t in enumerate(all_results[0]["targets"]):
            row(
                f"target {t['scenario']}: {t['target_class']} cover",
                lambda r, i=i: r["targets"][i]["right_class_cover"],
            )
    if "latency" in all_results[0]:
        row("latency p50 [ms]", lambda r: r["latency"]["teacher_frame_ms_p50"])
        row("latency p99 [ms]", lambda r: r["latency"]["teacher_frame_ms_p99"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument(
        "--model",
        action="append",
        default=[],
        help="name in data/models/ or a path (repeatable; default: teacher)",
    )
    p.add_argument("--camvid", type=Path, default=None, help="CamVid val folder")
    p.add_argument("--sim", type=Path, action="append", default=[], help="held-out sim export")
    p.add_argument("--frames", type=int, default=0, help="frames per dataset (0 = all)")
    p.add_argument(
        "--latency-frames",
        type=int,
        default=21,
        help="frames timed, the first of them a warm-up that is not counted (at least 2)",
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--demo", action="store_true", help="check the demo frame's red door")
    p.add_argument(
        "--targets",
        nargs="*",
        default=[],
        help="scenarios whose goal targets are checked on their first camera frame",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.latency_frames < 2:
        p.error(f"--latency-frames must be at least 2 (one warm-up), got {args.latency_frames}")
    torch.set_num_threads(args.threads)
    models = args.model or ["teacher"]
    scen = (["demo_red_door"] if args.demo else []) + list(args.targets)
    frames: dict = {}
    if scen:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            frames = first_frames(list(dict.fromkeys(scen)), Path(tmp))
    all_results = [bench_model(args, m, frames) for m in models]
    if len(all_results) > 1:
        _summary(all_results)
    if args.json:
        out = all_results[0] if len(all_results) == 1 else {"models": all_results}
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
