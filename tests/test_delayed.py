"""Delayed stochastic mapping (paper 001, section 4): trajectory states, multi-view
initializers, the conditioning rule, the batch update and the release of trajectory states,
each against an independent computation (finite differences, dense matrices, scipy)."""

from __future__ import annotations

from collections.abc import Hashable
from typing import ClassVar

import numpy as np
import pytest
from scipy.optimize import least_squares

import features  # noqa: F401  - registers the point feature
from cmlkernel import geometry as geo
from cmlkernel.config import from_mapping
from cmlkernel.delayed import (
    DelayedConfig,
    Grouping,
    KeepPolicy,
    iterated_update,
    multi_view_solutions,
)
from cmlkernel.ekf import Ekf
from cmlkernel.errors import ConfigError
from cmlkernel.feature import FeatureType, Prediction, get_feature_type, register_feature
from cmlkernel.multiview import (
    Refusal,
    conditioning,
    least_squares_initialization,
    two_circle_intersection,
    two_ray_intersection,
)
from cmlkernel.pipeline import Cml, FilterConfig, InitializationMode
from cmlkernel.state import ROBOT_ID, EntityKind, State
from cmlkernel.types import Measurement, MeasurementKind, Odometry, Pairing
from tests.helpers import numeric_jacobian

R_ = MeasurementKind.RANGE
B_ = MeasurementKind.BEARING
SIG_R = 0.05
SIG_B = np.deg2rad(1.0)



def buffer(cml, measurements):
    """Buffer ``measurements`` in ``cml``'s delayed initializer (the trajectory state and
    evictions it decides applied by ``cml``); their buffered ids."""
    return cml.apply(cml.initializer.buffer_measurements(cml.view(), measurements))

def _range(pose, p, sensor=None, label=0, noise=0.0):
    sensor = np.zeros(3) if sensor is None else sensor
    sp = geo.compose(pose, sensor)
    return Measurement(R_, [float(np.hypot(*(p - sp[:2]))) + noise], [[SIG_R**2]],
                       sensor=sensor, label=label)


def _bearing(pose, p, sensor=None, label=0, noise=0.0):
    sensor = np.zeros(3) if sensor is None else sensor
    sp = geo.compose(pose, sensor)
    b = np.arctan2(p[1] - sp[1], p[0] - sp[0]) - sp[2] + noise
    return Measurement(B_, [float(geo.wrap_angle(b))], [[SIG_B**2]], sensor=sensor, label=label)


def _spd(rng, d, scale=1.0):
    A = rng.normal(size=(d, d))
    return scale * (A @ A.T + d * np.eye(d)) / d


def _delayed(**kw) -> FilterConfig:
    return FilterConfig(initialization=InitializationMode.DELAYED, association="known",
                        delayed=DelayedConfig(**kw))


def _odo(dx, dy=0.0, dth=0.0, sig=0.01):
    return Odometry(np.array([dx, dy, dth]), np.diag([sig**2, sig**2, (sig / 2) ** 2]))


def _observe(cml, odo, measure):
    """One step: the (noise-free) motion ``odo``, then ``measure(pose)`` from the new pose."""
    return cml.step(odo, measure(geo.compose(cml.state.robot, odo.delta)))


# ---------------------------------------------------------------------------------------
# the trajectory-state expansion
# ---------------------------------------------------------------------------------------
def _random_state(rng) -> State:
    s = State(rng.normal(size=3), _spd(rng, 3, 0.05))
    for _ in range(3):
        G = {ROBOT_ID: rng.normal(size=(2, 3))}
        s.add(EntityKind.FEATURE, rng.uniform(-5, 5, 2), G, _spd(rng, 2, 0.1), ftype="point")
    return s


@pytest.mark.parametrize("seed", range(3))
def test_trajectory_state_expansion_reproduces_paper_blocks_exactly(seed):
    rng = np.random.default_rng(seed)
    s = _random_state(rng)
    x0, P0 = s.mean.copy(), s.cov.copy()
    n0 = P0.shape[0]
    tid = s.add_pose_copy(step=4, time=0.4)
    t = s.slice(tid)
    # x_t = x_r;  P_tt = P_rr;  P_t* = P_r*;  the old blocks untouched (paper 001, s. 4)
    assert np.array_equal(s.mean[:n0], x0) and np.array_equal(s.mean[t], x0[:3])
    assert np.array_equal(s.cov[:n0, :n0], P0)
    assert np.array_equal(s.cov[t, t], P0[:3, :3])
    assert np.array_equal(s.cov[t, :n0], P0[:3, :])
    assert np.array_equal(s.cov[:n0, t], P0[:, :3])
    assert s.entity(tid).kind is EntityKind.POSE and s.entity(tid).info["time"] == 0.4
    # removing it leaves the rest exactly as it was
    s.remove(tid)
    assert s.n == n0 and np.array_equal(s.mean, x0) and np.array_equal(s.cov, P0)


