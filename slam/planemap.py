"""A voxel map of local planes and a point-to-plane scan-to-map registration on it.

Why: KISS-ICP registers point-to-point. On a Livox-like non-repetitive pattern (each frame
samples other elevations, so the ground rings of consecutive frames lie at other radii) the
nearest map point is systematically off the true correspondence, and KISS-ICP drifts even
while the robot stands still (measured on the simulated Mid-360: 1.9 to 3 deg of yaw over 15
static frames, 5 to 100 cm of translation). Residuals measured along the local surface normal do
not depend on where on the surface the samples fell, so this module refines KISS-ICP's estimate
point-to-plane.

The map hashes points into cubic voxels and keeps, per voxel, the count, the sum and the sum of
outer products of its points (odometry frame); the plane of a voxel (mean, normal, flatness) is
derived from those moments, so adding a scan is a vectorised accumulation and lookups are a
binary search over sorted voxel keys. Voxels farther than ``max_range`` from the latest pose are
dropped, as in KISS-ICP's local map.

The registration is Gauss-Newton on point-to-plane residuals with a Cauchy kernel; its final
normal equations ``J^T W J`` give the information matrix of the estimate (GTSAM order: rotation,
translation), which is what the IMU graph weights the ICP relative pose with: along a corridor
the walls constrain nothing along the corridor axis, and the information says so.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PlaneMap", "align_point_to_plane"]

_OFFSET = 1 << 20  # voxel indices are shifted by this to pack three 21-bit fields in an int64


def _keys(ijk: np.ndarray) -> np.ndarray:
    v = (ijk + _OFFSET).astype(np.int64)
    return (v[:, 0] << 42) | (v[:, 1] << 21) | v[:, 2]


def _skew_cross(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    return np.cross(p, n)


class PlaneMap:
    """Voxel moments (count, sum, sum of outer products) with cached planes."""

    def __init__(self, voxel_size_m: float, max_range_m: float, min_points: int = 5) -> None:
        self.voxel = float(voxel_size_m)
        self.max_range = float(max_range_m)
        self.min_points = int(min_points)
        self.clear()

    def clear(self) -> None:
        """Forget every voxel."""
        self._keys = np.zeros(0, np.int64)
        self._n = np.zeros(0)
        self._s = np.zeros((0, 3))
        self._ss = np.zeros((0, 3, 3))
        # cached planes, aligned with the keys; only voxels that changed are refitted
        self._mean = np.zeros((0, 3))
        self._normal = np.zeros((0, 3))
        self._usable = np.zeros(0, bool)
        self._dirty = np.zeros(0, bool)

    def __len__(self) -> int:
        return len(self._keys)

    @property
    def empty(self) -> bool:
        return len(self._keys) == 0

    def add(self, points_map: np.ndarray, origin: np.ndarray) -> None:
        """Accumulate (N, 3) map-frame points; drop voxels beyond ``max_range`` of ``origin``."""
        pts = np.asarray(points_map, dtype=np.float64).reshape(-1, 3)
        if len(pts):
            k = _keys(np.floor(pts / self.voxel).astype(np.int64))
            uk, inv = np.unique(k, return_inverse=True)
            n = np.bincount(inv, minlength=len(uk)).astype(float)
            s = np.stack([np.bincount(inv, pts[:, i], len(uk)) for i in range(3)], axis=1)
            ss = np.empty((len(uk), 3, 3))
            for i in range(3):
                for j in range(i, 3):
                    ss[:, i, j] = np.bincount(inv, pts[:, i] * pts[:, j], len(uk))
                    ss[:, j, i] = ss[:, i, j]
            pos = np.searchsorted(self._keys, uk)
            pos_c = np.minimum(pos, max(len(self._keys) - 1, 0))
            hit = (self._keys[pos_c] == uk) if len(self._keys) else np.zeros(len(uk), bool)
            if hit.any():
                idx = pos_c[hit]
                self._n[idx] += n[hit]
                self._s[idx] += s[hit]
                self._ss[idx] += ss[hit]
                self._dirty[idx] = True
            new = ~hit
            if new.any():
                m = int(new.sum())
                keys = np.concatenate([self._keys, uk[new]])
                order = np.argsort(keys, kind="stable")
                self._keys = keys[order]
                self._n = np.concatenate([self._n, n[new]])[order]
                self._s = np.concatenate([self._s, s[new]])[order]
                self._ss = np.concatenate([self._ss, ss[new]])[order]
                self._mean = np.concatenate([self._mean, np.zeros((m, 3))])[order]
                self._normal = np.concatenate([self._normal, np.zeros((m, 3))])[order]
                self._usable = np.concatenate([self._usable, np.zeros(m, bool)])[order]
                self._dirty = np.concatenate([self._dirty, np.ones(m, bool)])[order]
        if len(self._keys):
            mean = self._s / self._n[:, None]
            keep = np.linalg.norm(mean - np.asarray(origin, float), axis=1) <= self.max_range
            if not keep.all():
                self._keys, self._n = self._keys[keep], self._n[keep]
                self._s, self._ss = self._s[keep], self._ss[keep]
                self._mean, self._normal = self._mean[keep], self._normal[keep]
                self._usable, self._dirty = self._usable[keep], self._dirty[keep]

    def planes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(mean (V, 3), unit normal (V, 3), usable (V,) bool) per voxel.

        Refits only the voxels that received points since the last call (a scan touches a
        small part of the map), so a registration does not pay an eigendecomposition per
        voxel of the whole local map.
        """
        d = np.flatnonzero(self._dirty)
        if len(d):
            n = np.maximum(self._n[d], 1.0)
            mean = self._s[d] / n[:, None]
            cov = self._ss[d] / n[:, None, None] - mean[:, :, None] * mean[:, None, :]
            evals, evecs = np.linalg.eigh(cov)
            flat = evals[:, 0] < 0.1 * np.maximum(evals[:, 1], 1e-12)
            self._mean[d] = mean
            self._normal[d] = evecs[:, :, 0]
            self._usable[d] = (
                (self._n[d] >= self.min_points) & flat & (evals[:, 1] > (0.05 * self.voxel) ** 2)
            )
            self._dirty[d] = False
        return self._mean, self._normal, self._usable

    def lookup(self, points_map: np.ndarray) -> np.ndarray:
        """Index of the voxel holding each point, -1 where there is none or it is not planar."""
        if not len(self._keys):
            return np.full(len(points_map), -1)
        k = _keys(np.floor(points_map / self.voxel).astype(np.int64))
        pos = np.minimum(np.searchsorted(self._keys, k), len(self._keys) - 1)
        ok = self._keys[pos] == k
        usable = self.planes()[2]
        ok &= usable[pos]
        return np.where(ok, pos, -1)

    def points(self) -> np.ndarray:
        """One point (the mean) per voxel, for display."""
        return self._s / np.maximum(self._n, 1.0)[:, None]


