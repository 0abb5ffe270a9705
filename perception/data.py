"""Image-caption datasets for the open-vocabulary teacher.

Three on-disk layouts are read into one ``Sample`` record:

- the CamVid layout (``images/*.jpg``, ``labels/*.png`` with the CamVid class ids); captions are
  derived from the labels ("a street scene with road, sidewalk and sky");
- the simulator export (``classes.json``, ``images/``, ``semantic/``, ``instance/``,
  ``captions.jsonl``): captions from ground truth;
- a generic image-caption folder (``images/*`` + ``captions.jsonl`` of ``{"image","caption"}``)
  for paper-scale pretraining (CC3M-style), with no masks.

Datasets with labels also carry a class table (``ClassInfo``) whose names are split into the
words that may appear in training captions (``train_names``) and held-out words
(``heldout_names``) that never do, so that evaluation with them is true zero-shot through the
text encoder.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

__all__ = [
    "CAMVID_CLASSES",
    "CAMVID_FREE_SPACE_IDS",
    "CAMVID_IGNORE_ID",
    "CamVidDataset",
    "CaptionFolderDataset",
    "ClassInfo",
    "LabelledDataset",
    "Sample",
    "SimExportDataset",
    "caption_from_names",
    "detect_layout",
    "open_dataset",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ClassInfo:
    """One semantic class of a labelled dataset.

    ``train_names`` may appear in training captions; ``heldout_names`` never do (zero-shot
    queries). ``name`` is the canonical name used in tables.
    """

    id: int
    name: str
    train_names: tuple[str, ...]
    heldout_names: tuple[str, ...] = ()
    free_space: bool = False
    ignore: bool = False


@dataclass
class Sample:
    """One frame: RGB image, optional per-pixel class/instance ids, captions and phrases."""

    name: str
    image: np.ndarray  # (H, W, 3) uint8
    semantic: np.ndarray | None = None  # (H, W) int class id in the dataset's table
    instance: np.ndarray | None = None  # (H, W) int instance id, 0 = none
    captions: list[str] = field(default_factory=list)
    objects: list[dict] = field(default_factory=list)


# CamVid (SegNet tutorial) class ids. Held-out words are synonyms never used in captions.
CAMVID_CLASSES: tuple[ClassInfo, ...] = (
    ClassInfo(0, "sky", ("sky",), ("clouds",)),
    ClassInfo(1, "building", ("building",), ("house",)),
    ClassInfo(2, "pole", ("pole",), ("lamp post",)),
    ClassInfo(3, "road", ("road",), ("asphalt",), free_space=True),
    ClassInfo(4, "pavement", ("sidewalk",), ("pavement", "footpath"), free_space=True),
    ClassInfo(5, "tree", ("tree",), ("vegetation",)),
    ClassInfo(6, "sign", ("sign",), ("signboard",)),
    ClassInfo(7, "fence", ("fence",), ("railing",)),
    ClassInfo(8, "car", ("car",), ("vehicle",)),
    ClassInfo(9, "pedestrian", ("pedestrian",), ("person",)),
    ClassInfo(10, "bicyclist", ("bicyclist",), ("biker",)),
    ClassInfo(11, "unlabelled", (), (), ignore=True),
)
CAMVID_FREE_SPACE_IDS: tuple[int, ...] = (3, 4)
CAMVID_IGNORE_ID = 11


def caption_from_names(names: Sequence[str]) -> str:
    """'a street scene with road, sidewalk and sky' from a list of class words."""
    names = list(dict.fromkeys(names))
    if not names:
        return "a street scene"
    if len(names) == 1:
        return f"a street scene with {names[0]}"
    return f"a street scene with {', '.join(names[:-1])} and {names[-1]}"


def _read_rgb(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


def _read_ids(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im)


class LabelledDataset:
    """Base of datasets with per-pixel class ids and a ``ClassInfo`` table."""

    classes: tuple[ClassInfo, ...]
    root: Path

    def __len__(self) -> int:
        return len(self._names())

    def _names(self) -> list[str]:  # pragma: no cover - overridden
        raise TypeError(f"{type(self).__name__} must define _names")

    def __getitem__(self, i: int) -> Sample:  # pragma: no cover - overridden
        raise TypeError(f"{type(self).__name__} must define __getitem__")

    @property
    def eval_classes(self) -> tuple[ClassInfo, ...]:
        """Classes that count in IoU tables (not ignored)."""
        return tuple(c for c in self.classes if not c.ignore)

    @property
    def ignore_ids(self) -> tuple[int, ...]:
        return tuple(c.id for c in self.classes if c.ignore)

    @property
    def free_space_ids(self) -> tuple[int, ...]:
        return tuple(c.id for c in self.classes if c.free_space)


class CamVidDataset(LabelledDataset):
    """CamVid layout: ``root/images/*.jpg`` and ``root/labels/*.png`` of the same stem."""

    def __init__(self, root: str | Path, classes: tuple[ClassInfo, ...] = CAMVID_CLASSES):
        self.root = Path(root)
        self.classes = classes
        img_dir, lab_dir = self.root / "images", self.root / "labels"
        if not img_dir.is_dir() or not lab_dir.is_dir():
            raise FileNotFoundError(f"{self.root}: expected images/ and labels/ folders")
        stems = sorted(p.stem for p in img_dir.iterdir() if p.suffix.lower() in (".jpg", ".png"))
        self._stems = [s for s in stems if (lab_dir / f"{s}.png").exists()]
        if not self._stems:
            raise FileNotFoundError(f"{self.root}: no image/label pairs")
        self._by_id = {c.id: c for c in classes}

    def _names(self) -> list[str]:
        return self._stems

    def __getitem__(self, i: int) -> Sample:
        stem = self._stems[i]
        img_path = self.root / "images" / f"{stem}.jpg"
        if not img_path.exists():
            img_path = self.root / "images" / f"{stem}.png"
        image = _read_rgb(img_path)
        sem = _read_ids(self.root / "labels" / f"{stem}.png").astype(np.int64)
        ids, counts = np.unique(sem, return_counts=True)
        order = np.argsort(-counts)
        words = [
            self._by_id[int(c)].train_names[0]
            for c in ids[order]
            if int(c) in self._by_id and self._by_id[int(c)].train_names
        ]
        return Sample(stem, image, sem, None, [caption_from_names(words)])


class SimExportDataset(LabelledDataset):
    """The simulator export layout (see the agreed interface): GT semantic/instance/captions.

    ``heldout`` maps a class name to the words held out of training captions for it; by default
    every class keeps its name for training and holds out its synonyms (so "door" is trained,
    "entrance" is zero-shot), except the words of ``FREE_SPACE_PROMPTS`` ("walkway",
    "curb line", "person"), which the student distils and so are always trained.
    """

    def __init__(self, root: str | Path, heldout: dict[str, Sequence[str]] | None = None):
        self.root = Path(root)
        cls_path = self.root / "classes.json"
        if not cls_path.exists():
            raise FileNotFoundError(f"{self.root}: no classes.json (not a simulator export)")
        from perception.text import FREE_SPACE_PROMPTS

        raw = json.loads(cls_path.read_text())
        classes = []
        for c in raw:
            name = str(c["name"])
            syn = tuple(str(s) for s in c.get("synonyms", ()) if str(s) != name)
            if heldout and name in heldout:
                held = tuple(heldout[name])
            else:  # the stack's fixed free-space prompts are always trained, never held out
                held = tuple(s for s in syn if s not in FREE_SPACE_PROMPTS)
            train = (name, *[s for s in syn if s not in held])
            classes.append(
                ClassInfo(
                    int(c["id"]),
                    name,
                    train if int(c["id"]) != 0 else (),
                    held if int(c["id"]) != 0 else (),
                    bool(c.get("free_space", False)),
                    ignore=int(c["id"]) == 0,
                )
            )
        self.classes = tuple(classes)
        self._frames = sorted(p.stem for p in (self.root / "images").glob("*.png"))
        if not self._frames:
            raise FileNotFoundError(f"{self.root}: no images/*.png")
        self._captions: dict[str, dict] = {}
        cap_path = self.root / "captions.jsonl"
        if cap_path.exists():
            for line in cap_path.read_text().splitlines():
                if line.strip():
                    rec = json.loads(line)
                    self._captions[str(rec["frame"])] = rec
        cam = self.root / "camera_info.json"
        self.camera_info = json.loads(cam.read_text()) if cam.exists() else None
        meta = self.root / "meta.json"
        self.meta = json.loads(meta.read_text()) if meta.exists() else {}

    def _names(self) -> list[str]:
        return self._frames

    def object_colors(self) -> set[tuple[str, str]]:
        """(class name, colour) of every captioned object instance of the export."""
        return {
            (str(o["class"]), str(o["color"]))
            for rec in self._captions.values()
            for o in rec.get("objects", ())
            if o.get("color")
        }

    def __getitem__(self, i: int) -> Sample:
        f = self._frames[i]
        image = _read_rgb(self.root / "images" / f"{f}.png")
        sem = _read_ids(self.root / "semantic" / f"{f}.png").astype(np.int64)
        inst_path = self.root / "instance" / f"{f}.png"
        inst = _read_ids(inst_path).astype(np.int64) if inst_path.exists() else None
        rec = self._captions.get(f, {})
        return Sample(
            f, image, sem, inst, list(rec.get("captions", [])), list(rec.get("objects", []))
        )

    def depth(self, i: int) -> np.ndarray:
        """Float32 depth in metres for frame ``i``."""
        return np.load(self.root / "depth" / f"{self._frames[i]}.npy").astype(np.float32)


class CaptionFolderDataset:
    """Generic image-caption folder: ``images/*`` and ``captions.jsonl`` of image/caption."""

    classes: tuple[ClassInfo, ...] = ()

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        cap_path = self.root / "captions.jsonl"
        if not cap_path.exists():
            raise FileNotFoundError(f"{self.root}: no captions.jsonl")
        self._items: list[tuple[str, str]] = []
        for n, line in enumerate(cap_path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            rec = json.loads(line)
            if "image" not in rec or "caption" not in rec:
                raise ValueError(f"{cap_path}:{n}: needs 'image' and 'caption' keys")
            if (self.root / "images" / rec["image"]).exists():
                self._items.append((str(rec["image"]), str(rec["caption"])))
        if not self._items:
            raise FileNotFoundError(f"{self.root}: no captioned images found")

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, i: int) -> Sample:
        name, caption = self._items[i]
        return Sample(Path(name).stem, _read_rgb(self.root / "images" / name), captions=[caption])


def detect_layout(root: str | Path) -> str:
    """'sim', 'camvid' or 'captions' from the files present in ``root``."""
    root = Path(root)
    if (root / "classes.json").exists() and (root / "semantic").is_dir():
        return "sim"
    if (root / "labels").is_dir() and (root / "images").is_dir():
        return "camvid"
    if (root / "captions.jsonl").exists():
        return "captions"
    raise FileNotFoundError(f"{root}: not a CamVid, simulator-export or image-caption folder")


def open_dataset(
    root: str | Path,
) -> CamVidDataset | SimExportDataset | CaptionFolderDataset:
    """Open ``root`` with the reader that matches its layout."""
    kind = detect_layout(root)
    if kind == "sim":
        return SimExportDataset(root)
    if kind == "camvid":
        return CamVidDataset(root)
    return CaptionFolderDataset(root)
