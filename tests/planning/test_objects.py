"""Lifting 2-D detections to 3-D and fusing them into object instances."""

from __future__ import annotations

import numpy as np
import pytest

from planning.mapper_eval import GroundTruthObject, evaluate_against_ground_truth
from planning.objects import (
    Detection2D,
    Detection3D,
    ObjectFusionConfig,
    ObjectMap,
    lift_detections,
)
from planning.projection import ProjectionConfig, project_points

K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
T_CAM = np.eye(4)
T_CAM[:3, :3] = [[0.0, -1, 0], [0, 0, -1], [1, 0, 0]]  # camera at the origin looking along +x


def _unit(v):
    return v / np.linalg.norm(v)


def test_lift_ignores_background_that_bleeds_into_the_mask() -> None:
    rng = np.random.default_rng(0)
    # A 0.5 m box centred at (5, 0, 0) in front of a wall at x = 12.
    box = np.c_[
        rng.uniform(4.75, 5.25, 400), rng.uniform(-0.25, 0.25, 400), rng.uniform(-0.25, 0.25, 400)
    ]
    wall = np.c_[np.full(3000, 12.0), rng.uniform(-3, 3, 3000), rng.uniform(-2, 2, 3000)]
    pts = np.vstack([box, wall])
    proj = project_points(pts, K, T_CAM, 640, 480, ProjectionConfig(occlusion_check=False))
    mask = np.zeros((480, 640), bool)
    mask[200:281, 280:361] = True  # the box spans about 40 px around the centre; mask is larger
    det = Detection2D(mask, "bench", 0.9, _unit(rng.normal(size=16)))
    (d3,) = lift_detections([det], pts, proj)
    np.testing.assert_allclose(d3.position_m, [5.0, 0.0, 0.0], atol=0.1)
    assert np.all(d3.extent_m < 0.6)
    assert d3.n_points <= 400


def _det(pos, emb, label="bench", score=0.8):
    return Detection3D(label, score, _unit(emb), np.asarray(pos, float), np.full(3, 0.5), 50)


def test_fusion_associates_averages_and_merges() -> None:
    rng = np.random.default_rng(1)
    e_bench = _unit(rng.normal(size=32))
    e_door = _unit(rng.normal(size=32))
    omap = ObjectMap()
    views = []
    for k in range(6):
        n1 = _unit(e_bench + 0.04 * rng.normal(size=32))
        n2 = _unit(e_door + 0.04 * rng.normal(size=32))
        views.append(n1)
        dets = [
            _det([5 + rng.normal(0, 0.1), 1 + rng.normal(0, 0.1), 0.4], n1),
            _det([5.3, 1.6, 1.0], n2, label="door"),  # close, but a different thing
        ]
        omap.update(dets, stamp_ns=k * 100)
    assert len(omap.instances) == 2
    bench = next(o for o in omap.instances if o.label == "bench")
    assert bench.n_observations == 6 and bench.last_seen_ns == 500
    mean = _unit(np.sum([0.8 * v for v in views], axis=0))
    np.testing.assert_allclose(bench.embedding, mean, atol=1e-5)
    assert np.dot(bench.embedding, e_bench) > max(np.dot(v, e_bench) for v in views) - 0.05
    np.testing.assert_allclose(bench.position_m, [5, 1, 0.4], atol=0.1)

    # Two instances of the same object (spawned while it was seen from two far-apart places)
    # drift together as views accumulate: they are merged into one.
    omap2 = ObjectMap(ObjectFusionConfig(gate_distance_m=0.5))
    omap2.update([_det([0, 0, 0], e_bench)], 0)
    omap2.update([_det([1.0, 0, 0], e_bench)], 1)
    assert len(omap2.instances) == 2
    omap2.update([_det([0.5, 0, 0], e_bench), _det([0.6, 0, 0], e_bench)], 2)
    assert len(omap2.instances) == 1
    (o,) = omap2.instances
    assert o.n_observations == 4 and o.last_seen_ns == 2
    np.testing.assert_allclose(o.position_m, [0.525, 0, 0], atol=1e-6)

    gt = [
        GroundTruthObject("bench", np.array([5.0, 1.0, 0.4])),
        GroundTruthObject("door", np.array([5.3, 1.6, 1.0])),
    ]
    m = evaluate_against_ground_truth(objects=omap.instances, gt_objects=gt)["objects"]
    assert m["bench"]["recall"] == 1.0 and m["bench"]["localisation_error_mean_m"] < 0.1
    assert m["door"]["localisation_error_mean_m"] < 1e-6


def test_label_follows_the_score_weighted_vote() -> None:
    e = _unit(np.ones(8))
    omap = ObjectMap()
    omap.update([_det([0, 0, 0], e, "bin", 0.3)], 0)
    for k in range(3):
        omap.update([_det([0, 0, 0], e, "bench", 0.7)], k + 1)
    (o,) = omap.instances
    assert o.label == "bench" and o.n_observations == 4
    assert o.score == pytest.approx((0.3 + 3 * 0.7) / 4)
