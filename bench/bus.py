"""Bus latency and throughput against raw zenoh-python, measured in the same run.

Two processes on loopback through a router: a sender subprocess publishes at a fixed rate, this
process receives. "raw" is zenoh-python put/subscribe of an opaque payload of the same size as
our serialised message; "ours" is stack.bus: a ROS 2 message serialised to CDR, the rmw_zenoh
attachment, a decode on arrival into numpy views. Latency is one-way, from before serialisation
to after decoding (both processes share this machine's clock).

    python bench/bus.py [--quick] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stack import msgs
from stack.bus import Bus, BusConfig
from stack.launch import wait_for_port

PAYLOADS = {
    "1KiB image (32x32 mono8)": ("/camera/image_raw", "small"),
    "PointCloud2 120k pts": ("/lidar/points", "cloud"),
    "Image 640x480 rgb8": ("/camera/image_raw", "image"),
}
RAW_KEY = "bench/raw"
MODES = ["raw", "ours", "loan"]


def make_message(kind: str):
    rng = np.random.default_rng(0)
    if kind == "small":
        return msgs.to_image(rng.integers(0, 255, (32, 32), np.uint8), 0, "camera", "mono8")
    if kind == "cloud":
        xyz = rng.normal(size=(120_000, 3)).astype(np.float32)
        return msgs.to_pointcloud2(msgs.points_array(xyz), 0, "lidar")
    return msgs.to_image(rng.integers(0, 255, (480, 640, 3), np.uint8), 0, "camera", "rgb8")


def sender(args: argparse.Namespace) -> int:
    topic, kind = PAYLOADS[args.payload]
    spec = msgs.topic(topic)
    message = make_message(kind)
    size = len(msgs.encode(message, spec.type))
    with Bus("bench_sender", BusConfig(connect=[args.connect])) as bus:
        if args.mode == "ours":
            pub = bus.publisher(spec)

            def send() -> None:
                t = time.time_ns()
                message.header.stamp = msgs.ns_to_stamp(t)
                pub.publish(message, source_ts_ns=t)
        elif args.mode == "loan":
            pub = bus.publisher(spec)
            if spec.type.endswith("PointCloud2"):
                loan = msgs.loan_pointcloud2(message.width, 0, message.header.frame_id)
                loan.array[:] = msgs.from_pointcloud2(message)
            else:
                img = msgs.from_image(message)
                loan = msgs.loan_image(*img.shape[:2], 0, "camera", message.encoding)
                loan.array[:] = img

            def send() -> None:
                t = time.time_ns()
                loan.set_stamp(t)
                pub.publish_loan(loan, source_ts_ns=t)
        else:
            zpub = bus.session.declare_publisher(RAW_KEY)
            buf = bytearray(size)

            def send() -> None:
                buf[:8] = time.time_ns().to_bytes(8, "little")
                zpub.put(buf)

        time.sleep(1.0)  # discovery
        period = 1.0 / args.rate
        next_t = time.perf_counter()
        for _ in range(args.count):
            send()
            next_t += period
            time.sleep(max(0.0, next_t - time.perf_counter()))
        time.sleep(0.5)
    return 0


def _merge(parts: list[dict]) -> dict:
    lat = np.concatenate([p["latencies_ms"] for p in parts])
    return {
        "received": int(sum(p["received"] for p in parts)),
        "latency_ms_p50": float(np.percentile(lat, 50)) if len(lat) else float("nan"),
        "latency_ms_p99": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        "throughput_msg_s": float(np.mean([p["throughput_msg_s"] for p in parts])),
        "throughput_mb_s": float(np.mean([p["throughput_mb_s"] for p in parts])),
    }


def measure(endpoint: str, mode: str, payload: str, rate: float, count: int) -> dict[str, float]:
    topic, _kind = PAYLOADS[payload]
    spec = msgs.topic(topic)
    lat_ms: list[float] = []
    nbytes: list[int] = []
    times: list[float] = []
    lock = threading.Lock()
    with Bus("bench_receiver", BusConfig(connect=[endpoint])) as bus:
        if mode in ("ours", "loan"):

            def on_msg(item) -> None:
                # touch the data as a node would: a numpy view of the payload
                m = item.message
                arr = msgs.from_pointcloud2(m) if topic == "/lidar/points" else msgs.from_image(m)
                now = time.time_ns()
                with lock:
                    lat_ms.append((now - item.source_ts_ns) / 1e6)
                    nbytes.append(arr.nbytes)
                    times.append(time.monotonic())

            bus.subscriber(spec, on_msg)
        else:

            def on_raw(sample) -> None:
                data = sample.payload.to_bytes()
                sent = int.from_bytes(data[:8], "little")
                now = time.time_ns()
                with lock:
                    lat_ms.append((now - sent) / 1e6)
                    nbytes.append(len(data))
                    times.append(time.monotonic())

            bus.session.declare_subscriber(RAW_KEY, on_raw)
        cmd = [sys.executable, __file__, "--role", "sender", "--mode", mode, "--payload", payload]
        cmd += ["--rate", str(rate), "--count", str(count), "--connect", endpoint]
        subprocess.run(cmd, check=True, timeout=120)
        time.sleep(0.2)
    span = times[-1] - times[0] if len(times) > 1 else float("nan")
    lat = np.array(lat_ms)
    return {
        "received": len(lat),
        "latency_ms_p50": float(np.percentile(lat, 50)) if len(lat) else float("nan"),
        "latency_ms_p99": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        "throughput_msg_s": (len(times) - 1) / span if len(times) > 1 else 0.0,
        "throughput_mb_s": sum(nbytes[1:]) / span / 1e6 if len(times) > 1 else 0.0,
        "latencies_ms": lat,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--role", choices=["bench", "sender"], default="bench")
    p.add_argument("--mode", choices=MODES, default="ours")
    p.add_argument("--payload", choices=list(PAYLOADS), default="PointCloud2 120k pts")
    p.add_argument("--rate", type=float, default=10.0)
    p.add_argument("--count", type=int, default=100)
    p.add_argument("--connect", default="")
    p.add_argument("--quick", action="store_true", help="fewer samples per row")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds per mode and row")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.role == "sender":
        return sender(args)

    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    router = subprocess.Popen([sys.executable, "-m", "stack.router", "--listen", endpoint])
    rows = []
    try:
        if not wait_for_port(endpoint, 10):
            raise RuntimeError("router did not start")
        for payload in PAYLOADS:
            for rate in (10.0, 100.0):
                count = int(rate * (3 if args.quick else 10)) // args.rounds
                parts: dict[str, list[dict]] = {m: [] for m in MODES}
                # the modes alternate, round after round, so that drift in the machine's load
                # lands on all of them alike
                for k in range(args.rounds):
                    for mode in MODES:
                        print(f"{payload} at {rate:g} Hz, {mode}, round {k + 1}", file=sys.stderr)
                        parts[mode].append(measure(endpoint, mode, payload, rate, count))
                rows.append((payload, rate, {m: _merge(v) for m, v in parts.items()}))
    finally:
        router.terminate()
        router.wait(5)

    hdr = (
        f"{'payload':<26}{'rate':>6} | {'raw p50':>8}{'p99':>7}{'MB/s':>8} | "
        f"{'ours p50':>9}{'p99':>7}{'recv':>5} | {'loan p50':>9}{'p99':>7}{'recv':>5} | "
        f"{'ours/raw':>8}{'loan/raw':>9}"
    )
    print(hdr)
    print("-" * len(hdr))
    out_rows = []
    for payload, rate, res in rows:
        r, o, ln = res["raw"], res["ours"], res["loan"]
        ratio_o = o["latency_ms_p50"] / r["latency_ms_p50"]
        ratio_l = ln["latency_ms_p50"] / r["latency_ms_p50"]
        print(
            f"{payload:<26}{rate:>4g}Hz | {r['latency_ms_p50']:>8.3f}{r['latency_ms_p99']:>7.2f}"
            f"{r['throughput_mb_s']:>8.2f} | {o['latency_ms_p50']:>9.3f}{o['latency_ms_p99']:>7.2f}"
            f"{o['received']:>5d} | {ln['latency_ms_p50']:>9.3f}{ln['latency_ms_p99']:>7.2f}"
            f"{ln['received']:>5d} | {ratio_o:>8.2f}{ratio_l:>9.2f}"
        )
        sent = int(rate * (3 if args.quick else 10)) // args.rounds * args.rounds
        row = {"payload": payload, "rate_hz": rate, "sent": sent}
        for mode, res_m in (("raw", r), ("ours", o), ("loan", ln)):
            for k, v in res_m.items():
                row[f"{mode}_{k}"] = v
        row["ours_over_raw_p50_ratio"] = ratio_o
        row["loan_over_raw_p50_ratio"] = ratio_l
        out_rows.append(row)
    print(
        "one-way latency in ms over loopback through a router. ours: serialise per send; "
        "loan: serialised in place (how nodes publish clouds and images); ratios of p50"
    )
    cloud = [r for r in out_rows if r["payload"].startswith("PointCloud2")]
    summary = {
        "ours_over_raw_p50_ratio_max": max(r["ours_over_raw_p50_ratio"] for r in out_rows),
        "loan_over_raw_p50_ratio_max": max(r["loan_over_raw_p50_ratio"] for r in out_rows),
        "loan_over_raw_p50_ratio_median": statistics.median(
            r["loan_over_raw_p50_ratio"] for r in out_rows
        ),
        "cloud_loan_latency_ms_p50": max(r["loan_latency_ms_p50"] for r in cloud),
        "cloud_raw_latency_ms_p50": max(r["raw_latency_ms_p50"] for r in cloud),
    }
    print(
        f"loan/raw p50: median {summary['loan_over_raw_p50_ratio_median']:.2f}, worst "
        f"{summary['loan_over_raw_p50_ratio_max']:.2f}; 120k cloud p50: loan "
        f"{summary['cloud_loan_latency_ms_p50']:.3f} ms, "
        f"raw {summary['cloud_raw_latency_ms_p50']:.3f} ms"
    )
    if args.json:
        print(json.dumps({"rows": out_rows, **summary}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
