"""The slam process: LiDAR + IMU in, fused odometry, registered scans and the global map out.

Consumes ``/lidar/points`` (PointCloud2 with per-point times ``t`` in s after the stamp),
``/imu/data``, ``/tf_static`` (base_link -> lidar and base_link -> imu; until base_link ->
lidar has arrived, frames wait and are counted as ``frames_waiting_tf``; IMU samples wait for
base_link -> imu), ``/cmd_vel`` (a robot told to stand, with a still IMU, stands, and one told
only to edge moves as told: ``SlamConfig.still_after_s``, ``creep_max_speed_mps``) and
``/map/agents`` (the mapper's tracked walkers, left out of the registration:
``SlamConfig.walker_exclusion_m``). Produces ``/odom`` (map -> base_link at
IMU rate when fused, at scan rate in LiDAR-only mode; the pose covariance comes from the
pipeline and grows when degraded), ``/tf`` (map -> base_link), ``/slam/cloud_registered`` (the
deskewed scan in the map frame, one message per processed frame, empty when the frame was
skipped: the simulator's lockstep waits for it) and ``/slam/map`` at ``map_rate_hz`` (the
voxelised global map).

A frame can arrive before the IMU samples covering its time span (separate topics, separate
transport queues); processed at once, its IMU prediction and deskew would extrapolate the last
sample. So the worker holds it until an IMU sample at or after its end stamp has arrived: for
``imu_hold_max_s`` after the latest sample came, longer while samples keep coming (late IMU on
a loaded machine) up to ``imu_hold_total_s`` in all, then processes it anyway
(``frames_held_for_imu``, ``frames_imu_hold_timeout``). No hold when the IMU is off, has never
been seen, or is stale (a dropped IMU must not delay every frame). The counters are logged at
exit.

Each LiDAR frame is registered in a worker thread; a newer frame replaces one still waiting
(latest wins, counted as ``frames_dropped``), so the IMU handler stays a few microseconds of
preintegration and ``/odom`` stays low-latency. Bad input (empty or NaN scans, IMU gaps, time
jumps, out-of-order stamps, no IMU at all) is handled by the pipeline core, never raises, and
shows in ``/diagnostics`` (mode, degraded, reasons, counters) and in the ``/odom`` covariance.

Saving: on shutdown and on SIGUSR1 the node writes ``map.ply``, ``map.pcd`` and
``trajectory.tum`` into its ``--out`` folder (or the folder a ``curbside slam save`` request
names, see ``slam.cli``). It records its pid in ``pid_file`` for that command.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field
from scipy.spatial.transform import Rotation

from slam.core import NS, ImuRateOutput, SlamConfig, SlamPipeline
from slam.io import save_map, save_tum
from slam.resume import FILE_NAME, ResumeConfig, apply_state, load_state, save_state, snapshot
from stack import msgs
from stack.bus import BusConfig
from stack.config import Section
from stack.node import OK, WARN, Node, exit_process, node_main

__all__ = ["SlamNode", "SlamNodeConfig", "main", "request_path", "save_outputs"]

log = logging.getLogger(__name__)

DEFAULT_PID_FILE = "/tmp/curbside/slam.pid"


class SlamNodeConfig(Section):
    """The slam process: the pipeline's section and the node's own settings."""

    pipeline: SlamConfig = SlamConfig()
    map_frame: str = "map"
    base_frame: str = "base_link"
    map_rate_hz: float = Field(1.0, gt=0)
    publish_tf: bool = True
    pid_file: str = DEFAULT_PID_FILE
    save_on_exit: bool = True
    wait_tf_static: bool = Field(
        True, description="wait for base_link -> lidar/imu on /tf_static before using data"
    )
    imu_hold_max_s: float = Field(
        0.1,
        ge=0,
        description="a frame waits this long (wall time) after the latest IMU sample came for "
        "the samples that cover its end stamp; then it is processed anyway (counted "
        "frames_imu_hold_timeout)",
    )
    imu_hold_total_s: float = Field(
        1.0,
        ge=0,
        description="while IMU samples keep coming (late, not stopped: a loaded machine) a "
        "frame waits on for them, at most this long in all; a stalled IMU still releases it "
        "after imu_hold_max_s",
    )
    # the state a restarted slam resumes from (slam/resume.py), in the --out folder
    resume: ResumeConfig = ResumeConfig()


def request_path(pid_file: str | Path) -> Path:
    """Where ``curbside slam save`` leaves the folder it wants the outputs in."""
    return Path(str(pid_file) + ".save_request")


def _matrix(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q_xyzw).as_matrix()
    T[:3, 3] = t
    return T


def save_outputs(pipeline: SlamPipeline, folder: Path) -> list[Path]:
    """Write the global map (PLY and PCD) and the trajectory (TUM) into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    pts = pipeline.global_map()
    stamps, poses = pipeline.trajectory()
    return [
        save_map(folder / "map.ply", pts),
        save_map(folder / "map.pcd", pts),
        save_tum(folder / "trajectory.tum", stamps, poses),
    ]


