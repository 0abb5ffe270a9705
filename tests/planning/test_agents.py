"""Moving-point detection, grid clustering and Kalman/Hungarian tracking of walkers."""

from __future__ import annotations

import numpy as np
import pytest

from planning.agents import (
    AgentCluster,
    AgentTracker,
    AgentTrackerConfig,
    cluster_points,
    moving_point_mask,
    person_shaped_mask,
    seen_side_offset_m,
    track_capture_mask,
    wall_piece,
)
from planning.mapper_eval import (
    SyntheticStreet,
    TrackFrame,
    evaluate_against_ground_truth,
    range_errors,
)
from planning.traversability import TraversabilityMapper

SENSOR = np.array([-6.0, -6.0])


def _walker_points(c: np.ndarray, rng: np.random.Generator, n: int = 80) -> np.ndarray:
    """Returns off a 0.25 m radius, 1.7 m tall cylinder as a LiDAR at ``SENSOR`` gets them:
    rays at random azimuths across it, each meeting the side that faces the sensor."""
    d = float(np.hypot(*(c - SENSOR)))
    to_c = np.arctan2(*(c - SENSOR)[::-1])
    phi = rng.uniform(-1.0, 1.0, n) * np.arcsin(0.25 / d)
    t = d * np.cos(phi) - np.sqrt(np.maximum(0.25**2 - (d * np.sin(phi)) ** 2, 0.0))
    a = to_c + phi
    xy = SENSOR + t[:, None] * np.c_[np.cos(a), np.sin(a)] + rng.normal(0, 0.02, (n, 2))
    return np.c_[xy, rng.uniform(0.2, 1.7, n)]


def _pole_points(
    c: np.ndarray, radius: float, top: float, rng: np.random.Generator, n: int = 80
) -> np.ndarray:
    """Points on the sensor's half of a vertical cylinder from the ground to ``top``."""
    toward = np.arctan2(*(SENSOR - c)[::-1])
    a = toward + rng.uniform(-np.pi / 2, np.pi / 2, n)
    xy = c + radius * np.c_[np.cos(a), np.sin(a)] + rng.normal(0, 0.01, (n, 2))
    return np.c_[xy, rng.uniform(0.2, top, n)]


def _crossing(steps: int = 60, dt: float = 0.1):
    t = dt * np.arange(steps)
    a = np.c_[np.zeros(steps), -3.0 + 1.2 * t]  # walks +y
    b = np.c_[-3.0 + 1.2 * t, np.full(steps, 0.9)]  # walks +x, passes 0.64 m from a
    return t, a, b


def test_tracker_keeps_ids_through_a_crossing() -> None:
    rng = np.random.default_rng(0)
    t, a, b = _crossing()
    tracker = AgentTracker()
    cfg = tracker.cfg
    est, truth = [], []
    for k, tk in enumerate(t):
        stamp = round(tk * 1e9)
        pts = np.vstack([_walker_points(a[k], rng), _walker_points(b[k], rng)])
        clusters = cluster_points(pts, np.ones(len(pts), bool), cfg)
        agents = tracker.update(clusters, stamp)
        truth.append(TrackFrame(stamp, np.array([1, 2]), np.vstack([a[k], b[k]])))
        if agents:
            est.append(
                TrackFrame(
                    stamp,
                    np.array([g.id for g in agents]),
                    np.array([g.position_m for g in agents]),
                )
            )
    m = evaluate_against_ground_truth(agent_estimates=est, agent_truth=truth)["agents"]
    assert m["id_switches"] == 0, m
    assert m["position_error_mean_m"] < 0.25, m
    assert m["matches"] >= 2 * (len(t) - cfg.confirm_hits) - 4, m
    assert m["truth_positions"] == 2 * len(t) and m["recall"] == m["matches"] / (2 * len(t))
    final = tracker.agents()
    assert len(final) == 2
    v = {g.id: g.velocity_mps for g in final}
    speeds = sorted(np.linalg.norm(x) for x in v.values())
    np.testing.assert_allclose(speeds, [1.2, 1.2], atol=0.2)


