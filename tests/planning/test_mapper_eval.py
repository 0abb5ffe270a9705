"""The mapper against simulator ground truth: a short in-process run on a held-out world."""

from __future__ import annotations

import numpy as np
import pytest

from planning.mapper_eval import SimEvalConfig, run_sim_evaluation, world_class_grid
from stack.drivers.sim.classes import CURB_ID, FREE_SPACE_IDS


@pytest.fixture(scope="module")
def short_run() -> dict:
    # narrow_walks is not the synthetic street the fusion rules were tuned on.
    cfg = SimEvalConfig(
        scenario="narrow_sidewalks", duration_s=5.0, camera_rate_hz=2.0, crowd_count=6
    )
    return run_sim_evaluation(cfg)


def test_grid_scores_on_ground_truth(short_run) -> None:
    g = short_run["grid"]
    assert set(g) == {"geometry", "semantics", "fused"}
    for mode, m in g.items():
        assert m["observed_cells_common"] > 1000, (mode, m)
        assert m["gt_curb_cells_common"] > 20, (mode, m)
        assert 0.0 <= m["traversable_iou_common"] <= 1.0
    # Every mode finds most of the curb it observed, and the fused map is mostly right.
    assert g["geometry"]["curb_recall_common"] > 0.5, g["geometry"]
    assert g["semantics"]["curb_precision_common"] > 0.8, g["semantics"]
    assert g["fused"]["curb_f1_common"] > 0.6, g["fused"]
    assert g["fused"]["traversable_iou_common"] > 0.6, g["fused"]
    # Fused beats geometry alone on both (semantics here are perfect ground truth).
    assert g["fused"]["curb_f1_common"] > g["geometry"]["curb_f1_common"]
    assert g["fused"]["traversable_iou_common"] > g["geometry"]["traversable_iou_common"]
    run = short_run["run"]
    assert run["scans"] >= 45 and run["points_labelled_fraction"] > 0.01


def test_agents_and_objects_are_scored(short_run) -> None:
    a = short_run["agents"]
    assert a["matches"] > 0 and a["position_error_mean_m"] < 0.5, a
    assert a["id_switches"] <= 2
    objs = short_run["objects"]
    assert objs, "no object instance was seen"
    errs = [
        o["localisation_error_mean_m"]
        for o in objs.values()
        if np.isfinite(o["localisation_error_mean_m"])
    ]
    assert errs and max(errs) < 2.0, objs


def test_world_class_grid_rasterises_curbs_and_walks() -> None:
    from stack.drivers.sim.config import load_scenario, load_world
    from stack.drivers.sim.world import build_world

    sc = load_scenario("narrow_sidewalks")
    world = build_world(load_world(sc.world), sc.seed)
    b = world.blocks[0]
    # A 1-cell-wide transect across the block's south edge, from the road into the block.
    origin = np.array([(b.x0 + b.x1) / 2, b.y0 - 1.0])
    gt = world_class_grid(world, origin, (30, 1), 0.1)[:, 0]
    assert gt[0] == 1  # road
    curb_rows = np.flatnonzero(gt == CURB_ID)
    assert curb_rows.size in (1, 2, 3)  # a 15 cm curb strip at 0.1 m cells
    assert 8 <= curb_rows[0] <= 11  # at the block edge, 1 m in
    assert gt[curb_rows[-1] + 2] in FREE_SPACE_IDS  # the sidewalk behind it
