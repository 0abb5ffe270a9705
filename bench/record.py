"""What the recorder costs: CPU and memory while the bus carries every topic at nominal rate.

A load process publishes the stack's traffic at the registry's rates (LiDAR 10 Hz x 20k points,
IMU and odometry 200 Hz, camera 10 Hz 640x480 RGB with its info, ground-truth odometry, semantic
and depth images, agents, the registered cloud, free space, the traversability map, local plan,
commands, /clock, /tf_static, /diagnostics). Against it, in turn:

- baseline: a null subscriber process (every topic subscribed at the Zenoh level, counted);
- the recorder writing an .rrd;
- the recorder writing an .rrd and the raw MCAP.

For each: CPU % of the subject process (100 = one core), its peak RSS, the LiDAR frames it got
of those sent, and (recorder) the dropped LiDAR frames it reports in /diagnostics.

    python bench/record.py [--seconds 10] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stack import msgs  # noqa: E402
from stack.bus import Bus, BusConfig, parse_attachment  # noqa: E402

LIDAR_POINTS = 20_000
H, W = 480, 640
TICK_HZ = 200


# ---------------------------------------------------------------------------------------------
# roles run as their own processes


def run_load(endpoint: str, report: Path, stop: threading.Event) -> None:
    """Publish the stack's traffic at nominal rates until ``stop``; counts go to ``report``."""
    rng = np.random.default_rng(0)
    bus = Bus("bench_load", BusConfig(connect=[endpoint]))
    topics = [
        "/lidar/points", "/imu/data", "/camera/image_raw", "/camera/camera_info", "/odom",
        "/sim/ground_truth/odom", "/sim/ground_truth/semantic", "/sim/ground_truth/depth",
        "/sim/agents", "/clock", "/tf_static", "/slam/cloud_registered",
        "/perception/free_space", "/map/traversability", "/plan/local", "/cmd_vel",
        "/diagnostics",
    ]  # fmt: skip
    pubs = {t: bus.publisher(t) for t in topics}
    cloud = msgs.points_array(rng.normal(scale=10, size=(LIDAR_POINTS, 3)).astype(np.float32))
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    sem = rng.integers(0, 12, (H, W), dtype=np.uint8)
    depth = rng.random((H, W), dtype=np.float32) * 20
    free = rng.integers(0, 255, (H, W), dtype=np.uint8)
    layers = {"cost": rng.random((200, 200)), "elevation": rng.normal(size=(200, 200))}
    q = np.array([0.0, 0.0, 0.0, 1.0])
    CameraInfo = msgs.msg_class("sensor_msgs/msg/CameraInfo")
    ROI = msgs.msg_class("sensor_msgs/msg/RegionOfInterest")
    Clock = msgs.msg_class("rosgraph_msgs/msg/Clock")
    Agent = msgs.msg_class("curbside_msgs/msg/TrackedAgent")
    Agents = msgs.msg_class("curbside_msgs/msg/TrackedAgentArray")
    DiagArray = msgs.msg_class("diagnostic_msgs/msg/DiagnosticArray")
    DiagStatus = msgs.msg_class("diagnostic_msgs/msg/DiagnosticStatus")
    KV = msgs.msg_class("diagnostic_msgs/msg/KeyValue")
    k = np.array([500.0, 0, W / 2, 0, 500.0, H / 2, 0, 0, 1])
    sent = dict.fromkeys(topics, 0)
    time.sleep(1.0)  # routes
    t_start = time.monotonic()
    tick = 0
    while not stop.is_set():
        now = time.time_ns()
        pubs["/imu/data"].publish(msgs.to_imu(now, "imu", np.array([0, 0, 9.8]), np.zeros(3)))
        pose = np.array([tick * 1e-3, 0.0, 0.0])
        pubs["/odom"].publish(msgs.to_odometry(now, "map", "base_link", pose, q))
        sent["/imu/data"] += 1
        sent["/odom"] += 1
        if tick % 2 == 0:
            pubs["/clock"].publish(Clock(clock=msgs.ns_to_stamp(now)))
            sent["/clock"] += 1
        if tick % 4 == 0:
            pubs["/sim/ground_truth/odom"].publish(
                msgs.to_odometry(now, "map", "base_link", pose, q)
            )
            sent["/sim/ground_truth/odom"] += 1
        if tick % 10 == 0:
            pubs["/plan/local"].publish(msgs.to_path(now, "map", np.cumsum(np.ones((30, 3)), 0)))
            pubs["/cmd_vel"].publish(
                msgs.from_dict("geometry_msgs/msg/TwistStamped", {"twist": {"linear": {"x": 0.5}}})
            )
            sent["/plan/local"] += 1
            sent["/cmd_vel"] += 1
        if tick % 20 == 0:
            loan = msgs.loan_pointcloud2(LIDAR_POINTS, now, "lidar")
            loan.array[:] = cloud
            pubs["/lidar/points"].publish_loan(loan)
            loan = msgs.loan_pointcloud2(LIDAR_POINTS, now, "map")
            loan.array[:] = cloud
            pubs["/slam/cloud_registered"].publish_loan(loan)
            loan = msgs.loan_image(H, W, now, "camera_optical", "rgb8")
            loan.array[:] = rgb
            pubs["/camera/image_raw"].publish_loan(loan)
            pubs["/camera/camera_info"].publish(
                CameraInfo(
                    header=msgs.header(now, "camera_optical"), height=H, width=W,
                    distortion_model="plumb_bob", d=np.zeros(5), k=k, r=np.eye(3).ravel(),
                    p=np.zeros(12), binning_x=0, binning_y=0,
                    roi=ROI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
                )
            )  # fmt: skip
            pubs["/sim/ground_truth/semantic"].publish(
                msgs.to_image(sem, now, "camera_optical", "mono8")
            )
            pubs["/sim/ground_truth/depth"].publish(
                msgs.to_image(depth, now, "camera_optical", "32FC1")
            )
            pubs["/perception/free_space"].publish(
                msgs.to_image(free, now, "camera_optical", "mono8")
            )
            agents = [
                Agent(id=i, position=msgs.Point(x=float(i), y=1.0, z=0.0),
                      velocity=msgs.Vector3(x=0.5, y=0.0, z=0.0), radius=0.3,
                      prediction_dt=0.5, prediction=[])
                for i in range(15)
            ]  # fmt: skip
            pubs["/sim/agents"].publish(Agents(header=msgs.header(now, "map"), agents=agents))
            pubs["/map/traversability"].publish(
                msgs.to_grid_map(layers, 0.1, np.array([-10.0, -10.0]), now, "map")
            )
            for t in ("/lidar/points", "/slam/cloud_registered", "/camera/image_raw",
                      "/camera/camera_info", "/sim/ground_truth/semantic",
                      "/sim/ground_truth/depth", "/perception/free_space", "/sim/agents",
                      "/map/traversability"):  # fmt: skip
                sent[t] += 1
        if tick % TICK_HZ == 0:
            pubs["/tf_static"].publish(
                msgs.to_tf([("base_link", "lidar", np.array([0.0, 0, 0.5]), q)], now)
            )
            pubs["/diagnostics"].publish(
                DiagArray(
                    header=msgs.header(now, ""),
                    status=[DiagStatus(level=0, name="load", message="", hardware_id="",
                                       values=[KV(key="mpc solve_ms", value="10.0")])],
                )
            )  # fmt: skip
            sent["/tf_static"] += 1
            sent["/diagnostics"] += 1
        tick += 1
        delay = t_start + tick / TICK_HZ - time.monotonic()
        if delay > 0:
            stop.wait(delay)
    span = time.monotonic() - t_start
    report.write_text(json.dumps({"sent": sent, "seconds": span}))
    bus.close()


