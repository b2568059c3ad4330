"""The stress suite (cml bench --suite stress): families load, the fast subset runs, its
outputs hold what they claim, and the known-association and ideal runs meet their bounds."""

import json
from pathlib import Path

import numpy as np
import pytest

import features  # noqa: F401  - registers the feature types
from cmlkernel.cli import main
from cmlkernel.montecarlo import RunOutcome, SweepResult, Task
from sensors.sim.stress import family_scores, load_families, observed_landmarks
from sensors.sim.trajectory import generate

SHIPPED = Path(__file__).resolve().parents[1] / "benchmarks" / "scenarios" / "stress"

PAIRS = """\
name: tiny_pairs
seed: 5
world:
  landmarks: {clusters: {count: 8, size: [2, 3], spacing: [0.5, 0.8], offset: [2.5, 4.0]}}
trajectory: {rectangle: {size: [16.0, 16.0], start: 0.5}, speed: 2.0, loops: 1.2, dt: 0.2,
             switch_distance: 1.5}
robot: {sigma_v: 0.05, sigma_omega_deg: 3.0}
sensors:
  - {type: range_bearing, max_range: 10.0, fov_deg: 180, rate_hz: 2.5, sigma_range: 0.08,
     sigma_bearing_deg: 1.0, clutter: 0}
filter: {linearization: standard, association: jcbb,
         association_options: {gate_probability: 0.999}}
"""

CIRCLE = """\
name: tiny_circle
seed: 6
world:
  landmarks: {clusters: {count: 8, size: [1, 1], offset: [1.0, 3.0], separation: 2.0}}
trajectory: {circle: {radius: 4.0}, speed: 0.3, loops: 1, dt: 1.0}
robot: {sigma_v: 0.01, sigma_omega_deg: 1.0}
sensors:
  - {type: range_bearing, max_range: 5.0, fov_deg: 360, rate_hz: 1.0, sigma_range: 0.05,
     sigma_bearing_deg: 2.0, clutter: 0}
filter: {linearization: standard, association: known}
"""


def test_the_shipped_families_cover_the_suite():
    fams = {f.name: f for f in load_families(SHIPPED)}
    for name in ("close_pairs", "random_200", "random_1000", "random_2000",
                 "range_only_delayed", "bearing_only_delayed", "heading_error_loops",
                 "slow_circle_dt01", "slow_circle_dt05", "slow_circle_dt1", "clutter_2",
                 "clutter_5"):
        assert name in fams
    assert fams["slow_circle_dt1"].scenario.trajectory.dt == 1.0
    assert fams["clutter_5"].scenario.sensors[0].clutter == 5
    # the family variant, the known-association reference and the ideal EKF
    assert fams["close_pairs"].variants() == {"family": "standard+jcbb",
                                              "known": "standard+known",
                                              "ideal": "ideal+known"}


def test_observed_landmarks_counts_what_a_sensor_had_in_view():
    fam = next(f for f in load_families(SHIPPED, ["close_pairs"]))
    sc = fam.scenario
    from sensors.sim.world import World

    traj = generate(sc.trajectory)
    world = World.build(sc.world, np.random.default_rng(0), path=traj.poses[:, :2])
    n = world.landmarks.shape[0]
    assert observed_landmarks(world, traj, sc, traj.steps) == n  # all near the path
    assert observed_landmarks(world, traj, sc, 1) < n / 3  # the first scan sees a few


def _outcome(variant, index, seed, ate, share, false=0, duplicate=0, batch_false=0):
    values = {"robot_nees": np.full(5, 3.0), "ate_rmse_m": np.array(ate),
              "robot_nees_share": np.array(share), "features_mapped": np.array(20),
              "features_mapped_true": np.array(19), "features_spurious": np.array(1),
              "features_duplicate": np.array(duplicate), "landmarks_observed": np.array(20),
              "association": np.array([100.0 - false, float(false), 10.0 - batch_false,
                                       float(batch_false)]),
              "association_names": np.array(["true_pairings", "false_pairings",
                                             "batch_true_pairings", "batch_false_pairings"])}
    return RunOutcome(Task(variant, index, seed), values)


