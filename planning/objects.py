"""Open-vocabulary object map: per-frame 2-D detections fused into 3-D instances.

Perception publishes, per camera frame, detections with a mask, a label, a score and an
embedding. Each is lifted to 3-D through the LiDAR points that project into its mask (projection
from ``planning.projection``): masks bleed onto the background, so only points within a depth
band around the nearest dense depth mode are kept, and the instance is their median with a
10-90 percentile extent. Lifted detections are associated to existing instances by a gated
Hungarian assignment whose cost mixes 3-D distance, embedding cosine similarity and label
agreement. Matched instances average position (weighted), extent and embedding over views;
an observation count and the last-seen stamp are kept. Instances that end up describing the
same object (close and similar) are merged.

An instance also counts its views: the detection frames in which it was detected, or in which
its box lay in the image, within ``view_range_m``, and the LiDAR returns inside the box showed
nothing nearer in front of it (``objects_in_view``). Hits over views tell an object that is
often hidden from a flicker that is often in plain sight: in a corridor crowd a door 9.5 m
down the wall is behind walkers on most frames and detected on most of the rest, while a patch
of bare wall read as a door a few times is in view on nearly every frame.

The map holds places, and places stay put. A pedestrian the perception mislabels ("door",
"sign": in a dense corridor crowd it does so for several people a frame) is dropped once the
mapper has marked his returns dynamic (``walker_point_share``); before that, it is lifted
onto his own points, and its detections move with him. Each instance keeps a least-squares
fit of its detections' positions over their stamps; one whose fitted speed exceeds
``max_static_speed_mps`` over at least ``min_motion_window_s`` is moving: it leaves
``ObjectMap.instances`` (what the mapper publishes, what a goal can name) for
``ObjectMap.moving``, where it follows its latest detection so that the same walker keeps
being absorbed instead of respawning as a new object.
"""

from __future__ import annotations

import itertools
import logging
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pydantic import Field
from scipy.optimize import linear_sum_assignment

from perception.colour import split_colour
from perception.vocabulary import FREE_STANDING_KINDS
from planning.projection import (
    CameraModel,
    Projection,
    ProjectionConfig,
    invert_se3,
    project_points,
)
from stack.config import Section

__all__ = [
    "Detection2D",
    "Detection3D",
    "ObjectFusionConfig",
    "ObjectInstance",
    "ObjectMap",
    "label_embedding",
    "lift_detections",
    "objects_in_view",
    "side_continuation",
]

log = logging.getLogger(__name__)


