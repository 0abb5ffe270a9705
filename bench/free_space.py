"""Free-space benchmark: the analogue of the paper's Tables I and II, measured in one run.

Rows: the teacher, the distilled student, the trimmed student (Algorithm 1) and a student trained
directly on labels (supervised reference). Columns: free-space IoU on held-out simulator worlds
(``--sim-dir``, repeatable, pixels pooled) and on CamVid val (road + pavement, unlabelled
ignored), at the frames' native resolution (640x480 sim, 480x360 CamVid), each student through
its deployed onnxruntime path; parameters; GFLOPs (2 x multiply-accumulates) of the network at
its 160x120 working size; latency p50 for a 640x480 and a 1280x720 *input frame*, with torch and
with onnxruntime (CPU EP), and of the network alone.

End to end ("torch 640", "ort 640", ...) is the whole path the perception node runs
(``OnnxStudent.run``): uint8 frame -> integer-stride subsampling to ``--work-width`` (stride 4 at
640, 8 at 1280) -> the exported graph (cast + normalisation, network, class softmax at the head's
resolution, free-space mass upsampled to the working size) -> free-space map repeated back to the
frame size (nearest, integer strides); the torch columns run the same path with the torch
module of the graph. "ort net" is the bare network (float (1, 3, 120, 160) in, logits out, as
exported by ``onnx_bytes``), what trimming changes. The teacher runs on the full frame (torch
only). Latencies are measured with the models taking turns in short blocks (a warm-up call,
then ``--block`` timed calls) so that load from other processes affects every row alike while
each model runs warm, as in the node; process CPU time is reported beside wall time, and the
load average is printed. The last lines compare trimmed vs distilled, end to end and network
alone, each ratio named by what it divides.

    .venv/bin/python bench/free_space.py --sim-dir DIR [--sim-dir DIR ...] [--threads 1] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from perception.distill import (
    FrameSet,
    free_space_iou,
    load_camvid,
    load_sim_export,
    load_teacher,
    to_tensor,
)
from perception.export import (
    DeployGraph,
    OnnxRunnerConfig,
    OnnxStudent,
    export_onnx,
    onnx_bytes,
    upsample_nearest,
)
from perception.student import (
    frame_stride,
    free_space_probability,
    load_student,
    student_prompts,
    subsample_frame,
)
from perception.trim import count_macs
from stack.paths import MODELS_DIR

SIZES = ((480, 640), (720, 1280))
STUDENTS = ("distilled", "trimmed", "supervised")


def _interleaved(
    fns: dict[str, Callable[[], object]], repeats: int, desc: str, block: int = 10
) -> dict[str, tuple[float, float, float]]:
    """(wall p50, wall p99, process CPU time p50) ms per function over ``repeats`` calls.

    CPU time (``time.process_time``, all threads of this process) is what a call costs without
    the time slices other processes take from it on the shared CPU; with one thread it is what
    an idle machine's wall-clock latency would be.

    Models take turns in blocks: each turn is one untimed warm-up call and then ``block`` timed
    calls of the same model. Load from other processes is thus shared by every row (turns
    alternate), while each model runs warm, as in the node, which calls one model repeatedly
    (calling a 8 MB model in between evicts a small model's weights from the cache).
    """
    times: dict[str, list[float]] = {k: [] for k in fns}
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    n_turns = max(1, -(-repeats // block))
    for turn in tqdm(range(n_turns), desc=desc, file=sys.stderr, leave=False):
        for k, f in fns.items():
            f()
            for _ in range(min(block, repeats - turn * block)):
                c, t = time.process_time(), time.perf_counter()
                f()
                times[k].append((time.perf_counter() - t) * 1e3)
                cpu[k].append((time.process_time() - c) * 1e3)
    return {
        k: (float(np.median(v)), float(np.percentile(v, 99)), float(np.median(cpu[k])))
        for k, v in times.items()
    }


def _torch_student_path(
    graph: DeployGraph, image: np.ndarray, work_width: int | None
) -> np.ndarray:
    """The node's path (subsample, graph, free map repeated to the frame) with torch."""
    h, w = image.shape[:2]
    stride = frame_stride(w, work_width)
    frame = torch.from_numpy(np.ascontiguousarray(subsample_frame(image, stride))[None])
    with torch.inference_mode():
        free, _ = graph(frame)
    return upsample_nearest(free[0].numpy(), stride, h, w)


def _iou(predict: Callable[[np.ndarray], np.ndarray], frames: FrameSet, batch: int = 1) -> float:
    """Pooled free-space IoU of ``predict`` (uint8 (B, H, W, 3) -> probability (B, H, W))."""
    probs = [predict(frames.images[i : i + batch]) for i in range(0, len(frames), batch)]
    return free_space_iou(np.concatenate(probs) > 0.5, frames.free, frames.valid)


def _teacher_free(teacher: Callable[[torch.Tensor], torch.Tensor], free: list[int]):
    def fn(images: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return free_space_probability(teacher(to_tensor(images)), free).numpy()

    return fn


def _load() -> str:
    return "/".join(f"{v:.2f}" for v in os.getloadavg())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--models-dir", type=Path, default=MODELS_DIR)
    p.add_argument("--teacher", type=Path, default=None, help="default: MODELS_DIR/teacher.pt")
    p.add_argument("--sim-dir", type=Path, action="append", default=[], help="held-out export")
    p.add_argument("--camvid-limit", type=int, default=None)
    p.add_argument("--work-width", type=int, default=160, help="students' width; 0 = frame's")
    p.add_argument("--threads", type=int, default=1, help="torch and onnxruntime threads")
    p.add_argument("--repeats", type=int, default=100, help="onnxruntime repetitions")
    p.add_argument("--torch-repeats", type=int, default=15)
    p.add_argument("--block", type=int, default=10, help="timed calls per model turn")
    p.add_argument("--no-teacher-latency", action="store_true")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    prompts, free = student_prompts()
    ww = args.work_width or None
    load_start = _load()

    teacher = None
    graphs: dict[str, DeployGraph] = {}
    onnx: dict[str, OnnxStudent] = {}
    nets: dict[str, object] = {}
    info: dict[str, dict] = {}
    teacher_path = args.teacher or args.models_dir / "teacher.pt"
    if teacher_path.exists():
        import perception.vlm as vlm

        teacher = load_teacher(teacher_path, prompts)
        t, _ = vlm.load_teacher(teacher_path)
        # the teacher's FLOPs are its backbone's on the full frame (the per-region heads and the
        # image-space proposals are not network layers Torch-Pruning can count)
        teacher_macs, _ = count_macs(t.backbone, 480, 640)
        info["teacher"] = {
            "params": sum(p.numel() for p in t.parameters()),
            "gflops": 2 * teacher_macs / 1e9,
        }
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = args.threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    net_hw = (round(480 * (ww or 640) / 640), ww or 640)
    for kind in STUDENTS:
        ckpt = args.models_dir / f"student_{kind}.pt"
        if not ckpt.exists():
            print(f"# {ckpt} not found: row skipped", file=sys.stderr)
            continue
        model, _ = load_student(ckpt)
        graphs[kind] = DeployGraph(model).eval()
        macs, params = count_macs(model, *net_hw)
        info[kind] = {"params": params, "gflops": 2 * macs / 1e9}
        onnx_path = ckpt.with_suffix(".onnx")
        if not onnx_path.exists():
            export_onnx(model, onnx_path)
        onnx[kind] = OnnxStudent(
            OnnxRunnerConfig(
                model_path=str(onnx_path),
                intra_op_threads=args.threads,
                work_width_px=ww,
            )
        )
        nets[kind] = ort.InferenceSession(
            onnx_bytes(model, *net_hw), so, providers=["CPUExecutionProvider"]
        )

    # IoU at native resolution: students through their deployed onnxruntime path
    val = load_camvid("val", None, limit=args.camvid_limit)
    sim: FrameSet | None = None
    if args.sim_dir:
        parts = [load_sim_export(d, None) for d in args.sim_dir]
        sim = FrameSet(
            images=np.concatenate([f.images for f in parts]),
            free=np.concatenate([f.free for f in parts]),
            valid=np.concatenate([f.valid for f in parts]),
        )
    evals: dict[str, Callable[[np.ndarray], np.ndarray]] = {}
    if teacher is not None:
        evals["teacher"] = _teacher_free(teacher, free)
    for kind, r in onnx.items():
        evals[kind] = lambda imgs, r=r: np.stack([r.run(im)[0] for im in imgs])
    for name, fn in tqdm(evals.items(), desc="IoU", file=sys.stderr, leave=False):
        bs = 2 if name == "teacher" else 1
        info[name]["iou_camvid"] = _iou(fn, val, bs)
        info[name]["iou_sim"] = _iou(fn, sim, bs) if sim is not None else None

    rng = np.random.default_rng(0)
    for h, w in SIZES:
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        fns: dict[str, Callable[[], object]] = {}
        if teacher is not None and not args.no_teacher_latency:
            x = to_tensor(img[None])
            fns["teacher"] = lambda x=x: teacher(x)
        for n, g in graphs.items():
            fns[n] = lambda g=g, img=img: _torch_student_path(g, img, ww)
        res = _interleaved(fns, args.torch_repeats, f"torch {w}x{h}", block=min(5, args.block))
        for n, (p50, p99, c50) in res.items():
            info[n][f"torch_{w}x{h}_ms_p50"] = p50
            info[n][f"torch_{w}x{h}_ms_p99"] = p99
            info[n][f"torch_{w}x{h}_cpu_ms_p50"] = c50
        fns = {n: (lambda r=r, img=img: r.run(img)) for n, r in onnx.items()}
        res = _interleaved(fns, args.repeats, f"onnxruntime {w}x{h}", block=args.block)
        for n, (p50, p99, c50) in res.items():
            info[n][f"ort_{w}x{h}_ms_p50"] = p50
            info[n][f"ort_{w}x{h}_ms_p99"] = p99
            info[n][f"ort_{w}x{h}_cpu_ms_p50"] = c50
    # the bare network at its working size (float input, logits out): what trimming changes
    xn = rng.random((1, 3, *net_hw), dtype=np.float32)
    fns = {n: (lambda s=s: s.run(None, {"image": xn})) for n, s in nets.items()}
    res = _interleaved(fns, args.repeats, "onnxruntime network only", block=args.block)
    for n, (p50, p99, c50) in res.items():
        info[n]["ort_net_ms_p50"] = p50
        info[n]["ort_net_ms_p99"] = p99
        info[n]["ort_net_cpu_ms_p50"] = c50
    load_end = _load()

    def f(v: float | None, fmt: str) -> str:
        return "n/a" if v is None or (isinstance(v, float) and np.isnan(v)) else format(v, fmt)

    work = f"{net_hw[1]}x{net_hw[0]}"
    print(
        f"Free-space benchmark: {args.threads} thread(s); load average (1/5/15 min) "
        f"{load_start} at start, {load_end} at end; 2-core shared CPU"
    )
    print(
        f"  IoU at native resolution: CamVid val {len(val)} frames (480x360), sim"
        f" {len(sim) if sim is not None else 0} frames (640x480;"
        f" {', '.join(d.name for d in args.sim_dir) or 'no sim export given: n/a'});"
        f" students through onnxruntime run()"
    )
    print(
        f"  latency p50 (ms). End to end, per input frame: students = stride subsampling to"
        f" {work} + graph (cast/normalise,\n  network, softmax, free mass) + free map repeated"
        f" to the frame; teacher = full frame. 'ort net' = bare network at {work}\n  (float in,"
        f" logits out). torch p50 of {args.torch_repeats}, onnxruntime p50 of {args.repeats}"
        f" runs, models taking turns in blocks of\n  {args.block} (torch {min(5, args.block)})"
        f" after a warm-up call; 'cpu' = process CPU time of the same calls;\n  GFLOPs:"
        f" students at {work}, teacher backbone at 640x480"
    )
    head = (
        f"{'model':<11}{'IoU sim':>8}{'IoU CamVid':>11}{'params M':>9}{'GFLOPs':>8}"
        f"{'torch 640':>10}{'torch 1280':>11}{'ort 640':>9}{'ort 1280':>9}{'ort net':>8}"
        f"{'FPS 640':>8}{'cpu 640':>8}{'cpu net':>8}"
    )
    print(head)
    print("-" * len(head))
    for n, r in info.items():
        ort640 = r.get("ort_640x480_ms_p50")
        print(
            f"{n:<11}{f(r.get('iou_sim'), '.3f'):>8}{f(r.get('iou_camvid'), '.3f'):>11}"
            f"{f(r['params'] / 1e6 if r['params'] else None, '.3f'):>9}"
            f"{f(r['gflops'], '.3f'):>8}"
            f"{f(r.get('torch_640x480_ms_p50'), '.1f'):>10}"
            f"{f(r.get('torch_1280x720_ms_p50'), '.1f'):>11}"
            f"{f(ort640, '.2f'):>9}{f(r.get('ort_1280x720_ms_p50'), '.2f'):>9}"
            f"{f(r.get('ort_net_ms_p50'), '.2f'):>8}"
            f"{f(1000 / ort640 if ort640 else None, '.1f'):>8}"
            f"{f(r.get('ort_640x480_cpu_ms_p50'), '.2f'):>8}"
            f"{f(r.get('ort_net_cpu_ms_p50'), '.2f'):>8}"
        )
    summary: dict[str, object] = {
        "threads": args.threads,
        "block": args.block,
        "repeats": args.repeats,
        "torch_repeats": args.torch_repeats,
        "work_width_px": ww,
        "loadavg_start": load_start,
        "loadavg_end": load_end,
    }
    for n, r in info.items():
        for k, v in r.items():
            summary[f"{n}_{k}"] = v
    if "distilled" in info and "trimmed" in info:
        d, t = info["distilled"], info["trimmed"]
        print("\ntrimmed vs distilled (same input, same runtime, same run; p50 wall / p50 wall):")
        for key, what in (
            ("ort_640x480", "end to end, onnxruntime, 640x480 frame  <- the target's ratio"),
            ("ort_1280x720", "end to end, onnxruntime, 1280x720 frame"),
            ("torch_640x480", "end to end, torch, 640x480 frame"),
            ("torch_1280x720", "end to end, torch, 1280x720 frame"),
            ("ort_net", f"network alone, onnxruntime, {work}"),
        ):
            ratio = d[f"{key}_ms_p50"] / t[f"{key}_ms_p50"]
            summary[f"latency_ratio_{key}"] = ratio
            print(f"  latency ratio {ratio:6.2f}x  {what}  (target >= 7.5x)")
        for key, what in (("ort_640x480", "end to end, 640x480"), ("ort_net", "network alone")):
            ratio = d[f"{key}_cpu_ms_p50"] / t[f"{key}_cpu_ms_p50"]
            summary[f"cpu_time_ratio_{key}"] = ratio
            print(f"  CPU-time ratio {ratio:5.2f}x  onnxruntime, {what} (process CPU time)")
        for key in ("iou_camvid", "iou_sim"):
            if d.get(key) is not None:
                loss = (d[key] - t[key]) / d[key]
                summary[f"relative_{key}_loss"] = loss
                print(f"  relative {key} loss {100 * loss:6.2f}%  (target <= 5%)")
        summary["flops_ratio"] = d["gflops"] / t["gflops"]
        fps = 1000 / t["ort_640x480_ms_p50"]
        summary["trimmed_ort_640x480_fps"] = fps
        print(
            f"  FLOPs ratio {summary['flops_ratio']:.2f}x; trimmed onnxruntime, 640x480 input: "
            f"{fps:.1f} FPS (target >= 30)"
        )
    if args.json:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
