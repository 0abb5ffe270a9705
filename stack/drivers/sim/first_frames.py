"""The first camera frame of scenarios, crowd left out, with ground truth: for checks of what
perception sees from a scenario's start (``bench/perception.py --demo/--targets``, the teacher's
regression test).

``first_frames`` renders in a child process (``python -m stack.drivers.sim.first_frames OUT
SCENARIO...``): the simulator's headless GL stack and the text encoder's imports do not share one
process safely in every order.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from stack.paths import REPO_ROOT


def _render(out: Path, scenarios: list[str]) -> None:
    import stack.drivers.sim  # noqa: F401  (sets up headless rendering)
    from stack.drivers.sim.config import load_robot, load_scenario
    from stack.drivers.sim.simulator import Simulator

    blob: dict[str, np.ndarray] = {}
    for name in scenarios:
        sc = load_scenario(name)
        sc = sc.model_copy(update={"crowd": sc.crowd.model_copy(update={"count": 0})})
        rc = load_robot(None)
        rc = rc.model_copy(
            update={
                "lidar": rc.lidar.model_copy(update={"enabled": False}),
                "camera": rc.camera.model_copy(update={"enabled": True, "ground_truth": True}),
            }
        )
        sim = Simulator(sc, rc)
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
    path = Path(tmp) / "first_frames.npz"
    proc = subprocess.run(
        [sys.executable, "-m", "stack.drivers.sim.first_frames", str(path), *scenarios],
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


if __name__ == "__main__":
    _render(Path(sys.argv[1]), sys.argv[2:])