class SlamNode(Node):
    """Thin shell around ``SlamPipeline``: messages to arrays, a worker, outputs."""

    def __init__(
        self,
        cfg: SlamNodeConfig,
        bus_cfg: BusConfig | None = None,
        out: Path | None = None,
        use_sim_time: bool = False,
    ) -> None:
        super().__init__("slam", bus_cfg, use_sim_time=use_sim_time)
        self.cfg = cfg
        self.out = out
        self.pipeline = SlamPipeline(cfg.pipeline)
        self._plock = threading.Lock()  # the pipeline: worker vs IMU handler
        self._pending_imu: collections.deque[tuple[int, np.ndarray, np.ndarray]] = (
            collections.deque()
        )
        self._map_due = False
        self._output: ImuRateOutput | None = None
        self._angular = np.zeros(3)  # base_link angular rate for /odom's twist (rad/s)
        self._frame: tuple[int, np.ndarray, np.ndarray] | None = None
        self._frame_cond = threading.Condition()
        self._imu_cond = threading.Condition()
        self._last_imu_ns: int | None = None
        self.T_base_lidar: np.ndarray | None = None if cfg.wait_tf_static else np.eye(4)
        self.T_base_imu: np.ndarray | None = None if cfg.wait_tf_static else np.eye(4)
        self._state_path = out / FILE_NAME if out is not None and cfg.resume.enabled else None
        self._state_saved_s = 0.0
        self._resume_state()
        self.counts = {
            "frames_received": 0,
            "frames_processed": 0,
            "frames_dropped": 0,
            "frames_waiting_tf": 0,
            "frames_malformed": 0,
            "imu_waiting_tf": 0,
            "imu_malformed": 0,
            "frames_held_for_imu": 0,
            "frames_imu_hold_timeout": 0,
            "saves": 0,
        }
        self.scan_ms: list[float] = []
        self._save_requested = threading.Event()
        self.pubs = {
            n: self.publisher(n) for n in ("/odom", "/tf", "/slam/cloud_registered", "/slam/map")
        }
        self.subscribe("/tf_static", self._on_tf_static, max_age_s=1e9)
        self.subscribe("/imu/data", self._on_imu)
        self.subscribe("/lidar/points", self._on_points)
        self.subscribe("/cmd_vel", self._on_cmd)
        self.subscribe("/map/agents", self._on_agents)
        self.every(cfg.map_rate_hz, self.publish_map, name="map")
        self.every(10.0, self._check_save, name="save")
        self._worker = threading.Thread(target=self._work, name="slam-worker", daemon=True)
        self._worker.start()
        self._write_pid()
        self._refresh_status()

    # -- inputs ------------------------------------------------------------------------------
    def _on_tf_static(self, m: Any) -> None:
        for parent, child, t, q, _ in msgs.from_tf(m):
            if parent != self.cfg.base_frame:
                continue
            if child == "lidar" and self.T_base_lidar is None:
                self.T_base_lidar = _matrix(t, q)
            elif child == "imu" and self.T_base_imu is None:
                self.T_base_imu = _matrix(t, q)
            else:
                continue
            with self._plock:
                self.pipeline.set_extrinsics(
                    self.T_base_lidar if self.T_base_lidar is not None else np.eye(4),
                    self.T_base_imu,
                )
            self.log.info("extrinsics base_link -> %s from /tf_static: %s", child, np.round(t, 3))

    def _on_imu(self, m: Any) -> None:
        try:
            stamp, acc, gyr = msgs.from_imu(m)
        except Exception as exc:
            self.counts["imu_malformed"] += 1
            raise ValueError(f"bad Imu: {exc}") from exc
        if self.T_base_imu is None:
            self.counts["imu_waiting_tf"] += 1
            return
        out = self._output
        gap = self.cfg.pipeline.imu.max_imu_gap_s
        finite = bool(np.all(np.isfinite(acc)) and np.all(np.isfinite(gyr)))
        if out is not None and finite and out.add_imu(stamp / NS, acc, gyr, gap):
            self._angular = out.angular_velocity()
            self._publish_odom(*out.pose())
        self._pending_imu.append((stamp, acc, gyr))
        if finite and (self._last_imu_ns is None or stamp > self._last_imu_ns):
            with self._imu_cond:
                self._last_imu_ns = stamp
                self._imu_cond.notify_all()
        if self._plock.acquire(blocking=False):
            try:
                self._drain_imu()
                if self._output is None and self.pipeline.mode == "lidar_only":
                    st, pose, cov = self.pipeline.latest_pose()
                    self._publish_odom(st, pose, cov, self.pipeline.velocity)
            finally:
                self._plock.release()

    def _on_cmd(self, m: Any) -> None:
        """The drive command: whether the robot is meant to stand (``still_after_s``)."""
        stamp = msgs.stamp_to_ns(m.header.stamp)
        v, w = float(m.twist.linear.x), float(m.twist.angular.z)
        self.pipeline.add_command(stamp, v, w)  # two scalars: no need to wait for the worker

    def _on_agents(self, m: Any) -> None:
        """The mapper's tracked walkers (map frame): left out of the registration
        (``SlamConfig.walker_exclusion_m``). Another frame than the map's is rejected."""
        frame = str(m.header.frame_id)
        if frame and frame != self.cfg.map_frame:
            self.counts["agents_wrong_frame"] = self.counts.get("agents_wrong_frame", 0) + 1
            raise ValueError(f"/map/agents in frame {frame!r}, not {self.cfg.map_frame!r}")
        a = m.agents
        self.pipeline.set_walkers(  # arrays swapped in whole: no need to wait for the worker
            msgs.stamp_to_ns(m.header.stamp),
            np.array([[x.position.x, x.position.y] for x in a], np.float64).reshape(-1, 2),
            np.array([[x.velocity.x, x.velocity.y] for x in a], np.float64).reshape(-1, 2),
            np.array([x.radius for x in a], np.float64),
        )

    def _drain_imu(self) -> None:
        """Hand the buffered IMU samples to the pipeline (caller holds the pipeline lock)."""
        q = self._pending_imu
        while q:
            stamp, acc, gyr = q.popleft()
            self.pipeline.add_imu(stamp, acc, gyr)

    def _on_points(self, m: Any) -> None:
        self.counts["frames_received"] += 1
        try:
            pts = msgs.from_pointcloud2(m)
            stamp = msgs.stamp_to_ns(m.header.stamp)
            xyz = np.column_stack([pts["x"], pts["y"], pts["z"]]).astype(np.float64)
            tt = np.asarray(pts["t"], dtype=np.float64)
        except Exception as exc:
            self.counts["frames_malformed"] += 1
            raise ValueError(f"bad PointCloud2: {exc}") from exc
        if self.T_base_lidar is None:
            self.counts["frames_waiting_tf"] += 1
            self._publish_cloud(stamp, np.zeros((0, 3)))  # lockstep peers wait for one per frame
            return
        with self._frame_cond:
            if self._frame is not None:
                self.counts["frames_dropped"] += 1
                self._publish_cloud(self._frame[0], np.zeros((0, 3)))
            self._frame = (stamp, xyz, tt)
            self._frame_cond.notify()

    # -- worker ------------------------------------------------------------------------------
    def imu_covers(self, end_ns: int) -> bool | None:
        """Whether the IMU received so far reaches ``end_ns``; None: do not wait for it.

        None when the IMU is off, has never been seen, or its newest sample is older than
        ``imu_timeout_s`` before ``end_ns`` (missing IMU: the core falls back to LiDAR only).
        """
        last = self._last_imu_ns
        if not self.cfg.pipeline.use_imu or last is None:
            return None
        if end_ns - last > self.cfg.pipeline.imu_timeout_s * NS:
            return None
        return last >= end_ns

    def _hold_for_imu(self, stamp: int, tt: np.ndarray) -> None:
        """Block until the IMU covers the frame's end stamp, for at most ``imu_hold_max_s``."""
        finite = tt[np.isfinite(tt)] if len(tt) else tt
        end_ns = stamp + (round(float(finite.max()) * NS) if len(finite) else 0)
        if self.imu_covers(end_ns) is not False:
            return
        self.counts["frames_held_for_imu"] += 1
        start = time.monotonic()
        deadline = start + self.cfg.imu_hold_max_s
        seen = self._last_imu_ns
        with self._imu_cond:
            while self.imu_covers(end_ns) is False and not self.stop_event.is_set():
                now = time.monotonic()
                if self._last_imu_ns != seen:  # still arriving, only late: wait on for it
                    seen = self._last_imu_ns
                    deadline = min(now + self.cfg.imu_hold_max_s, start + self.cfg.imu_hold_total_s)
                left = deadline - now
                if left <= 0:
                    self.counts["frames_imu_hold_timeout"] += 1
                    return
                self._imu_cond.wait(timeout=left)

    def _work(self) -> None:
        while not self.stop_event.is_set():
            with self._frame_cond:
                self._frame_cond.wait_for(
                    lambda: self._frame is not None or self.stop_event.is_set(), timeout=0.5
                )
                frame, self._frame = self._frame, None
            if frame is None:
                continue
            try:
                self._process(frame)
            except Exception:  # the process must stay up: count, log once, go on
                self.counts["worker_errors"] = self.counts.get("worker_errors", 0) + 1
                if self.counts["worker_errors"] == 1:
                    self.log.exception("processing a frame failed; further failures are counted")
                with self.lock:
                    self._publish_cloud(frame[0], np.zeros((0, 3)))

    def _process(self, frame: tuple[int, np.ndarray, np.ndarray]) -> None:
        """Register one frame and publish what it gave."""
        stamp, xyz, tt = frame
        self._hold_for_imu(stamp, tt)
        t0 = time.perf_counter()
        with self._plock:
            self._drain_imu()
            res = self.pipeline.add_scan(stamp, xyz, tt)
            out = self.pipeline.output_seed()
            if out is not None:  # samples that came in during the registration
                gap = self.cfg.pipeline.imu.max_imu_gap_s
                for st, acc, gyr in list(self._pending_imu):
                    out.add_imu(st / NS, acc, gyr, gap)
            self._output = out
            velocity = self.pipeline.velocity.copy()
            map_pts = self.pipeline.global_map() if self._map_due else None
            state = self._state_due()
        self.scan_ms.append((time.perf_counter() - t0) * 1e3)
        del self.scan_ms[:-200]
        self.counts["frames_processed"] += 1
        self._save_state(state)
        with self.lock:
            if self._output is None or res.status != "ok":
                self._publish_odom(res.stamp_ns, res.pose, res.covariance, velocity)
            self._publish_cloud(res.stamp_ns, res.registered)
            if map_pts is not None:
                self._map_due = False
                self._publish_map_points(map_pts, res.stamp_ns)
            self._refresh_status(res.status)

    # -- the state across restarts (slam/resume.py) -------------------------------------------
    def _resume_state(self) -> None:
        """Start at the state a previous slam of this run saved, when it is recent."""
        self.resumed = False
        if self._state_path is None:
            return
        state, why = load_state(self._state_path, time.time(), self.cfg.resume.max_age_s)
        if state is None:
            self.log.info("starting a new map frame: %s", why)
            return
        apply_state(self.pipeline, state, time.time(), self.cfg.resume)
        if state.T_base_lidar is not None and self.T_base_lidar is None:
            self.T_base_lidar = np.array(state.T_base_lidar)  # from the same /tf_static
        if state.T_base_imu is not None and self.T_base_imu is None:
            self.T_base_imu = np.array(state.T_base_imu)
        self.resumed = True
        self.log.warning(
            "resumed the map frame from %s (saved %.1f s ago, pose %s at %.3f s)",
            self._state_path,
            time.time() - state.saved_wall_s,
            np.round(state.pose_matrix()[:3, 3], 3).tolist(),
            state.stamp_ns / NS,
        )

    def _state_due(self) -> Any:
        """A snapshot when a save is due (caller holds the pipeline lock), else None."""
        now = time.time()
        if self._state_path is None or now - self._state_saved_s < self.cfg.resume.save_period_s:
            return None
        return snapshot(self.pipeline, now, self.T_base_lidar, self.T_base_imu)

    def _save_state(self, state: Any) -> None:
        if state is None or self._state_path is None:
            return
        try:
            save_state(self._state_path, state)
            self._state_saved_s = state.saved_wall_s
        except OSError as exc:
            self.log.warning("could not save the slam state to %s: %s", self._state_path, exc)

    # -- outputs -----------------------------------------------------------------------------
    def _publish_odom(
        self, stamp_ns: int, pose: np.ndarray, cov: np.ndarray, velocity: np.ndarray
    ) -> None:
        if not np.all(np.isfinite(pose)):
            return
        q = Rotation.from_matrix(pose[:3, :3]).as_quat()
        lin = pose[:3, :3].T @ np.asarray(velocity, float)
        # the twist's angular part: the newest bias-corrected gyro rate (zero without the IMU
        # output); the planner's controllers start from it (without it, a turn on the spot
        # was asked 0.3 rad/s at every tick: one step of yaw acceleration from a standstill)
        c = np.asarray(cov, float)
        if self.pipeline.degraded:
            c = np.maximum(c, np.diag([0.01] * 3 + [0.001] * 3))
        self.pubs["/odom"].publish(
            msgs.to_odometry(
                stamp_ns,
                self.cfg.map_frame,
                self.cfg.base_frame,
                pose[:3, 3],
                q,
                linear=lin,
                angular=self._angular,
                pose_covariance=c,
            )
        )
        if self.cfg.publish_tf:
            self.pubs["/tf"].publish(
                msgs.to_tf([(self.cfg.map_frame, self.cfg.base_frame, pose[:3, 3], q)], stamp_ns)
            )

    def _publish_cloud(self, stamp_ns: int, pts_map: np.ndarray) -> None:
        loan = msgs.loan_pointcloud2(len(pts_map), stamp_ns, self.cfg.map_frame)
        a = loan.array
        if len(pts_map):
            a["x"], a["y"], a["z"] = pts_map[:, 0], pts_map[:, 1], pts_map[:, 2]
            a["intensity"], a["t"] = 0.0, 0.0
        self.pubs["/slam/cloud_registered"].publish_loan(loan)

    def publish_map(self) -> None:
        """The voxelised global map, in the map frame (by the worker when it is busy)."""
        if not self._plock.acquire(blocking=False):
            self._map_due = True
            return
        try:
            pts = self.pipeline.global_map()
            stamp = round(self.pipeline.pose_t_s * NS)
        finally:
            self._plock.release()
        self._publish_map_points(pts, stamp)

    def _publish_map_points(self, pts: np.ndarray, stamp: int) -> None:
        if not len(pts):
            return
        loan = msgs.loan_pointcloud2(len(pts), stamp, self.cfg.map_frame)
        a = loan.array
        a["x"], a["y"], a["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        a["intensity"], a["t"] = 0.0, 0.0
        self.pubs["/slam/map"].publish_loan(loan)

    def _refresh_status(self, last_status: str = "") -> None:
        d = self.pipeline.diagnostics()
        self.status.update(
            {
                "mode": d["mode"],
                "degraded": d["degraded"],
                "reasons": ", ".join(d["reasons"]),
                "last_scan": last_status,
                "keyframes": d["keyframes"],
                "scan_ms_p50": f"{np.median(self.scan_ms):.1f}" if self.scan_ms else "",
                "extrinsics": "ok"
                if self.T_base_lidar is not None and self.T_base_imu is not None
                else "waiting for /tf_static",
                **self.counts,
                **{f"core {k}": v for k, v in d["counts"].items()},
            }
        )
        waiting = self.T_base_lidar is None
        self.level = WARN if (d["degraded"] or waiting) else OK
        reasons = ", ".join(d["reasons"])
        if waiting:
            self.message = "waiting for /tf_static"
        elif d["degraded"]:
            self.message = f"{d['mode']} (degraded{': ' + reasons if reasons else ''})"
        else:
            self.message = d["mode"]

    # -- saving ------------------------------------------------------------------------------
    def _write_pid(self) -> None:
        try:
            path = Path(self.cfg.pid_file)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"pid": os.getpid(), "out": str(self.out or "")}))
        except OSError as exc:
            self.log.warning("cannot write pid file %s: %s", self.cfg.pid_file, exc)

    def request_save(self) -> None:
        """Ask for a save at the next timer tick (signal-safe)."""
        self._save_requested.set()

    def _check_save(self) -> None:
        if self._save_requested.is_set():
            self._save_requested.clear()
            self.save()

    def save(self) -> list[Path]:
        """Write map and trajectory to the requested folder, else to ``--out``."""
        folder = self.out
        req = request_path(self.cfg.pid_file)
        if req.exists():
            try:
                folder = Path(req.read_text().strip())
                req.unlink()
            except OSError as exc:
                self.log.warning("unreadable save request %s: %s", req, exc)
        if folder is None:
            self.log.warning("save requested but there is no --out folder")
            return []
        with self._plock:
            files = save_outputs(self.pipeline, folder)
        self.counts["saves"] += 1
        (folder / "save.done").write_text(str(time.time_ns()))
        self.log.info("saved %s", ", ".join(str(f) for f in files))
        return files

    def spin(self) -> None:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGUSR1, lambda *_: self.request_save())
        super().spin()

    def on_close(self) -> None:
        self.stop_event.set()
        with self._frame_cond:
            self._frame_cond.notify_all()
        self._worker.join(timeout=5.0)
        self.log.info(
            "counts at exit: %s, core %s", self.counts, self.pipeline.diagnostics()["counts"]
        )
        if self.cfg.save_on_exit and self.out is not None:
            try:
                self.save()
            except OSError as exc:
                self.log.error("saving on exit failed: %s", exc)
        try:
            pid = json.loads(Path(self.cfg.pid_file).read_text()).get("pid")
            if pid == os.getpid():
                Path(self.cfg.pid_file).unlink()
        except (OSError, ValueError):
            pass


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-imu", action="store_true", help="LiDAR only (the IMU is ignored)")
    p.add_argument("--pid-file", default=None, help=f"default {DEFAULT_PID_FILE}")


def overrides(args: argparse.Namespace) -> dict[str, Any]:
    return {"pid_file": args.pid_file}


def main(argv: list[str] | None = None) -> int:
    """``python -m slam.node``: the slam process."""

    def build(cfg: Section, args: argparse.Namespace, bus_cfg: BusConfig) -> Node:
        assert isinstance(cfg, SlamNodeConfig)
        if args.no_imu:
            cfg = cfg.model_copy(
                update={"pipeline": cfg.pipeline.model_copy(update={"use_imu": False})}
            )
        return SlamNode(cfg, bus_cfg, out=args.out, use_sim_time=args.use_sim_time)

    return node_main("slam", SlamNodeConfig, build, argv, __doc__, add_arguments, overrides)


if __name__ == "__main__":
    exit_process(main())
