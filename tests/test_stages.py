"""Stages decide, ``Cml`` applies: the read-only step view, the protocols, decisions
applied against an independent direct-write reference, user-defined stages, and the
feature types every pipeline builds from its configuration."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence, Set

import numpy as np
import pytest

from cmlkernel import feature as feature_module
from cmlkernel.association import make_associator
from cmlkernel.association.base import Hypothesis
from cmlkernel.delayed import DelayedInitializer, _linearize_at, iterated_update
from cmlkernel.ekf import Ekf, linearize_pairings
from cmlkernel.errors import ConfigError
from cmlkernel.feature import FeatureTypes, feature_types, get_feature_type
from cmlkernel.pipeline import Cml, FilterConfig, ImmediateInitializer
from cmlkernel.stages import (
    Associator,
    Decisions,
    FilterReader,
    FrontEnd,
    Initializer,
    NewFeature,
    Removal,
    StateView,
    StepView,
)
from cmlkernel.state import ROBOT_ID, EntityKind, State
from cmlkernel.transient import ConfirmingInitializer, TransientConfig
from cmlkernel.types import Measurement, MeasurementKind, Odometry, Pairing
from sensors.extract.sonar_frontend import SonarFrontEnd
from sensors.logs.provisional import ProvisionalConfig, ProvisionalInitializer
from sensors.sonar import SonarRingModel

RB = MeasurementKind.RANGE_BEARING
R_RB = np.diag([0.05**2, np.deg2rad(1.0) ** 2])
Q = np.diag([0.02**2, 0.02**2, np.deg2rad(0.5) ** 2])


# ---- a small world: landmarks seen by range and bearing from a circle -----------------------
def _world(seed: int, n: int = 12, steps: int = 60):
    """Landmarks, odometry increments and labelled range-bearing measurements per step."""
    rng = np.random.default_rng(seed)
    marks = rng.uniform(-8.0, 8.0, (n, 2))
    pose = np.zeros(3)
    delta = np.array([0.5, 0.0, 0.1])
    steps_out = []
    for _ in range(steps):
        c, s = np.cos(pose[2]), np.sin(pose[2])
        pose = pose + np.array([c * delta[0], s * delta[0], delta[2]])
        noisy = delta + rng.multivariate_normal(np.zeros(3), Q)
        ms = []
        for j, p in enumerate(marks):
            d = p - pose[:2]
            r = float(np.hypot(*d))
            if r > 7.0:
                continue
            b = float(np.arctan2(d[1], d[0]) - pose[2])
            z = np.array([r, b]) + rng.multivariate_normal(np.zeros(2), R_RB)
            ms.append(Measurement(RB, z, R_RB, label=j))
        rng.shuffle(ms)
        steps_out.append((Odometry(noisy, Q), ms))
    return marks, steps_out


def _reference(steps) -> State:
    """The immediate, known-association CML written out with direct state writes: predict,
    one joint update with the labelled pairings, new features by ``State.add``."""
    st = State(np.zeros(3), np.zeros((3, 3)))
    ekf = Ekf(st)
    point = get_feature_type("point")
    fid_of: dict[int, int] = {}
    for odo, ms in steps:
        ekf.predict(odo)
        pairings = [Pairing(m, fid_of[m.label]) for m in ms if m.label in fid_of]
        if pairings:
            ekf.update(pairings)
        for m in ms:
            if m.label in fid_of:
                continue
            init = point.initialize(st.robot, m)
            fid_of[m.label] = st.add(EntityKind.FEATURE, point.wrap_state(np.array(init.x)),
                                     {ROBOT_ID: init.G_poses[0]}, init.noise_covariance([m]),
                                     ftype="point", label=m.label)
    return st


@pytest.mark.parametrize("seed", range(4))
def test_applied_decisions_equal_direct_state_writes(seed):
    """Cml with its default stages (known association, immediate initialization) gives the
    state of the direct-write reference, feature for feature, to round-off."""
    _, steps = _world(seed)
    cml = Cml(FilterConfig(), record=False)
    for odo, ms in steps:
        cml.step(odo, ms)
    ref = _reference(steps)
    got = {e.label: e.id for e in cml.state.features()}
    want = {e.label: e.id for e in ref.features()}
    assert got.keys() == want.keys() and len(got) > 5
    order = [ROBOT_ID] + [got[k] for k in sorted(got)]
    order_ref = [ROBOT_ID] + [want[k] for k in sorted(want)]
    x, P = cml.state.marginal(order)
    xr, Pr = ref.marginal(order_ref)
    np.testing.assert_allclose(x, xr, rtol=0, atol=1e-12)
    np.testing.assert_allclose(P, Pr, rtol=0, atol=1e-12)


# ---- the view gives no handle to write --------------------------------------------------------
MUTATORS = {"add", "add_pose_copy", "remove", "restart", "wrap_angles", "subtract_outer",
            "predict", "update", "update_linearized", "diffuse", "reset_priors",
            "mark_prior", "add_feature", "apply", "apply_decision"}


def test_the_view_exposes_no_mutating_method_and_only_read_only_arrays():
    _, steps = _world(0, steps=5)
    cml = Cml(FilterConfig(), record=False)
    for odo, ms in steps:
        cml.step(odo, ms)
    view = cml.view()
    for obj in (view, view.state):
        public = {n for n in dir(obj) if not n.startswith("_")}
        assert not public & MUTATORS, public & MUTATORS
    fid = view.state.features()[0].id
    arrays = [view.state.mean, view.state.cov, view.state.robot, view.state.x(fid),
              view.lin_point(view.state.entity(fid))]
    for a in arrays:
        with pytest.raises(ValueError, match="read-only"):
            a[...] = 0.0
    before = cml.state.mean.copy()
    with pytest.raises(AttributeError):
        view.state = cml.state  # type: ignore[misc]
    np.testing.assert_array_equal(cml.state.mean, before)
    assert (view.step, view.time, view.truth) == (cml.step_index, cml.time, None)
    assert isinstance(view.state, StateView) and isinstance(view, StepView)


def test_builtin_stages_follow_the_protocols():
    cfg = FilterConfig(association="jcbb", initialization="delayed")
    for name in ("known", "nn", "scnn", "jcbb"):
        assert isinstance(make_associator(name), Associator)
    for init in (ImmediateInitializer(), DelayedInitializer(cfg),
                 ConfirmingInitializer(ImmediateInitializer(), TransientConfig()),
                 ProvisionalInitializer(ProvisionalConfig())):
        assert isinstance(init, Initializer)
    fe = SonarFrontEnd(SonarRingModel())
    assert isinstance(fe, FrontEnd)
    cml = Cml(cfg, front_ends=[fe], record=False)
    assert cml.front_ends == (fe,)
    assert isinstance(cml.view(), FilterReader) and isinstance(cml.ekf, FilterReader)


def test_a_grouping_front_end_needs_delayed_initialization():
    with pytest.raises(ConfigError) as err:
        Cml(FilterConfig(), front_ends=[SonarFrontEnd(SonarRingModel())])
    assert err.value.key == "filter.initialization"


# ---- user-defined stages ----------------------------------------------------------------------
class LabelAssociator:
    """A user's associator: pairs by label, reads only the view."""

    def __init__(self) -> None:
        self.views: list[object] = []

    def associate(self, ekf: FilterReader, measurements: Sequence[Measurement],
                  candidates: Sequence[int] | None = None) -> Hypothesis:
        self.views.append(ekf)
        by_label = {e.label: e.id for e in ekf.state.features()}
        pairings, unpaired = [], []
        for i, m in enumerate(measurements):
            if m.label in by_label:
                pairings.append(Pairing(m, by_label[m.label]))
            else:
                unpaired.append(i)
        return Hypothesis(tuple(pairings), tuple(unpaired))


