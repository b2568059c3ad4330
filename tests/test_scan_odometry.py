"""Scan-matched odometry for laser-log runs: increments, covariance, fallback, stream."""

from __future__ import annotations

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError
from cmlkernel.types import GroundTruth, Odometry
from sensors.laser import Scan
from sensors.logs.command import Dataset, load_run_config
from sensors.logs.common import IncrementNoise
from sensors.logs.scan_odometry import (
    OdometrySource,
    ScanOdometry,
    ScanOdometryConfig,
    point_to_line_hessian,
    with_odometry,
)
from sensors.sim.raycast import cast_rays
from tests.helpers import numeric_jacobian

# a 10 x 7 m room with a block and a slanted board: every direction is constrained
ROOM = np.array(
    [
        [[0, 0], [10, 0]], [[10, 0], [10, 7]], [[10, 7], [0, 7]], [[0, 7], [0, 0]],
        [[2, 2], [3.2, 2]], [[3.2, 2], [3.2, 3.5]], [[6.5, 4.8], [7.6, 5.5]],
    ],
    dtype=float,
)
# a corridor 2 m wide and 60 m long: nothing fixes the position along x
CORRIDOR = np.array([[[-30, -1], [30, -1]], [[-30, 1], [30, 1]]], dtype=float)
ANGLES = np.deg2rad(np.arange(-90.0, 90.0, 1.0))  # a 180-beam SICK scan, as in the Intel log
ICP = ScanOdometryConfig(source=OdometrySource.ICP)
WHEEL_NOISE = IncrementNoise()


def scan(world: np.ndarray, pose, time: float, noise: float = 0.0, rng=None) -> Scan:
    """A sweep of ``world`` from robot ``pose`` (scanner at the robot origin)."""
    r = cast_rays(np.asarray(pose[:2], float), ANGLES + pose[2], world, max_range=8.0).ranges
    if noise:
        r = r + rng.normal(0.0, noise, r.shape)
    return Scan(time, ANGLES, r, np.isfinite(r), np.zeros(3))


def wheel(delta, time: float = 1.0) -> Odometry:
    d = np.asarray(delta, float)
    return Odometry(delta=d, cov=WHEEL_NOISE.covariance(d), time=time)


def test_icp_odometry_recovers_a_known_increment_from_a_poor_seed():
    rng = np.random.default_rng(3)
    a = np.array([4.0, 4.5, 0.3])
    u = np.array([0.45, -0.08, np.deg2rad(6.0)])
    b = geo.compose(a, u)
    so = ScanOdometry(ICP)
    assert so.increment(scan(ROOM, a, 0.0, 0.005, rng), None) is None  # first scan: no motion
    seed = u + np.array([0.06, -0.05, np.deg2rad(3.0)])  # wheel error of the Intel log's size
    odo = so.increment(scan(ROOM, b, 3.0, 0.005, rng), wheel(seed, 2.9))
    assert so.counts["icp"] == 1 and so.counts["wheel_first_scan"] == 1
    e = geo.pose_difference(odo.delta, u)
    assert np.hypot(e[0], e[1]) < 0.01 and abs(e[2]) < np.deg2rad(0.2)
    assert odo.time == 3.0
    # the covariance is SPD, tighter than the wheel's, and covers the actual error
    w = np.linalg.eigvalsh(odo.cov)
    assert w.min() > 0
    assert odo.cov[0, 0] < wheel(seed).cov[0, 0] and odo.cov[2, 2] < wheel(seed).cov[2, 2]
    assert float(e @ np.linalg.solve(odo.cov, e)) < 16.27  # chi2(3) 99.9 %


