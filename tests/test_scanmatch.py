"""Scan matching (paper 002): distance transform, simplex and ICP matchers, overlap
prediction, the SLAM loop and its bad-input handling, on a simulated room."""

from __future__ import annotations

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError, ShapeError
from sensors.laser import Scan
from sensors.scanmatch.dt_simplex import CostKind, DtSimplexConfig, DtSimplexMatcher
from sensors.scanmatch.grid import DistanceGrid, GridConfig, OccupancyGrid
from sensors.scanmatch.icp import IcpConfig, IcpMatcher, IcpVariant, estimate_normals
from sensors.scanmatch.prediction import (
    PredictionConfig,
    PredictionMode,
    ScannerView,
    in_view,
    predict_overlap,
)
from sensors.scanmatch.result import MatchStatus
from sensors.scanmatch.slam import LocalMapConfig, Method, ScanMatchConfig, ScanMatchSlam
from sensors.sim.raycast import cast_rays

# A 10 x 7 m room with an L-shaped block, two slanted boards and a pillar-like box.
ROOM = np.array(
    [
        [[0, 0], [10, 0]], [[10, 0], [10, 7]], [[10, 7], [0, 7]], [[0, 7], [0, 0]],
        [[2, 2], [3.2, 2]], [[3.2, 2], [3.2, 3.5]],
        [[6.5, 4.8], [7.6, 5.5]], [[7.0, 1.0], [7.8, 1.6]],
        [[5.0, 3.0], [5.4, 3.0]], [[5.4, 3.0], [5.4, 3.4]], [[5.4, 3.4], [5.0, 3.4]],
        [[5.0, 3.4], [5.0, 3.0]],
    ],
    dtype=float,
)
URG_ANGLES = (np.arange(44, 726) - 384) * 2 * np.pi / 1024  # the URG-04LX's 682 beams


def room_scan(pose, angles=URG_ANGLES, noise=0.0, rng=None, sensor=(0.0, 0.0, 0.0),
              time=0.0, max_range=5.6) -> Scan:
    """A sweep of the room from robot ``pose`` by a scanner mounted at ``sensor``."""
    sp = geo.compose(np.asarray(pose, float), np.asarray(sensor, float))
    r = cast_rays(sp[:2], angles + sp[2], ROOM, max_range=max_range).ranges
    if noise:
        r = r + rng.normal(0.0, noise, r.shape)
    return Scan(time, angles, r, np.isfinite(r), np.asarray(sensor, float))


# ---------------------------------------------------------------- distance transform

def fig1_obstacles() -> np.ndarray:
    """The obstacle map of paper 002, Fig. 1(a): a U of zeros in a 10 x 10 grid."""
    occ = np.zeros((10, 10), bool)
    occ[2:7, 2] = True
    occ[2:7, 6] = True
    occ[6, 2:7] = True
    return occ


def brute_force_distance(occ: np.ndarray) -> np.ndarray:
    rows, cols = np.indices(occ.shape)
    obst = np.argwhere(occ)
    d = np.hypot(rows[..., None] - obst[:, 0], cols[..., None] - obst[:, 1])
    return d.min(-1)


def test_distance_transform_equals_brute_force_on_fig1():
    occ = fig1_obstacles()
    grid = DistanceGrid.from_occupancy(occ, origin=(0.0, 0.0), cell_size=1.0)
    expected = brute_force_distance(occ)
    np.testing.assert_allclose(grid.distance, expected, atol=1e-12)
    # the zeros of Fig. 1(b) are exactly the obstacles, and every other cell is >= 1
    assert np.array_equal(grid.distance == 0, occ)
    # cell centres read back the same values through the bilinear lookup
    rr, cc = np.indices(occ.shape)
    pts = np.stack([cc.ravel(), rr.ravel()], -1).astype(float)
    np.testing.assert_allclose(grid.lookup(pts), expected.ravel(), atol=1e-12)


def test_distance_transform_scaled_and_random_grid():
    rng = np.random.default_rng(3)
    occ = rng.random((23, 17)) < 0.04
    occ[5, 5] = True
    h = 0.05
    grid = DistanceGrid.from_occupancy(occ, origin=(1.0, -2.0), cell_size=h)
    np.testing.assert_allclose(grid.distance, brute_force_distance(occ) * h, atol=1e-12)


