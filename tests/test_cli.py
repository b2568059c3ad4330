"""The ``cml`` command: demo and simulate smoke tests, bad scenarios."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from cmlkernel.cli import main

SMALL = {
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

SUMMARY_KEYS = ["steps", "n_features_true", "n_features_mapped", "ate_rmse_m",
                "final_position_error_m", "heading_rmse_rad", "robot_nees_mean",
                "robot_nees_fraction_in_95", "landmark_nees_mean", "step_ms_median",
                "step_ms_p95"]


def test_demo_writes_outputs_with_sane_numbers(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out)]) == 0
    for name in ("summary.json", "map.png", "trajectory.tum", "scenario.yaml"):
        assert (out / name).stat().st_size > 0, name
    s = json.loads((out / "summary.json").read_text())
    for k in SUMMARY_KEYS:
        assert k in s, k
    assert s["n_features_true"] == 100
    assert 90 <= s["n_features_mapped"] <= 100
    assert s["ate_rmse_m"] < 1.0
    assert s["steps"] > 900
    assert s["robot_nees_fraction_in_95"] > 0.8
    assert s["association"]["false_pairings"] == 0
    assert "ate_rmse_m" in capsys.readouterr().out
    # the resolved scenario reproduces the run
    again = tmp_path / "again"
    assert main(["simulate", str(out / "scenario.yaml"), "--out", str(again), "--no-plot"]) == 0
    s2 = json.loads((again / "summary.json").read_text())
    assert s2["ate_rmse_m"] == pytest.approx(s["ate_rmse_m"], rel=1e-9)
    tum = (out / "trajectory.tum").read_text().splitlines()
    assert len(tum) == s["steps"] + 1 and len(tum[0].split()) == 8


def test_simulate_small_scenario(tmp_path):
    sc = tmp_path / "small.yaml"
    sc.write_text(yaml.safe_dump(SMALL))
    out = tmp_path / "out"
    assert main(["simulate", str(sc), "--out", str(out), "--no-plot"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["n_features_true"] == 6 and s["n_features_mapped"] == 6
    assert s["ate_rmse_m"] < 0.5
    assert s["landmark_nees_mean"] < 10


@pytest.mark.parametrize("patch,key,message", [
    ({"sensors": [{"type": "range_bearing", "sigma_range": -0.1}]}, "sensors[0].sigma_range",
     "must be > 0"),
    ({"trajectory": {"waypoints": [], "speed": 1.0}}, "trajectory.waypoints", "at least 2"),
    ({"wolrd": {}}, "wolrd", "unknown key"),
    ({"robot": {"sigma_v": "fast"}}, "robot.sigma_v", "expected a number"),
    ({"filter": {"linearization": "magic"}}, "filter.linearization", "must be one of"),
    ({"sensors": [{"type": "radar"}]}, "sensors[0].type", "unknown sensor type"),
])
def test_bad_scenario_fails_with_one_line_naming_the_key(tmp_path, capsys, patch, key, message):
    data = {**SMALL, **patch}
    sc = tmp_path / "bad.yaml"
    sc.write_text(yaml.safe_dump(data))
    out = tmp_path / "out"
    assert main(["simulate", str(sc), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert key in err and message in err and "bad.yaml" in err
    assert not (out / "summary.json").exists()


def test_cli_exit_code_and_no_traceback(tmp_path):
    sc = tmp_path / "broken.yaml"
    sc.write_text("seed: [1, 2\n")
    proc = subprocess.run([sys.executable, "-m", "cmlkernel.cli", "simulate", str(sc)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert "broken.yaml" in proc.stderr and "not valid YAML" in proc.stderr
    missing = subprocess.run([sys.executable, "-m", "cmlkernel.cli", "simulate",
                              str(tmp_path / "nope.yaml")], capture_output=True, text=True)
    assert missing.returncode == 2 and "nope.yaml" in missing.stderr


def test_shipped_scenarios_validate():
    from sensors.sim.scenario import load_scenario

    repo = Path(__file__).resolve().parents[1]
    files = sorted((repo / "benchmarks" / "scenarios").glob("*.yaml")) + sorted(
        (repo / "sensors" / "sim" / "scenarios").glob("*.yaml"))
    assert files
    for f in files:
        load_scenario(f)