class ObjectFusionConfig(Section):
    """Lifting, association and merging thresholds."""

    min_points: int = Field(3, ge=1)
    #: A detection whose supporting points span less than this in height (10-90 percentile) is
    #: a patch of ground, not an object: on the street a 3.4 m wide, 7 cm high stretch of road
    #: 27 m away read as "bench" became the only bench of the map. Every object kind stands
    #: up from the ground (a bench seen only at its seat still spans 0.25 m).
    min_height_m: float = Field(0.15, ge=0)
    #: Flat groups (the ground a mask bleeds onto in front of its object) passed over, nearest
    #: first, before the object's own points; 0: a flat nearest group drops the detection.
    max_flat_groups: int = Field(2, ge=0)
    depth_band_m: float = Field(1.0, gt=0)
    min_score: float = Field(0.2, ge=0, le=1)
    #: A detection whose mask holds at least this share of returns from walkers (the mapper's
    #: dynamic points) shows a walker, whatever its label: it is dropped. Lifted onto the
    #: static points alone, a walker read as "green door" became a door on the wall behind
    #: him (corridor_crowd). Only walkers' returns ``walker_front_margin_m`` nearer than the
    #: static object behind them count: the tracker also marks the wall beside a walker.
    #: None: walkers' returns are only left out of the lift.
    walker_point_share: float | None = Field(0.5, gt=0, le=1)
    walker_front_margin_m: float = Field(0.3, ge=0)
    #: Things that stand apart from what is behind them (``free_standing_labels``): the
    #: returns just beside their mask, at their height, lie on something else. A mask with
    #: one of those labels is a patch of a wall, and is dropped, when one upright plane holds
    #: its points and at least this share of the returns beside it (``side_continuation``):
    #: the wall beside narrow_walks' white door, read as "tree" from 1-4 m. Doors and windows
    #: sit in walls and are never tested. None: no test.
    surface_patch_share: float | None = Field(0.7, gt=0, le=1)
    #: On the plane: within this of it (the LiDAR's range noise is 2 cm); beside the object:
    #: within ``surface_reach_m`` of it along the plane.
    surface_continuation_m: float = Field(0.06, gt=0)
    surface_reach_m: float = Field(1.0, gt=0)
    #: The band beside the mask: this share of the mask's width, at least ``side_band_px``.
    side_band_share: float = Field(0.25, gt=0)
    side_band_px: int = Field(8, ge=1)
    free_standing_labels: tuple[str, ...] = FREE_STANDING_KINDS
    gate_distance_m: float = Field(1.5, gt=0)
    min_similarity: float = Field(0.6, ge=-1, le=1)
    distance_weight: float = Field(1.0, ge=0)
    similarity_weight: float = Field(1.0, ge=0)
    label_mismatch_cost: float = Field(0.5, ge=0)
    merge_distance_m: float = Field(0.8, gt=0)
    merge_similarity: float = Field(0.8, ge=-1, le=1)
    #: An instance whose centre lies this close (in xy, with overlapping heights) to a better
    #: seen instance labelled with one of ``transient_labels`` is that passer-by seen under
    #: another label, whatever the embeddings: merged into it. A pedestrian standing in front
    #: of the robot is "person" on most frames and "sign" or "door" on some; without this the
    #: few "sign" frames made a confirmed sign of it. Two places at one spot (a lamp post whose
    #: base reads as a bollard) are not merged: both labels stay nameable.
    same_place_m: float = Field(0.5, ge=0)
    transient_labels: tuple[str, ...] = ("person",)
    max_extent_m: float = Field(10.0, gt=0)
    #: Fitted speed of an instance's detections above which it is a moving thing, not a place
    #: (pedestrians walk at 0.7-1.4 m/s; a static object's lifted position drifts by well
    #: under 0.1 m/s as the robot sees other sides of it).
    max_static_speed_mps: float = Field(0.35, gt=0)
    #: The speed is judged only once an instance's detections span at least this long.
    min_motion_window_s: float = Field(1.0, gt=0)
    #: Moving instances not seen for this long are forgotten.
    moving_forget_s: float = Field(5.0, gt=0)
    #: An instance's views are counted out to this range (its box's nearest corner), and
    #: only while its box covers this much of the image: a thing too small to be detected
    #: (the perception keeps masks of 150 px and more) is not missed.
    view_range_m: float = Field(15.0, gt=0)
    view_min_area_px: float = Field(600.0, ge=0)
    #: The fewest LiDAR returns inside an instance's box (in the image) for a frame to count
    #: as a view or as hidden; with fewer, the frame says nothing about it.
    view_min_points: int = Field(3, ge=1)
    #: A return inside the box this much nearer than the box's nearest corner is in front of
    #: the object; with more than half of them in front, the object is hidden.
    view_occluder_margin_m: float = Field(0.5, gt=0)


@dataclass
class ObjectInstance:
    """A fused 3-D object (map frame), as published on /map/objects."""

    id: int
    label: str
    score: float
    position_m: np.ndarray  # (3,)
    extent_m: np.ndarray  # (3,) full size along x, y, z
    embedding: np.ndarray  # (D,) L2-normalised mean over views
    n_observations: int
    last_seen_ns: int
    #: detection frames in which it was in view, detected or not (see ``objects_in_view``);
    #: 0 where unknown
    n_views: int = 0
    label_scores: dict[str, float] = field(default_factory=dict, repr=False)
    _emb_sum: np.ndarray | None = field(default=None, repr=False)
    _weight: float = field(default=0.0, repr=False)
    #: sums of the detections' (t, x, y) for the motion fit: n, St, Stt, Sp (2,), Stp (2,)
    _motion: np.ndarray = field(default_factory=lambda: np.zeros(7), repr=False)
    first_seen_ns: int = field(default=0, repr=False)

    def speed_mps(self) -> float:
        """Least-squares speed of the detections' xy over their stamps (0 if too few)."""
        n, st, stt = self._motion[:3]
        var_t = stt - st * st / n if n >= 2 else 0.0
        if var_t <= 1e-12:
            return 0.0
        slope = (self._motion[5:7] - st * self._motion[3:5] / n) / var_t
        return float(np.hypot(slope[0], slope[1]))

    def _observe(self, xy: np.ndarray, stamp_ns: int) -> None:
        t = (stamp_ns - self.first_seen_ns) * 1e-9
        self._motion += np.array([1.0, t, t * t, xy[0], xy[1], t * xy[0], t * xy[1]])


