"""Model predictive control of a diff-drive robot that keeps the curb margin in a crowd.

A CasADi NLP over a horizon of ``horizon_steps`` steps of ``dt_s`` (2-3 s) on a unicycle model
with velocity states: ``x = (px, py, yaw, v, omega)``, ``u = (a, alpha)``. Speed and yaw-rate
limits are state bounds, acceleration limits are control bounds, so every constraint is
stage-wise (what structure-exploiting solvers such as fatrop need).

Cost: tracking of a reference sampled from the global path, a terminal goal term, control
effort (yaw rate), smoothness (linear and angular acceleration), and exact (L1) penalties on
slacks. Constraints:

- curb: the signed distance to the nearest untraversable cell at every predicted position is at
  least ``curb_margin_m``. Two models, chosen by measurement (see ``bench/mpc.py``):
  ``linearised`` (default) gives each step a half-plane ``n . p + b >= margin`` from the
  signed-distance value and gradient at the warm-start trajectory, re-linearised and re-solved
  when the true grid shows a violation; ``interpolant`` evaluates a parametric CasADi
  interpolant of a robot-centred patch of the signed-distance layer inside the NLP. A slack with
  an exact penalty keeps the problem feasible when the robot already starts inside the margin
  (it is zero whenever the margin can be kept).
- pedestrians: the distance to every predicted pedestrian at every step is at least
  ``robot_radius_m + radius + pedestrian_margin_m``, soft, with a heavy L1 + quadratic slack
  penalty so that a crowd can never make the problem infeasible. With
  ``passive_pedestrian_clearance``, at a step where a pedestrian (as predicted) would be nearer
  than that to the robot standing still where it is, the bound is that distance, but never less
  than touching (``robot_radius_m + radius``): the robot comes no nearer anyone than standing
  still would leave it, and gives up the margin (not contact) to one who comes nearer. Only
  constraints that can matter enter the NLP: a pedestrian whose every predicted position is
  farther from the robot than the robot can travel by then (speed and acceleration limits) plus
  the clearance is dropped (exact), and each step carries ``pedestrian_slots`` constraints, given
  to the pedestrians nearest the warm-start trajectory at that step. After a solve the trajectory
  is checked against every candidate pedestrian; when one left out of the slots is violated, the
  slots are re-assigned and the NLP re-solved (as for the curb half-planes). By default one slack
  per step is shared by that step's pedestrian constraints (an exact L-infinity penalty): with the
  slots this keeps the stage small (4 controls instead of 13 at 10 pedestrians), which is what the
  structure-exploiting solver's time depends on.

The NLP is built once on SX with ``nlpsol``, with everything that changes per tick in one
parameter vector; each solve only sets parameters and the warm start (the previous solution
shifted by one step; IPOPT also gets the previous multipliers; with no previous solution, a
rollout of the model within the limits that steers towards the reference). The default
solver, fatrop with manual stage structure, a small initial barrier parameter and bound push
(the warm start is good), was chosen by measurement in ``bench/mpc.py`` against IPOPT, tuned
and with its defaults, and sqpmethod. Every solution is verified (dynamics, bounds, the curb
on the true grid); an iterate stopped at the iteration limit is replaced by the rollout of its
controls through the model and verified the same way. When the solver fails or the
verification rejects the trajectory, the command falls back to braking.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np
from pydantic import Field, model_validator

from stack.config import Section

__all__ = [
    "TURNING",
    "MpcConfig",
    "MpcController",
    "MpcResult",
    "bilinear_sample",
    "path_bearing_error",
    "pedestrian_violation",
    "reference_from_path",
]

log = logging.getLogger(__name__)

NX = 5  # px, py, yaw, v, omega
NU = 2  # linear acceleration, angular acceleration
FAR_M = 1.0e3  # where unused pedestrian slots are parked
#: ``MpcResult.status`` of a tick that turns the robot on the spot towards its path
TURNING = "turning to the path"


class MpcConfig(Section):
    """Horizon, limits, weights and solver of the MPC.

    ``curb_margin_m`` is the signed distance required of the robot *centre* (robot half-width
    plus a safety margin), the same quantity the global planner keeps as a hard clearance.
    ``max_pedestrians`` is how many of the nearest reachable pedestrians are checked,
    ``pedestrian_slots`` how many of them constrain each horizon step (see the module
    docstring). ``mu_init`` and ``bound_push`` are fatrop's interior-point settings.
    """

    horizon_steps: int = Field(20, ge=5, le=60)
    dt_s: float = Field(0.1, gt=0)
    max_speed_mps: float = Field(1.2, gt=0)
    min_speed_mps: float = Field(-0.2, le=0)
    max_yaw_rate_radps: float = Field(1.5, gt=0)
    max_accel_mps2: float = Field(1.0, gt=0)
    max_yaw_accel_radps2: float = Field(3.0, gt=0)
    brake_decel_mps2: float = Field(2.0, gt=0)
    curb_margin_m: float = Field(0.45, ge=0)
    robot_radius_m: float = Field(0.35, ge=0)
    pedestrian_radius_m: float = Field(0.3, ge=0)
    pedestrian_margin_m: float = Field(0.3, ge=0)
    max_pedestrians: int = Field(10, ge=0, le=64)
    pedestrian_slots: int = Field(4, ge=0, le=64)
    pedestrian_slack: Literal["shared", "per_slot"] = "shared"
    # Passive safety for people: where a pedestrian walks (as predicted) nearer the robot
    # standing still than the clearance, the robot is asked only to come no nearer than
    # standing still would leave it (the clearance at that step is that distance), and never
    # nearer than touching (``robot_radius_m`` + the pedestrian's radius: one who would walk
    # into it is still avoided). The robot no longer has to flee a walker who stops inside its
    # margin of his own accord. Asked for the whole clearance, the MPC spun the robot on
    # the spot to back away from walkers passing it at 0.85 m in corridor_crowd's 1.8 m
    # corridor (0.95 m asked; backing was refused, the ground behind unseen), until it stood
    # 60 deg across the corridor and none could pass it, for the last 90 s of its goal. False:
    # the whole clearance at every step.
    passive_pedestrian_clearance: bool = True
    reference_speed_mps: float = Field(1.0, gt=0)
    w_track: float = Field(4.0, ge=0)
    w_terminal: float = Field(20.0, ge=0)
    w_heading: float = Field(0.5, ge=0)
    w_goal_speed: float = Field(5.0, ge=0)
    w_yaw_rate: float = Field(0.1, ge=0)
    w_accel: float = Field(0.5, ge=0)
    w_yaw_accel: float = Field(0.05, ge=0)
    w_ped_slack_l1: float = Field(2.0e3, ge=0)
    w_ped_slack_l2: float = Field(2.0e4, ge=0)
    w_curb_slack_l1: float = Field(1.0e5, ge=0)
    w_curb_slack_l2: float = Field(1.0e5, ge=0)
    curb_model: Literal["linearised", "interpolant"] = "linearised"
    curb_relinearise_iters: int = Field(2, ge=0, le=5)
    patch_half_size_m: float = Field(4.0, gt=0)
    patch_resolution_m: float = Field(0.1, gt=0)
    unknown_signed_distance_m: float = 0.0
    solver: Literal["ipopt", "fatrop", "sqp"] = "fatrop"
    ipopt_defaults: bool = False
    max_iter: int = Field(60, ge=1)
    tol: float = Field(1e-4, gt=0)
    mu_init: float = Field(1e-2, gt=0)
    bound_push: float = Field(1e-4, gt=0)
    constraint_tol_m: float = Field(0.02, gt=0)
    # Turn on the spot first when the path leaves the robot more than this far to its side or
    # behind (the bearing of the path point ``turn_lookahead_m`` ahead of the robot's projection
    # onto it), until it is within ``turn_until_deg``; not for the last ``turn_min_path_m`` of a
    # path. A 2 s horizon sees reversing at ``min_speed_mps`` make progress and a half turn make
    # none: on high_curbs_goal, its path to the door behind it, the robot drove 14 m backwards
    # at 0.2 m/s and its goal timed out. None: never.
    turn_in_place_above_deg: float | None = Field(100.0, gt=0, le=180)
    turn_until_deg: float = Field(20.0, gt=0, le=180)
    turn_lookahead_m: float = Field(1.0, gt=0)
    turn_min_path_m: float = Field(1.0, ge=0)
    turn_gain: float = Field(2.0, gt=0)

    @model_validator(mode="after")
    def _turn_hysteresis(self) -> MpcConfig:
        above = self.turn_in_place_above_deg
        if above is not None and self.turn_until_deg > above:
            raise ValueError(
                f"turn_until_deg = {self.turn_until_deg} is more than turn_in_place_above_deg "
                f"= {above}: a turn would stop before it starts"
            )
        return self


@dataclass
class MpcResult:
    """One MPC solve: the command to send now and the predicted trajectory.

    ``ok`` is False when the solver failed and ``command`` is the braking fallback.
    ``states`` is (N+1, 5) ``px, py, yaw, v, omega``; ``controls`` (N, 2) ``a, alpha``.
    ``cost`` is the solver's objective; ``task_cost`` the same without the slack penalties
    (tracking, goal, effort, smoothness), comparable across pedestrian formulations.
    ``max_pedestrian_violation_m`` is measured against every candidate pedestrian. A
    ``status`` ending in "(controls rolled out)" marks an iterate stopped at the iteration
    limit whose controls were rolled out through the model (``states`` is that rollout, and
    it passed the same checks).
    """

    ok: bool
    command: np.ndarray  # (v_mps, omega_radps)
    states: np.ndarray
    controls: np.ndarray
    status: str
    iterations: int = 0
    solves: int = 0
    min_curb_distance_m: float = float("nan")
    max_pedestrian_violation_m: float = 0.0
    curb_violation_m: float = 0.0
    reference: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    cost: float = float("nan")
    task_cost: float = float("nan")


def bilinear_sample(
    values: np.ndarray,
    resolution_m: float,
    origin_xy_m: np.ndarray,
    xy: np.ndarray,
    fill: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear value and gradient of a cell-centred [iy, ix] grid at world points ``xy`` (M,2).

    Points outside the grid and NaN cells read as ``fill``. Returns ``(value (M,), grad (M,2))``.
    """
    v = values
    ny, nx = v.shape
    gx = (xy[:, 0] - origin_xy_m[0]) / resolution_m - 0.5
    gy = (xy[:, 1] - origin_xy_m[1]) / resolution_m - 0.5
    ix0 = np.floor(gx).astype(np.int64)
    iy0 = np.floor(gy).astype(np.int64)
    fx = gx - ix0
    fy = gy - iy0

    def at(iy: np.ndarray, ix: np.ndarray) -> np.ndarray:
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        out = np.full(ix.shape, fill, dtype=np.float64)
        got = v[iy[inside], ix[inside]]
        out[inside] = np.where(np.isfinite(got), got, fill)
        return out

    v00 = at(iy0, ix0)
    v01 = at(iy0, ix0 + 1)
    v10 = at(iy0 + 1, ix0)
    v11 = at(iy0 + 1, ix0 + 1)
    val = (1 - fy) * ((1 - fx) * v00 + fx * v01) + fy * ((1 - fx) * v10 + fx * v11)
    dgx = ((1 - fy) * (v01 - v00) + fy * (v11 - v10)) / resolution_m
    dgy = ((1 - fx) * (v10 - v00) + fx * (v11 - v01)) / resolution_m
    return val, np.stack([dgx, dgy], axis=1)


