"""Segment and tree extraction on simulated scans of known geometry."""

from __future__ import annotations

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError
from cmlkernel.types import MeasurementKind
from sensors.extract.frontend import LaserFrontEnd, LaserFrontEndConfig
from sensors.extract.segments import SegmentExtractor, SegmentExtractorConfig
from sensors.extract.trees import TreeExtractor
from sensors.laser import (
    CustomScannerConfig,
    SickLmsConfig,
    SickRangeMode,
    custom_scanner,
    sick_lms,
    urg04lx,
)
from sensors.sim.geometry_world import GeometryWorld
from sensors.sim.raycast import LaserSimConfig, LaserSimulator


def true_line(sensor_pose, p, q):
    """(rho >= 0, theta) and endpoints of the wall p-q in the sensor frame, computed
    directly from the geometry."""
    a = geo.inverse_transform_point(sensor_pose, np.asarray(p, float))
    b = geo.inverse_transform_point(sensor_pose, np.asarray(q, float))
    d = b - a
    n = np.array([-d[1], d[0]]) / np.hypot(*d)
    rho = float(n @ a)
    if rho < 0:
        n, rho = -n, -rho
    return rho, float(np.arctan2(n[1], n[0])), a, b


WALLS = [
    ("urg04lx", (1.0, -1.0), (2.5, 1.5), (0.0, 0.0, 0.0)),
    ("urg04lx", (-1.0, 2.0), (2.0, 2.5), (0.0, 0.0, 0.3)),
    ("urg04lx", (3.0, -1.0), (3.0, 1.0), (0.0, 0.0, 0.0)),
    ("urg04lx_mounted", (2.0, -1.5), (2.4, 1.0), (0.5, 0.2, -0.2)),
    ("sick", (2.0, -2.0), (4.0, 3.0), (0.0, 0.0, 0.0)),
]


def _model(name):
    if name == "urg04lx":
        return urg04lx()
    if name == "urg04lx_mounted":
        return urg04lx(sensor=(0.15, -0.05, 0.1))
    return sick_lms()


def _trials(name, p, q, pose, n=200, seed=0):
    model = _model(name)
    world = GeometryWorld()
    world.add_wall("w", p, q)
    sim = LaserSimulator(model)
    ex = SegmentExtractor()
    rng = np.random.default_rng(seed)
    sp = geo.compose(np.asarray(pose, float), model.sensor)
    rho, theta, a, b = true_line(sp, p, q)
    out = []
    for _ in range(n):
        s = sim.simulate(world, pose, 0.0, rng)
        out.append(ex.segments(s.scan, s.labels))
    return out, (rho, theta, a, b)


@pytest.mark.parametrize("name,p,q,pose", WALLS)
def test_covariance_is_honest(name, p, q, pose):
    results, (rho, theta, _, _) = _trials(name, p, q, pose)
    inside, nees, single = 0, [], 0
    for segs in results:
        single += len(segs) == 1
        g = max(segs, key=lambda s: s.n_points)
        err = np.array([g.rho - rho, geo.wrap_angle(g.theta - theta)])
        sd = np.sqrt(np.diag(g.cov))
        inside += bool(np.all(np.abs(err) <= 3 * sd))
        nees.append(err @ np.linalg.solve(g.cov, err))
    assert inside >= 0.95 * len(results)
    # neither optimistic nor grossly pessimistic: mean NEES of 2 dof near 2
    assert 1.4 < np.mean(nees) < 2.7
    assert single >= 0.98 * len(results)  # one wall, one segment


@pytest.mark.parametrize("name,p,q,pose", [w for w in WALLS if w[0] != "sick"])
def test_endpoints_within_5cm(name, p, q, pose):
    results, (_, _, a, b) = _trials(name, p, q, pose, seed=1)
    worst = 0.0
    for segs in results:
        g = max(segs, key=lambda s: s.n_points)
        e = g.endpoints
        err = min(max(np.hypot(*(e[0] - a)), np.hypot(*(e[1] - b))),
                  max(np.hypot(*(e[0] - b)), np.hypot(*(e[1] - a))))
        worst = max(worst, err)
    assert worst < 0.05


def test_segment_measurement_format():
    model = urg04lx(sensor=(0.1, 0.0, 0.0))
    world = GeometryWorld(label_base=40)
    world.add_polygon("room", [(-2, -1.5), (3, -1.5), (3, 2), (-2, 2)])
    s = LaserSimulator(model).simulate(world, np.array([0.3, 0.1, 0.2]), 7.5,
                                       np.random.default_rng(2))
    ms = SegmentExtractor().extract(s.scan, s.labels)
    assert ms
    for m in ms:
        assert m.kind is MeasurementKind.LINE and m.time == 7.5
        np.testing.assert_allclose(m.sensor, model.sensor)
        rho, theta = m.z
        assert rho >= 0 and -np.pi <= theta < np.pi
        assert np.all(np.linalg.eigvalsh(m.R) > 0)
        e = m.attrs["endpoints"]
        assert e.shape == (2, 2)
        # endpoints lie on the measured line
        np.testing.assert_allclose(e @ np.array([np.cos(theta), np.sin(theta)]), rho,
                                   atol=1e-9)
        assert isinstance(m.attrs["n_points"], int) and m.attrs["n_points"] >= 5