@dataclass(frozen=True)
class Detection2D:
    """One open-vocabulary detection in an image: (H, W) bool mask, label, score, embedding."""

    mask: np.ndarray
    label: str
    score: float
    embedding: np.ndarray


@dataclass(frozen=True)
class Detection3D:
    """A detection lifted to 3-D (map frame)."""

    label: str
    score: float
    embedding: np.ndarray
    position_m: np.ndarray
    extent_m: np.ndarray
    n_points: int


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float32)
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


def label_embedding(label: str, dim: int = 32) -> np.ndarray:
    """A deterministic unit vector per label, for detections that come without an embedding.

    Association and merging then fall back to label agreement (equal labels have similarity 1,
    different labels about 0), instead of never associating an empty embedding.
    """
    seed = zlib.crc32(label.strip().lower().encode("utf-8"))
    return _unit(np.random.default_rng(seed).standard_normal(dim).astype(np.float32))


def lift_detections(
    detections: list[Detection2D],
    points_map: np.ndarray,
    projection: Projection,
    cfg: ObjectFusionConfig | None = None,
    dynamic: np.ndarray | None = None,
) -> list[Detection3D]:
    """Lift 2-D masks to 3-D with the projected LiDAR points that fall inside each mask.

    ``projection`` is that of ``points_map`` into the detection image (same size as the masks).
    ``dynamic`` (N,) bool marks the points on walkers: they never hold an object up, and a
    mask mostly on them shows a walker (``walker_point_share``). Project the walkers too, with
    the occlusion test on, so that what they hide does not count as seen through them.
    Detections with too few supporting points are dropped (and logged at debug level).
    """
    cfg = cfg or ObjectFusionConfig()
    out: list[Detection3D] = []
    if not detections:
        return out
    valid = np.flatnonzero(projection.valid)
    if valid.size == 0:
        return out
    rows, cols = projection.pixels
    depth = projection.depth_m[valid]
    pts_valid = points_map[valid]  # the projected points, once for every detection
    on_walker = None if dynamic is None else np.asarray(dynamic, bool)[valid]
    for det in detections:
        if det.score < cfg.min_score:
            continue
        h, w = det.mask.shape
        r = np.clip(rows, 0, h - 1)
        c = np.clip(cols, 0, w - 1)
        inside = det.mask[r, c]
        walker = None
        if on_walker is not None:
            walker = inside & on_walker
            inside &= ~on_walker
        n_in = int(np.count_nonzero(inside))
        d_in, p_in = depth[inside], pts_valid[inside]
        fg = _foreground(d_in, p_in, cfg) if n_in >= cfg.min_points else None
        if walker is not None and cfg.walker_point_share is not None and np.any(walker):
            # walkers standing in front of what the mask would lift to; with nothing behind
            # them, every walker return. Returns round a walker at the wall (the tracker's
            # capture radius marks them too) are not in front of it.
            if fg is None:
                n_front = int(np.count_nonzero(walker))
            else:
                front = float(np.median(d_in[fg])) - cfg.walker_front_margin_m
                n_front = int(np.count_nonzero(depth[walker] < front))
            if n_front >= max(cfg.min_points, cfg.walker_point_share * (n_front + n_in)):
                n_all = n_front + n_in
                log.debug("detection %s: %d of %d points on walkers", det.label, n_front, n_all)
                continue
        if n_in < cfg.min_points:
            log.debug("detection %s: %d points", det.label, n_in)
            continue
        if fg is None:
            log.debug("detection %s: only flat ground in its mask", det.label)
            continue
        pts = p_in[fg]
        if cfg.surface_patch_share is not None and (
            split_colour(det.label)[1] in cfg.free_standing_labels
        ):
            obj = np.flatnonzero(inside)[fg]
            n_side, n_on = side_continuation(det.mask, r, c, inside, obj, pts_valid, on_walker, cfg)
            if n_side >= 2 * cfg.min_points and n_on >= cfg.surface_patch_share * n_side:
                log.debug(
                    "detection %s: %d of %d side returns on its wall", det.label, n_on, n_side
                )
                continue
        pos = np.median(pts, axis=0)
        ext = np.percentile(pts, 90, axis=0) - np.percentile(pts, 10, axis=0)
        ext = np.clip(ext, 0.05, cfg.max_extent_m)
        out.append(
            Detection3D(det.label, float(det.score), _unit(det.embedding), pos, ext, len(pts))
        )
    return out


