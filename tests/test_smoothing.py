"""Smoothing cross-check: EKF = smoother on a linear-Gaussian problem (and both = a dense
least-squares solve), smoother vs EKF on a simulated loop, consistent vs deliberately
inconsistent runs, custom-factor Jacobians of every feature type against finite
differences and against GTSAM's own bearing-range factor, bad records, exports, CLI."""

from __future__ import annotations

import copy
import json
from collections.abc import Hashable
from typing import Any, ClassVar

import gtsam
import numpy as np
import pytest
import yaml
from scipy.stats import chi2

from cmlkernel import geometry as geo
from cmlkernel.cli import main
from cmlkernel.errors import (
    ConfigError,
    CovarianceError,
    DataFormatError,
    UnknownFeatureTypeError,
)
from cmlkernel.feature import (
    FeatureType,
    Initialization,
    Prediction,
    feature_types,
    get_feature_type,
    register_feature,
)
from cmlkernel.g2o import read_g2o, to_gtsam
from cmlkernel.outputs import read_tum
from cmlkernel.pipeline import Cml, FilterConfig
from cmlkernel.record import RecordedMeasurement, RecordedPairing, RunRecord
from cmlkernel.smoothing import (
    PoseSelection,
    RobustKernel,
    SmoothingConfig,
    build_graph,
    build_problem,
    cross_check,
    custom_measurement_factor,
    measurement_factor,
    regularize_covariance,
    solve_batch,
    tangent_to_world,
    write_cross_check,
)
from cmlkernel.types import Measurement, MeasurementKind, Odometry
from sensors.sim.run import simulate
from sensors.sim.scenario import scenario_from_mapping

OFFSET = "test_offset"

SMALL: dict[str, Any] = {
    "name": "small",
    "seed": 3,
    "world": {"landmarks": [[5, 3], [10, -3], [15, 4], [20, -2], [12, 8], [3, -5]]},
    "trajectory": {"waypoints": [[0, 0], [20, 0], [20, 6], [0, 6]], "speed": 2.0, "loops": 1,
                   "dt": 0.1, "switch_distance": 1.5},
    "robot": {"sigma_v": 0.05, "sigma_omega_deg": 1.0},
    "sensors": [{"type": "range_bearing", "max_range": 12.0, "fov_deg": 180, "rate_hz": 5,
                 "sigma_range": 0.1, "sigma_bearing_deg": 1.0}],
    "filter": {"linearization": "standard", "association": "known"},
}


@register_feature
class OffsetFeature(FeatureType):
    """A test feature measured linearly: ``z = x - sensor position`` (world axes), so a
    position-only robot makes the whole SLAM problem linear-Gaussian."""

    name: ClassVar[str] = "test_linear_offset"
    dim: ClassVar[int] = 2
    measurement_kinds: ClassVar[frozenset[Hashable]] = frozenset({OFFSET})

    def measure(self, sensor_pose, x, kind):
        s = np.asarray(sensor_pose, dtype=float)
        x = np.asarray(x, dtype=float)
        shape = np.broadcast_shapes(s.shape[:-1], x.shape[:-1])
        z = np.broadcast_to(x - s[..., :2], shape + (2,)).copy()
        Hp = np.zeros(shape + (2, 3))
        Hp[..., 0, 0] = Hp[..., 1, 1] = -1.0
        return Prediction(z, Hp, np.broadcast_to(np.eye(2), shape + (2, 2)).copy())

    def invert(self, sensor_pose, measurement):
        G = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        return Initialization(np.asarray(sensor_pose[:2]) + measurement.z, (G,), (np.eye(2),))


