"""Conversions between the planning cores' types and their ROS messages.

The mapper publishes a ``GridLayers`` as a ``grid_map_msgs/GridMap`` (one layer per array),
object instances as ``curbside_msgs/SemanticObjectArray`` and tracked agents as
``curbside_msgs/TrackedAgentArray``; the planner and the recorder turn them back here.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from planning.objects import ObjectInstance
from planning.traversability import GridLayers
from stack import msgs

GRID_LAYERS = [
    "elevation_m",
    "step_height_m",
    "slope_rad",
    "roughness_m",
    "free_space_logodds",
    "observations",
    "dynamic",
    "curb",
    "cost",
    "signed_distance_m",
    "nonfree_ground",
]
#: Layers whose unknown value is 0 rather than NaN.
_ZERO_DEFAULT = ("observations", "dynamic", "curb", "nonfree_ground")

SemanticObject = msgs.msg_class("curbside_msgs/msg/SemanticObject")
SemanticObjectArray = msgs.msg_class("curbside_msgs/msg/SemanticObjectArray")
TrackedAgent = msgs.msg_class("curbside_msgs/msg/TrackedAgent")
TrackedAgentArray = msgs.msg_class("curbside_msgs/msg/TrackedAgentArray")


def grid_to_msg(grid: GridLayers, stamp_ns: int, frame_id: str = "map") -> Any:
    layers = {}
    for name in GRID_LAYERS:
        value = getattr(grid, name)
        if value is None:  # an optional layer the producer did not make
            value = np.zeros(grid.shape, np.float32)
        layers[name] = np.asarray(value, np.float32)
    return msgs.to_grid_map(layers, grid.resolution_m, grid.origin_xy_m, stamp_ns, frame_id)


def grid_from_msg(message: Any) -> GridLayers:
    """A GridLayers from a GridMap; missing layers become NaN (counts and masks: 0)."""
    layers, res, origin = msgs.from_grid_map(message)
    if not layers:
        raise ValueError("GridMap has no layers")
    shape = next(iter(layers.values())).shape
    kwargs = {}
    for name in GRID_LAYERS:
        default = 0.0 if name in _ZERO_DEFAULT else np.nan
        kwargs[name] = np.asarray(layers.get(name, np.full(shape, default, np.float32)))
    kwargs["nonfree_ground"] = np.nan_to_num(kwargs["nonfree_ground"], nan=0.0) >= 0.5
    return GridLayers(resolution_m=res, origin_xy_m=origin, **kwargs)


def _point(v: np.ndarray) -> Any:
    return msgs.Point(x=float(v[0]), y=float(v[1]), z=float(v[2]) if len(v) > 2 else 0.0)


def objects_to_msg(objects: list[ObjectInstance], stamp_ns: int, frame_id: str = "map") -> Any:
    out = []
    for o in objects:
        out.append(
            SemanticObject(
                id=int(o.id),
                label=o.label,
                score=float(o.score),
                position=_point(o.position_m),
                extent=msgs.Vector3(
                    x=float(o.extent_m[0]), y=float(o.extent_m[1]), z=float(o.extent_m[2])
                ),
                embedding=np.asarray(o.embedding, np.float32),
                n_observations=int(o.n_observations),
                n_views=int(o.n_views),
                last_seen=msgs.ns_to_stamp(o.last_seen_ns),
            )
        )
    return SemanticObjectArray(header=msgs.header(stamp_ns, frame_id), objects=out)


def objects_from_msg(message: Any) -> list[ObjectInstance]:
    names = {f.name for f in dataclasses.fields(ObjectInstance)}
    out = []
    for o in message.objects:
        fields = dict(
            id=int(o.id),
            label=str(o.label),
            score=float(o.score),
            position_m=np.array([o.position.x, o.position.y, o.position.z]),
            extent_m=np.array([o.extent.x, o.extent.y, o.extent.z]),
            embedding=np.asarray(o.embedding, np.float32).copy(),
            n_observations=int(o.n_observations),
            n_views=int(o.n_views),
            last_seen_ns=msgs.stamp_to_ns(o.last_seen),
        )
        out.append(ObjectInstance(**{k: v for k, v in fields.items() if k in names}))
    return out


def agents_to_msg(
    ids: np.ndarray,
    positions_xy: np.ndarray,
    velocities_xy: np.ndarray,
    radii_m: np.ndarray,
    predictions_xy: np.ndarray,
    prediction_dt_s: float,
    stamp_ns: int,
    frame_id: str = "map",
) -> Any:
    """Agents from arrays: (A,), (A,2), (A,2), (A,), (A,K,2)."""
    out = []
    for i in range(len(ids)):
        pred = [msgs.Point(x=float(p[0]), y=float(p[1]), z=0.0) for p in predictions_xy[i]]
        out.append(
            TrackedAgent(
                id=int(ids[i]),
                position=_point(positions_xy[i]),
                velocity=msgs.Vector3(
                    x=float(velocities_xy[i][0]), y=float(velocities_xy[i][1]), z=0.0
                ),
                radius=float(radii_m[i]),
                prediction_dt=float(prediction_dt_s),
                prediction=pred,
            )
        )
    return TrackedAgentArray(header=msgs.header(stamp_ns, frame_id), agents=out)


@dataclasses.dataclass
class AgentsArrays:
    ids: np.ndarray
    positions_xy: np.ndarray
    velocities_xy: np.ndarray
    radii_m: np.ndarray
    predictions_xy: np.ndarray  # (A, K, 2); K may be 0
    prediction_dt_s: float


def agents_from_msg(message: Any) -> AgentsArrays:
    a = message.agents
    k = min((len(x.prediction) for x in a), default=0)
    return AgentsArrays(
        ids=np.array([x.id for x in a], np.int64),
        positions_xy=np.array([[x.position.x, x.position.y] for x in a]).reshape(-1, 2),
        velocities_xy=np.array([[x.velocity.x, x.velocity.y] for x in a]).reshape(-1, 2),
        radii_m=np.array([x.radius for x in a], np.float64),
        predictions_xy=np.array(
            [[[p.x, p.y] for p in x.prediction[:k]] for x in a], np.float64
        ).reshape(len(a), k, 2),
        prediction_dt_s=float(a[0].prediction_dt) if a else 0.1,
    )
