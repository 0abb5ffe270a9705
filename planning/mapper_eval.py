"""Ground-truth evaluation of the mapper, and a synthetic street to evaluate it on.

``evaluate_against_ground_truth`` takes arrays only: the mapper's layers (one ``GridLayers`` per
curb mode), a ground-truth class grid with its own origin and resolution, ground-truth and
estimated agent tracks, and ground-truth and fused objects. It returns curb-cell recall and
precision and traversable-area IoU per mode, agent position error and ID switches, and object
localisation error per class. The simulator feeds it on held-out worlds; the tests feed it the
synthetic street below.

``SyntheticStreet`` is an analytic campus street (road, 12 cm curbs, sidewalk with a lowered-curb
crossing, a bumpy grass verge, a building wall, lamp posts), ray-cast with a Mid-360-like
non-repetitive pattern (360 deg azimuth, -7..52 deg elevation). It gives points with their true
class, so the mapper's layers can be scored cell by cell.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import Field
from scipy import ndimage
from scipy.optimize import linear_sum_assignment

from perception.vocabulary import OBJECT_KINDS
from planning.mapper_node import MapperConfig, free_space_from_semantic
from planning.objects import Detection2D, label_embedding
from planning.traversability import GridLayers
from stack.config import Section
from stack.paths import MODELS_DIR

__all__ = [
    "SIM_OBJECT_CLASSES",
    "STREET_CLASSES",
    "STREET_CURB_IDS",
    "STREET_FREE_IDS",
    "STREET_TRAVERSABLE_IDS",
    "GroundTruthObject",
    "SimEvalConfig",
    "StreetScan",
    "SyntheticStreet",
    "TrackFrame",
    "evaluate_against_ground_truth",
    "mid360_directions",
    "run_sim_evaluation",
    "street_semantics",
    "world_class_grid",
]

log = logging.getLogger(__name__)

STREET_CLASSES: dict[int, str] = {
    0: "unlabelled",
    1: "road",
    2: "sidewalk",
    3: "curb",
    4: "crossing",
    5: "grass",
    6: "building",
    7: "lamp post",
    8: "pedestrian",
}
STREET_CURB_IDS = (3,)
STREET_FREE_IDS = (1, 2, 4)
STREET_TRAVERSABLE_IDS = (1, 2, 4)


# ---------------------------------------------------------------------------- evaluation
@dataclass(frozen=True)
class TrackFrame:
    """Agents at one stamp: ids (n,) and xy positions (n, 2)."""

    stamp_ns: int
    ids: np.ndarray
    positions_m: np.ndarray


@dataclass(frozen=True)
class GroundTruthObject:
    """A ground-truth object: class name and centre (m, map frame)."""

    label: str
    position_m: np.ndarray


def _resample_classes(
    layers: GridLayers, gt: np.ndarray, gt_origin: np.ndarray, gt_res: float
) -> np.ndarray:
    """GT class of each layer cell centre (nearest GT cell); -1 outside the GT grid."""
    xc, yc = layers.cell_centers()
    gx = np.floor((xc - gt_origin[0]) / gt_res).astype(np.int64)
    gy = np.floor((yc - gt_origin[1]) / gt_res).astype(np.int64)
    out = np.full(layers.shape, -1, dtype=np.int64)
    okx = (gx >= 0) & (gx < gt.shape[1])
    oky = (gy >= 0) & (gy < gt.shape[0])
    sub = gt[np.ix_(gy[oky], gx[okx])]
    out[np.ix_(np.flatnonzero(oky), np.flatnonzero(okx))] = sub
    return out


def _grid_metrics(
    layers: GridLayers,
    gt: np.ndarray,
    curb_ids: Sequence[int],
    trav_ids: Sequence[int],
    tol: int,
    region: np.ndarray | None = None,
) -> dict[str, float]:
    known_gt = gt > 0
    observed = np.isfinite(layers.cost) & known_gt
    if region is not None:
        observed &= region
    gt_curb = np.isin(gt, curb_ids) & observed
    pred_curb = np.asarray(layers.curb, bool) & observed
    st = np.ones((2 * tol + 1, 2 * tol + 1), bool)
    near_pred = ndimage.binary_dilation(pred_curb, st) if tol else pred_curb
    near_gt = ndimage.binary_dilation(np.isin(gt, curb_ids), st) if tol else gt_curb
    n_gt, n_pred = int(gt_curb.sum()), int(pred_curb.sum())
    recall = float((gt_curb & near_pred).sum() / n_gt) if n_gt else float("nan")
    precision = float((pred_curb & near_gt).sum() / n_pred) if n_pred else float("nan")
    f1 = (
        2 * recall * precision / (recall + precision)
        if n_gt and n_pred and recall + precision > 0
        else 0.0
    )
    gt_trav = np.isin(gt, trav_ids) & observed
    pred_trav = layers.traversable() & observed
    union = int((gt_trav | pred_trav).sum())
    iou = float((gt_trav & pred_trav).sum() / union) if union else float("nan")
    return {
        "curb_recall": recall,
        "curb_precision": precision,
        "curb_f1": float(f1),
        "traversable_iou": iou,
        "observed_cells": int(observed.sum()),
        "gt_curb_cells": n_gt,
        "pred_curb_cells": n_pred,
    }


def _matched(
    truth_xy: np.ndarray, est_xy: np.ndarray, match_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Walkers matched to tracks at one stamp (Hungarian on the xy distance, pairs within
    ``match_m``): (truth indices, estimate indices, their distances)."""
    d = np.linalg.norm(truth_xy[:, None, :2] - est_xy[None, :, :2], axis=2)
    r, c = linear_sum_assignment(np.where(d <= match_m, d, 1e6))
    ok = d[r, c] <= match_m
    return r[ok], c[ok], d[r[ok], c[ok]]