def test_bilinear_lookup_matches_manual_interpolation_and_extrapolates():
    occ = fig1_obstacles()
    h = 0.1
    origin = np.array([-0.3, 0.4])
    grid = DistanceGrid.from_occupancy(occ, origin=origin, cell_size=h)
    D = grid.distance
    rng = np.random.default_rng(0)
    q = rng.uniform([0, 0], [9, 9], (200, 2))  # (col, row) continuous, inside
    c0 = np.floor(q).astype(int)
    f = q - c0
    manual = (
        D[c0[:, 1], c0[:, 0]] * (1 - f[:, 0]) * (1 - f[:, 1])
        + D[c0[:, 1], c0[:, 0] + 1] * f[:, 0] * (1 - f[:, 1])
        + D[c0[:, 1] + 1, c0[:, 0]] * (1 - f[:, 0]) * f[:, 1]
        + D[c0[:, 1] + 1, c0[:, 0] + 1] * f[:, 0] * f[:, 1]
    )
    np.testing.assert_allclose(grid.lookup(origin + q * h), manual, atol=1e-12)
    # outside: the border value plus the distance to the border
    p = origin + np.array([[-0.5, 4.0], [12.0, 12.0]]) * h
    border = origin + np.array([[0.0, 4.0], [9.0, 9.0]]) * h
    expect = grid.lookup(border) + np.hypot(*(p - border).T)
    np.testing.assert_allclose(grid.lookup(p), expect, atol=1e-12)


def test_distance_grid_from_points_rasterizes_and_refuses_bad_input():
    pts = np.array([[0.0, 0.0], [1.0, 0.5]])
    grid = DistanceGrid(pts, GridConfig(cell_size=0.1, margin=0.5))
    np.testing.assert_allclose(grid.lookup(pts), 0.0, atol=1e-12)
    assert grid.lookup(np.array([[0.0, 0.3]]))[0] == pytest.approx(0.3, abs=1e-9)
    with pytest.raises(ShapeError):
        DistanceGrid(np.zeros((0, 2)))
    with pytest.raises(ShapeError):
        DistanceGrid(np.zeros((3, 3)))
    with pytest.raises(ConfigError):
        GridConfig(cell_size=0.0)


# ---------------------------------------------------------------- matchers

MOTIONS = [
    (0.30, -0.10, 0.15),
    (-0.20, 0.25, -0.10),
    (0.05, 0.40, 0.30),
    (0.50, 0.00, -0.25),
]
# initial errors of 20 cm and 5 degrees in varying directions
OFFSETS = [
    (0.2 * np.cos(a), 0.2 * np.sin(a), np.deg2rad(5.0) * s)
    for a, s in zip(np.deg2rad([0.0, 100.0, 200.0, 300.0]), [1, -1, 1, -1], strict=True)
]
REF_POSE = np.array([4.2, 3.6, 0.4])


def _error(est, true):
    e = geo.pose_difference(est, true)
    return float(np.hypot(e[0], e[1])), float(np.rad2deg(abs(e[2])))


def _matchers():
    return [
        ("dt-simplex", DtSimplexMatcher()),
        ("dt-simplex-sum", DtSimplexMatcher(DtSimplexConfig(cost=CostKind.SUM))),
        ("icp-point", IcpMatcher(IcpConfig(variant=IcpVariant.POINT_TO_POINT))),
        ("icp-line", IcpMatcher(IcpConfig(variant=IcpVariant.POINT_TO_LINE))),
    ]


@pytest.mark.parametrize("name,matcher", _matchers(), ids=lambda v: v if isinstance(v, str) else "")
@pytest.mark.parametrize("k", range(len(MOTIONS)))
def test_self_match_recovers_known_motion(name, matcher, k):
    """A scan against itself moved by a known T, from a 20 cm / 5 deg initial error."""
    ref = room_scan(REF_POSE).points("robot")
    T = np.array(MOTIONS[k])
    cur = geo.inverse_transform_point(T, ref)  # the same points seen from T
    res = matcher.match(ref, cur, T + np.array(OFFSETS[k]))
    assert res.status is MatchStatus.OK, res.reason
    dpos, drot = _error(res.pose, T)
    assert dpos < 0.01 and drot < 0.2, (name, dpos, drot)
    # and the start really was 20 cm / 5 deg off
    assert _error(T + np.array(OFFSETS[k]), T) == pytest.approx((0.2, 5.0), abs=1e-6)