def _step_toward(value: float, target: float, step: float) -> float:
    """``value`` moved towards ``target`` by at most ``step``."""
    return float(min(max(target, value - step), value + step))


def _project_onto_path(
    path_xy: np.ndarray, position_xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """The polyline (M >= 2, 2), its cumulative arc length, and the arc length of the point
    of it nearest ``position_xy``."""
    path = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    if len(path) == 1:
        path = np.vstack([path, path])
    seg = np.diff(path, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    d = position_xy - path[:-1]
    t = np.clip(np.einsum("ij,ij->i", d, seg) / np.maximum(seg_len**2, 1e-12), 0.0, 1.0)
    proj = path[:-1] + t[:, None] * seg
    i = int(np.argmin(np.linalg.norm(proj - position_xy, axis=1)))
    return path, cum, float(cum[i] + t[i] * seg_len[i])


def path_bearing_error(
    path_xy: np.ndarray, pose: np.ndarray, lookahead_m: float
) -> tuple[float, float]:
    """How far the path turns away from the robot's heading, and how much of it is left.

    Returns ``(error_rad, remaining_m)``: the angle (-pi, pi], left positive, from the heading
    ``pose[2]`` to the path point ``lookahead_m`` beyond the robot's projection onto the path
    (its end if nearer), and the path's length from that projection to its end.
    """
    pose = np.asarray(pose, dtype=np.float64).reshape(3)
    path, cum, s0 = _project_onto_path(path_xy, pose[:2])
    s = min(s0 + lookahead_m, float(cum[-1]))
    q = np.array([np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])])
    d = q - pose[:2]
    if float(np.hypot(*d)) < 1e-6:
        return 0.0, float(cum[-1]) - s0
    err = math.remainder(math.atan2(float(d[1]), float(d[0])) - float(pose[2]), 2.0 * math.pi)
    return err, float(cum[-1]) - s0


