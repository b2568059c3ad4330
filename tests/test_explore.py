"""Explore and return: people in the laser simulator, the static-view rule, markers,
roadmap and homing on the estimate (``cml explore``)."""

from __future__ import annotations

import json
import shutil
import subprocess
from typing import Any

import numpy as np
import pytest

import features  # noqa: F401  (registers the feature types)
from cmlkernel.cli import main
from cmlkernel.pipeline import Cml, FilterConfig
from cmlkernel.transient import ConfirmingInitializer, TransientConfig
from cmlkernel.types import Measurement, MeasurementKind
from sensors.laser import scanner_from_mapping
from sensors.sim.explore import Roadmap, explore
from sensors.sim.geometry_world import GeometryWorld
from sensors.sim.people import PERSON_LABEL_BASE, People, PeopleConfig, is_person
from sensors.sim.raycast import LaserSimulator
from sensors.sim.scenario import scenario_from_mapping

ROOM_WALLS = [[[0, 0], [10, 0]], [[10, 0], [10, 8]], [[10, 8], [0, 8]], [[0, 8], [0, 0]],
              [[5, 0], [5, 0.6]]]
ROOM_PILLARS = [[3.0, 3.0, 0.3], [7.0, 3.0, 0.3], [3.0, 5.5, 0.3], [7.0, 5.5, 0.3]]


def room(seed: int = 1, people: dict[str, Any] | None = None,
         waypoints: list[list[float]] | None = None, loops: float = 0.8) -> Any:
    """A 10 m x 8 m room with four pillars; the exploration ends away from the start."""
    world: dict[str, Any] = {"walls": ROOM_WALLS, "pillars": ROOM_PILLARS}
    if people is not None:
        world["people"] = people
    return scenario_from_mapping({
        "name": "room", "seed": seed, "world": world,
        "trajectory": {"waypoints": waypoints or [[1.5, 1.5], [8.5, 1.5], [8.5, 4.25],
                                                  [1.5, 4.25], [1.5, 6.8]],
                       "loops": loops, "speed": 0.5, "dt": 0.1, "switch_distance": 0.4,
                       "max_turn_deg": 45.0},
        "robot": {"sigma_v": 0.01, "sigma_omega_deg": 0.5},
        "sensors": [{"type": "laser", "model": "sick_lms", "resolution_deg": 0.5,
                     "range_mode": "80m", "sigma_range": 0.01, "rate_hz": 5, "trees": True}],
        "filter": {"association": "jcbb", "initial_sigma_xy": 0.35, "linearization": "fej",
                   "transient": {"confirm_views": 4, "confirm_time_s": 1.0}},
        "explore": {"markers": {"spacing": 1.5},
                    "floor": {"mat_slip": 0.06, "tile_slip": 0.02, "seed": seed}},
    })


# ---- people ------------------------------------------------------------------------------

def test_people_walk_at_their_speed_inside_the_region() -> None:
    cfg = PeopleConfig(count=6, speed=(0.5, 1.5), radius=(0.2, 0.3), seed=4,
                       region=(1.0, 1.0, 9.0, 7.0))
    people = People(cfg, (0.0, 0.0, 10.0, 8.0))
    t = np.arange(0, 60, 0.1)
    track = np.array([people.circles(ti) for ti in t])  # (T, n, 3)
    assert track.shape == (t.size, 6, 3)
    assert np.all((track[..., 2] >= 0.2) & (track[..., 2] <= 0.3))
    assert np.all((track[..., 0] >= 1.0) & (track[..., 0] <= 9.0))
    assert np.all((track[..., 1] >= 1.0) & (track[..., 1] <= 7.0))
    step = np.hypot(*np.diff(track[..., :2], axis=0).transpose(2, 0, 1))
    speed = np.median(step, axis=0) / 0.1
    assert np.all((speed >= 0.5 - 1e-6) & (speed <= 1.5 + 1e-6))
    assert np.ptp(speed) > 0.1  # each walks at its own speed


