"""Free-space benchmark: the analogue of the paper's Tables I and II, measured in one run.

Rows: the teacher, the distilled student, the trimmed student (Algorithm 1) and a student trained
directly on CamVid labels (supervised reference). Columns: free-space IoU on held-out simulator
worlds (when a sim export is given) and on CamVid val (road + pavement, unlabelled ignored), at
the students' training resolution 160x120 by default (``--eval-size``); parameters; GFLOPs
(2 x multiply-accumulates) at 640x480;
latency p50 at 640x480 and 1280x720 with torch and with onnxruntime (CPU EP). Latencies of all
models are measured interleaved (one frame of each model in turn) so that load from other
processes on the machine affects every row alike. The last lines compare trimmed vs distilled.

    .venv/bin/python bench/free_space.py [--sim-dir DIR] [--threads 2] [--json]
"""

from __future__ import annotations

import argparse
import json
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
    evaluate_free_space,
    load_camvid,
    load_sim_export,
    load_teacher,
)
from perception.export import OnnxRunnerConfig, OnnxStudent, export_onnx
from perception.student import load_student, student_prompts
from perception.trim import count_macs
from stack.paths import MODELS_DIR

SIZES = ((480, 640), (720, 1280))
STUDENTS = ("distilled", "trimmed", "supervised")


