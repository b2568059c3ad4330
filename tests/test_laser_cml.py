"""Laser CML end to end: the simulated corridor loop mapped with line features and JCBB,
the scenario's laser sensor entry, quasi-static world changes, and ``cml simulate``."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from cmlkernel.consistency import chi2_bound
from cmlkernel.errors import ConfigError
from cmlkernel.types import MeasurementKind
from sensors.sim.laser_sensor import LaserSensorConfig, line_map_summary, true_line
from sensors.sim.run import simulate
from sensors.sim.scenario import load_scenario, scenario_from_mapping
from sensors.sim.world import WALL_LABEL_BASE, World


def _scenario(name: str):
    ref = resources.files("sensors.sim") / "scenarios" / name
    with resources.as_file(ref) as path:
        return load_scenario(path)


def test_corridor_loop_urg_jcbb_maps_every_wall_once():
    sc = _scenario("corridor_urg.yaml")
    assert sc.filter.association == "jcbb"
    res = simulate(sc, record=False)
    s = res.summary()
    lines = line_map_summary(res)
    walls = set(range(WALL_LABEL_BASE, WALL_LABEL_BASE + 8))
    labels = [f.label for f in res.features if f.ftype == "line"]
    assert sorted(labels) == sorted(walls)  # every wall, once, nothing else
    assert lines["n_line_features"] == 8 and lines["n_line_duplicates"] == 0
    assert s["ate_rmse_m"] < 0.2
    assert s["association"]["false_pairings"] == 0
    # mapped lines agree with the true walls (independently computed truth)
    for f in res.features:
        tru = true_line(res.world, f.label)
        err = np.array([f.x[0] - tru[0], np.angle(np.exp(1j * (f.x[1] - tru[1])))])
        assert err @ np.linalg.solve(f.cov, err) < 13.8  # 2 dof, 99.9 %
    assert lines["line_endpoint_error_mean_m"] < 0.3


def test_laser_sensor_entry_validation():
    base = {"trajectory": {"waypoints": [[0, 0], [5, 0]]}, "world": {"walls": []}}
    sc = scenario_from_mapping({**base, "sensors": [{"type": "laser", "model": "custom",
                                                     "fov_deg": 90, "resolution_deg": 1,
                                                     "max_range": 12, "sigma_range": 0.02}]})
    m = sc.sensors[0].scanner()
    assert m.n_beams == 91 and m.max_range == 12 and m.noise.sigma == 0.02
    with pytest.raises(ConfigError) as ei:
        scenario_from_mapping({**base, "sensors": [{"type": "laser", "model": "velodyne"}]})
    assert "sensors[0]" in str(ei.value) and "model" in str(ei.value)
    with pytest.raises(ConfigError) as ei:
        scenario_from_mapping({**base, "sensors": [{"type": "laser", "model": "custom",
                                                    "resolution_deg": -1}]})
    assert "resolution_deg" in str(ei.value)
    with pytest.raises(ConfigError):
        LaserSensorConfig(model="sick_lms", resolution_deg=0.3)


def test_world_changes_reach_the_laser():
    sc = scenario_from_mapping({
        "trajectory": {"waypoints": [[0, 0], [5, 0]]},
        "world": {"walls": [[[7, -3], [7, 3]]],
                  "polygons": [{"id": "box1", "points": [[3, -1], [4, -1], [4, 1], [3, 1]]}],
                  "changes": [{"step": 5, "id": "box1", "action": "remove"},
                              {"step": 9, "action": "add",
                               "polygon": {"id": "chair", "points": [[5, -1], [6, -1],
                                                                     [6, 1], [5, 1]]}}]},
        "sensors": [{"type": "laser", "model": "sick_lms", "trees": False}],
    })
    world = World.build(sc.world, np.random.default_rng(0))
    sensor = sc.sensors[0].make(world)
    rng = np.random.default_rng(1)
    pose = np.zeros(3)

    def front_rho(step):
        ms = sensor.observe(pose, 0.1 * step, rng, step=step)
        ahead = [m for m in ms if m.kind is MeasurementKind.LINE and abs(m.z[1]) < 0.1]
        return min(m.z[0] for m in ahead)

    assert front_rho(0) == pytest.approx(3.0, abs=0.05)  # the box face
    assert front_rho(6) == pytest.approx(7.0, abs=0.1)  # box removed: the wall
    assert front_rho(9) == pytest.approx(5.0, abs=0.05)  # the chair added


def test_cml_simulate_ladar_corridor(tmp_path: Path):
    ref = resources.files("sensors.sim") / "scenarios" / "corridor_ladar.yaml"
    with resources.as_file(ref) as path:
        text = Path(path).read_text()
    scen = tmp_path / "corridor.yaml"
    # the first straight and the turn are enough here
    scen.write_text(text.replace("  loops: 1\n", "  loops: 1\n  max_steps: 500\n"))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "cmlkernel.cli", "simulate", str(scen),
                           "--out", str(out), "--no-plot"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_line_features"] >= 4
    assert summary["n_line_duplicates"] == 0
    assert summary["ate_rmse_m"] < 0.2
    assert np.isfinite(summary["line_endpoint_error_mean_m"])


def _chain(points):
    return [[list(a), list(b)] for a, b in zip(points[:-1], points[1:], strict=False)]


def _moulding_corridor(seed: int):
    """A 12 m corridor with door recesses (1 m x 0.3 m) and pilasters (0.3 x 0.1 m) on
    both sides, driven once there and back with a SICK LMS (0.5 deg, 8 m mode), JCBB."""
    left = [(2, 1.2), (5, 1.2), (5, 1.5), (6, 1.5), (6, 1.2), (9, 1.2), (9, 1.1), (9.3, 1.1),
            (9.3, 1.2), (14, 1.2)]
    right = [(2, -1.2), (4, -1.2), (4, -1.1), (4.3, -1.1), (4.3, -1.2), (8, -1.2), (8, -1.5),
             (9, -1.5), (9, -1.2), (14, -1.2)]
    walls = _chain(left) + _chain(right) + [[[2, -1.2], [2, 1.2]], [[14, -1.2], [14, 1.2]]]
    return scenario_from_mapping({
        "name": "moulding_corridor", "seed": seed, "world": {"walls": walls},
        "trajectory": {"waypoints": [[3.5, 0.3], [12.5, 0.3], [12.5, -0.3], [3.5, -0.3]],
                       "speed": 0.5, "loops": 1, "dt": 0.1, "turn_gain": 2.0,
                       "max_turn_deg": 60.0, "switch_distance": 1.0},
        "robot": {"sigma_v": 0.05, "sigma_omega_deg": 1.0},
        "sensors": [{"type": "laser", "model": "sick_lms", "resolution_deg": 0.5,
                     "range_mode": "8m", "rate_hz": 10}],
        "filter": {"linearization": "standard", "association": "jcbb"},
    })


def test_moulding_corridor_is_consistent():
    """Short faces seen end-on next to corners (jambs, pilasters) and collinear walls
    interrupted by recesses: the robot NEES stays in its 95 % bound on >= 90 % of the
    steps of three seeds, every wall is mapped at most once, and nothing is paired with
    a wall it does not lie on. (One run's NEES is strongly correlated over time -- the
    heading error of the first steps, which fixes the map's orientation, lasts the whole
    run -- so the steps of the three runs are pooled.)"""
    inside, nees = [], []
    for seed in (1, 2, 3):
        res = simulate(_moulding_corridor(seed), record=False)
        s = res.summary()
        lines = line_map_summary(res)
        assert lines["n_line_duplicates"] == 0, seed
        assert s["ate_rmse_m"] < 0.1, seed
        # collinear walls (one line, several wall pieces) may share a feature; a segment
        # paired with a feature of another line (a pilaster face 10 cm in front of the
        # wall) is a false pairing
        assoc = s["association"]
        assert assoc["false_pairings"] <= 0.002 * assoc["true_pairings"], (seed, assoc)
        k = np.isfinite(res.robot_nees)
        inside.append(res.robot_nees[k] <= chi2_bound(3, 0.95))
        nees.append(res.robot_nees[k])
    assert np.mean(np.concatenate(inside)) >= 0.9
    assert np.mean(np.concatenate(nees)) < 6.0  # 3 for a consistent filter
