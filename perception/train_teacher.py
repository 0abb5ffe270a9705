"""``curbside perception train-teacher``: train the open-vocabulary teacher on image-caption data.

Reads any mix of CamVid-layout folders (captions derived from labels), simulator exports
(captions from ground truth) and generic image-caption folders (weak, caption-only pretraining
at the paper's scale). Labelled data gives grounded captions: each class word's top-K
candidates are the proposals of that class, plus focal/box targets; caption-only data gives
one caption per image whose top-K regions are found by similarity alone.

Progress bars (stderr), a checkpoint every epoch and when the time budget ends, ``--resume``,
determinism from ``--seed``. Under ``torchrun`` (``WORLD_SIZE`` set) it initialises the process
group and trains with DistributedDataParallel; rank 0 writes the files.
"""

from __future__ import annotations

import argparse
import logging
import os
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image
from scipy import ndimage

from perception.data import CaptionFolderDataset, LabelledDataset, open_dataset
from perception.regions import OverSegmentationProposer, ProposalConfig, region_majority
from perception.text import PROMPT_TEMPLATES, embed_vocabulary, load_text_encoder
from perception.vlm import Teacher, TeacherConfig, pretrain_loss, save_teacher

__all__ = [
    "ATTRIBUTE_CLASSES",
    "GlobalVocab",
    "attribute_words",
    "build_vocab",
    "main",
    "prepare_item",
]

log = logging.getLogger("perception.train_teacher")

# Object classes whose colour is trained into attribute words ("red door", "green bench").
ATTRIBUTE_CLASSES: tuple[str, ...] = (
    "door",
    "window",
    "bench",
    "sign",
    "bollard",
    "lamp post",
    "parking barrier",
    "safety barrier",
)


@dataclass
class GlobalVocab:
    """Class names shared by all labelled training sets, with their caption words."""

    names: list[str]  # canonical names, index = training class id
    train_words: list[tuple[str, ...]]  # words allowed in captions per class
    heldout_words: list[tuple[str, ...]]


def build_vocab(datasets: list[Any]) -> tuple[GlobalVocab, list[dict[int, int]]]:
    """Union of the labelled datasets' classes by name; per-dataset id -> global index maps."""
    names: list[str] = []
    train: list[tuple[str, ...]] = []
    held: list[tuple[str, ...]] = []
    maps: list[dict[int, int]] = []
    keys: list[str] = []  # classes are the same class when their first caption word is
    for ds in datasets:
        m: dict[int, int] = {}
        for c in getattr(ds, "classes", ()):
            if c.ignore or not c.train_names:
                continue
            key = c.train_names[0]
            if key not in keys:
                keys.append(key)
                names.append(c.name)
                train.append(tuple(c.train_names))
                held.append(tuple(c.heldout_names))
            else:
                k = keys.index(key)
                train[k] = tuple(dict.fromkeys(train[k] + tuple(c.train_names)))
                held[k] = tuple(dict.fromkeys(held[k] + tuple(c.heldout_names)))
            m[c.id] = keys.index(key)
        maps.append(m)
    # a word trained for any class is never a held-out word
    seen = {w for words in train for w in words}
    held = [tuple(w for w in h if w not in seen) for h in held]
    return GlobalVocab(names, train, held), maps


def attribute_words(
    datasets: list[Any], vocab: GlobalVocab
) -> tuple[list[str], list[tuple[int, int]]]:
    """Colours and (global class, colour index) pairs of the exports' ``ATTRIBUTE_CLASSES``.

    Only datasets that record instance colours (simulator exports) contribute; each pair
    becomes an attribute word "<colour> <class word>" during training.
    """
    found: set[tuple[str, str]] = set()
    for ds in datasets:
        if hasattr(ds, "object_colors"):
            found |= {(c, col) for c, col in ds.object_colors() if c in ATTRIBUTE_CLASSES}
    colors = sorted({col for _, col in found})
    pairs = sorted(
        (vocab.names.index(c), colors.index(col)) for c, col in found if c in vocab.names
    )
    return colors, pairs


@dataclass
class Item:
    image: np.ndarray  # (h, w, 3) uint8
    labels: np.ndarray  # (h, w) int64 partition
    region_class: np.ndarray | None  # (R,) global class or -1
    boxes: np.ndarray | None  # (R, 4) normalised xyxy
    box_valid: np.ndarray | None  # (R,) bool
    caption: str | None  # caption-only data
    region_attr: np.ndarray | None = None  # (R,) colour index or -1; None = no colours known


