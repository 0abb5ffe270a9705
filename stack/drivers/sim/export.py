"""Dataset export: ``curbside sim export --scenario S --frames N --out DIR``.

Runs a scenario as fast as possible (the built-in path follower drives the route; without a
route the robot wanders slowly) and writes every camera frame with its ground truth and captions
generated from it, in the layout of ``stack/drivers/sim/README.md``::

    DIR/classes.json  DIR/camera_info.json  DIR/meta.json  DIR/captions.jsonl
    DIR/images/NNNNNN.png (rgb8)  DIR/semantic/NNNNNN.png (uint8 class id)
    DIR/instance/NNNNNN.png (uint16 instance id)  DIR/depth/NNNNNN.npy (float32 m, +inf sky)

Captions name classes, colours, synonyms and spatial relations between visible objects ("the
red door left of the brown bench", "a tree behind the lamp post").
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

import stack.drivers.sim  # noqa: F401  (headless GL backend before mujoco loads)
from stack.config import ConfigError
from stack.drivers.sim.camera import CameraFrame, CameraInfo
from stack.drivers.sim.classes import CLASSES, GROUND_IDS, SKY_ID, class_by_id, class_by_name
from stack.drivers.sim.config import load_robot, load_scenario

__all__ = ["caption_frame", "main", "save_frame", "start_layout"]

log = logging.getLogger(__name__)
_STUFF = GROUND_IDS | {SKY_ID, 0}


def _phrase(
    cls: str, color: str, synonym: bool = False, rng: np.random.Generator | None = None
) -> str:
    c = class_by_name(cls)
    name = cls
    if synonym and c.synonyms and rng is not None:
        name = c.synonyms[int(rng.integers(len(c.synonyms)))]
    return f"{color} {name}".strip() if color else name


def caption_frame(
    frame: CameraFrame,
    colors: dict[int, str],
    rng: np.random.Generator,
    min_pixels: int = 300,
) -> tuple[list[str], list[dict]]:
    """Captions and object records of one frame from its semantic/instance/depth ground truth."""
    inst, sem, depth = frame.instance, frame.semantic, frame.depth_m
    if inst is None or sem is None or depth is None:
        raise ValueError("caption_frame needs a frame with ground truth")
    ids, counts = np.unique(inst, return_counts=True)
    objects, things = [], []
    for iid, n in zip(ids.tolist(), counts.tolist(), strict=True):
        if iid == 0 or n < min_pixels:
            continue
        mask = inst == iid
        cid = int(np.bincount(sem[mask]).argmax())
        cname = class_by_id(cid).name
        ys, xs = np.nonzero(mask)
        d = depth[mask]
        rec = {
            "instance": int(iid),
            "class": cname,
            "color": colors.get(int(iid), ""),
            "bbox_xyxy": [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1],
        }
        rec["caption"] = f"a {_phrase(cname, rec['color'])}"
        objects.append(rec)
        if cid not in _STUFF:
            fin = d[np.isfinite(d)]
            dist = float(np.median(fin)) if fin.size else float("inf")
            things.append((rec, float(xs.mean()), dist, n))
    captions: list[str] = []
    stuff = [o["class"] for o in objects if class_by_name(o["class"]).id in _STUFF]
    things.sort(key=lambda t: -t[3])
    names = [_phrase(t[0]["class"], t[0]["color"]) for t in things[:4]]
    if names:
        ground = stuff[0] if stuff else "campus"
        captions.append(f"a {ground} with " + ", ".join(f"a {n}" for n in names))
    for rec, *_ in things[:6]:
        captions.append(f"a {_phrase(rec['class'], rec['color'], synonym=True, rng=rng)}")
    width = inst.shape[1]
    for i in range(min(len(things), 5)):
        for j in range(i + 1, min(len(things), 5)):
            a, b = things[i], things[j]
            pa, pb = _phrase(a[0]["class"], a[0]["color"]), _phrase(b[0]["class"], b[0]["color"])
            if abs(a[1] - b[1]) > 0.1 * width:
                rel = "left of" if a[1] < b[1] else "right of"
                captions.append(f"the {pa} {rel} the {pb}")
            if np.isfinite(a[2]) and np.isfinite(b[2]) and abs(a[2] - b[2]) > 2.0:
                rel = "in front of" if a[2] < b[2] else "behind"
                captions.append(f"the {pa} {rel} the {pb}")
    for s in dict.fromkeys(stuff):
        captions.append(f"the {s}" if s != "sky" else "the sky")
    return captions, objects


def _save_png(path: Path, arr: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(np.ascontiguousarray(arr)).save(path)  # uint16 arrays become 16-bit PNGs


def start_layout(out: Path, info: CameraInfo) -> None:
    """The dataset folders and the files every frame shares: the class table, the camera."""
    for sub in ("images", "semantic", "instance", "depth"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    classes = [
        {"id": c.id, "name": c.name, "synonyms": list(c.synonyms), "free_space": c.free_space}
        for c in CLASSES
    ]
    (out / "classes.json").write_text(json.dumps(classes, indent=1))
    (out / "camera_info.json").write_text(json.dumps(info.as_dict()))


def save_frame(out: Path, name: str, frame: CameraFrame) -> None:
    """One frame's rgb, semantic and instance images and depth, under ``name``."""
    _save_png(out / "images" / f"{name}.png", frame.rgb)
    _save_png(out / "semantic" / f"{name}.png", frame.semantic)
    _save_png(out / "instance" / f"{name}.png", frame.instance)
    np.save(out / "depth" / f"{name}.npy", frame.depth_m)