def test_trajectory_state_after_motion_keeps_its_blocks_and_removal_matches_no_copy():
    rng = np.random.default_rng(7)
    s = _random_state(rng)
    ref = s.snapshot()
    tid = s.add_pose_copy()
    P_before = s.cov.copy()
    t = s.slice(tid)
    u = _odo(0.5, 0.1, 0.2)
    Ekf(s).predict(u)
    Ekf(ref).predict(u)
    # the trajectory state keeps the pre-motion robot; its blocks are not touched by predict
    assert np.array_equal(s.cov[t, t], P_before[t, t])
    assert np.array_equal(s.cov[t, 3:t.start], P_before[t, 3:t.start])
    # robot-trajectory cross-covariance: F P_rr(before) (the robot moved, the state did not)
    _, F, _ = geo.compose(s.x(tid), u.delta, jacobians=True)  # at the pre-motion pose
    assert np.allclose(s.cov[:3, t], F @ P_before[:3, :3], atol=1e-14)
    s.remove(tid)
    assert np.allclose(s.mean, ref.mean, atol=1e-15)
    assert np.allclose(s.cov, ref.cov, atol=1e-14)


def test_buffering_adds_one_trajectory_state_per_step_and_thins_by_spacing():
    cml = Cml(_delayed(min_measurements=99, min_spacing=0.5), record=False)
    init = cml.initializer
    p1, p2 = np.array([3.0, 4.0]), np.array([5.0, -2.0])
    _observe(cml, _odo(0.1), lambda q: [_range(q, p1, label=1), _range(q, p2, label=2)])
    assert len(init.trajectory_states) == 1 and len(init.buffer) == 2
    tid = init.trajectory_states[0]
    assert np.array_equal(cml.state.x(tid), cml.state.robot)
    # 0.3 m further: closer than min_spacing to the newest trajectory state, not buffered
    _observe(cml, _odo(0.3), lambda q: [_range(q, p1, label=1)])
    assert len(init.trajectory_states) == 1 and init.stats.refusals["thinned"] == 1
    _observe(cml, _odo(0.3), lambda q: [_range(q, p1, label=1)])
    assert len(init.trajectory_states) == 2 and len(init.buffer) == 3


# ---------------------------------------------------------------------------------------
# explicit initializers and their Jacobians
# ---------------------------------------------------------------------------------------
def _stack_jac(init):
    return np.hstack(list(init.G_poses) + list(init.G_measurements))


@pytest.mark.parametrize("seed", range(6))
def test_two_circle_intersection_both_points_and_jacobians(seed):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-5, 5, 2)
    s = np.column_stack([rng.uniform(-5, 5, (2, 2)), rng.uniform(-3, 3, 2)])
    r = np.hypot(*(p - s[:, :2]).T)
    sols = two_circle_intersection(s, r)
    assert len(sols) == 2
    assert min(np.linalg.norm(q.x - p) for q in sols) < 1e-9
    for k, init in enumerate(sols):
        for i in range(2):  # both points lie on both circles
            assert np.hypot(*(init.x - s[i, :2])) == pytest.approx(r[i], abs=1e-9)

        def f(v, k=k):
            return two_circle_intersection(v[:6].reshape(2, 3), v[6:])[k].x

        J = numeric_jacobian(f, np.concatenate([s.ravel(), r]))
        assert np.allclose(_stack_jac(init), J, atol=1e-6)