def test_people_are_seen_and_occlude_the_laser() -> None:
    world = GeometryWorld.from_mapping(walls=[[[5, -5], [5, 5]]])
    scanner = scanner_from_mapping({"model": "sick_lms", "resolution_deg": 0.5,
                                    "range_mode": "80m"}, key="")
    sim = LaserSimulator(scanner)
    rng = np.random.default_rng(0)
    person = np.array([[2.0, 0.0, 0.25]])
    label = np.array([PERSON_LABEL_BASE])
    free = sim.simulate(world, np.zeros(3), 0.0, rng)
    hit = sim.simulate(world, np.zeros(3), 0.0, rng, person, label)
    ahead = np.abs(scanner.angles) < np.arcsin(0.25 / 2.0) * 0.9
    assert np.allclose(free.true_ranges[ahead], 5.0 / np.cos(scanner.angles[ahead]))
    # the disc's near side, not the wall behind it
    b = 2.0 * np.cos(scanner.angles[ahead])
    assert np.allclose(hit.true_ranges[ahead], b - np.sqrt(b * b - 4.0 + 0.25**2))
    assert np.all(hit.labels[ahead] == PERSON_LABEL_BASE)
    assert np.all(hit.labels[~ahead & (np.abs(scanner.angles) > 0.2)] != PERSON_LABEL_BASE)


def test_people_config_refuses_impossible_values() -> None:
    from cmlkernel.errors import ConfigError

    with pytest.raises(ConfigError, match="speed"):
        room(people={"count": 3, "speed": [1.5, 0.5]})
    with pytest.raises(ConfigError, match="count"):
        room(people={"count": -1})


# ---- the static-view rule ----------------------------------------------------------------

def _point(xy: np.ndarray, robot: np.ndarray, t: float, label: int) -> Measurement:
    d = xy - robot[:2]
    z = np.array([np.hypot(*d), np.arctan2(d[1], d[0]) - robot[2]])
    return Measurement(MeasurementKind.RANGE_BEARING, z, np.diag([0.01**2, 0.005**2]),
                       time=t, label=label)


def test_static_views_confirm_and_a_walker_is_refused() -> None:
    cml = Cml(FilterConfig(transient=TransientConfig(confirm_views=4, confirm_time_s=1.0)))
    init = cml.initializer
    assert isinstance(init, ConfirmingInitializer)
    pillar, walker = np.array([3.0, 1.0]), np.array([2.0, -2.0])
    for k in range(8):
        t = 0.2 * (k + 1)
        cml.time = t
        walker_now = walker + np.array([0.0, 1.0]) * t  # 1 m/s across the view
        ms = [_point(pillar, cml.state.robot, t, 1), _point(walker_now, cml.state.robot, t,
                                                            PERSON_LABEL_BASE)]
        new = cml.apply(init.decide(cml.view(), ms, [0, 1]))
        if k < 4:  # 4 views, but under 1 s apart
            assert new == []
    labels = [e.label for e in cml.state.features()]
    assert labels == [1]  # the pillar, once; never the walker
    assert init.refused_labels() == [PERSON_LABEL_BASE]
    assert init.summary()["transient_confirmed"] == 1


# ---- markers and roadmap -----------------------------------------------------------------

def test_markers_are_pose_states_that_move_with_the_map() -> None:
    cml = Cml(FilterConfig(initial_sigma_xy=0.35))
    rm = Roadmap(1.0)
    rm.visit(cml, np.zeros(3))
    eid = rm.markers[0]
    assert cml.state.entity(eid).kind.value == "pose"
    # an update of the robot position moves the marker through the cross-covariance
    P = cml.state.cov
    assert np.allclose(P[eid and cml.state.slice(eid), :3][:2, :2], P[:2, :2])
    for x in (0.5, 1.2, 2.4, 1.3, 0.2):
        cml.state.mean[0] = x
        rm.visit(cml, np.zeros(3))
    assert len(rm.markers) == 3  # at 0, 1.2 and 2.4
    assert rm.edges == {(0, 1), (1, 2)}
    assert rm.plan(cml, 2, 0) == [2, 1, 0]


