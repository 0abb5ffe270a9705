"""Lifting 2-D detections to 3-D and fusing them into object instances."""

from __future__ import annotations

import numpy as np
import pytest

from planning.mapper_eval import GroundTruthObject, evaluate_against_ground_truth
from planning.objects import (
    Detection2D,
    Detection3D,
    ObjectFusionConfig,
    ObjectMap,
    lift_detections,
    objects_in_view,
)
from planning.projection import CameraModel, ProjectionConfig, project_points

K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
T_CAM = np.eye(4)
T_CAM[:3, :3] = [[0.0, -1, 0], [0, 0, -1], [1, 0, 0]]  # camera at the origin looking along +x


def _unit(v):
    return v / np.linalg.norm(v)


def test_lift_ignores_background_that_bleeds_into_the_mask() -> None:
    rng = np.random.default_rng(0)
    # A 0.5 m box centred at (5, 0, 0) in front of a wall at x = 12.
    box = np.c_[
        rng.uniform(4.75, 5.25, 400), rng.uniform(-0.25, 0.25, 400), rng.uniform(-0.25, 0.25, 400)
    ]
    wall = np.c_[np.full(3000, 12.0), rng.uniform(-3, 3, 3000), rng.uniform(-2, 2, 3000)]
    pts = np.vstack([box, wall])
    proj = project_points(pts, K, T_CAM, 640, 480, ProjectionConfig(occlusion_check=False))
    mask = np.zeros((480, 640), bool)
    mask[200:281, 280:361] = True  # the box spans about 40 px around the centre; mask is larger
    det = Detection2D(mask, "bench", 0.9, _unit(rng.normal(size=16)))
    (d3,) = lift_detections([det], pts, proj)
    np.testing.assert_allclose(d3.position_m, [5.0, 0.0, 0.0], atol=0.1)
    assert np.all(d3.extent_m < 0.6)
    assert d3.n_points <= 400


def test_a_flat_patch_of_ground_is_not_an_object() -> None:
    # a 3.4 m wide strip of road 7 cm high, read as "bench", and a real 0.9 m bench beside it
    rng = np.random.default_rng(5)
    road = np.c_[
        rng.uniform(9.8, 10.2, 300), rng.uniform(-2, 1.4, 300), rng.uniform(-1, -0.93, 300)
    ]
    bench = np.c_[
        rng.uniform(5.8, 6.2, 300), rng.uniform(1.6, 3.4, 300), rng.uniform(-1.0, -0.1, 300)
    ]
    pts = np.vstack([road, bench])
    proj = project_points(pts, K, T_CAM, 640, 480, ProjectionConfig(occlusion_check=False))
    rows, cols = proj.pixels
    emb = _unit(rng.normal(size=16))
    masks = []
    for sel in (slice(0, 300), slice(300, 600)):
        m = np.zeros((480, 640), bool)
        v = np.flatnonzero(proj.valid)
        keep = (v >= sel.start) & (v < sel.stop)
        m[rows[keep], cols[keep]] = True
        masks.append(m)
    dets = [Detection2D(masks[0], "bench", 0.9, emb), Detection2D(masks[1], "bench", 0.9, emb)]
    (d3,) = lift_detections(dets, pts, proj)
    np.testing.assert_allclose(d3.position_m, [6.0, 2.5, -0.55], atol=0.1)
    assert d3.extent_m[2] > 0.5


