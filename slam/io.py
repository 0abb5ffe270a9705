"""Saving the map (PLY or PCD, ASCII-free binary) and the trajectory (TUM format)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["load_tum", "save_map", "save_tum"]


def save_map(path: str | Path, points: np.ndarray) -> Path:
    """Write (N, 3) points as binary little-endian PLY or PCD, chosen by the file suffix."""
    path = Path(path)
    pts = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3))
    n = len(pts)
    if path.suffix.lower() == ".ply":
        header = (
            "ply\nformat binary_little_endian 1.0\n"
            f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
            "end_header\n"
        )
    elif path.suffix.lower() == ".pcd":
        header = (
            "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\n"
            f"SIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
        )
    else:
        raise ValueError(f"{path}: map format must be .ply or .pcd")
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        f.write(header.encode("ascii"))
        f.write(pts.tobytes())
    return path


def save_tum(path: str | Path, stamps_ns: np.ndarray, poses: np.ndarray) -> Path:
    """Write a trajectory as TUM lines: ``t[s] tx ty tz qx qy qz qw``."""
    path = Path(path)
    poses = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
    t = np.asarray(stamps_ns, dtype=np.int64)
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat() if len(poses) else np.zeros((0, 4))
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        for i in range(len(poses)):
            x, y, z = poses[i, :3, 3]
            f.write(
                f"{t[i] // 1_000_000_000}.{t[i] % 1_000_000_000:09d} {x:.6f} {y:.6f} {z:.6f} "
                f"{q[i, 0]:.9f} {q[i, 1]:.9f} {q[i, 2]:.9f} {q[i, 3]:.9f}\n"
            )
    return path


def load_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file into (stamps_s float64 (N,), poses (N, 4, 4))."""
    data = np.loadtxt(path, comments="#", ndmin=2)
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, 3] = data[:, 1:4]
    if len(data):
        poses[:, :3, :3] = Rotation.from_quat(data[:, 4:8]).as_matrix()
    return data[:, 0], poses
