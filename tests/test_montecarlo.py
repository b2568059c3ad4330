"""Monte Carlo runner: bounds, seeds, executor independence (inline, process pool, Dask),
resumption after an interruption, failed runs, and the ideal EKF's consistency."""

from __future__ import annotations

import _thread
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from cmlkernel.cli import main
from cmlkernel.consistency import anees_bounds
from cmlkernel.errors import ConfigError
from cmlkernel.montecarlo import (
    ResultStore,
    SweepConfig,
    SweepInterrupted,
    Task,
    anees_bounds_for_counts,
    derive_seeds,
    make_tasks,
    run_sweep,
    sweep_statistics,
    variant_statistics,
)
from sensors.sim.nees_command import run_scenario_sweep
from sensors.sim.scenario import scenario_from_mapping


def _small_loop(steps: int | None = None, seed: int = 5):
    """A 4 m circle (100 steps, one loop) among 12 landmarks, sensor every step."""
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    rad = np.where(np.arange(12) % 2 == 0, 2.5, 5.5)
    lm = np.column_stack([rad * np.cos(ang), rad * np.sin(ang)]).round(2).tolist()
    return scenario_from_mapping({
        "name": "small_loop", "seed": seed, "world": {"landmarks": lm},
        "trajectory": {"circle": {"radius": 4.0}, "speed": 0.5, "loops": 1, "dt": 0.5,
                       "max_steps": steps},
        "robot": {"sigma_v": 0.02, "sigma_omega_deg": 3.0},
        "sensors": [{"type": "range_bearing", "max_range": 4.0, "rate_hz": 2.0,
                     "sigma_range": 0.05, "sigma_bearing_deg": 1.0}],
        "filter": {"linearization": "standard", "association": "known"},
    })


# ---- bounds and seeds --------------------------------------------------------------------
@pytest.mark.parametrize("runs,dof", [(1, 2), (20, 3), (50, 2), (50, 3), (100, 3), (500, 1)])
def test_anees_bounds_are_chi_square_quantiles(runs, dof):
    lo, hi = anees_bounds_for_counts([runs, 0], dof, 0.95)
    assert chi2.cdf(lo[0] * runs, runs * dof) == pytest.approx(0.025, abs=1e-9)
    assert chi2.cdf(hi[0] * runs, runs * dof) == pytest.approx(0.975, abs=1e-9)
    assert (lo[0], hi[0]) == pytest.approx(anees_bounds(runs, dof))
    assert np.isnan(lo[1]) and np.isnan(hi[1])  # no runs at that step: no bound


def test_statistics_of_synthetic_chi_square_runs():
    """Runs whose NEES really is chi-square: ANEES equals the plain mean over runs, about
    95% of steps fall inside the bounds, and a 2x optimistic copy is flagged above."""
    rng = np.random.default_rng(3)
    R, K = 40, 400
    nees3 = chi2.rvs(3, size=(R, K), random_state=rng)
    nees3[:, 0] = np.nan
    runs = [{"robot_nees": n, "nis": np.zeros((0, 3))} for n in nees3]
    s = variant_statistics(runs)
    np.testing.assert_allclose(s["anees_robot"][1:], nees3[:, 1:].mean(axis=0))
    lo, hi = anees_bounds(R, 3)
    expected = np.mean((nees3[:, 1:].mean(0) >= lo) & (nees3[:, 1:].mean(0) <= hi))
    assert s["summary"]["robot_inside"] == pytest.approx(expected)
    assert 0.9 <= s["summary"]["robot_inside"] <= 0.99
    bad = variant_statistics([{"robot_nees": 2 * n, "nis": np.zeros((0, 3))} for n in nees3])
    assert bad["summary"]["robot_above"] > 0.95


def test_nis_statistics_pool_degrees_of_freedom():
    rng = np.random.default_rng(4)
    runs = []
    for _ in range(30):
        dof = rng.integers(2, 7, size=50) * 2  # 1..3 landmarks of 2 dof per update
        runs.append({"robot_nees": np.full(51, 3.0),
                     "nis": np.column_stack([np.arange(1, 51), chi2.rvs(dof, random_state=rng),
                                             dof])})
    s = variant_statistics(runs)
    U = np.concatenate([r["nis"] for r in runs])
    k = 7
    at = U[U[:, 0] == k]
    assert s["anis"][k] == pytest.approx(at[:, 1].sum() / at[:, 2].sum())
    D = at[:, 2].sum()
    assert s["lo_nis"][k] == pytest.approx(chi2.ppf(0.025, D) / D)
    assert s["summary"]["nis_per_dof"] == pytest.approx(U[:, 1].sum() / U[:, 2].sum())
    assert s["summary"]["nis_inside"] > 0.85


