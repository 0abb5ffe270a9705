"""Shared fixtures: free loopback ports, an in-process Zenoh router, real-data location."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest

from stack.bus import Bus, BusConfig


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def router_endpoint() -> Iterator[str]:
    """A Zenoh router on a fresh loopback port, run in this process."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Bus(
        "test_router",
        BusConfig(config_path="config/zenoh-router.json5", listen=[endpoint], mode="router"),
    )
    yield endpoint
    router.close()


@pytest.fixture
def bus_pair(router_endpoint: str) -> Iterator[tuple[Bus, Bus]]:
    a = Bus("node_a", BusConfig(connect=[router_endpoint]))
    b = Bus("node_b", BusConfig(connect=[router_endpoint]))
    yield a, b
    a.close()
    b.close()
