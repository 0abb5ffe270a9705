"""Obstacles gone from a cell in view: a cell the LiDAR sees that has taken no high return for
``gone_after_s`` forgets the walker who once stood in it; walls, posts and curbs in view stay,
and cells out of view keep what they hold."""

from __future__ import annotations

import numpy as np
import pytest

from planning.mapper_eval import SyntheticStreet, evaluate_against_ground_truth
from planning.traversability import TraversabilityConfig, TraversabilityMapper
from tests.planning._scenes import ground_wall_post

ROBOT_Y = 1.8
# A walker 5.5 m ahead of the robot, beyond the ray clearing's reach (4 m): ground returns land
# in its cells now and then, and those at its rim mix leg returns with ground ones.
WALKER = np.array([[11.5, 1.2, 0.3, 1.7]])
SCAN_S = 0.1


def _pose(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def _run(street: SyntheticStreet, stamped: bool, cfg: TraversabilityConfig | None = None):
    """The robot stands at x = 6 while the walker stands 1.5 s, then 8 s after it has left."""
    mapper = TraversabilityMapper(cfg or TraversabilityConfig())
    sensor = np.array([6.0, ROBOT_Y, street.curb_height_m + 0.45])
    pose = _pose(6.0, ROBOT_Y, street.curb_height_m)
    for f in range(95):
        agents = WALKER if f < 15 else None  # 20k returns a scan, as the Mid-360 gives
        scan = street.scan(sensor, n_points=20_000, frame=f, max_range_m=15.0, agents=agents)
        stamp = 100.0 + f * SCAN_S if stamped else None
        mapper.update(scan.points, pose, sensor_xyz_m=sensor, stamp_s=stamp)
    return mapper


def _walker_cells(layers) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = layers.cell_centers()
    gx, gy = np.meshgrid(xs, ys)
    return np.nonzero(np.hypot(gx - WALKER[0, 0], gy - WALKER[0, 1]) <= WALKER[0, 2] + 0.1)


def test_a_departed_walker_beyond_the_ray_clearing_is_forgotten() -> None:
    # Each run gets a street of its own: its scans draw noise from the street's generator.
    street = SyntheticStreet(seed=4)
    old = _run(SyntheticStreet(seed=4), stamped=False).local_layers("geometry")
    cells = _walker_cells(old)
    # Without stamps (the rule off) the walker's rim stays an obstacle 8 s after he left: the
    # ground returns landing there only slowly smooth a cell that mixed leg and ground returns
    # (7 of its 52 cells; 14 when the ground at an obstacle's foot is an obstacle too).
    assert np.count_nonzero(old.cost[cells] >= 1.0) >= 5
    mapper = _run(street, stamped=True)
    lay = mapper.local_layers("geometry")
    assert mapper.cells_gone >= 3
    assert not np.any(lay.cost[cells] >= 1.0)
    z = lay.elevation_m[cells]
    assert np.all(~np.isfinite(z) | (np.abs(z - street.curb_height_m) < 0.05))
    off = _run(SyntheticStreet(seed=4), True, cfg=TraversabilityConfig(gone_after_s=None))
    assert off.cells_gone == 0
    np.testing.assert_array_equal(off.local_layers("geometry").cost, old.cost)


def test_walls_posts_and_curbs_in_view_stay() -> None:
    """The robot stands 20 s on a street with no walker: what the scans see stays, and the map
    is the one the same scans make without the rule."""
    street = SyntheticStreet(seed=2)
    sensor = np.array([6.0, ROBOT_Y, street.curb_height_m + 0.45])
    pose = _pose(6.0, ROBOT_Y, street.curb_height_m)
    scans = [street.scan(sensor, n_points=12_000, frame=f, max_range_m=20.0) for f in range(40)]
    out = {}
    for stamped in (False, True):
        mapper = TraversabilityMapper()
        for rep in range(5):  # 20 s of scans
            for f, scan in enumerate(scans):
                stamp = (rep * len(scans) + f) * 0.5 if stamped else None
                mapper.update(scan.points, pose, sensor_xyz_m=sensor, stamp_s=stamp)
        out[stamped] = mapper.local_layers("geometry")
    a, b = out[False], out[True]
    gt = street.class_grid(a.origin_xy_m, a.shape, a.resolution_m)
    ma = evaluate_against_ground_truth({"geometry": a}, gt, a.origin_xy_m, a.resolution_m)
    mb = evaluate_against_ground_truth({"geometry": b}, gt, b.origin_xy_m, b.resolution_m)
    ga, gb = ma["grid"]["geometry"], mb["grid"]["geometry"]
    assert ga["curb_recall"] > 0.5
    assert gb["curb_recall"] >= ga["curb_recall"] - 0.01
    assert gb["curb_precision"] >= ga["curb_precision"] - 0.01
    lethal_a = np.isfinite(a.cost) & (a.cost >= 1.0)
    lethal_b = np.isfinite(b.cost) & (b.cost >= 1.0)
    assert np.count_nonzero(lethal_a & ~lethal_b) <= 0.01 * np.count_nonzero(lethal_a)


def test_a_post_in_view_stays_and_a_wall_out_of_view_keeps_what_it_holds() -> None:
    ground, wall, post = ground_wall_post((5.0, -1.0))
    mapper = TraversabilityMapper()
    origin = np.array([0.12, 0.0, 0.48])
    for f in range(10):
        mapper.update(
            np.vstack([ground, wall, post]), _pose(0, 0, 0), sensor_xyz_m=origin, stamp_s=f * 0.1
        )
    # Then 10 s of scans that see only the post and the ground short of the wall (the wall is
    # hidden): the post is hit high in every scan, and no return lands in the wall's cells.
    near = ground[np.abs(ground[:, 0]) < 6.0]
    for f in range(10, 110):
        mapper.update(np.vstack([near, post]), _pose(0, 0, 0), sensor_xyz_m=origin, stamp_s=f * 0.1)
    lay = mapper.local_layers("geometry")
    iy, ix = lay.cell_of(np.array([[5.0, -1.0], [7.55, 0.0], [7.55, 3.0]]))
    assert np.all(lay.elevation_m[iy, ix] > 0.4)
    assert np.all(lay.cost[iy, ix] >= 1.0)
    assert mapper.cells_gone == 0


@pytest.mark.parametrize("stamp", [float("nan"), float("inf")])
def test_a_stamp_that_is_not_finite_changes_nothing(stamp: float) -> None:
    street = SyntheticStreet(seed=4)
    mapper = TraversabilityMapper()
    sensor = np.array([6.0, ROBOT_Y, street.curb_height_m + 0.45])
    scan = street.scan(sensor, n_points=4000, frame=0, max_range_m=15.0, agents=WALKER)
    res = mapper.update(scan.points, _pose(6.0, ROBOT_Y, street.curb_height_m), stamp_s=stamp)
    assert res.integrated and mapper.cells_gone == 0


def _stand_and_leave(pipe) -> list[np.ndarray]:
    """A walker stands in view from the first scan for 15 scans, then is gone for 80; the
    geometry cost at his cells after scans 5, 14 and 94."""
    street = SyntheticStreet(seed=4)
    sensor = np.array([6.0, ROBOT_Y, street.curb_height_m + 0.45])
    pose = _pose(6.0, ROBOT_Y, street.curb_height_m)
    pose[:3, 3] = pose[:3, 3] - (pipe.sensor_origin(pose) - sensor)
    costs = []
    for f in range(95):
        agents = WALKER if f < 15 else None
        scan = street.scan(sensor, n_points=20_000, frame=f, max_range_m=15.0, agents=agents)
        stamp = (f + 1) * 100_000_000
        pipe.add_pose(stamp, pose)
        pipe.process_scan(stamp, scan.points)
        if f in (5, 14, 94):
            lay = pipe.grid.local_layers("geometry")
            costs.append(lay.cost[_walker_cells(lay)])
    return costs


def test_the_mapper_pipeline_forgets_a_walker_who_left() -> None:
    """The mapper process's pipeline passes each LiDAR scan's stamp on (the depth camera's
    frames it does not: cut at a height, they would show walls as low). The walker is not
    found by his shape here (``AgentTrackerConfig.person_min_height_m`` off): what the map
    forgets is an obstacle that was not known to walk."""
    from planning.agents import AgentTrackerConfig
    from planning.mapper_node import MapperConfig, MapperPipeline

    pipe = MapperPipeline(MapperConfig(agents=AgentTrackerConfig(person_min_height_m=None)))
    during, _, after = _stand_and_leave(pipe)
    assert np.any(during >= 1.0)  # he was an obstacle while he stood
    assert pipe.grid.cells_gone >= 3
    assert not np.any(after >= 1.0)


def test_a_walker_found_by_his_shape_never_enters_the_map() -> None:
    # standing in view from the first scan, over ground never seen free, he is a person by
    # his shape: his returns, his feet's included, stay out of the static map, before and
    # after he goes
    from planning.mapper_node import MapperConfig, MapperPipeline

    pipe = MapperPipeline(MapperConfig())
    for cost in _stand_and_leave(pipe):
        assert not np.any(cost >= 1.0)
    assert len(pipe.last_agents) == 0  # gone, and his track with him
