"""Text goals: parsing, matching on the real MiniLM embeddings, relations, goal poses."""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest

from planning.goals import (
    GoalAccepted,
    GoalConfig,
    GoalRefused,
    GoalResolver,
    Intent,
    parse_command,
    parse_target,
    standoff_distance,
    standoff_pose,
    standoff_search,
    surroundings_mapped,
    walking_distance_m,
)
from planning.traversability import GridLayers, signed_distance

try:  # the mapper's dataclass; until it lands, objects with exactly its fields
    from planning.objects import ObjectInstance
except ImportError:  # pragma: no cover - depends on the mapper's progress
    ObjectInstance = None


def make_object(
    i: int,
    label: str,
    x: float,
    y: float,
    size: float = 0.6,
    dim: int = 384,
    extent: tuple[float, float, float] | None = None,
    seen: int = 5,
    views: int = 0,
):
    """An object map entry; ``extent`` (m) overrides ``size`` x ``size`` x 1 m, ``seen`` its
    detections and ``views`` the frames that had it in view (0: not known)."""
    fields = dict(
        id=i,
        label=label,
        score=0.9,
        position_m=np.array([x, y, 0.5]),
        extent_m=np.array(extent if extent is not None else (size, size, 1.0), float),
        embedding=np.zeros(dim, dtype=np.float32),
        n_observations=seen,
        last_seen_ns=0,
        n_views=views,
    )
    if ObjectInstance is not None:
        return ObjectInstance(**fields)
    return types.SimpleNamespace(**fields)


@pytest.fixture()
def campus():
    return [
        make_object(1, "red door", 10.0, 5.0),
        make_object(2, "blue door", 10.0, -5.0),
        make_object(3, "parking barrier", 11.5, -5.5),
        make_object(4, "bench", 4.0, 2.0),
        make_object(5, "bench", 8.0, 3.0),
        make_object(6, "tree", 6.0, 0.0),
        make_object(7, "lamp post", 2.0, -3.0),
    ]


ROBOT = np.array([0.0, 0.0, 0.0])


# ------------------------------------------------------------------------------- parsing
@pytest.mark.parametrize(
    ("text", "intent"),
    [
        ("stop", Intent.STOP),
        ("Stop here!", Intent.STOP),
        ("halt", Intent.STOP),
        ("cancel", Intent.CANCEL),
        ("never mind", Intent.CANCEL),
        ("come back to start", Intent.RETURN),
        ("come back", Intent.RETURN),
        ("go back to the start", Intent.RETURN),
        ("return home", Intent.RETURN),
        ("wait", Intent.WAIT),
        ("go to the red door", Intent.GO_TO),
        ("take me to the entrance", Intent.GO_TO),
        ("go back to the bench", Intent.GO_TO),
        ("the bench", Intent.GO_TO),
    ],
)
def test_intents(text, intent):
    cmd = parse_command(text)
    assert not isinstance(cmd, GoalRefused)
    assert cmd.intent == intent


@pytest.mark.parametrize(
    ("text", "seconds"),
    [("wait 5 seconds", 5.0), ("wait for two minutes", 120.0), ("wait", 10.0), ("pause 3", 3.0)],
)
def test_wait_duration(text, seconds):
    cmd = parse_command(text)
    assert cmd.intent == Intent.WAIT
    assert cmd.wait_s == pytest.approx(seconds)


def test_target_phrase_parts():
    t = parse_target("the second crimson door next to the parking barrier")
    assert t.noun == "door"
    assert t.colours == ("red",)
    assert t.ordinal == 2
    assert t.relation == "near"
    assert t.anchor.noun == "parking barrier"
    assert parse_target("the nearest bench").ordinal == 1
    assert parse_target("the bench to the left of the tree").relation == "left_of"
    assert parse_target("the") is None


@pytest.mark.parametrize(
    ("text", "revisit"),
    [
        ("go back to the bench", True),
        ("head back to the grey lamp post", True),
        ("return to the bench", True),
        ("go to the bench", False),
        ("find the bench", False),
        ("the bench", False),
    ],
)
def test_going_back_to_a_place_is_a_revisit(text, revisit):
    cmd = parse_command(text)
    assert cmd.intent == Intent.GO_TO
    assert cmd.target.noun in ("bench", "grey lamp post", "lamp post")
    assert cmd.target.revisit is revisit


def test_empty_command_refused():
    assert isinstance(parse_command("   "), GoalRefused)


# ------------------------------------------------------------------------------ matching
@pytest.mark.parametrize(
    ("text", "label"),
    [
        ("take me to the entrance", "door"),
        ("go to the doorway", "door"),
        ("head over to the crimson door", "red door"),
        ("go to the scarlet door", "red door"),
        ("drive to the navy door", "blue door"),
        ("go to the lamp", "lamp post"),
        ("take me to the parking barrier", "parking barrier"),
        ("find the park bench", "bench"),
    ],
)
def test_paraphrases_understood(resolver, campus, text, label):
    _cmd, out = resolver.handle(text, campus, ROBOT)
    assert isinstance(out, GoalAccepted), getattr(out, "reason", "")
    assert label in out.object.label
    assert out.score >= resolver.cfg.match_threshold


@pytest.mark.parametrize(
    "text", ["go to the moon", "asdf qwer", "take me to the pizza", "go to the elephant"]
)
def test_nonsense_refused_with_candidates(resolver, campus, text):
    _, out = resolver.handle(text, campus, ROBOT)
    assert isinstance(out, GoalRefused)
    assert "nothing known matches" in out.reason
    assert 1 <= len(out.candidates) <= resolver.cfg.n_candidates
    scores = [c.score for c in out.candidates]
    assert scores == sorted(scores, reverse=True)
    assert all(s < resolver.cfg.match_threshold for s in scores)


def test_colour_that_is_not_there_is_refused(resolver, campus):
    _, out = resolver.handle("go to the green door", campus, ROBOT)
    assert isinstance(out, GoalRefused)
    assert "green" in out.reason
    assert {c.label for c in out.candidates} >= {"red door", "blue door"}