def run_null(endpoint: str, report: Path, stop: threading.Event) -> None:
    """Every topic subscribed at the Zenoh level, payloads copied out and counted."""
    bus = Bus("bench_null", BusConfig(connect=[endpoint]))
    counts: dict[str, int] = {}
    last_seq: dict[bytes, int] = {}
    lost = [0]
    subs = []
    for spec in msgs.TOPICS.values():
        if spec.service:
            continue

        def cb(sample, name: str = spec.name) -> None:
            sample.payload.to_bytes()
            counts[name] = counts.get(name, 0) + 1
            if name == "/lidar/points" and sample.attachment is not None:
                seq, _ts, gid = parse_attachment(sample.attachment.to_bytes())
                if gid in last_seq and seq > last_seq[gid] + 1:
                    lost[0] += seq - last_seq[gid] - 1
                last_seq[gid] = seq

        subs.append(bus.session.declare_subscriber(f"0/{spec.name.strip('/')}/*/*", cb))
    stop.wait()
    report.write_text(json.dumps({"received": counts, "lidar_lost": lost[0]}))
    for s in subs:
        s.undeclare()
    bus.close()


def _role_main(role: str, endpoint: str, report: Path) -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    (run_load if role == "load" else run_null)(endpoint, report, stop)
    return 0


# ---------------------------------------------------------------------------------------------
# orchestration


def _spawn(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, *args], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )


def _stop(proc: subprocess.Popen, timeout_s: float = 60) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _measure(proc: subprocess.Popen, seconds: float) -> tuple[float, float]:
    """(CPU % of one core over the window, peak RSS MiB sampled at 10 Hz)."""
    p = psutil.Process(proc.pid)
    t0 = p.cpu_times()
    w0 = time.monotonic()
    peak = 0.0
    while time.monotonic() - w0 < seconds:
        peak = max(peak, p.memory_info().rss / 2**20)
        time.sleep(0.1)
    t1 = p.cpu_times()
    cpu = (t1.user + t1.system - t0.user - t0.system) / (time.monotonic() - w0) * 100
    return cpu, peak


