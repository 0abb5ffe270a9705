"""The crowd: pedestrians who cannot get through turn back instead of standing pinned for good;
those who meet in a corridor pass each other, each keeping to its right."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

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
    assert min(xs[9:]) < 2.5  # walked back towards node 0
    assert max(xs) < 5.0  # and never through the wall


def test_turn_back_config_is_checked() -> None:
    import pydantic

    with pytest.raises(pydantic.ValidationError, match="turn_back_after_s"):
        CrowdConfig(turn_back_after_s=0.0)


def _corridor(length_m: float = 20.0, width_m: float = 1.8) -> SimpleNamespace:
    """A walk edge along the axis of a corridor walled on both sides."""
    h = width_m / 2
    return SimpleNamespace(
        walk_nodes=np.array([[0.0, 0.0], [length_m, 0.0]]),
        walk_edges=[(0, 1)],
        obstacle_segments=np.array([[0.0, -h, length_m, -h], [0.0, h, length_m, h]]),
    )


def test_the_wall_force_counts_each_wall_once() -> None:
    """factor * exp(-gap / sigma) from the nearer wall (the other is out of reach), whatever
    the wall's length: PySocialForce's own force summed it over points every 0.1 m."""
    far = np.array([100.0, 100.0])
    crowd = Crowd(CrowdConfig(count=1), _corridor(width_m=3.0), np.random.default_rng(0), 1, far)
    wall = next(f for f in crowd.psf.forces if type(f).__name__ == "ObstacleForce")
    for y in (0.5, 0.8, 1.0):
        crowd.psf.peds.state[0, 0:2] = [8.0, y]
        gap = 1.5 - y - crowd.cfg.radius_m
        near = 10.0 * np.exp(-gap / 0.2)
        far_wall = 10.0 * np.exp(-(1.5 + y - crowd.cfg.radius_m) / 0.2)
        fx, fy = wall.get_force()[0]
        assert abs(fx) < 1e-9
        assert fy == pytest.approx(far_wall - near, rel=1e-6)


def _meet_head_on(cfg: CrowdConfig, seconds: float) -> tuple[Crowd, np.ndarray]:
    """Two pedestrians on a 20 m corridor 1.8 m wide, starting 10 m apart on its axis and
    walking towards each other. Returns the crowd and their x each 0.1 s (steps, 2)."""
    world = _corridor()
    far = np.array([100.0, 100.0])
    crowd = Crowd(cfg, world, np.random.default_rng(5), 1, far)
    start = np.array([[5.0, 0.0], [15.0, 0.0]])
    crowd.pos[:] = start
    crowd.psf.peds.state[:2, 0:2] = start
    crowd.psf.peds.state[:2, 2:4] = [[1.0, 0.0], [-1.0, 0.0]]
    crowd.prev[:], crowd.target[:] = [0, 1], [1, 0]
    crowd._nearest_m[:] = [15.0, 15.0]
    xs = []
    for _ in range(round(seconds * cfg.rate_hz)):
        crowd.step(far, np.zeros(2))
        xs.append(crowd.pos[:, 0].copy())
    return crowd, np.array(xs)


def test_pedestrians_who_meet_in_a_corridor_pass_each_other_on_their_right() -> None:
    cfg = CrowdConfig(count=2, speed_mps=(1.0, 1.0))
    crowd, xs = _meet_head_on(cfg, 12.0)
    assert crowd.turned_back == 0
    passed = np.flatnonzero(xs[:, 0] > xs[:, 1])
    assert len(passed) and xs[-1, 0] > 12.0 and xs[-1, 1] < 8.0  # past each other, walking on
    # each on its own right of the axis as they passed
    k = passed[0]
    crowd2, _ = _meet_head_on(cfg, (k + 1) / cfg.rate_hz)
    assert crowd2.pos[0, 1] < -0.1 and crowd2.pos[1, 1] > 0.1


def test_lane_config_is_checked() -> None:
    import pydantic

    with pytest.raises(pydantic.ValidationError, match="lane_offset_m"):
        CrowdConfig(lane_offset_m=-0.1)
    with pytest.raises(pydantic.ValidationError, match="lane_lookahead_m"):
        CrowdConfig(lane_lookahead_m=0.0)


def test_a_walker_reaches_a_node_the_robot_stands_at_at_its_keep_out() -> None:
    """The robot stands 0.4 m from the corridor's end node; the walker heading there can come
    no nearer than the keep-out (0.85 m from the robot) and arrives there, turning for the
    other end, instead of standing at the robot until it turns back."""
    cfg = CrowdConfig(count=1, speed_mps=(1.0, 1.0))
    world = _corridor()
    robot = np.array([0.4, 0.0])
    crowd = Crowd(cfg, world, np.random.default_rng(2), 1, robot)
    crowd.pos[:] = [[5.0, 0.0]]
    crowd.psf.peds.state[0, 0:2] = [5.0, 0.0]
    crowd.psf.peds.state[0, 2:4] = [-1.0, 0.0]
    crowd.prev[:], crowd.target[:] = 1, 0
    crowd._nearest_m[:] = 5.0
    for _ in range(round(8.0 * cfg.rate_hz)):
        crowd.step(robot, np.zeros(2))
        if int(crowd.target[0]) == 1:
            break
    assert int(crowd.target[0]) == 1 and crowd.turned_back == 0
    assert np.linalg.norm(crowd.pos[0] - robot) >= cfg.robot_keep_out_m - 0.05
    # with the robot 2 m from the node the walker must reach the node itself: it passes
    crowd = Crowd(cfg, world, np.random.default_rng(2), 1, np.array([2.0, -0.5]))
    crowd.pos[:] = [[5.0, 0.0]]
    crowd.psf.peds.state[0, 0:2] = [5.0, 0.0]
    crowd.prev[:], crowd.target[:] = 1, 0
    crowd._nearest_m[:] = 5.0
    for _ in range(round(8.0 * cfg.rate_hz)):
        crowd.step(np.array([2.0, -0.5]), np.zeros(2))
        if int(crowd.target[0]) == 1:
            break
    assert int(crowd.target[0]) == 1 and float(crowd.pos[0, 0]) < 1.0


def test_the_corridor_crowd_lets_a_robot_through_on_the_right_not_on_the_axis() -> None:
    """``bench/crowd_lane.py``: the crowd model alone lets a robot that keeps 0.3 m right of
    corridor_crowd's axis reach the second door's standoff band (7.1 m along) in well under
    the goal's 120 s; one on the axis, where walkers coming the other way cannot pass it,
    does not get there in that time."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "bench" / "crowd_lane.py"
    spec = importlib.util.spec_from_file_location("crowd_lane", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    sc, world = bench.corridor("corridor_crowd")
    made, t, least = bench.drive(sc, world, -0.3, 0.8, 2, 40.0, 20.0, 0.6, 7.1)
    assert t is not None and t < 40.0 and made > 7.1
    # nobody came nearer than the clearance the robot kept: walkers step round a robot
    assert least >= 0.8 - 0.05
    made, t, _ = bench.drive(sc, world, 0.0, 0.95, 0, 40.0, 20.0, 0.6, 7.1)
    assert t is None and made < 7.1
    with pytest.raises(SystemExit, match="does not walk a corridor"):
        bench.corridor("campus_crowd")


def test_walkers_who_sidestep_the_robot_stay_inside_the_corridor_walls() -> None:
    """The keep-out's sidestep (one walking straight at the robot steps to his right) never
    takes a walker through a wall: with the robot standing in corridor_crowd's 1.8 m
    corridor, 0.13 m right of its axis, every walker stays between the walls (+-0.9 m, less
    his radius). It pushed 10-12 of the 40 through them within 100 s before."""
    from stack.drivers.sim.config import load_scenario, load_world
    from stack.drivers.sim.world import build_world

    sc = load_scenario("corridor_crowd")
    world = build_world(load_world(sc.world), sc.seed)
    crowd = Crowd(sc.crowd, world, np.random.default_rng(0), 100, np.array([1.5, 0.0]))
    robot = np.array([3.5, -0.13])
    widest = 0.0
    for k in range(700):
        crowd.step(robot if k >= 200 else np.array([1.5, 0.0]), np.zeros(2))
        widest = max(widest, float(np.abs(crowd.pos[:, 1]).max()))
    assert widest < 0.9 - 0.5 * sc.crowd.radius_m, widest
