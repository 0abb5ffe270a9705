"""The first camera frame of scenarios, crowd left out, with ground truth: for checks of what
perception sees from a scenario's start (``bench/perception.py --demo/--targets``, the teacher's
regression test); ``start_views`` turns the robot on the spot for frames all round
(``bench/free_space_ground.py``).

``first_frames`` renders in a child process (``python -m stack.drivers.sim.first_frames OUT
SCENARIO...``): the simulator's headless GL stack and the text encoder's imports do not share one
process safely in every order.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from stack.paths import REPO_ROOT


def _simulator(name: str) -> tuple[Any, Any]:
    import stack.drivers.sim  # noqa: F401  (sets up headless rendering)
    from stack.drivers.sim.config import load_robot, load_scenario
    from stack.drivers.sim.simulator import Simulator

    sc = load_scenario(name)
    sc = sc.model_copy(update={"crowd": sc.crowd.model_copy(update={"count": 0})})
    rc = load_robot(None)
    rc = rc.model_copy(
        update={
            "lidar": rc.lidar.model_copy(update={"enabled": False}),
            "camera": rc.camera.model_copy(update={"enabled": True, "ground_truth": True}),
        }
    )
    return sc, Simulator(sc, rc)


def _render_views(out: Path, scenarios: list[str], headings_deg: list[float]) -> None:
    import math

    import mujoco

    blob: dict[str, np.ndarray] = {}
    for name in scenarios:
        _, sim = _simulator(name)
        p0, q0 = sim.pose()
        yaw0 = 2.0 * math.atan2(float(q0[3]), float(q0[0]))
        rgb, sem = [], []
        for h in headings_deg:
            yaw = yaw0 + math.radians(h)
            sim.data.qpos[0:3] = p0
            sim.data.qpos[3:7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
            mujoco.mj_forward(sim.model, sim.data)
            frame = None
            while frame is None:
                cams = sim.step((0.0, 0.0)).camera
                frame = cams[-1] if cams else None
            rgb.append(frame.rgb)
            sem.append(frame.semantic)
        blob[name + "/rgb"] = np.stack(rgb)
        blob[name + "/semantic"] = np.stack(sem)
        sim.close()
    np.savez(out, **blob)


def start_views(
    scenarios: list[str], tmp: Path, headings_deg: list[float], timeout_s: float = 600
) -> dict[str, dict]:
    """Per scenario: ``rgb`` (K, H, W, 3) and ``semantic`` (K, H, W) of camera frames from its
    start position turned to each of ``headings_deg`` (degrees left of its start heading),
    crowd left out. Raises ``RuntimeError`` when rendering fails."""
    path = Path(tmp) / "start_views.npz"
    views = ",".join(f"{h:g}" for h in headings_deg)
    return _run_child(path, ["--views", views, *scenarios], scenarios, timeout_s)


def _run_child(path: Path, args: list[str], scenarios: list[str], timeout_s: float) -> dict:
    proc = subprocess.run(
        [sys.executable, "-m", "stack.drivers.sim.first_frames", str(path), *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=REPO_ROOT,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"rendering {scenarios} failed: {proc.stderr[-2000:]}")
    blob = np.load(path)
    return {
        n: {k.split("/", 1)[1]: blob[k] for k in blob.files if k.split("/", 1)[0] == n}
        for n in scenarios
    }


def _render(out: Path, scenarios: list[str]) -> None:
    blob: dict[str, np.ndarray] = {}
    for name in scenarios:
        sc, sim = _simulator(name)
        frame = sim.step(None).camera[0]
        blob[name + "/rgb"] = frame.rgb
        blob[name + "/semantic"] = frame.semantic
        blob[name + "/instance"] = frame.instance
        ids = [g.target.instance_id for g in sc.goals]
        blob[name + "/goals"] = np.array([[i or -1] for i in ids], np.int64).reshape(-1)
        blob[name + "/goal_texts"] = np.array([g.text for g in sc.goals] or [""])
        blob[name + "/classes"] = np.array(
            [sim.world.instances[i].class_name if i else "" for i in ids] or [""]
        )
        sim.close()
    np.savez(out, **blob)


def first_frames(scenarios: list[str], tmp: Path, timeout_s: float = 600) -> dict[str, dict]:
    """Per scenario: ``rgb``, ``semantic``, ``instance`` of its first camera frame, and its
    goals' target instance ids, texts and classes. Raises ``RuntimeError`` when rendering fails."""
    return _run_child(Path(tmp) / "first_frames.npz", scenarios, scenarios, timeout_s)


if __name__ == "__main__":
    if len(sys.argv) > 3 and sys.argv[2] == "--views":
        _render_views(Path(sys.argv[1]), sys.argv[4:], [float(h) for h in sys.argv[3].split(",")])
    else:
        _render(Path(sys.argv[1]), sys.argv[2:])
