"""Mapper benchmark: update time per Mid-360-like scan, global map memory, curb/IoU metrics.

    python bench/mapper.py [--frames 60] [--repeats 2] [--drive-m 300] [--sim [--sim-still]]
                           [--overlay out.png] [--json]

1. Timing, one thread: synthetic street scans (~20k returns, 360 x -7..52 deg non-repetitive
   pattern) are ray-cast first; then each is integrated and the fused local layers are computed,
   against the 20 ms p50 target. Wall time and thread CPU time (on a shared, loaded machine wall
   time includes waiting for a core). Baselines in the same run, the stages interleaved: the
   update alone, geometry-only, the update with the reference (previous-speed) layers, and the
   fused path with free-space ray clearing stretched from its default 4 m to 6 m (every update
   gets the sensor origin and a 10 Hz stamp, as in the mapper process).
2. Memory: scans fed along a straight drive of ``--drive-m`` metres; the global map's bytes.
3. Quality: geometry / semantics / fused curb recall, precision and traversable IoU on the
   synthetic street with noisy semantics (lowered-curb crossing labelled curb, a missed curb
   stretch, 15 % label flips).
4. ``--sim``: the same scores against simulator ground truth on held-out worlds, with the
   semantics of the shipped trimmed student run on the rendered frames, and as an upper bound
   the ground-truth semantic images of the same frames; agent tracking (and the recall of the
   walkers within 1.5 m of the robot) and object errors; the per-scan time of the whole
   pipeline with the layers. ``--sim-still``: the robot stands at its start instead (a crowd
   round a waiting robot, whose floor is never seen free).
5. ``--overlay PATH``: the KITTI object frame's LiDAR points drawn over its image by depth.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from planning.mapper_eval import (  # noqa: E402
    SyntheticStreet,
    evaluate_against_ground_truth,
    street_semantics,
)
from planning.traversability import (  # noqa: E402
    TraversabilityConfig,
    TraversabilityMapper,
    compute_layers_reference,
)

ROBOT_Y = 1.8
TARGET_MS = 20.0


def _pose(x: float, street: SyntheticStreet) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, ROBOT_Y, street.curb_height_m]
    return T


def _frames(street: SyntheticStreet, n: int, n_returns: int, step_m: float, x0: float = 6.0):
    out = []
    for f in tqdm(range(n), desc="ray-cast", file=sys.stderr, leave=False):
        x = x0 + step_m * f
        sensor = np.array([x, ROBOT_Y, street.curb_height_m + 0.45])
        scan = street.scan(sensor, n_points=int(n_returns * 3.2), frame=f, max_range_m=40.0)
        pts, cls = scan.points[:n_returns], scan.classes[:n_returns]
        p, c = street_semantics(pts, cls, np.array([x, ROBOT_Y]), 0.0, street, seed=f)
        out.append((x, pts, p, c, sensor))
    return out


def _reference_layers(mapper: TraversabilityMapper) -> None:
    """The previous implementation's layers, for the same local square as ``local_layers``."""
    c = mapper.cfg
    m = round(c.local_size_m / c.resolution_m)
    o = mapper.window_origin_xy_m
    ci = np.floor((mapper._robot_xy - o) / c.resolution_m).astype(np.int64) - m // 2
    ci = np.clip(ci, 0, mapper._n - m)
    acc = np.ascontiguousarray(mapper._win[:, ci[1] : ci[1] + m, ci[0] : ci[0] + m])
    compute_layers_reference(acc, o + ci * c.resolution_m, c, "fused")


