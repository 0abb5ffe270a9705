"""The planner process on loopback: text goals, commands, e-stop and stale odometry.

This test is the world: it drives /clock (sim time), publishes /odom, a flat GridMap and an
object map, and watches /cmd_vel and /goal/status.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from planning.messages import grid_to_msg, objects_to_msg
from planning.objects import ObjectInstance
from planning.planner_node import PlannerNode, PlannerNodeConfig
from planning.traversability import GridLayers
from stack import msgs
from stack.bus import Bus, BusConfig
from tests.waiting import wait_until

pytestmark = pytest.mark.integration
Clock = msgs.msg_class("rosgraph_msgs/msg/Clock")
Bool = msgs.msg_class("std_msgs/msg/Bool")


def flat_grid(size_m: float = 20.0, res: float = 0.1) -> GridLayers:
    n = int(size_m / res)
    z = np.zeros((n, n), np.float32)
    return GridLayers(
        resolution_m=res,
        origin_xy_m=np.array([-size_m / 2, -size_m / 2]),
        elevation_m=z,
        step_height_m=z,
        slope_rad=z,
        roughness_m=z,
        free_space_logodds=z + 2,
        observations=z + 5,
        dynamic=z,
        curb=z,
        cost=z + 0.05,
        signed_distance_m=z + 3.0,
    )


def test_goal_commands_estop_and_stale_odom(router_endpoint: str, encoder) -> None:
    cfg = BusConfig(connect=[router_endpoint])
    node = PlannerNode(PlannerNodeConfig(), cfg, use_sim_time=True, encoder=encoder)
    spinner = threading.Thread(target=node.spin, daemon=True)
    spinner.start()
    cmds: list[tuple[int, float, float]] = []
    statuses: list[int] = []
    with Bus("world", cfg) as w:
        w.subscriber(
            "/cmd_vel",
            lambda it: cmds.append(
                (
                    msgs.stamp_to_ns(it.message.header.stamp),
                    it.message.twist.linear.x,
                    it.message.twist.angular.z,
                )
            ),
        )
        w.subscriber("/goal/status", lambda it: statuses.append(it.message.status))
        clock, odom = w.publisher("/clock"), w.publisher("/odom")
        grid, objs, estop = (
            w.publisher(t) for t in ("/map/traversability", "/map/objects", "/safety/estop")
        )
        emb = encoder.encode(["red door"])[0]
        door = ObjectInstance(
            id=1,
            label="door",
            score=0.9,
            position_m=np.array([6.0, 0.0, 1.0]),
            extent_m=np.array([0.2, 1.0, 2.0]),
            embedding=emb,
            n_observations=5,
            last_seen_ns=0,
        )
        time.sleep(0.3)
        t = [10**9]

        def step(n: int, with_odom: bool = True) -> None:
            for _ in range(n):
                t[0] += 50_000_000
                if with_odom:
                    odom.publish(
                        msgs.to_odometry(
                            t[0], "map", "base_link", np.zeros(3), np.array([0, 0, 0, 1.0])
                        )
                    )
                clock.publish(Clock(clock=msgs.ns_to_stamp(t[0])))
                if t[0] % 500_000_000 == 0:
                    grid.publish(grid_to_msg(flat_grid(), t[0]))
                    objs.publish(objects_to_msg([door], t[0]))
                time.sleep(0.03)
                # lockstep, as the simulator steps: the next tick waits (bounded: a best-effort
                # /clock sample can be lost) for the planner's answer to this one. Ticks sent
                # on regardless outran a planner slowed by a loaded machine, which then
                # answered only some of them (the stop on lost odometry came 0.4 s of sim time
                # on, with no command between)
                wait_until(lambda: any(c[0] >= t[0] for c in cmds[-3:]), timeout_s=1.0)

        step(12)
        client = w.client("/goal/text")
        moon = client.call(client.request(text="go to the moon"), timeout_s=10)
        assert not moon.accepted and moon.reason
        # the same through the command a user types
        out = subprocess.run(
            [sys.executable, "-m", "stack.cli", "go", "go to the moon", "-e", router_endpoint],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert out.returncode == 1 and out.stdout.startswith("refused:"), out
        assert "looking round" not in moon.reason  # no kind the perception sees: no search
        # a kind the perception sees but the map does not hold: refused, and it turns in place
        bench = client.call(client.request(text="go to the bench"), timeout_s=10)
        assert not bench.accepted and bench.reason.endswith("; looking round"), bench.reason
        n_before = len(cmds)
        step(10)
        turning = [c for c in cmds[n_before:] if c[1] == 0.0 and c[2] > 0.4]
        assert turning, cmds[-5:]
        r = client.call(client.request(text="head over to the crimson door"), timeout_s=10)
        assert r.accepted, r.reason
        assert r.label == "door" and r.position.x == pytest.approx(6.0)
        step(20)
        moving = [c for c in cmds if c[0] > 0 and c[1] > 0.05]
        assert moving, cmds[-5:]
        # e-stop: every command from then on is zero, the first within one control tick
        time.sleep(0.2)
        n_before, t_estop = len(cmds), t[0]
        estop.publish(Bool(data=True))
        time.sleep(0.2)
        step(3)
        after = cmds[n_before:]
        assert after and all(c[1] == 0.0 and c[2] == 0.0 for c in after)
        assert after[0][0] - t_estop <= 50_000_000
        estop.publish(Bool(data=False))
        step(10)
        assert any(c[1] > 0.05 for c in cmds if c[0] > t_estop + 100_000_000)
        # odometry stops: the robot is commanded to zero within 0.3 s of sim time
        t_lost = t[0]
        step(10, with_odom=False)
        zero_after = [c[0] for c in cmds if c[0] > t_lost and c[1] == 0.0 and c[2] == 0.0]
        assert zero_after and zero_after[0] - t_lost <= 300_000_000
        assert all(c[1] == 0.0 for c in cmds if c[0] >= zero_after[0])
        stop = client.call(client.request(text="stop"), timeout_s=10)
        assert stop.accepted
        step(2)
    node.shutdown()
    spinner.join(2)
    node.close()
    assert 1 in statuses and 4 in statuses  # ACTIVE, then CANCELLED by "stop"


def test_a_second_door_not_yet_mapped_is_searched_for_ahead(router_endpoint: str, encoder) -> None:
    """Over the bus: "now go to the second door" with one door known ahead drives the robot
    ahead, takes the door once the object map counts it, and a search that reaches its end
    without one fails saying what it found (``PlannerNodeConfig.ordinal_search_m``)."""
    cfg = BusConfig(connect=[router_endpoint])
    node = PlannerNode(
        PlannerNodeConfig(ordinal_search_m=4.0), cfg, use_sim_time=True, encoder=encoder
    )
    spinner = threading.Thread(target=node.spin, daemon=True)
    spinner.start()
    cmds: list[tuple[float, float]] = []
    statuses: list[tuple[int, int, str, str]] = []
    with Bus("world", cfg) as w:
        w.subscriber("/cmd_vel", lambda it: cmds.append((it.message.twist.linear.x, 0.0)))
        w.subscriber(
            "/goal/status",
            lambda it: statuses.append(
                (it.message.goal_id, it.message.status, it.message.target_label, it.message.reason)
            ),
        )
        clock, odom = w.publisher("/clock"), w.publisher("/odom")
        grid, objs = w.publisher("/map/traversability"), w.publisher("/map/objects")
        emb = encoder.encode(["door"])[0]

        def door(i: int, x: float, y: float) -> ObjectInstance:
            return ObjectInstance(
                id=i,
                label="door",
                score=0.9,
                position_m=np.array([x, y, 1.0]),
                extent_m=np.array([1.0, 0.1, 2.0]),
                embedding=emb,
                n_observations=5,
                last_seen_ns=0,
            )

        doors = [door(1, 2.0, 0.9)]
        t, at = [10**9], [np.zeros(3)]
        time.sleep(0.3)

        def step(n: int) -> None:
            for _ in range(n):
                t[0] += 50_000_000
                odom.publish(
                    msgs.to_odometry(t[0], "map", "base_link", at[0], np.array([0, 0, 0, 1.0]))
                )
                clock.publish(Clock(clock=msgs.ns_to_stamp(t[0])))
                if t[0] % 500_000_000 == 0:
                    grid.publish(grid_to_msg(flat_grid(), t[0]))
                    objs.publish(objects_to_msg(doors, t[0]))
                time.sleep(0.03)

        step(12)
        client = w.client("/goal/text")
        r = client.call(client.request(text="now go to the second door"), timeout_s=10)
        assert r.accepted, r.reason
        assert r.reason.endswith("only 1 door known ahead: searching up to 4 m ahead")
        assert r.position.x == pytest.approx(4.0) and r.label == "second door"
        n0 = len(cmds)
        step(20)
        assert any(v > 0.05 for v, _ in cmds[n0:]), cmds[-5:]  # it drives ahead
        doors.append(door(2, 7.0, -0.9))  # the object map now holds the second door
        step(40)
        mine = [s for s in statuses if s[0] == r.goal_id]
        assert mine and mine[-1][1] == 1 and mine[-1][2] == "door", mine[-3:]
        assert node.goal is not None and node.goal.object_id == 2 and not node.goal.searching
        # the third door: the robot is taken to the search's end, and the goal fails there
        r3 = client.call(client.request(text="go to the third door"), timeout_s=10)
        assert r3.accepted and r3.reason.endswith("searching up to 4 m ahead"), r3.reason
        at[0] = np.array([4.0, 0.0, 0.0])
        step(30)
        ended = [s for s in statuses if s[0] == r3.goal_id and s[1] == 3]  # FAILED
        assert ended, [s for s in statuses if s[0] == r3.goal_id][-3:]
        assert ended[-1][3] == (
            "searched 4.0 m ahead: asked for 'third door' but only 2 door known ahead"
        )
    node.shutdown()
    spinner.join(2)
    node.close()


def test_the_ground_it_stood_on_counts_as_seen_behind_it(router_endpoint: str, encoder) -> None:
    """Where the robot has stood is no longer unseen ground for the safety layer's check of
    the ground behind it (``PlannerNodeConfig.stood_on_step_m``), on a grid that saw nothing;
    off, every cell stays unseen."""
    cfg = BusConfig(connect=[router_endpoint])
    flat = flat_grid()
    unseen_grid = dataclasses.replace(flat, cost=np.full_like(flat.cost, np.nan))
    for step_m in (0.05, None):
        node = PlannerNode(
            PlannerNodeConfig(stood_on_step_m=step_m), cfg, use_sim_time=True, encoder=encoder
        )
        try:
            for k, x in enumerate(np.arange(0.0, 1.01, 0.02)):
                node._on_odom(
                    msgs.to_odometry(
                        10**9 + k * 50_000_000,
                        "map",
                        "base_link",
                        np.array([x, 0.0, 0.0]),
                        np.array([0, 0, 0, 1.0]),
                    )
                )
            node._on_grid(grid_to_msg(unseen_grid, 2 * 10**9))
            unseen = node.grid_view[1]
            iy, ix = unseen_grid.cell_of(np.array([[0.5, 0.0], [0.5, 0.3], [0.5, 0.6], [3.0, 0.0]]))
            if step_m is None:
                assert unseen[iy, ix].all()
            else:
                assert unseen[iy, ix].tolist() == [False, False, True, True]
        finally:
            node.close()
