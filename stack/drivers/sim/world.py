"""Procedural campus worlds as MuJoCo MJCF, with a semantic side table.

``build_world(cfg, seed)`` turns a ``WorldConfig`` and a seed into a ``World``: the MJCF of the
static scene (assets and worldbody children), a table that gives every geom its semantic class
id, instance id and LiDAR reflectivity, the object instances (class, colour, position, extent,
text), a walkway graph for the pedestrians, obstacle segments for the crowd model, and routes.

Campus layout (x east, y north, z up, metres). Blocks on a grid are separated by roads at z=0
(the ground plane). Each block is a raised island: a curb ring (8-20 cm, varies per block), a
sidewalk ring (1.2-4 m wide) and an interior of grass, paving (plaza) or a parking lot. Roads
between blocks are crossed at crossings: the curb is replaced by flush paving, a ramp leads down
to a lowered lip of ~1.5 cm, and zebra stripes mark the road. Buildings stand in the interiors
with doors of several colours and kinds (single, double, glass, roller), windows, and walkways
from their doors to the sidewalk. Some blocks have a narrow walled corridor (1.2-1.8 m) between
two buildings. Lamp posts, trees, benches and signs with slogans line the grass verge; bollards
flank the crossings; safety barriers fence some curbs; a parking lot has a boom barrier.

Geom names follow ``g<index>``; the side table ``World.geoms`` maps each name to
``GeomInfo(class_id, instance_id, reflectivity)``. Colours (with per-seed jitter), sizes and
placements come from the seed, so appearance is no give-away for a class.
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from stack.drivers.sim.classes import class_by_id, class_id
from stack.drivers.sim.config import RouteConfig, WorldConfig

__all__ = [
    "GeomInfo",
    "Instance",
    "World",
    "build_world",
    "mat_to_quat",
    "palette_rgba",
    "rpy_to_mat",
]

# Named colours (linear RGB); each use gets a small per-seed jitter.
PALETTE: dict[str, tuple[float, float, float]] = {
    "red": (0.78, 0.10, 0.10),
    "blue": (0.12, 0.25, 0.75),
    "green": (0.12, 0.55, 0.18),
    "yellow": (0.92, 0.80, 0.12),
    "white": (0.92, 0.92, 0.90),
    "black": (0.08, 0.08, 0.09),
    "brown": (0.45, 0.28, 0.14),
    "orange": (0.95, 0.48, 0.08),
    "grey": (0.50, 0.50, 0.52),
    "purple": (0.45, 0.18, 0.60),
    "beige": (0.85, 0.78, 0.62),
    "sand": (0.80, 0.70, 0.50),
    "brick": (0.62, 0.26, 0.18),
    "dark grey": (0.25, 0.25, 0.27),
    "light grey": (0.72, 0.72, 0.72),
    "dark green": (0.10, 0.32, 0.12),
    "teal": (0.10, 0.50, 0.50),
}
DOOR_COLORS = ["red", "blue", "green", "yellow", "white", "black", "brown", "orange", "purple"]
FACADE_COLORS = ["beige", "sand", "brick", "light grey", "white", "grey"]
PAVING_COLORS = ["light grey", "grey", "sand", "brick"]
BENCH_COLORS = ["brown", "green", "black", "grey", "red"]
SIGN_COLORS = ["blue", "green", "white", "red", "yellow"]
POLE_COLORS = ["black", "dark grey", "dark green", "grey"]
BOLLARD_COLORS = ["grey", "black", "yellow", "orange"]
CLOTH_COLORS = ["red", "blue", "green", "yellow", "white", "black", "brown", "orange", "purple"]
DOOR_KINDS = {  # width, height, colour override
    "single": (1.0, 2.1, None),
    "double": (1.8, 2.3, None),
    "glass": (1.6, 2.3, "teal"),
    "roller": (2.8, 2.8, None),
}
# LiDAR reflectivity (0..1) by material.
REFLECTIVITY = {
    "asphalt": 0.10,
    "concrete": 0.35,
    "curbstone": 0.40,
    "grass": 0.18,
    "facade": 0.40,
    "glass": 0.06,
    "paint": 0.50,
    "metal": 0.55,
    "wood": 0.30,
    "retro": 0.90,
    "foliage": 0.20,
    "cloth": 0.25,
    "marking": 0.70,
}


@dataclass(frozen=True)
class GeomInfo:
    """Semantic annotation of one geom."""

    class_id: int
    instance_id: int
    reflectivity: float


@dataclass
class Instance:
    """One object instance of the world (a door, a bench, a block's sidewalk ring, ...)."""

    id: int
    class_id: int
    color: str
    kind: str = ""
    text: str = ""
    lo: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))
    hi: np.ndarray = field(default_factory=lambda: np.full(3, -np.inf))

    @property
    def class_name(self) -> str:
        return class_by_id(self.class_id).name

    @property
    def position_m(self) -> np.ndarray:
        return (self.lo + self.hi) / 2

    @property
    def extent_m(self) -> np.ndarray:
        return self.hi - self.lo


@dataclass
class Block:
    """One raised block of the campus grid."""

    i: int
    j: int
    x0: float
    y0: float
    x1: float
    y1: float
    curb_h: float
    sidewalk_w: float
    kind: str  # "grass", "plaza", "parking", "corridor"