def test_a_cluster_seen_from_one_side_is_centred_behind_its_returns() -> None:
    # the returns come off the walker's near side: their centroid lies some pi r / 4 nearer
    # the sensor than his centre, more up close (a walker at the crowd's 0.85 m from the
    # robot was tracked 0.6 m off, his body touching the footprint; with the half circle's
    # 2 r / pi, 0.07 m nearer than he was)
    rng = np.random.default_rng(3)
    cfg = AgentTrackerConfig()
    for centre in (
        np.array([0.0, 0.0]),
        np.array([-5.0, -2.0]),
        np.array([-6.0, -5.0]),
        SENSOR + np.array([0.75, 0.0]),  # the crowd's keep-out, from the LiDAR
        SENSOR + np.array([0.5, -0.4]),
    ):
        pts = _walker_points(centre, rng, n=400)
        mask = np.ones(len(pts), bool)
        (raw,) = cluster_points(pts, mask, cfg)
        (seen,) = cluster_points(pts, mask, cfg, sensor_xy=SENSOR)
        assert np.hypot(*(raw.position_m - centre)) > 0.17
        assert np.hypot(*(seen.position_m - centre)) < 0.015
        # the half circle's 2 r / pi (0.16 m) leaves him nearer the sensor than he is
        away = raw.position_m - SENSOR
        fixed = raw.position_m + 0.16 * away / np.hypot(*away)
        assert np.hypot(*(fixed - SENSOR)) - np.hypot(*(centre - SENSOR)) < -0.03
    off = AgentTrackerConfig(seen_body_radius_m=None)
    (plain,) = cluster_points(pts, np.ones(len(pts), bool), off, sensor_xy=SENSOR)
    np.testing.assert_allclose(plain.position_m, raw.position_m)


def test_a_lidars_returns_off_a_body_lie_pi_r_over_4_in_front_of_its_axis() -> None:
    rng = np.random.default_rng(5)
    assert seen_side_offset_m(1e4, 0.25) == pytest.approx(0.25 * np.pi / 4, abs=5e-4)
    near = [seen_side_offset_m(d, 0.25) for d in (0.5, 0.75, 1.0, 3.0, 10.0)]
    assert near == sorted(near, reverse=True) and near[1] == pytest.approx(0.221, abs=1e-3)
    assert seen_side_offset_m(0.1, 0.25) == pytest.approx(0.25, abs=0.01)  # inside: its edge
    for d in (0.75, 3.0):
        c = SENSOR + np.array([d, 0.0])
        pts = _walker_points(c, rng, n=20000)
        got = c[0] - pts[:, 0].mean()
        assert got == pytest.approx(seen_side_offset_m(d, 0.25), abs=0.005)


def test_prediction_is_constant_velocity() -> None:
    tracker = AgentTracker(AgentTrackerConfig(confirm_hits=2))
    for k in range(10):
        c = AgentCluster(np.array([0.1 * k, 0.0]), 0.3, 50, np.arange(3))
        agents = tracker.update([c], int(k * 1e8))
    (g,) = agents
    assert g.prediction_m.shape == (30, 2)
    np.testing.assert_allclose(g.velocity_mps, [1.0, 0.0], atol=0.05)
    np.testing.assert_allclose(g.prediction_m[-1], [0.9 + 3.0, 0.0], atol=0.2)
    assert np.all(np.diff(g.prediction_std_m) > 0)


def test_unmatched_far_detection_spawns_a_new_track() -> None:
    tracker = AgentTracker(AgentTrackerConfig(confirm_hits=1))
    tracker.update([AgentCluster(np.array([0.0, 0.0]), 0.3, 20, np.arange(2))], 0)
    agents = tracker.update(
        [AgentCluster(np.array([5.0, 0.0]), 0.3, 20, np.arange(2))], 100_000_000
    )
    assert sorted(g.id for g in agents) == [1, 2]


def test_moving_points_against_the_static_map() -> None:
    street = SyntheticStreet(seed=4)
    mapper = TraversabilityMapper()
    sensor = np.array([8.0, 1.8, 0.57])
    pose = np.eye(4)
    pose[:3, 3] = [8.0, 1.8, 0.12]
    for f in range(8):  # the robot waits: the static map learns an empty sidewalk
        mapper.update(street.scan(sensor, frame=f, max_range_m=15.0).points, pose)
    walker = np.array([[14.0, 1.2, 0.25, 1.7]])  # beyond the -7 deg ground ring (3.7 m)
    scan = street.scan(sensor, frame=9, max_range_m=15.0, agents=walker)
    top, mean, std, obs = mapper.static_surface(scan.points[:, :2])
    cfg = AgentTrackerConfig()
    mask = moving_point_mask(scan.points, top, mean, std, obs, cfg)
    person = scan.agent_ids == 0
    assert person.sum() > 30
    assert mask[person].mean() > 0.7  # the lowest 25 cm of the body count as ground
    assert mask[~person].mean() < 0.01
    clusters = cluster_points(scan.points, mask, cfg)
    assert len(clusters) == 1
    # The visible half of the body biases the centroid toward the sensor by about r/2.
    assert np.linalg.norm(clusters[0].position_m - walker[0, :2]) < 0.25
    # Near a confirmed track the body stays moving even where the map has not seen the cell.
    near = moving_point_mask(scan.points, top, mean, std, np.zeros_like(obs), cfg, walker[:, :2])
    assert near[person].mean() > 0.7 and near[~person].mean() < 0.01


