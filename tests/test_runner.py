"""The run loop (cmlkernel.runner) against independent computations: successive
predictions, hand-scored references, an uninterrupted run (checkpoints), and the
association scoring of simulations against a full recount."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import features  # noqa: F401  - registers the built-in feature types
from cmlkernel import geometry as geo
from cmlkernel.checkpoint import Checkpointer
from cmlkernel.consistency import mahalanobis2, pose_nees
from cmlkernel.errors import ConfigError, DataFormatError, NoEventsError
from cmlkernel.pipeline import Cml, FilterConfig, StepTruth
from cmlkernel.runner import (
    MotionAccumulator,
    Observation,
    Runner,
    RunnerOptions,
    run,
)
from cmlkernel.types import Detections, GroundTruth, Measurement, MeasurementKind, Odometry

R_RB = np.diag([0.05**2, np.deg2rad(1.0) ** 2])


def _world(seed: int, n: int = 15) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-12.0, 12.0, (n, 2))


def _stream(seed: int, steps: int = 120, per_obs: int = 3, truth_every: int = 7,
            fix_every: int = 0):
    """Odometry at every tick, range-bearing detections every ``per_obs`` ticks (so
    several motions compound between observations), reference poses every
    ``truth_every`` ticks, position fixes every ``fix_every`` ticks."""
    rng = np.random.default_rng(seed + 100)
    marks = _world(seed)
    pose = np.zeros(3)
    Q = np.diag([0.01**2, 0.01**2, np.deg2rad(0.5) ** 2])
    for k in range(1, steps + 1):
        t = 0.1 * k
        u = np.array([0.3, 0.02 * np.sin(0.1 * k), 0.04])
        pose = geo.compose(pose, u)
        yield Odometry(u + rng.multivariate_normal(np.zeros(3), Q), Q, time=t)
        if k % truth_every == 0:
            yield GroundTruth(t, pose.copy())
        if fix_every and k % fix_every == 0:
            yield _Fix(t, pose[:2] + rng.normal(0, 0.5, 2), k % (4 * fix_every) == 0)
        if k % per_obs == 0:
            ms = []
            for i, m in enumerate(marks):
                d = geo.transform_point(geo.inverse(pose), m)
                r = float(np.hypot(*d))
                if r < 10.0:
                    z = [r + rng.normal(0, 0.05), np.arctan2(d[1], d[0])
                         + rng.normal(0, np.deg2rad(1.0))]
                    ms.append(Measurement(MeasurementKind.RANGE_BEARING, z, R_RB, time=t,
                                          label=i))
            yield Detections(t, tuple(ms))


@dataclasses.dataclass(frozen=True)
class _Fix:
    """A position fix of a reader of one's own (anything with time, xy and jump)."""

    time: float
    xy: np.ndarray
    jump: bool


def _config() -> FilterConfig:
    return FilterConfig(association="jcbb", initial_sigma_xy=0.01,
                        initial_sigma_theta_deg=0.5)


def test_compounded_motion_equals_a_step_per_motion():
    """The runner predicts once per observation with the compounded increment; a filter
    stepped once per motion (no measurements between observations) must end at the same
    mean and covariance."""
    cml, trace = run(_stream(3), Cml(_config(), record=False))
    ref = Cml(_config(), record=False)
    pending: list[Odometry] = []
    for ev in _stream(3):
        if isinstance(ev, Odometry):
            pending.append(ev)
        elif isinstance(ev, Detections):
            for m in pending[:-1]:
                ref.step(m, (), time_s=m.time)
            ref.step(pending[-1], ev.measurements, time_s=ev.time)
            pending = []
    assert trace.steps == 40 and len(cml.map()) == len(ref.map()) > 5
    np.testing.assert_allclose(cml.state.mean, ref.state.mean, atol=1e-9)
    np.testing.assert_allclose(cml.state.cov, ref.state.cov, atol=1e-9)
    # the trace holds the estimate after every step and the labels of every pairing
    np.testing.assert_allclose(trace.array("poses", (3,))[-1], cml.robot_pose()[0])
    assert len(trace.pairings) > 100 and all(a == b for a, b in trace.pairings)


def test_a_lone_motion_is_handed_on_unchanged():
    acc = MotionAccumulator()
    m = Odometry(np.array([0.1, 0.0, 0.2]), np.eye(3) * 1e-4, time=1.0)
    acc.add(m)
    assert acc.take() is m and acc.take() is None
    acc.add(m)
    acc.add(m)
    two = acc.take()
    assert isinstance(two, Odometry)
    np.testing.assert_allclose(two.delta, geo.compose(m.delta, m.delta))