def prepare_item(
    sample: Any,
    size_hw: tuple[int, int],
    proposer: OverSegmentationProposer,
    id_map: dict[int, int] | None,
    min_purity: float = 0.6,
    colors: list[str] | None = None,
) -> Item:
    """Resize a ``Sample``, over-segment it and derive region targets from its labels.

    With ``colors`` and a sample whose ``objects`` record instance colours, each region also
    gets the colour index of its majority instance (``region_attr``, -1 where unknown).
    """
    h, w = size_hw
    img = np.array(Image.fromarray(sample.image).resize((w, h), Image.BILINEAR))
    labels = proposer.propose(img)
    n = int(labels.max()) + 1
    if sample.semantic is None or id_map is None:
        return Item(img, labels, None, None, None, sample.captions[0] if sample.captions else "")
    sem = np.asarray(Image.fromarray(sample.semantic.astype(np.int32)).resize((w, h), 0))
    lut = np.full(int(max(sem.max(), max(id_map, default=0))) + 1, -1, dtype=np.int64)
    for k, v in id_map.items():
        lut[k] = v
    gsem = lut[sem]
    maj, purity = region_majority(labels, gsem + 1, n)
    region_class = np.where(purity >= min_purity, maj - 1, -1)
    # GT objects: instances where present, else connected components of each class
    obj = np.zeros((h, w), dtype=np.int64)
    nxt = 1
    inst = None
    if sample.instance is not None:
        inst = np.asarray(Image.fromarray(sample.instance.astype(np.int32)).resize((w, h), 0))
    for cls in np.unique(gsem[gsem >= 0]):
        mask = gsem == cls
        if inst is not None and (inst[mask] > 0).any():
            comp = np.where(mask & (inst > 0), inst, 0)
            comp = np.unique(comp, return_inverse=True)[1].reshape(h, w)
            rest, k = ndimage.label(mask & (inst == 0))
            comp = np.where(rest > 0, rest + comp.max(), comp)
        else:
            comp, k = ndimage.label(mask)
        obj[comp > 0] = comp[comp > 0] + nxt - 1
        nxt = int(obj.max()) + 1
    omaj, _ = region_majority(labels, obj, n, nxt)
    boxes = np.zeros((nxt, 4), dtype=np.float32)
    for o in range(1, nxt):
        ys, xs = np.nonzero(obj == o)
        if len(xs):
            boxes[o] = (xs.min() / w, ys.min() / h, (xs.max() + 1) / w, (ys.max() + 1) / h)
    rb = boxes[omaj]
    region_attr = None
    if colors is not None and inst is not None and sample.objects:
        col_of = {int(o["instance"]): str(o.get("color", "")) for o in sample.objects}
        lut_c = np.full(int(inst.max()) + 1, -1, dtype=np.int64)
        for iid, col in col_of.items():
            if iid < len(lut_c) and col in colors:
                lut_c[iid] = colors.index(col)
        imaj, ipur = region_majority(labels, inst, n, int(inst.max()) + 1)
        region_attr = np.where((ipur >= min_purity) & (region_class >= 0), lut_c[imaj], -1)
    return Item(img, labels, region_class, rb, (omaj > 0) & (region_class >= 0), None, region_attr)


def _flip(item: Item) -> Item:
    boxes = None
    if item.boxes is not None:
        boxes = item.boxes.copy()
        boxes[:, 0], boxes[:, 2] = 1 - item.boxes[:, 2], 1 - item.boxes[:, 0]
    return Item(
        item.image[:, ::-1].copy(),
        item.labels[:, ::-1].copy(),
        item.region_class,
        boxes,
        item.box_valid,
        item.caption,
        item.region_attr,
    )