# ---- linear-Gaussian toy -------------------------------------------------------------------
def run_linear_toy(steps: int = 30, seed: int = 0) -> tuple[Cml, dict[str, Any]]:
    """A position-only robot (heading 0 with zero variance) with correlated odometry noise
    and linear offset measurements of 4 landmarks, filtered by the pipeline."""
    rng = np.random.default_rng(seed)
    lms = np.array([[3.0, 2.0], [8.0, -1.5], [14.0, 3.0], [20.0, 0.5]])
    Q = np.array([[0.04, 0.01, 0.0], [0.01, 0.02, 0.0], [0.0, 0.0, 0.0]])
    R = np.array([[0.09, 0.02], [0.02, 0.05]])
    P0 = np.diag([0.3, 0.2, 0.0])
    cml = Cml(FilterConfig(association="known"), np.zeros(3), P0)
    truth = np.zeros(3)
    Lq = np.linalg.cholesky(Q[:2, :2])
    Lr = np.linalg.cholesky(R)
    for k in range(steps):
        u = np.array([0.7, 0.3 * np.sin(0.4 * k), 0.0])
        truth = truth + u
        noisy = u.copy()
        noisy[:2] += Lq @ rng.standard_normal(2)
        meas = []
        for j, p in enumerate(lms):
            if abs(p[0] - truth[0]) < 9.0:
                z = p - truth[:2] + Lr @ rng.standard_normal(2)
                meas.append(Measurement(OFFSET, z, R, label=j))
        cml.step(Odometry(noisy, Q), meas, time_s=float(k + 1))
    cml.finish_record()
    return cml, {"Q": Q, "R": R, "P0": P0, "landmarks": lms}


def dense_least_squares(record: RunRecord) -> tuple[np.ndarray, np.ndarray, dict[int, int]]:
    """Independent solution of the linear toy: unknowns are the robot positions at every
    step and the landmarks; returns the mean, the covariance and landmark column offsets."""
    K = len(record.steps)
    fids = sorted({i.feature_id for s in record.steps for i in s.inits})
    col = {f: 2 * (K + 1) + 2 * n for n, f in enumerate(fids)}
    n = 2 * (K + 1) + 2 * len(fids)
    rows, rhs, Ws = [], [], []

    def add(Arow: np.ndarray, b: np.ndarray, cov: np.ndarray) -> None:
        rows.append(Arow)
        rhs.append(b)
        Ws.append(np.linalg.cholesky(np.linalg.inv(cov)).T)

    A = np.zeros((2, n))
    A[:, :2] = np.eye(2)
    add(A, np.asarray(record.initial_pose[:2]), np.asarray(record.initial_cov)[:2, :2])
    for s in record.steps:
        k = s.step
        A = np.zeros((2, n))
        A[:, 2 * k - 2:2 * k] = -np.eye(2)
        A[:, 2 * k:2 * k + 2] = np.eye(2)
        add(A, np.asarray(s.delta[:2]), np.asarray(s.delta_cov)[:2, :2])
        meas = [(p.measurement, p.feature_id) for p in s.pairings]
        meas += [(m, i.feature_id) for i in s.inits for m in i.measurements]
        for m, fid in meas:
            A = np.zeros((2, n))
            A[:, col[fid]:col[fid] + 2] = np.eye(2)
            A[:, 2 * k:2 * k + 2] = -np.eye(2)
            add(A, np.asarray(m.z), np.asarray(m.R))
    Aw = np.vstack([W @ A for W, A in zip(Ws, rows, strict=False)])
    bw = np.concatenate([W @ b for W, b in zip(Ws, rhs, strict=False)])
    info = Aw.T @ Aw
    mean = np.linalg.solve(info, Aw.T @ bw)
    return mean, np.linalg.solve(info, np.eye(n)), col


