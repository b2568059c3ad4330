"""Delayed mapping end to end: a range-only robot on a loop maps every landmark, with an
ATE within twice that of a range-bearing robot on the same world, trajectory and odometry
noise, a consistent robot estimate, a bounded window and no growth of memory with time."""

from __future__ import annotations

import json
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

import features  # noqa: F401
from cmlkernel.cli import main
from cmlkernel.consistency import chi2_bound
from sensors.sim.run import simulate
from sensors.sim.scenario import load_scenario, scenario_from_mapping

REPO = Path(__file__).resolve().parents[1]
SEEDS = range(10)
WINDOW = 40


def _landmarks(seed: int, n: int = 30, rmin: float = 3.0, rmax: float = 17.0) -> list:
    """``n`` landmarks uniform over an annulus around the loop's centre (every one within
    the sensor's reach of some part of the loop)."""
    rng = np.random.default_rng(1000 + seed)
    r = np.sqrt(rng.uniform(rmin**2, rmax**2, n))
    a = rng.uniform(-np.pi, np.pi, n)
    return np.column_stack([r * np.cos(a), r * np.sin(a)]).round(3).tolist()


def _scenario(kind: str, seed: int, loops: float = 1.05, **delayed):  # noqa
    sensor = {"type": kind, "max_range": 12.0, "fov_deg": 360, "rate_hz": 5,
              "sigma_range": 0.05}
    if kind == "range_bearing":
        sensor["sigma_bearing_deg"] = 1.0
    init = "immediate" if kind == "range_bearing" else "delayed"
    return scenario_from_mapping({
        "name": f"{kind}_loop", "seed": seed, "world": {"landmarks": _landmarks(seed)},
        "trajectory": {"circle": {"radius": 10.0}, "speed": 1.5, "loops": loops, "dt": 0.1},
        "robot": {"sigma_v": 0.05, "sigma_omega_deg": 1.0},
        "sensors": [sensor],
        "filter": {"association": "known", "initialization": init,
                   "delayed": {"window": WINDOW, **delayed}},
    })


@pytest.fixture(scope="module")
def runs():
    """Range-only (delayed) and range-bearing (immediate) runs of every seed, with the
    number of trajectory states after every step of the range-only runs."""
    out = []
    t0 = time.perf_counter()
    with threadpool_limits(1):
        for seed in SEEDS:
            states: list[int] = []
            ro = simulate(_scenario("range_only", seed), record=False,
                          on_step=lambda k, cml, rep, tr, s=states: s.append(
                              len(cml.state.poses())))
            rb = simulate(_scenario("range_bearing", seed), record=False, keep_cml=False)
            out.append((ro, rb, states))
    return out, time.perf_counter() - t0


def test_range_only_loop_maps_every_landmark(runs):
    results, _ = runs
    for ro, _, _ in results:
        s = ro.summary()
        assert s["n_features_true"] == 30
        assert s["n_features_mapped"] == 30 and s["n_features_mapped_true"] == 30
        assert s["features_initialized_delayed"] == 30
        assert s["association"]["false_pairings"] == 0
        # the batch updates' pairings are scored too: all of them, all true
        a = s["association"]
        assert a["batch_true_pairings"] == s["batch_updated_measurements"] > 30
        assert a["batch_false_pairings"] == 0
    for _, rb, _ in results:  # immediate initialization makes no batch pairings
        a = rb.summary()["association"]
        assert a["batch_true_pairings"] == a["batch_false_pairings"] == 0


def test_range_only_ate_within_twice_the_range_bearing_run(runs):
    results, _ = runs
    ro = np.array([r.summary()["ate_rmse_m"] for r, _, _ in results])
    rb = np.array([b.summary()["ate_rmse_m"] for _, b, _ in results])
    assert np.all(np.isfinite(ro)) and np.all(ro < 0.5)
    assert ro.mean() < 2.0 * rb.mean(), (ro.round(3), rb.round(3))


def test_range_only_robot_nees_inside_the_95_percent_bound(runs):
    results, _ = runs
    nees = np.concatenate([r.robot_nees[1:] for r, _, _ in results])
    nees = nees[np.isfinite(nees)]
    assert nees.size > 3000
    assert np.mean(nees <= chi2_bound(3, 0.95)) >= 0.85
    lm = np.concatenate([r.landmark_nees() for r, _, _ in results])
    assert np.mean(lm <= chi2_bound(2, 0.95)) >= 0.8  # the map is consistent too


def test_trajectory_states_never_exceed_the_window_and_are_released(runs):
    results, _ = runs
    for ro, rb, states in results:
        assert max(states) <= WINDOW
        assert WINDOW >= ro.summary()["trajectory_states_max"] >= max(states) > 0
        assert states[-1] == 0  # every landmark mapped: nothing left buffered
        s = rb.summary()  # immediate initialization reports the keys too
        assert s["trajectory_states_max"] == 0 and s["features_initialized_delayed"] == 0


def test_memory_does_not_grow_with_time():
    """Two loops: once the map is built the buffer and the trajectory states stay empty,
    the state does not grow, and traced allocations over the second loop stay flat."""
    sizes: list[tuple[int, int, int, int]] = []
    marks: dict[str, int] = {}

    def on_step(k, cml, rep, truth):
        init = cml.initializer
        sizes.append((len(init.buffer), len(init.trajectory_states), cml.state.n,
                      cml.state.capacity))
        if k == 700:
            tracemalloc.start()
        elif k == 800:
            marks["a"] = tracemalloc.get_traced_memory()[0]
        elif k == 1000:
            marks["b"] = tracemalloc.get_traced_memory()[0]
            tracemalloc.stop()

    with threadpool_limits(1):
        res = simulate(_scenario("range_only", 3, loops=2.4), record=False, on_step=on_step)
    assert len(sizes) > 1000
    half = len(sizes) // 2
    first, second = np.array(sizes[:half]), np.array(sizes[half:])
    assert np.all(second.max(axis=0) <= first.max(axis=0))
    assert np.all(second[:, :2] == 0) and np.all(second[:, 2] == 3 + 2 * 30)
    assert marks["b"] - marks["a"] < 64 * 1024, marks
    assert res.summary()["n_features_mapped"] == 30


@pytest.mark.parametrize("name", ["range_only_loop", "bearing_only_loop"])
def test_cml_simulate_runs_the_shipped_delayed_scenarios(tmp_path, name):
    path = REPO / "benchmarks" / "scenarios" / f"{name}.yaml"
    sc = load_scenario(path)
    assert sc.filter.initialization.value == "delayed"
    out = tmp_path / name
    with threadpool_limits(1):
        assert main(["simulate", str(path), "--out", str(out), "--no-plot"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["features_initialized_delayed"] == s["n_features_mapped"]
    assert s["n_features_mapped_true"] == s["n_features_true"] == 30
    assert 0 < s["trajectory_states_max"] <= sc.filter.delayed.window
    assert s["robot_nees_fraction_in_95"] >= 0.8
    assert s["landmark_nees_mean"] < 4.0
    assert s["association"]["false_pairings"] == 0