@pytest.mark.parametrize(
    "name,matcher",
    [("dt-simplex", DtSimplexMatcher()), ("icp-line", IcpMatcher())],
    ids=["dt-simplex", "icp-line"],
)
def test_match_of_a_new_sweep_from_a_moved_pose(name, matcher):
    """A second sweep cast from the moved pose (different beams hit, 1 cm noise)."""
    rng = np.random.default_rng(7)
    ref = room_scan(REF_POSE, noise=0.01, rng=rng).points("robot")
    for k, motion in enumerate(MOTIONS):
        T = np.array(motion)
        cur = room_scan(geo.compose(REF_POSE, T), noise=0.01, rng=rng).points("robot")
        res = matcher.match(ref, cur, T + np.array(OFFSETS[k]))
        assert res.ok, res.reason
        dpos, drot = _error(res.pose, T)
        assert dpos < 0.01 and drot < 0.2, (name, k, dpos, drot)


def test_dt_cost_is_minimal_at_the_true_pose():
    m = DtSimplexMatcher()
    ref = room_scan(REF_POSE).points("robot")
    T = np.array(MOTIONS[0])
    cur = geo.inverse_transform_point(T, ref)
    grid = m.prepare(ref)
    c0 = m.cost(grid, cur, T)
    for d in np.eye(3) * np.array([0.05, 0.05, 0.03]):
        assert m.cost(grid, cur, T + d) > c0
        assert m.cost(grid, cur, T - d) > c0
    # the truncated cost saturates for points far from every obstacle
    far = np.array([[100.0, 100.0]] * 30)
    assert m.cost(grid, far, np.zeros(3)) == pytest.approx(m.config.truncation)
    m_sum = DtSimplexMatcher(DtSimplexConfig(cost="sum"))
    assert m_sum.cost(grid, far, np.zeros(3)) > 90.0


def test_point_to_point_fit_is_the_closed_form_optimum():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(50, 2))
    T = np.array([0.3, -0.2, 0.7])
    q = geo.transform_point(T, p)
    res = IcpMatcher(IcpConfig(variant="point-to-point", min_points=10)).match(q, p, T + 0.05)
    np.testing.assert_allclose(res.pose, T, atol=1e-9)


def test_normals_of_a_line_are_perpendicular():
    x = np.linspace(0, 2, 40)
    pts = np.stack([x, 0.5 * x + 1], -1)
    from scipy.spatial import cKDTree

    n, ratio = estimate_normals(pts, cKDTree(pts), 5)
    np.testing.assert_allclose(np.abs(n @ np.array([1.0, 0.5]) / np.hypot(1, 0.5)), 0, atol=1e-9)
    np.testing.assert_allclose(ratio, 0, atol=1e-9)


# ---------------------------------------------------------------- bad input

@pytest.mark.parametrize("matcher", [DtSimplexMatcher(), IcpMatcher()], ids=["dt", "icp"])
def test_too_few_points_are_refused_with_the_initial_pose(matcher):
    ref = room_scan(REF_POSE).points("robot")
    init = np.array([0.1, 0.2, 0.3])
    res = matcher.match(ref, ref[:5], init)
    assert res.status is MatchStatus.TOO_FEW_POINTS
    assert "5" in res.reason
    np.testing.assert_array_equal(res.pose, init)


def test_non_converged_optimizations_are_reported_not_accepted():
    ref = room_scan(REF_POSE).points("robot")
    T = np.array(MOTIONS[0])
    cur = geo.inverse_transform_point(T, ref)
    init = T + np.array(OFFSETS[0])
    dt = DtSimplexMatcher(DtSimplexConfig(max_iterations=5)).match(ref, cur, init)
    assert dt.status is MatchStatus.NOT_CONVERGED and "Nelder-Mead" in dt.reason
    np.testing.assert_array_equal(dt.pose, init)
    icp = IcpMatcher(IcpConfig(variant="point-to-point", max_iterations=2)).match(ref, cur, init)
    assert icp.status is MatchStatus.NOT_CONVERGED and "2 iterations" in icp.reason
    np.testing.assert_array_equal(icp.pose, init)