def test_seeds_are_stable_and_shared_by_variants():
    a = derive_seeds(11, 5)
    assert derive_seeds(11, 8)[:5] == a  # extending a sweep keeps the first seeds
    assert len(set(a)) == 5 and a != derive_seeds(12, 5)
    tasks = make_tasks(["ideal", "fej"], 3, 11)
    assert [(t.variant, t.index) for t in tasks[:3]] == [("ideal", 0), ("fej", 0), ("ideal", 1)]
    assert tasks[0].seed == tasks[1].seed == a[0]
    with pytest.raises(ConfigError):
        make_tasks(["bad/name"], 2, 0)
    with pytest.raises(ConfigError):
        make_tasks(["fej", "fej"], 2, 0)


# ---- executors give identical numbers ------------------------------------------------------
def _assert_same_statistics(a, b):
    assert a.keys() == b.keys()
    for v in a:
        for k, val in a[v].items():
            if isinstance(val, np.ndarray):
                np.testing.assert_array_equal(val, b[v][k], err_msg=f"{v}.{k}")
        assert json.dumps(a[v]["summary"], sort_keys=True) == \
            json.dumps(b[v]["summary"], sort_keys=True)


def _drop_timing(stats):
    # wall-clock and memory figures differ between executions; the estimates must not
    for s in stats.values():
        for k in ("step_ms_median", "step_ms_p95", "peak_rss_mb_max"):
            s["summary"].pop(k, None)
    return stats