def _se3_exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponential of (rotation, translation), Rodrigues form."""
    w, v = xi[:3], xi[3:]
    th = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-10:
        R, V = np.eye(3) + K, np.eye(3) + 0.5 * K
    else:
        a, b = np.sin(th) / th, (1 - np.cos(th)) / th**2
        c = (1 - a) / th**2
        R = np.eye(3) + a * K + b * K @ K
        V = np.eye(3) + b * K + c * K @ K
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, V @ v
    return T


def align_point_to_plane(
    points: np.ndarray,
    plane_map: PlaneMap,
    initial_guess: np.ndarray,
    kernel_m: float,
    max_distance_m: float,
    max_iterations: int = 20,
    convergence: float = 1e-5,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Register body-frame ``points`` to ``plane_map``; returns (pose, J^T W J, residuals used).

    The increment is a left perturbation in the map frame; the returned Hessian is expressed
    for a right (body-frame) perturbation of the pose, in GTSAM order, scaled to unit kernel
    (divide-free: the caller scales it to its own noise model).
    """
    mean, normal, _ = plane_map.planes()
    T = np.array(initial_guess, dtype=float)
    H = np.zeros((6, 6))
    used = 0
    c2 = kernel_m**2
    pts = np.asarray(points, float)
    for _ in range(max_iterations):
        p = pts @ T[:3, :3].T + T[:3, 3]
        idx = plane_map.lookup(p)
        m = idx >= 0
        if m.sum() < 6:
            return T, np.zeros((6, 6)), int(m.sum())
        pm, n = p[m], normal[idx[m]]
        r = np.einsum("ij,ij->i", pm - mean[idx[m]], n)
        good = np.abs(r) < max_distance_m
        pm, n, r = pm[good], n[good], r[good]
        used = len(r)
        if used < 6:
            return T, np.zeros((6, 6)), used
        J = np.hstack([_skew_cross(pm, n), n])
        w = 1.0 / (1.0 + r * r / c2)
        H = J.T @ (J * w[:, None])
        g = J.T @ (w * r)
        try:
            dx = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        T = _se3_exp(dx) @ T
        if np.linalg.norm(dx) < convergence:
            break
    # right perturbation: residual Jacobian w.r.t. xi_body = J_left @ Ad(T); for the
    # point-to-plane form that is [ (R^T q) x (R^T n), R^T n ] with q the body point.
    R = T[:3, :3]
    p = pts @ R.T + T[:3, 3]
    idx = plane_map.lookup(p)
    m = idx >= 0
    if m.sum() >= 6:
        n = normal[idx[m]]
        r = np.einsum("ij,ij->i", p[m] - mean[idx[m]], n)
        good = np.abs(r) < max_distance_m
        nb = n[good] @ R  # R^T n
        qb = pts[m][good]
        Jb = np.hstack([np.cross(qb, nb), nb])
        w = 1.0 / (1.0 + r[good] ** 2 / c2)
        H = Jb.T @ (Jb * w[:, None])
        used = int(good.sum())
    return T, H, used
