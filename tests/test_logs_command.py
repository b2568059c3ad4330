"""``cml run``: motion compounding, provisional features, configs, and short real runs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.cli import main
from cmlkernel.ekf import Ekf
from cmlkernel.outputs import read_tum
from cmlkernel.pipeline import Cml, FilterConfig
from cmlkernel.state import State
from cmlkernel.types import Measurement, MeasurementKind, Odometry, Velocity
from sensors.logs.command import (
    Dataset,
    MotionAccumulator,
    load_run_config,
)
from sensors.logs.provisional import ProvisionalConfig, ProvisionalInitializer

FIX = Path(__file__).parent / "fixtures" / "logs"


def test_compounded_motion_equals_successive_predictions():
    rng = np.random.default_rng(1)
    motions = [
        Odometry(
            delta=rng.normal(size=3) * [0.3, 0.05, 0.1],
            cov=np.diag(rng.uniform(1e-4, 1e-2, 3)),
            time=float(k),
        )
        for k in range(5)
    ]
    motions.append(Velocity(v=0.5, omega=0.2, dt=0.3, cov=np.diag([0.01, 0.02]), time=5.3))
    x0, P0 = np.array([1.0, -2.0, 0.4]), np.diag([0.1, 0.2, 0.05])
    a = Ekf(State(x0, P0))
    for m in motions:
        a.predict(m)
    acc = MotionAccumulator()
    for m in motions:
        acc.add(m)
    p, P = acc.predicted(x0, P0)
    b = Ekf(State(x0, P0))
    b.predict(acc.take())
    np.testing.assert_allclose(geo.pose_difference(a.state.robot, b.state.robot), 0, atol=1e-12)
    np.testing.assert_allclose(a.state.cov[:3, :3], b.state.cov[:3, :3], atol=1e-12)
    np.testing.assert_allclose(p, b.state.robot, atol=1e-12)
    np.testing.assert_allclose(P, b.state.cov[:3, :3], atol=1e-12)
    assert acc.take() is None


def _rb(r, b):
    return Measurement(MeasurementKind.RANGE_BEARING, np.array([r, b]), np.diag([0.01, 1e-4]))


def test_provisional_features_are_removed_unless_confirmed():
    init = ProvisionalInitializer(ProvisionalConfig(min_observations=1, window=1.0))
    cml = Cml(FilterConfig(association="nn"), initializer=init, record=False)
    cml.step(None, [_rb(5.0, 0.0), _rb(5.0, 1.0)], time_s=0.0)
    assert len(cml.state.features()) == 2
    cml.step(None, [_rb(5.0, 0.0)], time_s=0.5)  # confirms the first
    cml.step(None, [], time_s=2.0)  # the second is past its window
    feats = cml.state.features()
    assert len(feats) == 1 and init.removed == 1
    np.testing.assert_allclose(cml.state.x(feats[0].id), [5.0, 0.0], atol=1e-6)


@pytest.mark.parametrize("dataset", list(Dataset))
def test_default_configs_load(dataset):
    cfg = load_run_config(dataset)
    assert cfg.filter.association == "jcbb"


def test_config_override_errors_name_file_and_key(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("reader:\n  sigma_rnage: 0.3\n")
    code = main(
        [
            "run",
            "--dataset",
            "victoria-park",
            "--config",
            str(bad),
            "--out",
            str(tmp_path / "o"),
            "--data-dir",
            str(tmp_path),
        ]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "reader.sigma_rnage" in err


def test_missing_data_dir_is_a_clear_error(tmp_path, capsys):
    code = main(
        [
            "run",
            "--dataset",
            "utias",
            "--robot",
            "1",
            "--data-dir",
            str(tmp_path / "none"),
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert code == 2 and "data folder not found" in capsys.readouterr().err


def test_urg_fixture_runs_with_the_cluster_front_end(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("frontend:\n  kind: clusters\n  max_cluster_size: 10.0\n")
    out = tmp_path / "urg"
    assert (
        main(
            [
                "run",
                "--dataset",
                "urg",
                str(FIX / "urg" / "small.dat"),
                "--config",
                str(cfg),
                "--out",
                str(out),
                "--no-progress",
                "--no-plot",
            ]
        )
        == 0
    )
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 3 and s["n_features_mapped"] >= 1
    t, poses = read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(t, [1.0, 1.1, 1.2])


def test_utias_fixture_run_scores_association(tmp_path):
    out = tmp_path / "u"
    assert (
        main(
            [
                "run",
                "--dataset",
                "utias",
                "--robot",
                "1",
                "--data-dir",
                str(FIX / "utias"),
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    s = json.loads((out / "summary.json").read_text())
    assert s["reader"]["counts"]["other_robot"] == 2
    assert s["n_truth_poses"] == 2 and "ate_rmse_m" in s
    assert (out / "map.png").stat().st_size > 0


# ----------------------------------------------------------------------------- real data


def test_real_victoria_park_first_120_s(real_data, tmp_path):
    """A short Victoria Park segment end to end: JCBB, trees mapped, GPS error below dead
    reckoning's (about 2 m over these 120 s)."""
    if not (real_data / "victoria_park" / "inputs.dat").exists():
        pytest.skip("Victoria Park data not found")
    out = tmp_path / "vp"
    assert (
        main(
            [
                "run",
                "--dataset",
                "victoria-park",
                "--max-time",
                "120",
                "--out",
                str(out),
                "--data-dir",
                str(real_data),
                "--no-progress",
            ]
        )
        == 0
    )
    s = json.loads((out / "summary.json").read_text())
    for k in ("n_features_mapped", "realtime_factor", "ate_vs_gps_m", "ate_vs_gps_all_m"):
        assert k in s
    assert 40 < s["n_features_mapped"] < 200
    assert s["ate_vs_gps_m"] < 1.6
    assert s["log_duration_s"] == pytest.approx(120, abs=1)
    t, poses = read_tum(out / "trajectory.tum")
    assert t.size == s["steps"] and np.all(np.diff(t) >= 0)
    assert (out / "map.png").exists() and (out / "config.yaml").exists()