# ---- homing ------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [1, 2])
def test_homing_without_people_returns_within_5cm_on_the_estimate(seed: int) -> None:
    from sensors.sim import explore as ex

    fed: list[np.ndarray] = []
    orig = ex.steer

    def spy(estimate: np.ndarray, *a: Any, **k: Any) -> Any:
        fed.append(np.array(estimate))
        return orig(estimate, *a, **k)

    ex.steer = spy
    try:
        res = explore(room(seed))
    finally:
        ex.steer = orig
    h = res.homing
    assert h["parked"]
    assert h["exploration_length_m"] > 15.0
    assert h["return_markers"] >= 3  # it went home over the roadmap, not from next door
    assert h["true_final_error_m"] < 0.05
    assert h["estimated_final_error_m"] < 0.011
    # the controller was fed the filter's estimate of each step, which is not the truth:
    # the filter's start is off by the initial uncertainty, and so would be a return to
    # the start's coordinates; the start marker moves with the map instead
    home = np.array([i for i, p in enumerate(res.phase) if p != "explore"][: len(fed)])
    assert len(fed) > 20
    assert np.allclose(np.array(fed), res.estimate[home - 1])
    assert np.min(np.hypot(*(res.estimate[home - 1, :2] - res.truth[home - 1, :2]).T)) > 0.01
    assert np.hypot(*(res.markers[0, :2] - res.truth[0, :2])) > 0.05


# ---- people are never mapped -------------------------------------------------------------

def test_people_walking_through_the_view_are_not_mapped() -> None:
    # six people crossing the room in lanes between the pillars, through the robot's view
    lanes = [2.0, 4.2, 5.0, 5.8, 8.0, 9.0]
    paths = [{"waypoints": [[x, 0.8], [x, 7.2]], "speed": 0.5 + 0.2 * i,
              "radius": 0.2 + 0.02 * i} for i, x in enumerate(lanes)]
    sc = room(4, people={"paths": paths, "count": 3, "seed": 5})
    res = explore(sc)
    assert res.summary["transient_refused"] > 5
    assert res.homing["people_refused"] > 5  # they were seen, as candidates
    assert not [f for f in res.features if is_person(f.label)]
    assert res.homing["people_mapped"] == 0
    assert any(f.ftype == "point" for f in res.features)  # the pillars are mapped
    assert res.homing["true_final_error_m"] < 0.05


# ---- the command -------------------------------------------------------------------------

def test_cml_explore_writes_homing_outputs(tmp_path: Any) -> None:
    import yaml

    from cmlkernel.config import to_mapping

    path = tmp_path / "room.yaml"
    short = room(1, waypoints=[[1.5, 1.5], [8.5, 1.5], [8.5, 4.25], [5.0, 4.25]], loops=0.7)
    path.write_text(yaml.safe_dump(to_mapping(short)))
    out = tmp_path / "out"
    assert main(["explore", str(path), "--out", str(out)]) == 0
    h = json.loads((out / "homing.json").read_text())
    for key in ("true_final_error_m", "estimated_final_error_m", "final_heading_error_deg",
                "path_length_m", "duration_s", "markers", "people_refused"):
        assert key in h
    assert h["true_final_error_m"] < 0.05
    assert (out / "homing.png").stat().st_size > 10_000
    s = json.loads((out / "summary.json").read_text())
    assert "transient_refused" in s and s["homing"] == h