def _interleaved_p50(
    fns: dict[str, Callable[[], object]], repeats: int, desc: str
) -> dict[str, tuple[float, float]]:
    """(p50, p99) ms per function, one call of each in turn per repetition, after a warm-up."""
    for f in fns.values():
        f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in tqdm(range(repeats), desc=desc, file=sys.stderr, leave=False):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            times[k].append((time.perf_counter() - t) * 1e3)
    return {k: (float(np.median(v)), float(np.percentile(v, 99))) for k, v in times.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--models-dir", type=Path, default=MODELS_DIR)
    p.add_argument("--teacher", type=Path, default=None, help="default: MODELS_DIR/teacher.pt")
    p.add_argument("--sim-dir", type=Path, default=None, help="held-out sim export")
    p.add_argument("--camvid-limit", type=int, default=None)
    p.add_argument(
        "--eval-size",
        type=int,
        nargs=2,
        default=(160, 120),
        metavar=("W", "H"),
        help="IoU resolution (the students' training resolution); 0 0 = native",
    )
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    prompts, free = student_prompts()

    models: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {}
    onnx: dict[str, OnnxStudent] = {}
    info: dict[str, dict] = {}
    teacher_path = args.teacher or args.models_dir / "teacher.pt"
    if teacher_path.exists():
        models["teacher"] = load_teacher(teacher_path, prompts)
        info["teacher"] = {"params": None, "gflops": None}
    for kind in STUDENTS:
        ckpt = args.models_dir / f"student_{kind}.pt"
        if not ckpt.exists():
            print(f"# {ckpt} not found: row skipped", file=sys.stderr)
            continue
        model, _ = load_student(ckpt)
        models[kind] = model
        macs, params = count_macs(model, 480, 640)
        info[kind] = {"params": params, "gflops": 2 * macs / 1e9}
        onnx_path = ckpt.with_suffix(".onnx")
        if not onnx_path.exists():
            export_onnx(model, onnx_path)
        onnx[kind] = OnnxStudent(
            OnnxRunnerConfig(model_path=str(onnx_path), intra_op_threads=args.threads)
        )
    if "teacher" in models:
        import perception.vlm as vlm

        t, _ = vlm.load_teacher(teacher_path)
        info["teacher"]["params"] = sum(p.numel() for p in t.parameters())

    size = tuple(args.eval_size) if all(args.eval_size) else None
    val = load_camvid("val", size, limit=args.camvid_limit)
    sim: FrameSet | None = None
    if args.sim_dir is not None:
        sim = load_sim_export(args.sim_dir, size)
    for name, fn in tqdm(models.items(), desc="IoU", file=sys.stderr, leave=False):
        info[name]["iou_camvid"] = evaluate_free_space(fn, val, free, batch_size=2)
        info[name]["iou_sim"] = (
            evaluate_free_space(fn, sim, free, batch_size=2) if sim is not None else None
        )

    for h, w in SIZES:
        x = torch.rand(1, 3, h, w)
        xn = x.numpy()

        def torch_fn(m: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor = x) -> object:
            with torch.inference_mode():
                return m(x)

        fns = {n: (lambda m=m: torch_fn(m)) for n, m in models.items()}
        res = _interleaved_p50(fns, args.repeats, f"torch {w}x{h}")
        for n, (p50, p99) in res.items():
            info[n][f"torch_{w}x{h}_ms_p50"] = p50
            info[n][f"torch_{w}x{h}_ms_p99"] = p99
        fns = {n: (lambda r=r, xn=xn: r.logits(xn)) for n, r in onnx.items()}
        res = _interleaved_p50(fns, args.repeats, f"onnxruntime {w}x{h}")
        for n, (p50, p99) in res.items():
            info[n][f"ort_{w}x{h}_ms_p50"] = p50
            info[n][f"ort_{w}x{h}_ms_p99"] = p99

    def f(v: float | None, fmt: str) -> str:
        return "n/a" if v is None or (isinstance(v, float) and np.isnan(v)) else format(v, fmt)

    print(
        f"Free-space benchmark ({args.threads} threads, p50 of {args.repeats} interleaved runs;"
        f" IoU at {val.images.shape[2]}x{val.images.shape[1]} on {len(val)} CamVid val frames"
        f"{'' if sim is not None else '; no sim export given: sim IoU n/a'})"
    )
    head = (
        f"{'model':<11}{'IoU sim':>8}{'IoU CamVid':>11}{'params M':>9}{'GFLOPs':>8}"
        f"{'torch 640':>10}{'torch 1280':>11}{'ort 640':>9}{'ort 1280':>9}{'ort FPS':>8}"
    )
    print(head)
    print("-" * len(head))
    for n, r in info.items():
        ort640 = r.get("ort_640x480_ms_p50")
        print(
            f"{n:<11}{f(r.get('iou_sim'), '.3f'):>8}{f(r.get('iou_camvid'), '.3f'):>11}"
            f"{f(r['params'] / 1e6 if r['params'] else None, '.3f'):>9}"
            f"{f(r['gflops'], '.2f'):>8}"
            f"{f(r.get('torch_640x480_ms_p50'), '.1f'):>10}"
            f"{f(r.get('torch_1280x720_ms_p50'), '.1f'):>11}"
            f"{f(ort640, '.1f'):>9}{f(r.get('ort_1280x720_ms_p50'), '.1f'):>9}"
            f"{f(1000 / ort640 if ort640 else None, '.1f'):>8}"
        )
    summary: dict[str, object] = {"threads": args.threads, "repeats": args.repeats}
    for n, r in info.items():
        for k, v in r.items():
            summary[f"{n}_{k}"] = v
    if "distilled" in info and "trimmed" in info:
        d, t = info["distilled"], info["trimmed"]
        print("\ntrimmed vs distilled:")
        for key in ("torch_640x480", "torch_1280x720", "ort_640x480", "ort_1280x720"):
            ratio = d[f"{key}_ms_p50"] / t[f"{key}_ms_p50"]
            summary[f"latency_ratio_{key}"] = ratio
            print(f"  latency ratio {key:<15} {ratio:6.2f}x  (target >= 7.5x)")
        for key in ("iou_camvid", "iou_sim"):
            if d.get(key) is not None:
                loss = (d[key] - t[key]) / d[key]
                summary[f"relative_{key}_loss"] = loss
                print(f"  relative {key} loss    {100 * loss:6.2f}%  (target <= 5%)")
        summary["flops_ratio"] = d["gflops"] / t["gflops"]
        fps = 1000 / t["ort_640x480_ms_p50"]
        summary["trimmed_ort_640x480_fps"] = fps
        print(
            f"  FLOPs ratio {summary['flops_ratio']:.2f}x; trimmed onnxruntime at 640x480: "
            f"{fps:.1f} FPS (target >= 30)"
        )
    if args.json:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
