"""Free-space ray clearing: beams that pass through a cell below its top forget a walker's
leftover returns, while curbs, posts and walls that the same scans hit stay."""

from __future__ import annotations

import numpy as np

from planning.mapper_eval import SyntheticStreet, evaluate_against_ground_truth
from planning.mapper_node import MapperConfig, MapperPipeline
from planning.traversability import TraversabilityConfig, TraversabilityMapper
from tests.planning._scenes import ground_wall_post

ROBOT_Y = 1.8
# A walker 2 m ahead-left of the robot on the near sidewalk: inside the LiDAR's ground blind
# zone (a -7 degree lowest beam from 0.45 m reaches the ground only 3.7 m away), so no ground
# return ever lands in its cells and the stale-surface restart cannot forget it.
WALKER = np.array([[8.0, 2.6, 0.3, 1.7]])
ON = TraversabilityConfig(ray_clear_range_m=6.0)  # beyond the default 4 m


def _pose(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def _run(
    street: SyntheticStreet,
    rays: bool,
    cfg: TraversabilityConfig | None = None,
    camera: bool = False,
):
    """The robot stands at x = 6 while the walker stands, then leaves.

    ``camera``: every return also gets a free-space probability, 0.9 on the ground and 0.05 on
    the walker (a person is not free space), as the camera's projection gives them.
    """
    mapper = TraversabilityMapper(cfg or ON)
    sensor = np.array([6.0, ROBOT_Y, street.curb_height_m + 0.45])
    pose = _pose(6.0, ROBOT_Y, street.curb_height_m)
    for f in range(12):
        agents = WALKER if f < 6 else None
        scan = street.scan(sensor, n_points=12_000, frame=f, max_range_m=15.0, agents=agents)
        free = np.where(scan.agent_ids >= 0, 0.05, 0.9) if camera else None
        mapper.update(scan.points, pose, free_prob=free, sensor_xyz_m=sensor if rays else None)
    return mapper


def _walker_cells(layers) -> tuple[np.ndarray, np.ndarray]:
    """The cells the walker's returns raised (on its near side, within a cell of its radius)."""
    xs, ys = layers.cell_centers()
    gx, gy = np.meshgrid(xs, ys)
    near = np.hypot(gx - WALKER[0, 0], gy - WALKER[0, 1]) <= WALKER[0, 2] + 0.1
    with np.errstate(invalid="ignore"):
        raised = near & (layers.elevation_m > 0.5)
    return np.nonzero(raised)


def test_beams_through_a_departed_walker_clear_its_cells() -> None:
    street = SyntheticStreet(seed=4)
    without = _run(street, rays=False).local_layers("geometry")
    cells = _walker_cells(without)
    # Without ray clearing the leftover stays an obstacle after the walker has gone.
    assert cells[0].size >= 8
    assert np.all(without.cost[cells] >= 1.0)
    mapper = _run(street, rays=True)
    lay = mapper.local_layers("geometry")
    assert mapper.cells_ray_cleared > 0
    z = lay.elevation_m[cells]
    # Each cell is unknown to geometry now, or back at the sidewalk's height.
    assert np.all(~np.isfinite(z) | (np.abs(z - street.curb_height_m) < 0.05))
    assert not np.any(lay.cost[cells] >= 1.0)


def test_the_walkers_non_free_labels_go_with_it() -> None:
    """Fused: the camera called the walker non-free; once beams pass through, the cells are
    not walls of unknown height with non-free labels (the leftover a waiting robot sees)."""
    street = SyntheticStreet(seed=4)
    without = _run(street, rays=False, camera=True).local_layers("fused")
    cells = _walker_cells(without)
    assert cells[0].size >= 8
    assert np.all(without.cost[cells] >= 1.0)
    assert np.all(without.free_space_logodds[cells] < -1.0)
    lay = _run(street, rays=True, camera=True).local_layers("fused")
    cost, fr = lay.cost[cells], lay.free_space_logodds[cells]
    assert np.count_nonzero(np.isfinite(cost)) >= 0.75 * cost.size  # the camera saw them
    assert not np.any(cost >= 1.0)
    assert np.all(fr[np.isfinite(fr)] >= 0.0)


def test_ray_clearing_keeps_curbs_and_the_static_street() -> None:
    """Driving the street (no walkers): the same curbs and obstacles with and without rays."""
    street = SyntheticStreet(seed=2)
    scans = []
    for f in range(30):
        x = 6.0 + 0.2 * f
        sensor = np.array([x, ROBOT_Y, street.curb_height_m + 0.45])
        scans.append((x, sensor, street.scan(sensor, n_points=12_000, frame=f, max_range_m=20.0)))
    out = {}
    for rays in (False, True):
        mapper = TraversabilityMapper(ON)
        for x, sensor, scan in scans:
            mapper.update(
                scan.points,
                _pose(x, ROBOT_Y, street.curb_height_m),
                sensor_xyz_m=sensor if rays else None,
            )
        out[rays] = mapper.local_layers("geometry")
        cleared = mapper.cells_ray_cleared
    assert cleared <= 5  # a static street gives the beams (almost) nothing to clear
    a, b = out[False], out[True]
    gt = street.class_grid(a.origin_xy_m, a.shape, a.resolution_m)
    ma = evaluate_against_ground_truth({"geometry": a}, gt, a.origin_xy_m, a.resolution_m)["grid"]
    mb = evaluate_against_ground_truth({"geometry": b}, gt, b.origin_xy_m, b.resolution_m)["grid"]
    ga, gb = ma["geometry"], mb["geometry"]
    assert gb["curb_recall"] >= ga["curb_recall"] - 0.01
    assert gb["curb_precision"] >= ga["curb_precision"] - 0.01
    # Every untraversable cell without rays is still untraversable (or next to one).
    lethal_a = np.isfinite(a.cost) & (a.cost >= 1.0)
    lethal_b = np.isfinite(b.cost) & (b.cost >= 1.0)
    from scipy import ndimage

    kept = ndimage.binary_dilation(lethal_b, np.ones((3, 3), bool))
    assert np.count_nonzero(lethal_a & ~kept) <= 0.01 * np.count_nonzero(lethal_a)


def test_a_post_hit_by_the_scan_is_never_cleared() -> None:
    ground, wall, post = ground_wall_post((3.0, -1.0))
    mapper = TraversabilityMapper(ON)
    origin = np.array([0.12, 0.0, 0.48])
    for _ in range(6):
        mapper.update(np.vstack([ground, wall, post]), _pose(0, 0, 0), sensor_xyz_m=origin)
    lay = mapper.local_layers("geometry")
    iy, ix = lay.cell_of(np.array([[3.0, -1.0], [7.55, 0.0]]))
    assert np.all(lay.elevation_m[iy, ix] > 0.4)
    assert np.all(lay.cost[iy, ix] >= 1.0)


def test_ray_clearing_off_and_the_pipeline_sensor_origin() -> None:
    street = SyntheticStreet(seed=4)
    off = _run(street, rays=True, cfg=TraversabilityConfig(ray_clear_range_m=None))
    assert off.cells_ray_cleared == 0
    pipe = MapperPipeline(MapperConfig())
    T = _pose(1.0, 2.0, 0.1)
    T[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # facing +y
    np.testing.assert_allclose(pipe.sensor_origin(T), [1.0, 2.12, 0.58])
    pipe.T_base_lidar = _pose(0.2, 0.0, 0.5)
    np.testing.assert_allclose(pipe.sensor_origin(T), [1.0, 2.2, 0.6])


# A knee-high thing 0.75 m ahead of the robot, where the lowest beam passes 0.36 m up: it is
# hit only from there to its top, and no ground return ever lands in its cells.
SHORT_X = 6.75


def _stand_by_short(
    street: SyntheticStreet, cfg: TraversabilityConfig, present: int, frames: int, timed: bool
):
    """The robot stands at x = 6; the short thing stands for ``present`` of ``frames`` scans
    (10 Hz), then goes. Returns the geometry layers and the mapper."""
    mapper = TraversabilityMapper(cfg)
    sensor = np.array([6.0, ROBOT_Y, street.curb_height_m + 0.45])
    pose = _pose(6.0, ROBOT_Y, street.curb_height_m)
    thing = np.array([[SHORT_X, ROBOT_Y, 0.2, street.curb_height_m + 0.45]])
    for f in range(frames):
        agents = thing if f < present else None
        scan = street.scan(sensor, n_points=12_000, frame=f, max_range_m=15.0, agents=agents)
        stamp = 100.0 + 0.1 * f if timed else None
        mapper.update(scan.points, pose, sensor_xyz_m=sensor, stamp_s=stamp)
    return mapper.local_layers("geometry"), mapper


def _raised(layers, street: SyntheticStreet) -> np.ndarray:
    """Heights above the sidewalk (NaN: unknown to geometry)."""
    return layers.elevation_m - street.curb_height_m


def test_beams_grazing_a_departed_low_trace_clear_it_slowly() -> None:
    street = SyntheticStreet(seed=4)
    cfg = TraversabilityConfig()
    there, _ = _stand_by_short(street, cfg, 6, 6, timed=True)
    # Without the slow rule the trace stays: the beams pass it 0.36-0.45 m up, within the
    # instant rule's margin of its top.
    off, _ = _stand_by_short(
        street, cfg.model_copy(update={"ray_pass_after_s": None}), 6, 50, timed=True
    )
    xs, ys = there.cell_centers()
    near = np.hypot(xs[None, :] - SHORT_X, ys[:, None] - ROBOT_Y) <= 0.3
    with np.errstate(invalid="ignore"):
        cells = np.nonzero(near & (_raised(there, street) > 0.3) & (_raised(off, street) > 0.3))
    assert cells[0].size >= 5  # what it raised, and stays without the rule

    def still_there(lay) -> bool:
        with np.errstate(invalid="ignore"):
            return bool(np.count_nonzero(_raised(lay, street)[cells] > 0.3) >= 5)

    def gone(lay) -> bool:
        z = _raised(lay, street)[cells]
        return bool(np.all(~np.isfinite(z) | (np.abs(z) < 0.05)))

    # With it, once nothing has hit them for ray_pass_after_s (3 s of the 4.4 s since).
    lay, mapper = _stand_by_short(street, cfg, 6, 50, timed=True)
    assert cells[0].size <= mapper.cells_ray_cleared <= cells[0].size + 3
    assert gone(lay)
    # Too soon (2 s after it went), it still stands.
    assert still_there(_stand_by_short(street, cfg, 6, 26, timed=True)[0])
    # A thing that stays is hit scan after scan, and stays.
    assert still_there(_stand_by_short(street, cfg, 50, 50, timed=True)[0])
    # Without scan stamps (a depth camera's points) the slow rule does not run.
    assert still_there(_stand_by_short(street, cfg, 6, 50, timed=False)[0])