def test_linear_gaussian_ekf_equals_smoother_final_marginal():
    cml, _ = run_linear_toy()
    rec = cml.record
    check = cross_check(rec)
    K = len(rec.steps)
    # EKF final estimate and covariance (position block; heading is exactly 0)
    ekf_x = cml.state.robot
    ekf_P = cml.state.cov[:3, :3]
    sm_x = check.smoother_poses[-1]
    np.testing.assert_allclose(sm_x[:2], ekf_x[:2], atol=1e-6)
    assert abs(sm_x[2]) < 1e-6
    np.testing.assert_allclose(check.final_cov[:2, :2], ekf_P[:2, :2], atol=1e-6)
    assert check.figures["final_pose_mahalanobis"] < 1e-3
    # every landmark too
    for f in cml.map():
        xs, Cs = check.landmarks[f.id]
        np.testing.assert_allclose(xs, f.x, atol=1e-6)
        np.testing.assert_allclose(Cs, f.cov, atol=1e-6)
    # and both equal a dense least-squares solve (independent of GTSAM and the EKF)
    mean, cov, col = dense_least_squares(rec)
    np.testing.assert_allclose(mean[2 * K:2 * K + 2], ekf_x[:2], atol=1e-6)
    np.testing.assert_allclose(cov[2 * K:2 * K + 2, 2 * K:2 * K + 2], ekf_P[:2, :2], atol=1e-6)
    # the smoothed trajectory (every pose: a pose per step here) equals the dense solution
    assert len(check.problem.poses) == K + 1
    np.testing.assert_allclose(check.smoother_poses[:, :2], mean[:2 * (K + 1)].reshape(-1, 2),
                               atol=1e-6)
    for fid, c in col.items():
        np.testing.assert_allclose(check.landmarks[fid][0], mean[c:c + 2], atol=1e-6)
    # iSAM2 reaches the same final pose
    np.testing.assert_allclose(check.isam2_poses[-1][:2], ekf_x[:2], atol=1e-5)


def test_linear_toy_residual_test_is_calibrated():
    """Over several seeds the group chi-square statistics average to 1 per dof."""
    motion, meas = [], []
    for seed in range(6):
        cml, _ = run_linear_toy(steps=25, seed=seed)
        f = cross_check(cml.record, SmoothingConfig(isam2=False)).figures
        motion.append(f["motion_chi2_per_dof"] * f["motion_chi2_dof"])
        meas.append(f["measurement_chi2_per_dof"] * f["measurement_chi2_dof"])
        dof_m, dof_z = f["motion_chi2_dof"], f["measurement_chi2_dof"]
        # leverages add up to the unknowns: 2 per position, 2 per landmark, ~0 for heading
        n = 2 * (25 + 1) + 2 * f["landmarks"]
        dims = 3 * (25 + 1) + 2 * f["measurement_factors"]
        assert dof_m + dof_z == pytest.approx(dims - n - (25 + 1), abs=1e-3)
    # sums over runs are chi-square with the summed dof
    for vals, dof in ((motion, 6 * dof_m), (meas, 6 * dof_z)):
        assert chi2.ppf(0.001, dof) < sum(vals) < chi2.ppf(0.999, dof)


# ---- simulated loop ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_runs() -> dict[str, Any]:
    """The small loop, filtered consistently and with the measurement noise or the odometry
    noise under-stated by 3x (the filter assumes a third of the true standard deviation)."""
    out = {}
    for name, ms, fs in (("consistent", 1.0, 1.0), ("measurement", 0.333, 1.0),
                         ("odometry", 1.0, 0.333)):
        d = copy.deepcopy(SMALL)
        d["measurement_noise_scale"] = ms
        d["robot"]["filter_noise_scale"] = fs
        res = simulate(scenario_from_mapping(d))
        out[name] = (res, cross_check(res.cml.record, ekf_step_ms=res.step_ms))
    return out


def test_simulated_loop_smoother_vs_ekf(small_runs):
    res, check = small_runs["consistent"]
    f = check.figures
    assert f["smoother_ate_rmse_m"] <= f["ekf_ate_rmse_m"]
    assert not f["final_pose_outside_99"]
    d2 = geo.pose_difference(check.ekf_poses[-1], check.smoother_poses[-1])
    assert f["final_pose_mahalanobis"] == pytest.approx(
        np.sqrt(d2 @ np.linalg.solve(check.final_cov, d2)), rel=1e-9)
    assert f["final_pose_mahalanobis"] < np.sqrt(chi2.ppf(0.99, 3))
    assert f["ekf_agrees_with_smoother"] and f["noise_model_consistent"] and f["consistent"]
    # the EKF's final pose is what the run reported; the graph holds every pairing
    np.testing.assert_allclose(check.ekf_poses[-1], res.estimate[-1])
    n_pairings = res.association.true_pairings + res.association.false_pairings
    assert f["measurement_factors"] == n_pairings + f["landmarks"]
    assert f["landmarks_compared"] == len(res.features)
    # iSAM2 converges to the batch solution; its per-step cost is reported beside the EKF's
    assert f["isam2_vs_batch_final_pose_mahalanobis"] < 0.1
    assert f["isam2_update_ms_median"] > 0 and f["ekf_step_ms_median_at_isam2_updates"] > 0
    # the smoother's marginal is a proper covariance, close to the filter's at the end
    assert np.all(np.linalg.eigvalsh(check.final_cov) > 0)
    ratio = np.asarray(f["final_pose_sigma_ekf"]) / np.asarray(f["final_pose_sigma_smoother"])
    assert np.all((ratio > 0.7) & (ratio < 1.3))