def _collate(items: list[Item]) -> dict[str, torch.Tensor | list[str] | None]:
    r = max(int(it.labels.max()) + 1 for it in items)
    images = torch.stack(
        [torch.from_numpy(np.ascontiguousarray(it.image)).permute(2, 0, 1) for it in items]
    )
    out: dict[str, Any] = {
        "images": images.float() / 255,
        "labels": torch.stack([torch.from_numpy(it.labels) for it in items]),
        "n_regions": r,
        "captions": [it.caption for it in items],
    }
    if items[0].region_class is not None:
        rc = torch.full((len(items), r), -1, dtype=torch.long)
        ra = torch.full((len(items), r), -1, dtype=torch.long)
        bx = torch.zeros(len(items), r, 4)
        bv = torch.zeros(len(items), r, dtype=torch.bool)
        has_attr = torch.zeros(len(items), dtype=torch.bool)
        for i, it in enumerate(items):
            n = len(it.region_class)
            rc[i, :n] = torch.from_numpy(it.region_class)
            bx[i, :n] = torch.from_numpy(it.boxes)
            bv[i, :n] = torch.from_numpy(it.box_valid)
            if it.region_attr is not None:
                ra[i, :n] = torch.from_numpy(it.region_attr)
                has_attr[i] = True
        out.update(region_class=rc, boxes=bx, box_valid=bv, region_attr=ra, has_attr=has_attr)
    return out


def _parse(argv: list[str] | None) -> argparse.Namespace:
    from stack.paths import data_root

    p = argparse.ArgumentParser(prog="curbside perception train-teacher", description=__doc__)
    p.add_argument("--data", action="append", type=Path, help="dataset folder (repeatable)")
    p.add_argument("--out", type=Path, default=Path("runs/teacher"), help="output folder")
    p.add_argument("--export", type=Path, help="also write the final model here")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--max-minutes", type=float, default=0.0, help="time budget (0 = none)")
    p.add_argument("--max-steps", type=int, default=0, help="stop after this many steps")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = default)")
    p.add_argument("--work-height", type=int, default=180)
    p.add_argument("--work-width", type=int, default=240)
    p.add_argument("--clip-checkpoint", type=str, help="CLIP checkpoint: use its image tower")
    p.add_argument("--clip-model", type=str, default="ViT-B-32")
    p.add_argument("--embed-dim", type=int, default=128)
    p.add_argument("--resume", type=str, help="checkpoint path, or 'auto' for OUT/last.pt")
    p.add_argument("--init", type=str, help="start from this saved teacher's weights")
    p.add_argument(
        "--attribute-words",
        type=int,
        default=16,
        help="colour words ('red door') per step, from the exports' object colours (0 = none)",
    )
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if not args.data:
        args.data = [data_root() / "camvid" / "train"]
    return args


def _batches(
    pools: dict[str, list[tuple[int, int]]], batch: int, rng: random.Random
) -> list[tuple[str, list[tuple[int, int]]]]:
    out = []
    for kind, pool in pools.items():
        pool = pool[:]
        rng.shuffle(pool)
        out += [(kind, pool[i : i + batch]) for i in range(0, len(pool) - batch + 1, batch)]
        if len(pool) % batch and len(pool) < batch:
            out.append((kind, pool))
    rng.shuffle(out)
    return out