def _time(
    frames,
    street,
    semantics: bool,
    layers: bool,
    repeats: int = 1,
    reference: bool = False,
    rays: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Wall and thread-CPU milliseconds per scan (the first scans allocate the window).

    Every update gets the sensor origin and a 10 Hz scan stamp, as in the mapper process (so
    ray clearing to the default 4 m, its slow rule and the gone rule all run); ``rays``
    stretches ray clearing to 6 m.
    """
    ts, cpu = [], []
    cfg = TraversabilityConfig(ray_clear_range_m=6.0) if rays else TraversabilityConfig()
    for _ in range(repeats):
        mapper = TraversabilityMapper(cfg)
        for i, (x, pts, p, c, sensor) in enumerate(frames):
            o, stamp = sensor, 0.1 * i
            t0, c0 = time.perf_counter(), time.thread_time()
            if semantics:
                mapper.update(
                    pts, _pose(x, street), free_prob=p, curb_label=c, sensor_xyz_m=o, stamp_s=stamp
                )
            else:
                mapper.update(pts, _pose(x, street), sensor_xyz_m=o, stamp_s=stamp)
            if layers and reference:
                _reference_layers(mapper)
            elif layers:
                mapper.local_layers("fused")
            ts.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
    return np.asarray(ts[3:]) * 1e3, np.asarray(cpu[3:]) * 1e3


def _drive_memory(street: SyntheticStreet, length_m: float, step_m: float) -> dict:
    mapper = TraversabilityMapper()
    n = int(length_m / step_m) + 1
    for f in tqdm(range(n), desc="300 m drive", file=sys.stderr, leave=False):
        x = step_m * f
        sensor = np.array([x, ROBOT_Y, street.curb_height_m + 0.45])
        scan = street.scan(sensor, n_points=20_000, frame=f, max_range_m=40.0)
        mapper.update(scan.points, _pose(x, street))
    acc, _ = mapper.global_accumulator()
    T = mapper.cfg.tile_cells
    return {
        "float32_tiles_bytes": int(
            mapper._win.nbytes + len(mapper._store) * acc.shape[0] * T * T * 4
        ),
        "memory_bytes": mapper.memory_bytes(),
        "tiles": len(mapper._store),
        "window_bytes": mapper._win.nbytes,
        "dense_bbox_bytes": int(acc.nbytes),
        "scans": n,
    }


def _quality(frames_n: int) -> dict:
    street = SyntheticStreet(seed=1)
    mapper = TraversabilityMapper()
    for f in tqdm(range(frames_n), desc="quality", file=sys.stderr, leave=False):
        x = 6.0 + 0.2 * f
        scan = street.scan(np.array([x, ROBOT_Y, 0.57]), frame=f, max_range_m=20.0)
        p, c = street_semantics(
            scan.points,
            scan.classes,
            np.array([x, ROBOT_Y]),
            0.0,
            street,
            flip_prob=0.15,
            crossing_as_curb=True,
            missed_curb_x_m=(18.0, 22.0),
            seed=f,
        )
        sensor = np.array([x, ROBOT_Y, 0.57])
        mapper.update(scan.points, _pose(x, street), free_prob=p, curb_label=c, sensor_xyz_m=sensor)
    layers = {m: mapper.local_layers(m) for m in ("geometry", "semantics", "fused")}
    ref = layers["fused"]
    gt = street.class_grid(ref.origin_xy_m, ref.shape, ref.resolution_m)
    return evaluate_against_ground_truth(layers, gt, ref.origin_xy_m, ref.resolution_m)["grid"]


def save_overlay(path: str | Path) -> dict:
    """Project the KITTI frame's points with our projection code and save the overlay PNG."""
    from matplotlib import image as mpimg

    from planning.projection import (
        CameraModel,
        ProjectionConfig,
        decompose_projection,
        label_points,
        overlay_depth,
    )
    from stack.paths import data_root

    folder = data_root() / "lidar" / "kitti_object_000008"
    calib = dict(np.load(folder / "calib.npz"))
    pts = np.fromfile(folder / "000008.bin", dtype=np.float32).reshape(-1, 4)[:, :3]
    img = mpimg.imread(folder / "000008.png")
    K, T_rect = decompose_projection(calib["P_CAM2"])
    cam = CameraModel(
        K, img.shape[1], img.shape[0], T_rect @ calib["R0_rect"] @ calib["Tr_velo_to_cam"]
    )
    proj = label_points(pts, cam, np.eye(4), cfg=ProjectionConfig(occlusion_check=False)).projection
    ref = np.hstack([pts, np.ones((len(pts), 1))]) @ calib["lidar2img_CAM2"].T
    err = np.abs(proj.uv - ref[:, :2] / ref[:, 2:3]).max()
    mpimg.imsave(path, overlay_depth((img[..., :3] * 255).astype(np.uint8), proj, radius_px=2))
    return {"points": len(pts), "in_image": int(proj.valid.sum()), "max_px_error": float(err)}


def _grid_rows(title: str, grid: dict, out: dict, prefix: str) -> None:
    print(title)
    print(f"{'mode':10s} {'recall':>7s} {'precision':>9s} {'F1':>6s} {'trav IoU':>9s}")
    for mode, m in grid.items():
        print(
            f"{mode:10s} {m['curb_recall_common']:7.3f} {m['curb_precision_common']:9.3f} "
            f"{m['curb_f1_common']:6.3f} {m['traversable_iou_common']:9.3f}"
        )
        for k in ("curb_recall", "curb_precision", "curb_f1", "traversable_iou"):
            out[f"{prefix}_{mode}_{k}"] = m[f"{k}_common"]


def _sim_section(args: argparse.Namespace) -> dict:
    """Curbs, traversable IoU, agents and objects against simulator ground truth."""
    # The student's loader imports torch, which must come before MuJoCo's renderer.
    import perception.export  # noqa: F401
    from planning.mapper_eval import SimEvalConfig, run_sim_evaluation

    out: dict = {}
    for name in args.sim_scenarios.split(","):
        cfg = SimEvalConfig(
            scenario=name,
            duration_s=args.sim_duration_s,
            camera_rate_hz=args.sim_camera_hz,
            ground_truth_reference=True,
            robot_still=args.sim_still,
        )
        bar = tqdm(total=round(cfg.duration_s / 0.05), desc=name, file=sys.stderr, leave=False)
        r = run_sim_evaluation(cfg, progress=lambda k, n, b=bar: b.update(1))
        bar.close()
        run = r["run"]
        print(
            f"\nSimulator ground truth: {name} (world {run['world']}, {run['sim_s']:.0f} s sim, "
            f"{run['crowd']} pedestrians, camera {cfg.camera_rate_hz:g} Hz "
            f"{cfg.camera_width_px}x{cfg.camera_height_px}; cells every mode observed, "
            f"curb within 1 cell; the robot {'still' if cfg.robot_still else 'on its route'})"
        )
        _grid_rows(
            f"semantics = trimmed student free space ({Path(run['student_onnx']).name}, "
            f"free-space IoU on these frames {run['student_free_iou']:.3f})",
            r["grid"],
            out,
            f"sim_{name}",
        )
        if "grid_gt_semantics" in r:
            _grid_rows(
                "upper bound, same frames: ground-truth semantic images (curb labels included)",
                r["grid_gt_semantics"],
                out,
                f"sim_{name}_gt_semantics",
            )
        a = r["agents"]
        print(
            f"agents: position error mean {a['position_error_mean_m']:.3f} m, "
            f"RMSE {a['position_error_rmse_m']:.3f} m, ID switches {a['id_switches']}, "
            f"misses {a['misses']}, false positives {a['false_positives']}, "
            f"MOTA {a['mota']:.3f} ({a['matches']} matches)"
        )
        out[f"sim_{name}_agent_error_mean_m"] = a["position_error_mean_m"]
        out[f"sim_{name}_agent_id_switches"] = a["id_switches"]
        out[f"sim_{name}_agent_false_positives"] = a["false_positives"]
        out[f"sim_{name}_agent_mota"] = a["mota"]
        near = r["agents_near"]
        print(
            f"agents within {cfg.agent_near_m:g} m of the robot: recall {near['recall']:.3f} "
            f"({near['matches']} of {near['truth_positions']} walker positions matched)"
        )
        within = f"{cfg.agent_near_m:g}".replace(".", "p")  # 1.5 -> 1p5
        out[f"sim_{name}_agent_recall_within_{within}m"] = near["recall"]
        print(
            f"{'walkers from the robot':23s} {'truth':>6s} {'matched':>8s} {'error p50 m':>12s} "
            f"{'radial p50 m':>13s} {'radial p10 m':>13s}  (radial < 0: nearer the robot)"
        )
        for b in r["agents_by_range"]:
            span = f"{b['from_m']:g}-{b['to_m']:g} m"
            print(
                f"{span:23s} {b['truth_positions']:6d} {b['matches']:8d} "
                f"{b['error_m_p50']:12.3f} {b['radial_error_m_p50']:+13.3f} "
                f"{b['radial_error_m_p10']:+13.3f}"
            )
            key = f"sim_{name}_agent_{b['from_m']:g}_{b['to_m']:g}m".replace(".", "p")
            out[f"{key}_matches"] = b["matches"]
            out[f"{key}_error_m_p50"] = b["error_m_p50"]
            out[f"{key}_radial_error_m_p50"] = b["radial_error_m_p50"]
            out[f"{key}_radial_error_m_p10"] = b["radial_error_m_p10"]
        print(f"{'object class':16s} {'n_gt':>5s} {'recall':>7s} {'error m':>8s}")
        for label, o in sorted(r["objects"].items()):
            print(
                f"{label:16s} {o['n_gt']:5d} {o['recall']:7.2f} "
                f"{o['localisation_error_mean_m']:8.3f}"
            )
            out[f"sim_{name}_object_{label.replace(' ', '_')}_error_m"] = o[
                "localisation_error_mean_m"
            ]
        print(
            f"mapper per scan in this run: integration (agents, projection, grid, objects) "
            f"{run['update_ms_p50']:.2f} ms p50 wall; with the fused layers "
            f"{run['update_incl_layers_ms_p50']:.2f} ms p50 / "
            f"{run['update_incl_layers_ms_p99']:.2f} ms p99 wall, "
            f"{run['update_incl_layers_cpu_ms_p50']:.2f} ms p50 thread CPU"
        )
        out[f"sim_{name}_update_incl_layers_ms_p50"] = run["update_incl_layers_ms_p50"]
        out[f"sim_{name}_update_incl_layers_cpu_ms_p50"] = run["update_incl_layers_cpu_ms_p50"]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60, help="scans in the timing run")
    ap.add_argument("--returns", type=int, default=20_000, help="points per scan")
    ap.add_argument("--repeats", type=int, default=2, help="timing passes over the scans")
    ap.add_argument("--drive-m", type=float, default=300.0)
    ap.add_argument("--drive-step-m", type=float, default=1.0)
    ap.add_argument("--quality-frames", type=int, default=80)
    ap.add_argument("--overlay", type=str, default=None, help="save the KITTI overlay PNG here")
    ap.add_argument("--sim", action="store_true", help="ground-truth runs in the simulator")
    ap.add_argument("--sim-scenarios", default="narrow_sidewalks,street_light_crowd,campus_crowd")
    ap.add_argument("--sim-duration-s", type=float, default=15.0)
    ap.add_argument("--sim-camera-hz", type=float, default=2.0)
    ap.add_argument(
        "--sim-still",
        action="store_true",
        help="the robot stands at its start (a crowd round a waiting robot) instead of driving",
    )
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    street = SyntheticStreet(seed=0)
    frames = _frames(street, args.frames, args.returns, 0.1)
    load0 = os.getloadavg()
    stages = [
        ("update, geometry only", dict(semantics=False, layers=False)),
        ("update, geometry + semantics", dict(semantics=True, layers=False)),
        ("baseline: update + reference layers", dict(semantics=True, layers=True, reference=True)),
        ("update + fused local layers", dict(semantics=True, layers=True)),
        ("  the same with ray clearing (6 m)", dict(semantics=True, layers=True, rays=True)),
    ]
    # Interleave the stages (round-robin over repeats) so machine load hits them alike.
    walls: dict[str, list] = {n: [] for n, _ in stages}
    cpus: dict[str, list] = {n: [] for n, _ in stages}
    for _ in tqdm(range(args.repeats), desc="timing", file=sys.stderr, leave=False):
        for name, kw in stages:
            w, c = _time(frames, street, **kw)
            walls[name].append(w)
            cpus[name].append(c)
    rows = [(n, np.concatenate(walls[n]), np.concatenate(cpus[n])) for n, _ in stages]
    load1 = os.getloadavg()
    print(
        f"Mapper update per scan ({args.returns} points, one thread; target p50 < {TARGET_MS} ms)"
    )
    print(
        f"load average {load0[0]:.1f} at start, {load1[0]:.1f} at end on {os.cpu_count()} cores: "
        "wall time includes waiting for a core, thread CPU time does not"
    )
    print(
        f"{'stage':34s} {'wall p50':>9s} {'wall p99':>9s} {'cpu p50':>8s} {'cpu p99':>8s} "
        f"{'cpu p50/target':>15s}"
    )
    for name, t, c in rows:
        p50, p99 = np.percentile(t, 50), np.percentile(t, 99)
        c50, c99 = np.percentile(c, 50), np.percentile(c, 99)
        print(f"{name:34s} {p50:9.2f} {p99:9.2f} {c50:8.2f} {c99:8.2f} {c50 / TARGET_MS:15.2f}")
    base, new = rows[2], rows[3]
    print(
        "speed-up of the layers path vs the baseline: "
        f"wall p50 {np.percentile(base[1], 50) / np.percentile(new[1], 50):.2f}x, "
        f"cpu p50 {np.percentile(base[2], 50) / np.percentile(new[2], 50):.2f}x"
    )
    result: dict = {
        "points_per_scan": args.returns,
        "scans_timed": int(rows[0][1].size),
        "load_average_start": load0[0],
        "load_average_end": load1[0],
        "update_geometry_ms_p50": float(np.percentile(rows[0][1], 50)),
        "update_semantics_ms_p50": float(np.percentile(rows[1][1], 50)),
        "baseline_update_ms_p50": float(np.percentile(base[1], 50)),
        "baseline_update_ms_p99": float(np.percentile(base[1], 99)),
        "baseline_update_cpu_ms_p50": float(np.percentile(base[2], 50)),
        "update_ms_p50": float(np.percentile(new[1], 50)),
        "update_ms_p99": float(np.percentile(new[1], 99)),
        "update_cpu_ms_p50": float(np.percentile(new[2], 50)),
        "update_cpu_ms_p99": float(np.percentile(new[2], 99)),
        "update_ray_clearing_ms_p50": float(np.percentile(rows[4][1], 50)),
        "update_ray_clearing_cpu_ms_p50": float(np.percentile(rows[4][2], 50)),
        "speedup_vs_baseline": float(np.percentile(base[1], 50) / np.percentile(new[1], 50)),
        "cpu_speedup_vs_baseline": float(np.percentile(base[2], 50) / np.percentile(new[2], 50)),
        "target_ms_p50": TARGET_MS,
    }

    mem = _drive_memory(street, args.drive_m, args.drive_step_m)
    print(f"\nGlobal map after a {args.drive_m:.0f} m drive ({mem['scans']} scans)")
    print(
        f"  map bytes (window + {mem['tiles']} stored tiles): {mem['memory_bytes'] / 2**20:.1f} MiB"
    )
    print(f"  of which dense window: {mem['window_bytes'] / 2**20:.1f} MiB")
    print(
        "  baseline, the same tiles stored dense float32 (previous store): "
        f"{mem['float32_tiles_bytes'] / 2**20:.1f} MiB"
    )
    print(
        "  baseline, one dense grid over the bounding box: "
        f"{mem['dense_bbox_bytes'] / 2**20:.1f} MiB"
    )
    result.update(
        {
            "drive_m": args.drive_m,
            "global_map_bytes": mem["memory_bytes"],
            "global_map_tiles": mem["tiles"],
            "dense_bbox_bytes": mem["dense_bbox_bytes"],
            "baseline_float32_tiles_bytes": mem["float32_tiles_bytes"],
            "memory_ratio_vs_baseline": mem["float32_tiles_bytes"] / mem["memory_bytes"],
        }
    )

    if args.quality_frames > 0:
        q = _quality(args.quality_frames)
        print("\nCurbs and traversable area on the synthetic street, noisy semantics")
        print("(cells every mode observed; curb cells within 1 cell)")
        print(f"{'mode':10s} {'recall':>7s} {'precision':>9s} {'F1':>6s} {'trav IoU':>9s}")
        for mode, m in q.items():
            print(
                f"{mode:10s} {m['curb_recall_common']:7.3f} {m['curb_precision_common']:9.3f} "
                f"{m['curb_f1_common']:6.3f} {m['traversable_iou_common']:9.3f}"
            )
            result[f"{mode}_curb_recall"] = m["curb_recall_common"]
            result[f"{mode}_curb_precision"] = m["curb_precision_common"]
            result[f"{mode}_traversable_iou"] = m["traversable_iou_common"]

    if args.sim:
        result.update(_sim_section(args))

    if args.overlay:
        ov = save_overlay(args.overlay)
        print(
            f"\nKITTI overlay saved to {args.overlay}: {ov['in_image']}/{ov['points']} points "
            f"in the image, max error vs lidar2img {ov['max_px_error']:.2e} px"
        )
        result.update(
            {"overlay_points_in_image": ov["in_image"], "overlay_max_px_error": ov["max_px_error"]}
        )
    if args.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
