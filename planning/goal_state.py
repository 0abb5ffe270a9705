"""The planner's active goal, kept in a small file so that a restarted planner resumes it.

The supervisor restarts a planner that died (``kill -9``, a crash); without this the new process
would start idle and the robot would stand still with its delivery forgotten. The planner writes
the goal it is pursuing (id, text, resolved target pose in the map frame, status) whenever it
accepts or ends one, atomically (write then rename, so a kill mid-write leaves the old file), and
on start resumes an active goal saved less than ``max_age_s`` ago. An older file is ignored: the
map frame and the world may have changed since, and a stale delivery must not start by itself.
A goal that ended is saved as ended and never resumed; the id counter survives either way, so a
resumed or a new goal never reuses an id a client is following.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

__all__ = ["SavedGoal", "load_goal", "save_goal"]

log = logging.getLogger(__name__)
VERSION = 1


@dataclass
class SavedGoal:
    """What a planner needs to take a goal up again."""

    goal_id: int
    next_goal_id: int
    text: str
    label: str
    pose: tuple[float, float, float]  # (x, y, yaw) in the map frame
    started_ns: int  # node clock (sim time on a simulator)
    active: bool
    saved_wall_s: float  # wall time of the save: how recent it is across a restart
    start_pose: tuple[float, float, float] | None = None  # for "come back"
    object_id: int | None = None  # the object map's id of the target (None: the start)
    object_xy: tuple[float, float] | None = None  # where the target was when the pose was made
    pose_checked: bool = True  # False: a provisional pose, refined as the map grows
    # a search ahead for an object counted ahead ("the second door"): ``pose`` is where it
    # ends, and the phrase is counted from ``origin_xy`` facing ``origin_yaw``
    searching: bool = False
    origin_xy: tuple[float, float] | None = None
    origin_yaw: float | None = None


def save_goal(path: Path, goal: SavedGoal) -> None:
    """Write ``goal`` to ``path`` atomically (a crash leaves the previous file intact)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"version": VERSION, **asdict(goal)}))
    os.replace(tmp, path)


def _triple(v: object) -> tuple[float, float, float]:
    if not isinstance(v, list | tuple) or len(v) != 3:
        raise ValueError(f"expected 3 numbers, got {v!r}")
    out = tuple(float(x) for x in v)
    if not all(math.isfinite(x) for x in out):
        raise ValueError(f"non-finite pose {v!r}")
    return out  # type: ignore[return-value]


def load_goal(path: Path, now_wall_s: float, max_age_s: float) -> SavedGoal | None:
    """The goal saved at ``path``, or None when absent, unreadable, or older than ``max_age_s``.

    An ended goal is returned too (``active`` False): its ``next_goal_id`` still counts.
    """
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        log.warning("%s: unreadable planner state (%s); starting idle", path, exc)
        return None
    try:
        if not isinstance(raw, dict) or raw.get("version") != VERSION:
            raise ValueError(f"version {raw.get('version') if isinstance(raw, dict) else raw!r}")
        sp = raw.get("start_pose")
        oid, oxy = raw.get("object_id"), raw.get("object_xy")
        if oxy is not None and (not isinstance(oxy, list) or len(oxy) != 2):
            raise ValueError(f"object_xy {oxy!r}")
        org, oyaw = raw.get("origin_xy"), raw.get("origin_yaw")
        if org is not None and (not isinstance(org, list) or len(org) != 2):
            raise ValueError(f"origin_xy {org!r}")
        if oyaw is not None and not math.isfinite(float(oyaw)):
            raise ValueError(f"origin_yaw {oyaw!r}")
        goal = SavedGoal(
            goal_id=int(raw["goal_id"]),
            next_goal_id=int(raw["next_goal_id"]),
            text=str(raw["text"]),
            label=str(raw["label"]),
            pose=_triple(raw["pose"]),
            started_ns=int(raw["started_ns"]),
            active=bool(raw["active"]),
            saved_wall_s=float(raw["saved_wall_s"]),
            start_pose=None if sp is None else _triple(sp),
            object_id=None if oid is None else int(oid),
            object_xy=None if oxy is None else (float(oxy[0]), float(oxy[1])),
            pose_checked=bool(raw.get("pose_checked", True)),
            searching=bool(raw.get("searching", False)),
            origin_xy=None if org is None else (float(org[0]), float(org[1])),
            origin_yaw=None if oyaw is None else float(oyaw),
        )
    except (KeyError, TypeError, ValueError) as exc:
        log.warning("%s: invalid planner state (%s); starting idle", path, exc)
        return None
    age = now_wall_s - goal.saved_wall_s
    if not (math.isfinite(age) and -1.0 <= age <= max_age_s):
        log.info("%s: saved goal is %.1f s old (limit %.0f s); not resumed", path, age, max_age_s)
        return None
    return goal