def side_continuation(
    mask: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    inside: np.ndarray,
    obj: np.ndarray,
    points: np.ndarray,
    on_walker: np.ndarray | None,
    cfg: ObjectFusionConfig,
) -> tuple[int, int]:
    """(returns beside a mask, those of them continuing its object's surface).

    ``rows``/``cols`` (N,) are the pixels of the projected ``points`` (N, 3), ``inside`` (N,)
    whether each falls in ``mask``, and ``obj`` the indices of the mask's foreground. The
    side bands run left and right of the mask's columns (``side_band_share`` of its width, at
    least ``side_band_px``), over the rows of its foreground; of the returns there (outside the
    mask, off walkers) only those at the object's height count (its 25-90 percentile: the
    ground beside a bench's foot is no side). One upright plane is fitted to the object's
    points and those returns together (a wall, when the mask is a patch of it). A return
    continues the object's surface within ``surface_continuation_m`` of that plane and
    ``surface_reach_m`` of the object along it, and only while 80 % of the object's own
    points lie on the plane too (a post in front of a wall is off the wall's plane). A
    slanted plane is no wall: (n, 0).
    """
    cols_in = np.flatnonzero(mask.any(axis=0))
    if not len(obj) or not cols_in.size:
        return 0, 0
    object_points = points[obj]
    x0, x1 = int(cols_in[0]), int(cols_in[-1])
    pad = max(cfg.side_band_px, round(cfg.side_band_share * (x1 - x0 + 1)))
    y0, y1 = int(np.min(rows[obj])), int(np.max(rows[obj]))
    z_lo, z_hi = np.percentile(object_points[:, 2], [25, 90])
    side = (
        ~inside
        & (rows >= y0)
        & (rows <= y1)
        & (((cols >= x0 - pad) & (cols < x0)) | ((cols > x1) & (cols <= x1 + pad)))
        & (points[:, 2] >= z_lo)
        & (points[:, 2] <= z_hi)
    )
    if on_walker is not None:
        side &= ~on_walker
    sp = points[side]
    if len(sp) + len(obj) < 3:
        return len(sp), 0
    both = np.vstack([object_points, sp])
    centre = both.mean(axis=0)
    normal = np.linalg.svd(both - centre, full_matrices=False)[2][2]
    if abs(normal[2]) > 0.3:
        return len(sp), 0
    tol = cfg.surface_continuation_m
    on_obj = np.abs((object_points - centre) @ normal) <= tol
    if np.mean(on_obj) < 0.8:
        return len(sp), 0
    # along the wall: the side returns must adjoin the object (a post's points lie on every
    # plane through it, some of which meet the background far beside it)
    along = np.array([-normal[1], normal[0], 0.0]) / max(float(np.hypot(*normal[:2])), 1e-9)
    u_obj, u_side = (object_points - centre) @ along, (sp - centre) @ along
    gap = np.maximum(np.maximum(u_obj.min() - u_side, u_side - u_obj.max()), 0.0)
    on_side = (np.abs((sp - centre) @ normal) <= tol) & (gap <= cfg.surface_reach_m)
    return len(sp), int(np.count_nonzero(on_side))


def _foreground(d: np.ndarray, pts: np.ndarray, cfg: ObjectFusionConfig) -> np.ndarray | None:
    """Which of a mask's points belong to its object (indices): the nearest group that stands up.

    ``d`` (N,) are the depths of the mask's points ``pts`` (N, 3). The foreground is the
    nearest group of k points within one depth band: masks bleed onto the background behind
    the object, which may hold more points than the object. A mask also bleeds onto the ground
    in front of the object's foot, and a group whose points span less than ``min_height_m``
    (10-90 percentile) is that ground, not the object: it is set aside, with the points at its
    height behind it, and the next group is tried, up to ``max_flat_groups`` times. None when
    no group stands up (a patch of road read as a bench) or too few points are left.
    """
    left = np.arange(d.size)
    for _ in range(cfg.max_flat_groups + 1):
        if left.size < cfg.min_points:
            return None
        dl, pl = d[left], pts[left]
        ds = np.sort(dl)
        k = max(cfg.min_points, int(0.1 * ds.size))
        win = ds[k - 1 :] - ds[: ds.size - k + 1]
        dense = win <= cfg.depth_band_m
        start = int(np.argmax(dense)) if dense.any() else int(np.argmin(win))
        mode = float(np.median(ds[start : start + k]))
        keep = np.abs(dl - mode) <= cfg.depth_band_m
        if np.count_nonzero(keep) < cfg.min_points:
            return None
        z = pl[keep, 2]
        if float(np.percentile(z, 90) - np.percentile(z, 10)) >= cfg.min_height_m:
            return left[keep]
        # set aside that ground: the flat group and whatever lies at its height behind it
        # (a walkway seen over several depth bands)
        flat = keep | ((dl > mode) & (np.abs(pl[:, 2] - float(np.median(z))) < cfg.min_height_m))
        left = left[~flat]
    return None


