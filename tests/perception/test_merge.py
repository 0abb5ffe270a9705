"""Merging over-segmented proposals into holistic objects on a synthetic image."""

from __future__ import annotations

import numpy as np
import pytest

from perception.evaluate import segments_per_object
from perception.merge import MergeConfig, match_text, merge_regions, region_adjacency


def _synthetic():
    """A 40x60 scene: left object (class 0), right object (class 1), bottom road (class 2),
    and a second class-0 object not touching the first. Over-segmented into a 4x6 grid of
    10x10 cells, each cell one region."""
    h, w = 40, 60
    labels = (np.arange(h)[:, None] // 10) * 6 + (np.arange(w)[None] // 10)
    gt = np.zeros((h, w), np.int64)
    gt[:30, :30] = 1  # object A (class 0)
    gt[:30, 30:50] = 2  # object B (class 1)
    gt[:30, 50:] = 4  # object D (class 0), separated from A by B
    gt[30:] = 3  # road (class 2)
    cls_of_obj = {1: 0, 2: 1, 3: 2, 4: 0}
    r = int(labels.max()) + 1
    region_obj = np.array([np.bincount(gt[labels == i]).argmax() for i in range(r)])
    region_cls = np.array([cls_of_obj[o] for o in region_obj])
    logits = np.full((r, 3), -2.0)
    logits[np.arange(r), region_cls] = 3.0
    emb_of_cls = np.eye(3, 8)
    rng = np.random.default_rng(0)
    emb = emb_of_cls[region_cls] + 0.05 * rng.standard_normal((r, 8))
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    return labels, gt, logits, emb, region_cls


def test_adjacency_of_a_grid() -> None:
    lab = np.array([[0, 1], [2, 3]])
    assert region_adjacency(lab).tolist() == [[0, 1], [0, 2], [1, 3], [2, 3]]


def test_merge_rebuilds_holistic_objects() -> None:
    labels, gt, logits, emb, _ = _synthetic()
    vocab = ["door", "tree", "road"]
    objects, obj_map = merge_regions(labels, logits, emb, vocab)
    assert len(objects) == 4  # A, B, road, D (D is not adjacent to A: its own object)
    by_label = sorted((o.label, o.area_px, o.n_regions) for o in objects)
    assert by_label == [("door", 300, 3), ("door", 900, 9), ("road", 600, 6), ("tree", 600, 6)]
    for o in objects:
        ids = np.unique(gt[o.mask])
        assert len(ids) == 1  # each merged object is exactly one GT object
        assert (gt == ids[0]).sum() == o.area_px
        p = np.exp(3.0) / (np.exp(3.0) + 2 * np.exp(-2.0))
        assert o.score == pytest.approx(p, abs=1e-9)
        assert np.linalg.norm(o.embedding) == pytest.approx(1.0, abs=1e-5)
    road = next(o for o in objects if o.label == "road")
    assert road.bbox_xyxy == (0, 30, 60, 40)
    raw = segments_per_object(labels, gt, min_area_px=1)
    merged = segments_per_object(obj_map, gt, min_area_px=1)
    assert raw == pytest.approx((9 + 6 + 6 + 3) / 4)
    assert merged == pytest.approx(1.0)


def test_embedding_threshold_blocks_disagreeing_neighbours() -> None:
    labels, _, logits, emb, _ = _synthetic()
    emb = emb.copy()
    emb[0] = -emb[1]  # region 0 agrees on the query but its embedding points elsewhere
    objs, _ = merge_regions(
        labels, logits, emb, ["a", "b", "c"], MergeConfig(min_embedding_cos=0.5)
    )
    assert len(objs) == 5 and min(o.n_regions for o in objs) == 1
    objs, _ = merge_regions(
        labels, logits, emb, ["a", "b", "c"], MergeConfig(min_embedding_cos=-1.0)
    )
    assert len(objs) == 4


def test_kept_embedding_matches_later_text() -> None:
    labels, _, logits, emb, _ = _synthetic()
    objects, _ = merge_regions(labels, logits, emb, ["door", "tree", "road"])
    texts = np.eye(3, 8)  # later queries, in the same embedding space
    sims = match_text(np.stack([o.embedding for o in objects]), texts)
    assert sims.shape == (len(objects), 3)
    for o, row in zip(objects, sims, strict=True):
        assert int(row.argmax()) == o.label_index


def test_specialisations_score_as_one_class() -> None:
    from perception.merge import group_scores, specialisations

    vocab = ["door", "red door", "blue door", "wall"]
    assert specialisations(vocab) == {0: [1, 2]}
    prob = np.array(
        [
            [0.30, 0.25, 0.20, 0.25],  # a door of unclear colour: "door", class mass 0.75
            [0.20, 0.60, 0.10, 0.10],  # a clearly red door: "red door", mass 0.9
            [0.10, 0.10, 0.10, 0.70],  # a wall
        ]
    )
    best, score = group_scores(prob, vocab)
    assert best.tolist() == [0, 1, 3]
    np.testing.assert_allclose(score, [0.75, 0.9, 0.7])
    # two adjacent pieces of a door whose mass is split over the door words: ungrouped, each
    # piece's single best query is "wall"; grouped, they are one "door" object
    labels = np.array([[0, 1]])
    logits = np.log(np.array([[0.30, 0.10, 0.25, 0.35], [0.28, 0.05, 0.27, 0.40]]))
    emb = np.ones((2, 4)) / 2
    plain, _ = merge_regions(labels, logits, emb, vocab, MergeConfig(group_specialisations=False))
    assert [o.label for o in plain] == ["wall"]
    objs, _ = merge_regions(labels, logits, emb, vocab)
    assert len(objs) == 1 and objs[0].label == "door"
    assert objs[0].score == pytest.approx((0.65 + 0.60) / 2)


def test_merge_rejects_mismatched_inputs() -> None:
    labels, _, logits, emb, _ = _synthetic()
    with pytest.raises(ValueError):
        merge_regions(labels, logits, emb, ["only", "two"])
    with pytest.raises(ValueError):
        merge_regions(labels, logits[:3], emb[:3], ["a", "b", "c"])


def test_segment_objects_runs_the_teacher_and_merges() -> None:
    import torch

    from perception.merge import segment_objects
    from perception.vlm import Teacher, TeacherConfig, free_space_probability

    torch.manual_seed(0)
    cfg = TeacherConfig(pixel_dim=8, cnn_widths=(8, 8, 8, 8), embed_dim=16, text_dim=12)
    model = Teacher(cfg.model_copy(update={"work_width_px": 32})).eval()
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    emb = rng.standard_normal((3, 12)).astype(np.float32)
    objects, scale = segment_objects(model, image, ["a", "b", "c"], emb)
    assert scale == 0.5 and objects
    assert sum(o.area_px for o in objects) == 24 * 32  # objects partition the working image
    assert all(o.label in {"a", "b", "c"} and 0 < o.score <= 1 for o in objects)
    img_t = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255
    p = free_space_probability(model, img_t, torch.from_numpy(emb), (0, 1))
    assert p.shape == (1, 48, 64) and float(p.min()) >= 0 and float(p.max()) <= 1


def test_ground_free_probability_speaks_for_ground_regions_only() -> None:
    from perception.merge import ground_free_probability
    from perception.node import blend_ground

    vocab = ["door", "sidewalk", "road", "curb", "grass", "sky"]
    logits = np.log(
        np.array(
            [
                [0.05, 0.7, 0.1, 0.05, 0.05, 0.05],  # sidewalk
                [0.05, 0.1, 0.05, 0.05, 0.7, 0.05],  # grass
                [0.8, 0.1, 0.0, 0.0, 0.0, 0.1],  # a door: no word on the ground
                [0.05, 0.2, 0.05, 0.6, 0.05, 0.05],  # curb
            ]
        )
        + 1e-9
    )
    p = ground_free_probability(
        logits, vocab, ("sidewalk", "road"), ("sidewalk", "road", "curb", "grass")
    )
    assert p[0] == pytest.approx(0.8 / 0.9, abs=1e-6)
    assert p[1] == pytest.approx(0.15 / 0.9, abs=1e-6)
    assert np.isnan(p[2])
    assert p[3] == pytest.approx(0.25 / 0.9, abs=1e-6)
    assert np.isnan(ground_free_probability(logits, vocab, ("pavement",), ("grass",))).all()
    free = np.full((2, 2), 0.2, np.float32)
    ground = np.array([[1.0, np.nan], [0.0, np.nan]], np.float32)
    out = blend_ground(free, ground, 0.5)
    np.testing.assert_allclose(out, [[0.6, 0.2], [0.1, 0.2]], atol=1e-6)
    assert free[0, 0] == pytest.approx(0.2)  # the student's map is not changed in place
    with pytest.raises(ValueError, match="does not match"):
        blend_ground(free, ground[:1], 0.5)


@pytest.fixture(scope="module")
def demo_first_frame(tmp_path_factory) -> dict:
    from stack.drivers.sim.first_frames import first_frames

    out = tmp_path_factory.mktemp("demo_frame")
    return first_frames(["demo_red_door"], out, timeout_s=240)["demo_red_door"]


def test_the_teachers_ground_corrects_the_students_free_space_on_the_demo(
    demo_first_frame,
) -> None:
    """Regression: on the demo's first frame, blended with the ground the shipped teacher
    names on the same frame (the perception node's ``teacher_ground_weight``), a student that
    reads much of the walk to the red door as not free (the one shipped before the campus
    fine-tune did: IoU 0.44 here) matches the simulator's ground truth far better; the shipped
    student, which reads the walk right, keeps its IoU."""
    import torch

    from perception.distill import free_space_iou
    from perception.merge import ground_free_image
    from perception.node import TEACHER_FREE_WORDS, PerceptionNodeConfig, _load_models, blend_ground
    from perception.vocabulary import GROUND_WORDS
    from stack.drivers.sim.classes import FREE_SPACE_IDS, SKY_ID

    torch.set_num_threads(1)
    cfg = PerceptionNodeConfig()
    models = _load_models(cfg)
    rgb, sem = demo_first_frame["rgb"], demo_first_frame["semantic"]
    free_gt = np.isin(sem, list(FREE_SPACE_IDS))[None]
    valid = (sem != SKY_ID)[None]
    student = models["student"].run(rgb)[0]
    with torch.no_grad():
        pred = models["teacher"].predict_regions(rgb, models["vocab_emb"])
    ground = ground_free_image(
        pred, list(cfg.vocabulary), rgb.shape[:2], TEACHER_FREE_WORDS, GROUND_WORDS
    )

    def iou(free: np.ndarray) -> float:
        return free_space_iou(free[None] > 0.5, free_gt, valid)

    iou_student = iou(student)
    iou_blended = iou(blend_ground(student, ground, 0.5))
    assert iou_student > 0.9 and iou_blended >= iou_student - 0.02, (iou_student, iou_blended)
    doubtful = student * 0.45  # the walk read as not quite free: nothing passes 0.5
    iou_doubtful = iou(doubtful)
    iou_corrected = iou(blend_ground(doubtful, ground, 0.5))
    assert iou_corrected > iou_doubtful + 0.5, (iou_doubtful, iou_corrected)


def test_shipped_teacher_finds_the_demo_red_door(demo_first_frame) -> None:
    """Regression: on the demo's first camera frame (5 m south of the red door, campus seed 7,
    a world layout never trained on) the shipped teacher with the perception node's default
    vocabulary yields a published 'door'/'red door' object over the door."""
    import torch
    from PIL import Image

    from perception.merge import segment_objects
    from perception.node import DEFAULT_VOCABULARY, NOT_OBJECTS
    from perception.text import embed_vocabulary, load_text_encoder
    from perception.vlm import load_teacher
    from stack.drivers.sim.classes import class_id

    torch.set_num_threads(1)
    frame = demo_first_frame
    rgb, door = frame["rgb"], frame["semantic"] == class_id("door")
    assert door.mean() > 0.05  # the red door is in view
    model, _ = load_teacher("teacher")
    emb = embed_vocabulary(load_text_encoder(), DEFAULT_VOCABULARY)
    objects, scale = segment_objects(model, rgb, DEFAULT_VOCABULARY, emb)
    h, w = objects[0].mask.shape
    gt = np.asarray(Image.fromarray(door.astype(np.uint8)).resize((w, h), Image.NEAREST)) > 0

    def box_area_px(o) -> float:  # the node's area filter works on input-pixel boxes
        x0, y0, x1, y1 = o.bbox_xyxy
        return (x1 - x0) * (y1 - y0) / scale**2

    published = [
        o
        for o in objects
        if o.label not in NOT_OBJECTS and o.score >= 0.3 and box_area_px(o) >= 150
    ]
    doors = [o for o in published if o.label in ("door", "red door")]
    assert doors, [(o.label, round(o.score, 2), o.area_px) for o in published]
    best = max(doors, key=lambda o: (o.mask & gt).sum())
    inter = float((best.mask & gt).sum())
    assert inter / gt.sum() >= 0.6  # covers most of the door
    assert inter / best.area_px >= 0.6  # and is mostly door
    # no published object of another door colour over the door
    others = [o for o in published if o.label.endswith("door") and o.label != best.label]
    assert all((o.mask & gt).sum() < 0.2 * gt.sum() for o in others)