def main(argv: Sequence[str] | None = None) -> int:
    """Export N camera frames of a scenario with ground truth and captions."""
    ap = argparse.ArgumentParser(prog="curbside sim export", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", required=True, help="scenario name or YAML path")
    ap.add_argument("--frames", type=int, required=True, help="number of camera frames to write")
    ap.add_argument("--out", required=True, type=Path, help="output folder")
    ap.add_argument("--every", type=int, default=1, help="keep every k-th camera frame")
    ap.add_argument("--robot", type=Path, default=None, help="robot YAML (config/robot.yaml)")
    ap.add_argument(
        "--turn-every",
        type=int,
        default=0,
        metavar="N",
        help="after every N frames written, stop and turn in place once round (frames are "
        "kept while it turns): views across the route (walkways, doors, lawns), not only "
        "along it; 0: never",
    )
    args = ap.parse_args(argv)
    from tqdm import tqdm

    from stack.drivers.sim.simulator import Simulator

    try:
        sc = load_scenario(args.scenario)
        rc = load_robot(args.robot)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.frames <= 0 or args.every <= 0:
        print("error: --frames and --every must be positive", file=sys.stderr)
        return 2
    if args.turn_every < 0:
        print("error: --turn-every must be 0 or positive", file=sys.stderr)
        return 2
    rc = rc.model_copy(
        update={
            "lidar": rc.lidar.model_copy(update={"enabled": False}),
            "camera": rc.camera.model_copy(update={"enabled": True, "ground_truth": True}),
        }
    )
    sim = Simulator(sc, rc)
    out: Path = args.out
    start_layout(out, sim.camera_info())
    colors = {i.id: i.color for i in sim.world.instances.values()}
    colors.update({int(k): c for k, c in zip(sim.crowd.ids, sim.crowd.colors, strict=True)})
    rng = np.random.default_rng(sc.seed)
    written, seen = 0, 0
    turn_rate_radps = 0.6
    turn_left_s = 0.0  # of the turn in place under way
    next_turn = args.turn_every
    bar = tqdm(total=args.frames, desc=f"export {sc.name}", unit="frame", file=sys.stderr)
    with (out / "captions.jsonl").open("w") as cap:
        while written < args.frames:
            if args.turn_every and written >= next_turn and turn_left_s <= 0.0:
                turn_left_s = 2.0 * np.pi / turn_rate_radps
                next_turn = written + args.turn_every
            if turn_left_s > 0.0:
                cmd = (0.0, turn_rate_radps)
                turn_left_s -= sim.control_ns * 1e-9
            elif sim.follower is not None:
                cmd = sim.route_command() if not sim.route_done else (0.0, 0.6)
            else:
                cmd = (0.4, 0.15)
            for frame in sim.step(cmd).camera:
                seen += 1
                if (seen - 1) % args.every or written >= args.frames:
                    continue
                name = f"{written:06d}"
                save_frame(out, name, frame)
                captions, objects = caption_frame(frame, colors, rng)
                p, q = sim.pose()  # at the end of the tick that rendered the frame
                yaw = float(np.angle(np.exp(2j * np.arctan2(q[3], q[0]))))  # in (-pi, pi]
                pose = [round(float(p[0]), 3), round(float(p[1]), 3), round(yaw, 4)]
                line = {"frame": name, "captions": captions, "objects": objects, "pose": pose}
                cap.write(json.dumps(line) + "\n")
                written += 1
                bar.update(1)
    bar.close()
    meta = {
        "scenario": sc.name,
        "world": sc.world,
        "seed": sc.seed,
        "frames": written,
        "every": args.every,
        "turn_every": args.turn_every,
        "created_by": "stack.drivers.sim.export",
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    sim.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