def test_floating_clusters_are_not_agents() -> None:
    """Foliage over a lawn seen empty before is new above known ground, but it does not walk."""
    rng = np.random.default_rng(9)
    person = _walker_points(np.array([0.0, 0.0]), rng)
    canopy = np.c_[rng.normal([3.0, 0.0], 0.2, (80, 2)), rng.uniform(1.8, 2.2, 80)]
    pts = np.vstack([person, canopy])
    surface = np.zeros(len(pts))
    cfg = AgentTrackerConfig()
    mask = np.ones(len(pts), bool)
    assert len(cluster_points(pts, mask, cfg)) == 2
    kept = cluster_points(pts, mask, cfg, surface_m=surface)
    assert len(kept) == 1 and np.linalg.norm(kept[0].position_m) < 0.3
    # Unknown surface (NaN) under a cluster does not drop it.
    assert len(cluster_points(pts, mask, cfg, surface_m=np.full(len(pts), np.nan))) == 2


def test_a_tracks_walker_is_captured_over_the_traces_it_left() -> None:
    """Round a waiting robot the walker's own earlier returns raised the cells (mean 0.8 m):
    near a confirmed track its points are the walker's, measured from the robot's ground."""
    rng = np.random.default_rng(2)
    walker = _walker_points(np.array([0.0, 0.0]), rng)
    far = np.c_[rng.normal([1.5, 0.0], 0.05, (20, 2)), rng.uniform(0.3, 1.0, 20)]
    pts = np.vstack([walker, far])
    polluted = np.full(len(pts), 0.8)
    cfg = AgentTrackerConfig()
    track = np.array([[0.05, 0.0]])
    mask = track_capture_mask(pts, polluted, 0.0, track, cfg)
    body = pts[:, 2] > cfg.min_height_above_surface_m
    n = len(walker)
    assert np.array_equal(mask[:n], body[:n])  # all of the body above its lowest 25 cm
    assert not mask[n:].any()  # beyond the capture radius
    # Measured from the cell's own mean, most of the body would be "ground".
    assert (
        moving_point_mask(
            pts, polluted, polluted, np.full(len(pts), 0.3), np.full(len(pts), 10), cfg, track
        )[:n].mean()
        < 0.1
    )
    # A dip below the robot's ground is the base there; unknown cells take the robot's ground.
    dip = track_capture_mask(pts, np.full(len(pts), -0.3), 0.0, track, cfg)
    assert np.array_equal(dip[:n], pts[:n, 2] > -0.3 + cfg.min_height_above_surface_m)
    unknown = track_capture_mask(pts, np.full(len(pts), np.nan), 0.0, track, cfg)
    assert np.array_equal(unknown, mask)
    # No tracks, or no points: nothing.
    assert not track_capture_mask(pts, polluted, 0.0, np.zeros((0, 2)), cfg).any()
    assert not track_capture_mask(pts, polluted, 0.0, None, cfg).any()
    assert track_capture_mask(pts[:0], polluted[:0], 0.0, track, cfg).shape == (0,)


def test_a_thin_line_running_on_into_a_wall_is_a_piece_of_it() -> None:
    """A line of returns 1 cm thick whose axis runs into the static map's structure within
    half a metre is the wall's; a walker's curved returns beside the same wall, a line that
    runs into free ground, and a few returns are not."""
    rng = np.random.default_rng(4)
    cfg = AgentTrackerConfig()
    x = rng.uniform(1.0, 1.6, 200)
    line = np.c_[x, 0.9 + rng.normal(0.0, 0.01, x.size)]

    def wall(xy: np.ndarray) -> np.ndarray:  # the wall y = 0.9 from x = 2.0 on
        return (np.abs(xy[:, 1] - 0.9) < 0.05) & (xy[:, 0] >= 2.0)

    assert wall_piece(line, wall, cfg, 0.1)
    assert not wall_piece(line, lambda xy: np.zeros(len(xy), bool), cfg, 0.1)  # free beyond
    far = line - np.array([1.0, 0.0])  # its end 1.4 m from the wall's: beyond the reach
    assert not wall_piece(far, wall, cfg, 0.1)
    body = _walker_points(np.array([1.4, 0.6]), rng)[:, :2]
    assert not wall_piece(body, wall, cfg, 0.1)
    assert not wall_piece(line[: cfg.wall_min_points - 1], wall, cfg, 0.1)
    off = AgentTrackerConfig(wall_thickness_m=None)
    assert not wall_piece(line, wall, off, 0.1)