def test_the_blue_door_is_not_the_teal_one_nearer(resolver):
    # high_curbs_goal: a teal glass door 7 m off was "the blue door", over the blue one 18 m off
    teal = make_object(1, "teal door", 5.1, 4.8)
    blue = make_object(2, "blue door", 17.4, 4.8)
    _, out = resolver.handle("go to the blue door", [teal, blue], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    for text in ("go to the turquoise door", "go to the cyan door", "go to the teal door"):
        assert parse_target(text).colours == ("teal",)
        _, out = resolver.handle(text, [teal, blue], ROBOT)
        assert isinstance(out, GoalAccepted) and out.object.id == 1, text


def test_a_tree_where_a_lamp_post_is_mapped_is_the_lamp_post(resolver):
    # narrow_sidewalks: the lamp post was mapped as "lamp post" (40 detections) and, at the
    # same point, as "tree" (37); "go to the tree" went to it, past the tree 5 m beyond
    lamp = make_object(1, "lamp post", 9.7, 1.2, size=0.1, seen=40)
    read_as_tree = make_object(2, "tree", 9.7, 1.2, size=0.3, seen=37)
    tree = make_object(3, "tree", 14.5, 2.7, size=1.2, seen=20)
    _, out = resolver.handle("go to the tree", [lamp, read_as_tree, tree], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 3
    _, out = resolver.handle("go to the lamp post", [lamp, read_as_tree, tree], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 1
    # the lamp post's detections count together where it was mapped twice
    lamps = [
        make_object(1, "lamp post", 9.7, 1.2, seen=7),
        make_object(4, "lamp post", 9.75, 1.2, seen=5),
    ]
    twice = make_object(2, "tree", 9.7, 1.25, size=0.3, seen=9)
    _, out = resolver.handle("go to the tree", [*lamps, twice, tree], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 3
    # read as a tree more often than as a lamp post, the tree stays; a tree 1 m off is another
    more = make_object(2, "tree", 9.7, 1.2, size=0.3, seen=45)
    _, out = resolver.handle("go to the tree", [lamp, more], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    beside = make_object(2, "tree", 9.7, 2.2, size=0.6, seen=10)
    _, out = resolver.handle("go to the tree", [lamp, beside], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    # the only tree: refused, saying why
    _, out = resolver.handle("go to the tree", [lamp, read_as_tree], ROBOT)
    assert isinstance(out, GoalRefused)
    assert out.reason == (
        "nothing known matches 'tree': the closest, tree #2, is where a lamp post (40 "
        "detections against 37) is mapped"
    )
    # a goal under way keeps its own
    idx, _, refused, _, _ = resolver._match(
        parse_target("the tree"), [lamp, read_as_tree], ROBOT[:2], held_id=2
    )
    assert refused is None and idx == [1]
    off = GoalResolver(resolver.encoder, GoalConfig(shared_place_m=None))
    _, out = off.handle("go to the tree", [lamp, read_as_tree], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    # the "tree" read off the lamp at the post's top is the post too (full run 7: a "tree" at
    # the lamp post's point, 38 detections against 43, was "the tree"); a door and the window
    # above it are not free-standing, and neither hides the other
    lamp_top = make_object(2, "tree", 9.7, 1.2, extent=(0.3, 0.3, 0.5), seen=37)
    lamp_top.position_m[2] = 4.0
    _, out = resolver.handle("go to the tree", [lamp, lamp_top, tree], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 3
    # a tie, or a few detections more, hides neither (campus_crowd's start: both seen 3
    # times, and with both hidden "the lamp post" went to a phantom)
    for n_lamp, n_tree in ((3, 3), (4, 3), (3, 4)):
        early = [
            make_object(1, "lamp post", 9.7, 1.2, size=0.1, seen=n_lamp),
            make_object(2, "tree", 9.7, 1.2, size=0.3, seen=n_tree),
        ]
        for text, want in (("go to the lamp post", 1), ("go to the tree", 2)):
            _, out = resolver.handle(text, early, ROBOT)
            assert isinstance(out, GoalAccepted) and out.object.id == want, (text, n_lamp)
    door = make_object(5, "door", 6.0, 4.7, extent=(1.0, 0.1, 2.0), seen=5)
    window = make_object(6, "window", 6.0, 4.7, extent=(1.0, 0.1, 1.0), seen=30)
    _, out = resolver.handle("go to the door", [door, window], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 5


def test_a_flat_tree_on_a_wall_is_no_tree(resolver):
    # narrow_sidewalks: at the white door, "go to the tree" went to a "tree" on the wall beside
    # it, 0.4 m wide and 0.1 m deep, over the tree 7 m off along the walk
    on_wall = make_object(1, "tree", 5.6, 4.7, extent=(0.4, 0.1, 1.0), seen=4)
    tree = make_object(2, "tree", 13.4, 2.7, extent=(0.6, 1.2, 3.0), seen=22)
    at_door = np.array([6.0, 3.7])
    _, out = resolver.handle("go to the tree", [on_wall, tree], at_door)
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    _, out = resolver.handle("go to the tree", [on_wall], at_door)
    assert isinstance(out, GoalRefused)
    assert out.reason == (
        "nothing known matches 'tree': the closest, tree #1, is 0.10 m deep, too flat for one "
        "(< 0.20 m)"
    )
    # a tree seen from one side, 0.2 m deep, is a tree; so is a flat door, and the goal under
    # way keeps its own tree down to half the depth
    side = make_object(3, "tree", 5.6, 4.0, extent=(0.8, 0.2, 2.0))
    _, out = resolver.handle("go to the tree", [side], at_door)
    assert isinstance(out, GoalAccepted) and out.object.id == 3
    door = make_object(4, "door", 5.6, 4.7, extent=(1.0, 0.05, 2.0))
    _, out = resolver.handle("go to the door", [door], at_door)
    assert isinstance(out, GoalAccepted)
    idx, _, refused, *_ = resolver._match(parse_target("the tree"), [on_wall], at_door, held_id=1)
    assert refused is None and idx == [0]
    off = GoalResolver(resolver.encoder, GoalConfig(min_depth_m={}))
    _, out = off.handle("go to the tree", [on_wall, tree], at_door)
    assert isinstance(out, GoalAccepted) and out.object.id == 1


def test_a_refusal_says_whether_a_kind_the_perception_sees_is_missing(resolver, campus):
    # worth looking round for: a door of another colour, a third bench, anything on an
    # empty map; not the moon, which no look will find
    for text, objs in [
        ("go to the green door", campus),
        ("go to the third bench", campus),
        ("take me to the entrance", []),
    ]:
        _, out = resolver.handle(text, objs, ROBOT)
        assert isinstance(out, GoalRefused) and out.unseen_kind, (text, out.reason)
    for text in ["go to the moon", "asdf qwer"]:
        _, out = resolver.handle(text, campus, ROBOT)
        assert isinstance(out, GoalRefused) and not out.unseen_kind, text


def test_relation_next_to(resolver, campus):
    _, out = resolver.handle("go to the door next to the barrier", campus, ROBOT)
    assert isinstance(out, GoalAccepted)
    assert out.object.id == 2


def test_relation_left_and_right(resolver, campus):
    # seen from the robot at the origin looking at the tree (6, 0): +y is left
    _, left = resolver.handle("go to the bench left of the tree", campus, ROBOT)
    assert isinstance(left, GoalAccepted) and left.object.id == 4
    objs = [*campus, make_object(8, "bench", 6.5, -2.0)]
    _, right = resolver.handle("go to the bench right of the tree", objs, ROBOT)
    assert isinstance(right, GoalAccepted) and right.object.id == 8
    _, none = resolver.handle("go to the bench right of the tree", campus, ROBOT)
    assert isinstance(none, GoalRefused)


def test_unknown_anchor_refused(resolver, campus):
    _, out = resolver.handle("go to the bench next to the fountain", campus, ROBOT)
    assert isinstance(out, GoalRefused)
    assert "anchor" in out.reason


def test_nearest_and_ordinals(resolver, campus):
    _, near = resolver.handle("go to the nearest bench", campus, ROBOT)
    assert near.object.id == 4
    _, second = resolver.handle("go to the second bench", campus, ROBOT)
    assert second.object.id == 5
    _, far = resolver.handle("go to the farthest bench", campus, ROBOT)
    assert far.object.id == 5
    _, third = resolver.handle("go to the third bench", campus, ROBOT)
    assert isinstance(third, GoalRefused) and "only 2" in third.reason
    # from the other side the order flips
    _, near2 = resolver.handle("go to the closest bench", campus, np.array([9.0, 3.0]))
    assert near2.object.id == 5


def test_empty_map_refused(resolver):
    _, out = resolver.handle("go to the door", [], ROBOT)
    assert isinstance(out, GoalRefused)


def test_return_to_start(resolver, campus):
    cmd, out = resolver.handle("come back to start", campus, ROBOT, start_pose=[1.0, 2.0, 0.5])
    assert cmd.intent == Intent.RETURN
    assert isinstance(out, GoalAccepted) and out.object is None
    np.testing.assert_allclose(out.pose, [1.0, 2.0, 0.5])
    _, none = resolver.handle("come back", campus, ROBOT)
    assert isinstance(none, GoalRefused)


def test_region_embedding_matches(resolver, encoder):
    # an object labelled only "object" whose region embedding says "bench"
    obj = make_object(9, "object", 3.0, 0.0)
    obj.embedding[:] = encoder.encode(["a wooden bench"])[0]
    _, out = resolver.handle("go to the bench", [obj], ROBOT)
    assert isinstance(out, GoalAccepted)


# ----------------------------------------------------------------------------- goal pose
def make_grid(
    untrav: np.ndarray,
    res: float = 0.1,
    origin=(0.0, 0.0),
    unknown: np.ndarray | None = None,
) -> GridLayers:
    """A flat grid: walkway cost 0.1, ``untrav`` cells lethal, ``unknown`` cells never seen."""
    z = np.zeros(untrav.shape, dtype=np.float32)
    cost = np.where(untrav, 1.0, 0.1).astype(np.float32)
    if unknown is not None:
        cost = np.where(unknown, np.nan, cost).astype(np.float32)
    return GridLayers(
        resolution_m=res,
        origin_xy_m=np.asarray(origin, dtype=np.float64),
        elevation_m=z,
        step_height_m=z,
        slope_rad=z,
        roughness_m=z,
        free_space_logodds=z,
        observations=np.ones(untrav.shape, dtype=np.int32),
        dynamic=z,
        curb=untrav.astype(np.float32),
        cost=cost,
        signed_distance_m=signed_distance(untrav, res, 5.0),
    )


def test_standoff_pose_in_front_and_clear():
    # walkway y in [0, 4] m between curbs; a door on the building edge at y = 4.5
    untrav = np.zeros((60, 120), dtype=bool)
    untrav[:5, :] = True  # curb/road below y = 0.5
    untrav[40:, :] = True  # building above y = 4.0
    grid = make_grid(untrav)
    cfg = GoalConfig()
    door = make_object(1, "door", 6.0, 4.2, size=1.0)
    pose = standoff_pose(door, np.array([1.0, 2.0]), grid, cfg)
    assert pose is not None
    ix, iy = int(pose[0] / 0.1), int(pose[1] / 0.1)
    assert grid.signed_distance_m[iy, ix] >= cfg.curb_margin_m
    assert pose[1] < 4.0  # on the walkway side of the door
    # it faces the door
    bearing = np.arctan2(4.2 - pose[1], 6.0 - pose[0])
    assert abs(np.angle(np.exp(1j * (pose[2] - bearing)))) < 1e-6


def test_standoff_pose_unreachable_region_refused(resolver):
    # the object sits in a walled-off pocket the robot cannot reach
    untrav = np.zeros((60, 120), dtype=bool)
    untrav[:, 60:64] = True
    grid = make_grid(untrav)
    obj = make_object(1, "bench", 9.0, 3.0)
    assert standoff_pose(obj, np.array([1.0, 3.0]), grid, GoalConfig()) is None
    _, out = resolver.handle("go to the bench", [obj], np.array([1.0, 3.0, 0.0]), grid)
    assert isinstance(out, GoalRefused) and "reachable" in out.reason


def test_a_refused_standoff_says_how_its_band_failed(resolver):
    # walled off: the band has free cells, but none the robot can reach
    untrav = np.zeros((60, 120), dtype=bool)
    untrav[:, 60:64] = True
    obj = make_object(1, "bench", 9.0, 3.0)
    pose, why = standoff_search(obj, np.array([1.0, 3.0]), make_grid(untrav), GoalConfig())
    assert pose is None and "free standoff cells connects to the robot" in why
    # a bench in a flower bed: every cell of its band is untraversable or within the margin
    bed = np.zeros((60, 120), dtype=bool)
    bed[:, 55:120] = True
    pose, why = standoff_search(obj, np.array([1.0, 3.0]), make_grid(bed), GoalConfig())
    assert pose is None and why.startswith("none of its") and "untraversable" in why
    _, out = resolver.handle("go to the bench", [obj], np.array([1.0, 3.0, 0.0]), make_grid(bed))
    assert isinstance(out, GoalRefused) and why in out.reason
    # two benches, both refused: the answer names each, the nearest (tried first) first
    far = make_object(2, "bench", 11.0, 3.0)
    _, out = resolver.handle(
        "go to the bench", [far, obj], np.array([1.0, 3.0, 0.0]), make_grid(bed)
    )
    assert isinstance(out, GoalRefused)
    assert out.reason.index("bench #1: none of its") < out.reason.index("nor in front of bench #2")


def test_an_accepted_goal_names_the_better_matches_it_passed_over(encoder):
    # the nearer bench stands inside a closed fence: no pose to stop at; the farther is taken
    # (ranked by the straight line: by the way to walk the fenced one would come last)
    resolver = GoalResolver(encoder, GoalConfig(rank_by_walking=False))
    yy, xx = np.mgrid[0:60, 0:120]
    r = np.hypot(xx * 0.1 + 0.05 - 3.0, yy * 0.1 + 0.05 - 3.0)
    fence = (r > 2.75) & (r < 2.95)
    near, far = make_object(1, "bench", 3.0, 3.0), make_object(2, "bench", 11.0, 4.5)
    robot = np.array([7.0, 0.5, np.pi])  # facing the near one, 4.7 m off; the far one 5.7 m
    _, out = resolver.handle("go to the bench", [far, near], robot, make_grid(fence))
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    assert len(out.passed_over) == 1 and out.passed_over[0].startswith("bench #1: ")
    # nothing in the way: nothing passed over
    _, out = resolver.handle("go to the bench", [far, near], robot)
    assert isinstance(out, GoalAccepted) and out.object.id == 1 and out.passed_over == ()
    # ... and how the two, equally good, were ranked: the distance weighted by the bearing
    # (the far one behind the robot counts 1.85 times its 5.7 m)
    assert [i for i, _ in out.ranking] == [1, 2]
    assert out.ranking[0][1] == pytest.approx(4.72 * 1.076, abs=0.02)
    assert out.ranking[1][1] == pytest.approx(5.66 * 1.854, abs=0.02)
    # one match: no ranking
    _, out = resolver.handle("go to the bench", [near], robot)
    assert isinstance(out, GoalAccepted) and out.ranking == ()


def test_other_kind_is_not_a_match(resolver):
    # "parking barrier" and "safety barrier" are close in MiniLM (0.63) but different kinds
    objs = [make_object(1, "safety barrier", 5.0, 0.0), make_object(2, "door", 8.0, 3.0)]
    _, out = resolver.handle("take me to the parking barrier", objs, ROBOT)
    assert isinstance(out, GoalRefused)
    assert "another kind" in out.reason
    assert out.candidates and out.candidates[0].label == "safety barrier"
    # the generic word still resolves to either kind
    _, any_barrier = resolver.handle("go to the barrier", objs, ROBOT)
    assert isinstance(any_barrier, GoalAccepted) and any_barrier.object.id == 1
    both = [*objs, make_object(3, "parking barrier", 12.0, 0.0)]
    _, parking = resolver.handle("take me to the parking barrier", both, ROBOT)
    assert isinstance(parking, GoalAccepted) and parking.object.id == 3


def test_standoff_pose_in_front_of_a_door_in_a_narrow_corridor():
    # a 1.8 m corridor (walls at y = +-0.9) and a 1 m wide door in the left wall, 2.6 m ahead:
    # the pose is in front of the door, not a door's width back towards the robot
    untrav = np.zeros((40, 200), dtype=bool)
    untrav[:11, :] = True  # wall below y = -0.9 (origin y = -2)
    untrav[29:, :] = True  # wall above y = +0.9
    grid = make_grid(untrav, origin=(0.0, -2.0))
    cfg = GoalConfig()
    door = make_object(1, "door", 4.0, 0.95, size=1.0)
    door.extent_m = np.array([1.0, 0.2, 2.0])
    robot = np.array([1.5, 0.0])
    pose = standoff_pose(door, robot, grid, cfg)
    assert pose is not None
    ix, iy = int(pose[0] / 0.1), int((pose[1] + 2.0) / 0.1)
    assert grid.signed_distance_m[iy, ix] >= cfg.curb_margin_m
    assert np.hypot(pose[0] - 4.0, pose[1] - 0.95) < 1.5
    assert np.hypot(*(pose[:2] - robot)) > 1.0
    # at least the standoff from the door's footprint, at most the largest standoff
    dx = max(abs(pose[0] - 4.0) - 0.5, 0.0)
    dy = max(abs(pose[1] - 0.95) - 0.1, 0.0)
    assert cfg.standoff_m <= np.hypot(dx, dy) <= cfg.max_standoff_m


def test_a_robot_already_in_front_of_the_door_has_arrived(resolver):
    # corridor_crowd's first door: the robot at the start is 2.2 m from the door's footprint,
    # inside the standoff band, on clear ground: "go to the door" is done where it stands
    untrav = np.zeros((40, 200), dtype=bool)
    untrav[:11, :] = True
    untrav[29:, :] = True
    grid = make_grid(untrav, origin=(0.0, -2.0))
    door = make_object(1, "door", 4.0, 0.95, size=1.0)
    door.extent_m = np.array([1.0, 0.2, 2.0])
    robot = np.array([1.5, 0.0, 0.0])
    _, out = resolver.handle("go to the door", [door], robot, grid)
    assert isinstance(out, GoalAccepted) and out.pose_checked
    assert np.allclose(out.pose[:2], robot[:2])
    assert out.pose[2] == pytest.approx(np.arctan2(0.95, 2.5))  # facing the door
    # 0.4 m off the axis the robot stands on the margin's edge (0.5 m from the wall), where
    # a pose is not as good as those nearer the axis: it goes to one of those
    beside = np.array([1.5, -0.4, 0.0])
    _, edge = resolver.handle("go to the door", [door], beside, grid)
    assert isinstance(edge, GoalAccepted)
    assert np.hypot(*(edge.pose[:2] - beside[:2])) > 0.3
    # without the rule the nearest band's pose is taken, 1 m and more from the robot
    moving = GoalResolver(resolver.encoder, GoalConfig(stay_in_band=False))
    _, out2 = moving.handle("go to the door", [door], robot, grid)
    assert isinstance(out2, GoalAccepted)
    assert np.hypot(*(out2.pose[:2] - robot[:2])) > 1.0


def test_object_beyond_the_map_is_accepted_with_an_unchecked_pose(resolver):
    # a 20 x 6 m local map; the door is 25 m ahead, beyond it: known object, ground unmapped
    untrav = np.zeros((60, 200), dtype=bool)
    untrav[:5, :] = True
    grid = make_grid(untrav)
    door = make_object(1, "door", 25.0, 3.0)
    assert not surroundings_mapped(door, grid, GoalConfig())
    _, out = resolver.handle("go to the door", [door], np.array([1.0, 3.0, 0.0]), grid)
    assert isinstance(out, GoalAccepted) and not out.pose_checked
    assert np.hypot(out.pose[0] - 25.0, out.pose[1] - 3.0) < 1.5  # on the robot's side
    # once mapped, the same object gets a checked pose on the map
    near = make_object(1, "door", 12.0, 3.0)
    assert surroundings_mapped(near, grid, GoalConfig())
    _, out2 = resolver.handle("go to the door", [near], np.array([1.0, 3.0, 0.0]), grid)
    assert isinstance(out2, GoalAccepted) and out2.pose_checked


def test_standoff_pose_moves_closer_once_the_ground_near_the_object_is_mapped():
    # a lamp post on the verge beyond the curb (y > 4.0); far from the robot the map is sparse:
    # only the band's far edge is known at first, so the first pose lies 2+ m from the post
    untrav = np.zeros((60, 200), dtype=bool)
    untrav[:5, :] = True  # road side
    untrav[40:, :] = True  # verge beyond the curb at y = 4.0
    post = make_object(1, "lamp post", 12.0, 4.3, size=0.2)
    full = make_grid(untrav)
    sparse = make_grid(untrav)
    cx, cy = full.cell_centers()
    near = np.hypot(cx[None, :] - 12.0, cy[:, None] - 4.3) < 2.2
    sparse.cost = np.where(near, np.nan, sparse.cost).astype(np.float32)
    cfg = GoalConfig()
    robot = np.array([2.0, 2.0])
    far_pose = standoff_pose(post, robot, sparse, cfg)
    near_pose = standoff_pose(post, robot, full, cfg)
    assert far_pose is not None and near_pose is not None
    d_far = standoff_distance(post, far_pose[:2])
    d_near = standoff_distance(post, near_pose[:2])
    assert d_far >= 2.0
    assert cfg.standoff_m <= d_near < cfg.standoff_m + cfg.standoff_step_m + 1e-9
    # the planner swaps to the fresh pose by this test: nearer by more than closer_pose_m
    assert d_near < d_far - cfg.closer_pose_m
    # the distance is to the footprint box: zero inside it, the gap outside it
    assert standoff_distance(post, np.array([12.05, 4.3])) == 0.0
    assert standoff_distance(post, np.array([12.0, 3.2])) == pytest.approx(1.0, abs=1e-9)


def test_glimpsed_objects_are_refused_until_confirmed(resolver):
    # a door fused from one detection is as often a mislabelled region as a door: refused
    # (the caller asks again), never a guess; a confirmed door wins over a nearer glimpse
    glimpse = make_object(1, "door", 1.0, 0.5)
    glimpse.n_observations = 1
    _, out = resolver.handle("go to the door", [glimpse], ROBOT)
    assert isinstance(out, GoalRefused) and "only glimpsed" in out.reason
    real = make_object(2, "door", 6.0, 3.0)
    _, out = resolver.handle("go to the door", [glimpse, real], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    glimpse.n_observations = GoalConfig().min_observations
    _, out = resolver.handle("go to the door", [glimpse, real], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 1  # confirmed and nearest


def test_a_door_a_hand_wide_is_not_a_door(resolver):
    # campus_crowd: a 0.17 m post on the lawn, seen 220 times as "green door" 4 m away, was
    # taken for "the door" over the real one (0.86 m wide) 17 m away
    post = make_object(1, "green door", 3.1, 3.9, size=0.17)
    post.n_observations = 220
    _, out = resolver.handle("take me to the door", [post], ROBOT)
    assert isinstance(out, GoalRefused) and "too narrow" in out.reason
    assert "green door #1" in out.reason and "0.17 m wide" in out.reason
    real = make_object(2, "door", 17.1, 4.7)
    real.extent_m = np.array([0.86, 0.05, 1.4])
    _, out = resolver.handle("take me to the door", [post, real], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    # other kinds are not held to a door's width: a lamp post is thin
    lamp = make_object(3, "lamp post", 9.7, 1.2, size=0.1)
    _, out = resolver.handle("go to the lamp post", [post, real, lamp], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 3
    # narrow_sidewalks: that lamp post read as a tree is no tree; the one 14 m on is
    pole_tree = make_object(4, "tree", 9.7, 1.2, size=0.1)
    tree = make_object(5, "tree", 13.6, 2.7, size=0.6)
    _, out = resolver.handle("go to the tree", [lamp, pole_tree, tree], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 5


def test_a_door_a_goal_reached_stays_a_door_seen_up_close(resolver):
    # corridor_crowd: the first door, reached and seen from 1 m, was mapped 0.6 m tall, so
    # "the second door" found no confirmed door left but a glimpsed one, and was refused
    first = make_object(1, "door", 2.5, 0.8, extent=(0.5, 0.05, 0.6), seen=27)
    second = make_object(5, "door", 9.5, -0.9, extent=(1.6, 0.05, 2.0), seen=20)
    here = np.array([1.6, 0.0, 0.3])
    _, out = resolver.handle("now go to the second door", [first, second], here)
    assert isinstance(out, GoalRefused)  # the first is not a door
    _, out = resolver.handle("go to the first door", [first, second], here)
    assert isinstance(out, GoalAccepted) and out.object.id == 5
    reached = np.array([[2.55, 0.8]])
    _, out = resolver.handle("go to the first door", [first, second], here, visited_xy=reached)
    assert isinstance(out, GoalAccepted) and out.object.id == 1
    _, out = resolver.handle("now go to the second door", [first, second], here, visited_xy=reached)
    assert isinstance(out, GoalAccepted) and out.object.id == 5
    # a knee-high thing far from where a goal ended is still no door
    _, out = resolver.handle(
        "go to the first door", [first, second], here, visited_xy=reached + 5.0
    )
    assert isinstance(out, GoalAccepted) and out.object.id == 5


def test_a_door_up_on_a_wall_is_not_a_door(resolver):
    # corridor_crowd: the yellow sign 1.3-1.9 m up on the corridor's wall, read as "blue door"
    # on 3 of 3 views (mapped from 0.8 m up), was taken for "the second door"
    occ = np.zeros((40, 120), bool)
    occ[31:, :] = True  # a wall along y = 3.1 m; the floor below it is at 0
    grid = make_grid(occ)
    grid.elevation_m[occ] = 2.5
    here = np.array([1.0, 2.0, 0.0])
    sign = make_object(12, "blue door", 5.0, 3.1, extent=(0.5, 0.1, 1.2), seen=3, views=3)
    sign.position_m = np.array([5.0, 3.1, 1.4])  # 0.8-2.0 m up
    _, out = resolver.handle("go to the blue door", [sign], here, grid)
    assert isinstance(out, GoalRefused), out
    assert "blue door #12" in out.reason and "0.80 m above the ground" in out.reason
    assert not len(out.glimpsed_m)  # nothing to look closer at
    door = make_object(5, "blue door", 9.5, 3.1, extent=(1.6, 0.1, 0.8), seen=5, views=5)
    door.position_m = np.array([9.5, 3.1, 0.7])  # 0.3-1.1 m up, as the LiDAR maps doors
    _, out = resolver.handle("go to the blue door", [sign, door], here, grid)
    assert isinstance(out, GoalAccepted) and out.object.id == 5
    # without a grid (nothing to measure the ground by), or for another kind, no such test
    _, out = resolver.handle("go to the blue door", [sign], here)
    assert isinstance(out, GoalAccepted) and out.object.id == 12
    lamp = make_object(3, "sign", 5.0, 3.1, extent=(0.5, 0.1, 1.2), seen=3, views=3)
    lamp.position_m = np.array([5.0, 3.1, 1.4])
    _, out = resolver.handle("go to the sign", [lamp], here, grid)
    assert isinstance(out, GoalAccepted) and out.object.id == 3


def test_a_knee_high_door_is_not_a_door(resolver):
    # campus_dense: a brick wall end 1.6 m from the waiting robot, seen 46 times as "red
    # door", 0.47 m tall, outnumbered the real red door (27 detections) and took the goal
    wall = make_object(25, "red door", 1.19, 1.11, extent=(0.19, 0.51, 0.47), seen=46)
    _, out = resolver.handle("go to the red door", [wall], ROBOT)
    assert isinstance(out, GoalRefused) and "too short" in out.reason
    assert "red door #25" in out.reason and "0.47 m tall" in out.reason
    real = make_object(2, "red door", 7.14, 4.74, extent=(1.03, 0.06, 1.96), seen=27)
    _, out = resolver.handle("go to the red door", [wall, real], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    # the real door dropped and made anew under another id: the new one takes the goal over
    again = make_object(50, "red door", 6.31, 4.79, extent=(1.15, 0.05, 1.8), seen=7)
    phrase = parse_command("go to the red door").target
    new = resolver.reresolve(phrase, [wall, again], ROBOT, np.array([0.3, 0.0]), 2)
    assert isinstance(new, GoalAccepted) and new.object.id == 50
    # other kinds are not held to a door's height: a bollard is low
    bollard = make_object(7, "bollard", 3.0, 1.0)
    bollard.extent_m = np.array([0.2, 0.2, 0.4])
    _, out = resolver.handle("go to the bollard", [wall, bollard], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 7
    # a goal keeps its own door down to the held share of the height
    wall.n_observations = 3
    real.extent_m = np.array([1.03, 0.06, 0.5])
    assert resolver.reresolve(phrase, [wall, real], ROBOT, np.array([0.3, 0.0]), 2) is None


def test_a_goal_keeps_its_door_while_its_width_shrinks_up_close(resolver):
    # narrow_sidewalks: the white door was 0.58 m wide in the object map when the goal took
    # it and 0.37 m with the robot 1.6 m from it; the goal left it for a door 17 m on
    phrase = parse_command("go to the white door").target
    origin = np.array([0.0, 0.0])
    near = make_object(15, "door", 7.8, 4.7)
    near.extent_m = np.array([0.37, 0.06, 1.2])
    far = make_object(41, "door", 25.2, 4.7)
    far.extent_m = np.array([0.88, 0.05, 1.5])
    assert resolver.reresolve(phrase, [near, far], origin, np.array([8.4, 3.6]), 15) is None
    # a new goal is still held to the full width, and so is the goal's object below the share
    _, out = resolver.handle("go to the white door", [near, far], origin)
    assert isinstance(out, GoalAccepted) and out.object.id == 41
    near.extent_m = np.array([0.2, 0.06, 1.2])
    new = resolver.reresolve(phrase, [near, far], origin, np.array([8.4, 3.6]), 15)
    assert isinstance(new, GoalAccepted) and new.object.id == 41


def test_reresolve_switches_only_when_the_map_changed_its_mind(resolver):
    phrase = parse_command("go to the door").target
    origin = np.array([0.0, 0.0])
    a = make_object(1, "door", 5.0, 2.0)
    b = make_object(2, "door", 5.4, 2.2)
    # the current object is still among the best matches: kept (no flip-flopping)
    assert resolver.reresolve(phrase, [a, b], origin, origin, 1) is None
    # merged away or dropped: the best remaining match takes over
    new = resolver.reresolve(phrase, [b], origin, origin, 1)
    assert isinstance(new, GoalAccepted) and new.object.id == 2
    # relabelled: another kind now, so the door is the other one
    a_window = make_object(1, "window", 5.0, 2.0)
    new = resolver.reresolve(phrase, [a_window, b], origin, origin, 1)
    assert new is not None and new.object.id == 2
    # nothing matches on this map (lost from view): the goal keeps its object
    assert resolver.reresolve(phrase, [a_window], origin, origin, 1) is None
    # ordinals count from where the command was given, not from where the robot is now
    second = parse_command("go to the second door").target
    c = make_object(3, "door", 12.0, 2.0)
    robot_now = np.array([11.0, 1.0])
    assert resolver.reresolve(second, [a, c], origin, robot_now, 3) is None
    new = resolver.reresolve(second, [a, c], origin, robot_now, 1)
    assert new is not None and new.object.id == 3


def test_a_goals_object_that_loses_its_colour_is_not_left_for_a_guessed_one(resolver, encoder):
    # narrow_sidewalks: the white door, taken as "white door", was read as a plain "door" a
    # second later (its region's embedding, on a brick wall, hinting another colour); the
    # goal went to a plain "door" 19 m on whose embedding hinted white
    phrase = parse_command("go to the white door").target
    origin = np.array([0.0, 0.0])
    taken = make_object(15, "door", 7.1, 4.7)
    taken.embedding[:] = encoder.encode(["brown door"])[0]
    far = make_object(34, "door", 25.9, 4.8)
    far.embedding[:] = encoder.encode(["white door"])[0]
    new = resolver.reresolve(phrase, [taken, far], origin, np.array([1.0, 0.5]), 15)
    assert new is not None and new.object.id == 34  # as before, with the label not known
    kept = resolver.reresolve(
        phrase, [taken, far], origin, np.array([1.0, 0.5]), 15, current_label="white door"
    )
    assert kept is None
    # one the perception names white now still takes over; one named another colour is left
    named = make_object(16, "white door", 6.6, 4.7)
    new = resolver.reresolve(
        phrase, [make_object(15, "black door", 7.1, 4.7), named, far], origin, origin, 15,
        current_label="white door",
    )  # fmt: skip
    assert new is not None and new.object.id == 16
    # demo_red_door: named another colour now, with no other named white, it is kept, not
    # left for the plain "door" whose colour is guessed
    flipped = make_object(15, "black door", 7.1, 4.7)
    kept = resolver.reresolve(
        phrase, [flipped, far], origin, np.array([1.0, 0.5]), 15, current_label="white door"
    )
    assert kept is None
    # taken as a plain "door", it has no colour to keep: as before
    new = resolver.reresolve(
        phrase, [taken, far], origin, np.array([1.0, 0.5]), 15, current_label="door"
    )
    assert new is not None and new.object.id == 34


def test_reresolve_switches_to_a_match_confirmed_later_much_nearer(resolver):
    # campus_crowd: "take me to the door" was made on a window read as a door 17 m off; the
    # real door, 9 m off, was confirmed (matched) only on the way there
    phrase = parse_command("take me to the door").target
    origin = np.array([8.85, 0.55])
    far = make_object(12, "door", 25.4, 4.7)
    near = make_object(4, "blue door", 16.9, 4.7)
    robot = np.array([11.8, 0.4])
    made = resolver.resolve(phrase, [far], np.r_[origin, 0.3])
    assert isinstance(made, GoalAccepted) and made.match_ids == {12}
    known = made.match_ids
    new = resolver.reresolve(phrase, [far, near], origin, robot, 12, known_ids=known)
    assert isinstance(new, GoalAccepted) and new.object.id == 4 and new.match_ids == {4, 12}
    # seen less often than the current one (a walker read as a door a few times): kept
    near.n_observations = far.n_observations - 1
    assert resolver.reresolve(phrase, [far, near], origin, robot, 12, known_ids=known) is None
    near.n_observations = far.n_observations
    # a match the goal was made with, or any when the goal's matches are not known: kept
    assert resolver.reresolve(phrase, [far, near], origin, robot, 12, known_ids={4, 12}) is None
    assert resolver.reresolve(phrase, [far, near], origin, robot, 12) is None
    # once there, the nearer one stays (a current best match is always kept)
    assert resolver.reresolve(phrase, [far, near], origin, origin, 4, known_ids=known) is None
    # nearer by less than nearer_match_m: no flip-flopping
    closer = make_object(5, "door", 24.0, 4.7)
    assert resolver.reresolve(phrase, [far, closer], origin, origin, 12, known_ids=known) is None
    # ranked as at the command: one behind the heading it had then is not nearer
    behind = make_object(6, "door", 2.0, 0.55)
    ahead = make_object(7, "door", 19.0, 0.55)
    objs, k7 = [ahead, behind], frozenset({7})
    assert (
        resolver.reresolve(phrase, objs, origin, origin, 7, heading_rad=0.0, known_ids=k7) is None
    )
    new = resolver.reresolve(phrase, objs, origin, origin, 7, known_ids=k7)
    assert new is not None and new.object.id == 6
    # campus_large_tour: not back to where an object the goal left was, under a new id
    left = np.array([[1.0, 0.5], [2.3, 0.7]])
    assert resolver.reresolve(phrase, objs, origin, origin, 7, known_ids=k7, left_xy=left) is None
    new = resolver.reresolve(phrase, objs, origin, origin, 7, known_ids=k7, left_xy=left + 3.0)
    assert new is not None and new.object.id == 6


def test_colour_guessed_from_the_embedding_ranks_but_does_not_rule_out(resolver, encoder):
    # labels without a colour word: the colour is only guessed from the region embedding, too
    # weak to refuse on (a grey lamp post's embedding can rank grey last), but it still ranks
    brown = make_object(1, "lamp post", 4.0, 0.0)
    brown.embedding[:] = encoder.encode(["brown lamp post"])[0]
    grey = make_object(2, "lamp post", 9.0, 0.0)
    grey.embedding[:] = encoder.encode(["grey lamp post"])[0]
    assert resolver._region_colour(brown.embedding / np.linalg.norm(brown.embedding), "lamp post")
    _, out = resolver.handle("go back to the grey lamp post", [brown], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 1
    _, both = resolver.handle("go back to the grey lamp post", [brown, grey], ROBOT)
    assert isinstance(both, GoalAccepted) and both.object.id == 2  # farther, but grey
    # a colour the perception named in the label still rules the others out
    _, out = resolver.handle("go to the grey door", [make_object(3, "red door", 4.0, 0.0)], ROBOT)
    assert isinstance(out, GoalRefused) and "grey" in out.reason


def test_a_colour_the_perception_named_beats_a_nearer_unnamed_one(resolver, encoder):
    # high_curbs_goal: "go to the blue door" went to a plain "door" 9 m away, not to the door
    # the perception had named blue 18 m away (the unknown colour cost less than the
    # ambiguity margin, and the distance then decided)
    plain = make_object(1, "door", 3.0, 0.0)
    blue = make_object(2, "blue door", 18.0, 4.0)
    _, out = resolver.handle("go to the blue door", [plain, blue], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    # with no door named blue, the unnamed one is still a candidate
    _, out = resolver.handle("go to the blue door", [plain], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 1
    # a door whose embedding only suggests blue does not count as named
    hinted = make_object(3, "door", 2.0, 0.0)
    hinted.embedding[:] = encoder.encode(["blue door"])[0]
    _, out = resolver.handle("go to the blue door", [hinted, blue], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 2


def test_going_back_prefers_the_match_on_the_robots_trail(resolver, encoder):
    # campus_crowd: sent back to the grey lamp post it had reached, the robot was sent to
    # another lamp post far beyond the door, whose embedding looked greyer
    visited = make_object(1, "lamp post", 9.7, 1.2)
    visited.embedding[:] = encoder.encode(["brown lamp post"])[0]
    beyond = make_object(2, "lamp post", 27.6, 1.2)
    beyond.embedding[:] = encoder.encode(["grey lamp post"])[0]
    robot = np.array([18.0, 1.5, 0.0])
    trail = np.array([[x, 0.3] for x in np.arange(0.0, 18.0, 0.5)])
    objs = [visited, beyond]
    _, out = resolver.handle("go back to the grey lamp post", objs, robot, trail_xy=trail)
    assert isinstance(out, GoalAccepted) and out.object.id == 1
    # "go to" the grey lamp post is not a revisit: the greyer one wins
    _, out = resolver.handle("go to the grey lamp post", objs, robot, trail_xy=trail)
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    # without a trail, or with none of the matches near it, "back" is matched as "go to"
    _, out = resolver.handle("go back to the grey lamp post", objs, robot)
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    far_trail = np.array([[0.0, -20.0], [5.0, -20.0]])
    _, out = resolver.handle("go back to the grey lamp post", objs, robot, trail_xy=far_trail)
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    # the one far away named "grey lamp post" by the perception: the place the robot has been
    # to still wins a "back to" (a campus_crowd run was sent to one 7 m from the one reached)
    named = make_object(2, "grey lamp post", 27.6, 1.2)
    named.embedding[:] = encoder.encode(["grey lamp post"])[0]
    _, out = resolver.handle(
        "go back to the grey lamp post", [visited, named], robot, trail_xy=trail
    )
    assert isinstance(out, GoalAccepted) and out.object.id == 1
    _, out = resolver.handle("go to the grey lamp post", [visited, named], robot, trail_xy=trail)
    assert isinstance(out, GoalAccepted) and out.object.id == 2


def test_going_back_takes_the_match_a_goal_reached_not_one_beside_another_place(resolver):
    # campus_crowd: the first goal reached the lamp post at (9.7, 1.2), the second the door at
    # (17.4, 4.7); "go back to the grey lamp post" went to a "lamp post" seen 4 times in 8
    # views 1.1 m from the door, within the revisit radius of a place the robot had been to
    reached = make_object(1, "lamp post", 9.7, 1.2, seen=20, views=22)
    beside = make_object(2, "lamp post", 18.5, 4.7, seen=4, views=8)
    robot = np.array([18.0, 2.3, 1.4])
    visited = np.array([[9.7, 1.2], [17.4, 4.7]])
    objs = [reached, beside]
    _, out = resolver.handle("go back to the grey lamp post", objs, robot, visited_xy=visited)
    assert isinstance(out, GoalAccepted) and out.object.id == 1
    # two matches at places goals reached: the nearer one, as for "go to"
    visited = np.array([[9.7, 1.2], [18.5, 4.7]])
    _, out = resolver.handle("go back to the grey lamp post", objs, robot, visited_xy=visited)
    assert isinstance(out, GoalAccepted) and out.object.id == 2


def test_going_back_prefers_the_object_a_goal_reached_over_one_beside_the_trail(resolver):
    # campus_crowd: the robot reached the lamp post at (9.7, 1.2), went on to the door at
    # (18, 5.5) and, sent back to the grey lamp post, was sent to a "grey lamp post" fused from
    # a few frames beside the path to the door (18, 0.6), nearer it and on its trail too
    reached = make_object(1, "lamp post", 9.7, 1.2)
    beside = make_object(2, "grey lamp post", 18.0, 0.6)
    robot = np.array([18.0, 4.5, 1.57])
    trail = np.array([[x, 0.8] for x in np.arange(0.0, 18.5, 0.5)] + [[18.0, 2.0], [18.0, 4.0]])
    objs = [reached, beside]
    _, out = resolver.handle("go back to the grey lamp post", objs, robot, trail_xy=trail)
    assert isinstance(out, GoalAccepted) and out.object.id == 2  # by the trail alone
    visited = np.array([[9.7, 1.2], [18.1, 5.6]])
    _, out = resolver.handle(
        "go back to the grey lamp post", objs, robot, trail_xy=trail, visited_xy=visited
    )
    assert isinstance(out, GoalAccepted) and out.object.id == 1
    # a visited place that holds no match leaves the trail rule; "go to" ignores both
    _, out = resolver.handle(
        "go back to the grey lamp post", objs, robot, trail_xy=trail, visited_xy=visited[1:]
    )
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    _, out = resolver.handle(
        "go to the grey lamp post", objs, robot, trail_xy=trail, visited_xy=visited
    )
    assert isinstance(out, GoalAccepted) and out.object.id == 2


def test_the_tree_ahead_wins_over_one_as_near_behind(resolver):
    # narrow_sidewalks: once the robot had looked round, "go to the tree" took a tree abeam
    # 12.5 m off over the one 14.7 m ahead that the user was looking at
    ahead = make_object(1, "tree", 14.4, 2.7)
    abeam = make_object(2, "tree", 2.6, 12.3)
    facing_x = np.array([0.0, 0.5, 0.0])
    _, out = resolver.handle("go to the tree", [ahead, abeam], facing_x)
    assert isinstance(out, GoalAccepted) and out.object.id == 1
    # facing the other one, it wins; without a heading the plain distance decides
    _, out = resolver.handle("go to the tree", [ahead, abeam], np.array([0.0, 0.5, 1.4]))
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    _, out = resolver.handle("go to the tree", [ahead, abeam], np.array([0.0, 0.5]))
    assert isinstance(out, GoalAccepted) and out.object.id == 2
    # much nearer behind still beats far ahead; "the nearest" is the plain distance
    behind = make_object(3, "tree", -3.0, 0.5)
    _, out = resolver.handle("go to the tree", [ahead, behind], facing_x)
    assert isinstance(out, GoalAccepted) and out.object.id == 3
    _, out = resolver.handle("go to the nearest tree", [ahead, abeam], facing_x)
    assert isinstance(out, GoalAccepted) and out.object.id == 2


def test_the_bearing_weight_is_the_straight_lines_however_long_the_way(encoder, resolver):
    # narrow_sidewalks, after the white door: the tree straight ahead (9.2 m off) had no way
    # to it on the grid (its ground mapped lethal), so it ranked as a straight line over
    # unseen ground (31 m); the one abeam-left (8.7 m off) was 20 m to walk. The bearing
    # weight divided the way by the walk (31 m) instead of the straight line and counted
    # the tree ahead as 73 deg off: 42 against 32, the one abeam went
    here = np.array([4.3, 3.7, 0.0])
    pos = np.array([[13.4, 2.9], [2.5, 12.2]])
    walk = np.array([np.inf, 20.3])
    key = resolver._distance_key(pos, here[:2], 0.0, walk)
    unseen_m = 1.0 + 4.0 * 0.6
    straight = np.hypot(*(pos - here[:2]).T)
    cos_b = (pos[:, 0] - here[0]) / straight
    assert key == pytest.approx([unseen_m * straight[0], 20.3] * (1.0 + 0.5 * (1.0 - cos_b)))
    assert key[0] < key[1]
    # a way three times the straight line ahead counts as ahead: no bearing weight
    assert resolver._distance_key(pos[:1], here[:2], 0.0, np.array([27.6]))[0] == pytest.approx(
        27.6 * (1.0 + 0.5 * (1.0 - cos_b[0]))
    )
    # the same through resolve: the tree ahead off the grid, the one abeam on it behind a
    # wall to walk round
    wall = np.zeros((130, 90), dtype=bool)  # x 0-9 m, y 0-13 m
    wall[60:63, :70] = True  # y 6.0-6.3 m, x 0-7 m
    grid = dataclasses.replace(make_grid(wall), cost=np.where(wall, 1.0, 0.2).astype(np.float32))
    ahead = make_object(1, "tree", 13.4, 2.9, seen=20)
    abeam = make_object(2, "tree", 2.5, 12.2, seen=20)
    out = resolver.resolve(parse_target("the tree"), [ahead, abeam], here, grid)
    assert isinstance(out, GoalAccepted) and out.object.id == 1, out.ranking


def test_ordinals_count_distinct_objects(resolver):
    # door #1 fused twice (two instances 0.8 m apart) is one door: the second door is #3
    d1a, d1b = make_object(1, "door", 2.5, 0.9), make_object(2, "door", 3.3, 0.9)
    d2 = make_object(3, "door", 9.5, -0.9)
    _, out = resolver.handle("now go to the second door", [d1a, d1b, d2], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 3
    _, out = resolver.handle("go to the last door", [d1a, d1b, d2], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 3
    # said in front of door #1, "the second door" is the next one beyond it
    at_door = np.array([2.6, -0.4, 1.57])
    _, out = resolver.handle("go to the second door", [d1a, d1b, d2], at_door)
    assert isinstance(out, GoalAccepted) and out.object.id == 3
    # a map that holds only one door refuses the second one rather than picking another
    _, out = resolver.handle("now go to the second door", [d1a, d1b], ROBOT)
    assert isinstance(out, GoalRefused) and "only 1 door" in out.reason
    # a wide door split 1.8 m apart along its wall (centres beyond ordinal_separation_m,
    # footprints 1.2 m apart) is still one door; footprints 1.85 m apart are two
    wide = make_object(1, "door", 2.30, 0.90, extent=(0.7, 0.1, 1.0))
    split = make_object(2, "door", 4.10, 0.94, extent=(0.5, 0.1, 1.0))
    _, out = resolver.handle("now go to the second door", [wide, split], ROBOT)
    assert isinstance(out, GoalRefused) and "only 1 door" in out.reason, out
    apart = make_object(2, "door", 4.80, 0.94, extent=(0.6, 0.1, 1.0))
    _, out = resolver.handle("now go to the second door", [wide, apart], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 2


def test_counting_ordinals_leave_out_what_is_behind_the_robot(resolver):
    # corridor_crowd: a door read on the wall behind the start, 1.7 m off, was "the first
    # door", so "the second door" was the first one 2.4 m ahead
    behind = make_object(8, "door", -1.7, 0.4)
    first, second = make_object(1, "door", 2.2, 0.8), make_object(5, "door", 9.5, -0.9)
    doors = [behind, first, second]
    # nor one 1 m behind-right of it (114 deg off the heading)
    _, out = resolver.handle(
        "now go to the second door", [make_object(12, "door", -0.4, -0.9), first, second], ROBOT
    )
    assert isinstance(out, GoalAccepted) and out.object.id == 5
    assert parse_target("the second door").ahead and parse_target("the next door").ahead
    assert not parse_target("the nearest door").ahead
    _, out = resolver.handle("now go to the second door", doors, ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 5
    _, out = resolver.handle("go to the first door", doors, ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 1
    _, out = resolver.handle("go to the nearest door", doors, ROBOT)  # all round
    assert isinstance(out, GoalAccepted) and out.object.id == 8
    _, out = resolver.handle("now go to the second door", [behind, first], ROBOT)
    assert isinstance(out, GoalRefused) and "only 1 door known ahead" in out.reason
    # all round when asked so
    all_round = GoalResolver(resolver.encoder, GoalConfig(ordinal_ahead_deg=180.0))
    _, out = all_round.handle("now go to the second door", doors, ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 1


def test_flickers_beside_a_well_seen_object_do_not_count(resolver):
    # passers-by mislabelled "door" on a few frames, next to the robot, beside the real door
    # seen ten times as often: neither "the door" nor "the second door"
    door = make_object(1, "door", 2.3, 0.8)
    door.n_observations = 43
    flicker = make_object(2, "door", 0.7, 0.2)
    flicker.n_observations = 4
    _, out = resolver.handle("go to the door", [flicker, door], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 1
    _, out = resolver.handle("now go to the second door", [flicker, door], ROBOT)
    assert isinstance(out, GoalRefused) and "only 1 door" in out.reason
    # a second door seen a fair share as often counts
    far = make_object(3, "door", 9.5, -0.9)
    far.n_observations = 12
    _, out = resolver.handle("now go to the second door", [flicker, door, far], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 3


def test_a_door_mostly_hidden_counts_when_seen_whenever_in_view(resolver):
    # corridor_crowd: the brown door down the wall is behind walkers on most frames; seen 8
    # times in 8 frames that had it in view, while the door beside the robot was seen 60
    # times. A wall patch read as a door 3 times in 14 views stays a flicker, and so do
    # 4 in 4 and 3 in 6 (too few to tell).
    door = make_object(1, "door", 2.3, 0.8, seen=60, views=60)
    patch = make_object(2, "door", 5.0, 0.9, seen=3, views=14)
    hidden = make_object(3, "door", 9.5, -0.9, seen=8, views=8)
    _, out = resolver.handle("now go to the second door", [door, patch], ROBOT)
    assert isinstance(out, GoalRefused) and "only 1 door" in out.reason
    for n, views in ((4, 4), (3, 6)):
        patch.n_observations, patch.n_views = n, views
        _, out = resolver.handle("now go to the second door", [door, patch], ROBOT)
        assert isinstance(out, GoalRefused) and "only 1 door" in out.reason, (n, views)
    _, out = resolver.handle("now go to the second door", [door, patch, hidden], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 3
    # seen often, but on a fifth of the frames that had it in view: a flicker all the same
    sign = make_object(4, "door", 5.0, -0.9, seen=14, views=70)
    _, out = resolver.handle("now go to the second door", [door, sign], ROBOT)
    assert isinstance(out, GoalRefused) and "only 1 door" in out.reason
    # the only one of its kind a flicker: refused, saying so (not a failure of the resolver)
    _, out = resolver.handle("go to the door", [sign], ROBOT)
    assert isinstance(out, GoalRefused) and "flicker" in out.reason, out
    assert "door #4 detected on 14 of the 70 frames" in out.reason
    _, out = resolver.handle("now go to the second door", [sign], ROBOT)
    assert isinstance(out, GoalRefused) and "flicker" in out.reason, out
    lenient = GoalResolver(resolver.encoder, GoalConfig(flicker_view_share=None))
    _, out = lenient.handle("now go to the second door", [door, sign], ROBOT)
    assert isinstance(out, GoalAccepted) and out.object.id == 4
    # views unknown (0): the evidence ratio alone decides
    hidden.n_views = 0
    _, out = resolver.handle("now go to the second door", [door, patch, hidden], ROBOT)
    assert isinstance(out, GoalRefused)
    # and with the rule off
    hidden.n_views = 8
    off = GoalResolver(resolver.encoder, GoalConfig(view_admit_odds=None))
    _, out = off.handle("now go to the second door", [door, patch, hidden], ROBOT)
    assert isinstance(out, GoalRefused)


def test_a_goal_named_in_its_colour_is_not_traded_for_a_door_of_guessed_colour(resolver):
    # campus_dense: "go to the red door" took the red door 8.6 m off (seen 3 times); on the
    # way a brick wall beside the start, read as a plain "door" on 42 of 42 views, outnumbered
    # it and took the goal over, and the robot got stuck in the crowd turning back
    phrase = parse_command("go to the red door").target
    origin = np.array([0.0, 0.0])
    red = make_object(12, "red door", 7.09, 4.75, extent=(0.8, 0.1, 1.9), seen=3, views=3)
    wall = make_object(30, "door", 0.74, 4.8, extent=(0.9, 0.1, 1.9), seen=42, views=42)
    assert resolver.reresolve(phrase, [red, wall], origin, np.array([3.0, 2.0]), 12) is None
    # another door named red may take it over (the real one made anew under another id)
    again = make_object(50, "red door", 6.9, 4.8, extent=(0.9, 0.1, 1.9), seen=42, views=42)
    new = resolver.reresolve(phrase, [wall, again], origin, np.array([3.0, 2.0]), 12)
    assert isinstance(new, GoalAccepted) and new.object.id == 50


def test_equally_good_matches_rank_by_the_way_to_walk_to_them(encoder, resolver):
    # narrow_sidewalks' white door: two trees 10 m off; the one behind the building is 0.1 m
    # nearer in a straight line, the one along the walk far nearer to walk to
    untrav = np.zeros((200, 200), dtype=bool)
    untrav[50:120, :90] = True  # the building, x 0-9 m, y 5-12 m
    along = make_object(1, "tree", 14.4, 3.2, seen=20)
    behind = make_object(2, "tree", 4.4, 13.4, seen=20)
    here = np.array([4.4, 3.5])  # no heading: the robot faces the door it reached
    straight = GoalResolver(encoder, GoalConfig(rank_by_walking=False))
    # the building mapped whole, or only its front with the rest unseen (as from its door)
    unseen = np.zeros_like(untrav)
    unseen[51:120, :90] = True
    front = untrav.copy()
    front[51:120, :90] = False
    for grid in (make_grid(untrav), make_grid(front, unknown=unseen)):
        out = resolver.resolve(parse_target("the tree"), [along, behind], here, grid)
        assert isinstance(out, GoalAccepted) and out.object.id == 1
        out = straight.resolve(parse_target("the tree"), [along, behind], here, grid)
        assert isinstance(out, GoalAccepted) and out.object.id == 2
    # the grid measures nothing beyond itself: there the straight line ranks as before
    grid = make_grid(untrav)
    far = make_object(3, "tree", 4.4, 23.0, seen=20)
    nearer = make_object(4, "tree", 24.0, 3.5, seen=20)
    out = resolver.resolve(parse_target("the tree"), [far, nearer], here, grid)
    assert isinstance(out, GoalAccepted) and out.object.id == 3
    cfg = GoalConfig()
    assert np.isinf(walking_distance_m(grid, here, np.array([[24.0, 3.5]]), 0.5, cfg))
    # counted as the planner counts it: walkway (cost 0.1) at 1.4 per metre, the last
    # straight stretch to the tree as unseen ground
    walk = walking_distance_m(grid, here, np.array([[14.4, 3.2]]), 2.8, cfg)[0]
    per_m, unseen_m = 1.0 + 4.0 * 0.1, 1.0 + 4.0 * 0.6
    assert per_m * 10.0 - 0.5 < walk < per_m * 7.2 + unseen_m * 2.8 + 0.5