@dataclass
class World:
    """A generated world: MJCF pieces, semantic tables, walk graph and routes."""

    config: WorldConfig
    seed: int
    asset_xml: str
    body_xml: str
    geoms: dict[str, GeomInfo]
    instances: dict[int, Instance]
    blocks: list[Block]
    walk_nodes: np.ndarray  # (N, 2)
    walk_edges: list[tuple[int, int]]
    node_names: dict[str, int]
    obstacle_segments: np.ndarray  # (M, 4) x0, y0, x1, y1
    corridors: list[np.ndarray]  # centre polylines (K, 2)
    spawn_xy: tuple[float, float]
    spawn_yaw: float
    bounds_xy: tuple[float, float, float, float]

    def ground_height(self, x: float, y: float) -> float:
        """Height of the walkable surface at (x, y): the block level on a block, else 0."""
        for b in self.blocks:
            if b.x0 <= x <= b.x1 and b.y0 <= y <= b.y1:
                return b.curb_h
        return 0.0

    def ground_heights(self, xy: np.ndarray) -> np.ndarray:
        """Vectorised ``ground_height`` for points (N, 2)."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        out = np.zeros(xy.shape[0])
        for b in self.blocks:
            inside = (
                (xy[:, 0] >= b.x0) & (xy[:, 0] <= b.x1) & (xy[:, 1] >= b.y0) & (xy[:, 1] <= b.y1)
            )
            out[inside] = b.curb_h
        return out

    def instances_of(self, class_name: str) -> list[Instance]:
        cid = class_id(class_name)
        return [inst for inst in self.instances.values() if inst.class_id == cid]

    def shortest_path(self, a: int, b: int) -> list[int]:
        """Node indices of the shortest walk-graph path from node a to node b."""
        adj: dict[int, list[tuple[int, float]]] = {}
        for u, v in self.walk_edges:
            d = float(np.linalg.norm(self.walk_nodes[u] - self.walk_nodes[v]))
            adj.setdefault(u, []).append((v, d))
            adj.setdefault(v, []).append((u, d))
        dist = {a: 0.0}
        prev: dict[int, int] = {}
        heap = [(0.0, a)]
        while heap:
            d, u = heapq.heappop(heap)
            if u == b:
                break
            if d > dist.get(u, math.inf):
                continue
            for v, w in adj.get(u, []):
                if d + w < dist.get(v, math.inf):
                    dist[v] = d + w
                    prev[v] = u
                    heapq.heappush(heap, (d + w, v))
        if b not in dist:
            raise ValueError(f"walk graph: node {b} unreachable from {a}")
        path = [b]
        while path[-1] != a:
            path.append(prev[path[-1]])
        return path[::-1]

    def route(self, cfg: RouteConfig) -> np.ndarray:
        """Waypoints (K, 2) of a route preset; ``preset='none'`` gives an empty array."""
        if cfg.preset == "none":
            return np.zeros((0, 2))
        if cfg.preset == "waypoints":
            lap = np.asarray(cfg.waypoints_xy_m, float)
        elif cfg.preset == "block_loop":
            lap = self._block_ring(self._block(*cfg.block))
        elif cfg.preset == "outer_loop":
            lap = self._outer_loop()
        elif cfg.preset == "zigzag":
            lap = self._zigzag(self._block(*cfg.block))
        else:  # corridor
            if not self.corridors:
                raise ValueError(f"world {self.config.name!r} has no corridor for route preset")
            line = self.corridors[0]
            lap = np.vstack([line, line[::-1][1:]])
        laps = [lap] + [lap[1:] for _ in range(cfg.laps - 1)]
        return np.vstack(laps)

    def _block(self, i: int, j: int) -> Block:
        for b in self.blocks:
            if (b.i, b.j) == (i, j):
                return b
        raise ValueError(f"world {self.config.name!r} has no block ({i}, {j})")

    def _block_ring(self, b: Block) -> np.ndarray:
        inset = self.config.curb_width_m + b.sidewalk_w / 2
        x0, y0, x1, y1 = b.x0 + inset, b.y0 + inset, b.x1 - inset, b.y1 - inset
        xm = (x0 + x1) / 2
        return np.array([[xm, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0], [xm, y0]])

    def _outer_loop(self) -> np.ndarray:
        nx, ny = self.config.blocks_x, self.config.blocks_y
        names = [f"corner/{0}/{0}/SW", f"corner/{nx - 1}/{0}/SE"]
        names += [f"corner/{nx - 1}/{ny - 1}/NE", f"corner/{0}/{ny - 1}/NW", names[0]]
        idx = [self.node_names[n] for n in names]
        path: list[int] = [idx[0]]
        for a, b in itertools.pairwise(idx):
            path += self.shortest_path(a, b)[1:]
        return self.walk_nodes[path]

    def _zigzag(self, b: Block) -> np.ndarray:
        inset = self.config.curb_width_m + b.sidewalk_w + 3.0
        cx, cy = (b.x0 + b.x1) / 2, (b.y0 + b.y1) / 2
        hx, hy = (b.x1 - b.x0) / 2 - inset, (b.y1 - b.y0) / 2 - inset
        pts = [(-1.0, -0.6), (0.6, -0.9), (-0.4, -0.2), (0.9, 0.1), (-0.8, 0.3), (0.5, 0.8)]
        pts += [(0.0, 0.2), (-0.9, 0.9), (-1.0, -0.6)]
        return np.array([[cx + px * hx, cy + py * hy] for px, py in pts])


def palette_rgba(name: str, rng: np.random.Generator, jitter: float = 0.06) -> np.ndarray:
    """RGBA (4,) of a named ``PALETTE`` colour with a uniform per-use jitter of each channel."""
    rgb = np.clip(np.asarray(PALETTE[name]) + rng.uniform(-jitter, jitter, 3), 0.0, 1.0)
    return np.array([*rgb, 1.0])


def rpy_to_mat(rpy: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """Rotation matrix of fixed-axis roll, pitch, yaw (R = Rz(yaw) Ry(pitch) Rx(roll))."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    t = np.trace(R)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    qa = np.array(q)
    return qa / np.linalg.norm(qa)


