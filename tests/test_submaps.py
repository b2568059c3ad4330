"""Local maps and Map Joining: the joined map against one EKF over the same data (a linear
Gaussian world), divide-and-conquer order against sequential, the joining Jacobians
against finite differences, the between-maps JCBB against the labels, configuration."""

from __future__ import annotations

from collections.abc import Hashable
from typing import ClassVar

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel import mapjoin
from cmlkernel.errors import ConfigError
from cmlkernel.feature import Initialization, get_feature_type, register_feature
from cmlkernel.mapjoin import join, shared_features, stack
from cmlkernel.pipeline import Cml, FilterConfig
from cmlkernel.state import ROBOT_ID, EntityKind, State
from cmlkernel.submaps import SubmapConfig, shared_candidates
from cmlkernel.types import Measurement, Odometry
from features.line import LineFeature
from features.point import PointFeature
from sensors.sim.scenario import scenario_from_mapping
from tests.test_ekf import OffsetFeature


@register_feature
class _LinearOffset(OffsetFeature):
    """A point measured as its offset from the sensor in the map's axes: linear while the
    heading is exactly known (zero), so the EKF is the exact Gaussian posterior."""

    name: ClassVar[str] = "test_submap_offset"
    measurement_kinds: ClassVar[frozenset[Hashable]] = frozenset({"submap_offset"})

    def invert(self, sensor_pose, measurement):
        G_s = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        return Initialization(sensor_pose[:2] + measurement.z, (G_s,), (np.eye(2),))

    def to_parent(self, pose, x):
        return geo.transform_point(pose, np.asarray(x, float).reshape(-1, 2), jacobians=True)