def test_scores_flag_each_divergence_with_its_seed():
    fam = next(f for f in load_families(SHIPPED, ["close_pairs"]))
    outs = [_outcome("standard+jcbb", 0, 11, 0.2, 0.9), _outcome("standard+known", 0, 11, 0.1, 0.9),
            _outcome("ideal+known", 0, 11, 0.1, 0.95),
            _outcome("standard+jcbb", 1, 12, 1.6, 0.9, false=5, duplicate=2, batch_false=3),
            _outcome("standard+known", 1, 12, 0.2, 0.3), _outcome("ideal+known", 1, 12, 0.1, 0.9)]
    res = SweepResult([o.task for o in outs], outs, len(outs), 0, 1.0, "test")
    s = family_scores(fam, res)
    assert s["false_pairings"] == 5 and s["pairings"] == 200
    assert s["false_pairing_rate"] == pytest.approx(0.025)
    assert s["runs_with_false_pairings"] == 1 and s["runs_with_duplicates"] == 1
    assert s["batch_false_pairings"] == 3 and s["batch_pairings"] == 20
    assert s["mapped_ratio_median"] == pytest.approx(1.0)
    assert s["ate_ratio_median"] == pytest.approx((2.0 + 8.0) / 2)
    assert s["runs_ate_within_1.2x"] == 0.0
    div = {(d["role"], d["seed"]) for d in s["divergences"]}
    assert div == {("family", 12), ("known", 12)}  # ATE 1.6 m; NEES share 0.3
    rep = next(d["reproduce"] for d in s["divergences"] if d["role"] == "known")
    assert "--seed 12" in rep and "association: known" in rep


def test_fast_subset_runs_from_the_cli(tmp_path, capsys):
    fams = tmp_path / "families"
    fams.mkdir()
    (fams / "tiny_pairs.yaml").write_text(PAIRS)
    (fams / "tiny_circle.yaml").write_text(CIRCLE)
    out = tmp_path / "out"
    rc = main(["bench", "--suite", "stress", "--seeds", "3", "--workers", "1",
               "--scenarios", str(fams), "--out", str(out), "--no-progress"])
    assert rc == 0
    data = json.loads((out / "stress.json").read_text())
    assert data["seeds"] == 3
    rows = {r["family"]: r for r in data["families"]}
    assert set(rows) == {"tiny_pairs", "tiny_circle"}
    for name, r in rows.items():
        assert (out / f"{name}.png").stat().st_size > 10_000
        assert len(r["per_seed"]) == 3 and r["failed"] == 0
        # the known-association and ideal runs meet their bounds: no divergence, a
        # consistent robot on most steps, every pairing true
        assert not [d for d in r["divergences"] if d["role"] != "family"]
        for role in ("known", "ideal"):
            assert r[role]["runs"] == 3
            assert r[role]["ate_mean_m"] < 0.5
            assert 1.0 < r[role]["anees_mean"] < 6.0
        for p in r["per_seed"]:
            assert p["landmarks_observed"] > 0
            assert 0.5 <= p["mapped_ratio"] <= 1.5
    circle = rows["tiny_circle"]
    assert circle["variant"] == "standard+known"
    assert circle["false_pairings"] == 0
    assert all(p["ate_ratio"] == pytest.approx(1.0) for p in circle["per_seed"])
    pairs = rows["tiny_pairs"]
    assert pairs["pairings"] > 100
    md = (out / "stress.md").read_text()
    assert "| tiny_pairs |" in md and "cml bench --suite stress --seeds 3" in md
    assert "![tiny_circle](tiny_circle.png)" in md
    # a rerun resumes from the stored runs
    rc = main(["bench", "--suite", "stress", "--seeds", "3", "--workers", "1",
               "--scenarios", str(fams), "--out", str(out), "--no-progress"])
    assert rc == 0


@pytest.mark.parametrize(("argv", "needle"), [
    (["--suite", "stress", "--seeds", "0"], "--seeds"),
    (["--suite", "stress", "--families", "nope"], "nope"),
    (["--suite", "stress", "--runs", "3"], "--runs"),
    (["--seeds", "3"], "--seeds"),
])
def test_bad_suite_arguments_exit_2(argv, needle, capsys, tmp_path):
    rc = main(["bench", *argv, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and needle in err[0]


def test_a_bad_family_stops_the_suite_before_any_run(tmp_path, capsys):
    fams = tmp_path / "families"
    fams.mkdir()
    (fams / "a_good.yaml").write_text(CIRCLE)
    (fams / "b_bad.yaml").write_text(CIRCLE.replace("count: 8, size", "count: 8, sizes"))
    out = tmp_path / "out"
    rc = main(["bench", "--suite", "stress", "--seeds", "1", "--scenarios", str(fams),
               "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and "b_bad.yaml" in err[0] and "world.landmarks.clusters.sizes" in err[0]
    assert not out.exists()
