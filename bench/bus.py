"""Bus latency and throughput against raw zenoh-python, measured in the same run.

Two processes on loopback through a router: a sender subprocess publishes at a fixed rate, this
process receives in a Zenoh callback. Four ways of sending the same payload, interleaved round
after round so that drift in the machine's load lands on all of them alike:

- ``raw_tcp``: zenoh-python ``put`` of an opaque buffer of the serialised message's size, with
  shared memory off in both sessions (``transport/shared_memory/enabled: false``): the bytes go
  through the loopback socket.
- ``raw_shm``: the same, with shared memory on, and payloads of ``BusConfig.shm_threshold_bytes``
  or more copied into a ``zenoh.shm`` pool buffer and published as that buffer (small payloads
  are a plain ``put``). This is the transport our bus uses, so it is the baseline of the ratios.
- ``ours``: ``stack.bus``: the ROS 2 message serialised to CDR on every send, the rmw_zenoh
  attachment, decoded on arrival.
- ``loan``: ``stack.bus`` with the message serialised in place once (``msgs.loan_*``, how the
  nodes publish clouds and images); every send sets the stamp and publishes the buffer.

Both raw modes use our publisher options for the topic (``stack.bus.publisher_options``: the
congestion control and ``express`` of its QoS; sensor streams are best effort and express).
Each send first writes the payload's points or pixels afresh, as a producer that has just
computed them would (not timed: a sensor driver's or a filter's work, the same in every mode).
Latency is one-way: the sender reads the clock before it serialises or copies anything; the
receiver reads it after it has the payload as numpy (raw: ``to_bytes`` and ``np.frombuffer``;
ours: decode, then ``pointcloud2_view`` / ``from_image``). Both processes share this machine's
clock. The first samples of every round are not counted (warm-up of a fresh pair of sessions).

    python bench/bus.py [--quick] [--rounds N] [--json]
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
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from stack import msgs
from stack.bus import Bus, BusConfig, publisher_options, zenoh_config
from stack.launch import wait_for_port

PAYLOADS = {
    "1KiB image (32x32 mono8)": ("/camera/image_raw", "small"),
    "PointCloud2 120k pts (1.9 MB)": ("/lidar/points", "cloud"),
    "Image 640x480 rgb8": ("/camera/image_raw", "image"),
}
RAW_KEY = "bench/raw"
MODES = ["raw_tcp", "raw_shm", "ours", "loan"]
WARMUP = 3  # samples per round not counted
SHM_MIN = BusConfig().shm_threshold_bytes


def make_message(kind: str) -> Any:
    rng = np.random.default_rng(0)
    if kind == "small":
        return msgs.to_image(rng.integers(0, 255, (32, 32), np.uint8), 0, "camera", "mono8")
    if kind == "cloud":
        # KITTI's layout (x y z reflectance, float32): 120k points are a 64-beam sweep, 1.9 MB
        pts = np.zeros(120_000, msgs.XYZI_DTYPE)
        for name in msgs.XYZI_DTYPE.names:
            pts[name] = rng.normal(size=len(pts))
        return msgs.to_pointcloud2(pts, 0, "lidar")
    return msgs.to_image(rng.integers(0, 255, (480, 640, 3), np.uint8), 0, "camera", "rgb8")


def _raw_view(kind: str) -> Any:
    """For the raw receiver: the points or pixels of an opaque buffer laid out like our CDR."""
    message = make_message(kind)
    if kind == "cloud":
        n, step = message.width, msgs.XYZI_DTYPE.itemsize
        return lambda data: np.frombuffer(data, msgs.XYZI_DTYPE, n, len(data) - 1 - step * n)
    shape = msgs.from_image(message).shape
    size = int(np.prod(shape))
    return lambda data: np.frombuffer(data, np.uint8, size, len(data) - size).reshape(shape)


def raw_session(endpoint: str, shm: bool) -> zenoh.Session:
    conf = zenoh_config(BusConfig(connect=[endpoint]))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(shm))
    return zenoh.open(conf)


def sender(args: argparse.Namespace) -> int:
    topic, kind = PAYLOADS[args.payload]
    spec = msgs.topic(topic)
    message = make_message(kind)
    size = len(msgs.encode(message, spec.type))
    bulk = np.array(np.asarray(message.data, np.uint8))  # the points or pixels, a copy
    if args.mode.startswith("raw"):
        shm = args.mode == "raw_shm"
        session = raw_session(args.connect, shm)
        zpub = session.declare_publisher(RAW_KEY, **publisher_options(spec.qos))
        buf = bytearray(size)
        tail = 1 if kind == "cloud" else 0  # where our CDR puts the bulk: is_dense follows it
        target = np.frombuffer(buf, np.uint8, bulk.size, size - tail - bulk.size)
        pool: Any = None
        if shm and size >= SHM_MIN:
            import zenoh.shm as zshm

            provider = zshm.ShmProvider.default_backend(BusConfig().shm_pool_bytes)
            policy = zshm.GarbageCollect(zshm.JustAlloc(), zshm.Defragment())
            pool = (provider, policy)

        def send() -> None:
            buf[:8] = time.time_ns().to_bytes(8, "little")
            if pool is None:
                zpub.put(buf)
                return
            try:
                shm_buf = pool[0].alloc(size, pool[1])
            except zenoh.ZError:  # pool full (a slow receiver): the normal path, as ours does
                zpub.put(buf)
                return
            shm_buf[:] = buf
            zpub.put(shm_buf)

        close = session.close
    else:
        bus = Bus("bench_sender", BusConfig(connect=[args.connect]))
        pub = bus.publisher(spec)
        close = bus.close
        if args.mode == "ours":
            target = np.asarray(message.data)

            def send() -> None:
                t = time.time_ns()
                message.header.stamp = msgs.ns_to_stamp(t)
                pub.publish(message, source_ts_ns=t)
        else:
            if spec.type.endswith("PointCloud2"):
                points = msgs.pointcloud2_view(message)
                loan = msgs.loan_pointcloud2(len(points), 0, message.header.frame_id, points.dtype)
                loan.array[:] = points
            else:
                img = msgs.from_image(message)
                loan = msgs.loan_image(*img.shape[:2], 0, "camera", message.encoding)
                loan.array[:] = img
            target = loan.array.reshape(-1).view(np.uint8)

            def send() -> None:
                t = time.time_ns()
                loan.set_stamp(t)
                pub.publish_loan(loan, source_ts_ns=t)

    try:
        time.sleep(1.0)  # discovery, and the direct peer link
        period = 1.0 / args.rate
        next_t = time.perf_counter()
        for _ in range(args.count):
            # A producer publishes what it has just computed: write the bulk afresh (not
            # timed), so that the send starts from data in the cache as it would in a node.
            np.copyto(target, bulk)
            send()
            next_t += period
            time.sleep(max(0.0, next_t - time.perf_counter()))
        time.sleep(0.5)
    finally:
        close()
    return 0


def _stats(
    lat: np.ndarray, times: list[float], nbytes: list[int], shm: int | None
) -> dict[str, Any]:
    """Latency percentiles, throughput, and (raw modes) how many samples came as shm."""
    span = times[-1] - times[0] if len(times) > 1 else float("nan")
    return {
        "received": len(lat),
        "latency_ms_p50": float(np.percentile(lat, 50)) if len(lat) else float("nan"),
        "latency_ms_p99": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        "throughput_msg_s": (len(times) - 1) / span if len(times) > 1 else 0.0,
        "throughput_mb_s": sum(nbytes[1:]) / span / 1e6 if len(times) > 1 else 0.0,
        "shm_samples": shm,
    }


def measure(endpoint: str, mode: str, payload: str, rate: float, count: int) -> dict[str, Any]:
    topic, _kind = PAYLOADS[payload]
    spec = msgs.topic(topic)
    lat_ms: list[float] = []
    nbytes: list[int] = []
    times: list[float] = []
    shm = [0]
    lock = threading.Lock()
    if mode.startswith("raw"):
        session = raw_session(endpoint, mode == "raw_shm")
        close = session.close
        raw_view = _raw_view(_kind)

        def on_raw(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            arr = raw_view(data)  # the same numpy view a node gets, at a layout known a priori
            now = time.time_ns()
            sent = int.from_bytes(data[:8], "little")
            with lock:
                lat_ms.append((now - sent) / 1e6)
                nbytes.append(arr.nbytes)
                times.append(time.monotonic())
                shm[0] += sample.payload.as_shm() is not None

        session.declare_subscriber(RAW_KEY, on_raw)
    else:
        bus = Bus("bench_receiver", BusConfig(connect=[endpoint]))
        close = bus.close
        view = msgs.pointcloud2_view if topic == "/lidar/points" else msgs.from_image

        def on_msg(item: Any) -> None:
            arr = view(item.message)  # touch the data as a node would: a numpy view
            now = time.time_ns()
            with lock:
                lat_ms.append((now - item.source_ts_ns) / 1e6)
                nbytes.append(arr.nbytes)
                times.append(time.monotonic())

        bus.subscriber(spec, on_msg)
    try:
        cmd = [sys.executable, __file__, "--role", "sender", "--mode", mode, "--payload", payload]
        cmd += ["--rate", str(rate), "--count", str(count), "--connect", endpoint]
        subprocess.run(cmd, check=True, timeout=120)
        time.sleep(0.2)
    finally:
        close()
    with lock:
        seen_shm = shm[0] if mode.startswith("raw") else None  # ours: not observable here
        out = _stats(np.array(lat_ms[WARMUP:]), times[WARMUP:], nbytes[WARMUP:], seen_shm)
    out["latencies_ms"] = np.array(lat_ms[WARMUP:])
    return out


def _merge(parts: list[dict[str, Any]]) -> dict[str, Any]:
    lat = np.concatenate([p["latencies_ms"] for p in parts])
    shm = [p["shm_samples"] for p in parts]
    merged = _stats(lat, [0.0, 1.0], [0, 0], None if None in shm else sum(shm))
    merged["throughput_msg_s"] = float(np.mean([p["throughput_msg_s"] for p in parts]))
    merged["throughput_mb_s"] = float(np.mean([p["throughput_mb_s"] for p in parts]))
    return merged


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--role", choices=["bench", "sender"], default="bench")
    p.add_argument("--mode", choices=MODES, default="loan")
    p.add_argument("--payload", choices=list(PAYLOADS), default="PointCloud2 120k pts (1.9 MB)")
    p.add_argument("--rate", type=float, default=10.0)
    p.add_argument("--count", type=int, default=100)
    p.add_argument("--connect", default="")
    p.add_argument("--quick", action="store_true", help="fewer samples per row")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds per mode and row")
    p.add_argument("--only", action="append", default=[], metavar="TEXT", help="payload rows")
    p.add_argument("--rates", type=float, nargs="+", default=[10.0, 100.0], metavar="HZ")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.role == "sender":
        return sender(args)

    import socket

    from tqdm import tqdm

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    router = subprocess.Popen([sys.executable, "-m", "stack.router", "--listen", endpoint])
    seconds = 3 if args.quick else 10
    rows = []
    chosen = [pl for pl in PAYLOADS if not args.only or any(t in pl for t in args.only)]
    jobs = [(pl, rate) for pl in chosen for rate in args.rates]
    progress = tqdm(total=len(jobs) * args.rounds * len(MODES), file=sys.stderr, unit="run")
    try:
        if not wait_for_port(endpoint, 10):
            raise RuntimeError("router did not start")
        for payload, rate in jobs:
            count = int(rate * seconds) // args.rounds + WARMUP
            parts: dict[str, list[dict]] = {m: [] for m in MODES}
            for _ in range(args.rounds):
                for mode in MODES:
                    progress.set_description(f"{payload} {rate:g} Hz {mode}")
                    parts[mode].append(measure(endpoint, mode, payload, rate, count))
                    progress.update()
            rows.append((payload, rate, count - WARMUP, {m: _merge(v) for m, v in parts.items()}))
    finally:
        progress.close()
        router.terminate()
        router.wait(5)

    hdr = (
        f"{'payload':<30}{'rate':>6} | {'tcp p50':>8}{'p99':>7} | {'shm p50':>8}{'p99':>7}"
        f"{'MB/s':>7} | {'ours p50':>9}{'p99':>7} | {'loan p50':>9}{'p99':>7}{'recv':>5} | "
        f"{'ours/shm':>8}{'loan/shm':>9}{'loan/tcp':>9}"
    )
    print(hdr)
    print("-" * len(hdr))
    out_rows = []
    for payload, rate, per_round, res in rows:
        t, s, o, ln = res["raw_tcp"], res["raw_shm"], res["ours"], res["loan"]
        ratio_o = o["latency_ms_p50"] / s["latency_ms_p50"]
        ratio_l = ln["latency_ms_p50"] / s["latency_ms_p50"]
        ratio_lt = ln["latency_ms_p50"] / t["latency_ms_p50"]
        print(
            f"{payload:<30}{rate:>4g}Hz | {t['latency_ms_p50']:>8.3f}{t['latency_ms_p99']:>7.2f}"
            f" | {s['latency_ms_p50']:>8.3f}{s['latency_ms_p99']:>7.2f}{s['throughput_mb_s']:>7.1f}"
            f" | {o['latency_ms_p50']:>9.3f}{o['latency_ms_p99']:>7.2f}"
            f" | {ln['latency_ms_p50']:>9.3f}{ln['latency_ms_p99']:>7.2f}{ln['received']:>5d}"
            f" | {ratio_o:>8.2f}{ratio_l:>9.2f}{ratio_lt:>9.2f}"
        )
        row: dict[str, Any] = {"payload": payload, "rate_hz": rate, "sent": per_round * args.rounds}
        for mode, res_m in res.items():
            for k, v in res_m.items():
                row[f"{mode}_{k}"] = v
        row["ours_over_raw_shm_p50_ratio"] = ratio_o
        row["loan_over_raw_shm_p50_ratio"] = ratio_l
        row["loan_over_raw_tcp_p50_ratio"] = ratio_lt
        out_rows.append(row)
    print(
        "one-way latency in ms over loopback through a router, "
        f"{args.rounds} interleaved rounds per cell, {WARMUP} warm-up samples per round dropped.\n"
        "tcp: raw zenoh, shared memory off; shm: raw zenoh, payloads >= "
        f"{SHM_MIN // 1024} KiB through a zenoh.shm pool (our transport; MB/s is its "
        "throughput); both with our publisher QoS.\n"
        "ours: serialise per send; loan: serialised in place (how nodes publish clouds and "
        "images); ratios of p50; recv: samples counted per cell"
    )
    cloud = [r for r in out_rows if r["payload"].startswith("PointCloud2")]
    nan = float("nan")
    summary = {
        "ours_over_raw_shm_p50_ratio_max": max(r["ours_over_raw_shm_p50_ratio"] for r in out_rows),
        "loan_over_raw_shm_p50_ratio_max": max(r["loan_over_raw_shm_p50_ratio"] for r in out_rows),
        "loan_over_raw_shm_p50_ratio_median": statistics.median(
            r["loan_over_raw_shm_p50_ratio"] for r in out_rows
        ),
        "loan_over_raw_tcp_p50_ratio_max": max(r["loan_over_raw_tcp_p50_ratio"] for r in out_rows),
        **{
            f"cloud_{m}_latency_ms_p50": max((r[f"{m}_latency_ms_p50"] for r in cloud), default=nan)
            for m in ("loan", "raw_shm", "raw_tcp")
        },
    }
    print(
        f"loan/shm p50: median {summary['loan_over_raw_shm_p50_ratio_median']:.2f}, worst "
        f"{summary['loan_over_raw_shm_p50_ratio_max']:.2f}; ours/shm worst "
        f"{summary['ours_over_raw_shm_p50_ratio_max']:.2f}; 120k cloud p50 (worst rate): loan "
        f"{summary['cloud_loan_latency_ms_p50']:.3f} ms, raw shm "
        f"{summary['cloud_raw_shm_latency_ms_p50']:.3f} ms, raw tcp "
        f"{summary['cloud_raw_tcp_latency_ms_p50']:.3f} ms"
    )
    if args.json:
        print(json.dumps({"rows": out_rows, **summary}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