def _tracking_metrics(
    estimates: Sequence[TrackFrame], truth: Sequence[TrackFrame], match_m: float
) -> dict[str, float]:
    est = {f.stamp_ns: f for f in estimates}
    errors: list[float] = []
    switches = 0
    misses = 0
    false_pos = 0
    n_gt = 0
    last: dict[int, int] = {}
    for g in sorted(truth, key=lambda f: f.stamp_ns):
        e = est.get(g.stamp_ns)
        n_gt += len(g.ids)
        if e is None or len(e.ids) == 0 or len(g.ids) == 0:
            misses += len(g.ids)
            false_pos += 0 if e is None else len(e.ids)
            continue
        r, c, dist = _matched(g.positions_m, e.positions_m, match_m)
        misses += len(g.ids) - len(r)
        false_pos += len(e.ids) - len(c)
        for gi, ei, dg in zip(r, c, dist, strict=True):
            errors.append(float(dg))
            gid, eid = int(g.ids[gi]), int(e.ids[ei])
            if gid in last and last[gid] != eid:
                switches += 1
            last[gid] = eid
    err = np.asarray(errors)
    return {
        "position_error_mean_m": float(err.mean()) if err.size else float("nan"),
        "position_error_rmse_m": float(np.sqrt((err**2).mean())) if err.size else float("nan"),
        "id_switches": int(switches),
        "misses": int(misses),
        "false_positives": int(false_pos),
        "mota": float(1.0 - (misses + false_pos + switches) / n_gt) if n_gt else float("nan"),
        "matches": int(err.size),
        "recall": float(err.size / n_gt) if n_gt else float("nan"),
        "truth_positions": int(n_gt),
    }


def range_errors(
    estimates: Sequence[TrackFrame],
    truth: Sequence[TrackFrame],
    robot_xy_m: dict[int, np.ndarray],
    bins_m: Sequence[tuple[float, float]],
    match_m: float = 1.0,
) -> list[dict[str, float]]:
    """The tracks' position error by the true distance of each walker from the robot.

    Walkers and tracks are matched per stamp as for ``_tracking_metrics`` (``_matched``);
    ``robot_xy_m`` maps each stamp to the robot's true position. For each bin ``(lo, hi)`` of
    true distance (m, lo inclusive): how many walker positions it holds, how many were
    matched, the median error, and the radial error (the track's distance from the robot
    less the walker's: negative is nearer the robot than he is), median and 10th percentile.
    Nearer than he is, a walker's body comes onto the robot's footprint first: that is what
    stops the safety layer in a crowd. NaN where a bin has no match. Pure.
    """
    est = {f.stamp_ns: f for f in estimates}
    rows: list[list[tuple[float, float]]] = [[] for _ in bins_m]
    counts = [0] * len(bins_m)
    for g in truth:
        robot = robot_xy_m.get(g.stamp_ns)
        if robot is None or len(g.ids) == 0:
            continue
        true_d = np.linalg.norm(g.positions_m[:, :2] - robot[:2], axis=1)
        # each walker's bin (-1: in none)
        bin_of = np.full(len(true_d), -1)
        for k, (lo, hi) in enumerate(bins_m):
            bin_of[(true_d >= lo) & (true_d < hi)] = k
        for k in bin_of[bin_of >= 0]:
            counts[k] += 1
        e = est.get(g.stamp_ns)
        if e is None or len(e.ids) == 0:
            continue
        for gi, ei, dg in zip(*_matched(g.positions_m, e.positions_m, match_m), strict=True):
            if bin_of[gi] >= 0:
                radial = float(np.linalg.norm(e.positions_m[ei, :2] - robot[:2]) - true_d[gi])
                rows[bin_of[gi]].append((float(dg), radial))
    out = []
    for (lo, hi), n, v in zip(bins_m, counts, rows, strict=True):
        a = np.asarray(v, dtype=np.float64).reshape(-1, 2)
        nan = float("nan")
        out.append(
            {
                "from_m": float(lo),
                "to_m": float(hi),
                "truth_positions": n,
                "matches": len(a),
                "error_m_p50": float(np.median(a[:, 0])) if len(a) else nan,
                "radial_error_m_p50": float(np.median(a[:, 1])) if len(a) else nan,
                "radial_error_m_p10": float(np.percentile(a[:, 1], 10)) if len(a) else nan,
            }
        )
    return out


def _object_metrics(objects: Sequence, gt_objects: Sequence[GroundTruthObject], match_m: float):
    per: dict[str, list[float]] = {}
    found: dict[str, int] = {}
    total: dict[str, int] = {}
    for g in gt_objects:
        total[g.label] = total.get(g.label, 0) + 1
        same = [o for o in objects if o.label == g.label]
        if not same:
            continue
        d = min(float(np.linalg.norm(o.position_m[:3] - g.position_m[:3])) for o in same)
        if d <= match_m:
            per.setdefault(g.label, []).append(d)
            found[g.label] = found.get(g.label, 0) + 1
    out: dict[str, dict[str, float]] = {}
    for label, n in total.items():
        errs = per.get(label, [])
        out[label] = {
            "localisation_error_mean_m": float(np.mean(errs)) if errs else float("nan"),
            "recall": found.get(label, 0) / n,
            "n_gt": n,
        }
    return out