def test_inline_pool_and_dask_sweeps_are_identical(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    sc = _small_loop(steps=50)
    variants = ["standard", "fej"]
    results = {}
    results["inline"] = run_scenario_sweep(sc, variants, 3, tmp_path / "inline",
                                           SweepConfig(workers=1, progress=False))
    results["pool"] = run_scenario_sweep(sc, variants, 3, tmp_path / "pool",
                                         SweepConfig(workers=2, progress=False))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        results["dask"] = run_scenario_sweep(
            sc, variants, 3, tmp_path / "dask",
            SweepConfig(scheduler=cluster.scheduler_address, progress=False))
    assert results["pool"].executor.startswith("processes")
    assert results["dask"].executor.startswith("dask")
    stats = {k: _drop_timing(sweep_statistics(r)) for k, r in results.items()}
    assert all(r.computed == 6 and not r.failures() for r in results.values())
    _assert_same_statistics(stats["inline"], stats["pool"])
    _assert_same_statistics(stats["inline"], stats["dask"])
    # the variants of one run index saw the same noise: the same truth and measurements,
    # so their first step (before the linearizations can differ) is identical
    st = results["inline"].successes("standard")[0].values
    fj = results["inline"].successes("fej")[0].values
    assert st["nis"][0, 1] == pytest.approx(fj["nis"][0, 1], rel=1e-9)


# ---- resumption and failures ----------------------------------------------------------------
class SlowSquare:
    """A cheap, deterministic run function that takes ``delay`` seconds and records the
    tasks it computed in ``log_dir`` (one empty file per call)."""

    def __init__(self, log_dir: Path, delay: float = 0.0, fail_index: int | None = None):
        self.log_dir = Path(log_dir)
        self.delay = delay
        self.fail_index = fail_index

    def __call__(self, task: Task) -> dict:
        (self.log_dir / f"{task.variant}-{task.index}-{time.monotonic_ns()}").touch()
        time.sleep(self.delay)
        if task.index == self.fail_index:
            raise ValueError(f"deliberate failure of run {task.index}")
        rng = np.random.default_rng(task.seed)
        return {"robot_nees": np.concatenate([[np.nan], chi2.rvs(3, size=20, random_state=rng)]),
                "nis": np.zeros((0, 3))}


def _calls(log_dir: Path) -> list[tuple[str, int]]:
    return sorted((p.name.split("-")[0], int(p.name.split("-")[1])) for p in log_dir.iterdir())


def test_interrupted_pool_sweep_resumes_without_recomputing(tmp_path):
    log1, log2 = tmp_path / "log1", tmp_path / "log2"
    log1.mkdir()
    log2.mkdir()
    tasks = make_tasks(["a"], 10, 7)
    fp = {"what": "resume test"}
    store = ResultStore(tmp_path / "runs", fp)

    def interrupt_after_three() -> None:  # Ctrl-C once three runs are stored
        while len(list((tmp_path / "runs" / "a").glob("*.npz"))) < 3:
            time.sleep(0.02)
        _thread.interrupt_main()

    threading.Thread(target=interrupt_after_three, daemon=True).start()
    with pytest.raises(SweepInterrupted):
        run_sweep(SlowSquare(log1, delay=0.3), tasks, store, SweepConfig(workers=2,
                                                                          progress=False))
    kept = {int(p.stem.split("_")[1]) for p in (tmp_path / "runs" / "a").glob("run_*.npz")}
    assert 3 <= len(kept) < 10
    res = run_sweep(SlowSquare(log2), tasks, ResultStore(tmp_path / "runs", fp),
                    SweepConfig(workers=1, progress=False))
    assert res.reused == len(kept) and res.computed == 10 - len(kept)
    assert {i for _, i in _calls(log2)} == set(range(10)) - kept  # nothing finished redone
    straight = run_sweep(SlowSquare(log1), tasks, ResultStore(tmp_path / "fresh", fp),
                         SweepConfig(progress=False))
    for a, b in zip(res.outcomes, straight.outcomes, strict=True):
        np.testing.assert_array_equal(a.values["robot_nees"], b.values["robot_nees"])
    # a damaged run file is recomputed, the others are not
    ResultStore(tmp_path / "runs", fp).path(tasks[4]).write_bytes(b"not a zip file")
    again = run_sweep(SlowSquare(log2), tasks, ResultStore(tmp_path / "runs", fp),
                      SweepConfig(progress=False))
    assert again.computed == 1 and again.reused == 9
    np.testing.assert_array_equal(again.outcomes[4].values["robot_nees"],
                                  straight.outcomes[4].values["robot_nees"])
    with pytest.raises(ConfigError):  # another sweep's folder is refused
        ResultStore(tmp_path / "runs", {"what": "something else"})


def test_failed_run_is_recorded_and_the_sweep_continues(tmp_path):
    log = tmp_path / "log"
    log.mkdir()
    tasks = make_tasks(["a", "b"], 4, 3)
    store = ResultStore(tmp_path / "runs")
    res = run_sweep(SlowSquare(log, fail_index=2), tasks, store, SweepConfig(progress=False))
    failed = res.failures()
    assert [(o.task.variant, o.task.index) for o in failed] == [("a", 2), ("b", 2)]
    assert "deliberate failure" in failed[0].error and failed[0].task.seed == tasks[4].seed
    info = json.loads(store.error_path(failed[0].task).read_text())
    assert info["seed"] == tasks[4].seed and "ValueError" in info["traceback"]
    stats = sweep_statistics(res)
    assert stats["a"]["summary"]["runs"] == 3 and stats["a"]["summary"]["failed"] == 1
    assert stats["a"]["failures"][0]["seed"] == tasks[4].seed
    n = len(_calls(log))
    again = run_sweep(SlowSquare(log), tasks, store, SweepConfig(progress=False))
    assert again.computed == 0 and len(again.failures()) == 2 and len(_calls(log)) == n
    retried = run_sweep(SlowSquare(log), tasks, store,
                        SweepConfig(progress=False, retry_failed=True))
    assert retried.computed == 2 and not retried.failures()


def test_per_step_landmark_and_position_nees_match_direct_computation():
    """The run function's landmark NEES at the last step equals the mean of the final
    map's NEES computed by Cholesky solves, and the position NEES that of the 2x2 block."""
    from cmlkernel.consistency import nees
    from sensors.sim.nees_command import LandmarkNees, position_nees
    from sensors.sim.run import simulate

    sc = _small_loop(steps=40)
    hook = LandmarkNees(40)
    res = simulate(sc, record=False, keep_cml=False, on_step=hook)
    direct = res.landmark_nees()
    assert hook.count[-1] == direct.size > 3
    assert hook.mean[-1] == pytest.approx(direct.mean(), rel=1e-9)
    err = res.estimate - res.trajectory.poses[:41]
    q = position_nees(err, res.covariance)
    assert np.isnan(q[0])  # the anchored start has no position uncertainty
    for k in (5, 20, 40):
        assert q[k] == pytest.approx(nees(err[k, :2], res.covariance[k, :2, :2]), rel=1e-9)


# ---- the science: the ideal EKF is consistent ----------------------------------------------
def test_ideal_ekf_sweep_is_inside_the_bounds(tmp_path):
    res = run_scenario_sweep(_small_loop(), ["ideal"], 20, tmp_path,
                             SweepConfig(workers=1, progress=False))
    s = sweep_statistics(res)["ideal"]["summary"]
    assert s["runs"] == 20 and s["failed"] == 0
    assert s["robot_inside"] >= 0.90
    assert s["position_inside"] >= 0.85
    assert s["landmark_inside"] >= 0.85
    assert s["nis_inside"] >= 0.85


# ---- the command line -----------------------------------------------------------------------
def test_cml_nees_writes_the_report_and_resumes(tmp_path, capsys):
    from cmlkernel.config import save_yaml

    scenario = tmp_path / "loop.yaml"
    save_yaml(_small_loop(), scenario)
    out = tmp_path / "out"
    argv = ["nees", str(scenario), "--runs", "2", "--variants", "ideal,standard+nn",
            "--max-steps", "30", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    data = json.loads((out / "nees.json").read_text())
    assert set(data["variants"]) == {"ideal", "standard+nn"}
    ideal = data["variants"]["ideal"]
    assert len(ideal["per_step"]["anees_robot"]) == 31 and ideal["summary"]["runs"] == 2
    report = (out / "report.md").read_text()
    assert "![ANEES over time](nees.png)" in report and "| standard+nn |" in report
    assert (out / "nees.png").stat().st_size > 1000 and (out / "errors.png").exists()
    assert main(argv) == 0
    assert "0 runs computed, 4 reused" in capsys.readouterr().out
    # bad input stops before any run starts
    bad = tmp_path / "bad.yaml"
    bad.write_text(scenario.read_text().replace("sigma_range: 0.05", "sigma_range: -1"))
    assert main(["nees", str(bad), "--out", str(tmp_path / "bad_out")]) == 2
    assert not (tmp_path / "bad_out" / "runs").exists()
    assert main(["nees", str(scenario), "--variants", "ideal,sideways"]) == 2
    err = capsys.readouterr().err
    assert "sigma_range" in err and "sideways" in err


@pytest.mark.parametrize("lin", ["ideal", "standard"])
def test_ideal_ekf_initializes_features_with_jacobians_at_the_truth(lin):
    """A new point from one range-bearing measurement: its covariance and cross-covariance
    with the robot follow G P G^T + G_z R G_z^T with the inverse model's Jacobians taken by
    finite differences at the true robot pose (ideal) or at the estimate (standard); the
    mean always comes from the estimate."""
    from cmlkernel.geometry import wrap_angle
    from cmlkernel.pipeline import Cml, FilterConfig, StepTruth
    from cmlkernel.types import Measurement, MeasurementKind
    from tests.helpers import numeric_jacobian

    est = np.array([1.0, 2.0, 0.3])
    truth = np.array([1.2, 1.9, 0.45])  # far enough that the two Jacobians differ
    P0 = np.diag([0.04, 0.09, 0.01])
    cml = Cml(FilterConfig(linearization=lin), est, P0, record=False)
    z = np.array([4.0, 0.7])
    R = np.diag([0.01, 0.001])
    m = Measurement(MeasurementKind.RANGE_BEARING, z, R, label=0)
    cml.step(None, [m], StepTruth(truth, truth, lambda e: None))
    (f,) = cml.state.features()

    def inverse(pose, zz):
        return pose[:2] + zz[0] * np.array([np.cos(pose[2] + zz[1]), np.sin(pose[2] + zz[1])])

    at = truth if lin == "ideal" else est
    Gr = numeric_jacobian(lambda p: inverse(p, z), at)
    Gz = numeric_jacobian(lambda zz: inverse(at, zz), z)
    P = cml.state.cov
    sl = f.slice
    np.testing.assert_allclose(cml.state.mean[sl], inverse(est, z), atol=1e-12)
    np.testing.assert_allclose(P[sl, :3], Gr @ P0, atol=1e-8)
    np.testing.assert_allclose(P[sl, sl], Gr @ P0 @ Gr.T + Gz @ R @ Gz.T, atol=1e-8)
    assert wrap_angle(truth[2] - est[2]) != 0