def main(argv: list[str] | None = None) -> int:
    """Train the teacher; returns 0 on success (a CLI exit status)."""
    args = _parse(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    distributed = "WORLD_SIZE" in os.environ
    rank, world = 0, 1
    device = torch.device("cpu")
    if distributed:
        import torch.distributed as dist

        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
        rank, world = dist.get_rank(), dist.get_world_size()
        if torch.cuda.is_available():
            local = int(os.environ.get("LOCAL_RANK", 0))
            torch.cuda.set_device(local)
            device = torch.device("cuda", local)
    elif torch.cuda.is_available():
        device = torch.device("cuda")
    if args.threads:
        torch.set_num_threads(args.threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.use_deterministic_algorithms(True, warn_only=True)

    try:
        datasets = [open_dataset(d) for d in args.data]
    except (FileNotFoundError, ValueError) as exc:
        print(f"train-teacher: {exc}", file=sys.stderr)
        return 2
    labelled = [d for d in datasets if isinstance(d, LabelledDataset)]
    vocab, maps = build_vocab(labelled)
    id_maps = [
        maps[labelled.index(d)] if isinstance(d, LabelledDataset) else None for d in datasets
    ]
    encoder = load_text_encoder()
    # text embeddings of every (class, caption word, template), and the template-averaged class
    word_emb = [
        torch.from_numpy(encoder.encode([t.format(w) for w in words for t in PROMPT_TEMPLATES]))
        for words in vocab.train_words
    ]
    vocab_emb = (
        torch.from_numpy(embed_vocabulary(encoder, [w[0] for w in vocab.train_words])).to(device)
        if vocab.names
        else None
    )
    colors, attr_pairs = attribute_words(labelled, vocab) if args.attribute_words else ([], [])
    attr_emb = [
        torch.from_numpy(
            encoder.encode(
                [
                    t.format(f"{colors[a]} {w}")
                    for w in vocab.train_words[c]
                    for t in PROMPT_TEMPLATES
                ]
            )
        )
        for c, a in attr_pairs
    ]

    cfg = TeacherConfig(
        backbone="clip" if args.clip_checkpoint else "cnn",
        clip_checkpoint_path=args.clip_checkpoint,
        clip_model_name=args.clip_model,
        embed_dim=args.embed_dim,
        text_dim=encoder.dim,
        work_width_px=args.work_width,
    )
    model = Teacher(cfg)
    if args.init:
        from perception.vlm import load_teacher

        init, _ = load_teacher(args.init)
        if init.cfg != cfg:
            print(f"train-teacher: {args.init}: config differs from this run's", file=sys.stderr)
            return 2
        model.load_state_dict(init.state_dict())
        log.info("initialised from %s", args.init)
    model = model.to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)
    out_dir: Path = args.out
    if rank == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
    start_epoch, step, elapsed_prev = 0, 0, 0.0
    resume = out_dir / "last.pt" if args.resume == "auto" else args.resume
    if resume and Path(resume).exists():
        ck = torch.load(str(resume), map_location="cpu", weights_only=False)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        start_epoch, step, elapsed_prev = ck["epoch"], ck["step"], ck.get("elapsed_s", 0.0)
        torch.set_rng_state(ck["torch_rng"])
        log.info("resumed from %s at epoch %d step %d", resume, start_epoch, step)
    elif args.resume and args.resume != "auto":
        print(f"train-teacher: {resume}: no such checkpoint", file=sys.stderr)
        return 2
    net: torch.nn.Module = model
    if distributed:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(
            model,
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=True,
        )

    proposer = OverSegmentationProposer(ProposalConfig())
    size = (args.work_height, args.work_width)
    cache: dict[tuple[int, int], Item] = {}
    pools: dict[str, list[tuple[int, int]]] = {"labelled": [], "captions": []}
    for di, ds in enumerate(datasets):
        kind = "captions" if isinstance(ds, CaptionFolderDataset) else "labelled"
        pools[kind] += [(di, i) for i in range(len(ds))]
    pools = {k: v for k, v in pools.items() if v}
    total_epochs = args.epochs
    t0 = time.monotonic()
    n_cls = len(vocab.names)
    log.info(
        "training on %s: %d labelled + %d caption images, %d classes, %d colour words, world %d",
        ", ".join(str(d) for d in args.data),
        len(pools.get("labelled", [])),
        len(pools.get("captions", [])),
        n_cls,
        len(attr_pairs),
        world,
    )
    from tqdm import tqdm

    stop = False
    history: list[dict[str, float]] = []
    epoch = start_epoch
    for epoch in range(start_epoch, total_epochs):
        rng = random.Random(args.seed * 1000 + epoch)
        batches = _batches(pools, args.batch_size, rng)
        # every rank must run the same number of steps (DDP all-reduces each one)
        batches = batches[: len(batches) // world * world][rank::world]
        bar = tqdm(
            batches,
            desc=f"epoch {epoch + 1}/{total_epochs}",
            file=sys.stderr,
            disable=args.no_progress or rank != 0,
            leave=False,
        )
        sums: dict[str, float] = {}
        n_steps = 0
        for kind, idxs in bar:
            items = []
            for di, i in idxs:
                it = cache.get((di, i))
                if it is None:
                    it = prepare_item(
                        datasets[di][i], size, proposer, id_maps[di], colors=colors or None
                    )
                    cache[(di, i)] = it
                items.append(_flip(it) if rng.random() < 0.5 else it)
            batch = _collate(items)
            images = batch["images"].to(device)
            labels = batch["labels"].to(device)
            b = images.shape[0]
            if kind == "labelled":
                pick = [
                    e[rng.randrange(len(e))] for e in word_emb
                ]  # one random caption word + template per class
                w_class = list(range(n_cls))
                w_attr = [-1] * n_cls
                if attr_pairs and bool(batch["has_attr"].any()):
                    # the colour words of the batch's objects, then random others up to the cap
                    rc_, ra_ = batch["region_class"], batch["region_attr"]
                    known = ra_ >= 0
                    seen = set(zip(rc_[known].tolist(), ra_[known].tolist(), strict=True))
                    present = [k for k, pa in enumerate(attr_pairs) if pa in seen]
                    rng.shuffle(present)
                    rest = [k for k in range(len(attr_pairs)) if k not in present]
                    rng.shuffle(rest)
                    chosen = (present + rest)[: args.attribute_words]
                    for k in chosen:
                        e = attr_emb[k]
                        pick.append(e[rng.randrange(len(e))])
                        w_class.append(attr_pairs[k][0])
                        w_attr.append(attr_pairs[k][1])
                n_w = len(w_class)
                text = torch.stack(pick).to(device)
                text_valid = torch.ones(b, n_w, dtype=torch.bool, device=device)
                # colour words only for images whose object colours are known
                text_valid[:, n_cls:] = batch["has_attr"].to(device)[:, None]
                text_class = torch.tensor(w_class, device=device)[None].expand(b, -1)
                text_attr = torch.tensor(w_attr, device=device)[None].expand(b, -1)
                out = net(images, labels, text, text_valid, batch["n_regions"])
                terms = pretrain_loss(
                    out,
                    cfg,
                    text_valid,
                    batch["region_class"].to(device),
                    text_class,
                    batch["boxes"].to(device),
                    batch["box_valid"].to(device),
                    None,
                    vocab_emb,
                    batch["region_attr"].to(device),
                    text_attr,
                )
            else:
                text = torch.from_numpy(encoder.encode(batch["captions"])).to(device)
                text_valid = torch.ones(b, b, dtype=torch.bool, device=device)
                cand = torch.eye(b, dtype=torch.bool, device=device)[:, None, :]
                cand = cand.expand(b, batch["n_regions"], b)
                out = net(images, labels, text, text_valid, batch["n_regions"])
                terms = pretrain_loss(out, cfg, text_valid, candidates=cand)
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            torch.nn.utils.clip_grad_norm_(params, 5.0)
            opt.step()
            step += 1
            n_steps += 1
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            bar.set_postfix(loss=f"{float(terms['total'].detach()):.3f}")
            if args.max_steps and step >= args.max_steps:
                stop = True
            if args.max_minutes and (time.monotonic() - t0) / 60 >= args.max_minutes:
                stop = True
            if stop:
                break
        n = max(1, n_steps)
        history.append({k: v / n for k, v in sums.items()})
        if rank == 0:
            log.info(
                "epoch %d: %s",
                epoch + 1,
                " ".join(f"{k}={v:.3f}" for k, v in history[-1].items()),
            )
            torch.save(
                {
                    "model": model.state_dict(),
                    "optimizer": opt.state_dict(),
                    "epoch": epoch + 1,
                    "step": step,
                    "torch_rng": torch.get_rng_state(),
                    "elapsed_s": elapsed_prev + time.monotonic() - t0,
                },
                out_dir / "last.pt",
            )
        if stop:
            break
    elapsed = elapsed_prev + time.monotonic() - t0
    if rank == 0:
        meta = {
            "vocab": vocab.names,
            "train_words": [list(w) for w in vocab.train_words],
            "heldout_words": [list(w) for w in vocab.heldout_words],
            "attribute_words": [f"{colors[a]} {vocab.train_words[c][0]}" for c, a in attr_pairs],
            "init": args.init,
            "data": [str(d) for d in args.data],
            "epochs_done": epoch + 1,
            "steps": step,
            "batch_size": args.batch_size,
            "lr": args.lr,
            "seed": args.seed,
            "work_size_hw": list(size),
            "train_time_s": round(elapsed, 1),
            "world_size": world,
            "last_epoch_losses": history[-1] if history else {},
        }
        save_teacher(model, out_dir / "teacher.pt", meta)
        if args.export:
            args.export.parent.mkdir(parents=True, exist_ok=True)
            save_teacher(model, args.export, meta)
        log.info("done: %d steps in %.1f s -> %s", step, elapsed, out_dir / "teacher.pt")
    if distributed:
        import torch.distributed as dist

        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