_BOX_CORNERS = np.array(list(itertools.product((-0.5, 0.5), repeat=3)))
_NO_ZBUFFER = ProjectionConfig(occlusion_check=False)  # the view test weighs occluders itself

#: (centres (M, 3), extents (M, 3)) -> (M,) bool: which boxes a detection frame had in view
ViewTest = Callable[[np.ndarray, np.ndarray], np.ndarray]


def objects_in_view(
    centres_m: np.ndarray,
    extents_m: np.ndarray,
    points_map: np.ndarray,
    camera: CameraModel,
    T_map_base: np.ndarray,
    cfg: ObjectFusionConfig | None = None,
) -> np.ndarray:
    """Which of the boxes (map frame) a camera at ``T_map_base`` had in plain view.

    A box is in view when its centre projects into the image, its nearest corner is within
    ``view_range_m``, its image bounding box covers ``view_min_area_px``, and of the LiDAR
    returns ``points_map`` (the scan, walkers included: they hide what stands behind them)
    that project inside that bounding box at least ``view_min_points`` do so and no more than
    half lie ``view_occluder_margin_m`` or more in front of its nearest corner. A box with
    too few returns inside is not in view: that frame says nothing about it.
    """
    cfg = cfg or ObjectFusionConfig()
    c = np.asarray(centres_m, np.float64).reshape(-1, 3)
    out = np.zeros(len(c), bool)
    pts = np.asarray(points_map, np.float64).reshape(-1, 3)
    if len(c) == 0 or len(pts) == 0:
        return out
    T = camera.T_cam_base @ invert_se3(np.asarray(T_map_base, np.float64))
    w, h, K = camera.width, camera.height, camera.K
    corners = c[:, None, :] + _BOX_CORNERS[None] * np.asarray(extents_m, np.float64)[:, None]
    cc = corners @ T[:3, :3].T + T[:3, 3]  # (M, 8, 3) in the camera frame
    z = cc[..., 2]
    near = z.min(axis=1)
    cand = project_points(c, K, T, w, h, _NO_ZBUFFER).valid  # centre in front, in the image
    cand &= (near > 0.05) & (near <= cfg.view_range_m)
    if not cand.any():
        return out
    scan = project_points(pts, K, T, w, h, _NO_ZBUFFER)
    u, v = scan.uv[scan.valid].T
    depth = scan.depth_m[scan.valid]
    for i in np.flatnonzero(cand):
        zc = np.maximum(z[i], 0.05)  # corners behind the camera: the image edge bounds them
        bu = K[0, 0] * cc[i, :, 0] / zc + K[0, 2]
        bv = K[1, 1] * cc[i, :, 1] / zc + K[1, 2]
        u0, u1, v0, v1 = bu.min(), bu.max(), bv.min(), bv.max()
        area = max(0.0, min(u1, w) - max(u0, 0.0)) * max(0.0, min(v1, h) - max(v0, 0.0))
        if area < cfg.view_min_area_px:
            continue
        inside = (u >= u0) & (u <= u1) & (v >= v0) & (v <= v1)
        n = int(np.count_nonzero(inside))
        if n < cfg.view_min_points:
            continue
        ahead = np.count_nonzero(depth[inside] < near[i] - cfg.view_occluder_margin_m)
        out[i] = 2 * ahead <= n
    return out