def test_a_person_beside_a_tall_wall_is_found_by_shape() -> None:
    # corridor_crowd: a walker 0.6 m from the corridor's 3 m wall (his body 0.35 m from it);
    # the wall's returns go on up beside him, not over him
    rng = np.random.default_rng(7)
    cfg = AgentTrackerConfig()
    person = _walker_points(np.array([-4.0, -4.0]), rng)
    wall = np.c_[
        np.full(600, -4.6) + rng.normal(0, 0.01, 600),
        rng.uniform(-6.0, -2.0, 600),
        rng.uniform(0.05, 2.95, 600),
    ]
    pts = np.vstack([person, wall])
    found = person_shaped_mask(pts, 0.0, cfg, sensor_xy=SENSOR)
    body = np.arange(len(pts)) < len(person)
    assert found[body & (pts[:, 2] > cfg.min_height_above_surface_m)].all()
    assert not found[~body].any()
    # looked for as far round him as the wall (the former 0.45 m): he is none
    wide = AgentTrackerConfig(person_clear_radius_m=0.45)
    assert not person_shaped_mask(pts, 0.0, wide, sensor_xy=SENSOR).any()


def test_a_person_is_found_by_shape_where_no_free_ground_was_seen() -> None:
    # a packed corridor's floor is never seen free: its walkers are found by their shape,
    # and what only looks like one in part (a bollard, a bin, a pole, a tree trunk under its crown,
    # a wall, a person beyond range) is not
    rng = np.random.default_rng(4)
    cfg = AgentTrackerConfig()
    person = _walker_points(np.array([-4.0, -4.0]), rng)
    bollard = _pole_points(np.array([-4.0, -7.0]), 0.1, 1.0, rng)
    litter_bin = _pole_points(np.array([-2.0, -5.0]), 0.3, 1.0, rng)
    pole = _pole_points(np.array([-7.0, -4.0]), 0.1, 4.5, rng)
    trunk = _pole_points(np.array([-3.0, -7.5]), 0.14, 1.7, rng)
    a = rng.uniform(0, 2 * np.pi, 300)
    crown = np.c_[-3.0 + 1.2 * np.cos(a), -7.5 + 1.2 * np.sin(a), rng.uniform(1.8, 2.6, 300)]
    wall = np.c_[rng.uniform(-9.0, -8.2, 120), np.full(120, -2.0), rng.uniform(0.2, 1.9, 120)]
    far = _walker_points(np.array([6.0, 6.0]), rng)
    parts = [person, bollard, litter_bin, pole, trunk, crown, wall, far]
    pts = np.vstack(parts)
    which = np.repeat(np.arange(len(parts)), [len(p) for p in parts])
    found = person_shaped_mask(pts, 0.0, cfg, sensor_xy=SENSOR)
    assert found[(which == 0) & (pts[:, 2] > cfg.min_height_above_surface_m)].all()
    assert not found[which > 0].any()
    # it looks among the candidates only, and off: nothing
    assert not person_shaped_mask(pts, 0.0, cfg, sensor_xy=SENSOR, candidates=which != 0).any()
    off = AgentTrackerConfig(person_min_height_m=None)
    assert not person_shaped_mask(pts, 0.0, off).any()
    # a person standing on a map cell the static map holds as tall as a post is none
    top = np.where(which == 0, 3.5, np.nan)
    assert not person_shaped_mask(pts, 0.0, cfg, top, SENSOR).any()


def test_track_error_by_range_says_how_much_nearer_the_robot_a_walker_is_placed() -> None:
    # two walkers, 1 m and 4 m from the robot; the near one is tracked 0.2 m nearer the robot
    # than he is, the far one 0.1 m beside himself; a third walker 1.1 m off goes untracked
    robot = {k: np.array([float(k), 0.0]) for k in range(1, 6)}
    truth, est = [], []
    for k in range(1, 6):
        x = float(k)
        truth.append(
            TrackFrame(k, np.array([1, 2, 3]), np.array([[x + 1.0, 0.0], [x, 4.0], [x - 1.1, 0.0]]))
        )
        est.append(TrackFrame(k, np.array([7, 8]), np.array([[x + 0.8, 0.0], [x + 0.1, 4.0]])))
    near, mid, far = range_errors(est, truth, robot, ((0.0, 1.2), (1.2, 2.5), (2.5, 8.0)))
    assert (near["truth_positions"], near["matches"]) == (10, 5)  # the untracked one missed
    assert near["radial_error_m_p50"] == pytest.approx(-0.2)
    assert near["error_m_p50"] == pytest.approx(0.2)
    assert (mid["truth_positions"], mid["matches"]) == (0, 0) and np.isnan(mid["error_m_p50"])
    assert far["matches"] == 5 and far["error_m_p50"] == pytest.approx(0.1)
    assert abs(far["radial_error_m_p50"]) < 0.01  # beside, not nearer
    # a stamp without the robot's position is not scored; without tracks, all missed
    assert range_errors(est, truth, {}, ((0.0, 8.0),))[0]["truth_positions"] == 0
    (none,) = range_errors([], truth, robot, ((0.0, 8.0),))
    assert (none["truth_positions"], none["matches"]) == (15, 0)
