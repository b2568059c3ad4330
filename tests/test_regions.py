"""Stochastic obstacle regions (paper 000): region parameters, merge rule, association
cases, field-of-view deletion (Fig. 9), degenerate clusters and the region feature type."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.association.base import ChiSquareTable
from cmlkernel.association.compatibility import individual_compatibility
from cmlkernel.ekf import Ekf
from cmlkernel.errors import ConfigError
from cmlkernel.feature import FeatureType, get_feature_type
from cmlkernel.state import EntityKind, State
from cmlkernel.types import Measurement, MeasurementKind
from features.region import (
    MergeWeighting,
    RegionCase,
    RegionGateConfig,
    RegionShape,
    angle_intervals,
    association,
    axis_angle_difference,
    classify_pair,
    lambda_d,
    merge_shapes,
    principal_axes,
    shape_covariance,
    sigma_theta,
)
from sensors.extract.regions import (
    RegionExtractionConfig,
    RegionNoiseConfig,
    clustered_regions,
    region_measurements,
    regions_of_clusters,
    scan_regions,
)
from sensors.regionmap import ChangeKind, DeletionRule, RegionMap, RegionMapConfig
from tests.region_scenes import LADAR_ANGLES, box, cast, scan_of, segment_region

GATE = RegionGateConfig()


def _np_region(pts):
    """Independent reference: numpy mean, population covariance and eigh."""
    mean = pts.mean(0)
    cov = np.cov(pts.T, bias=True)
    w, v = np.linalg.eigh(cov)
    return mean, cov, np.sqrt(np.maximum(w[::-1], 0)), v[:, 1]


def _assert_axis(theta, v):
    """``theta`` is the direction of the eigenvector ``v`` (modulo pi)."""
    assert axis_angle_difference(theta, np.arctan2(v[1], v[0])) < 1e-7


# ---- section 2.2: region parameters ------------------------------------------------------
def test_region_parameters_equal_numpy_on_random_clusters():
    rng = np.random.default_rng(0)
    pieces, bounds, start = [], [], 0
    for _ in range(25):
        n = int(rng.integers(2, 60))
        centre = rng.uniform(-40, 40, 2)  # far from the origin: no loss of precision
        A = rng.normal(size=(2, 2)) * rng.uniform(0.01, 1.0)
        pieces.append(centre + rng.normal(size=(n, 2)) @ A.T)
        bounds.append((start, start + n))
        start += n
    pts = np.concatenate(pieces)
    s, e = np.array(bounds).T
    reg = regions_of_clusters(pts, s, e)
    assert len(reg) == 25
    for i, p in enumerate(pieces):
        mean, cov, lam, v = _np_region(p)
        np.testing.assert_allclose(reg.mean[i], mean, atol=1e-9)
        np.testing.assert_allclose(reg.cov[i], cov, atol=1e-9)
        np.testing.assert_allclose(reg.lam[i], lam, rtol=1e-7, atol=1e-9)
        assert reg.lam[i, 0] >= reg.lam[i, 1]
        _assert_axis(reg.theta[i], v)
        assert reg.n[i] == p.shape[0]


def test_principal_axes_follow_the_paper_formula():
    """lambda_1^2 = (sx2 + sy2 + sqrt((sx2 - sy2)^2 + 4 sxy^2)) / 2 and
    theta = atan((lambda_1^2 - sx2) / sxy) (section 2.2)."""
    rng = np.random.default_rng(1)
    A = rng.normal(size=(50, 2, 2))
    C = A @ np.swapaxes(A, -1, -2)
    lam, theta = principal_axes(C)
    sx2, sy2, sxy = C[:, 0, 0], C[:, 1, 1], C[:, 0, 1]
    l1 = (sx2 + sy2 + np.sqrt((sx2 - sy2) ** 2 + 4 * sxy**2)) / 2
    l2 = (sx2 + sy2 - np.sqrt((sx2 - sy2) ** 2 + 4 * sxy**2)) / 2
    np.testing.assert_allclose(lam[:, 0] ** 2, l1, rtol=1e-10)
    np.testing.assert_allclose(lam[:, 1] ** 2, l2, rtol=1e-8, atol=1e-12)
    paper_theta = np.arctan((l1 - sx2) / sxy)
    assert np.all(axis_angle_difference(theta, paper_theta) < 1e-9)
    np.testing.assert_allclose(shape_covariance(lam, theta), C, atol=1e-10)


def test_clustering_splits_at_d_th_and_drops_small_clusters():
    wall = np.stack([np.linspace(0, 1, 11), np.zeros(11)], -1)  # 10 cm spacing
    far = wall + [1.5, 0]  # 50 cm gap
    lone = np.array([[5.0, 5.0], [5.05, 5.0]])
    pts = np.concatenate([wall, far, lone])
    assert len(clustered_regions(pts, 0.2, 5)) == 2
    assert len(clustered_regions(pts, 0.2, 2)) == 3
    one = clustered_regions(pts, 0.6, 5)
    assert len(one) == 1 and one.n[0] == 22  # the gap of 0.5 m is now inside a region


# ---- section 3.3: merge rule -------------------------------------------------------------
@pytest.mark.parametrize("equal", [True, False])
def test_merge_formulas_equal_the_moments_of_the_union(equal):
    rng = np.random.default_rng(2)
    for _ in range(20):
        n1 = 40
        n2 = 40 if equal else int(rng.integers(3, 90))
        a = rng.uniform(-5, 5, 2) + rng.normal(size=(n1, 2)) @ rng.normal(size=(2, 2)) * 0.3
        b = rng.uniform(-5, 5, 2) + rng.normal(size=(n2, 2)) @ rng.normal(size=(2, 2)) * 0.3
        ma, _, la, va = _np_region(a)
        mb, _, lb, vb = _np_region(b)
        w = 0.5 if equal else n1 / (n1 + n2)
        m, lam, th = merge_shapes(ma, la, np.arctan2(va[1], va[0]), mb, lb,
                                  np.arctan2(vb[1], vb[0]), w)
        mu, _, lu, vu = _np_region(np.concatenate([a, b]))
        np.testing.assert_allclose(m, mu, atol=1e-10)
        np.testing.assert_allclose(lam, lu, rtol=1e-8, atol=1e-10)
        _assert_axis(th, vu)


def test_merge_is_vectorized_and_cluster_union_is_exact():
    rng = np.random.default_rng(3)
    pts = np.cumsum(rng.normal(0, 0.03, (120, 2)), 0)
    reg = regions_of_clusters(pts, [0, 30, 70], [30, 70, 120])
    mean, cov, lam, theta, n = reg.union([0, 2])
    mu, cu, lu, vu = _np_region(np.concatenate([pts[:30], pts[70:]]))
    np.testing.assert_allclose(mean, mu, atol=1e-12)
    np.testing.assert_allclose(cov, cu, atol=1e-12)
    assert n == 80
    _assert_axis(theta, vu)
    m, lam2, th2 = merge_shapes(reg.mean[:2], reg.lam[:2], reg.theta[:2], reg.mean[1:],
                                reg.lam[1:], reg.theta[1:], np.array([0.5, 0.5]))
    for j in range(2):
        m1, l1, t1 = merge_shapes(reg.mean[j], reg.lam[j], reg.theta[j], reg.mean[j + 1],
                                  reg.lam[j + 1], reg.theta[j + 1])
        np.testing.assert_allclose(m[j], m1)
        np.testing.assert_allclose(lam2[j], l1)
        assert abs(th2[j] - t1) < 1e-12


# ---- section 3.3: association cases ------------------------------------------------------
WALL = dict(m_k=np.array([[1.0, 2.0]]), lam_k=np.array([[0.5, 0.02]]), theta_k=np.array([0.3]))


def _case(m_i, lam_i, theta_i, gate=GATE, **kw):
    phi = np.array([np.cos(0.3), np.sin(0.3)])
    nrm = np.array([-phi[1], phi[0]])
    along, across = m_i
    mi = WALL["m_k"][0] + along * phi + across * nrm
    a = association(WALL["m_k"], WALL["lam_k"], WALL["theta_k"], mi[None], np.array([lam_i]),
                    np.array([0.3 + theta_i]), gate, **kw)
    return RegionCase(int(a.case[0, 0]))


def test_association_cases_on_hand_built_pairs():
    assert _case((0.05, 0.005), (0.52, 0.02), 0.01) is RegionCase.FIXED  # (3.i)
    assert _case((0.3, 0.0), (0.8, 0.02), 0.0) is RegionCase.RESIZED  # (3.ii) enlarged
    assert _case((-0.2, 0.0), (0.25, 0.02), 0.0) is RegionCase.RESIZED  # (3.ii) reduced
    assert _case((0.7, 0.0), (0.5, 0.02), 0.0) is RegionCase.MOVED  # (3.iii)
    assert _case((-0.7, 0.01), (0.48, 0.02), 0.0) is RegionCase.MOVED
    # not associated: (1) angle, (2) off the axis, (3) no overlap
    assert _case((0.0, 0.0), (0.5, 0.02), 0.3) is RegionCase.NONE
    assert _case((0.0, 0.2), (0.5, 0.02), 0.0) is RegionCase.NONE
    assert _case((1.05, 0.0), (0.5, 0.02), 0.0) is RegionCase.NONE


def test_axis_angles_compare_modulo_pi():
    assert _case((0.0, 0.0), (0.5, 0.02), np.pi - 0.01) is RegionCase.FIXED


def test_pose_uncertainty_widens_conditions_1_and_2():
    """Section 3.4: |theta_k - theta_i| < sigma_theta + Delta L_max, d_i < lambda_2k +
    Delta p_max."""
    tight = RegionGateConfig(delta_l_max=0.0, delta_p_max=0.0)
    assert _case((0.0, 0.05), (0.5, 0.02), 0.0, tight) is RegionCase.NONE
    assert _case((0.0, 0.05), (0.5, 0.02), 0.0, tight, delta_p_max=0.04) is RegionCase.FIXED
    dth = float(sigma_theta(WALL["lam_k"][0], tight)) + 0.02
    assert _case((0.0, 0.0), (0.5, 0.02), dth, tight) is RegionCase.NONE
    assert _case((0.0, 0.0), (0.5, 0.02), dth, tight, delta_l_max=0.03) is RegionCase.FIXED
    rm = RegionMap(RegionMapConfig(gate=tight, pose_sigma_scale=3.0))
    d_l, d_p = rm.pose_bounds(np.diag([0.01**2, 0.02**2, 0.01**2]))
    assert d_p == pytest.approx(0.06) and d_l == pytest.approx(0.03)


def test_lambda_d_is_the_span_of_the_region_rectangle():
    """lambda_d = lambda_1 along the major axis, lambda_2 across it, and in between the
    distance from the mean to the border of the 2 lambda_1 x 2 lambda_2 rectangle."""
    lam = np.array([[0.8, 0.1]])
    m = np.array([[0.0, 0.0]])
    assert lambda_d(m, lam, [0.0], [5.0, 0.0], 1e-3)[0] == pytest.approx(0.8)
    assert lambda_d(m, lam, [0.0], [0.0, -5.0], 1e-3)[0] == pytest.approx(0.1)
    rng = np.random.default_rng(4)
    for phi in rng.uniform(-np.pi, np.pi, 50):
        u = np.array([np.cos(phi), np.sin(phi)])
        t = min(0.8 / max(abs(u[0]), 1e-12), 0.1 / max(abs(u[1]), 1e-12))
        assert lambda_d(m, lam, [0.0], 5 * u, 1e-3)[0] == pytest.approx(t)


def test_local_map_uses_the_active_circle():
    rm = RegionMap(RegionMapConfig(d_c=3.0))
    # a long wall whose mean is 3.5 m away but whose end reaches into the circle
    rm.insert([[3.5, 0.0], [0.0, 3.5], [5.0, 5.0]], [[1.0, 0.01], [1.0, 0.01], [0.2, 0.1]],
              [0.0, 0.0, 0.0], [10, 10, 10])
    assert rm.local_map([0.0, 0.0]).tolist() == [0]


# ---- the map builder on scans -----------------------------------------------------------
def _map_with(segments, pose=None, **cfg):
    pose = np.zeros(3) if pose is None else pose
    rm = RegionMap(RegionMapConfig(**cfg))
    rm.update(scan_of(pose, segments), pose, step=0)
    return rm


def _kinds(records):
    return sorted(r.kind.value for r in records)


def test_fixed_region_is_merged_with_its_reobservation():
    wall = [((2.0, -1.0), (2.0, 1.0))]
    rm = _map_with(wall)
    (r0,) = rm.regions()
    scan = scan_of([0.05, 0.02, 0.03], wall, sigma=0.005, rng=np.random.default_rng(5))
    rec = rm.update(scan, [0.05, 0.02, 0.03], step=1)
    assert _kinds(rec) == ["updated"]
    r1 = rm.region(r0.id)
    cl = rm.last.clusters
    m, lam, th = merge_shapes(r0.mean, r0.lam, r0.theta, cl.mean[0], cl.lam[0], cl.theta[0])
    np.testing.assert_allclose(r1.mean, m)
    np.testing.assert_allclose(r1.lam, lam)
    assert r1.n == r0.n + cl.n[0]


def test_moved_and_resized_regions_are_replaced_and_logged():
    wall = [((2.0, -1.0), (2.0, 1.0))]
    rm = _map_with(wall)
    rid = rm.ids[0]
    old = rm.region(rid).mean
    # the wall slides 0.7 m along itself: (3.iii) moved
    rec = rm.update(scan_of(np.zeros(3), [((2.0, -0.3), (2.0, 1.7))]), np.zeros(3), step=1)
    assert [r.kind for r in rec] == [ChangeKind.MOVED]
    d = rec[0].to_dict()
    assert d["region_id"] == rid and d["from"] == pytest.approx(old.tolist())
    assert d["position"][1] > old[1] + 0.5
    # an obstacle is added at its end: (3.ii) enlarged
    rec = rm.update(scan_of(np.zeros(3), [((2.0, -0.3), (2.0, 2.6))]), np.zeros(3), step=2)
    assert [r.kind for r in rec] == [ChangeKind.RESIZED]
    assert rm.region(rid).lam[0] == pytest.approx(rm.last.clusters.lam[0, 0])
    json.dumps([r.to_dict() for r in rm.changes])


def test_unassociated_obstacle_creates_a_region_and_a_vanished_one_is_deleted():
    rm = _map_with([((2.0, -1.0), (2.0, 1.0))])
    rid = rm.ids[0]
    rec = rm.update(scan_of(np.zeros(3), [((-1.0, 3.0), (1.0, 3.0))]), np.zeros(3), step=1)
    assert _kinds(rec) == ["created", "deleted"]
    assert rid not in rm.ids and len(rm) == 1


# ---- Fig. 9: field-of-view deletion ------------------------------------------------------
FIG9_WORLD = [((2.0, 0.5), (2.0, 2.5)),  # R1 (and M5, the region it re-observes)
              ((-3.0, 2.0), (-0.5, 2.0)),  # R4, the visible part of M7
              ((3.5, -3.0), (4.0, -2.5))]  # R2: a new obstacle
FIG9_MAP = {"M5": ((2.0, 0.5), (2.0, 2.5)),
            "M2": ((3.5, 1.2), (3.5, 1.9)),  # behind R1
            "M3": ((3.0, -1.5), (3.0, -0.5)),  # in view, gone
            "M4": ((0.5, -3.0), (1.5, -3.0)),  # in view, gone
            "M1": ((-3.0, -0.5), (-3.0, 0.5)),  # behind the scanner: outside the 270 deg
            "M7": ((-3.0, 2.0), (-0.5, 2.0))}  # partly outside the field of view


def _fig9(**cfg):
    rm = RegionMap(RegionMapConfig(d_c=5.0, **cfg))
    ids = {}
    for name, (p, q) in FIG9_MAP.items():
        m, lam, th = segment_region(p, q)
        ids[name] = int(rm.insert(m, lam, th, 50)[0])
    before = {r.id: r for r in rm.regions()}
    rec = rm.update(scan_of(np.zeros(3), FIG9_WORLD), np.zeros(3), step=1)
    return rm, ids, before, rec


@pytest.mark.parametrize("literal", [True, False])
def test_field_of_view_deletion_on_fig9(literal):
    rule = DeletionRule.PAPER if literal else DeletionRule.SEEN_THROUGH
    rm, ids, before, rec = _fig9(deletion=rule)
    deleted = {r.region_id for r in rec if r.kind is ChangeKind.DELETED}
    assert deleted == {ids["M3"], ids["M4"]}
    for name in ("M1", "M2", "M7", "M5"):
        assert ids[name] in rm.ids
    # M7 is associated with R4 but not updated: part of it is out of the field of view
    m7 = rm.region(ids["M7"])
    np.testing.assert_array_equal(m7.mean, before[ids["M7"]].mean)
    assert m7.seen == 1
    assert rm.region(ids["M2"]).seen == 0
    kinds = {r.region_id: r.kind for r in rec}
    assert kinds[ids["M5"]] is ChangeKind.UPDATED
    created = [r for r in rec if r.kind is ChangeKind.CREATED]
    assert len(created) == 1 and np.hypot(*(np.array(created[0].position) - [3.75, -2.75])) < 0.1
    assert len(rec) == 4  # M5 updated, M3 and M4 deleted, R2 created


def test_fig9_visibility_and_angle_intervals():
    rm, ids, before, _ = _fig9()
    order = [ids[k] for k in FIG9_MAP]
    idx = np.array([int(np.flatnonzero(rm.ids == i)[0]) if i in rm.ids else -1 for i in order])
    keep = idx >= 0
    scan = scan_of(np.zeros(3), FIG9_WORLD)
    sr = scan_regions(scan, RegionExtractionConfig())
    vis = rm.visibility(scan, sr, np.zeros(3), idx[keep])
    names = [k for k, ok in zip(FIG9_MAP, keep, strict=True) if ok]
    v = dict(zip(names, zip(vis.in_fov, vis.hidden, strict=True), strict=True))
    assert not v["M1"][0] and not v["M7"][0]  # outside [-135, 135] deg
    assert v["M2"][0] and v["M2"][1] == 1.0  # in the angular range, fully behind R1
    # Fig. 10: the interval of M2 is [angle s, angle e], s, e = m -+ lambda_1 phi, and lies
    # inside the beams of the clustered region R1 in front of it
    m, lam, th = segment_region(*FIG9_MAP["M2"])
    c2, lo2, hi2 = angle_intervals(m[None], lam[None], [th], np.zeros(3))
    ends = m + np.outer([1.0, -1.0], lam[0] * np.array([np.cos(th), np.sin(th)]))
    bearings = np.sort(np.arctan2(ends[:, 1], ends[:, 0]))
    np.testing.assert_allclose([c2[0] + lo2[0], c2[0] + hi2[0]], bearings, atol=1e-12)
    r1 = int(np.argmin(np.hypot(*(sr.regions.mean - [2.0, 1.5]).T)))
    beams = LADAR_ANGLES[sr.beam_region == r1]
    assert beams.min() < bearings[0] < bearings[1] < beams.max()


def test_partly_hidden_region_uses_hidden_fraction():
    """A vanished region half behind a nearer obstacle: the paper's rule (kept only when
    fully covered) deletes it; a hidden fraction of 0.5 keeps it."""
    world = [((2.0, 0.0), (2.0, 0.5))]
    for frac, kept in ((1.0, False), (0.4, True)):
        rm = RegionMap(RegionMapConfig(d_c=5.0, hidden_fraction=frac,
                                       deletion=DeletionRule.PAPER))
        m, lam, th = segment_region((4.0, 0.0), (4.0, 2.0))
        rid = int(rm.insert(m, lam, th, 50)[0])
        scan = scan_of(np.zeros(3), world)
        sr = scan_regions(scan, RegionExtractionConfig())
        vis = rm.visibility(scan, sr, np.zeros(3), np.array([0]))
        assert vis.in_fov[0] and 0.4 < vis.hidden[0] < 0.7
        rm.update(scan, np.zeros(3))
        assert (rid in rm.ids) is kept


# ---- degenerate clusters ----------------------------------------------------------------
def test_degenerate_clusters_give_no_nan():
    line = np.stack([np.linspace(0, 1, 10), 2 * np.linspace(0, 1, 10)], -1)
    same = np.full((5, 2), 3.0)
    single = np.array([[7.0, 7.0]])
    pts = np.concatenate([line, same + 10, single + 20])
    reg = clustered_regions(pts, 0.3, 1)
    assert len(reg) == 3
    assert np.all(np.isfinite(reg.lam)) and np.all(np.isfinite(reg.theta))
    assert reg.lam[0, 1] == pytest.approx(0.0, abs=1e-7)
    _assert_axis(reg.theta[0], np.array([1.0, 2.0]))
    np.testing.assert_array_equal(reg.lam[1:], 0.0)
    a = association(reg.mean, reg.lam, reg.theta, reg.mean, reg.lam, reg.theta, GATE)
    assert np.all(np.isfinite(a.proj)) and np.all(np.isfinite(sigma_theta(reg.lam, GATE)))
    assert np.all(np.diag(a.case) == RegionCase.FIXED)  # each one matches itself
    assert np.all(np.isfinite(lambda_d(reg.mean, reg.lam, reg.theta, [0.0, 0.0], 0.01)))
    m, lam, th = merge_shapes(reg.mean[1], reg.lam[1], reg.theta[1], reg.mean[2], reg.lam[2],
                              reg.theta[2])
    assert np.all(np.isfinite(lam)) and np.isfinite(th)


def test_map_of_isolated_points_stays_finite():
    rng = np.random.default_rng(6)
    pillars = [side for x, y in rng.uniform(-4, 4, (15, 2)) if np.hypot(x, y) > 1.5
               for side in box(x, y, 0.03, 0.03)]
    rm = RegionMap(RegionMapConfig(n_l=1, d_c=6.0))
    singles = 0
    for k in range(10):
        pose = np.array([0.05 * k, 0.0, 0.02 * k])
        rm.update(scan_of(pose, pillars, angles=np.deg2rad(np.arange(-180, 180, 0.5))), pose)
        singles += int(np.sum(rm.last.clusters.n == 1))
    assert len(rm) > 5 and singles > 0
    for arr in (rm.means, rm.lams, rm.thetas):
        assert np.all(np.isfinite(arr))


def test_config_refuses_impossible_values():
    with pytest.raises(ConfigError, match="d_th"):
        RegionMapConfig(d_th=0.0)
    with pytest.raises(ConfigError, match="hidden_fraction"):
        RegionMapConfig(hidden_fraction=0.0)
    with pytest.raises(ConfigError, match="lambda_floor"):
        RegionGateConfig(lambda_floor=0.0)


def test_smaller_d_th_and_n_l_give_more_regions():
    """Figs. 18-19: the legs of a table 15 cm apart are separate regions with a small
    D_th, one region with a larger one; tiny objects vanish with a large n_l."""
    legs = [((1.5 + 0.15 * i, 1.0), (1.5 + 0.15 * i + 0.04, 1.0)) for i in range(6)]
    pen = [((0.0, 2.0), (0.05, 2.0))]
    scan = scan_of([0.0, -1.0, np.pi / 2], legs + pen,
                   angles=np.deg2rad(np.arange(-135, 135, 0.25)))
    pts = scan.points()
    fine = clustered_regions(pts, 0.08, 1)
    coarse = clustered_regions(pts, 0.30, 8)
    assert len(fine) > len(coarse) >= 1


# ---- region measurements and the feature type -------------------------------------------
def test_region_measurement_covariance_is_honest():
    """With no shape term, R is the covariance of the cluster mean under the point noise."""
    wall = [((2.0, -1.0), (2.0, 1.0))]
    noise = RegionNoiseConfig(sigma_range=0.02, sigma_bearing=0.0, shape_fraction=0.0,
                              min_sigma=1e-6)
    rng = np.random.default_rng(7)
    zs, R = [], None
    for _ in range(300):
        scan = scan_of(np.zeros(3), wall, sigma=0.02, rng=rng)
        (m,) = region_measurements(scan, RegionExtractionConfig(), noise)
        zs.append(m.z)
        R = m.R
        assert m.kind is MeasurementKind.REGION and m.attrs["n"] == 53
    emp = np.cov(np.array(zs).T)
    np.testing.assert_allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(R)), rtol=0.15)


def test_region_feature_invert_extent_and_pregate():
    ft = get_feature_type("region")
    sp = np.array([0.5, -0.2, 0.4])
    wall = [((2.0, -1.0), (2.0, 1.0))]
    robot = sp  # sensor at the robot centre
    scan = scan_of(robot, wall)
    (m,) = region_measurements(scan, RegionExtractionConfig(), RegionNoiseConfig())
    init = ft.invert(sp, m)
    assert init is not None
    mw, lw, tw = segment_region(*wall[0])
    assert np.hypot(*(init.x - mw)) < 0.05
    ext = ft.new_extent(init.x, m, sp)
    assert isinstance(ext, RegionShape)
    assert axis_angle_difference(ext.theta, tw) < 0.02 and abs(ext.lam[0] - lw[0]) < 0.05
    assert ft.pregate(init.x, ext, m, sp)
    # the same measurement against a region turned by 40 degrees fails condition (1)
    turned = RegionShape(ext.lam, ext.theta + 0.7, ext.n)
    assert not ft.pregate(init.x, turned, m, sp)
    # update of a fixed region: the merge rule, and the count adds up
    new = ft.update_extent(ext, init.x, m, sp)
    _, lam, th = merge_shapes(init.x, np.asarray(ext.lam), ext.theta, init.x, np.asarray(ext.lam),
                              ext.theta)
    np.testing.assert_allclose(new.lam, lam, atol=1e-12)
    assert new.n == 2 * ext.n


def test_region_feature_measure_broadcasts():
    ft = get_feature_type("region")
    rng = np.random.default_rng(9)
    poses = rng.uniform(-2, 2, (4, 1, 3))
    xs = rng.uniform(-5, 5, (1, 6, 2))
    pred = ft.measure(poses, xs, MeasurementKind.REGION)
    assert pred.z.shape == (4, 6, 2) and pred.H_pose.shape == (4, 6, 2, 3)
    assert pred.H_feature.shape == (4, 6, 2, 2)
    np.testing.assert_allclose(pred.z[2, 3], geo.inverse_transform_point(poses[2, 0], xs[0, 3]))


def test_region_geometry_is_a_circle_or_a_segment():
    ft = get_feature_type("region")
    small = ft.geometry(np.array([1.0, 1.0]), RegionShape((0.1, 0.05), 0.0, 10))
    assert small.geom_type == "Polygon"
    assert small.distance(__import__("shapely").geometry.Point(1.0, 1.0)) == 0.0
    big = ft.geometry(np.array([1.0, 1.0]), RegionShape((0.9, 0.05), np.pi / 4, 10))
    assert big.geom_type == "LineString" and big.length == pytest.approx(0.9)
    (x0, y0), (x1, y1) = big.coords
    assert np.arctan2(y1 - y0, x1 - x0) == pytest.approx(np.pi / 4)
    assert ft.in_view(np.array([0.0, 0.0, 0.0]), np.array([[2.0, 0.0], [-2.0, 0.0]]), 5.0,
                      np.deg2rad(270)).tolist() == [True, False]


def test_map_json_roundtrip_and_weighting():
    wall = [((2.0, -1.0), (2.0, 1.0))]
    rm = _map_with(wall, weighting=MergeWeighting.COUNT)
    for k in range(3):
        rm.update(scan_of(np.zeros(3), wall, sigma=0.01, rng=np.random.default_rng(k)),
                  np.zeros(3), step=k + 1)
    data = json.loads(json.dumps(rm.to_json()))
    assert len(data) == 1 and data[0]["n"] == 4 * 53 and data[0]["seen"] == 3
    np.testing.assert_allclose(np.linalg.eigvalsh(data[0]["cov"])[::-1],
                               np.array(data[0]["lambda"]) ** 2, atol=1e-12)
    assert np.all(np.isfinite(cast(np.zeros(3), wall)[130:140]))
    assert LADAR_ANGLES.size == 271


@pytest.mark.parametrize("literal", [True, False])
def test_reobserved_region_with_changed_shape(literal):
    """A region whose obstacle is seen again but fails condition (1) (its stored axis is
    off by 6 degrees, beyond sigma_theta + Delta L_max = 4 degrees): the paper's step 4
    deletes it and step 5 creates a new one; with the ``seen_through`` rule it is replaced
    in place and logged as resized."""
    wall = [((2.0, -1.0), (2.0, 1.0))]
    m, lam, th = segment_region(*wall[0])
    rule = DeletionRule.PAPER if literal else DeletionRule.SEEN_THROUGH
    rm = RegionMap(RegionMapConfig(deletion=rule))
    rid = int(rm.insert(m, lam, th + np.deg2rad(6), 50)[0])
    rec = rm.update(scan_of(np.zeros(3), wall), np.zeros(3))
    if literal:
        assert _kinds(rec) == ["created", "deleted"] and rid not in rm.ids
    else:
        assert [r.kind for r in rec] == [ChangeKind.RESIZED] and rm.ids.tolist() == [rid]
        assert axis_angle_difference(rm.region(rid).theta, th) < 0.01


def test_scalar_pair_classification_matches_the_vectorized_conditions():
    rng = np.random.default_rng(12)
    L, N = 30, 40
    mk = rng.uniform(-1, 1, (L, 2))
    lk = np.sort(rng.uniform(0.0, 0.6, (L, 2)), axis=1)[:, ::-1]
    tk = rng.uniform(-np.pi, np.pi, L)
    # clustered regions near the obstacle regions so that every case occurs
    mi = mk[rng.integers(L, size=N)] + rng.normal(0, 0.3, (N, 2))
    li = np.sort(rng.uniform(0.0, 0.6, (N, 2)), axis=1)[:, ::-1]
    ti = tk[rng.integers(L, size=N)] + rng.normal(0, 0.05, N)
    for gate in (GATE, RegionGateConfig(lambda_th=0.2, delta_p_max=0.0)):
        a = association(mk, lk, tk, mi, li, ti, gate)
        assert len(set(a.case.ravel().tolist())) == 4
        for k in range(L):
            for i in range(N):
                got = classify_pair(tuple(mk[k]), tuple(lk[k]), tk[k], tuple(mi[i]),
                                    tuple(li[i]), ti[i], gate)
                assert got == a.case[k, i]


def test_view_ends_on_returns_of_small_clusters():
    """A region whose obstacle now returns fewer than n_l points: the beams end on it, so
    by default it is not seen through and stays; by the paper's field of view (clustered
    regions only) the view passes it and it is deleted."""
    wall_behind = [((5.0, -3.0), (5.0, 3.0))]
    post = [((3.0, -0.02), (3.0, 0.02))]  # 4 cm: about 1 return at 3 m
    m, lam, th = segment_region((3.0, -0.2), (3.0, 0.2))
    for rule, any_return, kept in ((DeletionRule.SEEN_THROUGH, True, True),
                                   (DeletionRule.PAPER, False, False)):
        rm = RegionMap(RegionMapConfig(deletion=rule, view_ends_on_any_return=any_return))
        rid = int(rm.insert(m, [0.02, 0.01], th, 5)[0])
        rm.update(scan_of(np.zeros(3), wall_behind + post), np.zeros(3))
        assert (rid in rm.ids) is kept


def test_pose_uncertainty_keeps_a_shifted_region():
    """A box drawn 0.2 m beside where the scan shows it (a pose error): seen from a known
    pose the region's place is empty and it is deleted; with the pose covariance of an
    uncertain estimate (section 3.4) the beams through it prove nothing and it stays."""
    world = [((6.0, -3.0), (6.0, 3.0))] + box(3.0, 0.2, 0.3, 0.3)
    m, lam, th = segment_region((2.85, -0.15), (2.85, 0.15))
    outcomes = {}
    for cov in (None, np.diag([0.07**2, 0.07**2, 0.0])):
        rm = RegionMap(RegionMapConfig(d_c=7.0))
        rid = int(rm.insert(m, lam, th, 20)[0])
        rec = rm.update(scan_of(np.zeros(3), world), np.zeros(3), pose_cov=cov)
        outcomes[cov is None] = any(r.region_id == rid and r.kind is ChangeKind.DELETED
                                    for r in rec)
    assert outcomes == {True: True, False: False}


def _region_pairs(seed: int):
    """Regions around a sensor and region measurements near them (every case occurs):
    means ``(f, 2)``, shapes (some unknown), measurements and the world sensor pose."""
    rng = np.random.default_rng(seed)
    sp = np.array([0.4, -0.3, 0.6])
    f = 40
    X = sp[:2] + rng.uniform(-3, 3, (f, 2))
    lam = np.sort(rng.uniform(0.0, 0.5, (f, 2)), axis=1)[:, ::-1]
    th = rng.uniform(-np.pi / 2, np.pi / 2, f)
    extents = [None if j % 9 == 0 else RegionShape((float(lam[j, 0]), float(lam[j, 1])),
                                                   float(th[j]), 10) for j in range(f)]
    ms = []
    for j in rng.integers(f, size=25):
        mw = X[j] + rng.normal(0, 0.1, 2)
        z = geo.inverse_transform_point(sp, mw)
        li = np.sort(np.abs(lam[j] + rng.normal(0, 0.05, 2)))[::-1]
        ms.append(Measurement(MeasurementKind.REGION, z, np.eye(2) * 1e-4,
                              attrs={"lam": li, "theta": float(th[j] - sp[2]
                                                                + rng.normal(0, 0.05)),
                                     "n": 8}))
    return X, extents, ms, sp


def test_batched_pregate_equals_the_pairwise_pregate():
    ft = get_feature_type("region")
    X, extents, ms, sp = _region_pairs(5)
    other = Measurement(MeasurementKind.RANGE_BEARING, np.array([1.0, 0.0]), np.eye(2) * 0.01)
    ms = [*ms[:3], other, *ms[3:]]
    # each measurement from its own sensor pose (a turning robot, or several sensors)
    sps = sp + np.outer(np.arange(len(ms)), [0.01, -0.02, 0.005])
    pair = np.array([[ft.pregate(x, e, m, s) for x, e in zip(X, extents, strict=True)]
                     for m, s in zip(ms, sps, strict=True)])
    np.testing.assert_array_equal(ft.pregate_batch(X, extents, ms, sps), pair)
    # the contract's default (a loop over pregate) gives the same
    np.testing.assert_array_equal(FeatureType.pregate_batch(ft, X, extents, ms, sps), pair)
    known = [e is not None for e in extents]
    assert set(pair[:, known].ravel().tolist()) == {True, False}
    assert pair[:, ~np.array(known)][[a for a in range(len(ms)) if a != 3]].all()
    assert not pair[3].any()
    assert ft.pregate_batch(X[:0], [], ms, sps).shape == (len(ms), 0)
    assert ft.pregate_batch(X, extents, [], sps[:0]).shape == (0, len(X))


def test_association_refuses_exactly_the_pairs_the_pregate_refuses(monkeypatch):
    ft = get_feature_type("region")
    X, extents, ms, sp = _region_pairs(6)
    st = State(sp.copy(), np.diag([1e-4, 1e-4, 1e-5]))
    # loose means: the Mahalanobis gate alone passes many pairs
    for x, e in zip(X, extents, strict=True):
        st.add(EntityKind.FEATURE, x, {}, np.eye(2) * 4.0, ftype="region", extent=e)
    ekf = Ekf(st)
    feats = st.features()
    compat = individual_compatibility(ekf, ms, feats, ChiSquareTable(0.99))
    refused = np.array([[not ft.pregate(x, e, m, sp)
                         for x, e in zip(X, extents, strict=True)] for m in ms])
    assert refused.any() and (~refused).any()
    assert np.all(np.isinf(compat.d2[refused])) and np.all(np.isfinite(compat.d2[~refused]))
    # the contract's default loop gives the same distances
    monkeypatch.setattr(type(ft), "pregate_batch", FeatureType.pregate_batch)
    again = individual_compatibility(ekf, ms, feats, ChiSquareTable(0.99))
    np.testing.assert_array_equal(again.d2, compat.d2)