def test_references_and_fixes_are_scored_at_the_predicted_pose():
    events = list(_stream(5, truth_every=4, fix_every=5))
    cml, tr = run(iter(events), Cml(_config(), record=False))
    assert len(tr.ref_times) == 30 and len(tr.fix_times) == 24
    assert sum(tr.fix_jump) == 6
    # independently: the estimate after the last step before each reference, compounded
    # with the motion since, and its covariance J P J^T + J_u Q J_u^T
    steps = dict(zip(tr.times, zip(tr.poses, tr.covs)))
    pose, cov = np.zeros(3), _config().initial_cov()
    since: list[Odometry] = []
    checked = 0
    for ev in events:
        if isinstance(ev, Odometry):
            since.append(ev)
        elif isinstance(ev, Detections):
            pose, cov = steps[ev.time]
            since = []
        elif isinstance(ev, GroundTruth):
            p, P = pose.copy(), cov.copy()
            for m in since:
                p, J1, J2 = geo.compose(p, m.delta, jacobians=True)
                P = J1 @ P @ J1.T + J2 @ m.cov @ J2.T
            i = tr.ref_times.index(ev.time)
            np.testing.assert_allclose(tr.ref_est[i], p, atol=1e-12)
            e = geo.pose_difference(ev.pose, p)
            assert tr.ref_nees[i] == pytest.approx(mahalanobis2(e, 0.5 * (P + P.T)), rel=1e-9)
            checked += 1
    assert checked == 30


def test_truth_steps_give_the_pose_nees_of_each_step():
    truth_pose = np.array([0.1, -0.05, 0.02])
    cml = Cml(FilterConfig(initial_sigma_xy=0.1, initial_sigma_theta_deg=2.0), record=False)
    odo = Odometry(np.array([0.1, 0.0, 0.0]), np.diag([1e-3, 1e-3, 1e-4]), time=0.5)
    truth = StepTruth(np.zeros(3), truth_pose, lambda ent: None)
    _, tr = run([odo, Observation(0.5, (), truth), odo, Observation(1.0)], cml)
    pose, cov = tr.poses[0], tr.covs[0]
    assert tr.nees[0] == pytest.approx(pose_nees(pose, cov, truth_pose), rel=1e-12)
    assert np.isnan(tr.nees[1])  # no truth at the second step


def test_motion_after_the_last_observation_is_a_last_step():
    odo = Odometry(np.array([1.0, 0.0, 0.0]), np.eye(3) * 1e-4, time=1.0)
    late = Odometry(np.array([1.0, 0.0, 0.0]), np.eye(3) * 1e-4, time=2.0)
    cml = Cml(FilterConfig())
    _, tr = run([odo, Detections(1.0, ()), late, late], cml)
    assert tr.times.tolist() == [1.0, 2.0]
    np.testing.assert_allclose(tr.poses[-1], [3.0, 0.0, 0.0], atol=1e-12)
    assert cml.record is not None and len(cml.record.steps) == 2
    np.testing.assert_allclose(cml.record.steps[-1].delta, [2.0, 0.0, 0.0], atol=1e-12)


def test_loop_options():
    events = list(_stream(2))
    _, tr = run(iter(events), Cml(_config(), record=False),
                options=RunnerOptions(max_steps=5))
    assert tr.steps == 5  # the stream stops at the first event after the fifth step
    _, tr = run(iter(events), Cml(_config(), record=False),
                options=RunnerOptions(min_step_interval=0.5))
    assert np.all(np.diff(tr.times[:-1]) >= 0.5 - 1e-9)  # the last: the motion left over
    # starting from the first reference pose: the estimate starts there
    made = []

    def factory(pose):
        made.append(pose)
        return Cml(_config(), pose, record=False)

    _, tr = run(iter(events), factory, options=RunnerOptions(start_from_truth=True))
    first_truth = next(e for e in events if isinstance(e, GroundTruth))
    np.testing.assert_allclose(made[0], first_truth.pose)
    assert tr.times[0] > first_truth.time
    with pytest.raises(NoEventsError):
        run(iter([]))
    with pytest.raises(ConfigError, match="max_time"):
        RunnerOptions(max_time=0.0)


