"""A restarted planner resumes its goal; a lost /odom publisher stops the robot at once.

This test is the world (as in test_planner_node): it drives /clock, publishes /odom from a
session of its own (the "slam" whose liveliness token the planner watches), a flat GridMap and
an object map, and watches /cmd_vel and /goal/status.
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from planning.goal_state import SavedGoal, load_goal, save_goal
from planning.messages import grid_to_msg, objects_to_msg
from planning.objects import ObjectInstance
from planning.planner_node import PlannerNode, PlannerNodeConfig
from stack import msgs
from stack.bus import Bus, BusConfig
from tests.planning.test_planner_node import flat_grid
from tests.waiting import wait_until

Clock = msgs.msg_class("rosgraph_msgs/msg/Clock")
GoalStatus = msgs.msg_class("curbside_msgs/msg/GoalStatus")


def _saved(**kw) -> SavedGoal:
    base = dict(
        goal_id=3,
        next_goal_id=4,
        text="go to the door",
        label="door",
        pose=(5.2, 0.0, 0.0),
        started_ns=10**9,
        active=True,
        saved_wall_s=1000.0,
        start_pose=(0.0, 0.0, 0.0),
        object_id=7,
        object_xy=(6.0, 0.0),
        pose_checked=False,
    )
    return SavedGoal(**{**base, **kw})


def test_goal_state_roundtrip_age_and_bad_files(tmp_path: Path) -> None:
    p = tmp_path / "run" / "planner_state.json"
    assert load_goal(p, 1000.0, 30.0) is None  # no file: start idle
    save_goal(p, _saved())
    assert load_goal(p, 1010.0, 30.0) == _saved()
    assert load_goal(p, 1031.0, 30.0) is None  # too old to resume
    assert [f.name for f in p.parent.iterdir()] == ["planner_state.json"]  # no temp file left
    save_goal(p, _saved(active=False))
    ended = load_goal(p, 1001.0, 30.0)
    assert ended is not None and not ended.active and ended.next_goal_id == 4
    p.write_text("{not json")
    assert load_goal(p, 1001.0, 30.0) is None
    p.write_text(json.dumps({"version": 1, "goal_id": 1}))
    assert load_goal(p, 1001.0, 30.0) is None
    bad = {"version": 1, **_saved().__dict__, "pose": [float("nan"), 0, 0]}
    p.write_text(json.dumps(bad))
    assert load_goal(p, 1001.0, 30.0) is None


class WordEncoder:
    """A stand-in text encoder: one fixed random unit vector per distinct text.

    Goal resolution only needs equal words to match and different ones not to; the real
    MiniLM is tested in test_planner_node and takes long to load on a busy machine.
    """

    def encode(self, texts: list[str]) -> np.ndarray:
        out = []
        for t in texts:
            seed = int.from_bytes(hashlib.sha256(t.strip().lower().encode()).digest()[:8], "little")
            v = np.random.default_rng(seed).standard_normal(384)
            out.append(v / np.linalg.norm(v))
        return np.array(out, dtype=np.float32)


@pytest.fixture(scope="module")
def encoder() -> WordEncoder:
    return WordEncoder()


@pytest.mark.integration
def test_restarted_planner_resumes_and_stops_on_lost_odom(
    router_endpoint: str, encoder, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    cfg = BusConfig(connect=[router_endpoint])
    state = tmp_path / "planner_state.json"
    cmds: list[tuple[int, float, float]] = []
    statuses: list[tuple[int, int]] = []
    with Bus("world", cfg) as w, Bus("slam", cfg) as slam:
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
        w.subscriber(
            "/goal/status", lambda it: statuses.append((it.message.goal_id, it.message.status))
        )
        clock, grid, objs = (
            w.publisher(t) for t in ("/clock", "/map/traversability", "/map/objects")
        )
        odom = slam.publisher("/odom")
        door = ObjectInstance(
            id=1,
            label="door",
            score=0.9,
            position_m=np.array([6.0, 0.0, 1.0]),
            extent_m=np.array([0.2, 1.0, 2.0]),
            embedding=encoder.encode(["door"])[0],
            n_observations=5,
            last_seen_ns=0,
        )
        t = [10**9]

        def step(n: int, with_odom: bool = True, odom_late_ns: int = 0) -> None:
            for _ in range(n):
                t[0] += 50_000_000
                if with_odom:
                    odom.publish(
                        msgs.to_odometry(
                            t[0] - odom_late_ns,
                            "map",
                            "base_link",
                            np.zeros(3),
                            np.array([0, 0, 0, 1.0]),
                        )
                    )
                clock.publish(Clock(clock=msgs.ns_to_stamp(t[0])))
                if t[0] % 500_000_000 == 0:
                    grid.publish(grid_to_msg(flat_grid(), t[0]))
                    objs.publish(objects_to_msg([door], t[0]))
                time.sleep(0.03)
                # lockstep, as the simulator steps: the next tick waits (bounded: a best-effort
                # /clock sample can be lost) for the planner's answer to this one; ticks sent on
                # regardless outran a planner slowed by a loaded machine
                wait_until(lambda: any(c[0] >= t[0] for c in cmds[-3:]), timeout_s=1.0)

        def start() -> tuple[PlannerNode, threading.Thread]:
            node = PlannerNode(PlannerNodeConfig(), cfg, True, encoder=encoder, state_path=state)
            th = threading.Thread(target=node.spin, daemon=True)
            th.start()
            request.addfinalizer(node.close)  # closed even when an assertion fails
            request.addfinalizer(node.shutdown)
            return node, th

        first, th = start()
        time.sleep(0.3)
        step(12)
        client = w.client("/goal/text")
        r = client.call(client.request(text="go to the door"), timeout_s=10)
        assert r.accepted, r.reason
        step(10)
        saved = load_goal(state, time.time(), 30.0)
        assert saved is not None and saved.active and saved.goal_id == r.goal_id
        # the planner dies: nothing more is saved (a kill -9 gives it no chance to)
        first.shutdown()
        th.join(2)
        first.close()
        n_dead, n_status = len(cmds), len(statuses)
        second, th = start()
        time.sleep(0.3)
        step(30)
        # the planner answers each tick on its own thread: on a busy machine its answers to the
        # last ticks may still be on the way, so wait for them (bounded) rather than racing
        assert wait_until(lambda: (r.goal_id, GoalStatus.ACTIVE) in statuses[n_status:])
        assert wait_until(lambda: any(c[1] > 0.0 for c in cmds[n_dead:])), cmds[-5:]  # driving
        assert second._next_goal_id == r.goal_id + 1  # ids are never reused
        assert second.goal is not None and second.goal.object_id == door.id  # the same target
        # odometry arriving steadily but 0.5 s old (measured long before it arrives): stop
        n_before, t_late = len(cmds), t[0]
        step(8, odom_late_ns=500_000_000)
        # odometry and clock come from two sessions, so the first late tick may be answered
        # before its odometry arrives (with the fresh one before it): judge three after it,
        # each answered at least one late odometry message later (eight ticks: on a loaded
        # machine a best-effort /clock sample can be lost, or two come in one control tick)
        t_judged = t_late + 50_000_000
        assert wait_until(lambda: len([c for c in cmds[n_before:] if c[0] > t_judged]) >= 3)
        late = [c for c in cmds[n_before:] if c[0] > t_judged]
        assert all(c[1] == 0.0 and c[2] == 0.0 for c in late), late
        t_again = t[0]
        step(10)  # on time again: driving on
        assert wait_until(lambda: any(c[1] > 0.0 for c in cmds if c[0] > t_again)), cmds[-3:]
        # slam dies: its token goes, and a zero command follows without waiting for a tick
        n_before, t_lost = len(cmds), t[0]
        slam.close()
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not any(
            c[0] == t_lost and c[1] == 0.0 for c in cmds[n_before:]
        ):
            time.sleep(0.02)
        assert any(c[0] == t_lost and c[1] == 0.0 and c[2] == 0.0 for c in cmds[n_before:])
        step(3, with_odom=False)
        assert all(c[1] == 0.0 for c in cmds if c[0] > t_lost)
        second.shutdown()
        th.join(2)
        second.close()