def _linear_run(seed: int, submaps: SubmapConfig | None, steps: int = 120,
                poses: list | None = None):
    """A robot driving along x (heading exactly 0) past a 4 m grid of landmarks, seen
    within 6 m as noisy offsets with labels; known association. ``poses``, if given,
    receives the robot's global pose and covariance after each step."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(-2.0, 70.0, 4.0), np.array([-4.0, 0.5, 4.0]))
    marks = np.column_stack([gx.ravel(), gy.ravel()]) + rng.normal(0, 0.3, (gx.size, 2))
    cfg = FilterConfig(association="known", submaps=submaps,
                       new_features={"submap_offset": "test_submap_offset"})
    cml = Cml(cfg, np.zeros(3), np.diag([0.01, 0.01, 0.0]))
    truth = np.zeros(3)
    R = np.diag([0.05**2, 0.08**2])
    Q = np.diag([0.02**2, 0.03**2, 0.0])
    for k in range(steps):
        step = np.array([0.5, 0.05 * np.sin(0.1 * k), 0.0])
        truth = truth + step
        odo = Odometry(step + rng.multivariate_normal(np.zeros(3), Q), Q, time=k)
        near = np.flatnonzero(np.hypot(*(marks - truth[:2]).T) < 6.0)
        meas = [Measurement("submap_offset", marks[i] - truth[:2]
                            + rng.multivariate_normal(np.zeros(2), R), R, label=int(i))
                for i in near]
        cml.step(odo, meas)
        if poses is not None:
            poses.append(cml.robot_pose())
    return cml


def _by_label(cml: Cml) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    return {f.label: (f.x, f.cov) for f in cml.map()}


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("joining", ["sequential", "divide_and_conquer"])
def test_joined_map_equals_one_ekf_on_a_linear_gaussian_world(seed, joining):
    full = _linear_run(seed, None)
    parts = _linear_run(seed, SubmapConfig(max_distance=7.0, joining=joining))
    stats = parts.submap_summary()
    assert stats["submaps"] >= 6
    assert stats["shared_features_fused"] > 20
    ref, got = _by_label(full), _by_label(parts)
    assert len(got) == len(parts.map())  # no feature twice
    assert set(got) == set(ref)
    for lab, (x, P) in ref.items():
        np.testing.assert_allclose(got[lab][0], x, atol=1e-6)
        np.testing.assert_allclose(got[lab][1], P, atol=1e-6)
    # the joint covariance too (cross-covariances between features and with the robot)
    order = sorted(ref)
    s_full, s_join = full.global_state(), parts.global_state()

    def joint(s: State):
        ids = [ROBOT_ID] + [next(e.id for e in s.features() if e.label == lab) for lab in order]
        return s.marginal(ids)

    xr, Pr = joint(s_full)
    xj, Pj = joint(s_join)
    np.testing.assert_allclose(xj, xr, atol=1e-6)
    np.testing.assert_allclose(Pj, Pr, atol=1e-6)
    # on line, the robot's global pose lacks only what the current map shares with the
    # finished ones: close to the full filter's, and no more certain
    pose, cov = parts.robot_pose()
    assert np.all(np.abs(pose - full.state.robot) < 5 * np.sqrt(np.diag(cov)) + 1e-9)
    assert np.all(np.linalg.eigvalsh(cov - full.state.cov[:3, :3]) > -1e-9)


@pytest.mark.parametrize("seed", [3, 4])
def test_divide_and_conquer_equals_sequential_to_round_off(seed):
    # 11 local maps: divide and conquer joins them as a tree, sequential as a chain
    seq = _linear_run(seed, SubmapConfig(max_distance=5.0, joining="sequential"), steps=110)
    dc = _linear_run(seed, SubmapConfig(max_distance=5.0, joining="divide_and_conquer"),
                     steps=110)
    assert seq.submap_summary()["submaps"] == dc.submap_summary()["submaps"] >= 10
    a, b = _by_label(seq), _by_label(dc)
    assert set(a) == set(b)
    for lab in a:
        np.testing.assert_allclose(b[lab][0], a[lab][0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(b[lab][1], a[lab][1], rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", [3, 5])
def test_divide_and_conquer_robot_on_line_equals_sequential(seed):
    # on line, divide and conquer holds several finished maps not yet joined with each
    # other; the robot's global estimate still takes every feature they share into account
    # (the marginal maps' join), so it is sequential joining's at every step
    seq: list = []
    dc: list = []
    _linear_run(seed, SubmapConfig(max_distance=5.0, joining="sequential"), 110, seq)
    cml = _linear_run(seed, SubmapConfig(max_distance=5.0, joining="divide_and_conquer"),
                      110, dc)
    assert cml.local_maps.stats.online_joins >= 5
    for (xs, Ps), (xd, Pd) in zip(seq, dc, strict=True):
        np.testing.assert_allclose(xd, xs, rtol=0, atol=1e-9)
        np.testing.assert_allclose(Pd, Ps, rtol=0, atol=1e-9)
    # the marginal maps keep every feature that another finished map shares
    maps = [f.state for f in cml.local_maps.finished]
    assert len(maps) >= 2
    keep = shared_candidates(maps, 0.999)
    for i, m in enumerate(maps):
        others = {e.label for j, o in enumerate(maps) if j != i for e in o.features()}
        shared = {e.id for e in m.features() if e.label in others}
        assert shared <= set(keep[i])
    assert sum(map(len, keep)) < sum(len(m.features()) for m in maps)


def _random_map(rng: np.random.Generator, k: int, ftype: str, label0: int) -> State:
    """A map: robot and ``k`` features of ``ftype`` with a random SPD joint covariance."""
    ft = get_feature_type(ftype)
    s = State(np.array([*rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi)]),
              np.diag([0.04, 0.05, 0.01]))
    for i in range(k):
        x = (np.array([rng.uniform(1, 6), rng.uniform(-np.pi, np.pi)]) if ftype == "line"
             else rng.uniform(-8, 8, 2))
        s.add(EntityKind.FEATURE, x, {ROBOT_ID: rng.normal(0, 0.5, (2, 3))},
              np.diag(rng.uniform(0.01, 0.05, 2)), ftype=ft.name, label=label0 + i,
              state_angles=ft.state_angles)
    return s


def _joined_mean(a: np.ndarray, b: np.ndarray, na: int, ftypes_b: list[str]) -> np.ndarray:
    """The joining function on stacked means, written out directly."""
    out = [geo.compose(a[:3], b[:3]), a[3:na]]
    for i, ft in enumerate(ftypes_b):
        xp, _, _ = get_feature_type(ft).to_parent(a[:3], b[3 + 2 * i : 5 + 2 * i])
        out.append(xp[0])
    return np.concatenate(out)


@pytest.mark.parametrize("ftype", ["point", "line"])
def test_joined_covariance_against_finite_difference_jacobians(ftype):
    rng = np.random.default_rng(5)
    a = _random_map(rng, 4, ftype, 0)
    b = _random_map(rng, 3, ftype, 100)
    joined, ids_a, ids_b = stack(a, b)
    assert len(ids_a) == 4 and len(ids_b) == 3
    na = a.n
    xa, xb = a.mean.copy(), b.mean.copy()
    f0 = _joined_mean(xa, xb, na, [ftype] * 3)
    np.testing.assert_allclose(joined.mean, f0, atol=1e-12)
    x = np.concatenate([xa, xb])
    J = np.zeros((f0.size, x.size))
    h = 1e-6
    for i in range(x.size):
        d = np.zeros(x.size)
        d[i] = h
        fp = _joined_mean(*np.split(x + d, [na]), na, [ftype] * 3)
        fm = _joined_mean(*np.split(x - d, [na]), na, [ftype] * 3)
        diff = fp - fm
        ang = joined.angle_indices
        diff[ang] = geo.wrap_angle(diff[ang])
        J[:, i] = diff / (2 * h)
    Pin = np.zeros((x.size, x.size))
    Pin[:na, :na] = a.cov
    Pin[na:, na:] = b.cov
    np.testing.assert_allclose(joined.cov, J @ Pin @ J.T, atol=1e-7)


def test_line_to_parent_flips_negative_rho():
    ft = LineFeature()
    pose = np.array([5.0, 0.0, 0.0])
    x = np.array([[1.0, np.pi]])  # the line x = -1 in the child frame: x = 4 in the parent
    xp, Jp, Jx = ft.to_parent(pose, x)
    np.testing.assert_allclose(xp[0], [4.0, 0.0], atol=1e-12)
    xp2, _, _ = ft.to_parent(pose, np.array([[1.0, 0.0]]))  # x = 1 -> x = 6
    np.testing.assert_allclose(xp2[0], [6.0, 0.0], atol=1e-12)


def test_between_maps_search_finds_the_shared_features():
    rng = np.random.default_rng(8)
    pf = PointFeature()
    marks = rng.uniform(-20, 20, (40, 2))
    base = np.array([3.0, -2.0, 0.7])  # B's base in A's frame (A's robot)
    a = State(base, np.diag([0.01, 0.01, 0.001]))
    for i in range(0, 30):
        a.add(EntityKind.FEATURE, marks[i] + rng.normal(0, 0.05, 2), {},
              np.eye(2) * 0.05**2, ftype=pf.name, label=i)
    b = State(np.zeros(3), np.zeros((3, 3)))
    local = geo.inverse_transform_point(base, marks)
    for i in range(20, 40):
        b.add(EntityKind.FEATURE, local[i] + rng.normal(0, 0.05, 2), {},
              np.eye(2) * 0.05**2, ftype=pf.name, label=i)
    s, ids_a, ids_b = stack(a, b)
    # the first search returns the certain pairings (their whole gate within half the
    # features' spacing), the join searches again for the rest
    hyp = shared_features(s, ids_a, ids_b, 0.999)
    assert 0 < len(hyp.pairs) <= 10
    assert all(s.entity(i).label == s.entity(j).label for i, j in hyp.pairs)
    joined, stats = join(a, b)
    assert stats.shared == 10
    labels = [e.label for e in joined.features()]
    assert sorted(labels) == list(range(40))
    joined.check()


def test_relinearized_fusion_is_the_constrained_maximum_a_posteriori():
    # a loop: A's robot (B's base) has a heading uncertain to 0.15 rad, B's features lie
    # 20-40 m from its base, so the fusion linearized at the prior is far off; iterated
    # it reaches the maximum of N(z; z_0, P_0) under x_A,i = T(x_A,R, x_B,j), computed
    # here independently by Gauss-Newton over both maps' states
    rng = np.random.default_rng(11)
    pf = PointFeature()
    base = np.array([30.0, 5.0, 0.4])
    marks = rng.uniform(-40, 40, (12, 2)) + base[:2]
    a = State(base + np.array([0.5, -0.4, 0.12]), np.diag([0.3, 0.3, 0.15**2]))
    for i in range(8):
        a.add(EntityKind.FEATURE, marks[i] + rng.normal(0, 0.05, 2),
              {ROBOT_ID: rng.normal(0, 0.05, (2, 3))}, np.eye(2) * 0.05**2, ftype=pf.name,
              label=i)
    b = State(np.array([1.0, 0.2, 0.05]), np.diag([0.02, 0.02, 0.001]))
    local = geo.inverse_transform_point(base, marks)
    for i in range(4, 12):
        b.add(EntityKind.FEATURE, local[i] + rng.normal(0, 0.05, 2),
              {ROBOT_ID: rng.normal(0, 0.02, (2, 3))}, np.eye(2) * 0.04**2, ftype=pf.name,
              label=i)
    s, ids_a, ids_b, base_id = mapjoin._stack(a, b, keep_base=True)
    pairs = [(i, j) for i in ids_a for j in ids_b if s.entity(i).label == s.entity(j).label]
    assert len(pairs) == 4
    mapjoin.fuse(s, pairs, remove=False)
    s = mapjoin._relinearized(a, b, s, ids_b, base_id, pairs, iterations=12)
    # the independent computation over z = (x_A, x_B)
    nA = a.n
    z0 = np.concatenate([a.mean, b.mean])
    P0 = np.zeros((z0.size, z0.size))
    P0[:nA, :nA], P0[nA:, nA:] = a.cov, b.cov
    off = {e.id: e.offset for e in a.features()}
    offb = {e.id: nA + e.offset for e in b.features()}
    raw = [(off[i], offb[next(e.id for e in b.features()
                              if e.label == s.entity(j).label)]) for i, j in pairs]

    def c(z):
        return np.concatenate([z[i : i + 2] - geo.transform_point(z[:3], z[j : j + 2])
                               for i, j in raw])

    def jac(f, z, h=1e-7):
        return np.column_stack([(f(z + h * e) - f(z - h * e)) / (2 * h)
                                for e in np.eye(z.size)])

    z = z0.copy()
    for _ in range(30):
        C = jac(c, z)
        K = P0 @ C.T @ np.linalg.inv(C @ P0 @ C.T)
        z = z0 - K @ (c(z) + C @ (z0 - z))

    def joined(z):  # robot, A's features, B's unpaired features in A's base
        out = [geo.compose(z[:3], z[nA : nA + 3]), z[3:nA]]
        out += [geo.transform_point(z[:3], z[j : j + 2]) for j in sorted(offb.values())
                if j not in {jj for _, jj in raw}]
        return np.concatenate(out)

    C = jac(c, z)
    K = P0 @ C.T @ np.linalg.inv(C @ P0 @ C.T)
    Pz = P0 - K @ C @ P0
    J = jac(joined, z)
    s.remove(*(j for _, j in pairs), base_id)
    np.testing.assert_allclose(s.mean, joined(z), atol=1e-6)
    np.testing.assert_allclose(s.cov, J @ Pz @ J.T, atol=1e-6)
    # one EKF fusion at the prior's linearization is measurably off
    s1, ids_a, ids_b = stack(a, b)
    mapjoin.fuse(s1, pairs)
    assert np.max(np.abs(s1.mean - joined(z))) > 1e-3


def _scenario(submaps):
    return {
        "seed": 1,
        "world": {"landmarks": [[5.0, 1.0]]},
        "trajectory": {"waypoints": [[0.0, 0.0], [10.0, 0.0]]},
        "sensors": [{"type": "range_bearing", "max_range": 10.0}],
        "filter": {"association": "known", "submaps": submaps},
    }


@pytest.mark.parametrize("submaps, key", [
    ({"max_features": 0}, "filter.submaps.max_features"),
    ({"max_features": -3}, "filter.submaps.max_features"),
    ({"max_distance": -1.0, "max_features": 5}, "filter.submaps.max_distance"),
    ({"max_features": 5, "joining": "tree"}, "filter.submaps.joining"),
    ({"max_features": 5, "gate_probability": 1.0}, "filter.submaps.gate_probability"),
    ({"max_features": 5, "bound": 3}, "filter.submaps.bound"),
])
def test_bad_submap_options_name_the_key(submaps, key):
    with pytest.raises(ConfigError) as e:
        scenario_from_mapping(_scenario(submaps), "s.yaml")
    assert key in str(e.value)


def test_submaps_refuse_delayed_initialization():
    data = _scenario({"max_features": 5})
    data["filter"]["initialization"] = "delayed"
    with pytest.raises(ConfigError, match="submaps"):
        scenario_from_mapping(data, "s.yaml")


@pytest.mark.parametrize("joining, seed", [("sequential", k) for k in range(5)])
def test_thousand_landmark_loop_closes_without_duplicates(joining, seed):
    """A 640 m loop through 1000 landmarks (1 per 40 m^2, 15 m range), local maps of 60
    features: the joined map holds each landmark once, the start seen again included, and
    the robot's global estimate is consistent on line (divide and conquer and larger
    worlds: ``benchmarks/bench_scale.py``)."""
    from sensors.sim.run import simulate
    from sensors.sim.scale import scale_scenario

    sc = scale_scenario(1000, "loop", seed=seed,
                        submaps={"max_features": 60, "joining": joining})
    res = simulate(sc, record=False)
    summary = res.summary()
    labels = [f.label for f in res.features]
    assert len(labels) == len(set(labels))
    assert summary["submaps"] >= 10
    assert summary["shared_features_fused"] > 150
    # the loop closure: the landmarks seen in the first and in the last 10 % of the run
    traj = res.trajectory.poses
    start, end = traj[: len(traj) // 10, :2], traj[-len(traj) // 10 :, :2]
    marks = res.world.landmarks
    near = lambda path: {i for i, p in enumerate(marks)  # noqa: E731
                         if np.min(np.hypot(*(path - p).T)) < 10.0}
    revisited = near(start) & near(end) & set(labels)
    assert len(revisited) >= 5  # the loop closed over several landmarks
    assert summary["robot_nees_fraction_in_95"] >= 0.8
    assert summary["landmark_nees_mean"] < 20.0


def test_cml_simulate_with_local_maps_writes_the_joining_figures(tmp_path, capsys):
    import json

    import yaml

    from cmlkernel.cli import main
    from tests.test_cli import SMALL

    data = {**SMALL, "filter": {**SMALL["filter"],
                                "submaps": {"max_distance": 12.0,
                                            "joining": "divide_and_conquer"}}}
    sc = tmp_path / "small.yaml"
    sc.write_text(yaml.safe_dump(data))
    out = tmp_path / "out"
    assert main(["simulate", str(sc), "--out", str(out), "--no-plot"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["submaps"] >= 3
    assert s["joins"] == s["submaps"] - 1
    assert s["join_ms_total"] > 0
    assert s["shared_features_fused"] >= 3
    assert s["n_features_mapped"] == 6  # every landmark once in the joined map
    assert s["landmark_nees_mean"] < 10
    # the resolved scenario keeps the key and reproduces the run
    saved = yaml.safe_load((out / "scenario.yaml").read_text())
    assert saved["filter"]["submaps"]["joining"] == "divide_and_conquer"
    again = tmp_path / "again"
    assert main(["simulate", str(out / "scenario.yaml"), "--out", str(again), "--no-plot"]) == 0
    s2 = json.loads((again / "summary.json").read_text())
    assert s2["ate_rmse_m"] == pytest.approx(s["ate_rmse_m"], rel=1e-9)
    # a bad bound: one line naming the key, exit 2, before anything runs
    data["filter"]["submaps"] = {"max_features": -1}
    sc.write_text(yaml.safe_dump(data))
    capsys.readouterr()
    assert main(["simulate", str(sc), "--out", str(tmp_path / "bad"), "--no-plot"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "filter.submaps.max_features" in err[0]
    assert not (tmp_path / "bad" / "summary.json").exists()


def test_per_step_landmark_nees_takes_local_maps_to_the_map_frame():
    from sensors.sim.nees_command import LandmarkNees
    from sensors.sim.run import simulate
    from tests.test_cli import SMALL

    data = {**SMALL, "filter": {**SMALL["filter"], "submaps": {"max_distance": 12.0}}}
    sc = scenario_from_mapping(data)
    hook = LandmarkNees(400)
    res = simulate(sc, record=False, on_step=hook)
    assert res.summary()["submaps"] >= 3
    # local maps whose bases are metres away from the map origin: their points scored in
    # the local frame would be off by the base
    later = hook.mean[100 : res.step_ms.size + 1]
    later = later[np.isfinite(later)]
    assert later.size > 40
    assert np.median(later) < 6.0