def _yaw(a: float) -> np.ndarray:
    return rpy_to_mat((0.0, 0.0, a))


def _f(v: np.ndarray | tuple | list) -> str:
    return " ".join(f"{float(x):.5g}" for x in v)


class _Builder:
    """Accumulates geoms, instances and graph nodes while a world is generated."""

    def __init__(self, cfg: WorldConfig, seed: int) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5C3E]))
        self.lines: list[str] = []
        self.geoms: dict[str, GeomInfo] = {}
        self.instances: dict[int, Instance] = {}
        self.nodes: list[tuple[float, float]] = []
        self.node_names: dict[str, int] = {}
        self.edges: list[tuple[int, int]] = []
        self.segments: list[tuple[float, float, float, float]] = []
        self.corridors: list[np.ndarray] = []
        self._door_cycle: list[str] = []

    # --- appearance -------------------------------------------------------------------------
    def rgba(self, name: str, jitter: float = 0.06) -> str:
        return _f(palette_rgba(name, self.rng, jitter))

    def pick(self, names: list[str]) -> str:
        return names[int(self.rng.integers(len(names)))]

    def door_color(self) -> str:
        if not self._door_cycle:
            self._door_cycle = [str(c) for c in self.rng.permutation(DOOR_COLORS)]
        return self._door_cycle.pop()

    # --- geometry ---------------------------------------------------------------------------
    def instance(self, cls: str, color: str, kind: str = "", text: str = "") -> int:
        iid = len(self.instances) + 1
        self.instances[iid] = Instance(iid, class_id(cls), color, kind, text)
        return iid

    def geom(
        self,
        gtype: str,
        inst: int,
        pos: np.ndarray | tuple,
        size: tuple,
        color: str,
        material: str,
        R: np.ndarray | None = None,
        contact: bool = True,
        rgba: str | None = None,
        mj_material: str | None = None,
    ) -> None:
        """Add a static geom; ``size`` is MuJoCo's (half sizes for boxes)."""
        name = f"g{len(self.geoms)}"
        info = self.instances[inst]
        self.geoms[name] = GeomInfo(info.class_id, inst, REFLECTIVITY[material])
        pos = np.asarray(pos, float)
        R = np.eye(3) if R is None else R
        if gtype == "box":
            half = np.abs(R) @ np.asarray(size, float)
        elif gtype == "cylinder":
            half = np.abs(R) @ np.array([size[0], size[0], size[1]])
        elif gtype == "plane":
            half = np.array([size[0], size[1], 0.0])
        else:
            half = np.full(3, size[0])
        info.lo = np.minimum(info.lo, pos - half)
        info.hi = np.maximum(info.hi, pos + half)
        con = 'contype="0" conaffinity="1"' if contact else 'contype="0" conaffinity="0"'
        quat = "" if R is None or np.allclose(R, np.eye(3)) else f' quat="{_f(mat_to_quat(R))}"'
        look = f'material="{mj_material}"' if mj_material else f'rgba="{rgba or self.rgba(color)}"'
        self.lines.append(
            f'<geom name="{name}" type="{gtype}" pos="{_f(pos)}" size="{_f(size)}"{quat} '
            f'{look} {con} group="0"/>'
        )

    def box(self, inst: int, center, half, color: str, material: str, yaw: float = 0.0, **kw):
        self.geom("box", inst, center, tuple(half), color, material, R=_yaw(yaw), **kw)

    def slab(self, inst, x0, y0, x1, y1, z0, z1, color, material, **kw):
        """Axis-aligned box between two corners and two heights."""
        c = ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2)
        h = (abs(x1 - x0) / 2, abs(y1 - y0) / 2, abs(z1 - z0) / 2)
        self.box(inst, c, h, color, material, **kw)

    def node(self, xy, name: str | None = None) -> int:
        if name is not None and name in self.node_names:
            return self.node_names[name]
        self.nodes.append((float(xy[0]), float(xy[1])))
        idx = len(self.nodes) - 1
        if name is not None:
            self.node_names[name] = idx
        return idx

    def footprint_segments(self, x0, y0, x1, y1) -> None:
        self.segments += [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]


# --- props ------------------------------------------------------------------------------------
def _lamp(b: _Builder, x: float, y: float, z: float, yaw: float) -> None:
    color = b.pick(POLE_COLORS)
    inst = b.instance("lamp post", color)
    hgt = float(b.rng.uniform(3.5, 5.0))
    b.geom("cylinder", inst, (x, y, z + hgt / 2), (0.07, hgt / 2), color, "metal")
    c, s = math.cos(yaw), math.sin(yaw)
    b.box(inst, (x + 0.3 * c, y + 0.3 * s, z + hgt), (0.35, 0.12, 0.06), color, "metal", yaw=yaw)


def _tree(b: _Builder, x: float, y: float, z: float) -> None:
    inst = b.instance("tree", "green")
    trunk = float(b.rng.uniform(1.6, 2.6))
    crown = float(b.rng.uniform(1.0, 1.8))
    b.geom("cylinder", inst, (x, y, z + trunk / 2), (0.14, trunk / 2), "brown", "wood")
    shade = b.pick(["green", "dark green"])
    b.geom("sphere", inst, (x, y, z + trunk + crown * 0.8), (crown,), shade, "foliage")


