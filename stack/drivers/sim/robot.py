"""The differential-drive robot: its MJCF and its velocity controller.

The base is a box chassis on two driven wheels (velocity-servo motors with a torque limit) and
two frictionless casters (the front one rigid, the back one sprung); the wheels really touch the
ground, so a curb higher than the wheel can climb stops the robot. base_link is on the ground
plane midway between the wheel contacts.

``DiffDriveController`` turns ``/cmd_vel`` commands into wheel speeds: non-finite or absurd
commands (beyond ``refuse_above_factor`` x the limit) are refused, out-of-limit ones clamped,
both counted; the reference velocity ramps with the acceleration limits, and falls to zero when no
command was accepted for ``cmd_timeout_s``. A stop (a zero command, a command timeout, or
``source_lost()`` when the command publisher's liveliness token disappears) brakes at the
emergency deceleration ``estop_decel_mps2`` rather than the comfortable ``max_decel_mps2``: the
planner's safety layer commands zero exactly when it wants the robot stopped at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from stack.drivers.sim.config import BaseConfig, CameraConfig, LimitsConfig, RobotConfig
from stack.drivers.sim.world import _f, mat_to_quat, rpy_to_mat

__all__ = [
    "ROBOT_GROUP",
    "CommandStats",
    "DiffDriveController",
    "optical_rotation",
    "robot_actuator_xml",
    "robot_body_xml",
]

CASTER_MASS_KG = 0.3  # the sprung back caster's own body
ROBOT_GROUP = 3  # geom group of the robot: hidden from the camera and the LiDAR
# camera_link (x forward, y left, z up) -> camera_optical (z forward, x right, y down)
_LINK_TO_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def optical_rotation(cam: CameraConfig) -> np.ndarray:
    """Rotation base_link <- camera_optical."""
    return rpy_to_mat(cam.extrinsics.rpy_rad) @ _LINK_TO_OPTICAL


def robot_body_xml(cfg: RobotConfig, xyz: tuple[float, float, float], yaw: float) -> str:
    """MJCF of the robot body tree (free joint), with its IMU/LiDAR sites and camera."""
    b: BaseConfig = cfg.base
    quat = mat_to_quat(rpy_to_mat((0.0, 0.0, yaw)))
    con = f'contype="1" conaffinity="0" group="{ROBOT_GROUP}"'
    z_chassis = b.ground_clearance_m + b.height_m / 2
    r, ws = b.wheel_radius_m, b.wheel_separation_m / 2
    cam_R = optical_rotation(cfg.camera) @ np.diag([1.0, -1.0, -1.0])  # MuJoCo camera: -z view
    lid, imu = cfg.lidar.extrinsics, cfg.imu.extrinsics
    sq = np.array([b.length_m, b.width_m, b.height_m]) ** 2
    box_inertia = b.mass_kg / 12 * np.array([sq[1] + sq[2], sq[0] + sq[2], sq[0] + sq[1]])
    parts = [
        f'<body name="base_link" pos="{_f(xyz)}" quat="{_f(quat)}">',
        '<freejoint name="base"/>',
        # the chassis' mass (front caster included) with its centre of mass at com_height_m:
        # batteries and motors sit low, so it is below the middle of the box
        f'<inertial pos="0 0 {b.com_height_m:.5g}" mass="{b.mass_kg:.5g}" '
        f'diaginertia="{_f(box_inertia)}"/>',
        f'<geom name="robot_chassis" type="box" pos="0 0 {z_chassis:.5g}" '
        f'size="{b.length_m / 2:.5g} {b.width_m / 2:.5g} {b.height_m / 2:.5g}" '
        f'rgba="0.9 0.9 0.95 1" {con}/>',
        f'<site name="imu" pos="{_f(imu.xyz_m)}" '
        f'quat="{_f(mat_to_quat(rpy_to_mat(imu.rpy_rad)))}"/>',
        f'<site name="lidar" pos="{_f(lid.xyz_m)}" '
        f'quat="{_f(mat_to_quat(rpy_to_mat(lid.rpy_rad)))}"/>',
        f'<camera name="rgb" pos="{_f(cfg.camera.extrinsics.xyz_m)}" '
        f'quat="{_f(mat_to_quat(cam_R))}" '
        f'fovy="{cfg.camera.fov_y_deg:.6g}"/>',
    ]
    # Casters: frictionless (priority 1 makes the caster's condim 1 win over the paving's 3; with
    # equal priority MuJoCo takes the larger condim and the casters skidded, which under hard
    # braking loaded the nose further and lifted the driven wheels). The front caster is rigid:
    # on a light caster body the joint limit of a sprung front caster was soft (it went 10 mm past
    # its 5 mm range at 5 m/s^2), so the chassis swung 4-5 deg nose-down and rocked for 0.5 s
    # after each emergency stop. The back caster is on a sprung slide joint that retracts up to
    # 5 cm: climbing a curb ramp the front caster rises ~4 cm before the wheels reach it, and the
    # body must pitch nose-up about the wheels (with 5 mm of travel the robot high-centred on its
    # two casters at the foot of every ramp, wheels off the ground). No spring preload: a
    # preloaded caster lifts weight off the driven wheels, which then slip.
    caster = f'type="sphere" size="{b.caster_radius_m:.5g}" condim="1" priority="1" '
    look = f'rgba="0.2 0.2 0.2 1" {con}'
    parts += [
        f'<geom name="robot_caster_f" {caster}pos="{b.caster_offset_m:.5g} 0 '
        f'{b.caster_radius_m:.5g}" {look}/>',
        f'<body name="caster_b" pos="{-b.caster_offset_m:.5g} 0 {b.caster_radius_m:.5g}">',
        f'<joint name="caster_b" type="slide" axis="0 0 1" limited="true" '
        f'range="-0.05 0.05" stiffness="{b.caster_stiffness_npm:.5g}" damping="150"/>',
        f'<geom name="robot_caster_b" {caster}mass="{CASTER_MASS_KG:g}" {look}/>',
        "</body>",
    ]
    for side, y in (("l", ws), ("r", -ws)):
        parts += [
            f'<body name="wheel_{side}" pos="0 {y:.5g} {r:.5g}">',
            f'<joint name="wheel_{side}" type="hinge" axis="0 1 0" damping="0.01" '
            f'armature="{b.motor_armature_kgm2:.5g}"/>',
            # a sphere collides analytically (stable, multi-geom safe) where a cylinder would
            # go through the generic convex collider and chatter on box edges
            f'<geom name="robot_wheel_{side}" type="sphere" size="{r:.5g}" '
            f'mass="{b.wheel_mass_kg:.5g}" friction="{b.wheel_friction:.4g} 0.01 0.0001" '
            f'rgba="0.1 0.1 0.1 1" {con}/>',
            "</body>",
        ]
    parts.append("</body>")
    return "\n".join(parts)


def robot_actuator_xml(cfg: RobotConfig) -> str:
    """Velocity servos on the two wheel joints."""
    b = cfg.base
    tau = b.motor_torque_max_nm
    return "\n".join(
        f'<velocity name="motor_{s}" joint="wheel_{s}" kv="{b.motor_kv_nms_per_rad:.5g}" '
        f'forcelimited="true" forcerange="{-tau:.5g} {tau:.5g}"/>'
        for s in ("l", "r")
    )


@dataclass
class CommandStats:
    """Counters of ``/cmd_vel`` handling."""

    received: int = 0
    accepted: int = 0
    clamped: int = 0
    refused_nonfinite: int = 0
    refused_huge: int = 0
    timeouts: int = 0
    sources_lost: int = 0


class DiffDriveController:
    """Command validation, limits, acceleration ramps and the command timeout."""

    def __init__(self, limits: LimitsConfig, base: BaseConfig) -> None:
        self.limits = limits
        self.base = base
        self.stats = CommandStats()
        self.v_cmd = 0.0
        self.w_cmd = 0.0
        self.v_ref = 0.0
        self.w_ref = 0.0
        self._last_ns: int | None = None
        self._timed_out = True
        self.braking = False  # emergency braking towards standstill
        self.a_ref = self.alpha_ref = 0.0  # the reference's accelerations in the last update
        self._feedforward = _feedforward(base)

    def source_lost(self) -> None:
        """The command publisher is gone (its liveliness token was dropped): brake now."""
        self.stats.sources_lost += 1
        self.v_cmd = self.w_cmd = 0.0
        self._last_ns = None
        self._timed_out = True
        self.braking = True

    def command(self, linear_mps: float, angular_radps: float, now_ns: int) -> bool:
        """Submit a command received at ``now_ns``; returns whether it was accepted."""
        lim = self.limits
        self.stats.received += 1
        v, w = float(linear_mps), float(angular_radps)
        if not (math.isfinite(v) and math.isfinite(w)):
            self.stats.refused_nonfinite += 1
            return False
        f = lim.refuse_above_factor
        if abs(v) > f * lim.max_speed_mps or abs(w) > f * lim.max_yaw_rate_radps:
            self.stats.refused_huge += 1
            return False
        vc = min(max(v, -lim.max_reverse_speed_mps), lim.max_speed_mps)
        wc = min(max(w, -lim.max_yaw_rate_radps), lim.max_yaw_rate_radps)
        if vc != v or wc != w:
            self.stats.clamped += 1
        self.stats.accepted += 1
        self.v_cmd, self.w_cmd = vc, wc
        self._last_ns = now_ns
        self._timed_out = False
        self.braking = vc == 0.0 and wc == 0.0
        return True

    def update(self, now_ns: int, dt_s: float) -> tuple[float, float]:
        """Advance the reference velocity by one physics step; returns (v_ref, w_ref)."""
        lim = self.limits
        stale = self._last_ns is None or (now_ns - self._last_ns) > lim.cmd_timeout_s * 1e9
        if stale:
            if not self._timed_out:
                self.stats.timeouts += 1
                self._timed_out = True
            self.v_cmd = self.w_cmd = 0.0
            self.braking = True
        decel = lim.estop_decel_mps2 if self.braking else lim.max_decel_mps2
        v_ref = _ramp(self.v_ref, self.v_cmd, lim.max_accel_mps2, decel, dt_s)
        a = lim.max_yaw_accel_radps2
        yaw_decel = lim.estop_yaw_decel_radps2 if self.braking else a
        w_ref = _ramp(self.w_ref, self.w_cmd, a, yaw_decel, dt_s)
        self.a_ref, self.alpha_ref = (v_ref - self.v_ref) / dt_s, (w_ref - self.w_ref) / dt_s
        self.v_ref, self.w_ref = v_ref, w_ref
        return self.v_ref, self.w_ref

    def wheel_speeds(self) -> tuple[float, float]:
        """Left and right wheel speed commands (rad/s) to the velocity servos: the reference plus
        the acceleration feed-forward (see ``_feedforward``)."""
        b = self.base
        ff_v, ff_w = self._feedforward
        linear = self.v_ref / b.wheel_radius_m + ff_v * self.a_ref
        turn = self.w_ref * b.wheel_separation_m / 2 / b.wheel_radius_m + ff_w * self.alpha_ref
        return linear - turn, linear + turn


def _ramp(cur: float, target: float, accel: float, decel: float, dt: float) -> float:
    """Move ``cur`` towards ``target``, speeding up at ``accel``, slowing down at ``decel``."""
    speeding_up = abs(target) > abs(cur) and target * cur >= 0
    step = (accel if speeding_up else decel) * dt
    return cur + min(max(target - cur, -step), step)


def _feedforward(b: BaseConfig) -> tuple[float, float]:
    """Acceleration feed-forward gains (rad/s of speed command per m/s^2, per rad/s^2).

    A velocity servo alone (torque kv x speed error) needs a speed error to make torque: on an
    emergency ramp at 5 m/s^2 the wheels trailed the reference by ~0.17 m/s, and the robot
    stopped ~35 ms after it did. Like a real drive's velocity loop, the command leads the
    reference by the torque the ramp needs divided by kv: each wheel accelerates its own and its
    rotor's inertia plus half the robot (linear) or its share of the robot's yaw inertia (yaw).
    """
    r, half, kv = b.wheel_radius_m, b.wheel_separation_m / 2, b.motor_kv_nms_per_rad
    j_wheel = 0.4 * b.wheel_mass_kg * r**2 + b.motor_armature_kgm2  # sphere wheels + rotors
    mass = b.mass_kg + 2 * b.wheel_mass_kg + CASTER_MASS_KG
    yaw_inertia = (
        b.mass_kg / 12 * (b.length_m**2 + b.width_m**2)
        + 2 * b.wheel_mass_kg * half**2
        + CASTER_MASS_KG * b.caster_offset_m**2
    )
    # wheel torque = force at the contact x r + own inertia x angular acceleration
    per_mps2 = (mass / 2 * r + j_wheel / r) / kv
    per_radps2 = (yaw_inertia / (2 * half) * r + j_wheel * half / r) / kv
    return per_mps2, per_radps2