@pytest.mark.parametrize("seed", range(6))
def test_two_ray_intersection_point_and_jacobians(seed):
    rng = np.random.default_rng(10 + seed)
    s = np.column_stack([rng.uniform(-5, 5, (2, 2)), rng.uniform(-3, 3, 2)])
    p = np.mean(s[:, :2], axis=0) + rng.uniform(3, 6) * np.array([np.cos(seed), np.sin(seed)])
    b = geo.wrap_angle(np.arctan2(p[1] - s[:, 1], p[0] - s[:, 0]) - s[:, 2])
    sols = two_ray_intersection(s, b)
    assert len(sols) == 1 and np.allclose(sols[0].x, p, atol=1e-9)

    def f(v):
        return two_ray_intersection(v[:6].reshape(2, 3), v[6:])[0].x

    J = numeric_jacobian(f, np.concatenate([s.ravel(), b]))
    assert np.allclose(_stack_jac(sols[0]), J, atol=1e-6)


def test_multi_view_solutions_chain_through_the_sensor_mounting():
    ft = get_feature_type("point")
    mount = np.array([0.3, -0.1, 0.4])
    poses = np.array([[0.0, 0.0, 0.2], [2.0, 0.5, 0.6]])
    p = np.array([3.0, 4.0])
    for make in (_range, _bearing):
        ms = [make(q, p, mount) for q in poses]
        sols = multi_view_solutions(ft, poses, ms)
        k = int(np.argmin([np.linalg.norm(q.x - p) for q in sols]))
        assert np.allclose(sols[k].x, p, atol=1e-9)

        def f(v, make=make, ms=ms, k=k):
            z = [Measurement(m.kind, [v[6 + i]], m.R, sensor=mount) for i, m in enumerate(ms)]
            return multi_view_solutions(ft, v[:6].reshape(2, 3), z)[k].x

        v = np.concatenate([poses.ravel(), [m.z[0] for m in ms]])
        J = numeric_jacobian(f, v)
        assert np.allclose(_stack_jac(sols[k]), J, atol=1e-6), make.__name__


@pytest.mark.parametrize("make,seed", [(_range, 0), (_range, 1), (_bearing, 2), (_bearing, 3)])
def test_least_squares_agrees_with_closed_forms_on_two_measurements(make, seed):
    ft = get_feature_type("point")
    rng = np.random.default_rng(seed)
    p = rng.uniform(2, 6, 2)
    poses = np.column_stack([rng.uniform(-2, 0, (2, 2)), rng.uniform(-1, 1, 2)])
    ms = [make(q, p) for q in poses]
    for sol in multi_view_solutions(ft, poses, ms):
        ls = least_squares_initialization(ft, poses, ms, sol.x + rng.normal(0, 0.05, 2))
        assert len(ls) == 1
        assert np.allclose(ls[0].x, sol.x, atol=1e-7)
        for a, b in zip(ls[0].G_poses + ls[0].G_measurements,
                        sol.G_poses + sol.G_measurements, strict=True):
            assert np.allclose(a, b, atol=1e-6)


def test_least_squares_jacobians_by_finite_differences_on_many_measurements():
    ft = get_feature_type("point")
    p = np.array([4.0, 3.0])
    poses = np.array([[0, 0, 0.1], [1, -0.5, 0.3], [2, 0.2, -0.2], [0.5, 1.5, 1.0]], float)
    mount = np.array([0.2, 0.0, 0.1])
    ms = [(_range if i % 2 else _bearing)(q, p, mount) for i, q in enumerate(poses)]
    sol = least_squares_initialization(ft, poses, ms, p + 0.3)[0]
    assert np.allclose(sol.x, p, atol=1e-8)

    def f(v):
        z = [Measurement(m.kind, [v[12 + i]], m.R, sensor=mount) for i, m in enumerate(ms)]
        return least_squares_initialization(ft, v[:12].reshape(4, 3), z, p)[0].x

    v = np.concatenate([poses.ravel(), [m.z[0] for m in ms]])
    assert np.allclose(_stack_jac(sol), numeric_jacobian(f, v, eps=1e-6), atol=1e-5)


def test_degenerate_geometry_gives_no_solution_and_a_reason():
    s = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    assert two_circle_intersection(s, [3.0, 4.0]).reason is Refusal.NO_INTERSECTION  # apart
    assert two_circle_intersection(s, [20.0, 4.0]).reason is Refusal.NO_INTERSECTION  # nested
    assert two_circle_intersection(s, [5.0, 5.0]).reason is Refusal.DEGENERATE  # tangent
    same = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.5]])
    assert two_circle_intersection(same, [3.0, 3.0]).reason is Refusal.DEGENERATE
    assert two_circle_intersection(s, [np.nan, 3.0]).reason is Refusal.DEGENERATE
    assert two_ray_intersection(s, [0.0, 0.0]).reason is Refusal.DEGENERATE  # parallel
    assert two_ray_intersection(s, [0.75 * np.pi, 0.25 * np.pi]).reason \
        is Refusal.NO_INTERSECTION
    assert two_ray_intersection(s, [-0.5, 0.5]).reason is Refusal.NO_INTERSECTION