class SecondSightInitializer:
    """A user's initializer: a feature from a label's second sighting (the first is kept
    as a measurement only), retired when it was paired fewer than ``keep`` times in its
    first ``window`` steps."""

    buffers_ambiguous = False

    def __init__(self, keep: int = 2, window: int = 5) -> None:
        self.seen: set[int] = set()
        self.born: dict[int, int] = {}
        self.keep, self.window = keep, window
        self.tried_to_write = False

    def decide(self, view: StepView, measurements: Sequence[Measurement],
               unpaired: Sequence[int], gated: Set[int]) -> Decisions[list[int]]:
        try:
            view.state.mean[0] = 0.0
        except ValueError:
            self.tried_to_write = True
        new = []
        for i in unpaired:
            m = measurements[i]
            if m.label not in self.seen:
                self.seen.add(m.label)
                continue
            ft = view.feature_type_for(m.kind)
            init = ft.initialize(view.state.robot, m)
            fid = yield NewFeature(ft, init, (m,), (ROBOT_ID,), info={"by": "user"})
            assert fid is not None and fid in view.state  # applied before the next decision
            self.born[fid] = view.step
            new.append(fid)
        return new

    def prune(self, view: StepView) -> Removal | None:
        old = [fid for fid, k in self.born.items() if view.step - k == self.window]
        weak = tuple(fid for fid in old if fid in view.state
                     and view.state.entity(fid).info.get("observations", 0) < self.keep)
        return Removal(weak, "rarely seen") if weak else None