@pytest.mark.parametrize("kernel", [RobustKernel.HUBER, RobustKernel.CAUCHY])
def test_robust_kernel_resists_a_wrong_pairing(small_runs, kernel):
    """Two returns of one step paired 4 m off (a gross association error) pull the
    Gaussian smoother's trajectory; a robust kernel on the measurement factors keeps it
    near the clean solution, and leaves a clean record's solution nearly unchanged."""
    res, _ = small_runs["consistent"]
    clean = res.cml.record
    bad = copy.deepcopy(clean)
    step = next(st for st in bad.steps[len(bad.steps) // 2:] if len(st.pairings) >= 2)
    for p in step.pairings[:2]:
        p.measurement.z[0] += 4.0

    def poses(record, cfg):
        problem = build_problem(record, cfg)
        graph, values, _ = build_graph(problem)
        sol = solve_batch(graph, values, cfg)
        return np.stack([sol.values.atPose2(problem.pose_key(q.index)).translation()
                         for q in problem.poses])

    gauss = SmoothingConfig(isam2=False)
    robust = SmoothingConfig(isam2=False, robust=kernel)
    ref = poses(clean, gauss)
    pull_gauss = np.abs(poses(bad, gauss) - ref).max()
    pull_robust = np.abs(poses(bad, robust) - ref).max()
    assert pull_gauss > 0.05
    assert pull_robust < 0.3 * pull_gauss
    assert np.abs(poses(clean, robust) - ref).max() < 0.5 * pull_gauss
    # the factor errors are no longer chi-square: no residual test, no consistency verdict
    f = cross_check(clean, robust).figures
    assert "noise_model_consistent" not in f


def test_robust_kernel_names_the_key():
    with pytest.raises(ConfigError, match="unknown robust kernel 'tukey'") as e:
        SmoothingConfig(robust="tukey")
    assert e.value.key == "robust"


def test_understated_noise_is_flagged(small_runs):
    ok = small_runs["consistent"][1].figures
    bad_z = small_runs["measurement"][1].figures
    bad_u = small_runs["odometry"][1].figures
    for f in (bad_z, bad_u):
        assert not f["noise_model_consistent"] and not f["consistent"]
    # the residuals say which noise model is wrong: the measurements' chi-square per dof is
    # near 9 (3x too small a standard deviation), the odometry's when odometry is
    assert bad_z["measurement_chi2_per_dof"] > 5.0
    assert bad_z["measurement_chi2_per_dof"] > bad_z["measurement_chi2_bounds_99"][1]
    assert bad_u["motion_chi2_per_dof"] > bad_u["motion_chi2_bounds_99"][1]
    lo, hi = bad_u["measurement_chi2_bounds_99"]
    assert lo <= bad_u["measurement_chi2_per_dof"] <= hi
    # the EKF drifts away from the smoother in units of the smoother's (smaller) marginal
    assert bad_z["final_pose_mahalanobis"] > 3 * ok["final_pose_mahalanobis"]
    assert bad_z["landmark_mahalanobis_median"] > 3 * ok["landmark_mahalanobis_median"]


def test_keyframes_and_every_step_agree(small_runs):
    res, key = small_runs["consistent"]
    every = cross_check(res.cml.record, SmoothingConfig(poses=PoseSelection.EVERY_STEP,
                                                        isam2=False, residual_test=False))
    assert len(every.problem.poses) == len(res.cml.record.steps) + 1
    assert len(key.problem.poses) < len(every.problem.poses)
    d = geo.pose_difference(every.smoother_poses[-1], key.smoother_poses[-1])
    assert np.sqrt(d @ np.linalg.solve(key.final_cov, d)) < 0.05
    np.testing.assert_allclose(every.final_cov, key.final_cov, rtol=0.05, atol=1e-8)


def test_chunked_marginals_equal_gtsam_per_key_marginals(small_runs):
    from cmlkernel.smoothing import block_marginals, build_graph, pair_marginals, solve_batch

    _, check = small_runs["consistent"]
    pb = check.problem
    graph, values, _ = build_graph(pb)
    sol = solve_batch(graph, values)
    marg = gtsam.Marginals(graph, sol.values)
    keys = [pb.landmark_key(f) for f in pb.landmarks]
    blocks = block_marginals(marg, keys, chunk=4)
    for k in keys:
        np.testing.assert_allclose(blocks[k], marg.marginalCovariance(k), rtol=1e-9, atol=1e-14)
    pk = [pb.pose_key(p.index) for p in pb.poses[:30]]
    pairs = pair_marginals(marg, pk, chunk=7)
    assert len(pairs) == len(pk) - 1
    for (a, b), S in pairs.items():
        jm = marg.jointMarginalCovariance(gtsam.KeyVector([a, b]))
        np.testing.assert_allclose(S[:3, 3:], jm.at(a, b), rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(S[3:, 3:], marg.marginalCovariance(b), rtol=1e-9,
                                   atol=1e-14)


def test_record_round_trip_gives_the_same_check(small_runs, tmp_path):
    res, check = small_runs["consistent"]
    path = tmp_path / "record.jsonl"
    res.cml.record.save(path)
    again = cross_check(RunRecord.load(path), SmoothingConfig(isam2=False), source=str(path))
    assert again.figures["source"] == str(path)
    np.testing.assert_allclose(again.smoother_poses, check.smoother_poses, atol=1e-9)
    for k in ("final_pose_mahalanobis", "landmark_mahalanobis_median", "ekf_ate_rmse_m"):
        assert again.figures[k] == pytest.approx(check.figures[k], rel=1e-6)


def test_outputs_and_g2o_export(small_runs, tmp_path):
    res, check = small_runs["consistent"]
    paths = write_cross_check(check, tmp_path)
    f = json.loads(paths["json"].read_text())
    for k in ("ekf_ate_rmse_m", "smoother_ate_rmse_m", "final_pose_mahalanobis",
              "landmark_mahalanobis_median", "landmark_mahalanobis_p95", "solve_s",
              "final_pose_outside_99"):
        assert k in f, k
    assert paths["png"].stat().st_size > 10_000
    t, poses = read_tum(paths["tum"])
    np.testing.assert_allclose(poses, check.smoother_poses, atol=1e-6)
    g = read_g2o(paths["g2o"])
    pb = check.problem
    assert len(g.poses) == len(pb.poses) and len(g.edges) == len(pb.odometry)
    assert len(g.points) == len(pb.landmarks) and len(g.priors) == 1
    assert len(g.landmark_edges) == len(pb.measurements) - f["g2o_measurements_left_out"]
    assert f["g2o_measurements_left_out"] == 0
    # the exported graph is the same problem to first order: optimizing it from the
    # smoother's solution barely moves the final pose (in units of its marginal)
    fg, values = to_gtsam(g)
    sol = gtsam.LevenbergMarquardtOptimizer(fg, values).optimize()
    last = max(g.poses)
    p = sol.atPose2(last)
    d = geo.pose_difference(np.array([p.x(), p.y(), p.theta()]), check.smoother_poses[-1])
    assert np.sqrt(d @ np.linalg.solve(check.final_cov, d)) < 0.2


def test_delayed_bearing_only_run_cross_checks():
    """Delayed mapping: features initialized from several past poses (trajectory states)
    and bearing-only measurements (custom factors) enter the graph at the right poses."""
    pytest.importorskip("cmlkernel.delayed")
    d = copy.deepcopy(SMALL)
    d["filter"]["initialization"] = "delayed"
    d["sensors"] = [{"type": "bearing_only", "max_range": 12.0, "fov_deg": 180, "rate_hz": 5,
                     "sigma_bearing_deg": 1.0}]
    res = simulate(scenario_from_mapping(d))
    rec = res.cml.record
    assert any(len(set(i.steps)) > 1 for s in rec.steps for i in s.inits)
    check = cross_check(rec, SmoothingConfig(isam2=False))
    f = check.figures
    assert all(mf.measurement.kind == MeasurementKind.BEARING
               for mf in check.problem.measurements)
    n_pairings = sum(len(s.pairings) for s in rec.steps)  # association + delayed batch
    n_init = sum(len(i.measurements) for s in rec.steps for i in s.inits)
    assert n_pairings > res.association.true_pairings
    assert f["measurement_factors"] == n_pairings + n_init
    assert f["smoother_ate_rmse_m"] <= f["ekf_ate_rmse_m"]
    assert f["ekf_agrees_with_smoother"] and f["noise_model_consistent"]


# ---- factors -------------------------------------------------------------------------------
def _values(pose: np.ndarray, x: np.ndarray) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(1, gtsam.Pose2(*pose))
    v.insert(2, np.asarray(x, dtype=float))
    return v


def _numeric_jacobian(factor: Any, values: gtsam.Values, dims: tuple[int, int],
                      eps: float = 1e-6) -> np.ndarray:
    """Central differences of the whitened error along GTSAM's own retraction."""
    cols = []
    for key, dim in zip((1, 2), dims, strict=False):
        for d in range(dim):
            out = []
            for sgn in (1.0, -1.0):
                delta = gtsam.VectorValues()
                for k2, dim2 in zip((1, 2), dims, strict=False):
                    v = np.zeros(dim2)
                    if k2 == key:
                        v[d] = sgn * eps
                    delta.insert(k2, v)
                out.append(factor.whitenedError(values.retract(delta)))
            cols.append((out[0] - out[1]) / (2 * eps))
    return np.column_stack(cols)


def _cases() -> list[tuple[str, Hashable, bool]]:
    """(feature type, measurement kind, mounted sensor) over every registered type but the
    test's own; the point type with a mounted sensor and its scalar kinds."""
    out = []
    for name, cls in sorted(feature_types().items()):
        if name == OffsetFeature.name:
            continue
        for kind in sorted(cls.measurement_kinds, key=str):
            out.append((name, kind, name == "point"))
    return out


@pytest.mark.parametrize("name,kind,mounted", _cases())
def test_custom_factor_jacobians_match_finite_differences(name, kind, mounted):
    ft = get_feature_type(name)
    rng = np.random.default_rng(11)
    sensor = np.array([0.3, -0.1, 0.4]) if mounted else np.zeros(3)
    checked = 0
    for _ in range(20):
        pose = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi)])
        x = ft.sample(rng)
        pred = ft.predict(pose, x, kind, sensor if mounted else None)
        z = np.asarray(pred.z, dtype=float)
        if not np.all(np.isfinite(z)) or not np.all(np.isfinite(pred.H_pose)):
            continue
        m = z.size
        A = rng.normal(size=(m, m))
        R = 0.01 * (A @ A.T + m * np.eye(m))
        meas = Measurement(kind, z + 0.01 * rng.standard_normal(m), R, sensor=sensor)
        factor = custom_measurement_factor(ft, meas, 1, 2)
        values = _values(pose, x)
        # the error is h - z with the type's angle wrapping
        np.testing.assert_allclose(factor.unwhitenedError(values),
                                   -ft.innovation(meas.z, z, kind), atol=1e-12)
        Aw, _ = factor.linearize(values).jacobian()
        num = _numeric_jacobian(factor, values, (3, ft.dim))
        if np.max(np.abs(num)) > 1e6:  # next to a singularity of the model
            continue
        np.testing.assert_allclose(Aw, num, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(num).max()))
        checked += 1
    assert checked >= 10