def test_conditioning_is_cot_of_half_the_crossing_angle():
    p = np.array([0.0, 0.0])
    for deg in (90.0, 40.0, 10.0):
        a = np.deg2rad(deg)
        s = np.array([[-5 * np.cos(a / 2), -5 * np.sin(a / 2), 0.0],
                      [5 * np.cos(a / 2), -5 * np.sin(a / 2), 0.0]])
        # rays from both sensors cross at p at angle (pi - a)... use ranges: circles cross
        # at the angle between the two directions to p
        ms = [_range(q, p) for q in s]
        sol = min(two_circle_intersection(s, [m.z[0] for m in ms]),
                  key=lambda q: np.linalg.norm(q.x - p))
        theta = np.pi - a  # angle between p - c1 and p - c2
        expected = 1.0 / np.tan(min(theta, np.pi - theta) / 2)
        assert conditioning(sol, ms) == pytest.approx(expected, rel=1e-9)


# ---------------------------------------------------------------------------------------
# the conditioning rule in the pipeline
# ---------------------------------------------------------------------------------------
def test_short_baseline_bearing_pair_is_refused_and_accepted_after_the_robot_moves():
    p = np.array([6.0, 10.0])
    cml = Cml(_delayed(min_measurements=2, min_baseline=0.0, min_spacing=0.0), record=False)
    init = cml.initializer
    rep = _observe(cml, _odo(0.3), lambda q: [_bearing(q, p)])
    assert rep.new_features == ()
    rep = _observe(cml, _odo(0.3), lambda q: [_bearing(q, p)])  # 0.3 m baseline at ~12 m
    assert rep.new_features == () and len(cml.state.features()) == 0
    assert init.stats.refusals["ill_conditioned"] >= 1
    assert len(init.trajectory_states) == 2  # still waiting
    for _ in range(12):
        cml.step(_odo(0.5))
    rep = _observe(cml, _odo(0.5), lambda q: [_bearing(q, p)])
    assert len(rep.new_features) == 1
    ent = cml.state.entity(rep.new_features[0])
    assert np.linalg.norm(cml.state.x(ent.id) - p) < 0.5
    assert ent.info["initialization"] == "delayed" and ent.info["n_measurements"] == 3
    assert ent.info["n_poses"] == 3 and ent.info["condition"] <= 6.0
    assert ent.info["initialized_step"] == cml.step_index
    # every trajectory state released once nobody needs it
    assert init.trajectory_states == [] and cml.state.poses() == []
    assert cml.initializer.summary()["features_initialized_delayed"] == 1


def test_non_intersecting_circles_give_no_feature_and_a_counted_reason():
    cml = Cml(_delayed(min_measurements=2, min_baseline=0.0, grouping="external"),
              record=False)
    init = cml.initializer
    ids = buffer(cml, [Measurement(R_, [1.0], [[SIG_R**2]], label=0)])
    cml.step(_odo(5.0))
    ids += buffer(cml, [Measurement(R_, [1.5], [[SIG_R**2]], label=0)])
    out = cml.apply(init.initialize_from_candidates(cml.view(), "point", ids))
    assert out.feature_id is None and out.reason is Refusal.NO_INTERSECTION
    assert init.stats.refusals["no_intersection"] == 1
    assert cml.state.features() == [] and np.all(np.isfinite(cml.state.cov))