def test_lift_passes_over_the_ground_a_mask_bleeds_onto_in_front_of_its_object() -> None:
    # a door 2 m high at x = 8 and, inside the bottom of its mask, many points of the flat
    # ground between 4 and 7 m in front of it: the nearest group is ground, not the door
    rng = np.random.default_rng(7)
    door = np.c_[np.full(400, 8.0), rng.uniform(-0.5, 0.5, 400), rng.uniform(-0.45, 1.55, 400)]
    ground = np.c_[rng.uniform(4.0, 7.0, 900), rng.uniform(-0.5, 0.5, 900), np.full(900, -0.45)]
    pts = np.vstack([ground, door])
    proj = project_points(pts, K, T_CAM, 640, 480, ProjectionConfig(occlusion_check=False))
    rows, cols = proj.pixels
    mask = np.zeros((480, 640), bool)
    mask[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1] = True  # all of it
    det = Detection2D(mask, "door", 0.9, _unit(rng.normal(size=16)))
    (d3,) = lift_detections([det], pts, proj)
    np.testing.assert_allclose(d3.position_m[:2], [8.0, 0.0], atol=0.15)
    assert d3.extent_m[2] > 1.2
    # without passing over flat groups the detection is dropped as ground
    assert lift_detections([det], pts, proj, ObjectFusionConfig(max_flat_groups=0)) == []


def _det(pos, emb, label="bench", score=0.8):
    return Detection3D(label, score, _unit(emb), np.asarray(pos, float), np.full(3, 0.5), 50)


def test_fusion_associates_averages_and_merges() -> None:
    rng = np.random.default_rng(1)
    e_bench = _unit(rng.normal(size=32))
    e_door = _unit(rng.normal(size=32))
    omap = ObjectMap()
    views = []
    for k in range(6):
        n1 = _unit(e_bench + 0.04 * rng.normal(size=32))
        n2 = _unit(e_door + 0.04 * rng.normal(size=32))
        views.append(n1)
        dets = [
            _det([5 + rng.normal(0, 0.1), 1 + rng.normal(0, 0.1), 0.4], n1),
            _det([5.3, 1.6, 1.0], n2, label="door"),  # close, but a different thing
        ]
        omap.update(dets, stamp_ns=k * 100)
    assert len(omap.instances) == 2
    bench = next(o for o in omap.instances if o.label == "bench")
    assert bench.n_observations == 6 and bench.last_seen_ns == 500
    mean = _unit(np.sum([0.8 * v for v in views], axis=0))
    np.testing.assert_allclose(bench.embedding, mean, atol=1e-5)
    assert np.dot(bench.embedding, e_bench) > max(np.dot(v, e_bench) for v in views) - 0.05
    np.testing.assert_allclose(bench.position_m, [5, 1, 0.4], atol=0.1)

    # Two instances of the same object (spawned while it was seen from two far-apart places)
    # drift together as views accumulate: they are merged into one.
    omap2 = ObjectMap(ObjectFusionConfig(gate_distance_m=0.5))
    omap2.update([_det([0, 0, 0], e_bench)], 0)
    omap2.update([_det([1.0, 0, 0], e_bench)], 1)
    assert len(omap2.instances) == 2
    omap2.update([_det([0.5, 0, 0], e_bench), _det([0.6, 0, 0], e_bench)], 2)
    assert len(omap2.instances) == 1
    (o,) = omap2.instances
    assert o.n_observations == 4 and o.last_seen_ns == 2
    np.testing.assert_allclose(o.position_m, [0.525, 0, 0], atol=1e-6)

    gt = [
        GroundTruthObject("bench", np.array([5.0, 1.0, 0.4])),
        GroundTruthObject("door", np.array([5.3, 1.6, 1.0])),
    ]
    m = evaluate_against_ground_truth(objects=omap.instances, gt_objects=gt)["objects"]
    assert m["bench"]["recall"] == 1.0 and m["bench"]["localisation_error_mean_m"] < 0.1
    assert m["door"]["localisation_error_mean_m"] < 1e-6


def test_label_follows_the_score_weighted_vote() -> None:
    e = _unit(np.ones(8))
    omap = ObjectMap()
    omap.update([_det([0, 0, 0], e, "bin", 0.3)], 0)
    for k in range(3):
        omap.update([_det([0, 0, 0], e, "bench", 0.7)], k + 1)
    (o,) = omap.instances
    assert o.label == "bench" and o.n_observations == 4
    assert o.score == pytest.approx((0.3 + 3 * 0.7) / 4)


