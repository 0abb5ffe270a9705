"""World generation, scenario files, determinism."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stack.config import ConfigError, parse_section
from stack.drivers.sim.classes import CLASSES, class_by_name, class_id
from stack.drivers.sim.config import (
    CrowdConfig,
    GoalConfig,
    TargetConfig,
    WorldConfig,
    load_scenario,
    load_world,
    scenario_names,
)
from stack.drivers.sim.simulator import Simulator
from stack.drivers.sim.world import build_world
from tests.sim.conftest import robot, scenario

REQUIRED = [
    "road", "sidewalk", "crossing", "curb", "grass", "building", "wall", "door", "window",
    "parking barrier", "safety barrier", "bollard", "sign", "bench", "tree", "lamp post",
]  # fmt: skip


def test_class_table():
    assert CLASSES[0].name == "unlabelled"
    assert [c.id for c in CLASSES] == list(range(len(CLASSES)))
    assert class_by_name("walkway").name == "sidewalk" and class_by_name("lamp_post").id == 16
    for n in [*REQUIRED, "pedestrian", "robot", "sky"]:
        class_by_name(n)


def test_campus_has_required_classes_and_geometry():
    w = build_world(load_world("campus"), seed=3)
    present = {g.class_id for g in w.geoms.values()}
    assert {class_id(n) for n in REQUIRED} <= present
    assert all(g.instance_id in w.instances for g in w.geoms.values())
    for b in w.blocks:
        assert 0.08 <= b.curb_h <= 0.20 and 1.2 <= b.sidewalk_w <= 4.0
    doors = w.instances_of("door")
    assert len({d.kind for d in doors}) >= 2 and len({d.color for d in doors}) >= 3
    assert any(s.text for s in w.instances_of("sign"))
    assert w.corridors and 1.2 <= _corridor_width(w) <= 1.8


def _corridor_width(w) -> float:
    floor = next(
        i for i in w.instances.values() if i.kind == "corridor" and i.class_name == "sidewalk"
    )
    return float(floor.extent_m[0])


def test_appearance_varies_with_seed_and_is_deterministic():
    cfg = load_world("campus")
    a, b, c = build_world(cfg, 1), build_world(cfg, 1), build_world(cfg, 2)
    assert a.body_xml == b.body_xml
    assert a.body_xml != c.body_xml
    assert [d.color for d in a.instances_of("door")] != [d.color for d in c.instances_of("door")]


def test_shipped_scenarios_load_and_routes():
    names = scenario_names()
    assert len(names) >= 10
    longest = 0.0
    for n in names:
        sc = load_scenario(n)
        w = build_world(load_world(sc.world), sc.seed)
        r = w.route(sc.route)
        if len(r) > 1:
            longest = max(longest, float(np.sum(np.linalg.norm(np.diff(r, axis=0), axis=1))))
    assert longest >= 300.0
    assert {load_scenario(n).crowd.count for n in names} >= {0, 40, 60}


def test_scenario_typos_are_rejected(tmp_path: Path):
    p = tmp_path / "bad.yaml"
    p.write_text("world: campus\ncrowd: {cuont: 5}\n")
    with pytest.raises(ConfigError) as exc:
        load_scenario(p)
    msg = str(exc.value)
    assert "bad.yaml" in msg and "crowd.cuont" in msg and "count" in msg
    p.write_text("world: campus\nroute: {preset: loop}\n")
    with pytest.raises(ConfigError, match=r"route\.preset"):
        load_scenario(p)
    with pytest.raises(ConfigError, match="no such file"):
        load_scenario("no_such_scenario")
    with pytest.raises(ConfigError, match="curb_height_m"):
        parse_section(WorldConfig, {"curb_height_m": [0.3, 0.1]}, "w.yaml")


def test_goal_targets_resolve_to_ground_truth_instances():
    sim = Simulator(scenario("demo_red_door", crowd=CrowdConfig(count=0)), robot(lidar=False))
    by_text = {g.text: g for g in sim.goals}
    door = by_text["go to the red door"]  # given by class and colour, not by instance
    assert door.class_name == "door" and door.color == "red"
    assert sim.world.instances[door.instance_id].class_name == "door"
    pink = GoalConfig(text="x", target=TargetConfig(**{"class": "door", "color": "pink"}))
    bad = scenario("campus_crowd", goals=[pink])
    with pytest.raises(ConfigError, match="no pink door"):
        Simulator(bad, robot(lidar=False))


def _run(seed_override: int | None = None):
    sc = scenario("street_light_crowd", crowd=CrowdConfig(count=4, area="route"))
    if seed_override is not None:
        sc = sc.model_copy(update={"seed": seed_override})
    sim = Simulator(sc, robot(camera=True))
    out = []
    for _ in range(12):
        t = sim.step(sim.route_command())
        out.append(t)
    sim.close()
    return out


def test_two_runs_with_the_same_seed_are_bit_identical():
    a, b = _run(), _run()
    la = [f for t in a for f in t.lidar]
    lb = [f for t in b for f in t.lidar]
    assert len(la) == len(lb) == 6
    for fa, fb in zip(la, lb, strict=True):
        assert fa.stamp_ns == fb.stamp_ns
        for k in ("xyz", "intensity", "time_offset_s", "class_id", "instance_id"):
            assert np.array_equal(getattr(fa, k), getattr(fb, k))
    for ta, tb in zip(a, b, strict=True):
        assert np.array_equal(ta.imu.accel_mps2, tb.imu.accel_mps2)
        assert np.array_equal(ta.imu.gyro_radps, tb.imu.gyro_radps)
        assert np.array_equal(ta.odom.position_m, tb.odom.position_m)
        assert np.array_equal(ta.agents.xy_m, tb.agents.xy_m)
        for ca, cb in zip(ta.camera, tb.camera, strict=True):
            assert np.array_equal(ca.rgb, cb.rgb) and np.array_equal(ca.semantic, cb.semantic)
    assert sum(len(t.camera) for t in a) == 6
    assert not np.array_equal(a[-1].agents.xy_m, a[0].agents.xy_m)  # the crowd walks
    c = _run(seed_override=99)
    assert not np.array_equal(c[-1].imu.accel_mps2, a[-1].imu.accel_mps2)


def test_export_writes_the_documented_layout(tmp_path: Path):
    import json

    from PIL import Image

    from stack.drivers.sim.export import main

    rob = tmp_path / "robot.yaml"
    rob.write_text("camera: {width_px: 160, height_px: 120, rate_hz: 10.0}\n")
    out = tmp_path / "ds"
    assert (
        main(
            ["--scenario", "empty_street", "--frames", "2", "--out", str(out), "--robot", str(rob)]
        )
        == 0
    )
    classes = json.loads((out / "classes.json").read_text())
    assert classes[0]["name"] == "unlabelled" and "free_space" in classes[2]
    info = json.loads((out / "camera_info.json").read_text())
    assert (info["width"], info["height"], info["frame_id"]) == (160, 120, "camera_optical")
    lines = [json.loads(x) for x in (out / "captions.jsonl").read_text().splitlines()]
    assert [x["frame"] for x in lines] == ["000000", "000001"]
    assert lines[0]["captions"] and lines[0]["objects"]
    o = lines[0]["objects"][0]
    assert set(o) == {"instance", "class", "color", "caption", "bbox_xyxy"}
    sem = np.array(Image.open(out / "semantic" / "000000.png"))
    ins = np.array(Image.open(out / "instance" / "000000.png"))
    assert sem.dtype == np.uint8 and sem.shape == (120, 160) and ins.shape == (120, 160)
    assert {x["instance"] for x in lines[0]["objects"]} <= set(np.unique(ins).tolist())
    assert np.load(out / "depth" / "000000.npy").dtype == np.float32
    meta = json.loads((out / "meta.json").read_text())
    assert meta["frames"] == 2 and meta["scenario"] == "empty_street"
    assert main(["--scenario", "nope", "--frames", "1", "--out", str(out)]) == 2
    # --turn-every: after every 2 frames it stops and turns round in place, frames kept
    turn = tmp_path / "turn"
    args = ["--scenario", "empty_street", "--frames", "6", "--every", "5", "--turn-every", "2"]
    assert main([*args, "--out", str(turn), "--robot", str(rob)]) == 0
    poses = np.array(
        [json.loads(x)["pose"] for x in (turn / "captions.jsonl").read_text().splitlines()]
    )
    assert poses.shape == (6, 3)
    step = np.abs(np.angle(np.exp(1j * np.diff(poses[:, 2]))))
    moved = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    # frames 3-6 are taken while turning: 0.5 s apart at 0.6 rad/s, on the spot
    assert np.all(step[2:] > 0.15) and np.all(moved[2:] < 0.05), (step, moved)
    assert json.loads((turn / "meta.json").read_text())["turn_every"] == 2
    assert main([*args[:6], "--turn-every", "-1", "--out", str(turn)]) == 2


def test_view_poses_look_at_the_object_and_edge_on_along_its_long_side():
    import math

    from stack.drivers.sim.views import ViewConfig, view_pose
    from stack.drivers.sim.world import Instance

    inst = Instance(1, 0, "red", lo=np.array([0.0, -0.2, 0.0]), hi=np.array([4.0, 0.2, 1.0]))
    rng = np.random.default_rng(0)
    cfg = ViewConfig(
        range_m=(2.0, 6.0), yaw_error_rad=0.0, edge_on_share=1.0, edge_on_spread_rad=0.1
    )
    for _ in range(50):
        x, y, yaw = view_pose(inst, cfg, rng)
        d = np.array([2.0 - x, -y])
        # looking at the centre, from along the x axis (the long side), 2-6 m beyond the ends
        assert abs(math.atan2(d[1], d[0]) - yaw) < 1e-9 or abs(abs(yaw) - math.pi) < 1e-6
        assert math.atan2(abs(y), abs(x - 2.0)) < 0.45
        assert 2.0 <= float(np.linalg.norm(d)) - 0.5 * math.hypot(4.0, 0.4) <= 6.0
    with pytest.raises(ValueError, match="range_m"):
        ViewConfig(range_m=(3.0, 1.0))


def test_views_writes_the_export_layout_with_the_target_in_every_frame(tmp_path: Path):
    import json

    from PIL import Image

    from stack.drivers.sim.views import main

    rob = tmp_path / "robot.yaml"
    rob.write_text("camera: {width_px: 160, height_px: 120}\n")
    out = tmp_path / "v"
    args = ["--scenario", "empty_street", "--classes", "lamp post", "--per-instance", "1"]
    assert (
        main(
            [
                *args,
                "--max-views",
                "3",
                "--min-pixels",
                "60",
                "--robot",
                str(rob),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    lines = [json.loads(x) for x in (out / "captions.jsonl").read_text().splitlines()]
    assert len(lines) == 3
    for line in lines:
        ins = np.array(Image.open(out / "instance" / f"{line['frame']}.png"))
        assert (ins == line["target"]).sum() >= 60
        assert line["target"] in {o["instance"] for o in line["objects"]}
        assert any(o["class"] == "lamp post" for o in line["objects"])
    meta = json.loads((out / "meta.json").read_text())
    assert meta["frames"] == 3 and meta["views_per_class"] == {"lamp post": 3}
    assert main([*args, "--out", str(out), "--classes", "unicorn"]) == 2


def test_views_recolour_paints_and_captions_each_view_and_leaves_the_rest_as_built(tmp_path: Path):
    import json

    from PIL import Image

    from perception.colour import mask_colour
    from stack.drivers.sim.config import load_scenario, load_world
    from stack.drivers.sim.views import RECOLOUR_PALETTES, main
    from stack.drivers.sim.world import build_world

    rob = tmp_path / "robot.yaml"
    rob.write_text("camera: {width_px: 320, height_px: 240}\n")
    out = tmp_path / "v"
    args = ["--scenario", "campus_loop", "--classes", "door", "--robot", str(rob)]
    common = ["--per-instance", "3", "--max-views", "8", "--min-pixels", "400"]
    common += ["--range-m", "2", "6"]
    assert main([*args, *common, "--recolour", "--out", str(out)]) == 0
    lines = [json.loads(x) for x in (out / "captions.jsonl").read_text().splitlines()]
    sc = load_scenario("campus_loop")
    built = build_world(load_world(sc.world), sc.seed).instances
    painted = [ln for ln in lines if "recoloured" in ln]
    assert len(painted) >= 6
    named, agree = set(), 0
    for line in painted:
        colour = line["recoloured"]
        assert colour in RECOLOUR_PALETTES["door"]
        named.add(colour)
        target = next(o for o in line["objects"] if o["instance"] == line["target"])
        assert target["color"] == colour and colour in target["caption"]
        # every other object keeps the colour it was built with
        for o in line["objects"]:
            if o["instance"] != line["target"]:
                assert o["color"] == built[o["instance"]].color
        img = np.array(Image.open(out / "images" / f"{line['frame']}.png").convert("RGB"))
        ins = np.array(Image.open(out / "instance" / f"{line['frame']}.png"))
        agree += mask_colour(img, ins == line["target"])[0] == colour
    assert len(named) >= 3  # the colours vary, not one per door
    assert agree >= 0.6 * len(painted)  # the pixels carry the colour the caption names
    assert json.loads((out / "meta.json").read_text())["recolour"] is True
    assert main([*args, *common, "--recolour", "--classes", "tree", "--out", str(out)]) == 2