# ---------------------------------------------------------------------------------------
# batch update against a dense reference
# ---------------------------------------------------------------------------------------
def _dense_reference(x, P, pose_slices, f_pair, pair_R, batch, new_sol):
    """Augment with the two-circle initializer (full G over the whole state), then one
    Joseph-form EKF update with numeric Jacobians of every batch range."""
    n = x.size
    (i1, i2) = f_pair
    G = np.zeros((2, n))
    G[:, pose_slices[i1]] = new_sol.G_poses[0]
    G[:, pose_slices[i2]] = new_sol.G_poses[1]
    Gz = np.hstack(new_sol.G_measurements)
    A = np.vstack([np.eye(n), G])
    Pa = A @ P @ A.T
    Pa[n:, n:] += Gz @ np.diag(pair_R) @ Gz.T
    xa = np.concatenate([x, new_sol.x])

    def h(X):
        f = X[n:]
        return np.array([np.hypot(*(f - X[pose_slices[i]][:2])) for i, _, _ in batch])

    z = np.array([zz for _, zz, _ in batch])
    Rb = np.diag([rr for _, _, rr in batch])
    H = numeric_jacobian(h, xa, eps=1e-7)
    S = H @ Pa @ H.T + Rb
    K = np.linalg.solve(S, H @ Pa).T
    xn = xa + K @ (z - h(xa))
    IKH = np.eye(n + 2) - K @ H
    Pn = IKH @ Pa @ IKH.T + K @ Rb @ K.T
    return xn, Pn


def test_batch_update_matches_a_dense_augment_and_update():
    p = np.array([4.0, 6.0])
    cfg = _delayed(min_measurements=2, min_baseline=0.0, min_spacing=0.0,
                   grouping="external", batch_iterations=1, refine_iterations=0,
                   max_condition=50.0)
    cml = Cml(cfg, initial_cov=np.diag([0.01, 0.01, 0.001]), record=False)
    init = cml.initializer
    rng = np.random.default_rng(5)
    ids = []
    for _ in range(5):
        cml.step(_odo(0.8, 0.0, 0.15, sig=0.02))
        ids += buffer(cml, [_range(cml.state.robot, p,
                                                     noise=rng.normal(0, SIG_R))])
    # snapshot of the state before the initialization
    x0, P0 = cml.state.mean.copy(), cml.state.cov.copy()
    slices = {b.id: cml.state.slice(b.pose_id) for b in init.buffer.values()}
    bufs = {b.id: b for b in init.buffer.values()}
    out = cml.apply(init.initialize_from_candidates(cml.view(), "point", ids))
    cml.apply_decision(init.prune(cml.view()))
    assert out.feature_id is not None and len(out.batch) == 3
    a, b = out.initialized_from
    sols = two_circle_intersection(
        np.stack([x0[slices[a]], x0[slices[b]]]),
        [bufs[a].measurement.z[0], bufs[b].measurement.z[0]])
    fid = out.feature_id
    batch = [(i, float(bufs[i].measurement.z[0]), float(bufs[i].measurement.R[0, 0]))
             for i in out.batch]
    refs = [_dense_reference(x0, P0, slices, (a, b), [SIG_R**2] * 2, batch, sol)
            for sol in sols]
    # the kernel picked one of the two intersections; compare with the matching reference
    s = cml.state
    assert s.poses() == []  # released after the batch update
    xr, Pr = min(refs, key=lambda r: np.linalg.norm(r[0][-2:] - s.x(fid)))
    # the released trajectory states are marginalized: compare robot + feature blocks
    n = x0.size
    idx = np.r_[0:3, n:n + 2]
    assert np.allclose(np.r_[s.robot, s.x(fid)], xr[idx], atol=1e-8)
    got = s.cov[np.ix_(np.r_[0:3, s.slice(fid)], np.r_[0:3, s.slice(fid)])]
    assert np.allclose(got, Pr[np.ix_(idx, idx)], atol=1e-9)


def test_iterated_update_converges_to_the_map_estimate():
    rng = np.random.default_rng(11)
    s = State(np.zeros(3), np.diag([0.04, 0.04, 0.01]))
    fid = s.add(EntityKind.FEATURE, np.array([1.2, 0.8]),
                {ROBOT_ID: np.hstack([np.eye(2), np.zeros((2, 1))])}, np.diag([0.3, 0.3]),
                ftype="point")
    truth_f = np.array([1.0, 1.1])
    ekf = Ekf(s)
    ps = []
    for k in range(4):  # ranges from four robot-mounted sensors: a strongly nonlinear case
        mount = np.array([0.3 * np.cos(k), 0.3 * np.sin(k), 0.0])
        ps.append(Pairing(_range(np.zeros(3), truth_f, mount, noise=rng.normal(0, SIG_R)), fid))
    x_bar, P_bar = s.mean.copy(), s.cov.copy()
    L = np.linalg.cholesky(P_bar)
    ft = get_feature_type("point")

    def residual(X):
        prior = np.linalg.solve(L, X - x_bar)
        meas = [(p.measurement.z[0] - ft.predict(X[:3], X[3:], R_, p.measurement.sensor).z[0])
                / SIG_R for p in ps]
        return np.concatenate([prior, meas])

    map_x = least_squares(residual, x_bar, xtol=1e-14, ftol=1e-14, gtol=1e-14).x
    iterated_update(ekf, ps, iterations=30, tol=1e-12)
    assert np.allclose(s.mean, map_x, atol=1e-7)
    s2 = State(np.zeros(3), np.diag([0.04, 0.04, 0.01]))
    s2.add(EntityKind.FEATURE, np.array([1.2, 0.8]),
           {ROBOT_ID: np.hstack([np.eye(2), np.zeros((2, 1))])}, np.diag([0.3, 0.3]),
           ftype="point")
    one = iterated_update(Ekf(s2), ps, iterations=1)
    assert one.dof == 4
    assert not np.allclose(s2.mean, map_x, atol=1e-3)  # one linearization is not enough here


