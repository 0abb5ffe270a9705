"""Free space from the trimmed student alone, and blended with the ground the teacher names.

The perception node runs the teacher on the frames it finds objects in; the regions the teacher
calls ground (sidewalk, road, curb, grass) then give their pixels' free-space probability,
blended with the student's at ``teacher_ground_weight`` (``perception.node.blend_ground``).
This measures, in one run, what that does to free-space IoU against ground truth:

- simulator frames from the start of each ``--scenarios`` scenario, the robot turned on the
  spot to each of ``--headings`` (crowd left out; ``stack.drivers.sim.first_frames.start_views``),
  sky ignored; per scenario and pooled;
- CamVid val (real street frames, road + pavement, unlabelled ignored; the first
  ``--camvid-limit`` frames), where the student was trained and the teacher was not.

Rows: data set; columns: IoU of the student alone and blended at each ``--weights``.

    .venv/bin/python bench/free_space_ground.py [--camvid-limit 40] [--student ONNX] [--json]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

SCENARIOS = (
    "campus_crowd",
    "campus_dense",
    "demo_red_door",
    "high_curbs_goal",
    "narrow_sidewalks",
    "street_light_crowd",
)
log = logging.getLogger("bench.free_space_ground")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    p.add_argument("--headings", nargs="+", type=float, default=[0, 60, 120, 180, 240, 300])
    p.add_argument("--weights", nargs="+", type=float, default=[0.5, 0.7, 1.0])
    p.add_argument("--camvid-limit", type=int, default=40, help="CamVid val frames (0: none)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--student",
        type=Path,
        default=None,
        help="student ONNX graph (default: the perception node's, data/models/student_trimmed)",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    if any(not 0.0 <= w <= 1.0 for w in args.weights):
        p.error(f"--weights must lie in [0, 1], got {args.weights}")
    if args.student is not None and not args.student.is_file():
        p.error(f"--student {args.student}: no such file")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")

    from stack.drivers.sim.first_frames import start_views

    with tempfile.TemporaryDirectory() as tmp:
        log.info("rendering %d views of %d scenarios", len(args.headings), len(args.scenarios))
        views = start_views(args.scenarios, Path(tmp), args.headings)

    import torch

    from perception.distill import free_space_iou, load_camvid
    from perception.merge import ground_free_image
    from perception.node import TEACHER_FREE_WORDS, PerceptionNodeConfig, _load_models, blend_ground
    from perception.vocabulary import GROUND_WORDS
    from stack.drivers.sim.classes import FREE_SPACE_IDS, SKY_ID
    from stack.paths import data_root

    torch.set_num_threads(args.threads)
    cfg = PerceptionNodeConfig(onnx_threads=args.threads)
    if args.student is not None:
        cfg = cfg.model_copy(update={"student_onnx": str(args.student)})
    models = _load_models(cfg)
    if models["student"] is None:
        raise SystemExit(f"no student at {cfg.student_onnx}")
    vocab = list(dict.fromkeys(cfg.vocabulary))

    def ground_of(img: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            pred = models["teacher"].predict_regions(img, models["vocab_emb"])
        return ground_free_image(pred, vocab, img.shape[:2], TEACHER_FREE_WORDS, GROUND_WORDS)

    def evaluate(images: np.ndarray, free: np.ndarray, valid: np.ndarray) -> dict[str, float]:
        maps: dict[str, list[np.ndarray]] = {"student": []}
        maps.update({f"{w:g}": [] for w in args.weights})
        for img in images:
            student = models["student"].run(img)[0]
            ground = ground_of(img)
            maps["student"].append(student)
            for w in args.weights:
                maps[f"{w:g}"].append(blend_ground(student, ground, w))
        return {k: free_space_iou(np.stack(v) > 0.5, free, valid) for k, v in maps.items()}

    rows: list[tuple[str, int, dict[str, float]]] = []
    pooled = ([], [], [])
    for name in args.scenarios:
        rgb, sem = views[name]["rgb"], views[name]["semantic"]
        free, valid = np.isin(sem, list(FREE_SPACE_IDS)), sem != SKY_ID
        rows.append((f"sim {name}", len(rgb), evaluate(rgb, free, valid)))
        for acc, a in zip(pooled, (rgb, free, valid), strict=True):
            acc.append(a)
        log.info("%s done", name)
    sim_all = [np.concatenate(a) for a in pooled]
    rows.append(("sim, pooled", len(sim_all[0]), evaluate(*sim_all)))
    camvid = None
    if args.camvid_limit > 0:
        if not (data_root() / "camvid" / "val").exists():
            log.warning("no CamVid val under %s: its row is left out", data_root())
        else:
            val = load_camvid("val", None, limit=args.camvid_limit)
            camvid = evaluate(val.images, val.free, val.valid)
            rows.append(("CamVid val", len(val.images), camvid))

    cols = ["student"] + [f"{w:g}" for w in args.weights]
    head = f"{'data':28s}{'frames':>7s}{'student':>9s}" + "".join(
        f"{'blend ' + c:>12s}" for c in cols[1:]
    )
    print(
        f"Free-space IoU: the student ({Path(cfg.student_onnx or '').name}) alone, and blended "
        "with the teacher's ground"
    )
    print(
        f"(teacher_ground_weight); {len(args.headings)} headings per scenario start; load "
        + "/".join(f"{v:.2f}" for v in os.getloadavg())
    )
    print(head)
    print("-" * len(head))
    for name, n, r in rows:
        print(
            f"{name:28s}{n:>7d}"
            + "".join(f"{r[c]:>9.3f}" if c == "student" else f"{r[c]:>12.3f}" for c in cols)
        )
    if args.json:
        out: dict[str, float | int] = {"sim_frames": len(sim_all[0])}
        sim_pooled = rows[len(args.scenarios)][2]
        for c in cols:
            key = "student" if c == "student" else f"blend_{c}"
            out[f"sim_free_space_iou_{key}"] = round(sim_pooled[c], 4)
            if camvid is not None:
                out[f"camvid_free_space_iou_{key}"] = round(camvid[c], 4)
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
