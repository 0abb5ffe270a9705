"""Object views: ``curbside sim views --scenario S --classes C [C ...] --out DIR``.

Writes camera frames aimed at objects of the given classes, for training data on the objects
a route passes too rarely or too far away (barriers, doors). For every instance of those
classes the camera is put at random poses around it (``--per-instance``), each a random
distance away (``--range-m``), from a random bearing or, with ``--edge-on``, along the
object's long side; the camera looks at it with a random yaw error. A pose is kept when it
stands on open ground (road, sidewalk, crossing, grass), sees the object's centre unoccluded,
and the object covers at least ``--min-pixels`` of the frame. With ``--recolour`` each view
paints its object in a colour drawn from the ones the world generator gives its class (a
door any of the nine door colours), and captions it in that colour: a world holds one white
door, and a white door on a brown wall was read as building. No physics runs: the robot is
placed and the camera renders. The layout is that of ``curbside sim export``, so
``curbside perception train-teacher --data DIR`` reads it.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import stack.drivers.sim  # noqa: F401  (headless GL backend before mujoco loads)
from stack.config import ConfigError
from stack.drivers.sim.classes import GROUND_IDS, class_id
from stack.drivers.sim.config import load_robot, load_scenario
from stack.drivers.sim.world import (
    BENCH_COLORS,
    BOLLARD_COLORS,
    DOOR_COLORS,
    POLE_COLORS,
    SIGN_COLORS,
    Instance,
    palette_rgba,
)

__all__ = ["RECOLOUR_PALETTES", "ViewConfig", "main", "view_pose"]

#: the colours ``--recolour`` may give an object, by class: those the world generator uses
RECOLOUR_PALETTES: dict[str, tuple[str, ...]] = {
    "door": tuple(DOOR_COLORS),
    "bench": tuple(BENCH_COLORS),
    "sign": tuple(SIGN_COLORS),
    "bollard": tuple(BOLLARD_COLORS),
    "lamp post": tuple(POLE_COLORS),
}
#: door kinds whose colour is their material (glass is teal), never recoloured
FIXED_COLOUR_KINDS = ("glass",)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ViewConfig:
    """Where the camera may stand relative to the object it looks at."""

    range_m: tuple[float, float] = (2.0, 12.0)
    yaw_error_rad: float = 0.4
    edge_on_share: float = 0.0  # of the views taken along the object's long side
    edge_on_spread_rad: float = 0.35

    def __post_init__(self) -> None:
        lo, hi = self.range_m
        if not 0.0 < lo <= hi:
            raise ValueError(f"range_m must satisfy 0 < near <= far, got {self.range_m}")
        if not 0.0 <= self.edge_on_share <= 1.0:
            raise ValueError(f"edge_on_share must be in [0, 1], got {self.edge_on_share}")


def view_pose(
    inst: Instance, cfg: ViewConfig, rng: np.random.Generator
) -> tuple[float, float, float]:
    """A candidate camera pose (x, y, yaw) looking at ``inst``: no checks, see ``main``."""
    centre = inst.position_m[:2]
    ext = inst.extent_m[:2]
    dist = float(rng.uniform(*cfg.range_m)) + 0.5 * float(np.hypot(*ext))
    if rng.random() < cfg.edge_on_share:
        axis = 0.0 if ext[0] >= ext[1] else 0.5 * math.pi
        bearing = axis + (math.pi if rng.random() < 0.5 else 0.0)
        bearing += float(rng.normal(0.0, cfg.edge_on_spread_rad))
    else:
        bearing = float(rng.uniform(-math.pi, math.pi))
    x = float(centre[0] + dist * math.cos(bearing))
    y = float(centre[1] + dist * math.sin(bearing))
    yaw = bearing + math.pi + float(rng.uniform(-cfg.yaw_error_rad, cfg.yaw_error_rad))
    return x, y, math.atan2(math.sin(yaw), math.cos(yaw))


def _ray(sim, start: np.ndarray, vec: np.ndarray) -> tuple[float, int]:
    import mujoco

    geomid = np.array([-1], np.int32)
    dist = mujoco.mj_ray(sim.model, sim.data, start, vec, None, 1, sim.base_body_id, geomid)
    return float(dist), int(geomid[0])


def _on_open_ground(sim, x: float, y: float, top_m: float, radius_m: float = 0.35) -> bool:
    """Whether rays down from ``top_m`` at (x, y) and round it meet open ground first (a ray
    that starts inside a box passes through it, so ``top_m`` must be above every roof, or
    below a corridor's ceiling)."""
    down = np.array([0.0, 0.0, -1.0])
    for dx, dy in ((0.0, 0.0), (radius_m, 0.0), (-radius_m, 0.0), (0.0, radius_m)):
        _, g = _ray(sim, np.array([x + dx, y + dy, top_m]), down)
        if g < 0 or int(sim.geom_class[g]) not in GROUND_IDS:
            return False
    _, g = _ray(sim, np.array([x, y - radius_m, top_m]), down)
    return g >= 0 and int(sim.geom_class[g]) in GROUND_IDS


def _sees(sim, eye: np.ndarray, inst: Instance) -> bool:
    """Whether a ray from ``eye`` meets the object first, towards one of a few of its points
    (its centre, high up, the ends of its long side): a boom or a frame has no centre."""
    lo, hi = inst.lo, inst.hi
    mid = (lo + hi) / 2
    long_axis = 0 if hi[0] - lo[0] >= hi[1] - lo[1] else 1
    points = [mid, np.array([mid[0], mid[1], lo[2] + 0.85 * (hi[2] - lo[2])])]
    for end in (0.1, 0.9):
        p = mid.copy()
        p[long_axis] = lo[long_axis] + end * (hi[long_axis] - lo[long_axis])
        points.append(p)
    for p in points:
        to = p - eye
        _, g = _ray(sim, eye, to / max(float(np.linalg.norm(to)), 1e-6))
        if g >= 0 and int(sim.geom_instance[g]) == inst.id:
            return True
    return False


def main(argv: Sequence[str] | None = None) -> int:
    """Write views of every instance of the given classes in a scenario's world."""
    ap = argparse.ArgumentParser(prog="curbside sim views", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", required=True, help="scenario name or YAML path (its world)")
    ap.add_argument("--seed", type=int, default=None, help="world seed (default: the scenario's)")
    ap.add_argument("--classes", nargs="+", required=True, help="object classes to look at")
    ap.add_argument("--per-instance", type=int, default=4, help="views kept per instance")
    ap.add_argument("--max-views", type=int, default=0, help="stop after this many (0: no cap)")
    ap.add_argument("--range-m", type=float, nargs=2, default=(2.0, 12.0), metavar=("NEAR", "FAR"))
    ap.add_argument(
        "--edge-on",
        type=float,
        default=0.0,
        metavar="SHARE",
        help="share of the views taken along the object's long side (0-1)",
    )
    ap.add_argument("--min-pixels", type=int, default=700, help="least object pixels in a view")
    ap.add_argument("--tries", type=int, default=40, help="candidate poses per kept view")
    ap.add_argument(
        "--recolour",
        action="store_true",
        help="paint each view's object in a random colour of its class (doors, benches, "
        "signs, bollards, lamp posts)",
    )
    ap.add_argument("--out", required=True, type=Path, help="output folder")
    ap.add_argument("--robot", type=Path, default=None, help="robot YAML (config/robot.yaml)")
    args = ap.parse_args(argv)
    import mujoco
    from tqdm import tqdm

    from stack.drivers.sim.export import caption_frame, save_frame, start_layout
    from stack.drivers.sim.simulator import Simulator

    try:
        sc = load_scenario(args.scenario)
        rc = load_robot(args.robot)
        cids = [class_id(c) for c in args.classes]
        view_cfg = ViewConfig(range_m=tuple(args.range_m), edge_on_share=args.edge_on)
        if args.recolour:
            fixed = [c for c in args.classes if c not in RECOLOUR_PALETTES]
            if fixed:
                raise ValueError(
                    f"--recolour: no colours for {', '.join(fixed)} "
                    f"(it paints {', '.join(RECOLOUR_PALETTES)})"
                )
    except (ConfigError, KeyError, ValueError) as exc:
        print(f"error: {exc.args[0] if isinstance(exc, KeyError) else exc}", file=sys.stderr)
        return 2
    if args.per_instance <= 0 or args.tries <= 0 or args.max_views < 0:
        print(
            "error: --per-instance and --tries must be positive, --max-views 0 or positive",
            file=sys.stderr,
        )
        return 2
    update = {"crowd": sc.crowd.model_copy(update={"count": 0})}
    if args.seed is not None:
        update["seed"] = args.seed
    sc = sc.model_copy(update=update)
    rc = rc.model_copy(
        update={
            "lidar": rc.lidar.model_copy(update={"enabled": False}),
            "imu": rc.imu.model_copy(update={"enabled": False}),
            "camera": rc.camera.model_copy(update={"enabled": True, "ground_truth": True}),
        }
    )
    sim = Simulator(sc, rc)
    targets = [i for i in sim.world.instances.values() if i.class_id in cids]
    if not targets:
        print(
            f"error: no {', '.join(args.classes)} in world {sc.world} seed {sc.seed}",
            file=sys.stderr,
        )
        sim.close()
        return 2
    out: Path = args.out
    start_layout(out, sim.camera_info())
    colors = {i.id: i.color for i in sim.world.instances.values()}
    rng = np.random.default_rng(sc.seed * 7919 + 1)
    wc = sim.world_cfg
    top_m = wc.corridor_height_m - 0.1 if wc.kind == "corridor" else 40.0
    cam_xyz = np.asarray(rc.camera.extrinsics.xyz_m, float)
    written = 0
    per_class: dict[str, int] = {}
    total = len(targets) * args.per_instance
    if args.max_views:
        total = min(total, args.max_views)
    bar = tqdm(total=total, desc=f"views {sc.world} seed {sc.seed}", unit="view", file=sys.stderr)
    with (out / "captions.jsonl").open("w") as cap:
        for inst in rng.permutation(np.array(targets, dtype=object)):
            kept = 0
            recolour = args.recolour and inst.kind not in FIXED_COLOUR_KINDS
            geoms = sim.geom_instance == inst.id
            built_rgba = sim.model.geom_rgba[geoms].copy()
            for _ in range(args.per_instance * args.tries):
                if kept >= args.per_instance or (args.max_views and written >= args.max_views):
                    break
                x, y, yaw = view_pose(inst, view_cfg, rng)
                if not _on_open_ground(sim, x, y, top_m):
                    continue
                z = sim.world.ground_height(x, y) + 0.002
                c, s = math.cos(yaw), math.sin(yaw)
                eye = np.array([x + c * cam_xyz[0], y + s * cam_xyz[0], z + cam_xyz[2]])
                if not _sees(sim, eye, inst):
                    continue
                colour = inst.color
                if recolour:
                    colour = str(rng.choice(RECOLOUR_PALETTES[inst.class_name]))
                    sim.model.geom_rgba[geoms] = palette_rgba(colour, rng)
                d = sim.data
                d.qpos[0:3] = (x, y, z)
                d.qpos[3:7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
                d.qvel[:] = 0.0
                mujoco.mj_forward(sim.model, d)
                mujoco.mj_camlight(sim.model, d)
                frame = sim.camera.render(d, sim.time_ns)
                if recolour:  # the next view starts from the world as built
                    sim.model.geom_rgba[geoms] = built_rgba
                if int((frame.instance == inst.id).sum()) < args.min_pixels:
                    continue
                name = f"{written:06d}"
                save_frame(out, name, frame)
                captions, objects = caption_frame(
                    frame,
                    {**colors, inst.id: colour} if recolour else colors,
                    rng,
                    min_pixels=min(300, args.min_pixels),
                )
                line = {
                    "frame": name,
                    "captions": captions,
                    "objects": objects,
                    "pose": [round(x, 3), round(y, 3), round(yaw, 4)],
                    "target": int(inst.id),
                }
                if recolour:
                    line["recoloured"] = colour
                cap.write(json.dumps(line) + "\n")
                written += 1
                kept += 1
                per_class[inst.class_name] = per_class.get(inst.class_name, 0) + 1
                bar.update(1)
    bar.close()
    meta = {
        "scenario": sc.name,
        "world": sc.world,
        "seed": sc.seed,
        "frames": written,
        "views_per_class": per_class,
        "range_m": list(view_cfg.range_m),
        "edge_on_share": view_cfg.edge_on_share,
        "recolour": bool(args.recolour),
        "created_by": "stack.drivers.sim.views",
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    sim.close()
    log.info("wrote %d views to %s: %s", written, out, per_class)
    if written == 0:
        print("error: no pose passed the checks (try a wider --range-m)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
