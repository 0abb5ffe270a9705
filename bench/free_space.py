"""Free-space benchmark: the analogue of the paper's Tables I and II, measured in one run.

Rows: the teacher, the distilled student, the trimmed student (Algorithm 1) and a student trained
directly on labels (supervised reference). Columns: free-space IoU on held-out simulator worlds
(``--sim-dir``, repeatable, pixels pooled) and on CamVid val (road + pavement, unlabelled
ignored), on frames resized to ``--eval-size`` (default 160x120, the students' training and
working resolution); parameters; GFLOPs (2 x multiply-accumulates) of the network at its
working resolution for a 640x480 frame; latency p50 for a 640x480 and a 1280x720 *input frame*,
with torch and with onnxruntime (CPU EP).

A student's latency is the whole path the perception node runs (``OnnxStudent.run``): uint8
frame -> resize to ``--work-width`` (aspect kept) -> network -> softmax -> free-space map
upsampled back to the frame size; the torch column runs the same path with the torch model.
``--work-width 0`` runs the network on the full frame instead. The teacher runs on the full
frame (torch only). Latencies are measured with the models taking turns in short blocks (a
warm-up call, then ``--block`` timed calls) so that load from other processes affects every row
alike while each model runs warm, as in the node; the load average is printed. The last lines
compare trimmed vs distilled.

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
    evaluate_free_space,
    free_space_iou,
    load_camvid,
    load_sim_export,
    load_teacher,
    to_tensor,
)
from perception.export import (
    OnnxRunnerConfig,
    OnnxStudent,
    export_onnx,
    to_network_input,
    upsample_bilinear,
)
from perception.student import (
    FreeSpaceStudent,
    free_space_probability,
    load_student,
    student_prompts,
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
    model: FreeSpaceStudent, image: np.ndarray, work_width: int | None
) -> np.ndarray:
    """The node's path (resize, network, softmax, free map upsampled) with the torch model."""
    h, w = image.shape[:2]
    with torch.inference_mode():
        logits = model(torch.from_numpy(to_network_input(image, work_width)))
        free = free_space_probability(logits, model.free_indices).numpy()
    return upsample_bilinear(free, h, w) if free.shape[1:] != (h, w) else free


def _native_iou(
    teacher: Callable[[torch.Tensor], torch.Tensor],
    native: FrameSet | list[FrameSet],
    small: FrameSet,
    free: list[int],
) -> float:
    """Free-space IoU of a model run on native frames, its output resized to ``small``'s size."""
    parts = native if isinstance(native, list) else [native]
    h, w = small.images.shape[1:3]
    probs = []
    for part in parts:
        for i in range(0, len(part), 2):
            with torch.inference_mode():
                logits = teacher(to_tensor(part.images[i : i + 2]))
            probs.append(free_space_probability(logits, free).numpy())
    prob = upsample_bilinear(np.concatenate(probs), h, w) if probs else np.zeros((0, h, w))
    return free_space_iou(prob > 0.5, small.free, small.valid)