def evaluate_against_ground_truth(
    layers_by_mode: Mapping[str, GridLayers] | None = None,
    gt_class_grid: np.ndarray | None = None,
    gt_origin_xy_m: np.ndarray | None = None,
    gt_resolution_m: float | None = None,
    curb_class_ids: Sequence[int] = STREET_CURB_IDS,
    traversable_class_ids: Sequence[int] = STREET_TRAVERSABLE_IDS,
    curb_tolerance_cells: int = 1,
    agent_estimates: Sequence[TrackFrame] | None = None,
    agent_truth: Sequence[TrackFrame] | None = None,
    agent_match_m: float = 1.0,
    objects: Sequence | None = None,
    gt_objects: Sequence[GroundTruthObject] | None = None,
    object_match_m: float = 2.0,
) -> dict:
    """Score the mapper against ground truth; every part is optional.

    Grid: for each mode (e.g. ``{"geometry": .., "semantics": .., "fused": ..}``) the curb
    recall/precision (a cell counts within ``curb_tolerance_cells``) and the traversable IoU,
    over cells the mode observed and the ground truth labels (class id > 0); when all modes share
    one grid the same figures are repeated with a ``_common`` suffix over the cells that every
    mode observed (the fair comparison: camera semantics see less than the LiDAR). ``gt_class_grid``
    is indexed ``[iy, ix]`` with its own origin (corner of cell [0, 0]) and resolution; it is
    sampled at the layer cell centres. Agents: CLEAR-MOT style per-stamp Hungarian matching
    within ``agent_match_m`` (mean error, RMSE, ID switches, misses, false positives, MOTA).
    Objects: per ground-truth class, the distance to the nearest fused instance of that label
    (within ``object_match_m``) and the recall.
    """
    out: dict = {}
    if layers_by_mode is not None and gt_class_grid is not None:
        origin = np.zeros(2) if gt_origin_xy_m is None else np.asarray(gt_origin_xy_m, float)
        grid: dict[str, dict[str, float]] = {}
        shapes = {lay.shape for lay in layers_by_mode.values()}
        common = None
        if len(shapes) == 1:
            common = np.logical_and.reduce(
                [np.isfinite(lay.cost) for lay in layers_by_mode.values()]
            )
        for mode, layers in layers_by_mode.items():
            res = gt_resolution_m or layers.resolution_m
            gt = _resample_classes(layers, np.asarray(gt_class_grid), origin, res)
            args = (layers, gt, curb_class_ids, traversable_class_ids, curb_tolerance_cells)
            grid[mode] = _grid_metrics(*args)
            if common is not None:
                both = _grid_metrics(*args, region=common)
                grid[mode].update({f"{k}_common": v for k, v in both.items()})
        out["grid"] = grid
    if agent_estimates is not None and agent_truth is not None:
        out["agents"] = _tracking_metrics(agent_estimates, agent_truth, agent_match_m)
    if objects is not None and gt_objects is not None:
        out["objects"] = _object_metrics(objects, gt_objects, object_match_m)
    return out