def test_moving_detections_leave_the_map_of_places() -> None:
    # a walker the perception calls "sign", 1 m/s along the corridor at 2 Hz, next to a real
    # sign on the wall: the walker leaves the published instances once its detections have
    # moved for a second, keeps absorbing its own detections (no respawn), the sign stays
    rng = np.random.default_rng(3)
    e = _unit(rng.normal(size=16))
    omap = ObjectMap()
    for k in range(12):
        t_ns = k * 500_000_000
        walker = _det([1.5 + 0.5 * k, 0.0, 0.9], _unit(e + 0.02 * rng.normal(size=16)), "sign")
        wall = _det([7.0 + rng.normal(0, 0.05), -0.87, 1.6], e, "sign")
        omap.update([walker, wall], t_ns)
        if k == 0:
            walker_id = next(o.id for o in omap.instances if o.position_m[1] > -0.5)
    assert [o.label for o in omap.instances] == ["sign"]
    (sign,) = omap.instances
    np.testing.assert_allclose(sign.position_m[:2], [7.0, -0.87], atol=0.05)
    assert sign.n_observations == 12 and sign.speed_mps() < 0.05
    (walker,) = omap.moving
    assert walker.id == walker_id and walker.n_observations == 12
    assert walker.speed_mps() == pytest.approx(1.0, abs=0.01)
    np.testing.assert_allclose(walker.position_m[:2], [7.0, 0.0], atol=1e-6)  # where last seen
    # gone from view for longer than moving_forget_s: forgotten
    omap.update([], 12 * 500_000_000 + int(6e9))
    assert omap.moving == [] and len(omap.instances) == 1


def test_a_static_object_whose_position_jumped_once_comes_back() -> None:
    e = _unit(np.ones(8))
    omap = ObjectMap(ObjectFusionConfig(min_motion_window_s=0.5))
    # a door's lifted position jumps 0.6 m within half a second (a passer-by hid half of it)
    omap.update([_det([5.0, 2.0, 1.0], e, "door")], 0)
    omap.update([_det([5.6, 2.0, 1.0], e, "door")], 500_000_000)
    assert omap.instances == [] and len(omap.moving) == 1
    for k in range(2, 12):  # then it holds still: the fitted speed falls, the door is back
        omap.update([_det([5.6, 2.0, 1.0], e, "door")], k * 500_000_000)
    (door,) = omap.instances
    assert door.label == "door" and door.n_observations == 12 and omap.moving == []


def test_merged_instances_keep_one_motion_fit() -> None:
    # two spawns of one static bench, seen from far-apart places seconds apart, merge into one
    # instance that stays static (the fits are added on a common time origin)
    e = _unit(np.ones(8))
    omap = ObjectMap(ObjectFusionConfig(gate_distance_m=0.5))
    for k in range(4):
        omap.update([_det([0.0, 0.0, 0.0], e)], k * 500_000_000)
    for k in range(4):
        omap.update([_det([0.9, 0.0, 0.0], e)], int(8e9) + k * 500_000_000)
    assert len(omap.instances) == 2
    omap.update([_det([0.45, 0, 0], e), _det([0.5, 0, 0], e)], int(11e9))
    (o,) = omap.instances
    assert o.n_observations == 10 and o.first_seen_ns == 0
    assert o.speed_mps() < ObjectFusionConfig().max_static_speed_mps