def _shift_motion(m: np.ndarray, dt_ns: int) -> np.ndarray:
    """Motion-fit sums (see ``ObjectInstance._motion``) with their time origin moved back by
    ``dt_ns`` (t -> t + dt), so that two instances' sums can be added."""
    d = dt_ns * 1e-9
    n, st, stt, sx, sy, stx, sty = m
    return np.array(
        [n, st + n * d, stt + 2 * d * st + n * d * d, sx, sy, stx + d * sx, sty + d * sy]
    )


class ObjectMap:
    """3-D instances fused over frames."""

    def __init__(self, cfg: ObjectFusionConfig | None = None) -> None:
        self.cfg = cfg or ObjectFusionConfig()
        self.instances: list[ObjectInstance] = []
        #: instances whose detections move (see the module docstring): not published
        self.moving: list[ObjectInstance] = []
        self._next_id = 1

    def _cost(self, det: Detection3D, inst: ObjectInstance) -> float:
        c = self.cfg
        dist = float(np.linalg.norm(det.position_m - inst.position_m))
        sim = float(np.dot(det.embedding, inst.embedding))
        if dist > c.gate_distance_m or sim < c.min_similarity:
            return np.inf
        cost = c.distance_weight * dist / c.gate_distance_m
        cost += c.similarity_weight * (1.0 - sim)
        if det.label != inst.label:
            cost += c.label_mismatch_cost
        return cost

    def update(
        self, detections: list[Detection3D], stamp_ns: int, in_view: ViewTest | None = None
    ) -> list[ObjectInstance]:
        """Associate, fuse, spawn, set moving instances apart and merge; returns the current
        (static) instances.

        ``in_view`` (``objects_in_view`` for the frame's pose and scan) says which instances
        the frame had in view: they count a view, as do those it detected. Without it only the
        detected ones count one.
        """
        pool = self.instances + self.moving
        nd, ni = len(detections), len(pool)
        n_static = len(self.instances)
        seen = np.zeros(n_static, bool)
        if in_view is not None and n_static:
            seen = np.asarray(
                in_view(
                    np.array([o.position_m for o in self.instances]),
                    np.array([o.extent_m for o in self.instances]),
                ),
                bool,
            )
        matched: set[int] = set()
        if nd and ni:
            cost = np.array([[self._cost(d, o) for o in pool] for d in detections])
            big = np.where(np.isfinite(cost), cost, 1e6)
            rows, cols = linear_sum_assignment(big)
            for i, j in zip(rows, cols, strict=True):
                if big[i, j] >= 1e6:
                    continue
                self._fuse(pool[j], detections[i], stamp_ns)
                if j >= n_static:  # a moving thing is where it was last seen
                    pool[j].position_m = detections[i].position_m.astype(np.float64).copy()
                else:
                    seen[j] = True
                matched.add(i)
        for o, was_seen in zip(self.instances, seen, strict=True):
            o.n_views += int(was_seen)
        for i, d in enumerate(detections):
            if i not in matched:
                self._spawn(d, stamp_ns)
        self._set_moving_apart(stamp_ns)
        self.merge_duplicates()
        return self.instances

    def _is_moving(self, o: ObjectInstance) -> bool:
        c = self.cfg
        window_s = (o.last_seen_ns - o.first_seen_ns) * 1e-9
        return window_s >= c.min_motion_window_s and o.speed_mps() > c.max_static_speed_mps

    def _set_moving_apart(self, stamp_ns: int) -> None:
        """Move instances whose detections move to ``moving``, and back those whose fitted
        speed fell under half the limit (a static object whose lifted position once jumped, as
        when a passer-by hid part of it); forget moving ones not seen for a while."""
        still, moving = [], []
        for o in self.instances:
            if self._is_moving(o):
                log.debug("object #%d %s moves at %.2f m/s", o.id, o.label, o.speed_mps())
                moving.append(o)
            else:
                still.append(o)
        horizon = int(self.cfg.moving_forget_s * 1e9)
        for o in self.moving:
            if o.speed_mps() < 0.5 * self.cfg.max_static_speed_mps:
                still.append(o)
            elif stamp_ns - o.last_seen_ns <= horizon:
                moving.append(o)
        self.instances, self.moving = still, moving

    def _spawn(self, d: Detection3D, stamp_ns: int) -> None:
        w = d.score * np.sqrt(d.n_points)
        inst = ObjectInstance(
            id=self._next_id,
            label=d.label,
            score=d.score,
            position_m=d.position_m.astype(np.float64).copy(),
            extent_m=d.extent_m.astype(np.float64).copy(),
            embedding=d.embedding.copy(),
            n_observations=1,
            last_seen_ns=stamp_ns,
            n_views=1,
            label_scores={d.label: d.score},
            _emb_sum=d.embedding.astype(np.float64) * d.score,
            _weight=float(w),
            first_seen_ns=stamp_ns,
        )
        inst._observe(np.asarray(d.position_m, dtype=np.float64)[:2], stamp_ns)
        self.instances.append(inst)
        self._next_id += 1

    @staticmethod
    def _fuse(o: ObjectInstance, d: Detection3D, stamp_ns: int) -> None:
        w = float(d.score * np.sqrt(d.n_points))
        tot = o._weight + w
        o.position_m = (o.position_m * o._weight + d.position_m * w) / tot
        o.extent_m = (o.extent_m * o._weight + d.extent_m * w) / tot
        o._weight = tot
        o._emb_sum = (o._emb_sum if o._emb_sum is not None else 0.0) + d.embedding * d.score
        o.embedding = _unit(o._emb_sum)
        o.score = (o.score * o.n_observations + d.score) / (o.n_observations + 1)
        o.n_observations += 1
        o.last_seen_ns = max(o.last_seen_ns, stamp_ns)
        o._observe(np.asarray(d.position_m, dtype=np.float64)[:2], stamp_ns)
        o.label_scores[d.label] = o.label_scores.get(d.label, 0.0) + d.score
        o.label = max(o.label_scores.items(), key=lambda kv: kv[1])[0]

    def merge_duplicates(self) -> int:
        """Merge instance pairs that are close and similar; returns how many were merged."""
        c = self.cfg
        merged = 0
        changed = True
        while changed and len(self.instances) > 1:
            changed = False
            pos = np.array([o.position_m for o in self.instances])
            emb = np.array([o.embedding for o in self.instances])
            d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
            s = emb @ emb.T
            ext = np.array([o.extent_m for o in self.instances])
            reach = np.maximum(
                c.merge_distance_m, 0.25 * (ext[:, None, :2] + ext[None, :, :2]).max(2)
            )
            cand = (d <= reach) & (s >= c.merge_similarity)
            d_xy = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=2)
            lo, hi = pos[:, 2] - 0.5 * ext[:, 2], pos[:, 2] + 0.5 * ext[:, 2]
            z_overlap = (lo[:, None] <= hi[None, :]) & (lo[None, :] <= hi[:, None])
            transient = np.array([o.label in c.transient_labels for o in self.instances])
            n_obs = np.array([o.n_observations for o in self.instances])
            absorbs = transient[:, None] & (n_obs[:, None] >= n_obs[None, :])
            cand |= (d_xy <= c.same_place_m) & z_overlap & (absorbs | absorbs.T)
            np.fill_diagonal(cand, False)
            if not cand.any():
                break
            i, j = np.argwhere(cand)[0]
            a, b = self.instances[i], self.instances[j]
            if b.n_observations > a.n_observations:
                a, b = b, a
            tot = a._weight + b._weight
            a.position_m = (a.position_m * a._weight + b.position_m * b._weight) / tot
            a.extent_m = np.maximum(a.extent_m, b.extent_m)
            a._emb_sum = (a._emb_sum if a._emb_sum is not None else 0.0) + (
                b._emb_sum if b._emb_sum is not None else 0.0
            )
            a.embedding = _unit(a._emb_sum)
            n = a.n_observations + b.n_observations
            a.score = (a.score * a.n_observations + b.score * b.n_observations) / n
            a.n_observations = n
            # both were in view on the same frames, more or less: the views do not add up
            a.n_views = max(a.n_views, b.n_views, n)
            a.last_seen_ns = max(a.last_seen_ns, b.last_seen_ns)
            t0 = min(a.first_seen_ns, b.first_seen_ns)
            a._motion = _shift_motion(a._motion, a.first_seen_ns - t0) + _shift_motion(
                b._motion, b.first_seen_ns - t0
            )
            a.first_seen_ns = t0
            for k, v in b.label_scores.items():
                a.label_scores[k] = a.label_scores.get(k, 0.0) + v
            a.label = max(a.label_scores.items(), key=lambda kv: kv[1])[0]
            a._weight = tot
            self.instances = [o for o in self.instances if o is not b]
            merged += 1
            changed = True
        return merged