def reference_from_path(
    path_xy: np.ndarray,
    position_xy: np.ndarray,
    steps: int,
    dt_s: float,
    speed_mps: float,
    decel_mps2: float,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Sample ``steps`` reference points ahead of the robot's projection onto a polyline.

    The spacing follows ``speed_mps``, slowed so that the reference can stop at the path's end
    with ``decel_mps2``. Returns ``(ref_xy (steps,2), ref_yaw (steps,), reaches_end)``.
    """
    path, cum, s0 = _project_onto_path(path_xy, position_xy)
    seg = np.diff(path, axis=0)
    total = cum[-1]
    s = np.empty(steps)
    pos = float(s0)
    total = float(total)
    for k in range(steps):
        v = min(speed_mps, math.sqrt(2.0 * decel_mps2 * max(total - pos, 0.0)))
        pos = min(pos + v * dt_s, total)
        s[k] = pos
    x = np.interp(s, cum, path[:, 0])
    y = np.interp(s, cum, path[:, 1])
    seg_yaw = np.arctan2(seg[:, 1], seg[:, 0])
    j = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    reaches_end = bool(total - s[-1] < 1e-6)
    return np.stack([x, y], axis=1), seg_yaw[j], reaches_end


def pedestrian_violation(traj_xy: np.ndarray, peds_xy: np.ndarray, clear_m: np.ndarray) -> float:
    """Largest clearance violation (m) of a trajectory (N, 2) to pedestrians (M, N, 2), whose
    clearances ``clear_m`` are (M,) or per step (M, N)."""
    if len(peds_xy) == 0:
        return 0.0
    d = np.linalg.norm(peds_xy - traj_xy[None], axis=2)
    need = np.asarray(clear_m, dtype=np.float64)
    need = need[:, None] if need.ndim == 1 else need
    return float(max(0.0, np.max(need - d)))


def _wrap(a: ca.SX) -> ca.SX:
    return ca.atan2(ca.sin(a), ca.cos(a))


class MpcController:
    """The MPC: builds the parametric NLP once, then solves it each tick with a warm start."""

    def __init__(self, cfg: MpcConfig | None = None) -> None:
        self.cfg = cfg or MpcConfig()
        c = self.cfg
        self.N = c.horizon_steps
        self.P = c.max_pedestrians
        self.K = min(c.pedestrian_slots, c.max_pedestrians)
        self.S = self.K if c.pedestrian_slack == "per_slot" else min(self.K, 1)
        half = c.patch_half_size_m
        self._patch_n = round(2 * half / c.patch_resolution_m) + 1
        self._warm: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._turning = False  # turning on the spot to the path (``turn_in_place_above_deg``)
        #: False: never turn on the spot first (the caller found such turns held: the safety
        #: layer forbids turning beside an obstacle); the MPC solves every tick.
        self.turn_allowed = True
        self._build()

    # ----------------------------------------------------------------------------- building
    def _build(self) -> None:
        c = self.cfg
        N, K, S, dt = self.N, self.K, self.S, c.dt_s
        nsl = S + 1  # pedestrian slacks + curb slack per stage
        nuk = NU + nsl
        X = [ca.SX.sym(f"x{k}", NX) for k in range(N + 1)]
        U = [ca.SX.sym(f"u{k}", nuk) for k in range(N)]
        # parameters
        p_ref = ca.SX.sym("ref", 3, N)  # x, y, yaw per step k=1..N
        p_goal = ca.SX.sym("goalflag", 1)
        p_ped = ca.SX.sym("ped", 2 * K, N) if K else ca.SX(0, N)
        p_pedr = ca.SX.sym("pedr", K, N) if K else ca.SX(0, N)
        if c.curb_model == "linearised":
            p_curb = ca.SX.sym("curb", 3, N)  # nx, ny, b: sd(p) ~= n.p + b
            params = [p_ref, p_goal, p_ped, p_pedr, p_curb]
            sd_fun = None
        else:
            n = self._patch_n
            grid = np.linspace(-c.patch_half_size_m, c.patch_half_size_m, n)
            interp_mode = "linear"
            sd_fun = ca.interpolant("sd", interp_mode, [grid, grid], 1)
            p_patch = ca.SX.sym("patch", n * n)
            p_org = ca.SX.sym("patchorg", 2)
            params = [p_ref, p_goal, p_ped, p_pedr, p_patch, p_org]

        def f(x: ca.SX, u: ca.SX) -> ca.SX:
            v_new = x[3] + dt * u[0]
            w_new = x[4] + dt * u[1]
            v_mid = 0.5 * (x[3] + v_new)
            w_mid = 0.5 * (x[4] + w_new)
            th_mid = x[2] + 0.5 * dt * w_mid
            return ca.vertcat(
                x[0] + dt * v_mid * ca.cos(th_mid),
                x[1] + dt * v_mid * ca.sin(th_mid),
                x[2] + dt * w_mid,
                v_new,
                w_new,
            )

        w: list[ca.SX] = []
        g: list[ca.SX] = []
        self._g_kind: list[str] = []
        J = 0  # the objective
        J_slack = 0  # its slack penalties
        for k in range(N):
            xk, uk = X[k], U[k]
            w += [xk, uk]
            xn = f(xk, uk[:NU])
            # stage k: dynamics gap, then the constraints on the predicted x_{k+1} = f(x_k, u_k)
            # with the slacks of u_k, so that every constraint involves one stage only
            g.append(X[k + 1] - xn)
            self._g_kind += ["dyn"] * NX
            self._add_path_constraints(g, xn, uk, k, params, sd_fun)
            ref = p_ref[:, k]
            xk1 = X[k + 1]
            wt = c.w_track if k < N - 1 else c.w_track + c.w_terminal
            J += wt * ca.sumsqr(xk1[:2] - ref[:2])
            J += c.w_heading * (1 - ca.cos(xk1[2] - ref[2]))
            J += c.w_goal_speed * p_goal[0] * (k + 1) / N * xk1[3] ** 2
            J += c.w_yaw_rate * xk1[4] ** 2
            J += c.w_accel * uk[0] ** 2 + c.w_yaw_accel * uk[1] ** 2
            s_ped = uk[NU : NU + S]
            s_curb = uk[NU + S]
            if S:
                J_slack += c.w_ped_slack_l1 * ca.sum1(s_ped)
                J_slack += c.w_ped_slack_l2 * ca.sumsqr(s_ped)
            J_slack += c.w_curb_slack_l1 * s_curb + c.w_curb_slack_l2 * s_curb**2
        w.append(X[N])
        self._w = ca.vertcat(*w)
        self._g = ca.vertcat(*g)
        self._p = ca.vertcat(*[ca.vec(p) for p in params])
        self._param_shapes = [p.shape for p in params]
        self._nw = self._w.shape[0]
        self._nuk = nuk
        nlp = {"x": self._w, "p": self._p, "f": J + J_slack, "g": self._g}
        self._solver = ca.nlpsol("mpc", *self._solver_args(), nlp | {}, self._solver_opts())
        self._bounds()

    def _add_path_constraints(
        self,
        g: list,
        xk: ca.SX,
        uk: ca.SX,
        k: int,
        params: list,
        sd_fun: ca.Function | None,
    ) -> None:
        """Curb and pedestrian constraints on state ``xk`` = x_{k+1}, slacks from ``uk``."""
        c = self.cfg
        K, S = self.K, self.S
        s_ped = uk[NU : NU + S]
        s_curb = uk[NU + S]
        if c.curb_model == "linearised":
            curb = params[4][:, k]
            sd = curb[0] * xk[0] + curb[1] * xk[1] + curb[2]
        else:
            rel = xk[:2] - params[5]
            sd = sd_fun(ca.vertcat(rel[0], rel[1]), params[4])
        g.append(sd - c.curb_margin_m + s_curb)
        self._g_kind.append("curb")
        if K:
            ped = params[2][:, k]
            rad = params[3][:, k]
            for j in range(K):
                d = ca.sqrt((xk[0] - ped[2 * j]) ** 2 + (xk[1] - ped[2 * j + 1]) ** 2 + 1e-6)
                g.append(d - rad[j] + s_ped[j if S > 1 else 0])
                self._g_kind.append("ped")

    def _solver_args(self) -> tuple[str]:
        return ({"ipopt": "ipopt", "fatrop": "fatrop", "sqp": "sqpmethod"}[self.cfg.solver],)

    def _solver_opts(self) -> dict:
        c = self.cfg
        common = {"print_time": False, "error_on_fail": False}
        if c.solver == "ipopt":
            if c.ipopt_defaults:
                return common | {"ipopt": {"print_level": 0, "sb": "yes"}}
            return common | {
                "ipopt": {
                    "print_level": 0,
                    "sb": "yes",
                    "max_iter": c.max_iter,
                    "tol": c.tol,
                    "acceptable_tol": 1e-2,
                    "acceptable_iter": 3,
                    "warm_start_init_point": "yes",
                    "warm_start_bound_push": 1e-6,
                    "warm_start_mult_bound_push": 1e-6,
                    "warm_start_slack_bound_push": 1e-6,
                    "mu_init": 1e-2,
                    "mu_strategy": "adaptive",
                    "linear_solver": "mumps",
                    "hessian_approximation": "exact",
                    "nlp_scaling_method": "none",
                }
            }
        if c.solver == "fatrop":
            nx = [NX] * (self.N + 1)
            nu = [self._nuk] * self.N + [0]
            return common | {
                "structure_detection": "manual",
                "nx": nx,
                "nu": nu,
                "ng": self._stage_ng(),
                "N": self.N,
                "fatrop": {
                    "print_level": 0,
                    "max_iter": c.max_iter,
                    "tol": c.tol,
                    "mu_init": c.mu_init,
                    "bound_push": c.bound_push,
                },
            }
        return common | {
            "qpsol": "qrqp",
            "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False},
            "max_iter": c.max_iter,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "convexify_strategy": "regularize",
            "tol_pr": c.tol,
            "tol_du": c.tol,
        }

    def _stage_ng(self) -> list[int]:
        return [1 + self.K] * self.N + [0]

    def _bounds(self) -> None:
        c = self.cfg
        N, S = self.N, self.S
        lbx, ubx = [], []
        big = np.inf
        for _k in range(N):
            xl = [-big, -big, -big, c.min_speed_mps, -c.max_yaw_rate_radps]
            xu = [big, big, big, c.max_speed_mps, c.max_yaw_rate_radps]
            lbx += xl + [-c.max_accel_mps2, -c.max_yaw_accel_radps2] + [0.0] * (S + 1)
            ubx += xu + [c.max_accel_mps2, c.max_yaw_accel_radps2] + [big] * (S + 1)
        lbx += [-big, -big, -big, c.min_speed_mps, -c.max_yaw_rate_radps]
        ubx += [big, big, big, c.max_speed_mps, c.max_yaw_rate_radps]
        self._lbx = np.array(lbx)
        self._ubx = np.array(ubx)
        kinds = np.array(self._g_kind)
        self._lbg = np.where(kinds == "dyn", 0.0, 0.0)
        self._ubg = np.where(kinds == "dyn", 0.0, np.inf)
        self._kinds = kinds
        stride = NX + self._nuk
        self._ix_state = np.array(
            [k * stride + i for k in range(N + 1) for i in range(NX)]
        ).reshape(N + 1, NX)
        self._ix_ctrl = np.array(
            [k * stride + NX + i for k in range(N) for i in range(NU)]
        ).reshape(N, NU)

    # ------------------------------------------------------------------------------ solving
    def reset(self) -> None:
        """Forget the warm start (a new goal, or after a fallback)."""
        self._warm = None
        self._lam_x = None
        self._lam_g = None
        self._turning = False

    def _turn_first(
        self, pose: np.ndarray, v0: float, w0: float, path_xy: np.ndarray
    ) -> MpcResult | None:
        """The command that turns the robot on the spot towards a path that leaves it to the
        side or behind (``turn_in_place_above_deg``), or None when the MPC should drive.

        Translation brakes at ``brake_decel_mps2``; the yaw rate goes towards
        ``turn_gain`` times the bearing error within the rate and acceleration limits. The
        states are that command held over the horizon. The warm start is dropped: the MPC
        starts afresh once the robot faces its path.
        """
        c = self.cfg
        if c.turn_in_place_above_deg is None or not self.turn_allowed:
            self._turning = False
            return None
        err, left = path_bearing_error(path_xy, pose, c.turn_lookahead_m)
        limit = c.turn_until_deg if self._turning else c.turn_in_place_above_deg
        if left <= c.turn_min_path_m or abs(err) <= math.radians(limit):
            self._turning = False
            return None
        self.reset()
        self._turning = True
        dt = c.dt_s
        want = float(np.clip(c.turn_gain * err, -c.max_yaw_rate_radps, c.max_yaw_rate_radps))
        dv, dw = c.brake_decel_mps2 * dt, c.max_yaw_accel_radps2 * dt
        st = np.zeros((self.N + 1, NX))
        st[0] = [pose[0], pose[1], pose[2], v0, w0]
        for k in range(self.N):
            px, py, yaw, v, w = st[k]
            v_next, w_next = _step_toward(v, 0.0, dv), _step_toward(w, want, dw)
            st[k + 1] = [
                px + dt * v_next * math.cos(yaw),
                py + dt * v_next * math.sin(yaw),
                yaw + dt * w_next,
                v_next,
                w_next,
            ]
        controls = np.diff(st[:, 3:], axis=0) / dt
        return MpcResult(
            ok=True,
            command=st[1, 3:].copy(),
            states=st,
            controls=controls,
            status=TURNING,
        )

    def _initial_guess(self, x0: np.ndarray, ref: np.ndarray) -> np.ndarray:
        N = self.N
        w = np.zeros(self._nw)
        if self._warm is not None:
            prev = self._warm
            st = prev[self._ix_state]
            ct = prev[self._ix_ctrl]
            st = np.vstack([st[1:], st[-1:]])
            ct = np.vstack([ct[1:], ct[-1:] * 0.0])
            st[0] = x0
            w[self._ix_state] = st
            w[self._ix_ctrl] = ct
            return w
        # cold: a rollout of the model within the limits that steers towards the reference
        c = self.cfg
        dt = c.dt_s
        st = np.zeros((N + 1, NX))
        ct = np.zeros((N, NU))
        st[0] = x0
        for k in range(N):
            x = st[k]
            dx, dy = ref[k, 0] - x[0], ref[k, 1] - x[1]
            err = math.atan2(
                math.sin(math.atan2(dy, dx) - x[2]), math.cos(math.atan2(dy, dx) - x[2])
            )
            dist = math.hypot(dx, dy)
            w_des = min(max(2.0 * err, -c.max_yaw_rate_radps), c.max_yaw_rate_radps)
            v_des = min(c.reference_speed_mps, dist / max((k + 1) * dt, dt)) * max(
                math.cos(err), 0.0
            )
            a = min(max((v_des - x[3]) / dt, -c.max_accel_mps2), c.max_accel_mps2)
            al = min(max((w_des - x[4]) / dt, -c.max_yaw_accel_radps2), c.max_yaw_accel_radps2)
            v_new = min(max(x[3] + dt * a, c.min_speed_mps), c.max_speed_mps)
            w_new = min(max(x[4] + dt * al, -c.max_yaw_rate_radps), c.max_yaw_rate_radps)
            a, al = (v_new - x[3]) / dt, (w_new - x[4]) / dt
            v_mid, w_mid = 0.5 * (x[3] + v_new), 0.5 * (x[4] + w_new)
            th_mid = x[2] + 0.5 * dt * w_mid
            st[k + 1] = [
                x[0] + dt * v_mid * math.cos(th_mid),
                x[1] + dt * v_mid * math.sin(th_mid),
                x[2] + dt * w_mid,
                v_new,
                w_new,
            ]
            ct[k] = [a, al]
        w[self._ix_ctrl] = ct
        w[self._ix_state] = st
        return w

    def solve(
        self,
        pose: np.ndarray,
        velocity: np.ndarray,
        path_xy: np.ndarray,
        signed_distance_m: np.ndarray,
        resolution_m: float,
        origin_xy_m: np.ndarray,
        pedestrians_xy: np.ndarray | None = None,
        pedestrian_radii_m: np.ndarray | None = None,
    ) -> MpcResult:
        """Solve one tick.

        ``pose`` (x, y, yaw) and ``velocity`` (v, omega) in the map frame; ``path_xy`` (M,2) the
        global path to follow, ending at the goal; the signed-distance layer with its grid
        geometry; ``pedestrians_xy`` (P, N, 2) predicted positions at steps 1..N (or (P, 2)
        held constant), ``pedestrian_radii_m`` (P,) (default ``pedestrian_radius_m``).
        """
        c = self.cfg
        N = self.N
        pose = np.asarray(pose, dtype=np.float64).reshape(3)
        velocity = np.asarray(velocity, dtype=np.float64).reshape(2)
        if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(velocity))):
            return self._fallback(pose, velocity, "non-finite state")
        v0 = float(np.clip(velocity[0], c.min_speed_mps, c.max_speed_mps))
        w0 = float(np.clip(velocity[1], -c.max_yaw_rate_radps, c.max_yaw_rate_radps))
        x0 = np.array([pose[0], pose[1], pose[2], v0, w0])
        turn = self._turn_first(pose, v0, w0, path_xy)
        if turn is not None:
            return turn
        ref_xy, ref_yaw, at_end = reference_from_path(
            path_xy, pose[:2], N, c.dt_s, c.reference_speed_mps, 0.5 * c.max_accel_mps2
        )
        # unwrap reference yaw near the current heading so that 1-cos stays well conditioned
        ref_yaw = pose[2] + np.arctan2(np.sin(ref_yaw - pose[2]), np.cos(ref_yaw - pose[2]))
        ref = np.vstack([ref_xy.T, ref_yaw[None]])
        goal_flag = 1.0 if at_end else 0.0
        peds, clear = self._candidates(pose[:2], v0, pedestrians_xy, pedestrian_radii_m)
        sd_grid = (np.asarray(signed_distance_m, dtype=np.float64), float(resolution_m))
        origin = np.asarray(origin_xy_m, dtype=np.float64)

        w_init = self._initial_guess(x0, ref_xy)
        lbx = self._lbx.copy()
        ubx = self._ubx.copy()
        lbx[self._ix_state[0]] = x0
        ubx[self._ix_state[0]] = x0
        total_iter = 0
        solves = 0
        traj = w_init[self._ix_state][1:, :2]
        result_w = None
        status = "not solved"
        curb_params = None
        fixed = [ref, [goal_flag]]
        for _ in range(1 + c.curb_relinearise_iters):
            ped_p, ped_r = self._assign_slots(traj, peds, clear)
            if c.curb_model == "linearised":
                val, grad = bilinear_sample(
                    sd_grid[0], sd_grid[1], origin, traj, fill=c.unknown_signed_distance_m
                )
                b = val - np.einsum("ij,ij->i", grad, traj)
                curb_params = np.vstack([grad.T, b[None]])
                extra = [curb_params]
            else:
                extra = list(self._patch_params(pose[:2], sd_grid, origin))
            self._init_slacks(w_init, ped_p, ped_r, curb_params)
            p = np.concatenate([np.ravel(a, order="F") for a in [*fixed, ped_p, ped_r, *extra]])
            args = {
                "x0": w_init,
                "p": p,
                "lbx": lbx,
                "ubx": ubx,
                "lbg": self._lbg,
                "ubg": self._ubg,
            }
            if self._lam_g is not None and c.solver == "ipopt":
                args["lam_x0"] = self._lam_x
                args["lam_g0"] = self._lam_g
            sol = self._solver(**args)
            stats = self._solver.stats()
            solves += 1
            total_iter += int(stats.get("iter_count", 0))
            status = str(stats.get("return_status", stats.get("success", "")))
            wsol = sol["x"].full().ravel()
            if not np.all(np.isfinite(wsol)):
                result_w = None
                break
            result_w = wsol
            cost = float(sol["f"])
            if c.solver == "ipopt":
                self._lam_x = sol["lam_x"].full().ravel()
                self._lam_g = sol["lam_g"].full().ravel()
            traj_new = wsol[self._ix_state][1:, :2]
            # the curb on the true grid at the start and along the new trajectory
            sd_now, _ = bilinear_sample(
                sd_grid[0],
                sd_grid[1],
                origin,
                np.vstack([pose[None, :2], traj_new]),
                fill=c.unknown_signed_distance_m,
            )
            again = self._missed_pedestrian(traj_new, peds, clear, ped_p, ped_r)
            # re-linearise only where the half-planes were optimistic (the true grid is violated)
            again = again or (
                c.curb_model == "linearised"
                and np.min(sd_now[1:]) < c.curb_margin_m - c.constraint_tol_m
            )
            if not again:
                break
            traj = traj_new
            w_init = wsol
        if result_w is None:
            return self._fallback(pose, velocity, f"solver failed: {status}", ref_xy)
        states = result_w[self._ix_state]
        controls = result_w[self._ix_ctrl]
        # verify the solution: dynamics, bounds and curb on the true grid
        start_sd, true_sd = sd_now[:1], sd_now[1:]
        dyn_ok = self._dynamics_ok(x0, states, controls)
        if not dyn_ok and np.max(np.abs(states[0] - x0)) <= 1e-5:
            # an iterate stopped short of convergence (iteration limit) keeps the dynamics
            # only approximately: its controls, kept within their bounds and the speed and
            # yaw-rate limits, are rolled out through the model, and that exact trajectory is
            # what is verified and followed
            controls = self._saturate(x0, controls)
            states = self._rollout(x0, controls)
            result_w = result_w.copy()
            result_w[self._ix_state] = states
            result_w[self._ix_ctrl] = controls
            sd_roll, _ = bilinear_sample(
                sd_grid[0], sd_grid[1], origin, states[1:, :2], fill=c.unknown_signed_distance_m
            )
            true_sd = sd_roll
            dyn_ok = True
            status = f"{status} (controls rolled out)"
        curb_viol = float(max(0.0, np.max(c.curb_margin_m - true_sd)))
        ped_viol = pedestrian_violation(states[1:, :2], peds, clear)
        bounds_ok = bool(np.all(result_w >= lbx - 1e-4) and np.all(result_w <= ubx + 1e-4))
        # starting inside the margin is tolerated while the robot is moving out of it
        curb_ok = curb_viol <= c.constraint_tol_m or (
            start_sd[0] < c.curb_margin_m and np.all(true_sd >= start_sd[0] - c.constraint_tol_m)
        )
        if not (dyn_ok and bounds_ok and curb_ok):
            why = "dynamics" if not dyn_ok else "bounds" if not bounds_ok else "curb margin"
            self.reset()
            return self._fallback(pose, velocity, f"rejected solution ({why}): {status}", ref_xy)
        self._warm = result_w
        cmd = np.array([states[1, 3], states[1, 4]])
        return MpcResult(
            ok=True,
            command=cmd,
            states=states,
            controls=controls,
            status=status,
            iterations=total_iter,
            solves=solves,
            min_curb_distance_m=float(np.min(true_sd)),
            max_pedestrian_violation_m=ped_viol,
            curb_violation_m=curb_viol,
            reference=ref_xy,
            cost=cost,
            task_cost=cost - self._slack_penalty(result_w),
        )

    # ------------------------------------------------------------------------------ helpers
    def _init_slacks(
        self, w: np.ndarray, ped_p: np.ndarray, rad: np.ndarray, curb: np.ndarray | None
    ) -> None:
        """Start the slacks where the initial guess makes the soft constraints hold."""
        N, K, S = self.N, self.K, self.S
        stride = NX + self._nuk
        base = np.arange(N) * stride + NX + NU
        xy = w[self._ix_state][1:, :2]
        if K:
            slots = ped_p.reshape(K, 2, N).transpose(0, 2, 1)
            d = np.linalg.norm(xy[None] - slots, axis=2)  # (K, N)
            viol = np.maximum(rad - d, 0.0)
            if S == 1:
                viol = viol.max(axis=0, keepdims=True)
            w[base[None, :] + np.arange(S)[:, None]] = viol + 1e-3 * (viol > 0)
        if curb is not None:
            sd = np.einsum("ij,ij->i", curb[:2].T, xy) + curb[2]
            w[base + S] = np.maximum(self.cfg.curb_margin_m - sd, 0.0)

    def _slack_penalty(self, w: np.ndarray) -> float:
        """The slack penalties of the objective at ``w`` (what the task cost leaves out)."""
        c = self.cfg
        stride = NX + self._nuk
        base = np.arange(self.N) * stride + NX + NU
        s_ped = w[base[:, None] + np.arange(self.S)[None, :]]
        s_curb = w[base + self.S]
        ped = c.w_ped_slack_l1 * np.sum(s_ped) + c.w_ped_slack_l2 * np.sum(s_ped**2)
        return float(
            ped + c.w_curb_slack_l1 * np.sum(s_curb) + c.w_curb_slack_l2 * np.sum(s_curb**2)
        )

    def _reach_m(self, v0: float) -> np.ndarray:
        """Upper bound (N,) on the distance the robot centre can travel by steps 1..N."""
        c = self.cfg
        vmax = max(c.max_speed_mps, -c.min_speed_mps)
        steps = np.arange(1, self.N + 1)
        speed = np.minimum(vmax, abs(v0) + c.max_accel_mps2 * c.dt_s * steps)
        return np.cumsum(speed) * c.dt_s

    def _candidates(
        self,
        robot_xy: np.ndarray,
        v0: float,
        peds: np.ndarray | None,
        radii: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The ``max_pedestrians`` nearest predicted pedestrians that the robot can reach.

        Returns ``(xy (M, N, 2), clearance (M, N))`` with the required centre distance
        ``robot_radius_m + radius + pedestrian_margin_m`` at each step (with
        ``passive_pedestrian_clearance``, no more than the distance to the robot standing at
        ``robot_xy``); a pedestrian whose every predicted
        position lies farther from the robot than it can travel plus that clearance can never
        constrain the trajectory and is dropped.
        """
        c = self.cfg
        N, P = self.N, self.P
        empty = (np.zeros((0, N, 2)), np.zeros((0, N)))
        if peds is None or not P:
            return empty
        arr = np.asarray(peds, dtype=np.float64)
        if arr.size == 0:
            return empty
        if arr.ndim == 2:
            arr = np.repeat(arr[:, None, :], N, axis=1)
        if arr.shape[1] < N:
            arr = np.concatenate([arr, np.repeat(arr[:, -1:], N - arr.shape[1], 1)], 1)
        arr = arr[:, :N]
        r = (
            np.full(len(arr), c.pedestrian_radius_m)
            if radii is None
            else np.asarray(radii, dtype=np.float64).reshape(-1)
        )
        finite = np.all(np.isfinite(arr), axis=(1, 2)) & np.isfinite(r)
        arr, r = arr[finite], r[finite]
        clear = c.robot_radius_m + r + c.pedestrian_margin_m
        d = np.linalg.norm(arr - robot_xy, axis=2)  # (M, N)
        reachable = np.any(d - clear[:, None] <= self._reach_m(v0)[None, :], axis=1)
        arr, clear, d = arr[reachable], clear[reachable], d[reachable]
        keep = np.argsort(np.min(d, axis=1))[:P]
        arr, clear, d = arr[keep], clear[keep], d[keep]
        steps = np.repeat(clear[:, None], N, axis=1)
        if c.passive_pedestrian_clearance:
            # no more than standing still leaves, and never less than touching
            contact = (clear - c.pedestrian_margin_m)[:, None]
            steps = np.minimum(steps, np.maximum(d, contact))
        return arr, steps

    def _assign_slots(
        self, traj: np.ndarray, peds: np.ndarray, clear: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Give each step's ``pedestrian_slots`` to the pedestrians nearest the trajectory.

        ``traj`` (N, 2) is the trajectory the solve starts from. Returns ``(xy (2K, N),
        clearance (K, N))``; unused slots are parked ``FAR_M`` away.
        """
        N, K = self.N, self.K
        xy = np.full((K, N, 2), FAR_M)
        xy[:, :, 0] += traj[None, :, 0]
        xy[:, :, 1] = traj[None, :, 1]
        rad = np.zeros((K, N))
        M = len(peds)
        if K and M:
            gap = np.linalg.norm(peds - traj[None], axis=2) - clear  # (M, N)
            n = min(K, M)
            order = np.argsort(gap, axis=0)[:n]  # (n, N)
            cols = np.arange(N)[None, :]
            xy[:n] = peds[order, cols]
            rad[:n] = clear[order, cols]
        # rows: [x_j, y_j] interleaved per slot, columns: steps
        return xy.transpose(0, 2, 1).reshape(2 * K, N), rad

    def _missed_pedestrian(
        self,
        traj: np.ndarray,
        peds: np.ndarray,
        clear: np.ndarray,
        ped_p: np.ndarray,
        ped_r: np.ndarray,
    ) -> bool:
        """True when a pedestrian left out of the slots is violated more than the slotted ones."""
        if len(peds) <= self.K:
            return False
        K, N = self.K, self.N
        slots = ped_p.reshape(K, 2, N).transpose(0, 2, 1)
        slotted = np.max(np.maximum(ped_r - np.linalg.norm(slots - traj[None], axis=2), 0), 0)
        every = np.max(np.maximum(clear - np.linalg.norm(peds - traj[None], axis=2), 0), 0)
        return bool(np.any(every > slotted + self.cfg.constraint_tol_m))

    def _model(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The discrete model of the NLP on rows of states (M, 5) and controls (M, 2)."""
        dt = self.cfg.dt_s
        v_new = x[:, 3] + dt * u[:, 0]
        w_new = x[:, 4] + dt * u[:, 1]
        v_mid = 0.5 * (x[:, 3] + v_new)
        w_mid = 0.5 * (x[:, 4] + w_new)
        th_mid = x[:, 2] + 0.5 * dt * w_mid
        return np.stack(
            [
                x[:, 0] + dt * v_mid * np.cos(th_mid),
                x[:, 1] + dt * v_mid * np.sin(th_mid),
                x[:, 2] + dt * w_mid,
                v_new,
                w_new,
            ],
            axis=1,
        )

    def _rollout(self, x0: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """States (N+1, 5) of the model driven from ``x0`` by ``controls`` (N, 2)."""
        st = np.empty((self.N + 1, NX))
        st[0] = x0
        for k in range(self.N):
            st[k + 1] = self._model(st[k : k + 1], controls[k : k + 1])[0]
        return st

    def _saturate(self, x0: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """``controls`` (N, 2) clipped to their bounds and, step by step from ``x0``, to what
        keeps the speed and yaw rate within theirs: an unconverged iterate's controls can
        carry the rolled-out speed past its limit, a plan no tick may follow."""
        c = self.cfg
        dt = c.dt_s
        lo_u = np.array([-c.max_accel_mps2, -c.max_yaw_accel_radps2])
        lo_x = np.array([c.min_speed_mps, -c.max_yaw_rate_radps])
        hi_x = np.array([c.max_speed_mps, c.max_yaw_rate_radps])
        out = np.clip(np.asarray(controls, dtype=np.float64), lo_u, -lo_u)
        vw = np.clip(np.asarray(x0, dtype=np.float64)[3:5], lo_x, hi_x)
        for k in range(len(out)):
            out[k] = np.clip(
                out[k], np.maximum(lo_u, (lo_x - vw) / dt), np.minimum(-lo_u, (hi_x - vw) / dt)
            )
            vw = vw + dt * out[k]
        return out

    def _dynamics_ok(self, x0: np.ndarray, states: np.ndarray, controls: np.ndarray) -> bool:
        nxt = self._model(states[:-1], controls)
        return bool(
            np.max(np.abs(states[0] - x0)) <= 1e-5 and np.max(np.abs(nxt - states[1:])) < 1e-3
        )

    def _patch_params(
        self, robot_xy: np.ndarray, sd_grid: tuple[np.ndarray, float], origin: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        c = self.cfg
        n = self._patch_n
        g = np.linspace(-c.patch_half_size_m, c.patch_half_size_m, n)
        org = np.round(robot_xy / c.patch_resolution_m) * c.patch_resolution_m
        gx, gy = np.meshgrid(g + org[0], g + org[1], indexing="ij")
        val, _ = bilinear_sample(
            sd_grid[0],
            sd_grid[1],
            origin,
            np.stack([gx.ravel(), gy.ravel()], axis=1),
            fill=c.unknown_signed_distance_m,
        )
        # casadi interpolant coefficients: first grid dimension fastest
        vals = val.reshape(n, n).ravel(order="F")
        return vals, org

    def _fallback(
        self, pose: np.ndarray, velocity: np.ndarray, why: str, ref: np.ndarray | None = None
    ) -> MpcResult:
        """Brake towards standstill at ``brake_decel_mps2``; forget the warm start."""
        c = self.cfg
        self.reset()
        log.debug("MPC fallback to braking: %s", why)
        v = float(velocity[0]) if np.isfinite(velocity[0]) else 0.0
        w = float(velocity[1]) if np.isfinite(velocity[1]) else 0.0
        v_cmd = _step_toward(v, 0.0, c.brake_decel_mps2 * c.dt_s)
        w_cmd = _step_toward(w, 0.0, c.max_yaw_accel_radps2 * c.dt_s)
        v_cmd = float(np.clip(v_cmd, c.min_speed_mps, c.max_speed_mps))
        w_cmd = float(np.clip(w_cmd, -c.max_yaw_rate_radps, c.max_yaw_rate_radps))
        st = np.zeros((self.N + 1, NX))
        st[:] = np.concatenate([np.nan_to_num(pose), [v_cmd, w_cmd]])
        return MpcResult(
            ok=False,
            command=np.array([v_cmd, w_cmd]),
            states=st,
            controls=np.zeros((self.N, NU)),
            status=why,
            reference=np.zeros((0, 2)) if ref is None else ref,
        )