def _bench(b: _Builder, x: float, y: float, z: float, yaw: float) -> None:
    color = b.pick(BENCH_COLORS)
    inst = b.instance("bench", color)
    c, s = math.cos(yaw), math.sin(yaw)
    b.box(inst, (x, y, z + 0.45), (0.9, 0.22, 0.03), color, "wood", yaw=yaw)
    b.box(inst, (x - 0.2 * s, y + 0.2 * c, z + 0.75), (0.9, 0.03, 0.22), color, "wood", yaw=yaw)
    for dx in (-0.8, 0.8):
        b.box(
            inst, (x + dx * c, y + dx * s, z + 0.21), (0.04, 0.2, 0.21), "black", "metal", yaw=yaw
        )


def _sign(b: _Builder, x: float, y: float, z: float, yaw: float) -> None:
    color = b.pick(SIGN_COLORS)
    slogan = b.pick(list(b.cfg.slogans)) if b.cfg.slogans else ""
    inst = b.instance("sign", color, text=slogan)
    b.geom("cylinder", inst, (x, y, z + 1.0), (0.04, 1.0), "grey", "metal")
    b.box(inst, (x, y, z + 1.75), (0.6, 0.03, 0.35), color, "retro", yaw=yaw)


def _bollard(b: _Builder, x: float, y: float, z: float) -> None:
    color = b.pick(BOLLARD_COLORS)
    inst = b.instance("bollard", color)
    b.geom("cylinder", inst, (x, y, z + 0.45), (0.09, 0.45), color, "paint")


def _safety_barrier(b: _Builder, x: float, y: float, z: float, yaw: float) -> None:
    pair = ("red", "white") if b.rng.random() < 0.5 else ("yellow", "black")
    inst = b.instance("safety barrier", f"{pair[0]} and {pair[1]}")
    c, s = math.cos(yaw), math.sin(yaw)
    for k, off in enumerate((-0.75, -0.25, 0.25, 0.75)):
        col = pair[k % 2]
        b.box(inst, (x + off * c, y + off * s, z + 0.75), (0.25, 0.03, 0.2), col, "paint", yaw=yaw)
    for off in (-0.95, 0.95):
        b.box(
            inst, (x + off * c, y + off * s, z + 0.45), (0.03, 0.03, 0.45), "grey", "metal", yaw=yaw
        )


def _parking_barrier(b: _Builder, x: float, y: float, z: float, yaw: float) -> None:
    inst = b.instance("parking barrier", "red and white", kind="boom")
    c, s = math.cos(yaw), math.sin(yaw)
    b.box(inst, (x, y, z + 0.55), (0.2, 0.2, 0.55), "yellow", "paint", yaw=yaw)
    for k in range(4):
        off = 0.4 + 0.45 + k * 0.9
        col = "red" if k % 2 == 0 else "white"
        b.box(inst, (x + off * c, y + off * s, z + 1.0), (0.45, 0.04, 0.05), col, "paint", yaw=yaw)


# --- campus -----------------------------------------------------------------------------------
_EDGES = ("S", "E", "N", "W")


