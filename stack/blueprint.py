"""The Rerun viewer layout of a curbside recording, as code.

One 3D view of the world (map, robot, LiDAR, plans, objects, pedestrians, ground truth), the
camera with its free-space overlay and object masks, the goal and diagnostics text logs, and
time series of topic rates, MPC solve time, curb clearance and the robot's speed. The entity
paths are the recorder's (``stack.record``), which follow the frame tree.
"""

from __future__ import annotations

import rerun.blueprint as rrb

__all__ = ["blueprint"]


def blueprint() -> rrb.Blueprint:
    """The default layout: 3D world on the left, camera and plots on the right."""
    world = rrb.Spatial3DView(
        name="world",
        origin="world",
        contents=["+ world/**"],
    )
    camera = rrb.Spatial2DView(
        name="camera",
        origin="world/robot/camera",
        contents=["+ world/robot/camera/**"],
    )
    rates = rrb.TimeSeriesView(name="topic rates (Hz)", origin="plots/rates")
    planner = rrb.TimeSeriesView(name="planner", origin="plots/planner")
    motion = rrb.TimeSeriesView(name="motion", origin="plots/motion")
    latency = rrb.TimeSeriesView(name="latency", origin="plots/latency")
    goal = rrb.TextLogView(name="goal", origin="goal")
    diag = rrb.TextLogView(name="events", origin="log")
    return rrb.Blueprint(
        rrb.Horizontal(
            world,
            rrb.Vertical(
                camera,
                rrb.Tabs(planner, rates, motion, latency),
                rrb.Tabs(goal, diag),
                row_shares=[3, 2, 1],
            ),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=False,
    )
