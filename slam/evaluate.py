"""Trajectory metrics with evo: ATE RMSE and RPE (% per 100 m and per segment length), a plot.

``evaluate_trajectories`` is the metric core (arrays in, a dict out); ``main`` evaluates two
TUM files (estimate, ground truth) from the command line and is what ``curbside slam eval``
builds on.

RPE follows the KITTI convention: for every pair of poses a segment length L apart along the
ground-truth path, the translational error of the relative pose, divided by L, in percent;
``rpe_pct`` is the mean over the segment lengths that fit the trajectory (the KITTI lengths
100..800 m when the path is long enough, else fractions of the path length).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
from evo.core import metrics, sync
from evo.core.trajectory import PoseTrajectory3D

__all__ = ["evaluate_trajectories", "main", "plot_trajectories"]

log = logging.getLogger(__name__)

KITTI_SEGMENTS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


def _segments(path_length_m: float, segments_m: tuple[float, ...] | None) -> list[float]:
    if segments_m:
        return [s for s in segments_m if s < path_length_m]
    kitti = [s for s in KITTI_SEGMENTS_M if s < path_length_m]
    if len(kitti) >= 2:
        return kitti
    return [round(path_length_m * f, 3) for f in (0.1, 0.2, 0.3, 0.4) if path_length_m * f > 0]


def evaluate_trajectories(
    est_stamps_s: np.ndarray,
    est_poses: np.ndarray,
    gt_stamps_s: np.ndarray,
    gt_poses: np.ndarray,
    align: bool = True,
    max_time_diff_s: float = 0.02,
    segments_m: tuple[float, ...] | None = None,
) -> tuple[dict, PoseTrajectory3D, PoseTrajectory3D]:
    """ATE and RPE of an estimate against ground truth; returns (figures, gt, aligned estimate).

    ``align``: SE(3) Umeyama alignment (no scale) before the ATE; otherwise the first poses are
    made to coincide.
    """
    est = PoseTrajectory3D(poses_se3=list(est_poses), timestamps=np.asarray(est_stamps_s, float))
    gt = PoseTrajectory3D(poses_se3=list(gt_poses), timestamps=np.asarray(gt_stamps_s, float))
    gt, est = sync.associate_trajectories(gt, est, max_diff=max_time_diff_s)
    if align:
        est.align(gt, correct_scale=False)
    else:
        est.align_origin(gt)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((gt, est))
    out: dict = {
        "poses": int(est.num_poses),
        "path_length_m": float(gt.path_length),
        "ate_rmse_m": float(ape.get_statistic(metrics.StatisticsType.rmse)),
        "ate_max_m": float(ape.get_statistic(metrics.StatisticsType.max)),
    }
    per_segment = {}
    for seg in _segments(gt.path_length, segments_m):
        rpe = metrics.RPE(
            metrics.PoseRelation.translation_part,
            delta=seg,
            delta_unit=metrics.Unit.meters,
            all_pairs=True,
        )
        try:
            rpe.process_data((gt, est))
        except metrics.MetricsException:
            continue
        per_segment[f"{seg:g}"] = float(np.mean(rpe.error) / seg * 100.0)
    out["rpe_pct_per_segment"] = per_segment
    out["rpe_pct"] = float(np.mean(list(per_segment.values()))) if per_segment else float("nan")
    return out, gt, est


def plot_trajectories(
    gt: PoseTrajectory3D, est: PoseTrajectory3D, path: str | Path, title: str = ""
) -> Path:
    """Save a top-down plot (x, y) of ground truth and estimate to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(gt.positions_xyz[:, 0], gt.positions_xyz[:, 1], "k-", label="ground truth")
    ax.plot(est.positions_xyz[:, 0], est.positions_xyz[:, 1], "r--", label="estimate")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend()
    ax.grid(True, alpha=0.3)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    """Evaluate an estimated TUM trajectory against a ground-truth TUM trajectory."""
    from slam.io import load_tum

    ap = argparse.ArgumentParser(prog="curbside slam eval", description=__doc__.split("\n")[0])
    ap.add_argument("estimate", type=Path, help="estimated trajectory, TUM format")
    ap.add_argument("ground_truth", type=Path, help="ground-truth trajectory, TUM format")
    ap.add_argument("--no-align", action="store_true", help="align first poses, not Umeyama")
    ap.add_argument("--max-time-diff-s", type=float, default=0.02)
    ap.add_argument("--plot", type=Path, default=None, help="PNG of both trajectories")
    ap.add_argument("--json", action="store_true", help="last line: JSON of the figures")
    args = ap.parse_args(argv)
    try:
        ts_e, P_e = load_tum(args.estimate)
        ts_g, P_g = load_tum(args.ground_truth)
        res, gt, est = evaluate_trajectories(
            ts_e, P_e, ts_g, P_g, align=not args.no_align, max_time_diff_s=args.max_time_diff_s
        )
    except (OSError, ValueError) as exc:
        print(f"slam eval: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # evo raises its own exception types on unusable trajectories
        print(f"slam eval: cannot evaluate: {exc}", file=sys.stderr)
        return 2
    plot = args.plot or args.estimate.with_suffix(".png")
    plot_trajectories(gt, est, plot, title=args.estimate.name)
    res["plot"] = str(plot)
    print(f"poses            {res['poses']}")
    print(f"path length [m]  {res['path_length_m']:.2f}")
    print(f"ATE RMSE [m]     {res['ate_rmse_m']:.4f}")
    print(f"RPE [%]          {res['rpe_pct']:.3f}")
    for seg, val in res["rpe_pct_per_segment"].items():
        print(f"  RPE @ {seg:>6} m  {val:.3f} %")
    print(f"plot             {plot}")
    if args.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