def test_resumed_run_equals_the_uninterrupted_run(tmp_path):
    ident = {"run": "test"}
    ck = Checkpointer(tmp_path / "ck.pkl", 7, ident)
    full = Runner(lambda p: Cml(_config(), p, record=False), checkpoint=ck)
    tr_full = full.run(_stream(4))
    assert ck.saved == 5  # after steps 7, 14, ..., 35
    resumed = Runner(lambda p: Cml(_config(), p, record=False),
                     checkpoint=Checkpointer(tmp_path / "ck.pkl", 7, ident, resume=True))
    tr = resumed.run(_stream(4))
    np.testing.assert_array_equal(tr.times, tr_full.times)
    assert tr.pairings == tr_full.pairings
    np.testing.assert_array_equal(np.array(tr.poses), np.array(tr_full.poses))
    np.testing.assert_array_equal(resumed.cml.state.cov, full.cml.state.cov)
    old = Checkpointer(tmp_path / "old.pkl", 7, ident)
    old.save(10, 3, ("a", "tuple", "layout"))  # the state of another loop
    with pytest.raises(DataFormatError, match="old.pkl"):
        Runner(lambda p: Cml(_config(), p),
               checkpoint=Checkpointer(tmp_path / "old.pkl", 7, ident, resume=True)
               ).run(_stream(4))
    with pytest.raises(ConfigError, match="other inputs"):
        Runner(lambda p: Cml(_config(), p),
               checkpoint=Checkpointer(tmp_path / "ck.pkl", 7, {"run": "other"},
                                       resume=True)).run(_stream(4))


@pytest.mark.parametrize("name,steps", [("range_only_loop", 150), ("ambiguity_clutter", 150)])
def test_incremental_association_scoring_equals_a_full_recount(name, steps):
    """The simulation's scoring keeps the map's keys step by step; a recount of the whole
    map before every step (the definition) must give the same counts, on a run that adds
    and removes trajectory states (delayed mapping) and one with clutter."""
    from pathlib import Path

    from sensors.sim.run import AssociationCounts, simulate
    from sensors.sim.scenario import load_scenario

    sc = load_scenario(Path(__file__).parents[1] / "benchmarks" / "scenarios" / f"{name}.yaml")
    res = simulate(sc, max_steps=steps, record=False)
    full = AssociationCounts(world=res.world)
    orig = AssociationCounts.before_step, AssociationCounts.after_step

    def before(self, cml):
        orig[0](self, cml)
        self._full_before = self.mapped(cml)

    def after(self, cml, rep, ms):
        orig[1](self, cml, rep, ms)
        full.add(cml, rep, ms, self._full_before)

    try:
        AssociationCounts.before_step = before
        AssociationCounts.after_step = after
        again = simulate(sc, max_steps=steps, record=False)
    finally:
        AssociationCounts.before_step, AssociationCounts.after_step = orig
    assert again.association.as_dict() == res.association.as_dict()
    assert full.as_dict() == res.association.as_dict()
    assert res.association.true_pairings > 0


def test_batched_pose_nees_equals_one_at_a_time():
    from cmlkernel.consistency import pose_nees_many

    rng = np.random.default_rng(8)
    A = rng.normal(size=(300, 3, 3))
    C = A @ A.transpose(0, 2, 1) * rng.uniform(1e-6, 1.0, (300, 1, 1))
    C[::10, 2, :] = C[::10, :, 2] = 0.0  # singular: NaN
    C[5] = -np.eye(3)  # not positive definite: NaN
    est, tru = rng.normal(size=(300, 3)) * 3, rng.normal(size=(300, 3)) * 3
    one = np.array([pose_nees(est[i], C[i], tru[i]) if i != 5 else np.nan
                    for i in range(300)])
    many = pose_nees_many(est, C, tru)
    np.testing.assert_array_equal(np.isnan(many), np.isnan(one))
    np.testing.assert_allclose(many, one, rtol=1e-12)
    assert np.isnan(many[::10]).all() and np.isnan(many[5])


def test_record_lines_hold_every_field_of_a_step(tmp_path):
    """The record is written field by field: every field of the step dataclasses is
    there, and the file loads back to the same steps."""
    from cmlkernel.record import RunRecord, _step_to_json

    cml, _ = run(_stream(9, steps=30), Cml(_config()))
    rec = cml.record
    assert rec is not None and any(s.pairings for s in rec.steps) and any(
        s.inits for s in rec.steps)
    for s in rec.steps:
        d = dataclasses.asdict(s)
        d["pose_steps"] = {str(k): v for k, v in s.pose_steps.items()}
        assert _step_to_json(s) == d
    rec.save(tmp_path / "r.jsonl")
    back = RunRecord.load(tmp_path / "r.jsonl")
    assert [dataclasses.asdict(s) for s in back.steps] == [dataclasses.asdict(s)
                                                           for s in rec.steps]
    assert [dataclasses.asdict(f) for f in back.final_map] == [
        dataclasses.asdict(f) for f in rec.final_map]
