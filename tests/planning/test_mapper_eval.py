"""The mapper against simulator ground truth: a short in-process run on a held-out world.

The semantics are the shipped student's free-space output on the rendered frames (what the
perception process publishes); the same frames' ground-truth semantic images feed a second
grid, the upper-bound reference.
"""

from __future__ import annotations

# torch (imported by the student's loader) must load before MuJoCo's OSMesa renderer.
import perception.export  # noqa: F401  isort: skip

import numpy as np
import pytest

from planning.mapper_eval import SimEvalConfig, run_sim_evaluation, world_class_grid
from stack.drivers.sim.classes import CURB_ID, FREE_SPACE_IDS
from stack.paths import MODELS_DIR

STUDENT = MODELS_DIR / "student_trimmed.onnx"


@pytest.fixture(scope="module")
def short_run() -> dict:
    if not STUDENT.exists():
        pytest.skip(f"no shipped student at {STUDENT}")
    # narrow_walks is neither the synthetic street the fusion rules were first tuned on nor
    # the campus the student was trained on.
    cfg = SimEvalConfig(
        scenario="narrow_sidewalks",
        duration_s=5.0,
        camera_rate_hz=2.0,
        crowd_count=6,
        ground_truth_reference=True,
    )
    return run_sim_evaluation(cfg)


def test_grid_scores_with_student_semantics(short_run) -> None:
    g = short_run["grid"]
    assert set(g) == {"geometry", "semantics", "fused"}
    for mode, m in g.items():
        assert m["observed_cells_common"] > 1000, (mode, m)
        assert m["gt_curb_cells_common"] > 20, (mode, m)
        assert 0.0 <= m["traversable_iou_common"] <= 1.0
    run = short_run["run"]
    assert run["semantics"] == "student" and run["student_free_iou"] > 0.6, run
    assert run["scans"] >= 45 and run["points_labelled_fraction"] > 0.01
    # The student's free space separates walkways from lawns; geometry finds the curbs.
    assert g["semantics"]["traversable_iou_common"] > g["geometry"]["traversable_iou_common"]
    assert g["geometry"]["curb_recall_common"] > 0.5, g["geometry"]
    # Fused keeps the curbs of geometry (and drops some of its false ones: the student's free
    # space argues against steps on walls and lawns) and the free space of the student.
    assert g["fused"]["curb_f1_common"] > g["geometry"]["curb_f1_common"], g
    assert g["fused"]["curb_recall_common"] >= g["geometry"]["curb_recall_common"], g
    assert g["fused"]["curb_f1_common"] > g["semantics"]["curb_f1_common"]
    assert g["fused"]["traversable_iou_common"] > g["geometry"]["traversable_iou_common"]
    assert g["fused"]["traversable_iou_common"] > 0.7, g["fused"]


def test_ground_truth_semantics_reference(short_run) -> None:
    ref = short_run["grid_gt_semantics"]
    g = short_run["grid"]
    # The same cells: geometry rows agree, and perfect curb labels make semantics strong.
    assert ref["geometry"]["observed_cells_common"] == g["geometry"]["observed_cells_common"]
    assert ref["semantics"]["curb_precision_common"] > 0.8, ref["semantics"]
    assert ref["fused"]["curb_f1_common"] > ref["geometry"]["curb_f1_common"]
    assert ref["fused"]["traversable_iou_common"] > ref["geometry"]["traversable_iou_common"]


def test_agents_and_objects_are_scored(short_run) -> None:
    a = short_run["agents"]
    assert a["matches"] > 0 and a["position_error_mean_m"] < 0.5, a
    assert a["id_switches"] <= 2
    # those within 1.5 m of the robot are among them, the same tracks scored against them
    near = short_run["agents_near"]
    assert near["truth_positions"] <= a["truth_positions"] and near["matches"] <= a["matches"]
    # and by their distance from the robot: the bins hold the walkers in range, all matched
    # ones among the tracks' matches
    bins = short_run["agents_by_range"]
    assert [(b["from_m"], b["to_m"]) for b in bins] == [(0.0, 1.2), (1.2, 2.5), (2.5, 8.0)]
    assert sum(b["truth_positions"] for b in bins) == a["truth_positions"]
    assert sum(b["matches"] for b in bins) == a["matches"]
    for b in bins:
        assert not b["matches"] or abs(b["radial_error_m_p50"]) <= b["error_m_p50"] + 1e-9
    objs = short_run["objects"]
    assert objs, "no object instance was seen"
    errs = [
        o["localisation_error_mean_m"]
        for o in objs.values()
        if np.isfinite(o["localisation_error_mean_m"])
    ]
    assert errs and max(errs) < 2.0, objs


def test_world_class_grid_rasterises_curbs_walks_and_walls() -> None:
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
    # A cell centre inside a wall box (the ray starts inside it) takes the wall's class.
    from stack.drivers.sim.classes import class_id

    wall = class_id("wall")
    walls = [g for g in world.geoms.values() if g.class_id == wall]
    assert walls, "the world has walls"
    import mujoco

    model = mujoco.MjModel.from_xml_string(
        f"<mujoco><asset>{world.asset_xml}</asset><worldbody>{world.body_xml}</worldbody></mujoco>"
    )
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    lut = {
        i: world.geoms.get(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, i) or "")
        for i in range(model.ngeom)
    }
    g = next(
        i
        for i, info in lut.items()
        if info is not None
        and info.class_id == wall
        and model.geom_type[i] == mujoco.mjtGeom.mjGEOM_BOX
        and data.geom_xpos[i][2] - model.geom_size[i][2]
        < 1.0
        < data.geom_xpos[i][2] + model.geom_size[i][2]
    )
    c = data.geom_xpos[g][:2]
    assert world_class_grid(world, c - 0.05, (1, 1), 0.1)[0, 0] == wall