def test_hessian_is_the_gauss_newton_information_of_the_point_to_line_residuals():
    rng = np.random.default_rng(0)
    so = ScanOdometry(ICP)
    ref = so.matcher.prepare(scan(ROOM, [4.0, 4.5, 0.3], 0.0).points("robot"))
    cur = scan(ROOM, geo.compose([4.0, 4.5, 0.3], [0.3, 0.1, 0.05]), 1.0).points("robot")
    T = np.array([0.3, 0.1, 0.05]) + rng.normal(0, [0.01, 0.01, 0.005])
    H, s2, n = point_to_line_hessian(ref, cur, T, gate=0.1)
    # the same pairs, with the residual function differentiated numerically
    moved = geo.transform_point(T, cur)
    dist, j = ref.tree.query(moved, k=1, distance_upper_bound=0.1)
    ok = np.isfinite(dist)
    ok[ok] &= ref.line_ok[j[ok]]
    p, q, nrm = cur[ok], ref.points[j[ok]], ref.normals[j[ok]]

    def residuals(x):
        return np.einsum("ij,ij->i", nrm, geo.transform_point(x, p) - q)

    J = numeric_jacobian(residuals, T)
    assert n == len(p) > 50
    np.testing.assert_allclose(H, J.T @ J, rtol=1e-6, atol=1e-6)
    r = residuals(T)
    assert s2 == pytest.approx(r @ r / (n - 3))


def test_refused_matches_fall_back_to_the_wheel_increment():
    rng = np.random.default_rng(1)
    a = np.array([4.0, 4.5, 0.3])
    u = np.array([0.4, 0.0, 0.05])
    seed = u + np.array([0.05, 0.0, 0.0])
    # a match moving the seed further than allowed is refused
    strict = ScanOdometry(ScanOdometryConfig(source="icp", max_deviation_trans=0.01,
                                             global_search=False))
    strict.increment(scan(ROOM, a, 0.0, 0.005, rng), None)
    w = wheel(seed)
    odo = strict.increment(scan(ROOM, geo.compose(a, u), 1.0, 0.005, rng), w)
    assert strict.counts["fallback:deviation"] == 1 and "icp" not in strict.counts
    assert strict.counts["source:wheel"] == 1 and strict.counts["source:none"] == 1
    np.testing.assert_array_equal(odo.delta, w.delta)
    np.testing.assert_array_equal(odo.cov, w.cov)
    # a scan with too few returns cannot be matched (nor become a reference)
    so = ScanOdometry(ICP)
    so.increment(scan(ROOM, a, 0.0), None)
    sparse = scan(ROOM, geo.compose(a, u), 1.0)
    sparse = Scan(1.0, ANGLES, sparse.ranges, np.arange(ANGLES.size) < 10, np.zeros(3))
    odo = so.increment(sparse, w)
    assert so.counts["fallback:too_few_points"] == 1
    np.testing.assert_array_equal(odo.delta, w.delta)
    # ... and the next scan has no reference: wheel again
    odo = so.increment(scan(ROOM, geo.compose(geo.compose(a, u), u), 2.0), w)
    assert so.counts["fallback:no_reference"] == 1
    np.testing.assert_array_equal(odo.delta, w.delta)


