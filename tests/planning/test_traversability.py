"""2.5D grid: curbs from geometry, semantics and fused on a synthetic street; signed distance;
geometry-only and frozen updates; bounded tiles; the ground-truth evaluator."""

from __future__ import annotations

import numpy as np
import pytest

from planning.mapper_eval import (
    SyntheticStreet,
    evaluate_against_ground_truth,
    street_semantics,
)
from planning.traversability import (
    GridLayers,
    TraversabilityConfig,
    TraversabilityMapper,
    compute_layers,
    signed_distance,
)

ROBOT_Y = 1.8
MODES = ("geometry", "semantics", "fused")


def _pose(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def _drive(street: SyntheticStreet, frames: int, noisy: bool) -> dict:
    """Robot walks the near sidewalk along +x at 0.2 m per scan; returns layers and metrics."""
    mapper = TraversabilityMapper()
    for f in range(frames):
        x = 6.0 + 0.2 * f
        scan = street.scan(
            np.array([x, ROBOT_Y, street.curb_height_m + 0.45]), frame=f, max_range_m=20.0
        )
        kw = (
            dict(flip_prob=0.15, crossing_as_curb=True, missed_curb_x_m=(18.0, 22.0))
            if noisy
            else {}
        )
        p, c = street_semantics(
            scan.points, scan.classes, np.array([x, ROBOT_Y]), 0.0, street, seed=f, **kw
        )
        mapper.update(
            scan.points, _pose(x, ROBOT_Y, street.curb_height_m), free_prob=p, curb_label=c
        )
    layers = {m: mapper.local_layers(m) for m in MODES}
    ref = layers["fused"]
    gt = street.class_grid(ref.origin_xy_m, ref.shape, ref.resolution_m)
    metrics = evaluate_against_ground_truth(layers, gt, ref.origin_xy_m, ref.resolution_m)
    return {"layers": layers, "metrics": metrics["grid"], "mapper": mapper}


@pytest.fixture(scope="module")
def plain() -> dict:
    return _drive(SyntheticStreet(seed=2, grass_bump_m=0.0, grass_noise_m=0.0), 60, noisy=False)


@pytest.fixture(scope="module")
def noisy() -> dict:
    return _drive(SyntheticStreet(seed=1), 80, noisy=True)


def test_geometry_curbs_on_a_plain_street(plain) -> None:
    g = plain["metrics"]["geometry"]
    assert g["gt_curb_cells"] > 200
    assert g["curb_recall"] >= 0.75, g
    assert g["curb_precision"] >= 0.55, g
    # Where the camera saw too, clean semantics confirm every fused curb cell.
    f = plain["metrics"]["fused"]
    assert f["curb_precision_common"] >= 0.95, f
    assert f["curb_f1_common"] >= g["curb_f1_common"], (f, g)
    s = plain["metrics"]["semantics"]
    assert s["curb_precision"] >= 0.9 and s["curb_recall"] >= 0.4, s


def test_fused_beats_geometry_and_semantics_on_noisy_semantics(noisy) -> None:
    m = noisy["metrics"]
    for key in ("curb_f1_common", "traversable_iou_common"):
        assert m["fused"][key] > m["geometry"][key], (key, m)
        assert m["fused"][key] > m["semantics"][key], (key, m)
    assert m["fused"]["curb_f1_common"] > 0.7, m["fused"]


def test_lowered_crossing_is_traversable_when_fused(noisy) -> None:
    """Semantics call the lowered kerb a curb every frame; the flat geometry overrules them."""
    lay = noisy["layers"]
    xc, yc = lay["fused"].cell_centers()
    cols = (xc > 14.5) & (xc < 16.0)  # inside the crossing, away from the flares
    rows = (yc > -0.05) & (yc < 0.15)
    sel = np.ix_(rows, cols)
    seen = np.isfinite(lay["semantics"].cost[sel])
    assert seen.sum() > 5
    assert lay["semantics"].curb[sel][seen].mean() > 0.15  # the semantic error is there
    assert lay["fused"].curb[sel][seen].mean() <= 0.05
    assert lay["fused"].traversable()[sel][seen].mean() > 0.8


def test_layers_are_consistent(noisy) -> None:
    lay: GridLayers = noisy["layers"]["fused"]
    assert lay.shape == (200, 200)
    known = np.isfinite(lay.elevation_m)
    assert np.array_equal(known, lay.observations > 0)
    assert np.all(lay.cost[np.isfinite(lay.cost)] <= 1.0)
    assert np.all(lay.cost[np.isfinite(lay.cost)] >= 0.0)
    # Road and sidewalk heights are where the street puts them.
    xc, yc = lay.cell_centers()
    road = np.ix_((yc > -5) & (yc < -2), (xc > 8) & (xc < 18))
    walk = np.ix_((yc > 1) & (yc < 2.5), (xc > 8) & (xc < 12))
    assert np.nanmedian(lay.elevation_m[road]) == pytest.approx(0.0, abs=0.01)
    assert np.nanmedian(lay.elevation_m[walk]) == pytest.approx(0.12, abs=0.01)
    assert np.all(lay.signed_distance_m[lay.cost >= 1] < 0)
    assert np.all(lay.signed_distance_m[lay.cost < 1] > 0)


def test_signed_distance_hand_case() -> None:
    occ = np.zeros((5, 7), bool)
    occ[:, 3] = True  # a wall one cell wide in the middle column
    sd = signed_distance(occ, 0.1, 5.0)
    np.testing.assert_allclose(sd[2], [0.25, 0.15, 0.05, -0.05, 0.05, 0.15, 0.25], atol=1e-6)
    occ2 = np.zeros((5, 5), bool)
    occ2[1:4, 1:4] = True
    sd2 = signed_distance(occ2, 0.2, 5.0)
    assert sd2[2, 2] == pytest.approx(-0.3)  # two cells in, minus half a cell
    assert sd2[0, 0] == pytest.approx(np.sqrt(2) * 0.2 - 0.1)
    assert np.all(signed_distance(np.zeros((3, 3), bool), 0.1, 2.0) == 2.0)


def test_geometry_only_and_frozen_updates() -> None:
    street = SyntheticStreet(seed=3)
    mapper = TraversabilityMapper()
    scan = street.scan(np.array([6.0, ROBOT_Y, 0.57]), frame=0, max_range_m=15.0)
    r = mapper.update(scan.points, _pose(6.0, ROBOT_Y, 0.12))
    assert r.integrated and r.geometry_only and not r.frozen
    lay = mapper.local_layers("fused")
    assert np.all(np.isnan(lay.free_space_logodds))
    np.testing.assert_array_equal(lay.curb, lay.curb_geometry)
    before = mapper.local_layers("fused").elevation_m.copy()
    scan2 = street.scan(np.array([7.0, ROBOT_Y, 0.57]), frame=1, max_range_m=15.0)
    r2 = mapper.update(
        scan2.points + np.array([0.0, 0.0, 1.0]), _pose(7.0, ROBOT_Y, 0.12), odometry_stale=True
    )
    assert r2.frozen and not r2.integrated and mapper.frames_frozen == 1
    np.testing.assert_array_equal(mapper.local_layers("fused").elevation_m, before)


def test_dynamic_points_stay_out_of_static_layers() -> None:
    mapper = TraversabilityMapper()
    ground = np.c_[np.random.default_rng(0).uniform(-2, 2, (4000, 2)), np.zeros(4000)]
    person = np.c_[np.full(300, 1.0), np.full(300, 0.5), np.linspace(0.1, 1.7, 300)]
    pts = np.vstack([ground, person])
    dyn = np.r_[np.zeros(4000, bool), np.ones(300, bool)]
    r = mapper.update(pts, _pose(0, 0, 0), dynamic_mask=dyn)
    # Points above the robot's clearance height are not mapped at all.
    assert r.points_dynamic == np.count_nonzero(person[:, 2] <= mapper.cfg.max_height_above_robot_m)
    lay = mapper.local_layers("geometry")
    iy, ix = lay.cell_of(np.array([[1.0, 0.5]]))
    assert lay.dynamic[iy[0], ix[0]] == 1.0
    assert np.nanmax(lay.elevation_m) < 1e-6
    assert not np.any(lay.cost[np.isfinite(lay.cost)] >= 1.0)


def test_global_map_is_tiled_and_bounded() -> None:
    cfg = TraversabilityConfig(tile_cells=32, window_tiles=4, local_size_m=6.0, max_range_m=5.0)
    mapper = TraversabilityMapper(cfg)
    rng = np.random.default_rng(1)
    sizes = []
    for i in range(60):
        x = 0.5 * i
        pts = np.c_[rng.uniform(x - 4, x + 4, 3000), rng.uniform(-3, 3, 3000), np.zeros(3000)]
        mapper.update(pts, _pose(x, 0, 0))
        sizes.append(mapper.memory_bytes())
    g = mapper.global_layers("geometry")
    x0 = g.origin_xy_m[0]
    assert x0 <= -3.0 and x0 + g.shape[1] * g.resolution_m >= 32.0
    # Memory grows with the area driven over (one strip of tiles), not with time.
    tile_bytes = 9 * 32 * 32 * 4
    assert sizes[-1] <= mapper._win.nbytes + tile_bytes * 3 * (36 // 3.2 + 2)
    assert sizes[-1] > sizes[0]
    xc, _ = g.cell_centers()
    assert np.isfinite(g.elevation_m[:, (xc > -1) & (xc < 0)]).any()  # the start is remembered


def test_compute_layers_is_a_pure_function_of_the_accumulator(plain) -> None:
    acc, origin = plain["mapper"].global_accumulator()
    a = compute_layers(acc, origin, TraversabilityConfig(), "fused")
    b = compute_layers(acc.copy(), origin, TraversabilityConfig(), "fused")
    np.testing.assert_array_equal(a.cost, b.cost)
    np.testing.assert_array_equal(a.curb, b.curb)


def test_evaluator_hand_case() -> None:
    classes = np.ones((10, 10), int)  # road
    classes[:, 5] = 3  # curb column
    nan = np.full((10, 10), np.nan, np.float32)
    cost = np.where(classes == 3, 1.0, 0.1).astype(np.float32)
    curb = classes == 3
    lay = GridLayers(
        0.1,
        np.zeros(2),
        nan,
        nan,
        nan,
        nan,
        nan,
        np.ones((10, 10), int),
        np.zeros((10, 10), np.float32),
        curb,
        cost,
        nan,
    )
    wrong = GridLayers(
        0.1,
        np.zeros(2),
        nan,
        nan,
        nan,
        nan,
        nan,
        np.ones((10, 10), int),
        np.zeros((10, 10), np.float32),
        np.roll(curb, 3, axis=1),
        np.roll(cost, 3, axis=1),
        nan,
    )
    out = evaluate_against_ground_truth({"a": lay, "b": wrong}, classes, np.zeros(2), 0.1)
    assert out["grid"]["a"]["curb_recall"] == 1.0 and out["grid"]["a"]["curb_precision"] == 1.0
    assert out["grid"]["a"]["traversable_iou"] == 1.0
    assert out["grid"]["b"]["curb_recall"] == 0.0
    assert out["grid"]["b"]["traversable_iou"] == pytest.approx(80 / 100)


def test_fast_layers_match_the_reference(noisy) -> None:
    acc, origin = noisy["mapper"].global_accumulator()
    cfg = TraversabilityConfig()
    from planning.traversability import compute_layers_reference

    for mode in MODES:
        a = compute_layers_reference(acc, origin, cfg, mode)
        b = compute_layers(acc, origin, cfg, mode)
        for name in ("elevation_m", "step_height_m", "slope_rad", "roughness_m"):
            np.testing.assert_allclose(
                np.nan_to_num(getattr(a, name).astype(float), nan=-9.0),
                np.nan_to_num(getattr(b, name).astype(float), nan=-9.0),
                atol=1e-4,
                err_msg=f"{mode} {name}",
            )
        # float32 rounding may flip a cell sitting exactly on a threshold, nothing more.
        for name in ("cost", "curb", "nonfree_ground"):
            x = np.nan_to_num(getattr(a, name).astype(float), nan=-9.0)
            y = np.nan_to_num(getattr(b, name).astype(float), nan=-9.0)
            assert np.mean(np.abs(x - y) > 1e-4) < 1e-4, (mode, name)
        untrav = b.cost >= 1.0
        exact = signed_distance(untrav, cfg.resolution_m, cfg.max_distance_m)
        out = ~untrav
        np.testing.assert_allclose(b.signed_distance_m[out], exact[out], atol=1e-5)
        assert np.all(b.signed_distance_m[untrav] < 0)
        assert b.signed_distance_m.min() >= -cfg.inside_distance_clip_m - 1e-6


def test_stored_tiles_are_compressed_and_round_trip() -> None:
    from planning.traversability import _NCH, _TALL, _TALL_UNKNOWN, pack_tile, unpack_tile

    rng = np.random.default_rng(3)
    block = np.zeros((_NCH, 64, 64), np.float32)
    seen = rng.random((64, 64)) < 0.3
    block[0][seen] = rng.uniform(1, 60, seen.sum())
    block[1][seen] = 42.0 + rng.normal(0, 0.1, seen.sum())  # far above sea level
    block[2][seen] = rng.uniform(0, 0.01, seen.sum())
    block[3][seen] = block[1][seen] + 0.05
    block[4][seen] = rng.integers(1, 500, seen.sum())
    block[5][seen] = rng.uniform(-4, 4, seen.sum())
    block[7] = 0.7  # the dynamic layer is transient: not stored
    tile = pack_tile(block)
    assert tile.index is not None  # 30 % observed: only those cells are kept
    assert tile.nbytes < block.nbytes / 5
    back = unpack_tile(tile, 64)
    np.testing.assert_allclose(back[1][seen], block[1][seen], atol=2e-3)  # mm-level heights
    np.testing.assert_allclose(back[4], block[4], atol=0.5)
    np.testing.assert_allclose(back[5], block[5], atol=5e-3)
    assert not back[7].any()
    # When a stored cell was last hit high is not kept: its clock starts when it is seen again.
    assert (back[_TALL][seen] == _TALL_UNKNOWN).all() and not back[_TALL][~seen].any()
    dense = block.copy()
    dense[4] = 3.0
    assert pack_tile(dense).index is None


def test_deskew_moves_each_point_with_its_own_pose() -> None:
    from planning.projection import PoseBuffer, deskew_points

    buf = PoseBuffer()
    for k in range(5):  # 1 m/s along x, 0.1 s apart
        T = np.eye(4)
        T[0, 3] = 0.1 * k
        buf.push(k * 100_000_000, T)
    pts = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    T_bs = np.eye(4)
    T_bs[2, 3] = 0.5
    out = deskew_points(pts, np.array([0.0, 0.1]), 100_000_000, buf, T_bs)
    np.testing.assert_allclose(out, [[1.1, 0.0, 0.5], [1.2, 0.0, 0.5]], atol=1e-3)
    assert deskew_points(pts, np.array([0.0, 1.0]), 100_000_000, buf, T_bs) is None


def test_fast_neighbourhood_operators_match_scipy() -> None:
    from scipy import ndimage

    from planning.traversability import (
        _binary_closing_square,
        _box3,
        _max3,
        _min3,
        _sobel_xy,
    )

    rng = np.random.default_rng(5)
    for shape in [(60, 47), (7, 5), (1, 4), (3, 1)]:
        a = rng.normal(size=shape).astype(np.float32)
        np.testing.assert_array_equal(_max3(a), ndimage.maximum_filter(a, 3, mode="nearest"))
        np.testing.assert_array_equal(_min3(a), ndimage.minimum_filter(a, 3, mode="nearest"))
        np.testing.assert_allclose(_box3(a) / 9, ndimage.uniform_filter(a, 3), atol=1e-5)
        gx, gy = _sobel_xy(a)
        np.testing.assert_allclose(gx, ndimage.sobel(a, axis=1, mode="nearest"), atol=1e-5)
        np.testing.assert_allclose(gy, ndimage.sobel(a, axis=0, mode="nearest"), atol=1e-5)
        m = rng.random(shape) < 0.4
        for k in (3, 5, 7):
            want = ndimage.binary_closing(m, structure=np.ones((k, k), bool))
            np.testing.assert_array_equal(_binary_closing_square(m, k), want)


def test_static_surface_pools_the_neighbourhood() -> None:
    mapper = TraversabilityMapper()
    rng = np.random.default_rng(6)
    ground = np.c_[rng.uniform(-3, 3, (6000, 2)), rng.normal(0, 0.005, 6000)]
    post = np.c_[np.full(50, 1.05), np.full(50, 0.05), np.linspace(0.0, 1.5, 50)]
    mapper.update(np.vstack([ground, post]), _pose(0, 0, 0))
    q = np.array([[1.15, 0.05], [1.35, 0.05], [-2.0, -2.0], [40.0, 40.0]])
    top, mean, std, obs = mapper.static_surface(q)
    assert top[0] > 1.0 and std[0] > 0.2  # beside the post: its cell is in the 3x3 pool
    assert abs(top[1]) < 0.05  # two cells away: ground only
    assert abs(mean[2]) < 0.02 and obs[2] >= 1
    assert np.isnan(top[3]) and obs[3] == 0  # outside the window
    # The pooled values equal a brute-force pass over the nine neighbours.
    win, o, res = mapper._win, mapper.window_origin_xy_m, mapper.cfg.resolution_m
    ix, iy = np.floor((q[0] - o) / res).astype(int)
    cells = [(iy + dy, ix + dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
    known = [(j, i) for j, i in cells if win[0, j, i] > 0]
    assert top[0] == pytest.approx(max(win[3, j, i] for j, i in known))
    assert mean[0] == pytest.approx(np.mean([win[1, j, i] for j, i in known]), abs=1e-5)


def test_a_departed_obstacle_restarts_the_cell_and_clear_static_inpaints() -> None:
    rng = np.random.default_rng(7)
    ground = np.c_[rng.uniform(-3, 3, (6000, 2)), rng.normal(0, 0.005, 6000)]
    person = np.c_[rng.normal([1.0, 0.5], 0.1, (400, 2)), rng.uniform(0.0, 1.7, 400)]
    iy_ix = None
    for restart in (None, 0.25):
        mapper = TraversabilityMapper(TraversabilityConfig(stale_surface_drop_m=restart))
        for _ in range(5):  # someone stands there, unflagged
            mapper.update(np.vstack([ground, person]), _pose(0, 0, 0))
        lay = mapper.local_layers("geometry")
        iy_ix = lay.cell_of(np.array([[1.0, 0.5]]))
        assert lay.elevation_m[iy_ix][0] > 0.3
        for _ in range(8):  # then only the ground is seen there
            mapper.update(ground, _pose(0, 0, 0))
        z = mapper.local_layers("geometry").elevation_m[iy_ix][0]
        if restart is None:
            assert z > 0.2  # the slow mean still remembers the person
        else:
            assert abs(z) < 0.02
    # Clearing a disk gives it the ground height of the ring around it, at a weight of one.
    mapper = TraversabilityMapper()
    mapper.update(np.vstack([ground, person]), _pose(0, 0, 0))
    n = mapper.clear_static(np.array([[1.0, 0.5]]), 0.4)
    assert n > 30
    lay = mapper.local_layers("geometry")
    assert abs(lay.elevation_m[iy_ix][0]) < 0.02
    win = mapper._win.reshape(mapper._win.shape[0], -1)
    assert win[0].max() > 1 and np.count_nonzero(win[0] == 1.0) >= n
    assert mapper.clear_static(np.array([[50.0, 50.0]]), 0.4) == 0


def _hand_accumulator(mean: np.ndarray, weight: np.ndarray, free: np.ndarray) -> np.ndarray:
    """Accumulator planes for a hand-made grid: heights, point weights and free log-odds.

    Cells with weight 0 are unobserved; every observed cell was seen by the camera (free
    log-odds NaN: observed by LiDAR only).
    """
    from planning.traversability import _MEAN, _NCH, _NFR, _NSEM, _TOP, _W

    acc = np.zeros((_NCH, *mean.shape), np.float32)
    seen = weight > 0
    acc[_W] = weight
    acc[_MEAN] = np.where(seen, mean, 0.0)
    acc[_TOP] = acc[_MEAN]
    acc[_NFR] = np.where(seen, 3.0, 0.0)
    cam = seen & np.isfinite(free)
    acc[5] = np.where(cam, free, 0.0)  # _FREE
    acc[_NSEM] = np.where(cam, 3.0, 0.0)
    return acc


def _both_implementations(acc: np.ndarray, mode: str) -> list[GridLayers]:
    from planning.traversability import compute_layers_reference

    cfg = TraversabilityConfig()
    return [f(acc, np.zeros(2), cfg, mode) for f in (compute_layers, compute_layers_reference)]


def test_fused_obstacle_sums_geometric_and_semantic_evidence() -> None:
    """A sparsely hit obstacle the camera sees clearly free gives way (a pedestrian's leftover
    returns); a well-observed one the camera is unsure about stays; no camera, geometry rules."""
    n = 24
    mean = np.zeros((n, n))
    weight = np.full((n, n), 10.0)
    free = np.full((n, n), 1.5)
    # Left: a ghost, 0.5 m high from 2 points per cell, the camera sees free ground (+1.5).
    mean[5:7, 4:6] = 0.5
    weight[5:7, 4:6] = 2.0
    # Middle: a well-observed 0.5 m block the camera is unsure about (+0.5).
    mean[5:7, 11:13] = 0.5
    free[5:7, 11:13] = 0.5
    # Right: a sparsely hit block the camera never saw.
    mean[5:7, 18:20] = 0.5
    weight[5:7, 18:20] = 2.0
    free[3:9, 16:22] = np.nan
    acc = _hand_accumulator(mean, weight, free)
    for fused in _both_implementations(acc, "fused"):
        trav = fused.traversable()
        assert trav[5:7, 4:6].all() and trav[3:9, 2:8].all()  # ghost and its rim
        assert not trav[5:7, 11:13].any()  # 2.0 - 0.5 = 1.5 > 1: still an obstacle
        assert not trav[5:7, 18:20].any()  # geometry alone
    geometry = compute_layers(acc, np.zeros(2), TraversabilityConfig(), "geometry")
    assert not geometry.traversable()[5:7, 4:6].any()


def test_fused_finds_a_shadowed_curb_between_two_free_surfaces() -> None:
    """A 15 cm curb seen from the sidewalk hides the road below it; stray returns in the shadow
    defeat the geometric shadow test, and free semantics on both sides restore the edge. With a
    non-free surface below (a planter bed), the drop adds no curb evidence to geometry's."""
    n = 40
    rows = np.arange(n)[:, None] * np.ones((1, n))
    mean = np.where(rows >= 20, 0.15, 0.0)
    weight = np.where((rows == 18) | (rows == 19), 0.0, 6.0)
    strays = np.arange(3, n, 5)
    weight[19, strays] = 1.0  # face hits at curb-top height inside the shadow
    mean[19, strays] = 0.15
    free = np.full((n, n), 1.5)
    acc = _hand_accumulator(mean, weight, free)
    geometry = compute_layers(acc, np.zeros(2), TraversabilityConfig(), "geometry")
    edge_geo = geometry.curb[20, 2:-2]
    assert edge_geo.mean() < 0.5  # the strays break the geometric shadow test
    for fused in _both_implementations(acc, "fused"):
        assert fused.curb[20, 2:-2].all()
        assert not fused.curb[22:, :].any() and not fused.curb[:18, :].any()
        assert not fused.traversable()[20, 2:-2].any()
    bed = _hand_accumulator(mean, weight, np.where(rows < 18, -2.0, 1.5))
    geometry_bed = compute_layers(bed, np.zeros(2), TraversabilityConfig(), "geometry")
    assert np.array_equal(geometry_bed.curb, geometry.curb)
    for fused in _both_implementations(bed, "fused"):
        assert not (fused.curb[20] & ~geometry_bed.curb[20]).any()  # nothing added


def test_a_free_space_only_source_does_not_raise_the_curb_threshold() -> None:
    """A sparsely seen 15 cm step is a geometric curb. The student's free space cannot see
    curbs, so its silence leaves the step a fused curb; a source that labels curbs and saw
    none there argues against it (the prior)."""
    n = 30
    rows = np.arange(n)[:, None] * np.ones((1, n))
    mean = np.where(rows >= 15, 0.15, 0.0)
    weight = np.full((n, n), 2.0)  # two points per cell: weak step evidence
    acc = _hand_accumulator(mean, weight, np.full((n, n), 1.5))
    cfg = TraversabilityConfig()
    geometry = compute_layers(acc, np.zeros(2), cfg, "geometry")
    edge = geometry.curb[13:17, 2:-2].any(axis=0)
    assert edge.all()
    for fused in _both_implementations(acc, "fused"):
        assert np.array_equal(fused.curb[13:17, 2:-2].any(axis=0), edge)
    labelled = acc.copy()
    labelled[6] = -1.0  # _CURB: every cell seen, none labelled curb
    for fused in _both_implementations(labelled, "fused"):
        assert not fused.curb.any()


def test_flat_ground_the_camera_calls_non_free_is_apart_from_curbs_and_obstacles() -> None:
    """A lawn the LiDAR sees flat is marked ``nonfree_ground``: untraversable by the camera's
    word alone. A post on it, the curb it ends at, lawn only the camera saw and the sidewalk
    are not; in geometry or semantics mode nothing is."""
    n = 40
    rows = np.arange(n)[:, None] * np.ones((1, n))
    cols = np.ones((n, 1)) * np.arange(n)[None, :]
    mean = np.where(rows >= 34, -0.15, 0.0)  # road 15 cm below, beyond a curb at row 34
    weight = np.full((n, n), 8.0)
    free = np.where((cols >= 20) & (rows < 34), -2.0, 1.5)  # lawn right of the sidewalk
    mean[10:12, 30:32] = 0.5  # a post on the lawn
    acc = _hand_accumulator(mean, weight, free)
    from planning.traversability import _NSEM, _W

    acc[_W, 2:5, 25:28] = 0.0  # lawn the camera saw and the LiDAR did not
    acc[_NSEM, 2:5, 25:28] = 3.0
    for fused in _both_implementations(acc, "fused"):
        soft = fused.nonfree_ground
        assert not fused.traversable()[14:30, 22:38].any()
        assert soft[14:30, 22:38].all()  # open lawn
        assert not soft[10:12, 30:32].any()  # the post
        assert not soft[2:5, 25:28].any()  # seen by the camera only
        assert not soft[:, :18].any()  # sidewalk, curb, road
        assert not (soft & (fused.curb >= 0.5)).any()
        assert not soft[33:, :].any()  # the curb row and the road
    for mode in ("geometry", "semantics"):
        assert not compute_layers(
            acc, np.zeros(2), TraversabilityConfig(), mode
        ).nonfree_ground.any()


def test_clearance_distance_keeps_less_room_from_relieved_cells() -> None:
    """On a 0.8 m walk between lawns, 0.45 m of clearance from everything leaves no cell for the
    robot's centre; with the lawn relieved by 0.13 m it keeps 0.32 m from the lawns and still
    0.45 m from the wall across the walk's end."""
    from planning.traversability import clearance_distance

    res = 0.1
    lawn = np.zeros((10, 30), bool)
    lawn[:, :10] = True
    lawn[:, 18:] = True  # walk: columns 10..17 (0.8 m)
    wall = np.zeros_like(lawn)
    wall[0, 10:18] = True  # and a wall across its far end
    untrav = lawn | wall
    plain = clearance_distance(untrav, [(np.zeros_like(lawn), 0.13, None)], res, 5.0)
    np.testing.assert_array_equal(plain, signed_distance(untrav, res, 5.0))
    sd = clearance_distance(untrav, [(lawn, 0.13, None)], res, 5.0)
    walk = ~untrav
    assert not (plain[5:, 10:18] >= 0.45).any()  # no room for the robot's centre
    assert np.all((sd[5:, 10:18] >= 0.45).sum(axis=1) == 2)  # 0.35 m from each lawn
    assert not (sd[:5, 10:18] >= 0.45).any()  # but not within 0.45 m of the wall
    assert np.all(sd[1, 12:16] == pytest.approx(0.05))  # the wall keeps its full weight
    assert np.all(sd[untrav] < 0) and np.all(sd[walk] > 0)
    assert np.all(sd[walk] >= plain[walk] - 1e-6)
    assert np.all(sd[walk] <= plain[walk] + 0.13 + 1e-6)


def _cell_layers(column: np.ndarray, cfg: TraversabilityConfig) -> tuple[GridLayers, tuple]:
    """Flat ground 0.02 m apart round the origin, and ``column`` (M, 3) returns added at
    (1.05, 0.05): the layers and that cell's (iy, ix)."""
    g = np.arange(-1.5, 2.5, 0.02)
    gx, gy = np.meshgrid(g, g)
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    mapper = TraversabilityMapper(cfg)
    for _ in range(3):
        mapper.update(np.vstack([ground, column]), _pose(0.0, 0.0, 0.0))
    lay = mapper.local_layers("geometry")
    ix, iy = (np.floor((np.array([1.05, 0.05]) - lay.origin_xy_m) / lay.resolution_m)).astype(int)
    return lay, (iy, ix)


def test_a_walkers_leg_among_ground_returns_makes_no_curb_ring() -> None:
    """A cell holding a few returns of a walker's leg among ground ones (mean 0.08 m up, spread
    0.2 m, as in a campus run) is an obstacle by its roughness, but no surface: its smooth
    neighbours take no curb step from it. Counting every known neighbour (the option off)
    rings it with curb cells. A post (returns up its whole height) is an obstacle, and so are
    its neighbours where the ground at a wall's foot counts as an obstacle too (the option
    ``wall_foot_is_ground`` off)."""
    rng = np.random.default_rng(0)
    leg = np.column_stack(
        [1.0 + rng.uniform(0.02, 0.08, 4), rng.uniform(0.02, 0.08, 4), np.full(4, 0.6)]
    )
    on = TraversabilityConfig()
    off = TraversabilityConfig(curb_neighbour_max_roughness_m=None)
    for cfg, ring_expected in ((on, False), (off, True)):
        lay, (iy, ix) = _cell_layers(leg, cfg)
        assert 0.06 < lay.elevation_m[iy, ix] < 0.12
        assert lay.roughness_m[iy, ix] > 0.15
        assert lay.cost[iy, ix] >= 1.0  # rough: an obstacle either way
        ring = lay.curb[iy - 1 : iy + 2, ix - 1 : ix + 2].copy()
        ring[1, 1] = False
        assert bool(ring.any()) is ring_expected
        if not ring_expected:
            nb = lay.cost[iy - 2 : iy + 3, ix - 2 : ix + 3].copy()
            nb[2, 2] = 0.0
            assert np.all(nb < 1.0)
    post = np.column_stack(
        [
            1.0 + rng.uniform(0.02, 0.08, 200),
            rng.uniform(0.02, 0.08, 200),
            rng.uniform(0.0, 1.2, 200),
        ]
    )
    lay, (iy, ix) = _cell_layers(post, TraversabilityConfig(wall_foot_is_ground=False))
    assert lay.cost[iy, ix] >= 1.0
    assert lay.cost[iy, ix + 1] >= 1.0 and lay.cost[iy, ix - 1] >= 1.0
    lay, (iy, ix) = _cell_layers(post, on)
    assert lay.cost[iy, ix] >= 1.0
    assert 0.0 < lay.cost[iy, ix + 1] < 1.0 and 0.0 < lay.cost[iy, ix - 1] < 1.0


def _wall_and_drop_layers(cfg: TraversabilityConfig, mode: str) -> GridLayers:
    """Flat ground at 0 m for y < 0.6 with a 2 m wall face on y = 0.6 (returns from 0.4 m
    up, as a LiDAR 0.9 m away sees one), and for x > 1.2 a plateau 0.4 m up: its edge is a
    drop to the ground."""
    g = np.arange(-1.5, 2.5, 0.02)
    gx, gy = np.meshgrid(g, g)
    keep = gy < 0.6
    gx, gy = gx[keep], gy[keep]
    z = np.where(gx > 1.2, 0.4, 0.0)
    ground = np.column_stack([gx, gy, z])
    wx, wz = np.meshgrid(np.arange(-1.5, 1.2, 0.02), np.arange(0.4, 2.0, 0.05))
    wall = np.column_stack([wx.ravel(), np.full(wx.size, 0.61), wz.ravel()])
    mapper = TraversabilityMapper(cfg)
    for _ in range(3):
        mapper.update(np.vstack([ground, wall]), _pose(0.0, 0.0, 0.0))
    return mapper.local_layers(mode)


@pytest.mark.parametrize("mode", ["geometry", "fused"])
def test_the_ground_at_a_walls_foot_is_ground_and_a_drops_edge_is_not(mode: str) -> None:
    """The wall's own cells are obstacles; the ground cell in front of it is ground (its step
    and slope to the wall's face left out: it carries the step's soft cost only), so the
    signed distance of a cell centred 0.35 m from the face is 0.35 m, not a cell less.
    Above a drop of more than a curb the edge stays an obstacle; the lower ground beside the
    riser is ground as at a wall's foot. With the option off, the cell in front of the wall
    is an obstacle as before."""
    cfg = TraversabilityConfig()
    lay = _wall_and_drop_layers(cfg, mode)
    res = lay.resolution_m

    def cell(x: float, y: float) -> tuple[int, int]:
        ix, iy = np.floor((np.array([x, y]) - lay.origin_xy_m) / res).astype(int)
        return int(iy), int(ix)

    assert lay.cost[cell(0.0, 0.65)] >= 1.0  # the wall's cell
    foot = cell(0.0, 0.55)
    assert 0.0 < lay.cost[foot] < 1.0
    assert lay.slope_rad[foot] < cfg.max_slope_rad
    assert lay.signed_distance_m[cell(0.0, 0.25)] == pytest.approx(0.35, abs=1e-4)
    assert lay.cost[cell(1.25, 0.0)] >= 1.0  # the plateau's edge above the drop
    assert lay.cost[cell(1.15, 0.0)] < 1.0  # the ground below it, at the riser's foot
    assert lay.cost[cell(1.75, 0.0)] < 1.0  # the plateau itself
    off = _wall_and_drop_layers(TraversabilityConfig(wall_foot_is_ground=False), mode)
    assert off.cost[foot] >= 1.0
    assert off.signed_distance_m[cell(0.0, 0.25)] == pytest.approx(0.25, abs=1e-4)


def test_clearance_distance_relieves_each_set_by_its_own_amount() -> None:
    """Two relieved sets (a lawn by 0.13 m, a wall by 0.10 m) each count their own relief
    farther, a cell in both counts the first's, and inside either the distance stays
    negative."""
    from planning.traversability import clearance_distance

    res = 0.1
    lawn = np.zeros((20, 40), bool)
    lawn[:, :5] = True
    wall = np.zeros_like(lawn)
    wall[:, 35:] = True
    both = lawn | wall
    sd = clearance_distance(both, [(lawn, 0.13, None), (wall | lawn, 0.10, None)], res, 5.0)
    plain = signed_distance(both, res, 5.0)
    lawn_only = clearance_distance(both, [(lawn, 0.13, None)], res, 5.0)
    # next to the lawn: 0.13 m farther; next to the wall: 0.10 m farther
    assert sd[10, 5] == pytest.approx(plain[10, 5] + 0.13, abs=1e-6)
    assert sd[10, 34] == pytest.approx(plain[10, 34] + 0.10, abs=1e-6)
    assert lawn_only[10, 34] == pytest.approx(plain[10, 34], abs=1e-6)
    assert np.all(sd[both] < 0) and np.all(sd[~both] > 0)


def test_standing_obstacles_are_walls_not_drop_edges_or_curbs() -> None:
    """A 2 m wall, a 0.15 m curb and the edge of a 0.5 m platform: only the wall's cells stand
    tall above every ground cell near them (the edge is level with the platform behind it),
    and a cell of unknown height is never among them."""
    from planning.traversability import standing_obstacles

    res = 0.1
    elev = np.zeros((20, 60), np.float32)
    untrav = np.zeros(elev.shape, bool)
    elev[:, 10:12] = 2.0  # wall
    untrav[:, 10:12] = True
    elev[:, 25] = 0.15  # curb, and the sidewalk beyond it
    elev[:, 26:40] = 0.15
    untrav[:, 25] = True
    elev[:, 45:] = 0.5  # platform; its edge cell is lethal
    untrav[:, 45] = True
    elev[3, 30] = np.nan  # a camera-only obstacle on the sidewalk
    untrav[3, 30] = True
    ground = ~untrav
    tall = standing_obstacles(untrav, elev, ground, res, 0.3, 0.3)
    assert np.all(tall[:, 10:12])
    assert not tall[:, 12:].any() and not tall[:, :10].any()