def test_one_place_under_two_labels_is_one_object_by_vote() -> None:
    # a pedestrian standing in front of the robot: "person" on most frames, "sign" on a few,
    # with embeddings too different to associate; the same place, so one object, by the vote
    rng = np.random.default_rng(4)
    e_person, e_sign = _unit(rng.normal(size=16)), _unit(rng.normal(size=16))
    omap = ObjectMap()
    for k in range(8):
        dets = [_det([1.3, 0.0, 0.9], e_person, "person", 0.9)]
        if k % 3 == 0:
            dets.append(_det([1.4, -0.2, 1.0], e_sign, "sign", 0.6))
        omap.update(dets, k * 100)
        assert len(omap.instances) == 1
    (o,) = omap.instances
    assert o.label == "person" and o.n_observations == 11
    # a lamp post whose base reads as a bollard: two places at one spot, both stay nameable
    omap2 = ObjectMap()
    for k in range(3):
        omap2.update(
            [_det([0, 0, 2.0], e_person, "lamp post"), _det([0.1, 0, 1.8], e_sign, "bollard")], k
        )
    assert sorted(o.label for o in omap2.instances) == ["bollard", "lamp post"]


def _slab(rng, x, y0, y1, z0, z1, n):
    return np.c_[np.full(n, x), rng.uniform(y0, y1, n), rng.uniform(z0, z1, n)]


def test_a_box_is_in_view_unless_something_stands_in_front_of_it() -> None:
    rng = np.random.default_rng(3)
    cam = CameraModel(K, 640, 480, T_CAM)
    # a door 8 m ahead, 1 m wide and 2 m tall, facing the camera (at the origin, along +x)
    door_c, door_e = np.array([[8.0, 0.0, 0.0]]), np.array([[0.1, 1.0, 2.0]])
    door = _slab(rng, 8.0, -0.5, 0.5, -1, 1, 200)
    assert objects_in_view(door_c, door_e, door, cam, np.eye(4)).tolist() == [True]
    # a walker 5 m ahead covers it: most returns in its box are 3 m in front of it
    walker = _slab(rng, 5.0, -0.3, 0.3, -1, 1, 300)
    visible = door[np.abs(door[:, 1]) > 0.48]  # the edges the walker leaves in sight
    assert objects_in_view(
        door_c, door_e, np.vstack([walker, visible]), cam, np.eye(4)
    ).tolist() == [False]
    # the place where a thing stood, seen through (a wall behind it): in view
    wall = _slab(rng, 12.0, -3, 3, -2, 2, 2000)
    assert objects_in_view(door_c, door_e, wall, cam, np.eye(4)).tolist() == [True]
    # no returns in its box, out of the image, behind the camera or too far: not in view
    others = np.array([[8.0, 30.0, 0.0], [-8.0, 0.0, 0.0], [30.0, 0.0, 0.0]])
    ext = np.repeat(door_e, 3, axis=0)
    far_wall = _slab(rng, 30.5, -3, 3, -2, 2, 2000)
    pts = np.vstack([far_wall, door + np.array([0.0, 30.0, 0.0])])
    assert not objects_in_view(others, ext, pts, cam, np.eye(4)).any()
    assert objects_in_view(door_c, door_e, np.zeros((0, 3)), cam, np.eye(4)).tolist() == [False]


def test_instances_count_the_frames_that_had_them_in_view() -> None:
    e = _unit(np.ones(8))
    omap = ObjectMap()
    omap.update([_det([5, 0, 0.5], e, "door")], 0)
    (o,) = omap.instances
    assert (o.n_observations, o.n_views) == (1, 1)
    calls = []

    def in_view(centres, extents):
        calls.append(len(centres))
        return np.ones(len(centres), bool)

    def hidden(centres, extents):
        return np.zeros(len(centres), bool)

    for k in range(1, 4):  # in view, not detected (a patch of wall read as a door once)
        omap.update([], k, in_view=in_view)
    omap.update([], 4, in_view=hidden)  # behind a walker: says nothing
    omap.update([_det([5, 0, 0.5], e, "door")], 5, in_view=hidden)  # detected: a view
    omap.update([_det([5, 0, 0.5], e, "door")], 6)  # detected, no view test
    assert (o.n_observations, o.n_views) == (3, 6) and calls == [1, 1, 1]
    # a duplicate merged in brings its observations, not views seen twice
    other = ObjectMap()
    for k in range(3):
        other.update([_det([0, 0, 0], e, "door")], k, in_view=in_view)
    other.instances.append(o)
    assert other.merge_duplicates() == 0  # 5 m apart: two doors
    o.position_m = np.array([0.2, 0.0, 0.0])
    assert other.merge_duplicates() == 1
    (m,) = other.instances
    assert (m.n_observations, m.n_views) == (6, 6)