def test_carmen_fixture_run_compares_with_the_corrected_poses(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("frontend:\n  kind: clusters\n  max_cluster_size: 10.0\n  min_points: 1\n")
    out = tmp_path / "carmen"
    assert (
        main(
            [
                "run",
                "--dataset",
                "carmen",
                str(FIX / "carmen" / "small.log"),
                "--config",
                str(cfg),
                "--out",
                str(out),
                "--no-progress",
                "--no-plot",
            ]
        )
        == 0
    )
    s = json.loads((out / "summary.json").read_text())
    assert s["reader"]["counts"]["odometry_reset"] == 1
    # the run starts at the first corrected pose, so the first reference error is zero
    assert s["reference_n_truth_poses"] == 2 and "reference_ate_rmse_m" in s
    t, poses = read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(poses[0], [0.45, 0.02, 0.01], atol=1e-9)


def test_segments_front_end_adds_the_line_floor():
    from sensors.laser import Scan
    from sensors.logs.command import ScanFrontEnd, ScanFrontEndConfig, scan_measurements

    a = np.linspace(-1.2, 1.2, 200)
    r = 2.0 / np.cos(a)  # a wall 2 m ahead
    scan = Scan(0.0, a, r)
    base = scan_measurements(scan, ScanFrontEndConfig(kind=ScanFrontEnd.SEGMENTS))
    floored = scan_measurements(
        scan,
        ScanFrontEndConfig(kind=ScanFrontEnd.SEGMENTS, line_sigma_rho=0.03, line_sigma_theta=0.01),
    )
    assert len(base) == len(floored) == 1
    np.testing.assert_allclose(base[0].z, [2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(floored[0].R - base[0].R, np.diag([0.03**2, 0.01**2]))
