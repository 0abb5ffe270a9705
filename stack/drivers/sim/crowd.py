"""A pedestrian crowd on the social force model (PySocialForce), shown in MuJoCo as mocap bodies.

Pedestrians walk the world's walkway graph (sidewalk rings, crossings, corridors, door
walkways): each heads for the next graph node, keeping to its right of the way's middle
(``lane_offset_m``), and on arrival picks a random neighbour. The
social force model (Helbing & Molnar; Moussaid et al.) keeps them apart, away from building walls,
and away from the robot, which joins the model as an extra agent whose state the simulator
overwrites each step. Between crowd steps the mocap bodies are interpolated, so the LiDAR and the
camera see smooth motion.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from stack.drivers.sim.config import CrowdConfig
from stack.drivers.sim.world import CLOTH_COLORS, PALETTE, World

__all__ = ["Agents", "Crowd", "import_pysocialforce"]

log = logging.getLogger(__name__)


def import_pysocialforce():
    """Import pysocialforce without letting it reconfigure logging.

    On import it sets the root logger to DEBUG, adds a console handler to it and opens
    ``file.log`` in the working directory; this restores the level and the handlers and makes
    its file handler lazy so no file appears.
    """
    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)
    original = logging.FileHandler
    disabled = logging.root.manager.disable
    logging.disable(logging.INFO)  # silence the DEBUG chatter emitted during the import

    class _LazyFileHandler(original):  # type: ignore[valid-type, misc]
        def __init__(self, filename, mode="a", encoding=None, delay=True, errors=None):
            super().__init__(filename, mode, encoding, True, errors)

        def emit(self, record: logging.LogRecord) -> None:  # never write file.log
            return

    logging.FileHandler = _LazyFileHandler  # type: ignore[misc]
    try:
        import pysocialforce
    finally:
        logging.FileHandler = original  # type: ignore[misc]
        logging.disable(disabled)
        for h in list(root.handlers):
            if h not in handlers:
                root.removeHandler(h)
        root.setLevel(level)
        psf_logger = logging.getLogger("root")
        if psf_logger is not root:
            psf_logger.handlers.clear()
            psf_logger.setLevel(logging.WARNING)
    return pysocialforce


def _from_walls(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """(N, S, 2) from each wall segment's nearest point (segments (S, 4): x0, y0, x1, y1) to
    each point (N, 2)."""
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    a, ab = seg[:, 0:2], seg[:, 2:4] - seg[:, 0:2]
    len2 = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
    t = np.clip(np.einsum("nsk,sk->ns", pts[:, None, :] - a, ab) / len2, 0.0, 1.0)
    return pts[:, None, :] - (a + t[..., None] * ab)


def _wall_force(psf, scene, segments: np.ndarray, radius_m: float):
    """The social force model's wall force, one term per wall: each wall segment within the
    force's ``threshold`` pushes a pedestrian away from its nearest point with
    ``factor * exp(-d / sigma)``, ``d`` the gap between the wall and the body (``radius_m``),
    as in Helbing & Molnar. PySocialForce's own force (same parameters) sums that term over
    points sampled every 0.1 m along the walls instead, which multiplies it by the samples in
    reach: 35 m/s^2 at 0.5 m from a wall, twenty times what walking towards a goal can give, so
    in a 1.8 m corridor its pedestrians were held on the axis and two who met could not pass."""
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 4)

    class ObstacleForce(psf.forces.Force):
        def _get_force(self) -> np.ndarray:
            pos = self.peds.pos()
            force = np.zeros((self.peds.size(), 2))
            if not len(seg):
                return force
            sigma = self.config("sigma", 0.2)
            threshold = self.config("threshold", 0.2)
            diff = _from_walls(pos, seg)  # (N, S, 2): wall -> pedestrian
            norm = np.linalg.norm(diff, axis=2)
            gap = norm - radius_m
            w = np.where((gap < threshold) & (norm > 0), np.exp(-gap / sigma), 0.0)
            force = np.sum(diff / np.maximum(norm, 1e-9)[..., None] * w[..., None], axis=1)
            return force * self.factor

    force = ObstacleForce()
    force.init(scene, scene.config)
    return force


def _wall_distance_m(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """(N,) distance from each point (N, 2) to the nearest wall segment (S, 4); inf without
    walls."""
    return np.linalg.norm(_from_walls(points, segments), axis=2).min(axis=1, initial=np.inf)


@dataclass
class Agents:
    """Ground truth of the pedestrians at one instant."""

    stamp_ns: int
    ids: np.ndarray  # int32 (N,), instance ids
    xy_m: np.ndarray  # float64 (N, 2), world frame
    velocity_mps: np.ndarray  # float64 (N, 2)
    radius_m: float
    frame_id: str = "map"


class Crowd:
    """Pedestrians on the walk graph, stepped at ``cfg.rate_hz``."""

    def __init__(
        self,
        cfg: CrowdConfig,
        world: World,
        rng: np.random.Generator,
        first_instance_id: int,
        robot_xy: np.ndarray,
        spawn_points: np.ndarray | None = None,
    ) -> None:
        self.cfg = cfg
        self.world = world
        self.rng = rng
        self.n = cfg.count
        self.ids = np.arange(first_instance_id, first_instance_id + self.n, dtype=np.int32)
        self.colors = [CLOTH_COLORS[int(rng.integers(len(CLOTH_COLORS)))] for _ in range(self.n)]
        nodes = world.walk_nodes
        self.adj: dict[int, list[int]] = {}
        for a, b in world.walk_edges:
            self.adj.setdefault(a, []).append(b)
            self.adj.setdefault(b, []).append(a)
        edges = list(world.walk_edges)
        if spawn_points is not None and len(spawn_points):
            near = [
                e
                for e in edges
                if np.min(np.linalg.norm(spawn_points - (nodes[e[0]] + nodes[e[1]]) / 2, axis=1))
                < 8.0
            ]
            edges = near or edges
        self.prev = np.zeros(self.n, int)
        self.target = np.zeros(self.n, int)
        pos = np.zeros((self.n, 2))
        speed = rng.uniform(*cfg.speed_mps, self.n)
        for k in range(self.n):
            for _ in range(100):
                a, b = edges[int(rng.integers(len(edges)))]
                if rng.random() < 0.5:
                    a, b = b, a
                p = nodes[a] + rng.uniform(0.05, 0.95) * (nodes[b] - nodes[a])
                p = p + rng.normal(0.0, 0.3, 2)
                ok = np.linalg.norm(p - robot_xy) > cfg.spawn_clearance_m
                if ok and (k == 0 or np.min(np.linalg.norm(pos[:k] - p, axis=1)) > 0.8):
                    break
            pos[k], self.prev[k], self.target[k] = p, a, b
        d = nodes[self.target] - pos
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        vel = d * speed[:, None]
        self.psf = None
        if self.n:
            psf = import_pysocialforce()
            state = np.zeros((self.n + 1, 7))
            state[: self.n, 0:2] = pos
            state[: self.n, 2:4] = vel
            state[: self.n, 4:6] = self._lane_goals(pos)
            state[self.n, 0:2] = robot_xy
            state[self.n, 4:6] = robot_xy + 1e-3
            state[:, 6] = 0.5
            # the walls reach the model only through ``_wall_force``, from their segments:
            # PySocialForce's own sampled copy of them would go unused
            self.psf = psf.Simulator(state, groups=None, obstacles=None)
            self.psf.peds.step_width = 1.0 / cfg.rate_hz
            self.psf.forces = [
                _wall_force(psf, self.psf, world.obstacle_segments, cfg.radius_m)
                if type(f).__name__ == "ObstacleForce"
                else f
                for f in self.psf.forces
            ]
        self.pos = pos.copy()
        self.vel = vel.copy()
        self.pos_prev = pos.copy()
        # Progress towards the next node (``turn_back_after_s``): the nearest each pedestrian has
        # come to it, and the crowd step when it last came ``turn_back_progress_m`` nearer.
        self._steps = 0
        self._nearest_m = np.linalg.norm(nodes[self.target] - pos, axis=1)
        self._progress_step = np.zeros(self.n, int)
        self.turned_back = 0  # pedestrians who turned back, in all

    def step(self, robot_xy: np.ndarray, robot_vel: np.ndarray) -> None:
        """Advance the crowd by one crowd period."""
        if self.psf is None:
            return
        peds = self.psf.peds
        st = peds.state
        if self.cfg.avoid_robot:
            st[self.n, 0:2] = robot_xy
            st[self.n, 2:4] = robot_vel
            st[self.n, 4:6] = robot_xy + robot_vel + 1e-3
        else:
            st[self.n, 0:2] = 1e6
        st[: self.n, 4:6] = self._lane_goals(st[: self.n, 0:2])
        self.psf.step()
        del peds.ped_states[:-1]
        del peds.group_states[:-1]
        st = peds.state
        if self.cfg.avoid_robot:
            self._keep_out_of_robot(st, robot_xy)
        self.pos_prev = self.pos.copy()
        self.pos = st[: self.n, 0:2].copy()
        self.vel = st[: self.n, 2:4].copy()
        nodes = self.world.walk_nodes
        self._steps += 1
        dist = np.linalg.norm(nodes[self.target] - self.pos, axis=1)
        nearer = dist < self._nearest_m - self.cfg.turn_back_progress_m
        self._nearest_m[nearer] = dist[nearer]
        self._progress_step[nearer] = self._steps
        c = self.cfg
        arrived = dist < c.arrive_m
        if c.avoid_robot:
            # a node the robot stands at is reached as near as the robot lets one come
            robot_at_node = np.linalg.norm(nodes[self.target] - robot_xy, axis=1) < c.arrive_m
            at_robot = np.linalg.norm(self.pos - robot_xy, axis=1) < c.robot_keep_out_m + c.radius_m
            arrived |= robot_at_node & at_robot
        for k in np.nonzero(arrived)[0]:  # arrived: on to a random neighbour
            options = [v for v in self.adj.get(int(self.target[k]), []) if v != self.prev[k]]
            options = options or self.adj.get(int(self.target[k]), [int(self.prev[k])])
            self._head_for(st, int(k), options[int(self.rng.integers(len(options)))])
        if self.cfg.turn_back_after_s is not None:
            wait = max(1, round(self.cfg.turn_back_after_s * self.cfg.rate_hz))
            for k in np.nonzero(self._steps - self._progress_step >= wait)[0]:
                self.turned_back += 1
                self._head_for(st, int(k), int(self.prev[k]))

    def _lane_goals(self, pos: np.ndarray) -> np.ndarray:
        """Where each pedestrian heads now: ``lane_lookahead_m`` ahead of its position along
        its edge (``prev`` -> ``target``), ``lane_offset_m`` to the edge's right; the edge's end
        on that line once nearer than that. (N, 2)."""
        nodes = self.world.walk_nodes
        a, b = nodes[self.prev], nodes[self.target]
        length = np.linalg.norm(b - a, axis=1)
        u = (b - a) / np.maximum(length, 1e-9)[:, None]
        right = np.column_stack([u[:, 1], -u[:, 0]])
        along = np.clip(np.sum((pos - a) * u, axis=1), 0.0, length)
        ahead = np.minimum(along + self.cfg.lane_lookahead_m, length)
        return a + ahead[:, None] * u + self.cfg.lane_offset_m * right

    def _head_for(self, st: np.ndarray, k: int, node: int) -> None:
        """Send pedestrian ``k`` from its current target on to walk node ``node``."""
        nodes = self.world.walk_nodes
        self.prev[k], self.target[k] = self.target[k], node
        self._nearest_m[k] = float(np.linalg.norm(nodes[node] - self.pos[k]))
        self._progress_step[k] = self._steps

    def _keep_out_of_robot(self, st: np.ndarray, robot_xy: np.ndarray) -> None:
        """People do not walk into a robot they can see: within ``robot_keep_out_m`` of the
        robot, the part of a pedestrian's own step (and velocity) towards it is removed, so they
        slide around it; one who was heading straight at it sidesteps to their right.

        Only the pedestrian's own motion is changed; a robot that drives into someone still
        collides with them, so the collision count keeps measuring the robot's behaviour.
        """
        r = self.cfg.robot_keep_out_m
        new = st[: self.n, 0:2]
        d_new = np.linalg.norm(new - robot_xy, axis=1)
        d_old = np.linalg.norm(self.pos - robot_xy, axis=1)
        idx = np.flatnonzero((d_new < r) & (d_new < d_old))
        if not len(idx):
            return
        old = self.pos[idx]
        u = (old - robot_xy) / np.maximum(d_old[idx], 1e-6)[:, None]  # robot -> pedestrian
        right = np.column_stack([-u[:, 1], u[:, 0]])  # their right, facing the robot
        step = new[idx] - old
        vel = st[idx, 2:4]
        step_t = step - np.minimum(np.sum(step * u, axis=1), 0.0)[:, None] * u
        vel_t = vel - np.minimum(np.sum(vel * u, axis=1), 0.0)[:, None] * u
        head_on = np.linalg.norm(vel_t, axis=1) < 0.3 * np.linalg.norm(vel, axis=1)
        side_t = 0.5 * np.linalg.norm(step, axis=1)[:, None] * right
        side_v = 0.5 * np.linalg.norm(vel, axis=1)[:, None] * right
        # the sidestep never takes anyone into a wall: where it would bring a body nearer a
        # wall than its radius (and nearer than it was), it is left out. Without this check
        # it pushed a quarter of corridor_crowd's walkers through the corridor's walls
        k = np.flatnonzero(head_on)
        if len(k):
            segs = self.world.obstacle_segments
            before = _wall_distance_m(old[k], segs)
            after = _wall_distance_m(old[k] + step_t[k] + side_t[k], segs)
            head_on[k[after < np.minimum(before, self.cfg.radius_m)]] = False
        step_t[head_on] += side_t[head_on]
        vel_t[head_on] += side_v[head_on]
        new[idx] = old + step_t  # perpendicular to u: never closer than before
        st[idx, 2:4] = vel_t

    def interpolated(self, alpha: float) -> np.ndarray:
        """Positions between the last two crowd steps (alpha in [0, 1])."""
        return self.pos_prev + (self.pos - self.pos_prev) * alpha

    def agents(self, stamp_ns: int) -> Agents:
        return Agents(
            stamp_ns, self.ids.copy(), self.pos.copy(), self.vel.copy(), self.cfg.radius_m
        )

    def mjcf(self) -> str:
        """Mocap bodies of the pedestrians (a capsule body and a sphere head each)."""
        out = []
        r = self.cfg.radius_m
        for k in range(self.n):
            rgb = np.clip(
                np.array(PALETTE[self.colors[k]]) + self.rng.uniform(-0.05, 0.05, 3), 0, 1
            )
            skin = np.array([0.85, 0.65, 0.5]) * self.rng.uniform(0.55, 1.0)
            x, y = self.pos[k]
            out.append(
                f'<body name="ped{k}" mocap="true" pos="{x:.4f} {y:.4f} 0">'
                f'<geom name="ped{k}_body" type="capsule" fromto="0 0 {r:.3f} 0 0 {1.45 - r:.3f}" '
                f'size="{r:.3f}" rgba="{rgb[0]:.3f} {rgb[1]:.3f} {rgb[2]:.3f} 1" '
                'contype="0" conaffinity="1" group="1"/>'
                f'<geom name="ped{k}_head" type="sphere" pos="0 0 1.6" size="0.11" '
                f'rgba="{skin[0]:.3f} {skin[1]:.3f} {skin[2]:.3f} 1" contype="0" conaffinity="1" '
                'group="1"/></body>'
            )
        return "\n".join(out)