def test_room_walls_each_once_with_a_box():
    """A room with a box: every visible wall and box face is one segment, none twice."""
    model = urg04lx()
    world = GeometryWorld(label_base=0)
    world.add_polygon("room", [(-2, -1.5), (3, -1.5), (3, 2), (-2, 2)])  # labels 0-3
    world.add_polygon("box", [(1, 0.2), (1.5, 0.2), (1.5, 0.7), (1, 0.7)])  # labels 4-7
    sim = LaserSimulator(model)
    rng = np.random.default_rng(3)
    ex = SegmentExtractor()
    dup = 0
    for _ in range(30):
        s = sim.simulate(world, np.zeros(3), 0.0, rng)
        labels = [g.label for g in ex.segments(s.scan, s.labels)]
        assert None not in labels
        dup += len(labels) != len(set(labels))
        # the front walls and the two box faces facing the sensor are always found
        assert {0, 2, 4, 7} <= set(labels)
    assert dup <= 1


def test_outliers_are_down_weighted():
    """Mixed pixels in front of a wall do not bias the fit."""
    model = custom_scanner(CustomScannerConfig(fov_deg=60, resolution_deg=0.25,
                                               max_range=10, sigma=0.01))
    rng = np.random.default_rng(4)
    rho_true, theta_true = 2.0, 0.1
    ok = 0
    for _ in range(50):
        r = rho_true / np.cos(model.angles - theta_true)
        r = r + 0.01 * rng.standard_normal(r.size)
        # isolated spikes (dust, mixed pixels): never two neighbouring beams
        bad = 3 * rng.choice(np.arange(2, r.size // 3 - 2), size=r.size // 15, replace=False)
        r[bad] -= rng.uniform(0.05, 0.3, bad.size)
        segs = SegmentExtractor().segments(model.scan(r))
        assert len(segs) == 1
        g = segs[0]
        err = np.array([g.rho - rho_true, geo.wrap_angle(g.theta - theta_true)])
        ok += bool(err @ np.linalg.solve(g.cov, err) < 11.8)
        assert g.n_points <= r.size - 0.8 * bad.size  # the spikes are not inliers
    assert ok >= 47


def test_no_returns_no_segments():
    model = urg04lx()
    assert SegmentExtractor().extract(model.scan(np.full(682, np.nan))) == []
    few = np.full(682, np.nan)
    few[100:103] = 2.0
    assert SegmentExtractor().extract(model.scan(few)) == []
    assert LaserFrontEnd().process(model.scan_from_mm(np.zeros(682, int))).measurements == ()


def test_config_is_validated():
    with pytest.raises(ConfigError) as ei:
        SegmentExtractorConfig(min_points=1)
    assert ei.value.key == "min_points"
    with pytest.raises(ConfigError):
        SegmentExtractorConfig(breakpoint_distance=0.0)


# ---- trees and pillars -------------------------------------------------------------------


def test_trees_are_honest_over_random_positions():
    model = sick_lms(SickLmsConfig(resolution_deg=0.5, range_mode=SickRangeMode.M80))
    sim = LaserSimulator(model)
    ex = TreeExtractor()
    rng = np.random.default_rng(5)
    chi2, found, diam_err = [], 0, []
    for _ in range(200):
        D, b = rng.uniform(3.0, 25.0), rng.uniform(-1.2, 1.2)
        radius = rng.uniform(0.1, 0.4)
        world = GeometryWorld()
        world.add_pillar("t", D * np.cos(b), D * np.sin(b), radius)
        trunks = ex.trunks(sim.simulate(world, np.zeros(3), 0.0, rng).scan)
        if len(trunks) != 1:
            continue
        found += 1
        t = trunks[0]
        err = np.array([t.range - D, geo.wrap_angle(t.bearing - b)])
        chi2.append(err @ np.linalg.solve(t.cov, err))
        diam_err.append(t.diameter / (2 * radius) - 1)
    assert found >= 170  # small far trunks hit by one beam, or taken for flat faces
    assert np.mean(np.array(chi2) < 9.21) >= 0.95
    assert 1.0 < np.mean(chi2) < 3.0
    assert abs(np.median(diam_err)) < 0.1


def test_pillar_in_front_of_wall_and_occluded_one():
    model = sick_lms(SickLmsConfig(resolution_deg=0.5))
    world = GeometryWorld(label_base=0)
    world.add_wall("wall", (6, -4), (6, 4))  # label 0
    world.add_pillar("free", 3.0, 1.0, 0.15)  # label 1
    world.add_pillar("hidden", 4.0, -1.0, 0.2)  # label 2, partly behind "front"
    world.add_pillar("front", 2.0, -0.58, 0.1)  # label 3
    s = LaserSimulator(model).simulate(world, np.zeros(3), 0.0, np.random.default_rng(6))
    ms = LaserFrontEnd(LaserFrontEndConfig(trees=True)).measurements(s.scan, s.labels)
    lines = [m for m in ms if m.kind is MeasurementKind.LINE]
    points = [m for m in ms if m.kind is MeasurementKind.RANGE_BEARING]
    assert {m.label for m in points} == {1, 3}  # the hidden one is not taken
    free = next(m for m in points if m.label == 1)
    assert free.attrs["diameter"] == pytest.approx(0.3, rel=0.25)
    assert free.z[0] == pytest.approx(np.hypot(3, 1), abs=0.05)
    assert lines and all(m.label == 0 for m in lines)
    for m in ms:
        assert m.attrs["max_range"] == model.max_range
        assert m.attrs["fov"] == pytest.approx(np.pi)


def test_frontend_skips_trees_when_disabled():
    model = sick_lms(SickLmsConfig(resolution_deg=0.5))
    world = GeometryWorld()
    world.add_pillar("p", 3.0, 0.0, 0.2)
    s = LaserSimulator(model, LaserSimConfig(noise_scale=0.0)).simulate(
        world, np.zeros(3), 0.0, np.random.default_rng(0))
    with_trees = LaserFrontEnd(LaserFrontEndConfig(trees=True)).measurements(s.scan)
    assert [m.kind for m in with_trees] == [MeasurementKind.RANGE_BEARING]
    without = LaserFrontEnd(LaserFrontEndConfig(trees=False)).measurements(s.scan)
    assert all(m.kind is MeasurementKind.LINE for m in without)


# a door recess (1 m x 0.3 m) in a corridor wall and a pilaster (0.3 x 0.1 m) opposite:
# their short faces are seen end-on, with a handful of points, next to corners
RECESS = [((0.0, 1.2), (4.0, 1.2)), ((4.0, 1.2), (4.0, 1.5)), ((4.0, 1.5), (5.0, 1.5)),
          ((5.0, 1.5), (5.0, 1.2)), ((5.0, 1.2), (10.0, 1.2)),
          ((0.0, -1.2), (6.0, -1.2)), ((6.0, -1.2), (6.0, -1.1)), ((6.0, -1.1), (6.3, -1.1)),
          ((6.3, -1.1), (6.3, -1.2)), ((6.3, -1.2), (10.0, -1.2))]


def test_short_faces_next_to_corners_are_honest():
    """Short faces (jambs, pilaster faces) seen from along the corridor are either dropped
    or within the 99 % ellipse of their true line, as often as long walls: the
    neighbouring wall's corner returns are not fitted with them, and faces too short for
    a Gaussian ``(rho, theta)`` at their range are dropped."""
    from scipy.stats import chi2

    model = sick_lms()
    world = GeometryWorld()
    for j, (p, q) in enumerate(RECESS):
        world.add_wall(f"w{j}", p, q)
    walls = dict(zip(world.segment_labels.tolist(), RECESS, strict=True))
    short = {lab for lab, (p, q) in walls.items() if np.hypot(q[0] - p[0], q[1] - p[1]) < 0.5}
    sim = LaserSimulator(model)
    ex = SegmentExtractor()
    rng = np.random.default_rng(7)
    lim = chi2.ppf(0.99, 2)
    d2 = {True: [], False: []}
    for pose in [(8.5, -0.41, np.pi), (10.5, -0.45, np.pi), (6.5, -0.3, np.pi),
                 (1.5, 0.3, 0.0), (3.0, 0.3, 0.0)]:
        sp = geo.compose(np.asarray(pose, float), model.sensor)
        for _ in range(100):
            s = sim.simulate(world, pose, 0.0, rng)
            for g in ex.segments(s.scan, s.labels):
                assert g.label in walls
                rho, theta, _, _ = true_line(sp, *walls[g.label])
                err = np.array([g.rho - rho, geo.wrap_angle(g.theta - theta)])
                d2[g.label in short].append(err @ np.linalg.solve(g.cov, err))
    faces, long_walls = np.array(d2[True]), np.array(d2[False])
    assert long_walls.size >= 1000 and np.mean(long_walls < lim) >= 0.97
    assert faces.size >= 30  # the near faces are kept
    assert np.mean(faces < lim) >= 0.97, (np.mean(faces < lim), np.sort(faces)[-5:])
    assert np.mean(faces) < 3.0  # 2 for an honest covariance


@pytest.mark.parametrize("jamb,long_wall,pose", [
    (((4.0, 1.2), (4.0, 1.6)), ((0.0, 1.2), (4.0, 1.2)), (6.5, -0.3, np.pi)),
    (((4.0, 1.2), (4.0, 1.6)), ((4.0, 1.2), (8.0, 1.2)), (1.5, -0.3, 0.0)),
    (((4.0, 1.6), (5.0, 1.6)), ((4.0, 1.2), (4.0, 1.6)), (8.0, -0.3, np.pi)),
])
def test_corner_point_goes_to_neither_wall(jamb, long_wall, pose):
    """At an L corner seen obliquely, neither segment takes the other wall's returns but
    those right at the corner (truth labels and noise-free hit points of its beams), and
    the end at the corner stays within about a beam spacing of it."""
    model = sick_lms()
    world = GeometryWorld()
    world.add_wall("jamb", *jamb)
    world.add_wall("long", *long_wall)
    lab_jamb, lab_long = world.segment_labels.tolist()
    corner = np.array(sorted(set(jamb) & set(long_wall))[0])
    sim = LaserSimulator(model)
    ex = SegmentExtractor()
    rng = np.random.default_rng(3)
    sp = geo.compose(np.asarray(pose, float), model.sensor)
    seen, gaps = 0, []
    for _ in range(100):
        s = sim.simulate(world, pose, 0.0, rng)
        near = {}
        for g in ex.segments(s.scan, s.labels):
            # a return of the other wall is taken only right at the corner, where it lies
            # on both lines (true hit point within 3 cm of the corner)
            b = np.arange(g.beams[0], g.beams[1] + 1)
            b = b[(s.labels[b] != g.label) & np.isfinite(s.true_ranges[b])]
            ang = model.angles[b]
            hits = geo.transform_point(sp, np.stack([s.true_ranges[b] * np.cos(ang),
                                                     s.true_ranges[b] * np.sin(ang)], -1))
            assert np.all(np.hypot(*(hits - corner).T) < 0.03), (g.label, hits)
            ends = geo.transform_point(sp, g.endpoints)
            d = float(np.min(np.hypot(*(ends - corner).T)))
            near[g.label] = min(d, near.get(g.label, np.inf))
        seen += lab_jamb in near
        gaps.extend(near.values())
    assert seen >= 80
    # the end at the corner: within 5 cm (about a beam spacing there) nearly always
    assert np.mean(np.array(gaps) < 0.05) >= 0.95 and np.max(gaps) < 0.15


def test_no_segment_bridges_a_gap_in_its_supporting_points():
    """A wall 10-14 m ahead with a recess 0.8-1.5 m wide and 0.25 m deep: the few recess
    returns (one degree beams: 4-6 of them) stay in the wall's cluster and are too few for
    a segment of their own, so the merge joins the wall either side across the recess.
    With the support-gap rule no extracted segment spans the recess, and the wall either
    side is still found; without it most of these layouts give one bridging segment."""
    from sensors.laser import RangeNoise, Scan

    bridged_without = 0
    for seed in range(8):
        rng = np.random.default_rng(seed)
        d = rng.uniform(10.0, 14.0)
        lo = rng.uniform(-1.5, 1.0)
        width = rng.uniform(0.8, 1.1) * d / 10.0
        ang = np.deg2rad(np.arange(-60.0, 60.0, 1.0))
        # the wall x = d in the sensor frame, the recess at x = d + 0.25
        along = d * np.tan(ang)
        inside = (along > lo) & (along < lo + width)
        x = np.where(inside, d + 0.25, d)
        rr = x / np.cos(ang) + rng.normal(0, 0.01, ang.size)
        scan = Scan(0.0, ang, rr, np.ones(ang.size, bool), np.zeros(3),
                    noise=RangeNoise(sigma=0.01))
        assert 3 <= int(inside.sum()) <= 6

        def spans(cfg):
            return [np.sort(sg.endpoints[:, 1])
                    for sg in SegmentExtractor(cfg).segments(scan)]

        on = spans(SegmentExtractorConfig())
        assert not any(a < lo and b > lo + width for a, b in on), (seed, on)
        assert any(abs(b - lo) < 0.3 for _, b in on) and any(
            abs(a - lo - width) < 0.3 for a, _ in on), (seed, on)
        off = spans(SegmentExtractorConfig(max_gap_spacings=float("inf")))
        bridged_without += any(a < lo and b > lo + width for a, b in off)
    assert bridged_without >= 5
