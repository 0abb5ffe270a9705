"""The scripted driver yields to people in its lane; people slide around a robot, never into it."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from stack.drivers.sim.config import RouteConfig
from stack.drivers.sim.crowd import Crowd
from stack.drivers.sim.simulator import yield_scale

ROUTE = RouteConfig(yield_distance_m=2.5, stop_distance_m=1.0, yield_half_width_m=0.7)


def test_yield_scale_only_for_people_ahead_in_the_lane() -> None:
    xy = np.zeros(2)
    assert yield_scale(xy, 0.0, np.array([[5.0, 0.0]]), ROUTE) == 1.0  # far ahead
    assert yield_scale(xy, 0.0, np.array([[-1.2, 0.0]]), ROUTE) == 1.0  # behind
    assert yield_scale(xy, 0.0, np.array([[1.5, 1.5]]), ROUTE) == 1.0  # beside the lane
    assert yield_scale(xy, 0.0, np.array([[0.9, 0.1]]), ROUTE) == 0.0  # inside stop distance
    half = yield_scale(xy, 0.0, np.array([[1.75, -0.3], [4.0, 0.0]]), ROUTE)
    assert np.isclose(half, 0.5)
    # heading +y: the same person straight ahead now
    assert yield_scale(xy, np.pi / 2, np.array([[0.0, 1.75]]), ROUTE) == np.float64(0.5)


def _crowd(pos: np.ndarray) -> SimpleNamespace:
    """The parts of a ``Crowd`` its keep-out reads, in open ground (no walls)."""
    return SimpleNamespace(
        cfg=SimpleNamespace(robot_keep_out_m=0.85, radius_m=0.25),
        world=SimpleNamespace(obstacle_segments=np.zeros((0, 4))),
        n=len(pos),
        pos=pos.copy(),
    )


def test_pedestrians_slide_around_the_robot_and_never_get_closer() -> None:
    robot = np.zeros(2)
    pos = np.array([[0.8, 0.0], [0.6, 0.5], [5.0, 0.0]])
    step = np.array([[-0.1, 0.0], [-0.1, 0.05], [-0.1, 0.0]])  # all walking towards -x
    st = np.zeros((3, 7))
    st[:, 0:2] = pos + step
    st[:, 2:4] = step / 0.1
    crowd = _crowd(pos)
    Crowd._keep_out_of_robot(crowd, st, robot)
    d_old = np.linalg.norm(pos - robot, axis=1)
    d_new = np.linalg.norm(st[:, 0:2] - robot, axis=1)
    assert np.all(d_new[:2] >= d_old[:2] - 1e-12)
    assert np.allclose(st[2, 0:2], pos[2] + step[2])  # far away: untouched
    # the head-on walker does not freeze: they sidestep to their right (+y when facing -x)
    moved = st[0, 0:2] - pos[0]
    assert np.linalg.norm(moved) > 0.03 and moved[1] > 0
    # the oblique walker keeps its tangential motion
    assert np.linalg.norm(st[1, 0:2] - pos[1]) > 0.03
