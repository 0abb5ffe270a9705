"""train-teacher end to end on tiny datasets: checkpoints, resume, determinism, eval CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from perception import evaluate, train_teacher
from perception.vlm import load_teacher

torch.set_num_threads(1)


def _scene(rng: np.random.Generator, h: int = 48, w: int = 64) -> tuple[np.ndarray, np.ndarray]:
    img = np.zeros((h, w, 3), np.uint8)
    lab = np.full((h, w), 11, np.uint8)
    horizon = int(rng.integers(h // 3, h // 2))
    img[:horizon] = (90, 140, 230)  # sky
    lab[:horizon] = 0
    img[horizon:] = (80, 80, 80)  # road
    lab[horizon:] = 3
    x = int(rng.integers(0, w // 2))
    img[horizon:, x : x + w // 4] = (200, 190, 170)  # sidewalk
    lab[horizon:, x : x + w // 4] = 4
    img += rng.integers(0, 12, img.shape, dtype=np.uint8)
    return img, lab


def _camvid(root: Path, n: int, seed: int) -> Path:
    (root / "images").mkdir(parents=True)
    (root / "labels").mkdir()
    rng = np.random.default_rng(seed)
    for i in range(n):
        img, lab = _scene(rng)
        Image.fromarray(img).save(root / "images" / f"f{i:03d}.jpg")
        Image.fromarray(lab).save(root / "labels" / f"f{i:03d}.png")
    return root


def _sim(root: Path, n: int) -> Path:
    for sub in ("images", "semantic", "instance"):
        (root / sub).mkdir(parents=True)
    classes = [
        {"id": 0, "name": "unlabelled", "synonyms": [], "free_space": False},
        {"id": 1, "name": "sidewalk", "synonyms": ["walkway"], "free_space": True},
        {"id": 2, "name": "door", "synonyms": ["entrance"], "free_space": False},
    ]
    (root / "classes.json").write_text(json.dumps(classes))
    rng = np.random.default_rng(5)
    lines = []
    for i in range(n):
        img = np.full((48, 64, 3), 120, np.uint8)
        sem = np.ones((48, 64), np.uint8)
        inst = np.zeros((48, 64), np.uint16)
        x = int(rng.integers(0, 40))
        img[:24, x : x + 12] = (160, 40, 30)
        sem[:24, x : x + 12] = 2
        inst[:24, x : x + 12] = 3
        Image.fromarray(img).save(root / "images" / f"{i:06d}.png")
        Image.fromarray(sem).save(root / "semantic" / f"{i:06d}.png")
        Image.fromarray(inst).save(root / "instance" / f"{i:06d}.png")
        lines.append(json.dumps({"frame": f"{i:06d}", "captions": ["a door"], "objects": []}))
    (root / "captions.jsonl").write_text("\n".join(lines))
    return root


def _captions(root: Path, n: int) -> Path:
    (root / "images").mkdir(parents=True)
    rng = np.random.default_rng(9)
    with open(root / "captions.jsonl", "w") as f:
        for i in range(n):
            img, _ = _scene(rng)
            Image.fromarray(img).save(root / "images" / f"c{i}.png")
            f.write(json.dumps({"image": f"c{i}.png", "caption": "a road under a blue sky"}) + "\n")
    return root


def _args(data: list[Path], out: Path, epochs: int) -> list[str]:
    argv = []
    for d in data:
        argv += ["--data", str(d)]
    return [
        *argv,
        "--out",
        str(out),
        "--epochs",
        str(epochs),
        "--batch-size",
        "2",
        "--work-height",
        "24",
        "--work-width",
        "32",
        "--seed",
        "3",
        "--no-progress",
        "--threads",
        "1",
        "--embed-dim",
        "32",
    ]


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> list[Path]:
    base = tmp_path_factory.mktemp("teacher_data")
    return [_camvid(base / "camvid", 4, 0), _sim(base / "sim", 2), _captions(base / "cc", 2)]


def test_train_resume_deterministic_and_eval(data, tmp_path, capsys) -> None:
    out_a, out_b = tmp_path / "a", tmp_path / "b"
    assert train_teacher.main(_args(data, out_a, 1)) == 0
    model, meta = load_teacher(out_a / "teacher.pt")
    # CamVid "pavement" (caption word "sidewalk") and the sim's "sidewalk" are one class
    assert {"sky", "road", "pavement", "door"} <= set(meta["vocab"])
    assert "sidewalk" not in meta["vocab"]
    k = meta["vocab"].index("pavement")
    assert meta["train_words"][k] == ["sidewalk", "walkway"]
    assert set(meta["heldout_words"][k]) == {"pavement", "footpath"}
    assert meta["steps"] == 4  # 3 labelled batches of 2 (6 images) + 1 caption batch
    assert (out_a / "last.pt").exists()
    # same seed -> same weights
    assert train_teacher.main(_args(data, out_b, 1)) == 0
    m_b, _ = load_teacher(out_b / "teacher.pt")
    for (k, v), (_, v2) in zip(model.state_dict().items(), m_b.state_dict().items(), strict=True):
        assert torch.equal(v, v2), k
    # resume continues from the checkpoint, for one more epoch
    assert train_teacher.main([*_args(data, out_a, 2), "--resume", "auto"]) == 0
    m_r, meta_r = load_teacher(out_a / "teacher.pt")
    assert meta_r["steps"] == 8 and meta_r["epochs_done"] == 2
    assert not all(
        torch.equal(v, v2)
        for v, v2 in zip(model.state_dict().values(), m_r.state_dict().values(), strict=True)
    )
    capsys.readouterr()
    rc = evaluate.main(["--data", str(data[0]), "--model", str(out_a / "teacher.pt"), "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(res["iou_per_class"]) >= {"sky", "road", "pavement"}
    assert 0.0 <= res["free_space_iou"] <= 1.0 and res["frames"] == 4
    rc = evaluate.main(
        [
            "--data",
            str(data[1]),
            "--model",
            str(out_a / "teacher.pt"),
            "--words",
            "heldout",
            "--json",
        ]
    )
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and res["queries"]["door"] == ["entrance"]


def test_build_vocab_never_holds_out_a_trained_word() -> None:
    from perception.data import ClassInfo

    class _Ds:
        def __init__(self, classes):
            self.classes = classes

    a = _Ds(
        (ClassInfo(0, "pole", ("pole",), ("lamp post",)), ClassInfo(1, "x", (), (), ignore=True))
    )
    b = _Ds((ClassInfo(5, "lamp post", ("lamp post",), ("street light",)),))
    vocab, maps = train_teacher.build_vocab([a, b])
    assert vocab.names == ["pole", "lamp post"]
    assert vocab.heldout_words == [(), ("street light",)]
    assert maps == [{0: 0}, {5: 1}]


def test_cli_errors(tmp_path, capsys) -> None:
    assert train_teacher.main(["--data", str(tmp_path / "none"), "--out", str(tmp_path)]) == 2
    assert evaluate.main(["--data", str(tmp_path), "--model", "no-such-model"]) == 2


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("CURBSIDE_EXTENDED"), reason="set CURBSIDE_EXTENDED=1")
def test_runs_under_torchrun_ddp(data, tmp_path) -> None:
    out = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--master_port=29533",
        "-m",
        "perception.train_teacher",
        *_args(data[:2], out, 1),
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        timeout=240,
        env=env,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    _, meta = load_teacher(out / "teacher.pt")
    # 6 labelled images = 3 batches, cut to 2 so both ranks step together: 1 step each
    assert meta["world_size"] == 2 and meta["steps"] == 1


def test_prepare_item_gives_regions_their_instance_colour(tmp_path) -> None:
    from perception.data import Sample, SimExportDataset
    from perception.regions import OverSegmentationProposer, ProposalConfig

    root = _sim(tmp_path / "sim", 1)
    lines = (root / "captions.jsonl").read_text().splitlines()
    rec = json.loads(lines[0])
    rec["objects"] = [{"instance": 3, "class": "door", "color": "red"}]
    (root / "captions.jsonl").write_text(json.dumps(rec) + "\n")
    ds = SimExportDataset(root)
    assert ds.object_colors() == {("door", "red")}
    vocab, maps = train_teacher.build_vocab([ds])
    colors, pairs = train_teacher.attribute_words([ds], vocab)
    assert colors == ["red"] and pairs == [(vocab.names.index("door"), 0)]
    s: Sample = ds[0]
    item = train_teacher.prepare_item(
        s, (48, 64), OverSegmentationProposer(ProposalConfig()), maps[0], colors=colors
    )
    door = vocab.names.index("door")
    is_door = item.region_class == door
    assert is_door.any() and (item.region_attr[is_door] == 0).all()
    assert (item.region_attr[~is_door] == -1).all()
    # without colours the item has no attribute row (CamVid)
    plain = train_teacher.prepare_item(
        s, (48, 64), OverSegmentationProposer(ProposalConfig()), maps[0]
    )
    assert plain.region_attr is None