# ---------------------------------------------------------------------------------------
# release, eviction, candidate sets
# ---------------------------------------------------------------------------------------
def test_trajectory_states_are_released_out_of_order():
    p1, p2 = np.array([2.0, 9.0]), np.array([5.0, -6.0])
    cml = Cml(_delayed(min_measurements=2, min_baseline=0.0, min_spacing=0.0), record=False)
    init = cml.initializer
    _observe(cml, _odo(0.5), lambda q: [_bearing(q, p1, label=1)])
    first = init.trajectory_states[0]
    _observe(cml, _odo(0.5), lambda q: [_bearing(q, p2, label=2)])
    for _ in range(10):
        cml.step(_odo(0.5))
    rep = _observe(cml, _odo(0.5), lambda q: [_bearing(q, p2, label=2)])
    assert len(rep.new_features) == 1  # p2 from the second and the last state
    assert init.trajectory_states == [first]  # the newer states went, the oldest stays
    assert [e.id for e in cml.state.poses()] == [first]


@pytest.mark.parametrize("policy,evicted", [(KeepPolicy.USEFUL, 1), (KeepPolicy.OLDEST, 0)])
def test_window_is_never_exceeded_and_the_keep_policy_picks_the_victim(policy, evicted):
    cml = Cml(_delayed(window=3, keep=policy, min_measurements=99, min_spacing=0.0),
              record=False)
    init = cml.initializer
    lm = [np.array([3.0 + i, 5.0 - 2 * i]) for i in range(6)]
    counts = [3, 1, 2]  # measurements buffered at the three states
    for c in counts:
        _observe(cml, _odo(0.5), lambda q, c=c: [_range(q, lm[j], label=j) for j in range(c)])
    states = list(init.trajectory_states)
    assert len(states) == 3
    _observe(cml, _odo(0.5), lambda q: [_range(q, lm[5], label=5)])
    assert len(init.trajectory_states) == 3 and len(cml.state.poses()) == 3
    assert states[evicted] not in init.trajectory_states
    assert init.stats.trajectory_states_evicted == 1
    assert init.stats.refusals["evicted"] == counts[evicted]
    assert init.summary()["trajectory_states_max"] == 3


def test_candidate_set_entry_point_initializes_and_leaves_outliers_buffered():
    """The perceptual-grouping entry point (sonar Hough hypotheses): a candidate set with
    one return of another feature; the feature comes from the consistent returns."""
    pa, pb = np.array([4.0, 5.0]), np.array([-3.0, 6.0])
    cml = Cml(_delayed(grouping="external", min_spacing=0.0), record=False)
    init = cml.initializer
    assert init.grouping is Grouping.EXTERNAL
    rng = np.random.default_rng(2)
    ids_a, ids_b = [], []
    for _ in range(6):
        cml.step(_odo(0.7, 0.0, 0.12))
        r = cml.state.robot
        got = buffer(cml, [_range(r, pa, label=None, noise=rng.normal(0, SIG_R)),
                                             _range(r, pb, label=None, noise=rng.normal(0, SIG_R))])
        ids_a.append(got[0])
        ids_b.append(got[1])
    cand = ids_a + [ids_b[2]]
    out = cml.apply(init.initialize_from_candidates(cml.view(), "point", cand))
    assert out.feature_id is not None
    assert np.linalg.norm(cml.state.x(out.feature_id) - pa) < 0.2
    assert ids_b[2] in out.rejected and ids_b[2] in init.buffer
    assert set(out.initialized_from) | set(out.batch) == set(ids_a)
    assert all(i not in init.buffer for i in ids_a)
    cml.apply_decision(init.prune(cml.view()))
    assert len(cml.state.poses()) == 6  # every state still holds a return of pb