def _load() -> str:
    return "/".join(f"{v:.2f}" for v in os.getloadavg())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--models-dir", type=Path, default=MODELS_DIR)
    p.add_argument("--teacher", type=Path, default=None, help="default: MODELS_DIR/teacher.pt")
    p.add_argument("--sim-dir", type=Path, action="append", default=[], help="held-out export")
    p.add_argument("--camvid-limit", type=int, default=None)
    p.add_argument(
        "--eval-size",
        type=int,
        nargs=2,
        default=(160, 120),
        metavar=("W", "H"),
        help="IoU resolution (the students' training resolution); 0 0 = native",
    )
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
    students: dict[str, FreeSpaceStudent] = {}
    onnx: dict[str, OnnxStudent] = {}
    info: dict[str, dict] = {}
    teacher_path = args.teacher or args.models_dir / "teacher.pt"
    if teacher_path.exists():
        import perception.vlm as vlm

        teacher = load_teacher(teacher_path, prompts)
        t, _ = vlm.load_teacher(teacher_path)
        info["teacher"] = {"params": sum(p.numel() for p in t.parameters()), "gflops": None}
    for kind in STUDENTS:
        ckpt = args.models_dir / f"student_{kind}.pt"
        if not ckpt.exists():
            print(f"# {ckpt} not found: row skipped", file=sys.stderr)
            continue
        model, _ = load_student(ckpt)
        students[kind] = model
        net_w = ww or 640
        macs, params = count_macs(model, round(480 * net_w / 640), net_w)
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

    size = tuple(args.eval_size) if all(args.eval_size) else None
    val = load_camvid("val", size, limit=args.camvid_limit)
    sim: FrameSet | None = None
    if args.sim_dir:
        parts = [load_sim_export(d, size) for d in args.sim_dir]
        sim = FrameSet(
            images=np.concatenate([f.images for f in parts]),
            free=np.concatenate([f.free for f in parts]),
            valid=np.concatenate([f.valid for f in parts]),
        )
    if teacher is not None:  # the teacher sees native frames (it resizes to its own width)
        val_n = load_camvid("val", None, limit=args.camvid_limit)
        info["teacher"]["iou_camvid"] = _native_iou(teacher, val_n, val, free)
        info["teacher"]["iou_sim"] = None
        if sim is not None:
            sim_n = [load_sim_export(d, None) for d in args.sim_dir]
            info["teacher"]["iou_sim"] = _native_iou(teacher, sim_n, sim, free)
    for name, fn in tqdm(students.items(), desc="IoU", file=sys.stderr, leave=False):
        info[name]["iou_camvid"] = evaluate_free_space(fn, val, free, batch_size=2)
        info[name]["iou_sim"] = (
            evaluate_free_space(fn, sim, free, batch_size=2) if sim is not None else None
        )

    rng = np.random.default_rng(0)
    for h, w in SIZES:
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        fns: dict[str, Callable[[], object]] = {}
        if teacher is not None and not args.no_teacher_latency:
            x = torch.from_numpy(to_network_input(img, None))
            fns["teacher"] = lambda x=x: teacher(x)
        for n, m in students.items():
            fns[n] = lambda m=m, img=img: _torch_student_path(m, img, ww)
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
    # the network alone at its working size (what trimming changes), for reference
    net_hw = (round(480 * (ww or 640) / 640), ww or 640)
    xn = rng.random((1, 3, *net_hw), dtype=np.float32)
    fns = {n: (lambda r=r: r.logits(xn)) for n, r in onnx.items()}
    res = _interleaved(fns, args.repeats, "onnxruntime network only", block=args.block)
    for n, (p50, _, c50) in res.items():
        info[n]["ort_net_ms_p50"] = p50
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
        f"  IoU on frames at {val.images.shape[2]}x{val.images.shape[1]}: CamVid val {len(val)}"
        f" frames, sim {len(sim) if sim is not None else 0} frames"
        f" ({', '.join(d.name for d in args.sim_dir) or 'no sim export given: n/a'})"
    )
    print(
        f"  latency p50 per input frame (ms): students = resize to {work} + network + softmax +"
        f" free map upsampled to the frame;\n  teacher = full frame (also for its IoU);"
        f" torch p50 of {args.torch_repeats}, onnxruntime p50 of {args.repeats} runs,\n  models"
        f" taking turns in blocks of {args.block} (torch {min(5, args.block)}) after a warm-up"
        f" call;\n  'ort 640 cpu' = process CPU time of the same calls;"
        f" GFLOPs of the network at {work}; 'ort net' = network alone at {work}"
    )
    head = (
        f"{'model':<11}{'IoU sim':>8}{'IoU CamVid':>11}{'params M':>9}{'GFLOPs':>8}"
        f"{'torch 640':>10}{'torch 1280':>11}{'ort 640':>9}{'ort 1280':>9}{'ort net':>8}"
        f"{'ort FPS 640':>12}{'ort 640 cpu':>12}"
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
            f"{f(1000 / ort640 if ort640 else None, '.1f'):>12}"
            f"{f(r.get('ort_640x480_cpu_ms_p50'), '.2f'):>12}"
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
        print("\ntrimmed vs distilled (same input, same runtime, same run):")
        for key in ("torch_640x480", "torch_1280x720", "ort_640x480", "ort_1280x720", "ort_net"):
            ratio = d[f"{key}_ms_p50"] / t[f"{key}_ms_p50"]
            summary[f"latency_ratio_{key}"] = ratio
            print(f"  latency ratio {key:<15} {ratio:6.2f}x  (target >= 7.5x)")
        for key in ("ort_640x480", "ort_net"):
            ratio = d[f"{key}_cpu_ms_p50"] / t[f"{key}_cpu_ms_p50"]
            summary[f"cpu_time_ratio_{key}"] = ratio
            print(f"  CPU-time ratio {key:<14} {ratio:6.2f}x  (process CPU time, same calls)")
        for key in ("iou_camvid", "iou_sim"):
            if d.get(key) is not None:
                loss = (d[key] - t[key]) / d[key]
                summary[f"relative_{key}_loss"] = loss
                print(f"  relative {key} loss    {100 * loss:6.2f}%  (target <= 5%)")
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
