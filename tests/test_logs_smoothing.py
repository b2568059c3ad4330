"""``cml run --smoothing-check``: the GTSAM cross-check of a log run and the smoother's
trajectory scored against the log's reference at times that are not graph poses."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.cli import main
from cmlkernel.errors import ShapeError
from cmlkernel.metrics import align_rigid, ate_rmse
from cmlkernel.outputs import read_tum
from cmlkernel.smoothing import smoothed_at

FIX = Path(__file__).parent / "fixtures" / "logs"


def _fake_check(times, ekf, smoother):
    poses = [SimpleNamespace(time=float(t)) for t in times]
    return SimpleNamespace(problem=SimpleNamespace(poses=poses), ekf_poses=ekf,
                           smoother_poses=smoother)


def test_smoothed_at_carries_a_rigid_displacement_exactly():
    rng = np.random.default_rng(3)
    tk = np.array([0.0, 1.0, 2.5, 4.0])
    ekf = rng.normal(size=(4, 3)) * [3, 3, 1]
    T = np.array([0.7, -1.2, 0.3])
    check = _fake_check(tk, ekf, geo.compose(T, ekf))
    tq = np.array([-0.5, 0.0, 0.4, 1.0, 3.9, 7.0])  # before, at and between graph poses
    eq = rng.normal(size=(tq.size, 3)) * [3, 3, 1]
    np.testing.assert_allclose(geo.pose_difference(smoothed_at(check, tq, eq),
                                                   geo.compose(T, eq)), 0, atol=1e-12)


def test_smoothed_at_moves_on_from_the_last_graph_pose():
    tk = np.array([0.0, 1.0])
    ekf = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    smoother = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, np.pi / 2]])
    check = _fake_check(tk, ekf, smoother)
    # 0.5 s after the second graph pose the filter moved 1 m straight on: the smoother's
    # pose there faces +y, so the motion goes up
    out = smoothed_at(check, np.array([0.5, 1.5]), np.array([[0.5, 0, 0], [2.0, 0, 0]]))
    np.testing.assert_allclose(out, [[0.5, 0, 0], [1.0, 1.5, np.pi / 2]], atol=1e-12)
    # at a graph pose's own time the reference saw the estimate before that step's update
    # (here 0.3 m short of it): it is carried from the pose before
    pre = np.array([[0.7, 0.0, 0.0]])
    np.testing.assert_allclose(smoothed_at(check, np.array([1.0]), pre), pre, atol=1e-12)
    with pytest.raises(ShapeError):
        smoothed_at(check, np.array([0.5]), np.zeros((2, 3)))


def test_utias_fixture_with_smoothing_check(tmp_path):
    out = tmp_path / "u"
    code = main(["run", "--dataset", "utias", "--robot", "1", "--data-dir", str(FIX / "utias"),
                 "--out", str(out), "--no-progress", "--no-plot", "--smoothing-check"])
    assert code == 0
    s = json.loads((out / "summary.json").read_text())
    sm = s["smoothing"]
    for k in ("ate_rmse_m", "heading_rmse_deg", "motion_chi2_per_dof", "consistent"):
        assert k in sm
    assert not any("nees" in k for k in sm)  # the smoother's trajectory has no NEES here
    # the record holds the filter's final map: the smoother's map is compared with it and
    # scored against the surveyed landmarks like the filter's
    full = json.loads((out / "smoothing.json").read_text())
    assert full["landmarks_compared"] == s["n_features_mapped"] > 0
    assert np.isfinite(sm["landmark_mahalanobis_median"])
    assert np.isfinite(sm["landmark_error_median_m"]) and "landmark_error_median_m" in s
    for f in ("record.jsonl", "smoothing.json", "smoothing_trajectory.tum"):
        assert (out / f).stat().st_size > 0


def test_smoothing_check_refuses_parameter_states(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("reader:\n  steer_bias:\n    estimate: true\n")
    code = main(["run", "--dataset", "victoria-park", "--data-dir", str(FIX / "victoria_park"),
                 "--config", str(cfg), "--out", str(tmp_path / "o"), "--smoothing-check"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "reader.steer_bias.estimate" in err and "parameter states" in err
    assert not (tmp_path / "o" / "summary.json").exists()


def test_real_victoria_park_smoothed_ate_matches_the_smoothed_trajectory(real_data, tmp_path):
    """The smoother's ATE against GPS in ``summary.json`` (poses carried from the last graph
    pose by the filter's motion) against one computed independently from
    ``smoothing_trajectory.tum`` by interpolation to the fix times."""
    folder = real_data / "victoria_park"
    if not (folder / "inputs.dat").exists():
        pytest.skip("Victoria Park data not found")
    out = tmp_path / "vp"
    code = main(["run", "--dataset", "victoria-park", "--max-time", "90", "--data-dir",
                 str(real_data), "--out", str(out), "--no-progress", "--no-plot",
                 "--smoothing-check", "--no-isam2"])
    assert code == 0
    s = json.loads((out / "summary.json").read_text())
    sm = s["smoothing"]
    t, poses = read_tum(out / "smoothing_trajectory.tum")
    gps = np.loadtxt(folder / "gps.dat")
    speed = np.hypot(*np.diff(gps[:, 1:], axis=0).T) / np.maximum(np.diff(gps[:, 0]), 1e-9)
    keep = np.r_[True, speed <= 10.0] & (gps[:, 0] >= t[0]) & (gps[:, 0] <= t[-1])
    g = gps[keep]
    est = np.column_stack([np.interp(g[:, 0], t, poses[:, 0]), np.interp(g[:, 0], t, poses[:, 1])])
    _, al = align_rigid(est, g[:, 1:])
    assert sm["ate_vs_gps_m"] == pytest.approx(ate_rmse(al, g[:, 1:]), abs=0.02)
    # the filter's own figure is still the top-level one, and the two differ
    assert s["ate_vs_gps_m"] != sm["ate_vs_gps_m"]
    assert sm["motion_chi2_per_dof"] > 0


@pytest.mark.parametrize("command", [["demo"], ["run", "--dataset", "utias", "--robot", "1",
                                                "--data-dir", str(FIX / "utias")]])
def test_cross_check_options_need_the_check(tmp_path, capsys, command):
    code = main([*command, "--out", str(tmp_path / "o"), "--robust", "cauchy", "--no-isam2"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "--no-isam2, --robust need --smoothing-check" in err
    assert not (tmp_path / "o").exists()


def test_carmen_fixture_with_smoothing_check(tmp_path, capsys):
    """A line-map run: custom GTSAM factors of the line type; the smoother scored against
    the corrected poses like the filter (relative pose errors and the reference ATE), and
    the console shows the filter's and the smoother's ATE, not nan."""
    cfg = tmp_path / "c.yaml"
    cfg.write_text("frontend:\n  kind: clusters\n  max_cluster_size: 10.0\n  min_points: 1\n")
    out = tmp_path / "carmen"
    code = main(["run", "--dataset", "carmen", str(FIX / "carmen" / "small.log"), "--config",
                 str(cfg), "--out", str(out), "--no-progress", "--no-plot", "--smoothing-check",
                 "--no-isam2"])
    assert code == 0
    s = json.loads((out / "summary.json").read_text())
    sm = s["smoothing"]
    assert sm["reference_n_truth_poses"] == s["reference_n_truth_poses"] == 2
    assert np.isfinite(sm["reference_ate_rmse_m"])
    assert sm["smoother_ate_rmse_m"] == sm["reference_ate_rmse_m"]
    assert sm["ekf_ate_rmse_m"] == s["reference_ate_rmse_m"]
    console = capsys.readouterr().out
    shown = {ln.split()[0]: ln.split()[1] for ln in console.splitlines()
             if ln.strip().startswith(("ekf_ate_rmse_m", "smoother_ate_rmse_m"))}
    assert set(shown) == {"ekf_ate_rmse_m", "smoother_ate_rmse_m"}
    assert "nan" not in shown.values()
    assert not any("nees" in k for k in sm)
