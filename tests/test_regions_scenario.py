"""The quasi-static laboratory of paper 000, section 4, simulated: every change of the
world between the two passes is detected, no region is deleted while its obstacle is
still there and in sight, finer clustering parameters give more regions (Figs. 18-19),
``cml regions`` writes its outputs, and region features localize the robot in CML."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import yaml

from cmlkernel.cli import main
from cmlkernel.config import save_yaml
from cmlkernel.errors import ConfigError
from sensors.regionmap import ChangeKind, RegionMapConfig
from sensors.regions_config import RegionsConfig
from sensors.regions_eval import DeletionAudit, change_detection
from sensors.regions_run import RegionMode, run_regions
from sensors.sim.run import simulate
from sensors.sim.scenario import load_scenario, scenario_from_mapping
from tests.conftest import REPO

SCENARIOS = REPO / "benchmarks" / "scenarios"
LAB = SCENARIOS / "lab_quasi_static.yaml"
FAST = SCENARIOS / "lab_quasi_static_fast.yaml"


@pytest.fixture(scope="module")
def lab_run():
    sc = load_scenario(LAB)
    audit = DeletionAudit()
    return sc, run_regions(sc, RegionMode.MAP, on_scan=audit), audit


def _check_changes(run):
    checks = change_detection(run.map, run.world_changes, run.world, run.initial_segments)
    assert {c.change.id for c in checks} == {"C5", "C6", "box5", "door"}
    for c in checks:
        assert c.detected, (c.change, c.detail)
    return checks


def test_every_change_of_the_second_pass_is_detected(lab_run):
    sc, run, _ = lab_run
    _check_changes(run)
    (change_step,) = {s for s, _ in run.world_changes}
    # nothing of the changed objects existed before the change: what covers them now was
    # created or changed in the second pass
    moved = [r for r in run.map.changes if r.step >= change_step
             and r.kind in (ChangeKind.CREATED, ChangeKind.MOVED, ChangeKind.RESIZED)]
    assert moved
    # the door closes the gap of the top wall: a region lies on the doorway
    door = run.world["door"].segments[:, 0].mean(axis=0)
    on_door = [g for g in run.map.regions() if abs(g.mean[1] - door[1]) < 0.1
               and abs(g.mean[0] - door[0]) < 0.5 + np.sqrt(3) * g.lam[0]]
    assert on_door


def test_no_static_region_is_deleted_while_in_view_and_visible(lab_run):
    _, run, audit = lab_run
    assert audit.false == []
    # deletions do happen (the moved box's old place), and are rare
    plain = [r for r in run.map.changes if r.kind is ChangeKind.DELETED and r.merged_into is None]
    assert 1 <= len(plain) == audit.deletions <= 5


def test_smaller_d_th_and_n_l_give_more_regions():
    """Figs. 18-19: the first pass (at twice the speed) mapped with small, the paper's and
    large D_th / n_l."""
    sc = load_scenario(FAST)
    change_step = min(c.step for c in sc.world.changes)
    counts = {}
    for d_th, n_l in ((0.10, 2), (0.20, 5), (0.35, 10)):
        s = dataclasses.replace(sc, regions=dataclasses.replace(sc.regions, d_th=d_th, n_l=n_l),
                                trajectory=dataclasses.replace(sc.trajectory,
                                                               max_steps=change_step - 1))
        counts[d_th] = len(run_regions(s).map)
    assert counts[0.10] > counts[0.20] > counts[0.35] > 0


def test_region_map_shapes_are_finite_and_ordered(lab_run):
    _, run, _ = lab_run
    for g in run.map.regions():
        assert np.all(np.isfinite(g.mean)) and np.all(np.isfinite(g.lam))
        assert g.lam[0] >= g.lam[1] >= 0 and -np.pi / 2 <= g.theta < np.pi / 2


def test_twice_the_speed_through_the_command_line(tmp_path, capsys):
    """``cml regions`` on the lab run at twice the speed: the same changes are detected,
    no region is deleted while present and visible, and the outputs are complete."""
    assert load_scenario(FAST).trajectory.speed == pytest.approx(
        2 * load_scenario(LAB).trajectory.speed)
    out = tmp_path / "fast"
    assert main(["regions", str(FAST), "--out", str(out)]) == 0
    assert "NOT detected" not in capsys.readouterr().out
    changes = json.loads((out / "changes.json").read_text())
    kinds = {c["kind"] for c in changes}
    assert {"created", "updated", "deleted"} <= kinds <= {"created", "updated", "moved",
                                                          "resized", "deleted"}
    for c in changes:
        assert set(c) >= {"step", "kind", "region_id", "position"} and len(c["position"]) == 2
        assert ("from" in c) == (c["kind"] == "moved")
    regions = json.loads((out / "regions.json").read_text())
    assert regions and all(r["geometry"]["type"] in ("circle", "segment") for r in regions)
    for r in regions:
        if r["geometry"]["type"] == "segment":
            (x0, y0), (x1, y1) = r["geometry"]["points"]
            assert np.hypot(x1 - x0, y1 - y0) == pytest.approx(r["lambda"][0])
            assert r["lambda"][0] >= 0.2
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_regions"] == len(regions)
    assert {c["id"] for c in summary["change_detection"]} == {"C5", "C6", "box5", "door"}
    assert all(c["detected"] for c in summary["change_detection"])
    assert summary["deletions_of_present_visible_regions"] == 0
    assert (out / "regions.png").stat().st_size > 10_000
    assert (out / "scenario.yaml").exists()


def test_bad_scenario_key_is_refused(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(LAB.read_text().replace("d_c: 6.0", "d_c: -1.0"))
    assert main(["regions", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "regions.d_c" in capsys.readouterr().err


def test_region_features_localize_the_robot_in_cml():
    """The first pass at twice the speed with region means as EKF landmarks: the estimate
    beats dead reckoning and the region map built along it still sees no false deletion."""
    sc = load_scenario(FAST)
    sc = dataclasses.replace(sc, trajectory=dataclasses.replace(sc.trajectory, max_steps=340),
                             robot=dataclasses.replace(sc.robot, sigma_omega_deg=3.0))
    audit = DeletionAudit()
    run = run_regions(sc, RegionMode.CML, on_scan=audit)
    s = run.summary()
    assert s["n_region_features"] > 5
    assert s["ate_rmse_m"] < 0.15
    assert s["ate_rmse_m"] < 0.6 * s["ate_rmse_odometry_m"]
    assert audit.false == []


def test_region_parameters_are_part_of_the_one_scenario_schema(tmp_path):
    """The ``regions`` key validates with the scenario (errors name its path), survives the
    resolved ``scenario.yaml`` and is optional."""
    data = yaml.safe_load(LAB.read_text())
    sc = scenario_from_mapping(data)
    assert isinstance(sc.regions, RegionsConfig) and isinstance(sc.regions, RegionMapConfig)
    assert sc.regions.noise.shape_fraction == 0.5 and sc.regions.mode is RegionMode.MAP
    for patch, key in (({"n_l": 0}, "regions.n_l"),
                       ({"landmarks": {"max_lambda1": 0.0}}, "regions.landmarks.max_lambda1"),
                       ({"gate": {"lambda_th": -1.0}}, "regions.gate.lambda_th"),
                       ({"mode": "slam"}, "regions.mode"), ({"laser": {}}, "regions.laser")):
        bad = {**data, "regions": {**data["regions"], **patch}}
        with pytest.raises(ConfigError) as e:
            scenario_from_mapping(bad)
        assert e.value.key == key
    save_yaml(sc, tmp_path / "resolved.yaml")
    assert load_scenario(tmp_path / "resolved.yaml").regions == sc.regions
    assert scenario_from_mapping({k: v for k, v in data.items() if k != "regions"}).regions \
        is None


def test_a_scenario_without_a_laser_is_refused(tmp_path, capsys):
    data = yaml.safe_load(LAB.read_text())
    data["sensors"] = [{"type": "range_bearing", "max_range": 8.0}]
    with pytest.raises(ConfigError) as e:
        run_regions(scenario_from_mapping(data))
    assert e.value.key == "sensors" and "laser" in e.value.message
    bad = tmp_path / "no_laser.yaml"
    bad.write_text(yaml.safe_dump(data))
    out = tmp_path / "o"
    assert main(["regions", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "no_laser.yaml" in err and "sensors" in err and "laser" in err
    assert not out.exists()


def test_the_lab_runs_in_the_line_simulator():
    """``cml simulate`` runs the lab too: the LADAR's segments become line features."""
    res = simulate(load_scenario(FAST), max_steps=60, record=False)
    s = res.summary()
    assert s["steps"] == 60 and res.features
    assert {f.ftype for f in res.features} == {"line"}
    assert s["ate_rmse_m"] < 0.1
