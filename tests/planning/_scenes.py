"""Point sets shared by the mapper tests."""

from __future__ import annotations

import numpy as np


def ground_wall_post(post_xy: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Map-frame returns (N, 3) of flat ground (16 m square round the origin), a 2 m wall
    along x = 7.5 and a 1.1 m post 3 cm thick at ``post_xy``, drawn from a fixed seed."""
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-8, 8, (15000, 2)), rng.normal(0, 0.005, 15000)]
    wall = np.c_[np.full(3000, 7.5), rng.uniform(-6, 6, 3000), rng.uniform(0, 2.0, 3000)]
    post = np.c_[rng.normal(post_xy, 0.03, (300, 2)), rng.uniform(0, 1.1, 300)]
    return ground, wall, post