def run_case(name: str, endpoint: str, tmp: Path, seconds: float, mcap: bool) -> dict:
    from tqdm import tqdm

    load_report = tmp / f"{name}_load.json"
    subject_report = tmp / f"{name}_subject.json"
    if name == "null":
        subject = _spawn([__file__, "--role", "null", "--endpoint", endpoint,
                          "--report", str(subject_report)])  # fmt: skip
    else:
        cmd = ["-m", "stack.record", "-e", endpoint, "--rrd", str(tmp / f"{name}.rrd"),
               "--log-level", "WARNING"]  # fmt: skip
        if mcap:
            cmd += ["--mcap", str(tmp / f"{name}.mcap")]
        subject = _spawn(cmd)
    diag: list[dict[str, str]] = []
    with Bus("bench_watch", BusConfig(connect=[endpoint])) as bus:

        def on_diag(item) -> None:
            for s in item.message.status:
                if s.name == "recorder":
                    diag.append({kv.key: kv.value for kv in s.values})

        bus.subscriber("/diagnostics", on_diag)
        time.sleep(3.0)  # the subject's imports and subscriptions
        load = _spawn([__file__, "--role", "load", "--endpoint", endpoint,
                       "--report", str(load_report)])  # fmt: skip
        time.sleep(2.0)  # warm-up
        with tqdm(total=1, desc=name, file=sys.stderr, leave=False) as bar:
            cpu, rss = _measure(subject, seconds)
            bar.update(1)
        _stop(load)
        time.sleep(2.5)  # the last diagnostics
    _stop(subject)
    sent = json.loads(load_report.read_text())
    row = {
        "case": name,
        "cpu_pct": cpu,
        "rss_mib_peak": rss,
        "lidar_sent": sent["sent"]["/lidar/points"],
        "load_seconds": sent["seconds"],
        "imu_sent_hz": sent["sent"]["/imu/data"] / sent["seconds"],
        "lidar_sent_hz": sent["sent"]["/lidar/points"] / sent["seconds"],
    }
    if name == "null":
        rep = json.loads(subject_report.read_text())
        row["lidar_received"] = rep["received"].get("/lidar/points", 0)
        row["lidar_dropped"] = rep["lidar_lost"]
    else:
        last = diag[-1] if diag else {}
        row["lidar_dropped"] = int(last.get("recorder lidar_dropped_count", -1))
        row["lidar_received"] = None
        row["log_errors"] = int(last.get("recorder log_errors_count", -1))
        rrd = tmp / f"{name}.rrd"
        row["rrd_mib"] = rrd.stat().st_size / 2**20 if rrd.exists() else 0.0
        if mcap:
            m = tmp / f"{name}.mcap"
            row["mcap_mib"] = m.stat().st_size / 2**20 if m.exists() else 0.0
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="measurement window per case")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--role", choices=["load", "null"], default=None, help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--report", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.role:
        return _role_main(args.role, args.endpoint, args.report)

    from tests.conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _spawn(["-m", "stack.router", "-l", endpoint])
    time.sleep(1.0)
    rows = []
    try:
        with tempfile.TemporaryDirectory() as d:
            tmp = Path(d)
            for name, mcap in (("null", False), ("recorder", False), ("recorder+mcap", True)):
                rows.append(run_case(name, endpoint, tmp, args.seconds, mcap))
    finally:
        _stop(router)
    base = rows[0]
    print(f"recorder cost, {args.seconds:g} s window per case, {os.cpu_count()} CPUs")
    print(f"load: LiDAR {base['lidar_sent_hz']:.1f} Hz x {LIDAR_POINTS} pts, IMU "
          f"{base['imu_sent_hz']:.0f} Hz, camera 10 Hz {W}x{H} rgb8 + 16 other topics")  # fmt: skip
    print(f"{'case':<16}{'CPU %':>8}{'RSS MiB':>10}{'x CPU':>8}{'LiDAR sent':>12}"
          f"{'dropped':>9}{'rrd MiB':>9}{'mcap MiB':>10}")  # fmt: skip
    for r in rows:
        ratio = r["cpu_pct"] / base["cpu_pct"] if base["cpu_pct"] > 0 else float("nan")
        print(
            f"{r['case']:<16}{r['cpu_pct']:>8.1f}{r['rss_mib_peak']:>10.0f}{ratio:>8.2f}"
            f"{r['lidar_sent']:>12}{r['lidar_dropped']:>9}"
            f"{r.get('rrd_mib', 0.0):>9.1f}{r.get('mcap_mib', 0.0):>10.1f}"
        )
    if args.json:
        out = {"seconds": args.seconds}
        for r in rows:
            key = r["case"].replace("+", "_")
            out[f"{key}_cpu_pct"] = round(r["cpu_pct"], 2)
            out[f"{key}_rss_mib_peak"] = round(r["rss_mib_peak"], 1)
            out[f"{key}_lidar_sent_count"] = r["lidar_sent"]
            out[f"{key}_lidar_dropped_count"] = r["lidar_dropped"]
            out[f"{key}_lidar_sent_hz"] = round(r["lidar_sent_hz"], 2)
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