class _RangePoint(FeatureType):
    """A point measured by range only, without a closed form (least squares only)."""

    name: ClassVar[str] = "test_range_point"
    dim: ClassVar[int] = 2
    measurement_kinds: ClassVar[frozenset[Hashable]] = frozenset({"test_range"})

    def measure(self, sensor_pose, x, kind):
        ft = get_feature_type("point")
        pred = ft.measure(sensor_pose, x, R_)
        return Prediction(pred.z, pred.H_pose, pred.H_feature)


def test_types_without_closed_form_use_least_squares_from_a_given_start():
    register_feature(_RangePoint)
    p = np.array([3.0, 5.0])
    cml = Cml(_delayed(grouping="external", min_spacing=0.0), record=False)
    init = cml.initializer
    ids = []
    for _ in range(5):
        cml.step(_odo(0.8, 0.0, 0.2))
        d = float(np.hypot(*(p - cml.state.robot[:2])))
        ids += buffer(cml, [Measurement("test_range", [d], [[SIG_R**2]])])
    first = cml.apply(init.initialize_from_candidates(cml.view(), "test_range_point", ids))
    assert first.reason is Refusal.NO_INITIAL_GUESS
    out = cml.apply(init.initialize_from_candidates(cml.view(), "test_range_point", ids,
                                                    x0=p + 0.5))
    assert out.feature_id is not None and len(out.initialized_from) == 5
    assert np.allclose(cml.state.x(out.feature_id), p, atol=1e-6)
    assert cml.state.entity(out.feature_id).info["method"] == "least_squares"


# ---------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------
def test_window_zero_with_delayed_initialization_is_refused_at_load():
    with pytest.raises(ConfigError) as e:
        from_mapping(FilterConfig, {"initialization": "delayed", "delayed": {"window": 0}})
    assert e.value.key == "delayed.window"
    from_mapping(FilterConfig, {"initialization": "immediate", "delayed": {"window": 0}})


@pytest.mark.parametrize("key,value", [
    ("window", -1), ("keep", "fifo"), ("max_condition", 0.5), ("min_baseline", -1.0),
    ("max_buffered_per_candidate", 1), ("batch_gate_probability", 1.0),
    ("min_measurements", 0), ("grouping", "magic"), ("batch_iterations", 0),
])
def test_bad_delayed_options_name_the_key(key, value):
    with pytest.raises(ConfigError) as e:
        from_mapping(FilterConfig, {"delayed": {key: value}})
    assert e.value.key == f"delayed.{key}"


def test_geometric_grouping_maps_unlabeled_bearings_without_spurious_features():
    """No labels: candidates are seeded by pairs of a new bearing with the bearings of the
    trajectory states of largest baseline and supported by the rest of the buffer."""
    lms = np.array([[8.0, 6.0], [-6.0, 9.0], [2.0, -9.0]])
    cfg = FilterConfig(initialization=InitializationMode.DELAYED, association="jcbb",
                       delayed=DelayedConfig(min_measurements=6))
    cml = Cml(cfg, record=False)
    assert cml.initializer.grouping is Grouping.GEOMETRIC
    rng = np.random.default_rng(4)
    step = _odo(0.5, 0.0, 0.1, sig=0.005)
    for _ in range(70):
        _observe(cml, step, lambda q: [_bearing(q, p, label=None, noise=rng.normal(0, SIG_B))
                                       for p in lms])
    est = np.array([cml.state.x(e.id) for e in cml.state.features()])
    assert est.shape == (3, 2)
    err = np.min(np.linalg.norm(est[:, None, :] - lms[None], axis=-1), axis=0)
    assert np.all(err < 0.3), err
    assert len(cml.initializer.trajectory_states) <= cml.config.delayed.window