def test_custom_factor_equals_gtsam_bearing_range_factor():
    ft = get_feature_type("point")
    rng = np.random.default_rng(4)
    for _ in range(10):
        pose = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi)])
        x = ft.sample(rng)
        z = ft.predict(pose, x, MeasurementKind.RANGE_BEARING).z + rng.normal(0, 0.05, 2)
        R = np.array([[0.04, 0.003], [0.003, 0.001]])
        meas = Measurement(MeasurementKind.RANGE_BEARING, z, R)
        native = measurement_factor(ft, meas, 1, 2)
        custom = custom_measurement_factor(ft, meas, 1, 2)
        assert isinstance(native, gtsam.BearingRangeFactor2D)
        v = _values(pose, x)
        assert custom.error(v) == pytest.approx(native.error(v), rel=1e-9)
        # the same whitened linear system (rows reordered: GTSAM's is bearing first)
        An, bn = native.linearize(v).jacobian()
        Ac, bc = custom.linearize(v).jacobian()
        np.testing.assert_allclose(An.T @ An, Ac.T @ Ac, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(An.T @ bn, Ac.T @ bc, rtol=1e-8, atol=1e-8)


def test_tangent_mapping_of_pose_covariance():
    """A body-frame tangent covariance maps to world coordinates as a retraction would."""
    rng = np.random.default_rng(0)
    pose = gtsam.Pose2(1.0, -2.0, 2.2)
    S = np.diag([0.01, 0.04, 0.002])
    samples = rng.multivariate_normal(np.zeros(3), S, 40000)
    world = np.array([[q.x(), q.y(), q.theta()] for q in (pose.retract(d) for d in samples)])
    T = tangent_to_world(pose.theta())
    np.testing.assert_allclose(np.cov(world.T), T @ S @ T.T, rtol=0.05, atol=2e-4)


# ---- regularization and bad input ----------------------------------------------------------
def test_regularization_of_rank_deficient_covariances():
    J = np.array([[0.1, 0.0], [0.005, 0.01], [0.0, 0.1]])
    C = J @ np.diag([0.0025, 0.0003]) @ J.T  # unicycle increment: rank 2
    reg, changed = regularize_covariance(C, 3, "c", 1e-10, 1e-9)
    assert changed
    w0, V0 = np.linalg.eigh(C)
    w, V = np.linalg.eigh(reg)
    assert w[0] == pytest.approx(1e-10, rel=1e-6)
    np.testing.assert_allclose(w[1:], w0[1:], rtol=1e-9)
    assert abs(V[:, 0] @ V0[:, 0]) == pytest.approx(1.0, abs=1e-9)
    same, changed = regularize_covariance(np.eye(3), 3, "c", 1e-10, 1e-9)
    assert not changed and np.array_equal(same, np.eye(3))
    zero, changed = regularize_covariance(np.zeros((3, 3)), 3, "c", 1e-10, 1e-9)
    np.testing.assert_allclose(zero, 1e-10 * np.eye(3))
    with pytest.raises(CovarianceError, match="not positive semi-definite"):
        regularize_covariance(np.diag([1.0, -0.1, 1.0]), 3, "step 4: odometry", 1e-10, 1e-9)


@pytest.fixture
def toy_record() -> RunRecord:
    cml, _ = run_linear_toy(steps=12)
    return cml.record


def test_pairing_to_unknown_feature_names_the_step(toy_record):
    rec = copy.deepcopy(toy_record)
    s = rec.steps[5]
    s.pairings.append(RecordedPairing(copy.deepcopy(s.pairings[0].measurement), 999))
    with pytest.raises(DataFormatError, match=r"rec\.jsonl: step 6: pairing \d+ \(feature 999\)"
                                              r": the feature is unknown"):
        build_problem(rec, source="rec.jsonl")


def test_pairing_before_initialization_is_refused(toy_record):
    rec = copy.deepcopy(toy_record)
    init_step, late = next((s.step, i.feature_id) for s in rec.steps for i in s.inits
                           if s.step >= 2)
    target = next(s for s in rec.steps if s.step == init_step - 1)
    target.pairings.append(RecordedPairing(copy.deepcopy(rec.steps[0].pairings[0].measurement)
                                           if rec.steps[0].pairings else
                                           copy.deepcopy(rec.steps[0].inits[0].measurements[0]),
                                           late))
    with pytest.raises(DataFormatError, match=rf"step {target.step}: pairing \d+ \(feature "
                                              rf"{late}\): the feature is unknown"):
        build_problem(rec)


def test_non_positive_definite_covariances_name_the_step(toy_record):
    rec = copy.deepcopy(toy_record)
    m = rec.steps[3].pairings[0].measurement
    rec.steps[3].pairings[0].measurement = RecordedMeasurement(m.kind, m.z, [[0.1, 0.2],
                                                                            [0.2, 0.1]],
                                                               m.sensor, m.label)
    with pytest.raises(CovarianceError, match=r"step 4: pairing 0 .*not positive definite"):
        build_problem(rec)
    rec = copy.deepcopy(toy_record)
    rec.steps[2].delta_cov = [[0.01, 0, 0], [0, -0.01, 0], [0, 0, 0.01]]
    with pytest.raises(CovarianceError, match=r"step 3: odometry covariance is not positive"):
        build_problem(rec)
    rec = copy.deepcopy(toy_record)
    rec.initial_cov = [[1.0, 0, 0], [0, 1.0, 2.0], [0, 0, 1.0]]
    with pytest.raises(CovarianceError, match=r"initial covariance is not symmetric"):
        build_problem(rec)


def test_other_bad_records(toy_record):
    rec = copy.deepcopy(toy_record)
    rec.steps[4].step = 2
    with pytest.raises(DataFormatError, match=r"step 2: step numbers must increase"):
        build_problem(rec)
    rec = copy.deepcopy(toy_record)
    rec.steps[0].inits[0].ftype = "no_such_type"
    with pytest.raises(UnknownFeatureTypeError, match=r"step 1: initialization of feature"):
        build_problem(rec)
    rec = copy.deepcopy(toy_record)
    rec.steps[5].pairings[0].pose_id = 77
    with pytest.raises(DataFormatError, match=r"step 6: .*trajectory pose 77 has no step"):
        build_problem(rec)
    rec = copy.deepcopy(toy_record)
    rec.steps[3].inits.append(copy.deepcopy(rec.steps[0].inits[0]))
    with pytest.raises(DataFormatError, match=r"step 4: .*already initialized at step 1"):
        build_problem(rec)


# ---- command line --------------------------------------------------------------------------
def test_cli_simulate_with_smoothing_check_and_cross_check(tmp_path, capsys):
    sc = tmp_path / "small.yaml"
    sc.write_text(yaml.safe_dump(SMALL))
    out = tmp_path / "out"
    assert main(["simulate", str(sc), "--out", str(out), "--no-plot", "--smoothing-check"]) == 0
    s = json.loads((out / "summary.json").read_text())
    sm = json.loads((out / "smoothing.json").read_text())
    assert s["smoothing"]["consistent"] is True
    assert s["smoothing"]["final_pose_mahalanobis"] == sm["final_pose_mahalanobis"]
    assert (out / "smoothing.g2o").is_file() and (out / "smoothing_trajectory.tum").is_file()
    assert "final_pose_mahalanobis" in capsys.readouterr().out
    # the saved record cross-checks again later, with a pose per step
    again = tmp_path / "again"
    assert main(["cross-check", str(out / "record.jsonl"), "--out", str(again),
                 "--every-step", "--no-isam2", "--no-plot", "--strict"]) == 0
    sm2 = json.loads((again / "smoothing.json").read_text())
    assert sm2["pose_selection"] == "every_step" and "isam2_s" not in sm2
    assert sm2["ekf_ate_rmse_m"] > 0 and not (again / "smoothing.png").exists()
    # a broken record: one line on stderr naming the step, exit code 2
    lines = (out / "record.jsonl").read_text().splitlines()
    step = json.loads(lines[20])
    step["pairings"].append({"measurement": {"kind": "range_bearing", "z": [1.0, 0.0],
                                             "R": [[0.01, 0.0], [0.0, 0.01]],
                                             "sensor": [0, 0, 0]}, "feature_id": 4242})
    lines[20] = json.dumps(step)
    bad = tmp_path / "bad.jsonl"
    bad.write_text("\n".join(lines) + "\n")
    capsys.readouterr()
    assert main(["cross-check", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert f"step {step['step']}: pairing" in err and "feature 4242" in err
    assert main(["cross-check", str(tmp_path / "missing.jsonl")]) == 2
