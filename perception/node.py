"""The perception process: camera frames in, free space and open-vocabulary objects out.

Consumes ``/camera/image_raw`` (rgb8 or bgr8) and ``/camera/camera_info``. Produces
``/perception/free_space`` (32FC1 probability of walkable ground per pixel, at camera rate, from
the trimmed student run with onnxruntime; the teacher's own free-space prompts when no student
is configured) and ``/perception/objects`` (instances with a bounding box, a mask, the label of
the best-matching query, a score and the region embedding in the text encoder's space, from the
teacher and merging, at ``objects_rate_hz``). A door's colour in its label is the one its pixels
show (``perception.colour``, ``colour_from_pixels``).

The vocabulary is configurable and free-text queries can be added at run time on
``--query TEXT``; every object keeps its embedding, so the planner can match any later phrase.
Frames queue in a ring: when the teacher is slower than the camera the newest frame wins and the
skipped ones are counted, never processed late.
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from perception.colour import mask_colour, recolour_label
from perception.text import (
    FREE_SPACE_INDICES,
    FREE_SPACE_PROMPTS,
    TextEncoderConfig,
    embed_vocabulary,
    load_text_encoder,
)
from perception.vocabulary import DEFAULT_VOCABULARY, GROUND_WORDS, NOT_OBJECTS
from stack import msgs
from stack.bus import BusConfig
from stack.config import Section, load_section
from stack.node import WARN, Node, base_parser, exit_process, node_main
from stack.paths import MODELS_DIR

ObjectDetection = msgs.msg_class("curbside_msgs/msg/ObjectDetection")
ObjectDetectionArray = msgs.msg_class("curbside_msgs/msg/ObjectDetectionArray")


class PerceptionNodeConfig(Section):
    teacher: str = "teacher"  # a name in data/models/ or a path
    student_onnx: str | None = str(MODELS_DIR / "student_trimmed.onnx")  # None -> teacher
    student_work_width_px: int | None = Field(160, ge=16)
    onnx_threads: int = Field(1, ge=1)
    objects_rate_hz: float = Field(2.0, gt=0)
    vocabulary: list[str] = Field(default_factory=lambda: list(DEFAULT_VOCABULARY))
    min_object_score: float = Field(0.3, ge=0, le=1)
    min_object_area_px: int = Field(150, ge=1)
    # Name an object's colour from its pixels (``perception.colour``) where the vocabulary
    # names its kind in colours: the teacher often calls a blue door "door", or a door the
    # colour of the wall beside it.
    colour_from_pixels: bool = True
    # On the frames the teacher runs on (for objects), the regions it calls ground (sidewalk,
    # road, curb, grass) give the free space of their pixels, blended with the student's at
    # this weight (0: the student alone, the default). The student, trained on campus_loop,
    # read campus_crowd's light grey walkway to a door as 0.2-0.6 free, the teacher's regions
    # as sidewalk, and the mapper made the walkway a lawn. bench/free_space_ground.py: at 0.5
    # free-space IoU rises from 0.799 to 0.879 on 36 views of six scenarios' starts but falls
    # from 0.873 to 0.843 on CamVid val (real streets, where the student is the better one),
    # and with it the demo's robot chose a pose nearer the door and stood wedged on the way
    # (a timeout, where at 0 it arrives in 5.2 s). Off until the student is trained on more.
    teacher_ground_weight: float = Field(0.0, ge=0, le=1)
    text_encoder: TextEncoderConfig = TextEncoderConfig()
    torch_threads: int = Field(1, ge=1)


#: ground words whose regions the teacher calls free (``teacher_ground_weight``)
TEACHER_FREE_WORDS: tuple[str, ...] = ("sidewalk", "road")


def blend_ground(free: np.ndarray, ground: np.ndarray, weight: float) -> np.ndarray:
    """The student's free space ``free`` (H, W) with the teacher's ``ground`` (H, W, NaN where
    the teacher saw no ground) blended in at ``weight``."""
    if ground.shape != free.shape:
        raise ValueError(f"teacher ground {ground.shape} does not match free space {free.shape}")
    seen = np.isfinite(ground)
    out = free.astype(np.float32, copy=True)
    out[seen] = (1.0 - weight) * out[seen] + weight * ground[seen]
    return out


#: models built ahead by ``warm_up`` in a warm spare (stack.standby), keyed by the config's JSON:
#: the constructor takes them from here instead of loading them after the takeover
_WARM: dict[str, dict[str, Any]] = {}
#: the blank frame ``warm_up`` runs the models on (rows, columns): the robot's camera size
WARM_FRAME_HW = (480, 640)


def _load_models(cfg: PerceptionNodeConfig) -> dict[str, Any]:
    """The text encoder, the teacher, the embedded vocabulary and the ONNX student of ``cfg``."""
    import torch

    from perception.vlm import load_teacher

    encoder = load_text_encoder(cfg.text_encoder)
    teacher, _meta = load_teacher(cfg.teacher)
    vocabulary = list(dict.fromkeys(cfg.vocabulary))
    student, missing = None, False
    if cfg.student_onnx:
        path = Path(cfg.student_onnx)
        if path.exists():
            from perception.export import OnnxRunnerConfig, OnnxStudent

            student = OnnxStudent(
                OnnxRunnerConfig(
                    model_path=str(path),
                    intra_op_threads=cfg.onnx_threads,
                    work_width_px=cfg.student_work_width_px,
                )
            )
        else:
            missing = True
    return {
        "encoder": encoder,
        "teacher": teacher,
        "vocab_emb": embed_vocabulary(encoder, vocabulary),
        "free_emb": torch.from_numpy(embed_vocabulary(encoder, FREE_SPACE_PROMPTS)),
        "student": student,
        "student_missing": missing,
    }


class PerceptionNode(Node):
    def __init__(self, cfg: PerceptionNodeConfig, bus_cfg: BusConfig, use_sim_time: bool) -> None:
        self._t_start = time.monotonic()  # for the start-up timeline in the log
        super().__init__("perception", bus_cfg, use_sim_time)
        import torch

        torch.set_num_threads(cfg.torch_threads)
        self.cfg = cfg
        t_bus = time.monotonic()
        warm = _WARM.pop(cfg.model_dump_json(), None)  # built ahead by warm_up, in a spare
        self.models_warm = warm is not None
        models = warm if warm is not None else _load_models(cfg)
        self.log.debug(
            "bus session %.2f s, models %s %.2f s",
            t_bus - self._t_start,
            "warm" if self.models_warm else "loaded",
            time.monotonic() - t_bus,
        )
        self.encoder = models["encoder"]
        self.teacher = models["teacher"]
        self.vocabulary = list(dict.fromkeys(cfg.vocabulary))
        self.vocab_emb = models["vocab_emb"]
        self.free_emb = models["free_emb"]
        self.student = models["student"]
        if models["student_missing"]:
            self.log.warning(
                "student %s not found: free space comes from the teacher", cfg.student_onnx
            )
        self._frame: tuple[int, str, np.ndarray] | None = None
        self._cond = threading.Condition()
        self._last_objects_ns = -(10**18)
        self._first_frame_s: float | None = None  # wall s from the start to the first frame
        self.skipped = 0
        self.ground_frames = 0  # frames whose free space the teacher's ground corrected
        self.free_ms: list[float] = []
        self.objects_ms: list[float] = []
        # the camera first: in lockstep the simulator holds each frame for the answer of a
        # /perception/free_space publisher it knows, so that publisher must see every frame sent
        # after it is known (the frames before it the simulator does not wait for)
        self.image_in = self.subscribe("/camera/image_raw", self._on_image, max_age_s=1.0)
        self.subscribe("/camera/camera_info", None, max_age_s=2.0)
        self.free_pub = self.publisher("/perception/free_space")
        self.obj_pub = self.publisher("/perception/objects")
        self._worker = threading.Thread(target=self._work, name="perception", daemon=True)
        self._worker.start()

    def on_close(self) -> None:
        with self._cond:
            self._cond.notify_all()
        self._worker.join(timeout=1.0)  # a frame in the teacher finishes, nothing new starts

    def add_query(self, text: str) -> None:
        """Add a free-text query to the vocabulary (objects are then labelled with it too)."""
        text = text.strip()
        if text and text not in self.vocabulary:
            self.vocabulary.append(text)
            self.vocab_emb = embed_vocabulary(self.encoder, self.vocabulary)

    def _on_image(self, m: Any) -> None:
        img = msgs.from_image(m)
        if m.encoding == "bgr8":
            img = img[..., ::-1]
        elif m.encoding != "rgb8":
            raise ValueError(f"unsupported camera encoding {m.encoding}")
        with self._cond:
            if self._first_frame_s is None:
                self._first_frame_s = time.monotonic() - self._t_start
                self.log.debug("first camera frame %.2f s after the start", self._first_frame_s)
            if self._frame is not None:
                self.skipped += 1
            self._frame = (msgs.stamp_to_ns(m.header.stamp), m.header.frame_id, img.copy())
            self._cond.notify()

    def _work(self) -> None:
        while not self.stop_event.is_set():
            with self._cond:
                if not self._cond.wait_for(lambda: self._frame is not None, timeout=0.2):
                    continue
                stamp, frame_id, img = self._frame  # type: ignore[misc]
                self._frame = None
            try:
                self.process(stamp, frame_id, img)
            except Exception as exc:  # a bad frame never stops the process
                self._count_handler_error("/camera/image_raw", exc)

    def free_space(self, img: np.ndarray) -> np.ndarray:
        if self.student is not None:
            free, _ = self.student.run(img)
            return free
        import torch

        from perception.vlm import free_space_probability

        x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0
        with torch.no_grad():
            p = free_space_probability(self.teacher, x, self.free_emb, FREE_SPACE_INDICES)
        return p[0].numpy().astype(np.float32)

    def detect(self, img: np.ndarray) -> tuple[list[Any], np.ndarray | None]:
        """The objects of one frame, and the free-space probability of the pixels the teacher
        calls ground ((H, W), NaN elsewhere; None with ``teacher_ground_weight`` 0)."""
        import torch

        from perception.merge import ground_free_image, merge_regions

        with torch.no_grad():
            pred = self.teacher.predict_regions(img, self.vocab_emb)
        # segment_objects' merge, on the prediction the ground below is painted from too
        objects, _ = merge_regions(pred.labels, pred.logits, pred.embeddings, self.vocabulary)
        scale = pred.scale
        h, w = img.shape[:2]
        ground = None
        if self.cfg.teacher_ground_weight > 0:
            ground = ground_free_image(
                pred, self.vocabulary, (h, w), TEACHER_FREE_WORDS, GROUND_WORDS
            )
        out = []
        for o in objects:
            if o.label in NOT_OBJECTS or o.score < self.cfg.min_object_score:
                continue
            x0, y0, x1, y1 = (round(v / scale) for v in o.bbox_xyxy)
            x0, y0, x1, y1 = (
                max(0, x0),
                max(0, y0),
                min(w, max(x1, x0 + 1)),
                min(h, max(y1, y0 + 1)),
            )
            if (x1 - x0) * (y1 - y0) < self.cfg.min_object_area_px:
                continue
            # the mask at input resolution, cropped to the box (nearest-neighbour upsampling)
            ys = np.minimum((np.arange(y0, y1) * scale).astype(int), o.mask.shape[0] - 1)
            xs = np.minimum((np.arange(x0, x1) * scale).astype(int), o.mask.shape[1] - 1)
            crop = (o.mask[np.ix_(ys, xs)] * 255).astype(np.uint8)
            label = o.label
            if self.cfg.colour_from_pixels:
                colour, _ = mask_colour(img[y0:y1, x0:x1], crop > 127)
                label = recolour_label(label, colour, self.vocabulary)
            out.append(
                ObjectDetection(
                    id=int(o.id),
                    label=label,
                    score=float(o.score),
                    x_min=x0,
                    y_min=y0,
                    x_max=x1,
                    y_max=y1,
                    mask=msgs.to_image(crop, 0, "camera_optical", "mono8"),
                    embedding=np.asarray(o.embedding, np.float32),
                )
            )
        return out, ground

    def process(self, stamp: int, frame_id: str, img: np.ndarray) -> None:
        t0 = time.perf_counter()
        free = self.free_space(img)
        self.free_ms.append((time.perf_counter() - t0) * 1e3)
        dets = None
        if (stamp - self._last_objects_ns) / 1e9 >= 1.0 / self.cfg.objects_rate_hz:
            # the teacher first, so that its ground corrects this frame's free space
            t1 = time.perf_counter()
            dets, ground = self.detect(img)
            self.objects_ms.append((time.perf_counter() - t1) * 1e3)
            if ground is not None:
                free = blend_ground(free, ground, self.cfg.teacher_ground_weight)
                self.ground_frames += 1
        self.free_pub.publish(msgs.to_image(free, stamp, frame_id, "32FC1"))
        if len(self.free_ms) == 1:  # the start-up timeline: how long until this node was at work
            self.log.info(
                "first free space %.2f s after the start (first frame at %.2f s, %.0f ms; "
                "models %s)",
                time.monotonic() - self._t_start,
                self._first_frame_s or 0.0,
                self.free_ms[0],
                "from the warm-up" if self.models_warm else "loaded",
            )
        if dets is not None:
            self.obj_pub.publish(
                ObjectDetectionArray(
                    header=msgs.header(stamp, frame_id),
                    detections=dets,
                    vocabulary=list(self.vocabulary),
                )
            )
            self._last_objects_ns = stamp
        with self.lock:
            self.status["free_space_ms_p50"] = f"{np.median(self.free_ms[-50:]):.1f}"
            if self.objects_ms:
                self.status["objects_ms_p50"] = f"{np.median(self.objects_ms[-20:]):.1f}"
            self.status["frames_skipped"] = self.skipped
            self.status["free_space_teacher_ground_frames"] = self.ground_frames
            self.status["student"] = "onnx" if self.student is not None else "teacher"
            self.level = WARN if self.student is None else 0


def warm_up(argv: list[str] | None = None) -> None:
    """Load the models this process's arguments name and run them once on a blank frame.

    The hook a warm spare calls after its imports (``stack.standby``), with the process's own
    arguments: the text encoder, the teacher and the ONNX student go into ``_WARM``, which the
    constructor takes after the takeover, and one inference of each on a blank camera-sized frame
    makes the lazy initialisation (onnxruntime's first run, torch's kernels) happen now. Without
    it a restarted perception spent seconds (tens on a loaded machine) on all of that before its
    first /perception/free_space.
    """
    import torch

    from perception.merge import segment_objects
    from perception.vlm import free_space_probability

    p = base_parser("perception", __doc__)
    add_arguments(p)
    args, _unknown = p.parse_known_args(argv)
    cfg = load_section(PerceptionNodeConfig, args.params, key="perception")
    if args.teacher_only:
        cfg = cfg.model_copy(update={"student_onnx": None})
    torch.set_num_threads(cfg.torch_threads)
    models = _load_models(cfg)
    blank = np.zeros((*WARM_FRAME_HW, 3), np.uint8)
    with torch.no_grad():
        if models["student"] is not None:
            models["student"].run(blank)
        else:
            x = torch.from_numpy(blank).permute(2, 0, 1)[None].float()
            free_space_probability(models["teacher"], x, models["free_emb"], FREE_SPACE_INDICES)
        vocabulary = list(dict.fromkeys(cfg.vocabulary))
        segment_objects(models["teacher"], blank, vocabulary, models["vocab_emb"])
    _WARM[cfg.model_dump_json()] = models


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--query", action="append", default=[], help="extra free-text query")
    p.add_argument("--teacher-only", action="store_true", help="free space from the teacher")


def main(argv: list[str] | None = None) -> int:
    def build(cfg: Section, args: argparse.Namespace, bus_cfg: BusConfig) -> Node:
        assert isinstance(cfg, PerceptionNodeConfig)
        if args.teacher_only:
            cfg = cfg.model_copy(update={"student_onnx": None})
        node = PerceptionNode(cfg, bus_cfg, args.use_sim_time)
        for q in args.query:
            node.add_query(q)
        return node

    return node_main("perception", PerceptionNodeConfig, build, argv, __doc__, add_arguments)


if __name__ == "__main__":
    exit_process(main())