def _linearize_one_by_one(s: State, ps: list[Pairing]):
    """Reference: every pairing predicted alone, columns in order of first use."""
    from cmlkernel.ekf import Linearized

    order: dict[int, int] = {}
    cols: list[int] = []
    for p in ps:
        for eid in (ROBOT_ID if p.pose_id is None else p.pose_id, p.feature_id):
            if eid not in order:
                e = s.entity(eid)
                order[eid] = len(cols)
                cols.extend(range(e.offset, e.offset + e.dim))
    M = sum(p.measurement.dim for p in ps)
    H, nu, R, rows, r0 = np.zeros((M, len(cols))), np.zeros(M), np.zeros((M, M)), [], 0
    for p in ps:
        pid = ROBOT_ID if p.pose_id is None else p.pose_id
        m, fe = p.measurement, s.entity(p.feature_id)
        ft = get_feature_type(fe.ftype)
        est = ft.predict(s.x(pid), s.x(p.feature_id), m.kind, m.sensor)
        k = m.dim
        nu[r0:r0 + k] = ft.innovation(m.z, est.z, m.kind)
        H[r0:r0 + k, order[pid]:order[pid] + 3] = est.H_pose
        H[r0:r0 + k, order[fe.id]:order[fe.id] + fe.dim] = est.H_feature
        R[r0:r0 + k, r0:r0 + k] = m.R
        rows.append(slice(r0, r0 + k))
        r0 += k
    return Linearized(nu, H, np.array(cols, dtype=np.intp), R, rows)


def test_batched_linearization_equals_the_ekf_linearization():
    rng = np.random.default_rng(8)
    s = _random_state(rng)
    poses = []
    for _ in range(4):
        Ekf(s).predict(_odo(0.4, 0.1, 0.2))
        poses.append(s.add_pose_copy())
    feats = [e.id for e in s.features()]
    mount = np.array([0.1, 0.2, 0.3])
    ps = []
    for k, pid in enumerate(poses + [None]):
        for j, fid in enumerate(feats):
            pose = s.robot if pid is None else s.x(pid)
            make = (_range, _bearing)[(k + j) % 2]
            m = make(pose, s.x(fid) + rng.normal(0, 0.1, 2), mount if j else None)
            ps.append(Pairing(m, fid, pid))
    rng.shuffle(ps)
    a, b = _linearize_one_by_one(s, ps), Ekf(s).linearize(ps)
    assert np.array_equal(a.cols, b.cols)
    assert np.allclose(a.nu, b.nu, atol=1e-12) and np.allclose(a.H, b.H, atol=1e-12)
    assert np.array_equal(a.R, b.R) and a.rows == b.rows


def _straight_leg_then_turn(seed, **options):
    """A landmark 3 m beside a straight 10 m leg, then a turn; odometry with heading noise
    of 0.0045 rad per step (as stated to the filter), 5 cm ranges. Returns the feature
    estimates just before the turn and at the end, and the initializer's summary."""
    p = np.array([6.0, 3.0])
    rng = np.random.default_rng(seed)
    cml = Cml(_delayed(min_spacing=0.0, **options), record=False)
    true = np.zeros(3)
    sig = np.array([0.01, 0.01, 0.0045])
    before = []
    for k in range(60):
        u = np.array([0.25, 0.0, 0.08 if k >= 40 else 0.0])
        true = geo.compose(true, u)
        odo = Odometry(u + rng.normal(0, sig), np.diag(sig**2))
        cml.step(odo, [_range(true, p, noise=rng.normal(0, SIG_R))])
        if k == 39:
            before = [cml.state.x(f.id) for f in cml.state.features()]
    after = [cml.state.x(f.id) for f in cml.state.features()]
    return p, before, after, cml.initializer.summary()


def test_mirror_across_a_straight_leg_waits_for_the_turn():
    # Along the straight leg the ranges cannot tell the landmark from its mirror image:
    # nothing is initialized (the candidate is deferred as ambiguous); after the turn the
    # landmark is initialized on its true side (the ambiguity resolved). Without the
    # separation rule some seeds initialize the mirror image on the leg.
    mirrored_without = 0
    for seed in range(12):
        p, before, after, s = _straight_leg_then_turn(seed)
        assert before == [], seed
        assert len(after) == 1 and np.hypot(*(after[0] - p)) < 0.5, seed
        assert s["ambiguities_deferred"] == 1 and s["ambiguities_resolved"] == 1
        _, before, _, _ = _straight_leg_then_turn(seed, min_separation=0.0)
        mirrored_without += any(x[1] < 0 for x in before)
    assert mirrored_without >= 2