def _edge_frame(blk: Block, edge: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Start corner, unit tangent (ccw), outward normal and length of a block edge."""
    x0, y0, x1, y1 = blk.x0, blk.y0, blk.x1, blk.y1
    if edge == "S":
        return np.array([x0, y0]), np.array([1.0, 0]), np.array([0, -1.0]), x1 - x0
    if edge == "E":
        return np.array([x1, y0]), np.array([0, 1.0]), np.array([1.0, 0]), y1 - y0
    if edge == "N":
        return np.array([x1, y1]), np.array([-1.0, 0]), np.array([0, 1.0]), x1 - x0
    return np.array([x0, y1]), np.array([0, -1.0]), np.array([-1.0, 0]), y1 - y0


def _crossing_params(cfg: WorldConfig, blk: Block, edge: str, nx: int, ny: int) -> list[float]:
    """Positions (along the edge) of crossings on an edge facing an inner road."""
    inner = {
        "S": blk.j > 0,
        "N": blk.j < ny - 1,
        "W": blk.i > 0,
        "E": blk.i < nx - 1,
    }[edge]
    if not inner:
        return []
    length = _edge_frame(blk, edge)[3]
    return [cfg.crossing_offset_m, length - cfg.crossing_offset_m]


def _campus(b: _Builder) -> tuple[list[Block], tuple[float, float], float, tuple]:
    cfg, rng = b.cfg, b.rng
    nx, ny = cfg.blocks_x, cfg.blocks_y
    bx, by = cfg.block_size_m
    W, cw = cfg.road_width_m, cfg.curb_width_m
    total_x, total_y = nx * bx + (nx - 1) * W, ny * by + (ny - 1) * W
    bounds = (-W, -W, total_x + W, total_y + W)

    road = b.instance("road", "dark grey")
    cxy = ((bounds[0] + bounds[2]) / 2, (bounds[1] + bounds[3]) / 2)
    half = ((bounds[2] - bounds[0]) / 2 + 20, (bounds[3] - bounds[1]) / 2 + 20)
    b.geom("plane", road, (*cxy, 0.0), (*half, 1.0), "dark grey", "asphalt", mj_material="asphalt")

    if cfg.perimeter_wall_height_m > 0:
        wall = b.instance("wall", b.pick(FACADE_COLORS), kind="perimeter")
        hw, th = cfg.perimeter_wall_height_m, 0.3
        x0, y0, x1, y1 = bounds
        for seg in ((x0, y0 - th, x1, y0), (x0, y1, x1, y1 + th)):
            b.slab(wall, seg[0], seg[1], seg[2], seg[3], 0, hw, "grey", "concrete")
        for seg in ((x0 - th, y0, x0, y1), (x1, y0, x1 + th, y1)):
            b.slab(wall, seg[0], seg[1], seg[2], seg[3], 0, hw, "grey", "concrete")
        b.footprint_segments(x0, y0, x1, y1)

    # block kinds
    order = list(rng.permutation(nx * ny))
    kinds = ["grass"] * (nx * ny)
    for kind, count in (
        ("parking", cfg.parking_blocks),
        ("corridor", cfg.corridor_blocks if cfg.buildings_per_block >= 2 else 0),
        ("plaza", cfg.plaza_blocks),
    ):
        for _ in range(count):
            if order:
                kinds[order.pop()] = kind
    blocks: list[Block] = []
    for j in range(ny):
        for i in range(nx):
            x0, y0 = i * (bx + W), j * (by + W)
            h = round(float(rng.uniform(*cfg.curb_height_m)), 3)
            s = round(float(rng.uniform(*cfg.sidewalk_width_m)), 2)
            blocks.append(Block(i, j, x0, y0, x0 + bx, y0 + by, h, s, kinds[j * nx + i]))

    for blk in blocks:
        _campus_block(b, blk, nx, ny)

    # crossing edges of the walk graph: match attach points of facing blocks
    for blk in blocks:
        for edge, (di, dj), opp in (("E", (1, 0), "W"), ("N", (0, 1), "S")):
            for k in range(2):
                a = b.node_names.get(f"cross/{blk.i}/{blk.j}/{edge}/{k}")
                bb = b.node_names.get(f"cross/{blk.i + di}/{blk.j + dj}/{opp}/{1 - k}")
                if a is not None and bb is not None:
                    b.edges.append((a, bb))

    b0 = blocks[0]
    inset = cw + b0.sidewalk_w / 2
    spawn = ((b0.x0 + b0.x1) / 2, b0.y0 + inset)
    return blocks, spawn, 0.0, bounds


def _campus_block(b: _Builder, blk: Block, nx: int, ny: int) -> None:
    cfg, _rng = b.cfg, b.rng
    cw, h, s = cfg.curb_width_m, blk.curb_h, blk.sidewalk_w
    curb = b.instance("curb", "light grey")
    pave_color = b.pick(PAVING_COLORS)
    walk = b.instance("sidewalk", pave_color)
    ring_nodes: list[tuple[float, int]] = []  # (perimeter parameter, node)
    ix0, iy0, ix1, iy1 = blk.x0 + cw + s, blk.y0 + cw + s, blk.x1 - cw - s, blk.y1 - cw - s
    ring = (blk.x0 + cw + s / 2, blk.y0 + cw + s / 2, blk.x1 - cw - s / 2, blk.y1 - cw - s / 2)
    gaps_all: dict[str, list[float]] = {}

    perim_offset = 0.0
    for edge in _EDGES:
        p0, t, n, length = _edge_frame(blk, edge)
        inward = -n
        gaps = _crossing_params(cfg, blk, edge, nx, ny)
        gaps_all[edge] = gaps
        # curb strip: along the full edge for S/N, between the S/N strips for E/W
        lo, hi = (0.0, length) if edge in "SN" else (cw, length - cw)
        cuts = sorted((g - cfg.crossing_width_m / 2, g + cfg.crossing_width_m / 2) for g in gaps)
        pieces, cur = [], lo
        for a, c in cuts:
            pieces.append((cur, a))
            cur = c
        pieces.append((cur, hi))
        for a, c in pieces:
            if c - a > 1e-3:
                mid = p0 + t * (a + c) / 2 + inward * cw / 2
                half = (np.abs(t) * (c - a) / 2 + np.abs(n) * cw / 2).tolist()
                b.box(curb, (*mid, h / 2), (*half, h / 2), "light grey", "curbstone")
        # sidewalk strip
        lo, hi = (cw, length - cw) if edge in "SN" else (cw + s, length - cw - s)
        mid = p0 + t * (lo + hi) / 2 + inward * (cw + s / 2)
        half = (np.abs(t) * (hi - lo) / 2 + np.abs(n) * s / 2).tolist()
        b.box(walk, (*mid, h / 2), (*half, h / 2), pave_color, "concrete")
        # crossings: flush paving in the curb gap, a ramp into the road, zebra stripes
        for k, g in enumerate(gaps):
            cross = b.instance("crossing", "white")
            wc = cfg.crossing_width_m
            mid = p0 + t * g + inward * cw / 2
            half = (np.abs(t) * wc / 2 + np.abs(n) * cw / 2).tolist()
            b.box(cross, (*mid, h / 2), (*half, h / 2), pave_color, "concrete")
            _ramp(b, cross, p0 + t * g, t, n, wc, h, pave_color)
            if edge in ("E", "N"):
                road_w = cfg.road_width_m - 2 * cfg.ramp_length_m
                for d in np.arange(0.3, road_w - 0.2, 1.0):
                    c2 = p0 + t * g + n * (cfg.ramp_length_m + d + 0.25)
                    half2 = (np.abs(t) * wc / 2 + np.abs(n) * 0.25).tolist()
                    b.box(cross, (*c2, 0.002), (*half2, 0.002), "white", "marking", contact=False)
            attach = p0 + t * g + inward * (cw + s / 2)
            node = b.node(attach, f"cross/{blk.i}/{blk.j}/{edge}/{k}")
            ring_nodes.append((perim_offset + g, node))
            for side in range(cfg.bollards_per_crossing):
                sgn = -1 if side % 2 == 0 else 1
                off = g + sgn * (wc / 2 + 0.25 + 0.5 * (side // 2))
                xy = p0 + t * off + inward * cw / 2
                _bollard(b, xy[0], xy[1], h)
        perim_offset += length

    # ring corner nodes
    corners = {
        "SW": (ring[0], ring[1]),
        "SE": (ring[2], ring[1]),
        "NE": (ring[2], ring[3]),
        "NW": (ring[0], ring[3]),
    }
    lengths = [blk.x1 - blk.x0, blk.y1 - blk.y0] * 2
    for k, (name, xy) in enumerate(corners.items()):
        node = b.node(xy, f"corner/{blk.i}/{blk.j}/{name}")
        # SW sits at perimeter 0 (start of S), SE at end of S, ...
        ring_nodes.append((sum(lengths[:k]) if k else 0.0, node))

    # interior
    if blk.kind == "parking":
        lot = b.instance("road", "dark grey", kind="parking lot")
        b.slab(lot, ix0, iy0, ix1, iy1, 0, h, "dark grey", "asphalt")
        for xs in np.arange(ix0 + 3.0, ix1 - 2.0, 2.6):
            b.slab(
                lot,
                xs,
                iy1 - 6,
                xs + 0.12,
                iy1 - 1,
                h,
                h + 0.003,
                "white",
                "marking",
                contact=False,
            )
        _parking_barrier(b, ix0 + 1.0, iy0 + 1.5, h, 0.0)
        b2 = b.instance("parking barrier", "yellow and black", kind="boom")
        b.box(b2, (ix1 - 1.0, iy0 + 1.5, h + 0.55), (0.2, 0.2, 0.55), "black", "paint")
        b.box(b2, (ix1 - 3.0, iy0 + 1.5, h + 1.0), (1.8, 0.04, 0.05), "yellow", "paint")
    elif blk.kind == "plaza":
        plaza = b.instance("sidewalk", pave_color, kind="plaza")
        b.slab(plaza, ix0, iy0, ix1, iy1, 0, h, pave_color, "concrete")
    else:
        grass = b.instance("grass", "green")
        b.slab(grass, ix0, iy0, ix1, iy1, 0, h, "green", "grass")
    if blk.kind in ("grass", "corridor"):
        _buildings(b, blk, ring_nodes, (ix0, iy0, ix1, iy1))

    # verge props along the inner sidewalk edge
    _verge_props(b, blk, (ix0, iy0, ix1, iy1), gaps_all)

    # ring edges of the walk graph
    ring_nodes.sort()
    ids = [nid for _, nid in ring_nodes]
    for a, c in zip(ids, ids[1:] + ids[:1], strict=True):
        if a != c:
            b.edges.append((a, c))


def _ramp(b: _Builder, inst: int, base: np.ndarray, t, n, width: float, h: float, color: str):
    """A ramp in front of a curb gap: from the block level at the edge down to a low lip."""
    L, lip, T = b.cfg.ramp_length_m, b.cfg.ramp_lip_m, 0.2
    drop = max(h - lip, 1e-3)
    ls = math.hypot(L, drop)
    d3 = np.array([n[0] * L / ls, n[1] * L / ls, -drop / ls])
    up = np.array([n[0] * drop / ls, n[1] * drop / ls, L / ls])
    y3 = np.cross(up, d3)
    R = np.column_stack([d3, y3, up])
    mid = np.array([base[0] + n[0] * L / 2, base[1] + n[1] * L / 2, (h + lip) / 2])
    center = mid - up * T / 2
    b.geom("box", inst, center, (ls / 2, width / 2, T / 2), color, "concrete", R=R)


def _buildings(b: _Builder, blk: Block, ring_nodes, interior) -> None:
    cfg, rng = b.cfg, b.rng
    ix0, iy0, ix1, iy1 = interior
    sb = cfg.building_setback_m
    zx0, zy0, zx1, zy1 = ix0 + sb, iy0 + sb, ix1 - sb, iy1 - sb
    if zx1 - zx0 < 6 or zy1 - zy0 < 4:
        return
    n = cfg.buildings_per_block
    gap = float(rng.uniform(*cfg.corridor_width_m)) if blk.kind == "corridor" else 6.0
    width = (zx1 - zx0 - gap * (n - 1)) / n
    h, s, cw = blk.curb_h, blk.sidewalk_w, cfg.curb_width_m
    south_ring_y = blk.y0 + cw + s / 2
    north_ring_y = blk.y1 - cw - s / 2
    perim_s = 0.0  # S edge starts at perimeter 0
    perim_n0 = (blk.x1 - blk.x0) + (blk.y1 - blk.y0)  # N edge runs from x1 to x0
    for k in range(n):
        x0 = zx0 + k * (width + gap)
        x1 = x0 + width
        facade = b.pick(FACADE_COLORS)
        bld = b.instance("building", facade)
        height = float(rng.uniform(*cfg.building_height_m))
        b.slab(bld, x0, zy0, x1, zy1, h, h + height, facade, "facade")
        b.footprint_segments(x0, zy0, x1, zy1)
        # door on the south facade, walkway to the south sidewalk
        kind = list(DOOR_KINDS)[int(rng.integers(len(DOOR_KINDS)))]
        dw, dh, override = DOOR_KINDS[kind]
        color = override or b.door_color()
        dx = float(rng.uniform(x0 + dw / 2 + 0.5, x1 - dw / 2 - 0.5))
        door = b.instance("door", color, kind=kind)
        b.box(
            door,
            (dx, zy0 - 0.03, h + dh / 2),
            (dw / 2, 0.04, dh / 2),
            color,
            "glass" if kind == "glass" else "paint",
        )
        ww = min(float(rng.uniform(*cfg.walkway_width_m)), dw + 2.0)
        path = b.instance("sidewalk", b.pick(PAVING_COLORS), kind="walkway")
        b.slab(
            path,
            dx - ww / 2,
            iy0,
            dx + ww / 2,
            zy0,
            h,
            h + 0.004,
            "light grey",
            "concrete",
            contact=False,
        )
        front = b.node((dx, zy0 - 1.0), f"door/{door}")
        attach = b.node((dx, south_ring_y))
        ring_nodes.append((perim_s + (dx - blk.x0), attach))
        b.edges.append((front, attach))
        # windows, per floor, on south and north facades, clear of the door
        floors = max(1, int(height // 3.2))
        nwin = cfg.windows_per_facade
        for f in range(floors):
            zc = h + 1.6 + 3.2 * f
            if zc + 0.6 > h + height:
                break
            for yface, sgn in ((zy0, -1), (zy1, 1)):
                for wx in np.linspace(x0 + 1.2, x1 - 1.2, nwin) if nwin else []:
                    if f == 0 and sgn < 0 and abs(wx - dx) < dw / 2 + 0.9:
                        continue
                    win = b.instance("window", "teal")
                    b.box(win, (wx, yface + sgn * 0.03, zc), (0.55, 0.04, 0.6), "teal", "glass")
    if blk.kind == "corridor" and n >= 2:
        # walled passage from sidewalk to sidewalk between the first two buildings
        cx0 = zx0 + width
        cx1 = cx0 + gap
        floor = b.instance("sidewalk", "light grey", kind="corridor")
        b.slab(floor, cx0, iy0, cx1, iy1, h, h + 0.004, "light grey", "concrete", contact=False)
        wall_color = b.pick(FACADE_COLORS)
        wall = b.instance("wall", wall_color, kind="corridor")
        for ya, yb in ((iy0 + 0.5, zy0), (zy1, iy1 - 0.5)):
            for xa, xb in ((cx0 - 0.2, cx0), (cx1, cx1 + 0.2)):
                b.slab(wall, xa, ya, xb, yb, h, h + 2.2, wall_color, "facade")
                b.segments.append((xa, ya, xa, yb))
                b.segments.append((xb, ya, xb, yb))
        xm = (cx0 + cx1) / 2
        south = b.node((xm, south_ring_y))
        mid = b.node((xm, (zy0 + zy1) / 2))
        north = b.node((xm, north_ring_y))
        ring_nodes.append((perim_s + (xm - blk.x0), south))
        ring_nodes.append((perim_n0 + (blk.x1 - xm), north))
        b.edges += [(south, mid), (mid, north)]
        b.corridors.append(np.array([[xm, south_ring_y], [xm, north_ring_y]]))


def _verge_props(b: _Builder, blk: Block, interior, gaps_all) -> None:
    cfg, rng = b.cfg, b.rng
    ix0, iy0, ix1, iy1 = interior
    h = blk.curb_h
    keep_out: list[tuple[float, float]] = []  # (x, y) points props stay 2 m away from
    for edge in _EDGES:
        p0, t, _, _ = _edge_frame(blk, edge)
        for g in gaps_all[edge]:
            keep_out.append(tuple(p0 + t * g))
    for inst in b.instances.values():
        if inst.kind in ("walkway", "corridor") and np.isfinite(inst.lo[0]):
            for yy in np.linspace(inst.lo[1], inst.hi[1], 5):
                keep_out.append(((inst.lo[0] + inst.hi[0]) / 2, yy))
    keep = np.array(keep_out) if keep_out else np.zeros((0, 2))

    def clear(x: float, y: float, r: float = 2.5) -> bool:
        return not (keep.shape[0] and np.min(np.hypot(keep[:, 0] - x, keep[:, 1] - y)) < r)

    inner = {
        "S": (np.array([ix0, iy0]), np.array([1.0, 0]), np.array([0, 1.0]), ix1 - ix0),
        "E": (np.array([ix1, iy0]), np.array([0, 1.0]), np.array([-1.0, 0]), iy1 - iy0),
        "N": (np.array([ix1, iy1]), np.array([-1.0, 0]), np.array([0, -1.0]), ix1 - ix0),
        "W": (np.array([ix0, iy1]), np.array([0, -1.0]), np.array([1.0, 0]), iy1 - iy0),
    }
    spots: list[tuple[np.ndarray, np.ndarray, float]] = []
    for edge in _EDGES:
        q0, t, inward, length = inner[edge]
        yaw = math.atan2(-inward[1], -inward[0])
        for d in np.arange(cfg.lamp_spacing_m / 2, length - 1.0, cfg.lamp_spacing_m):
            xy = q0 + t * d + inward * 0.5
            if clear(*xy):
                _lamp(b, xy[0], xy[1], h, yaw)
        for d in np.arange(cfg.tree_spacing_m, length - 2.0, cfg.tree_spacing_m):
            xy = q0 + t * (d + rng.uniform(-1.5, 1.5)) + inward * float(rng.uniform(1.8, 2.6))
            if clear(*xy, 3.0):
                _tree(b, xy[0], xy[1], h)
        for d in np.arange(3.0, length - 3.0, 4.0):
            spots.append((q0 + t * d + inward * 0.9, t, math.atan2(t[1], t[0])))
    order = rng.permutation(len(spots))
    used: list[np.ndarray] = []
    need = [("bench", cfg.benches_per_block), ("sign", cfg.signs_per_block)]
    k = 0
    for kind, count in need:
        placed = 0
        while placed < count and k < len(order):
            xy, _, yaw = spots[order[k]]
            k += 1
            if not clear(*xy) or any(np.linalg.norm(xy - u) < 3.0 for u in used):
                continue
            if kind == "bench":
                _bench(b, xy[0], xy[1], h, yaw)
            else:
                _sign(b, xy[0], xy[1], h, yaw)
            used.append(xy)
            placed += 1


def _safety_barriers(b: _Builder, blocks: list[Block]) -> None:
    cfg, rng = b.cfg, b.rng
    for _ in range(cfg.safety_barrier_runs):
        blk = blocks[int(rng.integers(len(blocks)))]
        edge = _EDGES[int(rng.integers(4))]
        p0, t, n, length = _edge_frame(blk, edge)
        start = float(
            rng.uniform(cfg.crossing_offset_m + 3, max(length / 2, cfg.crossing_offset_m + 3.1))
        )
        yaw = math.atan2(t[1], t[0])
        for k in range(3):
            d = start + 2.1 * k
            if d > length - cfg.crossing_offset_m - 3:
                break
            xy = p0 + t * d - n * cfg.curb_width_m / 2
            _safety_barrier(b, xy[0], xy[1], blk.curb_h, yaw)


# --- corridor ---------------------------------------------------------------------------------
def _corridor(b: _Builder) -> tuple[list[Block], tuple[float, float], float, tuple]:
    cfg = b.cfg
    L, w, H = cfg.corridor_length_m, cfg.corridor_width_fixed_m, cfg.corridor_height_m
    floor = b.instance("sidewalk", "light grey", kind="corridor floor")
    b.geom("plane", floor, (L / 2, 0.0, 0.0), (L / 2 + 5, w + 5, 1.0), "light grey", "concrete")
    color = b.pick(FACADE_COLORS)
    wall = b.instance("wall", color, kind="corridor")
    rgba = b.rgba(color, jitter=0.0)
    th = 0.2
    b.slab(wall, 0, w / 2, L, w / 2 + th, 0, H, color, "facade", rgba=rgba)
    b.slab(wall, 0, -w / 2 - th, L, -w / 2, 0, H, color, "facade", rgba=rgba)
    b.slab(wall, -th, -w / 2 - th, 0, w / 2 + th, 0, H, color, "facade", rgba=rgba)
    b.slab(wall, L, -w / 2 - th, L + th, w / 2 + th, 0, H, color, "facade", rgba=rgba)
    b.slab(wall, -th, -w / 2 - th, L + th, w / 2 + th, H, H + th, color, "facade", rgba=rgba)
    b.segments += [(0, w / 2, L, w / 2), (0, -w / 2, L, -w / 2), (0, -w / 2, 0, w / 2)]
    b.segments.append((L, -w / 2, L, w / 2))
    if cfg.corridor_features:
        for k, x in enumerate(np.arange(4.0, L - 3.0, 7.0)):
            side = 1 if k % 2 == 0 else -1
            kind = list(DOOR_KINDS)[k % 3]
            dw, dh, override = DOOR_KINDS[kind]
            dcol = override or b.door_color()
            door = b.instance("door", dcol, kind=kind)
            b.box(door, (x, side * (w / 2 - 0.03), dh / 2), (dw / 2, 0.04, dh / 2), dcol, "paint")
            if k % 2 == 0:
                sign = b.instance("sign", b.pick(SIGN_COLORS), text=b.pick(list(cfg.slogans)))
                b.box(sign, (x + 3, -side * (w / 2 - 0.03), 1.6), (0.5, 0.03, 0.3), "blue", "retro")
    xs = np.linspace(1.5, L - 1.5, max(2, int(L // 10)))
    ids = [b.node((x, 0.0)) for x in xs]
    b.edges += list(itertools.pairwise(ids))
    b.node_names["corridor/start"] = ids[0]
    b.node_names["corridor/end"] = ids[-1]
    b.corridors.append(np.array([[1.5, 0.0], [L - 1.5, 0.0]]))
    blocks = [Block(0, 0, -1.0, -w, L + 1, w, 0.0, w, "corridor")]
    return blocks, (1.5, 0.0), 0.0, (-th, -w / 2 - th, L + th, w / 2 + th)


def _assets(b: _Builder) -> str:
    rgb1 = b.rgba("dark grey", 0.03).rsplit(" ", 1)[0]
    rgb2 = b.rgba("grey", 0.05).rsplit(" ", 1)[0]
    return (
        '<texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9" '
        'rgb2="0.95 0.95 1.0" width="256" height="256"/>\n'
        f'<texture name="asphalt" type="2d" builtin="flat" rgb1="{rgb1}" rgb2="{rgb2}" '
        'mark="random" random="0.08" markrgb="0.55 0.55 0.55" width="256" height="256"/>\n'
        '<material name="asphalt" texture="asphalt" texrepeat="40 40" reflectance="0"/>'
    )


def build_world(cfg: WorldConfig, seed: int) -> World:
    """Generate a world from its config and a seed (deterministic)."""
    b = _Builder(cfg, seed)
    if cfg.kind == "campus":
        blocks, spawn, yaw, bounds = _campus(b)
        _safety_barriers(b, blocks)
    else:
        blocks, spawn, yaw, bounds = _corridor(b)
    return World(
        config=cfg,
        seed=seed,
        asset_xml=_assets(b),
        body_xml="\n".join(b.lines),
        geoms=b.geoms,
        instances=b.instances,
        blocks=blocks,
        walk_nodes=np.array(b.nodes, float).reshape(-1, 2),
        walk_edges=b.edges,
        node_names=b.node_names,
        obstacle_segments=np.array(b.segments, float).reshape(-1, 4),
        corridors=b.corridors,
        spawn_xy=spawn,
        spawn_yaw=yaw,
        bounds_xy=bounds,
    )
