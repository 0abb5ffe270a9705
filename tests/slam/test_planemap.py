"""Plane map: refitting only the voxels a scan touched gives the planes of a full refit."""

from __future__ import annotations

import numpy as np

from slam.planemap import PlaneMap


def _full_refit(m: PlaneMap) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = np.maximum(m._n, 1.0)
    mean = m._s / n[:, None]
    cov = m._ss / n[:, None, None] - mean[:, :, None] * mean[:, None, :]
    evals, evecs = np.linalg.eigh(cov)
    flat = evals[:, 0] < 0.1 * np.maximum(evals[:, 1], 1e-12)
    usable = (m._n >= m.min_points) & flat & (evals[:, 1] > (0.05 * m.voxel) ** 2)
    return mean, evecs[:, :, 0], usable


def test_incremental_planes_match_a_full_refit() -> None:
    rng = np.random.default_rng(0)
    m = PlaneMap(0.5, 20.0)
    for k in range(12):
        pts = rng.uniform(-10, 10, (6000, 3))
        pts[:4000, 2] = 0.01 * rng.normal(size=4000)  # a ground plane
        m.add(pts, np.array([0.7 * k, 0.0, 0.0]))  # moving origin: voxels are dropped too
        mean, normal, usable = m.planes()
        f_mean, f_normal, f_usable = _full_refit(m)
        assert np.allclose(mean, f_mean, atol=1e-9)
        assert np.array_equal(usable, f_usable)
        assert np.allclose(np.abs(np.sum(normal * f_normal, axis=1))[usable], 1.0, atol=1e-6)
    assert usable.sum() > 500
    m.add(np.zeros((0, 3)), np.array([25.0, 0.0, 0.0]))  # far away: distant voxels dropped
    assert len(m) > 0 and np.all(np.linalg.norm(m.points() - [25.0, 0, 0], axis=1) <= 20.0)
    assert len(m.planes()[0]) == len(m)
