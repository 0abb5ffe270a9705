from __future__ import annotations

import math

import numpy as np
import pytest

from stack.drivers.sim.metrics import (
    Boxes2D,
    distance_to_boxes,
    footprint_points,
    min_pedestrian_distance,
)


def _box(cx: float, cy: float, hx: float, hy: float, yaw: float = 0.0) -> Boxes2D:
    c, s = math.cos(yaw), math.sin(yaw)
    return Boxes2D(np.array([[cx, cy]]), np.array([[hx, hy]]), np.array([[[c, -s], [s, c]]]))


def test_distance_outside_inside_and_rotated() -> None:
    b = _box(0.0, 0.0, 1.0, 0.1)  # a curb strip along x at y = 0
    assert distance_to_boxes(np.array([[0.0, 1.1]]), b) == pytest.approx(1.0)
    assert distance_to_boxes(np.array([[2.0, 0.0]]), b) == pytest.approx(1.0)
    assert distance_to_boxes(np.array([[0.0, 0.05]]), b) == pytest.approx(-0.05)
    r = _box(0.0, 0.0, 1.0, 0.1, yaw=math.pi / 2)  # the same strip along y
    assert distance_to_boxes(np.array([[1.1, 0.0]]), r) == pytest.approx(1.0)
    assert distance_to_boxes(np.array([[0.0, 1.5]]), r) == pytest.approx(0.5)
    assert (
        distance_to_boxes(
            np.zeros((1, 2)), Boxes2D(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2, 2)))
        )
        == math.inf
    )


def test_footprint_clearance_and_pedestrians() -> None:
    b = _box(0.0, 1.0, 5.0, 0.1)  # curb at y = 0.9 .. 1.1
    pts = footprint_points(np.zeros(2), 0.0, 0.6, 0.4)  # robot facing x, half-width 0.2
    assert distance_to_boxes(pts, b) == pytest.approx(0.7)
    pts = footprint_points(np.zeros(2), math.pi / 2, 0.6, 0.4)  # facing y: half-length 0.3
    assert distance_to_boxes(pts, b) == pytest.approx(0.6)
    assert min_pedestrian_distance(np.zeros(2), np.array([[3.0, 4.0], [0, 2.0]]), 0.25) == 1.75
