"""Safety events from MuJoCo contacts: robot-pedestrian collisions, robot-obstacle contacts,
and a wheel over a curb edge.

Every physics step the contact list is scanned for contacts that involve a robot geom. A
contact episode with one (kind, instance) becomes one event, with the time and place where it
began; a new event for the same pair needs ``debounce_s`` without contact first. Kinds:

- ``pedestrian_collision``: any robot geom touches a pedestrian;
- ``curb_contact``: any robot geom touches a curb geom: a wheel going over a curb edge, or the
  bumper running into one (rather than using a lowered crossing);
- ``obstacle_contact``: the chassis touches anything (including ground it should clear), or a
  wheel touches something that is neither ground nor curb (a bollard, a wall, ...).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from stack.drivers.sim.classes import CURB_ID, GROUND_IDS, class_by_id, class_id

__all__ = ["EVENT_KINDS", "Event", "EventMonitor"]

EVENT_KINDS = ("pedestrian_collision", "obstacle_contact", "curb_contact")
_PED = class_id("pedestrian")


@dataclass(frozen=True)
class Event:
    """One logged event."""

    kind: str
    stamp_ns: int
    xy_m: tuple[float, float]
    class_name: str
    instance_id: int


class EventMonitor:
    """Turns contacts into debounced, counted events."""

    def __init__(
        self,
        chassis_geoms: set[int],
        wheel_geoms: set[int],
        geom_class: np.ndarray,
        geom_instance: np.ndarray,
        debounce_s: float = 0.5,
    ) -> None:
        self.chassis = chassis_geoms
        self.wheels = wheel_geoms
        self.robot = chassis_geoms | wheel_geoms
        self._robot_mask = np.zeros(geom_class.shape[0], bool)
        self._robot_mask[list(self.robot)] = True
        self.geom_class = geom_class
        self.geom_instance = geom_instance
        self.debounce_ns = round(debounce_s * 1e9)
        self.counts = dict.fromkeys(EVENT_KINDS, 0)
        self.log: list[Event] = []
        self._last_seen: dict[tuple[str, int], int] = {}

    def update(self, data: mujoco.MjData, stamp_ns: int) -> list[Event]:
        """Scan the current contacts; returns the events that began now."""
        if data.ncon == 0:
            return []
        pairs = data.contact.geom[: data.ncon]
        involved = self._robot_mask[pairs[:, 0]] | self._robot_mask[pairs[:, 1]]
        new: list[Event] = []
        for c in np.nonzero(involved)[0]:
            g1, g2 = int(pairs[c, 0]), int(pairs[c, 1])
            mine, other = (g1, g2) if self._robot_mask[g1] else (g2, g1)
            if self._robot_mask[other]:
                continue
            cls = int(self.geom_class[other])
            if cls == _PED:
                kind = "pedestrian_collision"
            elif cls == CURB_ID:
                kind = "curb_contact"
            elif mine in self.wheels:
                if cls in GROUND_IDS:
                    continue
                else:
                    kind = "obstacle_contact"
            else:
                kind = "obstacle_contact"
            inst = int(self.geom_instance[other])
            key = (kind, inst)
            last = self._last_seen.get(key)
            self._last_seen[key] = stamp_ns
            if last is not None and stamp_ns - last <= self.debounce_ns:
                continue
            pos = data.contact.pos[c]
            ev = Event(kind, stamp_ns, (float(pos[0]), float(pos[1])), class_by_id(cls).name, inst)
            self.counts[kind] += 1
            self.log.append(ev)
            new.append(ev)
        return new
