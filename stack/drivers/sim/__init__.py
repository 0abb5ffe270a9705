"""MuJoCo campus simulator: procedural world, diff-drive robot, Mid-360-like LiDAR, IMU, camera,
pedestrian crowd and events. See ``stack/drivers/sim/README.md``.

Headless rendering needs an OpenGL backend chosen before MuJoCo is imported: ``MUJOCO_GL``
defaults here to ``osmesa`` (CPU) unless the environment already chose one (``egl`` on a GPU).
"""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
if os.environ["MUJOCO_GL"] == "osmesa":
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
