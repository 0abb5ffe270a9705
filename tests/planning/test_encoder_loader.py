"""The planner's text encoder loads in the background: control first, words when ready."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from planning.encoder_loader import BackgroundEncoder, EncoderNotReadyError


class _Fake:
    dim = 4

    def encode(self, texts):
        return np.ones((len(texts), self.dim)) / 2.0


def _gated() -> tuple[BackgroundEncoder, threading.Event]:
    gate = threading.Event()

    def load() -> _Fake:
        assert gate.wait(10.0)
        return _Fake()

    return BackgroundEncoder(load).start(), gate


def test_not_ready_until_loaded_then_encodes() -> None:
    enc, gate = _gated()
    assert not enc.ready and enc.status() == "loading"
    with pytest.raises(EncoderNotReadyError, match="loading"):
        enc.encode(["red door"])
    with pytest.raises(EncoderNotReadyError):
        _ = enc.dim
    assert not enc.wait(0.05)  # bounded: returns while still loading
    gate.set()
    assert enc.wait(5.0) and enc.ready and enc.status() == "ready"
    assert enc.encode(["a", "b"]).shape == (2, 4) and enc.dim == 4
    assert enc.load_s is not None and enc.load_s >= 0.0


def test_failed_load_is_reported_not_raised_in_the_thread() -> None:
    def load() -> _Fake:
        raise FileNotFoundError("no model folder")

    enc = BackgroundEncoder(load).start()
    assert not enc.wait(5.0)
    assert enc.status() == "failed: no model folder"
    with pytest.raises(EncoderNotReadyError, match="no model folder"):
        enc.encode(["x"])


@pytest.mark.integration
def test_planner_controls_and_answers_while_the_encoder_loads(router_endpoint: str) -> None:
    from planning.planner_node import PlannerNode, PlannerNodeConfig
    from stack import msgs
    from stack.bus import BusConfig

    enc, gate = _gated()
    node = PlannerNode(
        PlannerNodeConfig(encoder_wait_s=0.05),
        BusConfig(connect=[router_endpoint]),
        use_sim_time=True,
        encoder=enc,
    )
    try:
        node.control()  # the control loop runs with no encoder at all: a zero command
        assert np.allclose(node.last_command, 0.0)
        from planning.objects import ObjectInstance

        node.pose = np.zeros(3)
        node.objects = [
            ObjectInstance(
                id=1,
                label="door",
                score=0.9,
                position_m=np.array([6.0, 0.0, 1.0]),
                extent_m=np.array([0.2, 1.0, 2.0]),
                embedding=np.zeros(4),
                n_observations=5,
                last_seen_ns=0,
            )
        ]
        req = msgs.msg_class("curbside_msgs/srv/TextGoal_Request")(text="go to the red door")
        r = node._on_text_goal(req)
        assert not r.accepted and "loading" in r.reason and "try again" in r.reason
        stop = node._on_text_goal(msgs.msg_class("curbside_msgs/srv/TextGoal_Request")(text="stop"))
        assert stop.accepted  # needs no words
        gate.set()
        assert enc.wait(5.0)
        r = node._on_text_goal(req)  # ready: the words are matched against the object map
        assert "loading" not in r.reason
    finally:
        gate.set()
        node.close()
