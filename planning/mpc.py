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
  penalty so that a crowd can never make the problem infeasible.

The NLP is built once, with everything that changes per tick as parameters; each solve only
sets parameters and the warm start (the previous solution shifted by one step). When the solver
fails or returns a trajectory that violates the constraints, the command falls back to braking.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np
from pydantic import Field

from stack.config import Section

__all__ = [
    "MpcConfig",
    "MpcController",
    "MpcResult",
    "bilinear_sample",
    "reference_from_path",
]

log = logging.getLogger(__name__)

NX = 5  # px, py, yaw, v, omega
NU = 2  # linear acceleration, angular acceleration
FAR_M = 1.0e3  # where unused pedestrian slots are parked


class MpcConfig(Section):
    """Horizon, limits, weights and solver of the MPC.

    ``curb_margin_m`` is the signed distance required of the robot *centre* (robot half-width
    plus a safety margin), the same quantity the global planner keeps as a hard clearance.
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
    w_curb_slack_l1: float = Field(1.0e4, ge=0)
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
    constraint_tol_m: float = Field(0.02, gt=0)


@dataclass
class MpcResult:
    """One MPC solve: the command to send now and the predicted trajectory.

    ``ok`` is False when the solver failed and ``command`` is the braking fallback.
    ``states`` is (N+1, 5) ``px, py, yaw, v, omega``; ``controls`` (N, 2) ``a, alpha``.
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
    path = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    if len(path) == 1:
        path = np.vstack([path, path])
    seg = np.diff(path, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = cum[-1]
    d = position_xy - path[:-1]
    t = np.clip(np.einsum("ij,ij->i", d, seg) / np.maximum(seg_len**2, 1e-12), 0.0, 1.0)
    proj = path[:-1] + t[:, None] * seg
    i = int(np.argmin(np.linalg.norm(proj - position_xy, axis=1)))
    s0 = cum[i] + t[i] * seg_len[i]
    s = np.empty(steps)
    pos = s0
    for k in range(steps):
        remaining = max(total - pos, 0.0)
        v = min(speed_mps, np.sqrt(2.0 * decel_mps2 * remaining))
        pos = min(pos + v * dt_s, total)
        s[k] = pos
    x = np.interp(s, cum, path[:, 0])
    y = np.interp(s, cum, path[:, 1])
    seg_yaw = np.arctan2(seg[:, 1], seg[:, 0])
    j = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    reaches_end = bool(total - s[-1] < 1e-6)
    return np.stack([x, y], axis=1), seg_yaw[j], reaches_end


def _wrap(a: ca.SX) -> ca.SX:
    return ca.atan2(ca.sin(a), ca.cos(a))


class MpcController:
    """The MPC: builds the parametric NLP once, then solves it each tick with a warm start."""

    def __init__(self, cfg: MpcConfig | None = None) -> None:
        self.cfg = cfg or MpcConfig()
        c = self.cfg
        self.N = c.horizon_steps
        self.P = c.max_pedestrians
        half = c.patch_half_size_m
        self._patch_n = round(2 * half / c.patch_resolution_m) + 1
        self._warm: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._build()

    # ----------------------------------------------------------------------------- building
    def _build(self) -> None:
        c = self.cfg
        N, P, dt = self.N, self.P, c.dt_s
        nsl = P + 1  # pedestrian slacks + curb slack per stage
        nuk = NU + nsl
        X = [ca.SX.sym(f"x{k}", NX) for k in range(N + 1)]
        U = [ca.SX.sym(f"u{k}", nuk) for k in range(N)]
        # parameters
        p_ref = ca.SX.sym("ref", 3, N)  # x, y, yaw per step k=1..N
        p_goal = ca.SX.sym("goalflag", 1)
        p_ped = ca.SX.sym("ped", 2 * P, N) if P else ca.SX(0, N)
        p_pedr = ca.SX.sym("pedr", P) if P else ca.SX(0, 1)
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
        J = 0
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
            s_ped = uk[NU : NU + P]
            s_curb = uk[NU + P]
            if P:
                J += c.w_ped_slack_l1 * ca.sum1(s_ped) + c.w_ped_slack_l2 * ca.sumsqr(s_ped)
            J += c.w_curb_slack_l1 * s_curb + c.w_curb_slack_l2 * s_curb**2
        w.append(X[N])
        self._w = ca.vertcat(*w)
        self._g = ca.vertcat(*g)
        self._p = ca.vertcat(*[ca.vec(p) for p in params])
        self._param_shapes = [p.shape for p in params]
        self._nw = self._w.shape[0]
        self._nuk = nuk
        nlp = {"x": self._w, "p": self._p, "f": J, "g": self._g}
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
        P = self.P
        s_ped = uk[NU : NU + P]
        s_curb = uk[NU + P]
        if c.curb_model == "linearised":
            curb = params[4][:, k]
            sd = curb[0] * xk[0] + curb[1] * xk[1] + curb[2]
        else:
            rel = xk[:2] - params[5]
            sd = sd_fun(ca.vertcat(rel[0], rel[1]), params[4])
        g.append(sd - c.curb_margin_m + s_curb)
        self._g_kind.append("curb")
        if P:
            ped = params[2][:, k]
            rad = params[3]
            for j in range(P):
                d = ca.sqrt((xk[0] - ped[2 * j]) ** 2 + (xk[1] - ped[2 * j + 1]) ** 2 + 1e-6)
                g.append(d - rad[j] + s_ped[j])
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
                "fatrop": {"print_level": 0, "max_iter": c.max_iter, "tol": c.tol},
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
        return [1 + self.P] * self.N + [0]

    def _bounds(self) -> None:
        c = self.cfg
        N, P = self.N, self.P
        lbx, ubx = [], []
        big = np.inf
        for _k in range(N):
            xl = [-big, -big, -big, c.min_speed_mps, -c.max_yaw_rate_radps]
            xu = [big, big, big, c.max_speed_mps, c.max_yaw_rate_radps]
            lbx += xl + [-c.max_accel_mps2, -c.max_yaw_accel_radps2] + [0.0] * (P + 1)
            ubx += xu + [c.max_accel_mps2, c.max_yaw_accel_radps2] + [big] * (P + 1)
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
        # cold: roll the current velocity forward, heading towards the reference
        st = np.zeros((N + 1, NX))
        st[0] = x0
        for k in range(N):
            th, v = st[k, 2], st[k, 3]
            st[k + 1] = [
                st[k, 0] + self.cfg.dt_s * v * np.cos(th),
                st[k, 1] + self.cfg.dt_s * v * np.sin(th),
                th + self.cfg.dt_s * st[k, 4],
                v,
                st[k, 4],
            ]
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
        ref_xy, ref_yaw, at_end = reference_from_path(
            path_xy, pose[:2], N, c.dt_s, c.reference_speed_mps, 0.5 * c.max_accel_mps2
        )
        # unwrap reference yaw near the current heading so that 1-cos stays well conditioned
        ref_yaw = pose[2] + np.arctan2(np.sin(ref_yaw - pose[2]), np.cos(ref_yaw - pose[2]))
        ref = np.vstack([ref_xy.T, ref_yaw[None]])
        goal_flag = 1.0 if at_end else 0.0
        ped_p, ped_r = self._pedestrian_params(pose[:2], pedestrians_xy, pedestrian_radii_m)
        sd_grid = (np.asarray(signed_distance_m, dtype=np.float64), float(resolution_m))
        origin = np.asarray(origin_xy_m, dtype=np.float64)

        w0 = self._initial_guess(x0, ref_xy)
        lbx = self._lbx.copy()
        ubx = self._ubx.copy()
        lbx[self._ix_state[0]] = x0
        ubx[self._ix_state[0]] = x0
        total_iter = 0
        solves = 0
        traj = w0[self._ix_state][1:, :2]
        result_w = None
        status = "not solved"
        curb_params = None
        for _ in range(1 + (c.curb_relinearise_iters if c.curb_model == "linearised" else 0)):
            if c.curb_model == "linearised":
                val, grad = bilinear_sample(
                    sd_grid[0], sd_grid[1], origin, traj, fill=c.unknown_signed_distance_m
                )
                b = val - np.einsum("ij,ij->i", grad, traj)
                curb_params = np.vstack([grad.T, b[None]])
                extra = [curb_params]
            else:
                extra = list(self._patch_params(pose[:2], sd_grid, origin))
            self._init_slacks(w0, ped_p, ped_r, curb_params)
            p = np.concatenate(
                [np.ravel(a, order="F") for a in [ref, [goal_flag], ped_p, ped_r, *extra]]
            )
            args = {"x0": w0, "p": p, "lbx": lbx, "ubx": ubx, "lbg": self._lbg, "ubg": self._ubg}
            if self._lam_g is not None and c.solver == "ipopt":
                args["lam_x0"] = self._lam_x
                args["lam_g0"] = self._lam_g
            sol = self._solver(**args)
            stats = self._solver.stats()
            solves += 1
            total_iter += int(stats.get("iter_count", 0))
            status = str(stats.get("return_status", stats.get("success", "")))
            wsol = np.asarray(sol["x"]).ravel()
            if not np.all(np.isfinite(wsol)):
                result_w = None
                break
            result_w = wsol
            self._lam_x = np.asarray(sol["lam_x"]).ravel()
            self._lam_g = np.asarray(sol["lam_g"]).ravel()
            traj_new = wsol[self._ix_state][1:, :2]
            if c.curb_model != "linearised":
                break
            true_sd, _ = bilinear_sample(
                sd_grid[0], sd_grid[1], origin, traj_new, fill=c.unknown_signed_distance_m
            )
            # re-linearise only where the half-planes were optimistic (the true grid is violated)
            if np.min(true_sd) >= c.curb_margin_m - c.constraint_tol_m:
                break
            traj = traj_new
            w0 = wsol
        if result_w is None:
            return self._fallback(pose, velocity, f"solver failed: {status}", ref_xy)
        states = result_w[self._ix_state]
        controls = result_w[self._ix_ctrl]
        # verify the solution: dynamics, bounds and curb on the true grid
        true_sd, _ = bilinear_sample(
            sd_grid[0], sd_grid[1], origin, states[1:, :2], fill=c.unknown_signed_distance_m
        )
        start_sd, _ = bilinear_sample(
            sd_grid[0], sd_grid[1], origin, pose[None, :2], fill=c.unknown_signed_distance_m
        )
        curb_viol = float(max(0.0, np.max(c.curb_margin_m - true_sd)))
        ped_viol = self._pedestrian_violation(states, ped_p, ped_r)
        dyn_ok = self._dynamics_ok(x0, states, controls)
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
        )

    # ------------------------------------------------------------------------------ helpers
    def _init_slacks(
        self, w: np.ndarray, ped_p: np.ndarray, rad: np.ndarray, curb: np.ndarray | None
    ) -> None:
        """Start the slacks where the initial guess makes the soft constraints hold."""
        N, P = self.N, self.P
        stride = NX + self._nuk
        base = np.arange(N) * stride + NX + NU
        xy = w[self._ix_state][1:, :2]
        if P:
            peds = ped_p.reshape(P, 2, N).transpose(0, 2, 1)
            d = np.linalg.norm(xy[None] - peds, axis=2)  # (P, N)
            viol = np.maximum(rad[:, None] - d, 0.0)
            w[base[None, :] + np.arange(P)[:, None]] = viol + 1e-3 * (viol > 0)
        if curb is not None:
            sd = np.einsum("ij,ij->i", curb[:2].T, xy) + curb[2]
            w[base + P] = np.maximum(self.cfg.curb_margin_m - sd, 0.0)

    def _pedestrian_params(
        self, robot_xy: np.ndarray, peds: np.ndarray | None, radii: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pack the ``max_pedestrians`` nearest predicted pedestrians into (2P, N), (P,)."""
        c = self.cfg
        N, P = self.N, self.P
        out = np.full((P, N, 2), FAR_M)
        out[:, :, 0] += robot_xy[0]
        rad = np.full(P, c.robot_radius_m + c.pedestrian_radius_m + c.pedestrian_margin_m)
        if peds is not None and P:
            arr = np.asarray(peds, dtype=np.float64)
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
            if len(arr):
                dmin = np.min(np.linalg.norm(arr - robot_xy, axis=2), axis=1)
                keep = np.argsort(dmin)[:P]
                out[: len(keep)] = arr[keep]
                rad[: len(keep)] = c.robot_radius_m + r[keep] + c.pedestrian_margin_m
        # rows: [x_j, y_j] interleaved per pedestrian, columns: steps
        packed = out.transpose(0, 2, 1).reshape(2 * P, N)
        return packed, rad

    def _pedestrian_violation(
        self, states: np.ndarray, ped_p: np.ndarray, rad: np.ndarray
    ) -> float:
        if not self.P:
            return 0.0
        peds = ped_p.reshape(self.P, 2, self.N).transpose(0, 2, 1)  # (P, N, 2)
        d = np.linalg.norm(states[None, 1:, :2] - peds, axis=2)
        return float(max(0.0, np.max(rad[:, None] - d)))

    def _dynamics_ok(self, x0: np.ndarray, states: np.ndarray, controls: np.ndarray) -> bool:
        dt = self.cfg.dt_s
        x = states[:-1]
        u = controls
        v_new = x[:, 3] + dt * u[:, 0]
        w_new = x[:, 4] + dt * u[:, 1]
        v_mid = 0.5 * (x[:, 3] + v_new)
        w_mid = 0.5 * (x[:, 4] + w_new)
        th_mid = x[:, 2] + 0.5 * dt * w_mid
        nxt = np.stack(
            [
                x[:, 0] + dt * v_mid * np.cos(th_mid),
                x[:, 1] + dt * v_mid * np.sin(th_mid),
                x[:, 2] + dt * w_mid,
                v_new,
                w_new,
            ],
            axis=1,
        )
        return bool(
            np.allclose(states[0], x0, atol=1e-5) and np.max(np.abs(nxt - states[1:])) < 1e-3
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
        step_v = c.brake_decel_mps2 * c.dt_s
        step_w = c.max_yaw_accel_radps2 * c.dt_s
        v_cmd = float(np.sign(v) * max(abs(v) - step_v, 0.0))
        w_cmd = float(np.sign(w) * max(abs(w) - step_w, 0.0))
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