def test_a_mask_on_a_walker_is_dropped_and_a_door_beside_him_is_lifted() -> None:
    # a walker (0.5 m wide, 1.8 m tall) 3 m ahead, in front of a wall at x = 8 with a door
    # 1 m wide at y = -1.5 on it; the camera is at the origin looking along +x
    rng = np.random.default_rng(11)
    walker = np.c_[
        rng.uniform(2.9, 3.1, 600), rng.uniform(-0.25, 0.25, 600), rng.uniform(-0.5, 1.3, 600)
    ]
    wall = np.c_[np.full(4000, 8.0), rng.uniform(-3, 3, 4000), rng.uniform(-0.5, 1.6, 4000)]
    pts = np.vstack([walker, wall])
    dynamic = np.r_[np.ones(600, bool), np.zeros(4000, bool)]
    proj = project_points(pts, K, T_CAM, 640, 480, ProjectionConfig())
    rows, cols = proj.pixels
    on_walker = dynamic[proj.valid]
    walker_mask = np.zeros((480, 640), bool)
    r0, r1 = rows[on_walker].min(), rows[on_walker].max() + 1
    c0, c1 = cols[on_walker].min(), cols[on_walker].max() + 1
    walker_mask[r0 - 5 : r1 + 5, c0 - 8 : c1 + 8] = True  # bleeds onto the wall round him
    wall_pts = proj.uv[proj.valid][~on_walker]
    door_px = wall_pts[np.abs(pts[proj.valid][~on_walker][:, 1] + 1.5) < 0.5]
    door_mask = np.zeros((480, 640), bool)
    door_mask[
        int(door_px[:, 1].min()) : int(door_px[:, 1].max()) + 1,
        int(door_px[:, 0].min()) : int(door_px[:, 0].max()) + 1,
    ] = True
    emb = _unit(rng.normal(size=16))
    dets = [
        Detection2D(walker_mask, "green door", 0.9, emb),
        Detection2D(door_mask, "door", 0.8, emb),
    ]
    # without the walkers marked, the walker's "door" is lifted onto him
    lifted = lift_detections(dets, pts, proj)
    assert len(lifted) == 2 and abs(lifted[0].position_m[0] - 3.0) < 0.2
    # with them marked it is dropped; the door beside him is lifted where it is
    (door,) = lift_detections(dets, pts, proj, dynamic=dynamic)
    assert door.label == "door"
    np.testing.assert_allclose(door.position_m[:2], [8.0, -1.5], atol=0.15)
    # walkers only left out of the lift: the walker's "door" lands on the wall behind him
    keep = ObjectFusionConfig(walker_point_share=None)
    phantom, _ = lift_detections(dets, pts, proj, keep, dynamic=dynamic)
    assert abs(phantom.position_m[0] - 8.0) < 0.2 and abs(phantom.position_m[1]) < 0.5
    # a walker passing along the wall: the tracker marks half of the door's own returns, the
    # ones round him, dynamic too; they stand at the door, not in front of it: it is kept
    captured = dynamic.copy()
    captured[600:][(wall[:, 1] > -1.5) & (wall[:, 1] < -1.0)] = True
    (door,) = lift_detections(dets[1:], pts, proj, dynamic=captured)
    assert abs(door.position_m[0] - 8.0) < 0.15 and -2.0 < door.position_m[1] < -1.5