def test_cml_explore_bad_scenario_is_one_line(tmp_path: Any, capsys: Any) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("trajectory: {waypoints: [[0, 0], [1, 0]]}\nsensors: [{type: laser}]\n"
                    "explore: {homing: {park_tolerance: 2.0}}\n")
    assert main(["explore", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "park_tolerance" in err[0]
    assert not (tmp_path / "o" / "homing.json").exists()


def test_rerun_option_without_rerun_says_what_to_install(monkeypatch: Any, tmp_path: Any,
                                                         capsys: Any) -> None:
    import builtins

    real = builtins.__import__

    def no_rerun(name: str, *a: Any, **k: Any) -> Any:
        if name == "rerun" or name.startswith("rerun."):
            raise ImportError(name)
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_rerun)
    path = tmp_path / "room.yaml"
    import yaml

    from cmlkernel.config import to_mapping

    path.write_text(yaml.safe_dump(to_mapping(room(1))))
    rc = main(["explore", str(path), "--out", str(tmp_path / "o"), "--rerun",
               str(tmp_path / "run.rrd")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install" in err[0] and "rerun" in err[0]


def test_rerun_recording_reads_back(tmp_path: Any) -> None:
    pytest.importorskip("rerun")
    from cmlkernel.liveview import open_live_view
    from sensors.sim.live import explore_hook

    rrd = tmp_path / "room.rrd"
    view = open_live_view("cml test", path=rrd)
    sc = room(1, waypoints=[[1.5, 1.5], [5.0, 1.5], [5.0, 3.0]], loops=0.6)
    explore(sc, on_step=explore_hook(view))
    view.close()
    assert rrd.exists() and not (tmp_path / ".room.rrd.part").exists()
    exe = shutil.which("rerun") or str(__import__("pathlib").Path(
        __import__("sys").executable).with_name("rerun"))
    env = {"RERUN_ANALYTICS": "0", "PATH": "/usr/bin:/bin"}
    ok = subprocess.run([exe, "rrd", "verify", str(rrd)], capture_output=True, text=True,
                        timeout=120, env=env)
    assert ok.returncode == 0, ok.stderr
    printed = subprocess.run([exe, "rrd", "print", str(rrd)], capture_output=True,
                             text=True, timeout=120, env=env).stdout
    for entity in ("/map/scan", "/map/features/lines", "/map/features/ellipses",
                   "/map/trajectory", "/map/markers", "/plots/robot_nees"):
        assert entity in printed
    # a failed run leaves no recording that looks complete
    failed = tmp_path / "failed.rrd"
    view = open_live_view("cml test", path=failed)
    view.log_step(1, 0.1, np.zeros(3), np.eye(3) * 0.01)
    view.close(complete=False)
    assert not failed.exists() and not list(tmp_path.glob(".failed.rrd*"))


def test_cml_simulate_rerun_recording(tmp_path: Any) -> None:
    pytest.importorskip("rerun")
    import yaml

    from cmlkernel.config import to_mapping

    sc = to_mapping(room(1, waypoints=[[1.5, 1.5], [5.0, 1.5], [5.0, 3.0]], loops=0.6))
    sc.pop("explore")
    path = tmp_path / "room.yaml"
    path.write_text(yaml.safe_dump(sc))
    rrd = tmp_path / "sim.rrd"
    assert main(["simulate", str(path), "--out", str(tmp_path / "o"), "--no-plot",
                 "--rerun", str(rrd)]) == 0
    assert rrd.stat().st_size > 10_000


def test_cml_run_rerun_recording_of_a_log(tmp_path: Any) -> None:
    pytest.importorskip("rerun")
    from pathlib import Path

    fix = Path(__file__).parent / "fixtures" / "logs" / "carmen" / "small.log"
    cfg = tmp_path / "c.yaml"
    cfg.write_text("frontend:\n  kind: clusters\n  max_cluster_size: 10.0\n  min_points: 1\n")
    rrd = tmp_path / "log.rrd"
    assert main(["run", "--dataset", "carmen", str(fix), "--config", str(cfg), "--out",
                 str(tmp_path / "o"), "--no-progress", "--no-plot", "--rerun", str(rrd)]) == 0
    assert rrd.stat().st_size > 1_000
    exe = str(Path(__import__("sys").executable).with_name("rerun"))
    printed = subprocess.run([exe, "rrd", "print", str(rrd)], capture_output=True, text=True,
                             timeout=120, env={"RERUN_ANALYTICS": "0", "PATH": "/usr/bin:/bin"})
    assert "/map/scan" in printed.stdout and "/map/trajectory" in printed.stdout
