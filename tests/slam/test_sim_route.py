"""The SLAM loop's scripted route: it crosses the roads over their curb ramps and closes.

The campus loop the SLAM evaluation drives crosses four roads. Each crossing climbs a curb ramp
(a 1.5 cm lip, then 12 %); before the casters could retract, the robot high-centred on them at
the foot of every ramp and the loop never closed. These tests drive one crossing, and check the
crossing slow-down of the scripted driver.
"""

from __future__ import annotations

import math

import numpy as np

import stack.drivers.sim  # noqa: F401  (headless GL backend before mujoco loads)
from stack.drivers.sim.config import CrowdConfig, RouteConfig, StartConfig, load_scenario
from stack.drivers.sim.simulator import Simulator, crossing_boxes, crossing_speed
from tests.sim.conftest import robot


def test_crossing_speed_caps_on_and_just_before_a_crossing() -> None:
    route = RouteConfig(crossing_speed_mps=0.5, crossing_margin_m=1.0)
    boxes = np.array([[10.0, -1.0, 12.0, 1.0]])
    assert crossing_speed(np.array([5.0, 0.0]), 0.0, boxes, 1.2, route) == 1.2
    assert crossing_speed(np.array([9.2, 0.0]), 0.0, boxes, 1.2, route) == 0.5  # 1 m ahead
    assert crossing_speed(np.array([9.2, 0.0]), math.pi, boxes, 1.2, route) == 1.2  # facing away
    assert crossing_speed(np.array([11.0, 0.5]), 2.0, boxes, 1.2, route) == 0.5  # on it
    assert crossing_speed(np.array([11.0, 0.5]), 2.0, boxes, 0.3, route) == 0.3  # already slow
    assert crossing_speed(np.array([11.0, 0.5]), 0.0, np.zeros((0, 4)), 1.2, route) == 1.2


def test_route_climbs_a_curb_ramp_without_touching_the_road() -> None:
    sc = load_scenario("campus_loop")
    # a few metres before the first corner; the route then crosses the road east at y = 6 m
    # and climbs the next block's ramp to its sidewalk at x = 54 m
    sc = sc.model_copy(
        update={
            "crowd": CrowdConfig(count=0),
            "start": StartConfig(xy_m=(40.0, 0.93), yaw_rad=0.0),
        }
    )
    sim = Simulator(sc, robot(lidar=False))
    boxes = crossing_boxes(sim.world)
    assert len(boxes) >= 8  # two ramps per road crossing of the 2 x 2 campus
    route = sc.route
    block = next(b for b in sim.world.blocks if b.x0 > 50.0 and b.y0 < 1.0)
    contacts, v_on_crossing = [], []
    for _ in range(int(40.0 / 0.05)):
        tick = sim.step(sim.route_command())
        contacts += [e for e in tick.events if e.kind == "obstacle_contact"]
        p = tick.odom.position_m
        on = (
            (p[0] >= boxes[:, 0]) & (p[0] <= boxes[:, 2]) & (p[1] >= boxes[:, 1])
            & (p[1] <= boxes[:, 3])
        )  # fmt: skip
        if on.any():
            v_on_crossing.append(float(np.linalg.norm(tick.odom.linear_mps[:2])))
        if p[0] > 53.5:
            break
    p = sim.odom().position_m
    assert p[0] > 53.5, f"stuck at {p.round(2)} (the ramp foot is at x = 50.8 m)"
    assert abs(p[2] - block.curb_h) < 0.02  # on the sidewalk, at the block's level
    assert not contacts, [(e.class_name, e.xy_m) for e in contacts]
    assert v_on_crossing and max(v_on_crossing) < route.crossing_speed_mps + 0.1
