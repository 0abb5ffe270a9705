"""The planner's signed distance keeps the curb margin from curbs and drop edges and the smaller
``standing_margin_m`` from what stands tall (walls): in corridor_crowd's corridor as the map
holds it, the robot's centre may keep right of the walkers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from planning.global_planner import GlobalPlanner, keep_right
from planning.planner_node import PlannerNodeConfig, with_relief
from stack.config import ConfigError
from tests.planning.test_goals import make_grid

RES = 0.1
N_Y, N_X = 40, 160  # y 0..4 m, x 0..16 m; the corridor's axis at y = 2 m


def corridor(kind: str, cells: float = 0.75):
    """A corridor along x whose lethal cells begin ``cells`` m either side of y = 2 m; beyond
    them a 2 m wall, a curb (0.15 m, the sidewalk beyond at that height) or the edge of a
    0.5 m drop (the cells beyond lower than the floor), per ``kind``."""
    y = (np.arange(N_Y) + 0.5) * RES - 2.0
    side = np.abs(y) >= cells
    untrav = np.repeat(side[:, None], N_X, axis=1)
    elev = np.zeros(untrav.shape, np.float32)
    curb = np.zeros(untrav.shape, np.float32)
    edge = np.repeat((side & (np.abs(y) < cells + 2 * RES))[:, None], N_X, axis=1)
    if kind == "wall":
        elev[untrav] = 2.0
    elif kind == "curb":
        elev[untrav] = 0.15
        curb[edge] = 1.0
        untrav = edge
    elif kind == "drop":
        elev[untrav] = -0.5
        untrav = edge
        elev[edge] = 0.0  # the edge is level with the floor, the ground beyond it is lower
    grid = dataclasses.replace(make_grid(untrav), elevation_m=elev, curb=curb)
    return grid


def band(grid, margin_m: float) -> tuple[float, float]:
    """The y range (about the axis) of the corridor's cells at x = 8 m whose clearance is
    ``margin_m``."""
    y = (np.arange(N_Y) + 0.5) * RES - 2.0
    ok = (grid.signed_distance_m[:, 80] >= margin_m) & (np.abs(y) < 0.75)
    return float(y[ok].min()), float(y[ok].max())


def test_walls_keep_the_standing_margin_curbs_and_drops_the_curb_margin() -> None:
    cfg = PlannerNodeConfig()
    curb_margin = cfg.global_planner.curb_margin_m
    assert cfg.standing_margin_m is not None and cfg.standing_margin_m < curb_margin
    off = PlannerNodeConfig(standing_margin_m=None)
    for kind in ("curb", "drop"):
        lo, hi = band(with_relief(corridor(kind), cfg.relief), curb_margin)
        assert lo >= -0.75 + curb_margin - 1e-6 and hi <= 0.75 - curb_margin + 1e-6, kind
    walls = with_relief(corridor("wall"), cfg.relief)
    lo, hi = band(walls, curb_margin)
    room = 0.75 - cfg.standing_margin_m
    assert lo == pytest.approx(-room + RES / 2, abs=1e-6)
    assert hi == pytest.approx(room - RES / 2, abs=1e-6)
    lo_off, _ = band(with_relief(corridor("wall"), off.relief), curb_margin)
    assert lo_off > -0.75 + curb_margin - RES  # without it: the curb margin from the walls
    assert np.all(walls.signed_distance_m[corridor("wall").cost >= 1.0] < 0)


def test_keep_right_puts_the_robot_clear_of_the_axis_between_walls() -> None:
    """Walkers keep 0.3 m right of the axis; with the walls' smaller margin the path the MPC
    tracks keeps right by 0.3 m too, and the global planner finds the corridor passable."""
    cfg = PlannerNodeConfig()
    walls = with_relief(corridor("wall"), cfg.relief)
    plain = with_relief(corridor("wall"), PlannerNodeConfig(standing_margin_m=None).relief)
    path = np.c_[np.arange(1.0, 15.0, RES), np.full(140, 2.0)]
    clearance = max(cfg.keep_right_clearance_m, cfg.global_planner.curb_margin_m)
    shifted = {}
    for name, g in (("walls", walls), ("plain", plain)):
        out = keep_right(
            path,
            g.cost,
            g.signed_distance_m,
            RES,
            np.zeros(2),
            offset_m=cfg.keep_right_m,
            clearance_m=clearance,
            below_width_m=cfg.keep_right_below_width_m,
            taper_m=cfg.keep_right_taper_m,
        )
        shifted[name] = float(np.median(2.0 - out[40:100, 1]))
    assert shifted["walls"] >= 0.3 - 1e-6
    assert shifted["plain"] < 0.25
    plan = GlobalPlanner(cfg.global_planner).plan(
        walls.cost,
        walls.signed_distance_m,
        RES,
        np.zeros(2),
        np.array([1.0, 1.7]),
        np.array([15.0, 1.7]),
    )
    assert plan.ok


def test_a_standing_margin_beyond_the_curb_margin_is_refused() -> None:
    with pytest.raises((ConfigError, ValueError), match="standing_margin_m"):
        PlannerNodeConfig(standing_margin_m=0.6)


def test_an_unseen_gap_in_a_wall_stays_closed() -> None:
    """A 0.8 m stretch of the wall hidden from the sensors (unknown cells) is no way out of the
    corridor, with the relief (here 0.15 m) as without it: the relief counts on observed
    ground only. Seen, the same 0.8 m of floor (a doorway) is a way through with the relief
    only."""
    cfg, off = PlannerNodeConfig(standing_margin_m=0.3), PlannerNodeConfig(standing_margin_m=None)
    grid = corridor("wall")
    y = (np.arange(N_Y) + 0.5) * RES - 2.0
    wall = (np.abs(y) >= 0.75) & (np.abs(y) < 0.95)
    gap = np.ix_(wall & (y > 0), np.arange(76, 84))  # x 7.6-8.4 m
    cost = np.array(grid.cost)
    cost[np.abs(y) >= 0.95, :] = np.nan  # the world beyond the walls: never seen
    cost[gap] = np.nan
    planner = GlobalPlanner(cfg.global_planner)
    start, outside = np.array([8.0, 2.0]), np.array([8.05, 3.6])

    def way(c: np.ndarray, elev: np.ndarray, node: PlannerNodeConfig) -> bool:
        g = dataclasses.replace(grid, cost=c.astype(np.float32), elevation_m=elev)
        g = with_relief(g, node.relief, cost_changed=True)
        return planner.plan(g.cost, g.signed_distance_m, RES, np.zeros(2), start, outside).ok

    elev = np.array(grid.elevation_m)
    assert not way(cost, elev, cfg) and not way(cost, elev, off)
    seen, level = cost.copy(), elev.copy()
    seen[gap] = 0.1
    level[gap] = 0.0
    beyond = np.ix_(y >= 0.95, np.arange(60, 100))
    seen[beyond], level[beyond] = 0.1, 0.0
    assert way(seen, level, cfg) and not way(seen, level, off)
