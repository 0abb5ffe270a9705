"""Standoff poses prefer ground the camera has seen as free space over ground known only to
the LiDAR (a flat patch the camera has not looked at yet is as often grass as walkway)."""

from __future__ import annotations

import numpy as np

from planning.goals import GoalConfig, standoff_pose
from tests.planning.test_goals import make_grid
from tests.planning.test_standoff import make_object


def _grid_with_an_unseen_side():
    # open ground; the door at (5, 5); the robot west of it. West of the door the ground is
    # known only from geometry (free-space log-odds NaN), north of it the camera saw walkway.
    untrav = np.zeros((100, 100), dtype=bool)
    grid = make_grid(untrav)
    fr = np.full(untrav.shape, np.nan, np.float32)
    fr[55:, :] = 2.0  # y >= 5.5: seen free
    grid.free_space_logodds = fr
    return grid


def test_standoff_prefers_cells_seen_free() -> None:
    grid = _grid_with_an_unseen_side()
    door = make_object(5.0, 5.0)
    robot = np.array([1.0, 5.0])
    pose = standoff_pose(door, robot, grid, GoalConfig())
    assert pose is not None
    ix, iy = np.floor(pose[:2] / 0.1).astype(int)
    assert grid.free_space_logodds[iy, ix] > 0
    # without the preference the pose faces the robot's side, on the unseen ground
    plain = standoff_pose(door, robot, grid, GoalConfig(prefer_seen_free=False))
    assert plain is not None
    ix, iy = np.floor(plain[:2] / 0.1).astype(int)
    assert not np.isfinite(grid.free_space_logodds[iy, ix])
    assert plain[0] < 5.0 and abs(plain[1] - 5.0) < 0.5


def test_without_seen_free_cells_the_choice_is_unchanged() -> None:
    grid = _grid_with_an_unseen_side()
    grid.free_space_logodds = np.full(grid.cost.shape, np.nan, np.float32)
    door = make_object(5.0, 5.0)
    robot = np.array([1.0, 5.0])
    a = standoff_pose(door, robot, grid, GoalConfig())
    b = standoff_pose(door, robot, grid, GoalConfig(prefer_seen_free=False))
    np.testing.assert_allclose(a, b)