def test_a_wrong_reference_is_a_poor_fit():
    ref = room_scan(REF_POSE).points("robot")
    other = ref * 3.0 + 20.0  # nothing near the current points
    res = IcpMatcher().match(other, ref, np.zeros(3))
    assert res.status is MatchStatus.POOR_FIT
    res = DtSimplexMatcher().match(other, ref, np.zeros(3))
    assert res.status in (MatchStatus.POOR_FIT, MatchStatus.NOT_CONVERGED)
    assert not res.ok


def test_configs_refuse_unknown_choices():
    with pytest.raises(ConfigError):
        DtSimplexConfig(cost="median")
    with pytest.raises(ConfigError):
        IcpConfig(variant="plane")
    with pytest.raises(ConfigError):
        PredictionConfig(mode="sometimes")
    with pytest.raises(ConfigError):
        ScanMatchConfig(method="gps")
    with pytest.raises(ConfigError):
        LocalMapConfig(scans=0)


# ---------------------------------------------------------------- prediction

VIEW = ScannerView(angle_min=-np.pi / 2, angle_max=np.pi / 2, max_range=10.0)


def test_field_of_view_prediction_drops_exactly_the_points_outside():
    """Forward motion of 1 m with a 90 deg turn: each point checked by hand."""
    T = np.array([1.0, 0.0, np.pi / 2])  # robot at t+1 in the frame at t
    prev = np.array([
        [3.0, 2.0],    # at t+1: (2.0, -2.0): bearing -45 deg, range 2.8 -> kept
        [0.5, -1.0],   # at t+1: (-1.0, 0.5): behind -> dropped
        [2.0, -0.5],   # at t+1: (-0.5, -1.0): bearing -117 deg -> dropped
        [1.0, 9.5],    # at t+1: (9.5, 0.0): ahead, range 9.5 -> kept
        [1.0, 10.5],   # at t+1: (10.5, 0.0): beyond the 10 m reach -> dropped
        [5.0, 0.5],    # at t+1: (0.5, -4.0): bearing -83 deg -> kept
    ])
    cur = np.array([
        [2.0, 0.0],    # at t: (1.0, 2.0): kept
        [0.0, 2.0],    # at t: (-1.0, 0.0): behind the scan at t -> dropped
        [1.0, -3.0],   # at t: (4.0, 1.0): kept
        [0.0, -1.5],   # at t: (2.5, 0.0): kept
        [9.0, 0.5],    # at t: (0.5, 9.0): bearing 87 deg, range 9.01 -> kept
        [1.0, 1.5],    # at t: (-0.5, 1.0): bearing 117 deg -> dropped
    ])
    kp, kc = predict_overlap(prev, cur, T, VIEW, VIEW)
    np.testing.assert_array_equal(kp, [True, False, False, True, False, True])
    np.testing.assert_array_equal(kc, [True, False, True, True, True, False])
    # off keeps everything
    kp, kc = predict_overlap(prev, cur, T, VIEW, VIEW, PredictionConfig(mode="off"))
    assert kp.all() and kc.all()


def test_field_of_view_prediction_uses_the_sensor_mounting():
    # a scanner mounted facing backwards sees only points behind the robot
    back = ScannerView(-np.pi / 2, np.pi / 2, 10.0, np.array([0.0, 0.0, np.pi]))
    pts = np.array([[2.0, 0.0], [-2.0, 0.0], [-1.0, 3.0]])
    np.testing.assert_array_equal(in_view(pts, back, np.zeros(3)), [False, True, True])
    # margins widen the view
    edge = np.array([[0.0, 1.0]])  # bearing exactly 90 deg
    narrow = ScannerView(-np.pi / 2, np.pi / 2 - 0.01, 10.0)
    assert not in_view(edge, narrow, np.zeros(3))[0]
    assert in_view(edge, narrow, np.zeros(3), PredictionConfig(angle_margin=0.02))[0]


