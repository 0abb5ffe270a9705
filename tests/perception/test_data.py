"""Dataset readers: CamVid layout (real data), simulator export and image-caption folders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from perception.data import (
    CAMVID_CLASSES,
    CamVidDataset,
    CaptionFolderDataset,
    SimExportDataset,
    caption_from_names,
    detect_layout,
    open_dataset,
)
from stack.paths import data_root

SIM_CLASSES = [
    {"id": 0, "name": "unlabelled", "synonyms": [], "free_space": False},
    {"id": 1, "name": "sidewalk", "synonyms": ["walkway", "pavement"], "free_space": True},
    {"id": 2, "name": "door", "synonyms": ["entrance"], "free_space": False},
]


def write_sim_export(root: Path, frames: int = 2, h: int = 24, w: int = 32) -> Path:
    """A tiny export in the agreed simulator layout."""
    for sub in ("images", "semantic", "instance", "depth"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    (root / "classes.json").write_text(json.dumps(SIM_CLASSES))
    k = [20.0, 0, w / 2, 0, 20.0, h / 2, 0, 0, 1]
    (root / "camera_info.json").write_text(
        json.dumps({"width": w, "height": h, "K": k, "frame_id": "camera_optical"})
    )
    lines = []
    for f in range(frames):
        name = f"{f:06d}"
        img = np.zeros((h, w, 3), np.uint8)
        img[h // 2 :] = (90, 90, 90)
        img[: h // 2, 4:12] = (200, 20, 20)
        sem = np.zeros((h, w), np.uint8)
        sem[h // 2 :] = 1
        sem[: h // 2, 4:12] = 2
        inst = np.zeros((h, w), np.uint16)
        inst[: h // 2, 4:12] = 7
        Image.fromarray(img).save(root / "images" / f"{name}.png")
        Image.fromarray(sem).save(root / "semantic" / f"{name}.png")
        Image.fromarray(inst).save(root / "instance" / f"{name}.png")
        np.save(root / "depth" / f"{name}.npy", np.full((h, w), 3.0, np.float32))
        obj = {
            "instance": 7,
            "class": "door",
            "color": "red",
            "caption": "a red door",
            "bbox_xyxy": [4, 0, 12, h // 2],
        }
        lines.append(
            json.dumps(
                {"frame": name, "captions": ["a red door by the sidewalk"], "objects": [obj]}
            )
        )
    (root / "captions.jsonl").write_text("\n".join(lines) + "\n")
    (root / "meta.json").write_text(
        json.dumps(
            {"scenario": "t", "world": "w", "seed": 0, "frames": frames, "created_by": "test"}
        )
    )
    return root


def test_caption_from_names() -> None:
    assert caption_from_names([]) == "a street scene"
    assert caption_from_names(["road"]) == "a street scene with road"
    assert caption_from_names(["road", "sky", "road", "tree"]) == (
        "a street scene with road, sky and tree"
    )


def test_camvid_classes_hold_out_words() -> None:
    train = {w for c in CAMVID_CLASSES for w in c.train_names}
    held = {w for c in CAMVID_CLASSES for w in c.heldout_names}
    assert not train & held
    # no held-out word occurs in a training caption or prompt template
    from perception.text import PROMPT_TEMPLATES

    for t in PROMPT_TEMPLATES:
        assert not any(w in t for w in held)
    assert "pavement" in held and "sidewalk" in train
    assert [c.id for c in CAMVID_CLASSES if c.free_space] == [3, 4]


def test_camvid_reader_on_real_data() -> None:
    root = data_root() / "camvid" / "val"
    if not root.exists():
        pytest.skip(f"CamVid not found under {root} (set CURBSIDE_DATA)")
    ds = open_dataset(root)
    assert isinstance(ds, CamVidDataset) and len(ds) == 101
    s = ds[0]
    assert s.image.shape == (360, 480, 3) and s.semantic.shape == (360, 480)
    assert s.semantic.max() <= 11
    cap = s.captions[0]
    assert cap.startswith("a street scene with")
    words = set(cap.replace(",", " ").split())
    assert not any(set(w.split()) <= words for c in CAMVID_CLASSES for w in c.heldout_names)
    assert ds.free_space_ids == (3, 4) and ds.ignore_ids == (11,)


def test_sim_export_reader(tmp_path) -> None:
    root = write_sim_export(tmp_path / "sim")
    assert detect_layout(root) == "sim"
    ds = open_dataset(root)
    assert isinstance(ds, SimExportDataset) and len(ds) == 2
    s = ds[1]
    assert s.name == "000001" and s.image.shape == (24, 32, 3)
    assert set(np.unique(s.semantic)) == {0, 1, 2}
    assert s.instance.max() == 7 and s.objects[0]["caption"] == "a red door"
    door = next(c for c in ds.classes if c.name == "door")
    assert door.train_names == ("door",) and door.heldout_names == ("entrance",)
    assert ds.classes[0].ignore and ds.free_space_ids == (1,)
    assert ds.depth(0).dtype == np.float32 and ds.camera_info["width"] == 32
    side = next(c for c in ds.classes if c.name == "sidewalk")
    assert side.train_names == ("sidewalk", "walkway")  # a free-space prompt: always trained
    assert side.heldout_names == ("pavement",)
    custom = SimExportDataset(root, heldout={"sidewalk": ["pavement"]})
    side = next(c for c in custom.classes if c.name == "sidewalk")
    assert side.train_names == ("sidewalk", "walkway") and side.heldout_names == ("pavement",)


def test_caption_folder_reader(tmp_path) -> None:
    root = tmp_path / "cc"
    (root / "images").mkdir(parents=True)
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(root / "images" / "a.jpg")
    (root / "captions.jsonl").write_text(
        json.dumps({"image": "a.jpg", "caption": "a dog on grass"})
        + "\n"
        + json.dumps({"image": "missing.jpg", "caption": "x"})
        + "\n"
    )
    ds = open_dataset(root)
    assert isinstance(ds, CaptionFolderDataset) and len(ds) == 1
    assert ds[0].captions == ["a dog on grass"] and ds[0].semantic is None
    (root / "captions.jsonl").write_text('{"image": "a.jpg"}\n')
    with pytest.raises(ValueError, match="caption"):
        CaptionFolderDataset(root)
    with pytest.raises(FileNotFoundError):
        detect_layout(tmp_path)
