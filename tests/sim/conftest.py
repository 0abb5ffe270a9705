"""Shared helpers of the simulator tests: small, fast configurations."""

from __future__ import annotations

import stack.drivers.sim  # noqa: F401  (selects the headless GL backend before mujoco loads)
from stack.drivers.sim.config import RobotConfig, ScenarioConfig, load_robot, load_scenario


def robot(lidar: bool = True, camera: bool = False, noise: bool = True, **cam) -> RobotConfig:
    rc = load_robot()
    return rc.model_copy(
        update={
            "lidar": rc.lidar.model_copy(update={"enabled": lidar, "noise_enabled": noise}),
            "imu": rc.imu.model_copy(update={"noise_enabled": noise}),
            "camera": rc.camera.model_copy(
                update={"enabled": camera, "width_px": 160, "height_px": 120, **cam}
            ),
        }
    )


def scenario(name: str, **update) -> ScenarioConfig:
    sc = load_scenario(name)
    return sc.model_copy(update=update)