# ---------------------------------------------------------------------------- synthetic street
def mid360_directions(n: int, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth and elevation (rad) of a non-repetitive Mid-360-like pattern for one frame.

    Low-discrepancy (golden ratio / sqrt 2) sequences continued from frame to frame, so
    successive frames fill the field of view instead of repeating the same rays.
    """
    i = np.arange(n, dtype=np.float64) + frame * n
    az = 2 * np.pi * np.modf(i * 0.6180339887498949)[0]
    u = np.modf(i * 0.41421356237309515 + 0.5)[0]
    el = np.deg2rad(-7.0 + 59.0 * u)
    return az, el


@dataclass(frozen=True)
class StreetScan:
    """One ray-cast scan: map-frame points, their true class ids and agent ids (-1 = none)."""

    points: np.ndarray
    classes: np.ndarray
    agent_ids: np.ndarray


@dataclass
class SyntheticStreet:
    """A straight street along +x; heights in m, lengths in m.

    y bands: far sidewalk (y < road_y0), road (road_y0..0), curb face at y = 0 and y = road_y0,
    near sidewalk (0..grass_y0), grass verge (grass_y0..grass_y1), a plaza (sidewalk) up to the
    building wall at wall_y.
    Lowered-curb crossings every ``crossing_period_m`` (ramp ``ramp_m`` deep into both sidewalks,
    flared over ``flare_m`` along x so it has no side steps).
    """

    curb_height_m: float = 0.12
    curb_width_m: float = 0.15
    road_y0_m: float = -7.0
    grass_y0_m: float = 3.0
    grass_y1_m: float = 4.5
    wall_y_m: float = 9.0
    wall_height_m: float = 6.0
    crossing_x0_m: float = 14.0
    crossing_width_m: float = 2.5
    crossing_period_m: float = 40.0
    ramp_m: float = 1.0
    flare_m: float = 1.0
    lowered_height_m: float = 0.01
    grass_bump_m: float = 0.03
    grass_noise_m: float = 0.04
    lamp_x0_m: float = 7.0
    lamp_period_m: float = 12.0
    lamp_y_m: float = 0.7
    lamp_radius_m: float = 0.1
    lamp_height_m: float = 4.0
    noise_m: float = 0.01
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    # -- ground
    def _crossing_depth(self, x: np.ndarray) -> np.ndarray:
        """0 outside a crossing, 1 inside, linear over the flares."""
        p = self.crossing_period_m
        xl = np.mod(x - self.crossing_x0_m + self.flare_m, p) - self.flare_m
        inside = np.clip((xl + self.flare_m) / self.flare_m, 0, 1)
        outside = np.clip((self.crossing_width_m + self.flare_m - xl) / self.flare_m, 0, 1)
        return np.minimum(inside, outside)

    def _grass_bumps(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.grass_bump_m * np.sin(7.3 * x) * np.cos(5.1 * y)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height (m) without noise."""
        h = self.curb_height_m
        lowered = self.lowered_height_m
        depth = self._crossing_depth(x)
        near = np.clip(y / self.ramp_m, 0, 1)
        far = np.clip((self.road_y0_m - y) / self.ramp_m, 0, 1)
        side = np.where(y >= 0, near, far)
        ramp = lowered + (h - lowered) * side
        sw = h - depth * (h - ramp)
        z = np.where((y >= 0) | (y < self.road_y0_m), sw, 0.0)
        grass = (y >= self.grass_y0_m) & (y < self.grass_y1_m)
        return np.where(grass, z + self._grass_bumps(x, y), z)

    def classes_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True class id (STREET_CLASSES) of the ground at (x, y), without objects."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        c = np.full(np.broadcast(x, y).shape, 2, dtype=np.int64)
        c = np.where((y < 0) & (y >= self.road_y0_m), 1, c)
        in_cross = self._crossing_depth(x) >= 1.0
        near_curb = (y >= 0) & (y < self.curb_width_m)
        far_curb = (y < self.road_y0_m) & (y >= self.road_y0_m - self.curb_width_m)
        c = np.where(near_curb | far_curb, np.where(in_cross, 4, 3), c)
        ramp = ((y >= 0) & (y < self.ramp_m)) | ((y < self.road_y0_m) & (y > self.road_y0_m - 1))
        flare = (self._crossing_depth(x) > 0) & ~(near_curb | far_curb) & ramp
        c = np.where(flare, 4, c)
        c = np.where((y >= self.grass_y0_m) & (y < self.grass_y1_m), 5, c)
        c = np.where(y >= self.wall_y_m, 6, c)
        lx = np.mod(x - self.lamp_x0_m + self.lamp_period_m / 2, self.lamp_period_m)
        lx -= self.lamp_period_m / 2
        lamp = np.hypot(lx, y - self.lamp_y_m) <= self.lamp_radius_m
        return np.where(lamp, 7, c)

    def class_grid(
        self, origin_xy_m: np.ndarray, shape: tuple[int, int], resolution_m: float
    ) -> np.ndarray:
        """GT classes sampled at cell centres of a grid, indexed [iy, ix]."""
        xs = origin_xy_m[0] + resolution_m * (np.arange(shape[1]) + 0.5)
        ys = origin_xy_m[1] + resolution_m * (np.arange(shape[0]) + 0.5)
        X, Y = np.meshgrid(xs, ys)
        return self.classes_at(X, Y)

    # -- ray casting
    def scan(
        self,
        sensor_xyz: np.ndarray,
        n_points: int = 20_000,
        frame: int = 0,
        max_range_m: float = 40.0,
        agents: np.ndarray | None = None,
    ) -> StreetScan:
        """Ray-cast one Mid-360-like frame from ``sensor_xyz`` (level sensor).

        ``agents``: (M, 4) rows of x, y, radius, height of walking people (vertical cylinders).
        """
        az, el = mid360_directions(n_points, frame)
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
        o = np.asarray(sensor_xyz, dtype=np.float64)
        t_best, cls, aid = self._cast(o, d, max_range_m, agents)
        ok = np.isfinite(t_best) & (t_best <= max_range_m)
        p = o + d[ok] * t_best[ok, None]
        cls = cls[ok]
        aid = aid[ok]
        ground = cls == 0
        cls[ground] = self.classes_at(p[ground, 0], p[ground, 1])
        # Lamp-post bases hit as ground keep the ground class; grass gets extra height noise.
        noise = self._rng.normal(0.0, self.noise_m, p.shape)
        grass = cls == 5
        noise[grass, 2] += self._rng.normal(0.0, self.grass_noise_m, int(grass.sum()))
        return StreetScan(points=p + noise, classes=cls, agent_ids=aid)

    def _cast(
        self, o: np.ndarray, d: np.ndarray, max_range_m: float, agents: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray parameters of the first hits of unit rays ``d`` (N, 3) from ``o`` (inf: none),
        with the class of what they hit (0: ground, classified by the caller) and agent ids."""
        n_rays = d.shape[0]
        t_best = np.full(n_rays, np.inf)
        cls = np.zeros(n_rays, dtype=np.int64)
        aid = np.full(n_rays, -1, dtype=np.int64)

        # Ground: bracket the first sign change of (ray z - ground z) along the ray, bisect.
        down = d[:, 2] < 0.05
        t_ground = self._ground_hits(o, d[down], max_range_m)
        t_best[down] = t_ground
        # Wall (vertical plane y = wall_y).
        with np.errstate(divide="ignore", invalid="ignore"):
            tw = (self.wall_y_m - o[1]) / d[:, 1]
        zw = o[2] + tw * d[:, 2]
        tw = np.where((tw > 0) & (zw >= 0) & (zw <= self.wall_height_m), tw, np.inf)
        wall = tw < t_best
        t_best = np.where(wall, tw, t_best)
        cls[wall] = 6
        # Lamp posts near the sensor.
        k0 = np.floor((o[0] - max_range_m - self.lamp_x0_m) / self.lamp_period_m)
        k1 = np.ceil((o[0] + max_range_m - self.lamp_x0_m) / self.lamp_period_m)
        posts = [
            (self.lamp_x0_m + k * self.lamp_period_m, self.lamp_y_m, self.lamp_radius_m, -1)
            for k in np.arange(k0, k1 + 1)
        ]
        cyl = [(x, y, r, self.lamp_height_m, 7, -1) for x, y, r, _ in posts]
        if agents is not None:
            for j, (ax, ay, ar, ah) in enumerate(np.asarray(agents, float).reshape(-1, 4)):
                cyl.append((ax, ay, ar, ah, 8, j))
        for cx, cy, r, h, c, j in cyl:
            tc = _cylinder_hit(o, d, cx, cy, r, h)
            hit = tc < t_best
            t_best = np.where(hit, tc, t_best)
            cls[hit] = c
            aid[hit] = j
        return t_best, cls, aid

    def depth_image(
        self,
        T_map_cam: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
        max_range_m: float = 20.0,
        noise_std_at_1m_m: float = 0.0,
        agents: np.ndarray | None = None,
    ) -> np.ndarray:
        """A depth image (float32 (height, width), metres along the optical axis, NaN where
        nothing is hit) from a pinhole camera at ``T_map_cam`` (camera_optical: z forward, x
        right, y down; integer pixel coordinates are centres, as in ``K``). Noise: Gaussian,
        ``noise_std_at_1m_m`` * z^2, as a stereo camera's."""
        K = np.asarray(K, np.float64).reshape(3, 3)
        v, u = np.mgrid[0:height, 0:width]
        rays = np.stack(
            [(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], axis=-1
        ).reshape(-1, 3)
        T = np.asarray(T_map_cam, np.float64)
        norm = np.linalg.norm(rays, axis=1)
        d = (rays / norm[:, None]) @ T[:3, :3].T
        t, _, _ = self._cast(T[:3, 3], d, max_range_m, agents)
        z = t / norm  # the ray through a pixel at unit depth has length ``norm``
        z = np.where(np.isfinite(z) & (t <= max_range_m), z, np.nan)
        if noise_std_at_1m_m > 0:
            z = z + self._rng.normal(0.0, 1.0, z.shape) * noise_std_at_1m_m * z * z
        return z.reshape(height, width).astype(np.float32)

    def _ground_hits(self, o: np.ndarray, d: np.ndarray, max_range_m: float) -> np.ndarray:
        n = d.shape[0]
        hd = np.hypot(d[:, 0], d[:, 1])
        r = np.geomspace(0.2, max_range_m, 48)  # horizontal distance samples
        t = r[None, :] / np.maximum(hd, 1e-6)[:, None]
        x = o[0] + t * d[:, 0:1]
        y = o[1] + t * d[:, 1:2]
        z = o[2] + t * d[:, 2:3]
        below = z < self.height(x, y)
        first = np.argmax(below, axis=1)
        hit = below[np.arange(n), first] & (first > 0)
        lo = np.where(hit, t[np.arange(n), np.maximum(first - 1, 0)], 0.0)
        hi = np.where(hit, t[np.arange(n), first], 0.0)
        for _ in range(10):
            mid = 0.5 * (lo + hi)
            pm = o + d * mid[:, None]
            b = pm[:, 2] < self.height(pm[:, 0], pm[:, 1])
            hi = np.where(b, mid, hi)
            lo = np.where(b, lo, mid)
        return np.where(hit, hi, np.inf)


def _cylinder_hit(
    o: np.ndarray, d: np.ndarray, cx: float, cy: float, r: float, h: float
) -> np.ndarray:
    """Ray parameter of the first hit on a vertical cylinder standing on z = 0 (inf if none)."""
    ox, oy = o[0] - cx, o[1] - cy
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (ox * d[:, 0] + oy * d[:, 1])
    c = ox * ox + oy * oy - r * r
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    z = o[2] + t * d[:, 2]
    ok = (disc >= 0) & (t > 0) & (z >= 0) & (z <= h)
    return np.where(ok, t, np.inf)


def street_semantics(
    points: np.ndarray,
    classes: np.ndarray,
    sensor_xy: np.ndarray,
    heading_rad: float,
    street: SyntheticStreet,
    fov_rad: float = np.deg2rad(100.0),
    flip_prob: float = 0.0,
    crossing_as_curb: bool = False,
    missed_curb_x_m: tuple[float, float] | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Simulated camera semantics per point: free-space probability and a curb label.

    Only points inside a forward camera field of view get values (NaN / False elsewhere).
    Noise models a real segmenter: ``flip_prob`` random per-point label flips,
    ``crossing_as_curb`` (the lowered kerb looks like a curb to the network, every frame), and
    ``missed_curb_x_m`` a stretch of curb it consistently calls sidewalk.
    """
    rng = np.random.default_rng(seed)
    rel = points[:, :2] - np.asarray(sensor_xy)[:2]
    ang = np.arctan2(rel[:, 1], rel[:, 0]) - heading_rad
    ang = (ang + np.pi) % (2 * np.pi) - np.pi
    seen = np.abs(ang) <= fov_rad / 2
    lab = classes.copy()
    if crossing_as_curb:
        x, y = points[:, 0], points[:, 1]
        depth = street._crossing_depth(x)
        band = ((y >= 0) & (y < street.curb_width_m)) | (
            (y < street.road_y0_m) & (y >= street.road_y0_m - street.curb_width_m)
        )
        lab = np.where((lab == 4) & band & (depth >= 1.0), 3, lab)
    if missed_curb_x_m is not None:
        x = points[:, 0]
        miss = (lab == 3) & (x >= missed_curb_x_m[0]) & (x <= missed_curb_x_m[1])
        lab = np.where(miss, 2, lab)
    if flip_prob > 0:
        flip = rng.random(lab.shape) < flip_prob
        lab = np.where(flip & (lab == 3), 2, np.where(flip & (lab == 2), 3, lab))
    free = np.isin(lab, STREET_FREE_IDS)
    p = np.where(free, 0.9, 0.1) + rng.normal(0, 0.05, lab.shape)
    p = np.clip(p, 0.01, 0.99)
    p = np.where(seen, p, np.nan).astype(np.float32)
    curb = seen & np.isin(lab, STREET_CURB_IDS)
    return p, curb


# ---------------------------------------------------------------------------- simulator
# Classes that perception would detect as objects: the default vocabulary's kinds less structure
# (buildings, windows) and people, which the map does not hold as objects.
SIM_OBJECT_CLASSES = tuple(k for k in OBJECT_KINDS if k not in ("building", "window", "person"))


class SimEvalConfig(Section):
    """One ground-truth run of the mapper inside the simulator core."""

    scenario: str = "narrow_sidewalks"
    duration_s: float = Field(40.0, gt=0)
    camera_rate_hz: float = Field(2.0, gt=0)
    camera_width_px: int = Field(160, ge=16)
    camera_height_px: int = Field(120, ge=12)
    min_mask_px: int = Field(12, ge=1)
    agent_range_m: float = Field(8.0, gt=0)
    # The tracks' error by the walkers' true distance from the robot (``agents_by_range``).
    agent_range_bins_m: tuple[tuple[float, float], ...] = ((0.0, 1.2), (1.2, 2.5), (2.5, 8.0))
    # The walkers within this of the robot are also scored on their own (``agents_near``):
    # those the safety layer stops for when the map holds them as obstacles.
    agent_near_m: float = Field(1.5, gt=0)
    # The robot stands at its start instead of driving the route: a crowd round a robot that
    # waits (corridor_crowd's jam), where the floor under the walkers is never seen free.
    robot_still: bool = False
    gt_ray_height_m: float = Field(1.0, gt=0)
    crowd_count: int | None = Field(None, ge=0, le=60)
    # Where the per-frame semantics come from. "student": the shipped trimmed student (ONNX,
    # onnxruntime) run on the rendered RGB frame, its free-space probability projected onto the
    # points, exactly what /perception/free_space carries (no curb labels). "ground_truth": the
    # simulator's semantic image (free = FREE_SPACE_IDS, curb = CURB_ID), an upper bound.
    semantics: Literal["student", "ground_truth"] = "student"
    student_onnx: str = str(MODELS_DIR / "student_trimmed.onnx")
    student_work_width_px: int | None = Field(160, ge=16)
    # With student semantics, also feed a second pipeline the ground-truth semantic images of the
    # same frames (same points, same poses): its rows are the upper-bound reference.
    ground_truth_reference: bool = False
    # Also compute the fused local layers after every scan, as the node does, and time both.
    time_layers: bool = True
    mapper: MapperConfig = MapperConfig()


def world_class_grid(
    world: Any,
    origin_xy_m: np.ndarray,
    shape: tuple[int, int],
    resolution_m: float,
    ray_height_m: float = 1.0,
    where: np.ndarray | None = None,
) -> np.ndarray:
    """Ground-truth class id per cell centre, rasterised from the world geometry.

    A static copy of the world (no robot, no pedestrians) is compiled and one vertical ray per
    cell centre is cast down from ``ray_height_m`` (above road level): the first surface below
    it gives the class, so a curb strip is ``curb``, a building or post footprint its own class
    (a ray starting inside a box passes through it in MuJoCo, so a cell centre at the ray height
    inside a box geom takes that box's class), and canopies or lamp heads above the
    robot do not hide the ground, as for the mapper, which drops points far above the robot.
    Only cells where ``where`` is True are cast (the rest, and cells with no hit, are 0).
    """
    import mujoco

    model = mujoco.MjModel.from_xml_string(
        f"<mujoco><asset>{world.asset_xml}</asset><worldbody>{world.body_xml}</worldbody></mujoco>"
    )
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    lut = np.zeros(model.ngeom, np.int64)
    for g in range(model.ngeom):
        info = world.geoms.get(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "")
        if info is not None:
            lut[g] = info.class_id
    out = np.zeros(shape, np.int64)
    cells = np.argwhere(np.ones(shape, bool) if where is None else where)
    down = np.array([0.0, 0.0, -1.0])
    gid = np.zeros(1, np.int32)
    pnt = np.zeros(3)
    pnt[2] = ray_height_m
    ox, oy = float(origin_xy_m[0]), float(origin_xy_m[1])
    for iy, ix in cells:
        pnt[0] = ox + resolution_m * (ix + 0.5)
        pnt[1] = oy + resolution_m * (iy + 0.5)
        if mujoco.mj_ray(model, data, pnt, down, None, 1, -1, gid) >= 0 and gid[0] >= 0:
            out[iy, ix] = lut[gid[0]]
    # Ray origins inside a box (walls, buildings, tall posts that span the ray height).
    if cells.size:
        xyz = np.c_[
            ox + resolution_m * (cells[:, 1] + 0.5),
            oy + resolution_m * (cells[:, 0] + 0.5),
            np.full(len(cells), float(ray_height_m)),
        ]
        for g in np.flatnonzero((model.geom_type == mujoco.mjtGeom.mjGEOM_BOX) & (lut > 0)):
            R = data.geom_xmat[g].reshape(3, 3)
            local = (xyz - data.geom_xpos[g]) @ R
            inside = np.all(np.abs(local) <= model.geom_size[g], axis=1)
            if inside.any():
                out[cells[inside, 0], cells[inside, 1]] = lut[g]
    return out


def _sim_detections(frame: Any, world: Any, min_px: int, cls_ids: dict[int, str]) -> tuple:
    """Detections from the ground-truth instance image: one per visible object instance."""
    inst = frame.instance
    dets, seen = [], set()
    if inst is None:
        return dets, seen
    ids, counts = np.unique(inst[inst > 0], return_counts=True)
    for iid, n in zip(ids.tolist(), counts.tolist(), strict=True):
        info = world.instances.get(int(iid))
        if info is None or info.class_id not in cls_ids or n < min_px:
            continue
        label = cls_ids[info.class_id]
        dets.append(Detection2D(inst == iid, label, 0.9, label_embedding(label)))
        seen.add(int(iid))
    return dets, seen


def _load_student(cfg: SimEvalConfig) -> Any:
    """The shipped student through perception's loader (``perception.export.OnnxStudent``)."""
    import sys

    if "mujoco" in sys.modules and "torch._dynamo" not in sys.modules:
        raise RuntimeError(
            "import perception.export before MuJoCo (stack.drivers.sim): torch imported after "
            "MuJoCo's OSMesa renderer crashes the process"
        )
    from perception.export import OnnxRunnerConfig, OnnxStudent

    return OnnxStudent(
        OnnxRunnerConfig(
            model_path=cfg.student_onnx, intra_op_threads=1, work_width_px=cfg.student_work_width_px
        )
    )


def run_sim_evaluation(
    cfg: SimEvalConfig | None = None, progress: Callable[[int, int], None] | None = None
) -> dict:
    """Run the mapper on simulator ground truth along a scenario's route and score it.

    The simulator core steps in-process along the scenario's scripted route (or, with
    ``robot_still``, with the robot standing at its start) for ``duration_s`` of sim time (the
    camera at ``camera_rate_hz`` and a low resolution: rendering is the slow part). The mapper
    pipeline (``planning.mapper_node.MapperPipeline``, the code the mapper process runs) gets
    the ground-truth poses, each LiDAR frame deskewed with them, the per-frame semantics of
    ``cfg.semantics`` (by default the trimmed student's free-space probability on the rendered
    frame, what the perception process publishes) and one detection per visible object instance
    (its ground-truth mask, labelled by class name). Three grids are scored against
    ``world_class_grid`` over the cells every mode observed: geometry only, semantics only and
    fused. With ``ground_truth_reference`` a second pipeline gets the ground-truth semantic
    images of the same frames; its scores are returned under ``grid_gt_semantics`` (an upper
    bound: perfect semantics). Agents are scored against the crowd's ground truth within
    ``agent_range_m`` of the robot, and (``agents_near``) within ``agent_near_m``, and their
    error by distance from the robot (``agents_by_range``: ``range_errors``); objects
    against the instances that were detected at least once. ``progress(tick, ticks)`` is called
    per control tick.
    """
    cfg = cfg or SimEvalConfig()
    # The student first: its module imports torch, which must come before MuJoCo's OSMesa
    # renderer is loaded (the other order crashes the process inside triton's import).
    student = _load_student(cfg) if cfg.semantics == "student" else None

    from planning.mapper_node import MapperPipeline
    from planning.projection import CameraModel, invert_se3
    from stack.drivers.sim.classes import CURB_ID, FREE_SPACE_IDS, class_id
    from stack.drivers.sim.config import load_robot, load_scenario
    from stack.drivers.sim.simulator import Simulator

    scenario = load_scenario(cfg.scenario)
    if cfg.crowd_count is not None:
        scenario = scenario.model_copy(
            update={"crowd": scenario.crowd.model_copy(update={"count": cfg.crowd_count})}
        )
    robot = load_robot()
    cam = robot.camera.model_copy(
        update={
            "rate_hz": cfg.camera_rate_hz,
            "width_px": cfg.camera_width_px,
            "height_px": cfg.camera_height_px,
            "ground_truth": True,
            "enabled": True,
        }
    )
    robot = robot.model_copy(update={"camera": cam})
    sim = Simulator(scenario, robot)
    mc = cfg.mapper.model_copy(
        update={"semantic_max_age_s": max(cfg.mapper.semantic_max_age_s, 1.0 / cfg.camera_rate_hz)}
    )
    pipe = MapperPipeline(mc)
    # The upper-bound reference: the same inputs with ground-truth semantics (no agents or
    # objects of its own: those do not depend on the free-space source).
    ref_pipe = None
    if student is not None and cfg.ground_truth_reference:
        ref_pipe = MapperPipeline(mc.model_copy(update={"track_agents": False}))
    pipes = [p for p in (pipe, ref_pipe) if p is not None]
    tfs = {t.child: t for t in sim.tf_static()}

    def se3(xyz: Sequence[float], q_wxyz: Sequence[float]) -> np.ndarray:
        from stack.drivers.sim.simulator import quat_to_mat

        T = np.eye(4)
        T[:3, :3] = quat_to_mat(np.asarray(q_wxyz, float))
        T[:3, 3] = xyz
        return T

    T_base_lidar = se3(tfs["lidar"].xyz_m, tfs["lidar"].quat_wxyz)
    T_base_cam = se3(tfs["camera_optical"].xyz_m, tfs["camera_optical"].quat_wxyz)
    info = sim.camera_info()
    camera = CameraModel.from_camera_info(
        np.asarray(info.K), info.width, info.height, invert_se3(T_base_cam)
    )
    od = sim.odom()
    for p in pipes:
        p.set_camera(camera)
        p.add_pose(od.stamp_ns, se3(od.position_m, od.quat_wxyz))
    cls_ids = {class_id(n): n for n in SIM_OBJECT_CLASSES}
    seen_instances: set[int] = set()
    est_frames: list[TrackFrame] = []
    gt_frames: list[TrackFrame] = []
    near_frames: list[TrackFrame] = []
    robot_at: dict[int, np.ndarray] = {}  # the robot's true position at each scored stamp
    update_ms: list[float] = []
    full_ms: list[float] = []
    full_cpu_ms: list[float] = []
    labelled = total = 0
    free_iou_num = free_iou_den = 0
    ticks = round(cfg.duration_s * 1e9 / sim.control_ns)
    for k in range(ticks):
        tick = sim.step((0.0, 0.0) if cfg.robot_still else sim.route_command())
        od = tick.odom
        T_od = se3(od.position_m, od.quat_wxyz)
        for p in pipes:
            p.add_pose(od.stamp_ns, T_od)
        for cf in tick.camera:
            gt_free, gt_curb = free_space_from_semantic(cf.semantic, FREE_SPACE_IDS, CURB_ID)
            if student is not None:
                free, _ = student.run(cf.rgb)
                pipe.add_free_space(cf.stamp_ns, free)
                pred, truth = free >= 0.5, gt_free > 0.5
                free_iou_num += int((pred & truth).sum())
                free_iou_den += int((pred | truth).sum())
                if ref_pipe is not None:
                    ref_pipe.add_free_space(cf.stamp_ns, gt_free, gt_curb)
            else:
                pipe.add_free_space(cf.stamp_ns, gt_free, gt_curb)
            dets, seen = _sim_detections(cf, sim.world, cfg.min_mask_px, cls_ids)
            pipe.add_detections(cf.stamp_ns, dets)
            seen_instances |= seen
        for lf in tick.lidar:
            pts = pipe.register(lf.xyz, lf.time_offset_s, lf.stamp_ns, T_base_lidar)
            if pts is None:
                continue
            c0, t0 = time.thread_time(), time.perf_counter()
            rep = pipe.process_scan(lf.stamp_ns, pts)
            if cfg.time_layers:  # what the node does per scan: integrate, then the layers
                pipe.layers("fused")
                full_ms.append((time.perf_counter() - t0) * 1e3)
                full_cpu_ms.append((time.thread_time() - c0) * 1e3)
            if ref_pipe is not None:
                # The same static / dynamic split as the main pipeline (its agents).
                ref_pipe.process_scan(
                    lf.stamp_ns, pts, dynamic_mask=pipe.last_dynamic_mask, cleared=pipe.last_cleared
                )
            update_ms.append(rep.update_ms)
            labelled += rep.points_labelled
            total += len(pts)
        if tick.lidar and tick.agents is not None:
            a = tick.agents
            dist = np.linalg.norm(a.xy_m - od.position_m[:2], axis=1)
            in_range, near = dist <= cfg.agent_range_m, dist <= cfg.agent_near_m
            gt_frames.append(TrackFrame(tick.stamp_ns, a.ids[in_range], a.xy_m[in_range]))
            near_frames.append(TrackFrame(tick.stamp_ns, a.ids[near], a.xy_m[near]))
            robot_at[tick.stamp_ns] = np.asarray(od.position_m[:2], dtype=np.float64).copy()
            ags = pipe.last_agents
            pos = np.array(
                [x.position_m + x.velocity_mps * (tick.stamp_ns - x.stamp_ns) * 1e-9 for x in ags]
            ).reshape(-1, 2)
            keep = np.linalg.norm(pos - od.position_m[:2], axis=1) <= cfg.agent_range_m + 1.0
            ids = np.array([x.id for x in ags], np.int64)
            est_frames.append(TrackFrame(tick.stamp_ns, ids[keep], pos[keep]))
        if progress is not None:
            progress(k + 1, ticks)
    sim.close()

    modes = ("geometry", "semantics", "fused")
    layers = {m: pipe.grid.global_layers(m) for m in modes}
    ref = layers["fused"]
    observed = np.isfinite(ref.cost)
    gt = world_class_grid(
        sim.world, ref.origin_xy_m, ref.shape, ref.resolution_m, cfg.gt_ray_height_m, observed
    )
    gt_objects = [
        GroundTruthObject(sim.world.instances[i].class_name, sim.world.instances[i].position_m)
        for i in sorted(seen_instances)
    ]
    ids_kw = dict(curb_class_ids=(CURB_ID,), traversable_class_ids=tuple(sorted(FREE_SPACE_IDS)))
    result = evaluate_against_ground_truth(
        layers,
        gt,
        ref.origin_xy_m,
        ref.resolution_m,
        agent_estimates=est_frames,
        agent_truth=gt_frames,
        objects=pipe.object_instances(),
        gt_objects=gt_objects,
        **ids_kw,
    )
    # the same tracks against the walkers near the robot only (their misses; the false
    # positives counted there are tracks farther off)
    result["agents_near"] = evaluate_against_ground_truth(
        agent_estimates=est_frames, agent_truth=near_frames
    )["agents"]
    result["agents_by_range"] = range_errors(
        est_frames, gt_frames, robot_at, cfg.agent_range_bins_m
    )
    if ref_pipe is not None:
        ref_layers = {m: ref_pipe.grid.global_layers(m) for m in modes}
        # Score the reference over the same cells as the main run (same grid when it covers
        # the same tiles, which it does: the same points went into both).
        r0 = ref_layers["fused"]
        if r0.shape == ref.shape and np.allclose(r0.origin_xy_m, ref.origin_xy_m):
            out = evaluate_against_ground_truth(
                ref_layers, gt, ref.origin_xy_m, ref.resolution_m, **ids_kw
            )
            result["grid_gt_semantics"] = out["grid"]
    result["run"] = {
        "scenario": cfg.scenario,
        "world": scenario.world,
        "semantics": cfg.semantics,
        "student_onnx": cfg.student_onnx if student is not None else None,
        "student_free_iou": free_iou_num / free_iou_den if free_iou_den else float("nan"),
        "sim_s": ticks * sim.control_ns * 1e-9,
        "scans": len(update_ms),
        "update_ms_p50": float(np.median(update_ms)) if update_ms else float("nan"),
        "update_incl_layers_ms_p50": float(np.median(full_ms)) if full_ms else float("nan"),
        "update_incl_layers_ms_p99": (
            float(np.percentile(full_ms, 99)) if full_ms else float("nan")
        ),
        "update_incl_layers_cpu_ms_p50": (
            float(np.median(full_cpu_ms)) if full_cpu_ms else float("nan")
        ),
        "points_labelled_fraction": labelled / total if total else 0.0,
        "objects_fused": len(pipe.objects.instances),
        "gt_objects_seen": len(gt_objects),
        "crowd": int(sim.crowd.n),
        "gt_grid": f"vertical rays over the static world from {cfg.gt_ray_height_m:.1f} m",
    }
    return result