def _box_mask(proj, sel: np.ndarray, pad_px: int = 0) -> np.ndarray:
    """A mask over the image box of the projected points ``sel`` (a bool over ``pts``)."""
    on = sel[proj.valid]
    uv = proj.uv[proj.valid][on]
    mask = np.zeros((480, 640), bool)
    c0, c1 = int(uv[:, 0].min()) - pad_px, int(uv[:, 0].max()) + 1 + pad_px
    r0, r1 = int(uv[:, 1].min()) - pad_px, int(uv[:, 1].max()) + 1 + pad_px
    mask[max(r0, 0) : r1, max(c0, 0) : c1] = True
    return mask


def test_a_free_standing_kind_read_on_a_wall_is_dropped() -> None:
    """A "tree" whose mask lies on a wall, with the wall's returns continuing beside it, is a
    patch of that wall: dropped. A tree standing 2 m in front of the same wall is lifted (the
    returns beside it are on the wall behind), and so is a door on the wall (doors sit in
    walls) and the "tree" on the wall with the test off."""
    rng = np.random.default_rng(5)
    wall = np.c_[np.full(6000, 6.0), rng.uniform(-4, 4, 6000), rng.uniform(-0.5, 2.0, 6000)]
    trunk = np.c_[
        rng.uniform(3.9, 4.1, 800), rng.uniform(1.6, 2.0, 800), rng.uniform(-0.5, 2.0, 800)
    ]
    pts = np.vstack([wall, trunk])
    is_trunk = np.r_[np.zeros(len(wall), bool), np.ones(len(trunk), bool)]
    proj = project_points(pts, K, T_CAM, 640, 480, ProjectionConfig())
    patch = ~is_trunk & (np.abs(pts[:, 1] + 1.0) < 0.4)  # 0.8 m of bare wall at y = -1
    emb = _unit(rng.normal(size=16))
    on_wall = Detection2D(_box_mask(proj, patch), "tree", 0.9, emb)
    standing = Detection2D(_box_mask(proj, is_trunk, pad_px=3), "tree", 0.9, emb)
    door = Detection2D(_box_mask(proj, patch), "door", 0.9, emb)
    (tree, lifted_door) = lift_detections([on_wall, standing, door], pts, proj)
    assert tree.label == "tree" and lifted_door.label == "door"
    np.testing.assert_allclose(tree.position_m[:2], [4.0, 1.8], atol=0.15)
    np.testing.assert_allclose(lifted_door.position_m[:2], [6.0, -1.0], atol=0.15)
    # a colour in the label changes nothing: a "green tree" on the wall is a patch too
    green = Detection2D(on_wall.mask, "green tree", 0.9, emb)
    assert lift_detections([green], pts, proj) == []
    # seen against the sky (nothing beside it), a thing stands apart whatever it is
    alone = ~is_trunk & (np.abs(pts[:, 1] + 1.0) < 0.4)
    (kept,) = lift_detections(
        [on_wall], pts[alone], project_points(pts[alone], K, T_CAM, 640, 480, ProjectionConfig())
    )
    assert kept.label == "tree"
    # a thin post 2 m in front of the wall, its mask wider than it: lifted onto the post
    pole = np.c_[
        rng.uniform(3.98, 4.02, 300), rng.uniform(-2.52, -2.48, 300), rng.uniform(-0.5, 2.0, 300)
    ]
    with_pole = np.vstack([wall, pole])
    is_pole = np.r_[np.zeros(len(wall), bool), np.ones(len(pole), bool)]
    proj_p = project_points(with_pole, K, T_CAM, 640, 480, ProjectionConfig())
    post = Detection2D(_box_mask(proj_p, is_pole, pad_px=6), "lamp post", 0.9, emb)
    (lamp,) = lift_detections([post], with_pole, proj_p)
    np.testing.assert_allclose(lamp.position_m[:2], [4.0, -2.5], atol=0.1)
    # with the test off, the wall's "tree" is lifted onto the wall
    off = ObjectFusionConfig(surface_patch_share=None)
    assert len(lift_detections([on_wall, standing, door], pts, proj, off)) == 3
