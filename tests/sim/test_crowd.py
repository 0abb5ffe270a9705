"""Pedestrians who cannot get through turn back instead of standing pinned for good."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from stack.drivers.sim.config import CrowdConfig
from stack.drivers.sim.crowd import Crowd


def _blocked_walk(cfg: CrowdConfig, seconds: float) -> tuple[Crowd, list[float]]:
    """One pedestrian on a 20 m walk from node 0 to node 1, with a wall across it at x = 5
    (the social force's walls push back harder than the goal pulls, so the model alone
    holds it there). Returns the crowd and the pedestrian's x each second."""
    world = SimpleNamespace(
        walk_nodes=np.array([[0.0, 0.0], [20.0, 0.0]]),
        walk_edges=[(0, 1)],
        obstacle_segments=np.array([[5.0, -3.0, 5.0, 3.0]]),
    )
    far = np.array([100.0, 100.0])  # the robot, out of the way
    crowd = Crowd(cfg, world, np.random.default_rng(3), 1, far)
    crowd.pos[:] = [[1.0, 0.0]]
    crowd.psf.peds.state[0, 0:2] = [1.0, 0.0]
    crowd.psf.peds.state[0, 4:6] = world.walk_nodes[1]
    crowd.prev[:], crowd.target[:] = 0, 1
    crowd._nearest_m[:] = 19.0
    xs = []
    for k in range(round(seconds * cfg.rate_hz)):
        crowd.step(far, np.zeros(2))
        if (k + 1) % round(cfg.rate_hz) == 0:
            xs.append(float(crowd.pos[0, 0]))
    return crowd, xs


def test_a_pinned_pedestrian_turns_back() -> None:
    pinned, xs = _blocked_walk(CrowdConfig(count=1, turn_back_after_s=None), 20.0)
    assert pinned.turned_back == 0
    assert 3.5 < xs[-1] < 5.0 and abs(xs[-1] - xs[9]) < 0.2  # stands at the wall
    crowd, xs = _blocked_walk(CrowdConfig(count=1), 20.0)
    assert crowd.turned_back >= 1
    assert int(crowd.target[0]) == 0 and xs[-1] < 2.5  # walked back towards node 0
    assert max(xs) < 5.0  # and never through the wall


def test_turn_back_config_is_checked() -> None:
    import pydantic
    import pytest

    with pytest.raises(pydantic.ValidationError, match="turn_back_after_s"):
        CrowdConfig(turn_back_after_s=0.0)