def test_user_defined_associator_and_initializer_run_in_cml():
    marks, steps = _world(3)
    assoc, init = LabelAssociator(), SecondSightInitializer(keep=100, window=50)
    cml = Cml(FilterConfig(), associator=assoc, initializer=init, record=False)
    reports = [cml.step(odo, ms) for odo, ms in steps]
    feats = cml.state.features()
    assert init.tried_to_write and all(isinstance(v, StepView) for v in assoc.views)
    assert len(feats) >= 6 and all(e.info["by"] == "user" for e in feats)
    assert sum(len(r.new_features) for r in reports) == len(init.born)
    # the map is where the landmarks are, and the robot where the odometry went
    for e in feats:
        if e.id in cml.state:
            assert np.hypot(*(cml.state.x(e.id) - marks[e.label])) < 0.6
    # features older than the window that were not paired 100 times were removed
    removed = [fid for fid, k in init.born.items() if len(steps) - k >= 50]
    assert removed and all(fid not in cml.state for fid in removed)
    cml.state.check()


# ---- the iterated update no longer writes the state to linearize ----------------------------
def test_linearizing_at_an_iterate_leaves_the_state_and_matches_a_moved_copy():
    _, steps = _world(1, steps=8)
    cml = Cml(FilterConfig(), record=False)
    for odo, ms in steps:
        cml.step(odo, ms)
    ms = steps[-1][1]
    pairings = [Pairing(m, next(e.id for e in cml.state.features() if e.label == m.label))
                for m in ms]
    s = cml.state
    x_bar = s.mean.copy()
    x_i = x_bar + np.random.default_rng(0).normal(0, 0.05, x_bar.size)
    angle = np.zeros(s.n, dtype=bool)
    angle[s.angle_indices] = True
    lin, r = _linearize_at(cml.ekf, pairings, x_bar, x_i, angle)
    np.testing.assert_array_equal(s.mean, x_bar)
    moved = s.snapshot()
    moved.mean[:] = x_i
    ref = linearize_pairings(moved, pairings)
    np.testing.assert_array_equal(lin.H, ref.H)
    np.testing.assert_array_equal(lin.nu, ref.nu)
    assert np.all(np.isfinite(r))
    one = Cml(FilterConfig(), record=False)
    for odo, m in steps:
        one.step(odo, m)
    iterated_update(cml.ekf, pairings, 1)  # one iteration: the plain update
    one.ekf.update(pairings)
    np.testing.assert_array_equal(cml.state.mean, one.state.mean)
    np.testing.assert_array_equal(cml.state.cov, one.state.cov)