def test_paper_forward_and_rotation_modes():
    cfg = PredictionConfig(mode=PredictionMode.FORWARD_ROTATION)
    prev = np.array([[0.5, 1.0], [2.0, -1.0], [6.0, 0.0]])
    cur = np.array([[0.2, 1.0], [3.0, 0.0], [5.5, 0.3]])
    # forward 1 m: P(t) behind 1 + min(P(t+1).x) = 1.2 leaves; P(t+1) beyond 6 - 1 = 5 is new
    kp, kc = predict_overlap(prev, cur, np.array([1.0, 0.0, 0.0]), VIEW, VIEW, cfg)
    np.testing.assert_array_equal(kp, [False, True, True])
    np.testing.assert_array_equal(kc, [True, True, False])
    # rotation by +30 deg: P(t) bearings below -90+30 leave, P(t+1) above 90-30 are new
    b = np.deg2rad([-80.0, -50.0, 10.0, 70.0])
    pts = np.stack([np.cos(b), np.sin(b)], -1) * 3.0
    th = np.deg2rad(30.0)
    kp, kc = predict_overlap(pts, pts, np.array([0.0, 0.0, th]), VIEW, VIEW, cfg)
    np.testing.assert_array_equal(kp, [False, True, True, True])
    np.testing.assert_array_equal(kc, [True, True, True, False])
    # clockwise: mirrored
    kp, kc = predict_overlap(pts, pts, np.array([0.0, 0.0, -th]), VIEW, VIEW, cfg)
    np.testing.assert_array_equal(kp, [True, True, True, False])
    np.testing.assert_array_equal(kc, [False, True, True, True])


def test_field_of_view_prediction_agrees_with_a_ray_cast_in_the_room():
    """Points of P(t) kept are those the scanner at t+1 could see (ignoring occlusion):
    every kept point lies inside the t+1 view, every dropped one outside."""
    p0 = np.array([3.0, 5.0, -0.3])
    T = np.array([0.8, 0.2, 0.6])
    s0, s1 = room_scan(p0), room_scan(geo.compose(p0, T))
    prev, cur = s0.points("robot"), s1.points("robot")
    v0, v1 = ScannerView.from_scan(s0), ScannerView.from_scan(s1)
    kp, kc = predict_overlap(prev, cur, T, v0, v1)
    q = geo.inverse_transform_point(T, prev)
    bearing, rng_ = np.arctan2(q[:, 1], q[:, 0]), np.hypot(q[:, 0], q[:, 1])
    inside = (bearing >= v1.angle_min) & (bearing <= v1.angle_max) & (rng_ <= v1.max_range)
    np.testing.assert_array_equal(kp, inside)
    assert 0 < kp.sum() < len(prev) and 0 < kc.sum() < len(cur)


# ---------------------------------------------------------------- SLAM loop

def _room_run(n=25, seed=0):
    """Half a circle of 1.6 m around the pillar, heading along the path: scans (1 cm
    noise, scanner 15 cm ahead of the robot origin), true poses and odometry increments
    with 3 cm / 1.7 deg noise per step."""
    rng = np.random.default_rng(seed)
    a = np.linspace(-np.pi / 2, np.pi / 2, n)
    truth = np.stack([5.2 + 1.6 * np.cos(a), 3.2 + 1.6 * np.sin(a), a + np.pi / 2], -1)
    scans = [room_scan(p, noise=0.01, rng=rng, sensor=(0.15, 0.0, 0.0), time=float(i))
             for i, p in enumerate(truth)]
    inc = geo.relative(truth[:-1], truth[1:])
    noisy = inc + rng.normal(0.0, 1.0, inc.shape) * np.array([0.03, 0.03, 0.03])
    return scans, truth, np.vstack([np.zeros(3), noisy])


@pytest.mark.parametrize(
    "cfg",
    [
        ScanMatchConfig(method=Method.DT_SIMPLEX),
        ScanMatchConfig(method=Method.DT_SIMPLEX, prediction=PredictionConfig(mode="off"),
                        local_map=LocalMapConfig(scans=1, keyframe_distance=0, keyframe_angle=0)),
        ScanMatchConfig(method=Method.ICP),
    ],
    ids=["dt-local-map", "dt-scan-to-scan-no-prediction", "icp"],
)
def test_slam_loop_beats_odometry_in_the_room(cfg):
    scans, truth, odo = _room_run()
    runs = {}
    for c in (cfg, ScanMatchConfig(method=Method.ODOMETRY)):
        s = ScanMatchSlam(c, initial_pose=truth[0])
        for scan, u in zip(scans, odo, strict=True):
            s.step(scan, u)
        runs[c.method] = s
    t, est = runs[cfg.method].trajectory
    _, dead = runs[Method.ODOMETRY].trajectory
    err = np.hypot(*(est[:, :2] - truth[:, :2]).T).max()
    err_odo = np.hypot(*(dead[:, :2] - truth[:, :2]).T).max()
    assert err < 0.05 and err < err_odo / 3, (err, err_odo)
    assert runs[cfg.method].status_counts["ok"] == len(scans) - 1
    np.testing.assert_array_equal(t, np.arange(len(scans)))