def test_a_corridor_match_is_fused_with_the_wheels():
    a = np.array([0.0, 0.2, 0.0])
    u = np.array([0.5, -0.1, 0.04])
    seed = u + np.array([0.05, 0.03, 0.01])
    so = ScanOdometry(ICP)
    first, second = scan(CORRIDOR, a, 0.0), scan(CORRIDOR, geo.compose(a, u), 1.0)
    so.increment(first, None)
    w = wheel(seed)
    odo = so.increment(second, w)
    assert so.counts["icp"] == 1 and so.counts["icp_fused_with_wheel"] == 1
    # independently: the ICP pose and covariance, then the information-form fusion
    ref = so.matcher.prepare(first.points("robot"))
    res = so.matcher.match(ref, second.points("robot"), seed)
    cov_i, weak = so.covariance(ref, second.points("robot"), res.pose)
    assert weak  # walls along x only: the x information is a sliver of the y information
    info = np.linalg.solve(cov_i, np.eye(3)) + np.linalg.solve(w.cov, np.eye(3))
    cov = np.linalg.solve(info, np.eye(3))
    mean = cov @ (np.linalg.solve(cov_i, res.pose) + np.linalg.solve(w.cov, seed))
    np.testing.assert_allclose(odo.cov, cov, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(odo.delta, mean, atol=1e-9)
    # across the corridor and in heading the scans correct the seed; along it the fused
    # variance is below both the match's and the wheels'
    e = geo.pose_difference(odo.delta, u)
    assert abs(e[1]) < 0.01 and abs(e[2]) < np.deg2rad(0.3)
    assert odo.cov[0, 0] < min(w.cov[0, 0], cov_i[0, 0])
    assert odo.cov[1, 1] < 0.5 * w.cov[1, 1]
    # a room is not degenerate: no fusion
    room = ScanOdometry(ICP)
    room.increment(scan(ROOM, [4.0, 4.5, 0.3], 0.0), None)
    room.increment(scan(ROOM, geo.compose([4.0, 4.5, 0.3], u), 1.0), w)
    assert room.counts["icp"] == 1 and "icp_fused_with_wheel" not in room.counts


def test_event_stream_has_one_increment_per_scan_before_its_reference_pose():
    a = np.array([4.0, 4.5, 0.3])
    u = np.array([0.3, 0.05, 0.04])
    b = geo.compose(a, u)
    half = geo.relative(a, geo.compose(a, 0.5 * u))
    events = [
        wheel(u * 0.1, 0.05),
        GroundTruth(time=0.1, pose=a),
        scan(ROOM, a, 0.1),
        wheel(half, 0.5),
        wheel(geo.relative(geo.compose(a, 0.5 * u), b), 0.9),
        "sonar",  # other events pass through unchanged
        GroundTruth(time=1.0, pose=b),
        scan(ROOM, b, 1.0),
        wheel(u * 0.1, 1.2),
    ]
    out = list(ScanOdometry(ICP).events(iter(events)))
    kinds = [type(e).__name__ if not isinstance(e, str) else e for e in out]
    assert kinds == [
        "Odometry", "GroundTruth", "Scan", "sonar", "Odometry", "GroundTruth", "Scan", "Odometry"
    ]
    # the motion before the first scan is the wheel's; between the scans, one matched
    # increment at the second scan's time
    np.testing.assert_allclose(out[0].delta, u * 0.1)
    assert out[4].time == 1.0
    e = geo.pose_difference(out[4].delta, u)
    assert np.hypot(e[0], e[1]) < 2e-3 and abs(e[2]) < 1e-3
    assert out[-1].time == 1.2
    times = [e.time for e in out if not isinstance(e, str)]
    assert times == sorted(times)
    # wheel odometry leaves the stream alone
    stream, so = with_odometry(iter(events), ScanOdometryConfig())
    assert so is None and list(stream) == events


def test_config_errors_name_the_key(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("odometry:\n  source: lidar\n")
    with pytest.raises(ConfigError) as e:
        load_run_config(Dataset.CARMEN, bad)
    assert "odometry.source" in str(e.value) and "bad.yaml" in str(e.value)
    bad.write_text("odometry:\n  icp:\n    variant: point-to-point\n")
    with pytest.raises(ConfigError) as e:
        load_run_config(Dataset.URG, bad)
    assert "odometry.icp.variant" in str(e.value)
    bad.write_text("odometry:\n  trans_floor: 0.0\n")
    with pytest.raises(ConfigError):
        load_run_config(Dataset.CARMEN, bad)
    for d in (Dataset.CARMEN, Dataset.URG):
        assert isinstance(load_run_config(d).odometry.source, OdometrySource)


# a 12 x 9 m room with an L-shaped partition and a pillar: no rotational symmetry
ASYM = np.array(
    [
        [[0, 0], [12, 0]], [[12, 0], [12, 9]], [[12, 9], [0, 9]], [[0, 9], [0, 0]],
        [[3, 3], [6, 3]], [[6, 3], [6, 5.5]], [[8.5, 6], [9.3, 6]], [[9.3, 6], [9.3, 6.8]],
        [[9.3, 6.8], [8.5, 6.8]], [[8.5, 6.8], [8.5, 6]], [[1.5, 7.8], [2.8, 6.7]],
        [[10.8, 0.0], [12.0, 1.4]], [[6.8, 1.0], [7.4, 0.4]], [[11.1, 5.2], [12.0, 4.1]],
        [[7.0, 6.2], [7.6, 7.4]],
    ],
    dtype=float,
)


def wide_scan(world, pose, time, noise, rng, max_range=30.0):
    """A 361-beam, 180 degree sweep (0.5 degree steps, as the CSAIL log's)."""
    ang = np.deg2rad(np.linspace(-90.0, 90.0, 361))
    r = cast_rays(np.asarray(pose[:2], float), ang + pose[2], world, max_range=max_range).ranges
    r = r + rng.normal(0.0, noise, r.shape)
    from sensors.laser import RangeNoise

    return Scan(time, ang, r, np.isfinite(r), np.zeros(3), noise=RangeNoise(sigma=noise))


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("wheel_kind", ["missing", "wrong"])
def test_a_big_turn_without_a_usable_wheel_increment_is_found_by_the_global_search(
        seed, wheel_kind):
    """60-110 degree turns between two scans with no wheel increment, or one that says
    the robot went straight: the coarse rotation search and the fine match recover the
    turn (ICP seeded at the wheel increment cannot: it is gated to 20 degrees)."""
    rng = np.random.default_rng(seed)
    a = np.array([rng.uniform(7.5, 10.5), rng.uniform(1.5, 4.5), rng.uniform(-np.pi, np.pi)])
    turn = np.deg2rad(rng.uniform(60, 110)) * rng.choice([-1, 1])
    u = np.array([rng.uniform(0.2, 0.6), rng.uniform(-0.2, 0.2), turn])
    b = geo.compose(a, u)
    so = ScanOdometry(ICP)
    so.increment(wide_scan(ASYM, a, 0.0, 0.01, rng), None)
    w = None if wheel_kind == "missing" else wheel([u[0], u[1], 0.0])
    odo = so.increment(wide_scan(ASYM, b, 3.0, 0.01, rng), w)
    assert odo is not None
    e = geo.pose_difference(odo.delta, u)
    assert np.hypot(e[0], e[1]) < 0.03 and abs(e[2]) < np.deg2rad(0.5), (e, so.counts)
    assert so.counts["global_search"] == 1
    assert so.counts["source:global_icp"] + so.counts["source:dt_simplex"] == 1
    assert float(e @ np.linalg.solve(odo.cov, e)) < 16.27
    # without the search the same increment is the wheels' (or none)
    off = ScanOdometry(ScanOdometryConfig(source="icp", global_search=False))
    off.increment(wide_scan(ASYM, a, 0.0, 0.01, rng), None)
    got = off.increment(wide_scan(ASYM, b, 3.0, 0.01, rng), w)
    assert (got is None) if w is None else abs(geo.pose_difference(got.delta, u)[2]) > 1.0


def test_the_quality_gate_adapts_to_the_range_and_refuses_a_wrong_pose():
    """A 60 x 40 m hall seen from its middle at 0.5 degree steps: the far walls are sampled
    every 10-25 cm, so the nearest-point residual of a correct match is well above 5 cm;
    the adaptive test accepts the true increment and refuses one 0.3 m / 3 degrees off."""
    from sensors.scanmatch.quality import match_quality

    rng = np.random.default_rng(5)
    hall = np.array([[[0, 0], [60, 0]], [[60, 0], [60, 40]], [[60, 40], [0, 40]],
                     [[0, 40], [0, 0]], [[25, 14], [27, 14]], [[27, 14], [27, 16]]], float)
    a = np.array([30.0, 20.0, 0.4])
    u = np.array([0.8, 0.1, 0.05])
    so = ScanOdometry(ICP)
    s1 = wide_scan(hall, a, 0.0, 0.02, rng, max_range=50.0)
    s2 = wide_scan(hall, geo.compose(a, u), 3.0, 0.02, rng, max_range=50.0)
    so.increment(s1, None)
    odo = so.increment(s2, wheel(u + [0.05, -0.03, 0.02]))
    assert so.counts["source:icp"] == 1
    e = geo.pose_difference(odo.delta, u)
    assert np.hypot(e[0], e[1]) < 0.05 and abs(e[2]) < np.deg2rad(0.3)
    pts1, sig1 = so._points(s1)
    pts2, sig2 = so._points(s2)
    ref = so._prepare(pts1, sig1)
    cfg = so.config.quality
    res = so.matcher.match(ref.icp, pts2, u)
    assert res.residual > 0.05  # what a fixed 5 cm gate refused
    good = match_quality(ref.quality, pts2, sig2, u, cfg)
    assert good.accepted(cfg) and good.overlap > 0.8 and good.normalized_residual < 1.5
    for off in ([0.3, 0.0, 0.0], [0.0, 0.0, np.deg2rad(3.0)], [-0.2, 0.25, 0.0]):
        bad = match_quality(ref.quality, pts2, sig2, geo.compose(u, off), cfg)
        assert not bad.accepted(cfg), (off, bad)