# ---- feature types from configuration ---------------------------------------------------------
def test_each_pipeline_builds_its_feature_types_from_its_options():
    assert not hasattr(feature_module, "_INSTANCES")
    assert {"point", "line", "region"} <= set(feature_types())
    a = Cml(FilterConfig(feature_types={"line": {"overlap_tolerance": 0.1,
                                                 "one_sided": False}}), record=False)
    b = Cml(FilterConfig(), record=False)
    la, lb = a.types.get("line"), b.types.get("line")
    assert la is not lb and la is a.types.get("line")
    assert (la.config.overlap_tolerance, la.config.one_sided) == (0.1, False)
    assert lb.config == type(lb.config)()
    assert a.view().feature_type("line") is la
    assert get_feature_type("point") is not get_feature_type("point")  # no shared instance
    # a feature keeps the instance that made it, across snapshots
    _, steps = _world(2, steps=3)
    for odo, ms in steps:
        b.step(odo, ms)
    ent = b.state.features()[0]
    assert ent.feature_type() is b.types.get("point")
    assert b.state.snapshot().entity(ent.id).feature_type() is b.types.get("point")


@pytest.mark.parametrize("types, new, key", [
    ({"line": {"overlap_tolerance": -1.0}}, {}, "feature_types.line.overlap_tolerance"),
    ({"line": {"bogus": 1}}, {}, "feature_types.line.bogus"),
    ({"point": {"anything": 1}}, {}, "feature_types.point"),
    ({"nonesuch": {}}, {}, "feature_types.nonesuch"),
    ({"segment": "line"}, {}, "feature_types.segment"),
    ({}, {"segment": "nonesuch"}, "new_features.segment"),
])
def test_bad_feature_type_options_are_refused_naming_the_key(types, new, key):
    with pytest.raises(ConfigError) as err:
        FilterConfig(feature_types=types, new_features=new)
    assert err.value.key == key
    from cmlkernel.config import from_mapping

    with pytest.raises(ConfigError) as err:
        from_mapping(FilterConfig, {"feature_types": types, "new_features": new}, "filter")
    assert err.value.key == f"filter.{key}"


def test_new_features_choose_the_type_of_a_kind():
    types = FeatureTypes({}, {"range": "line"})
    assert types.for_kind(MeasurementKind.RANGE).name == "line"
    assert FeatureTypes().for_kind(MeasurementKind.RANGE).name == "point"
    assert FeatureTypes().for_kind(MeasurementKind.REGION).name == "region"


def test_cml_regions_gates_with_the_scenario_gate():
    """``cml regions --mode cml``: the EKF's region features use the scenario's gate; a
    gate that refuses every re-observation makes a new feature of each one."""
    from sensors.regions_run import RegionMode, run_regions
    from sensors.sim.scenario import load_scenario
    from tests.conftest import REPO

    sc = load_scenario(REPO / "benchmarks" / "scenarios" / "lab_quasi_static_fast.yaml")
    sc = dataclasses.replace(sc, trajectory=dataclasses.replace(sc.trajectory, max_steps=60))
    runs = {}
    for name, gate in (("default", {}), ("strict", {"lambda_th": 1e-6, "delta_l_max": 0.0,
                                                     "delta_p_max": 0.0,
                                                     "sigma_theta_floor": 0.0})):
        regions = dataclasses.replace(sc.regions, gate=dataclasses.replace(sc.regions.gate,
                                                                           **gate))
        run = run_regions(dataclasses.replace(sc, regions=regions), RegionMode.CML)
        assert run.cml is not None
        region = run.cml.types.get("region")
        assert region.gate == regions.gate
        assert all(e.feature_type() is region for e in run.cml.state.features())
        runs[name] = len(run.cml.state.features())
    assert runs["strict"] > runs["default"] > 0