def test_slam_scan_to_scan_composes_increments_per_eq4():
    """With one keyframe replaced every scan, each pose is the previous pose composed
    with the matched increment (eq. 4); the matched increments are the true ones."""
    scans, truth, odo = _room_run(n=16, seed=2)
    cfg = ScanMatchConfig(local_map=LocalMapConfig(scans=1, keyframe_distance=0, keyframe_angle=0))
    s = ScanMatchSlam(cfg, initial_pose=truth[0])
    for scan, u in zip(scans, odo, strict=True):
        r = s.step(scan, u)
        assert r.keyframe
    _, est = s.trajectory
    chained = [truth[0]]
    for k in range(1, len(est)):
        chained.append(geo.compose(chained[-1], geo.relative(est[k - 1], est[k])))
    np.testing.assert_allclose(np.array(chained), est, atol=1e-9)
    inc_err = geo.pose_difference(
        geo.relative(est[:-1], est[1:]), geo.relative(truth[:-1], truth[1:])
    )
    assert np.abs(inc_err[:, :2]).max() < 0.03
    assert np.abs(inc_err[:, 2]).max() < np.deg2rad(0.5)


def test_slam_skips_sparse_scans_and_follows_odometry():
    scans, truth, odo = _room_run(n=6)
    sparse = scans[3]
    valid = np.zeros(len(sparse), bool)
    valid[:5] = True
    scans[3] = Scan(sparse.time, sparse.angles, sparse.ranges, valid, sparse.sensor)
    s = ScanMatchSlam(ScanMatchConfig(), initial_pose=truth[0])
    poses = []
    for scan, u in zip(scans, odo, strict=True):
        poses.append(s.step(scan, u))
    assert s.status_counts[MatchStatus.TOO_FEW_POINTS.value] == 1
    assert s.reasons[0][1] == "too_few_points" and s.reasons[0][0] == 3.0
    np.testing.assert_allclose(poses[3].pose, geo.compose(poses[2].pose, odo[3]))
    assert poses[3].match.status is MatchStatus.TOO_FEW_POINTS
    assert not poses[3].keyframe  # too sparse to join the local map


def test_occupancy_grid_marks_hits_occupied_and_beams_free():
    scans, truth, odo = _room_run(n=4)
    s = ScanMatchSlam(ScanMatchConfig(method=Method.ODOMETRY), initial_pose=truth[0])
    true_inc = geo.relative(np.vstack([truth[:1], truth[:-1]]), truth)
    for scan, u in zip(scans, true_inc, strict=True):
        s.step(scan, u)
    grid: OccupancyGrid = s.occupancy_grid()
    p = grid.probability()
    h = grid.config.cell_size

    def cell(xy):
        ij = np.rint((np.asarray(xy) - grid.origin) / h).astype(int)
        return p[ij[1], ij[0]]

    sp = geo.compose(truth[0], scans[0].sensor)
    hits = scans[0].points("world", truth[0])
    assert np.mean([cell(x) > 0.5 for x in hits]) > 0.9
    mids = sp[:2] + 0.5 * (hits - sp[:2])
    assert np.mean([cell(x) < 0.5 for x in mids]) > 0.9
    assert 0.0 < grid.occupied_fraction() < 0.5


def test_cropping_the_local_map_does_not_change_the_match():
    scans, truth, odo = _room_run(n=10, seed=4)
    out = []
    for crop in (1.0, None):
        cfg = ScanMatchConfig(local_map=LocalMapConfig(crop_margin=crop),
                              prediction=PredictionConfig(mode="off"))
        s = ScanMatchSlam(cfg, initial_pose=truth[0])
        for scan, u in zip(scans, odo, strict=True):
            s.step(scan, u)
        out.append(s.trajectory[1])
    e = geo.pose_difference(out[0], out[1])
    assert np.abs(e[:, :2]).max() < 2e-3 and np.abs(e[:, 2]).max() < np.deg2rad(0.05)
