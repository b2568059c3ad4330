"""Run a scenario: simulate truth and sensors as an event stream
(:func:`simulation_events`), filter it through :class:`cmlkernel.runner.Runner`, and collect
what the evaluation needs (trajectories, covariances, NEES, association counts, timing,
map).

Random draws come from independent streams spawned from the scenario seed (world,
motion noise, one per sensor), so every filter variant run on the same seed sees exactly
the same noise.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from cmlkernel.consistency import chi2_bound, mahalanobis2
from cmlkernel.errors import ConfigError, CovarianceError, UnknownFeatureTypeError
from cmlkernel.feature import FeatureType, get_feature_type
from cmlkernel.metrics import ate_rmse, heading_rmse
from cmlkernel.pipeline import Cml, MappedFeature, StepReport, StepTruth
from cmlkernel.runner import Observation, Runner, RunnerOptions, RunTrace
from cmlkernel.state import Entity
from cmlkernel.types import Measurement, Motion, Pairing
from sensors.sim.scenario import Scenario
from sensors.sim.sensors import front_ends_of
from sensors.sim.trajectory import Trajectory, first_lap, generate
from sensors.sim.world import World

Array = NDArray[np.float64]

#: ``true_feature(world, ftype, label) -> true state or None``, one per feature type
TRUE_FEATURES: dict[str, Callable[[World, int], Array | None]] = {}


def true_feature_state(world: World, ftype: str, label: int | None) -> Array | None:
    """The true state of a feature of type ``ftype`` with association label ``label``."""
    if label is None:
        return None
    fn = TRUE_FEATURES.get(ftype)
    return None if fn is None else fn(world, label)


def _true_point(world: World, label: int) -> Array | None:
    if 0 <= label < world.landmarks.shape[0]:
        return cast(Array, world.landmarks[label])
    return None


TRUE_FEATURES["point"] = _true_point


def initializer_summary(cml: Cml) -> dict[str, Any]:
    """Map-management figures of a run for ``summary.json``: ``trajectory_states_max`` and
    ``features_initialized_delayed`` (0 with immediate initialization), whatever else the
    initializer's ``summary()`` reports, and ``features_deleted`` (features removed as
    predicted in view and not paired, :mod:`cmlkernel.deletion`)."""
    out: dict[str, Any] = {"trajectory_states_max": 0, "features_initialized_delayed": 0,
                           "features_deleted": cml.deletion.deleted}
    fn = getattr(cml.initializer, "summary", None)
    if callable(fn):
        out.update(fn())
    return out


@dataclass
class AssociationCounts:
    """Association outcomes scored against simulation labels.

    Measurement labels name true features: the same label, or labels whose true states
    (:func:`true_feature_state`) of the feature's type coincide -- collinear wall edges
    are one infinite line, so a line feature made from one door recess's back wall is
    rightly paired with the returns from the next. ``world`` None compares labels only.

    A mapped feature *represents* the true feature most of its support comes from: the
    label it was created with counts once, every measurement paired with it (by the
    association or a delayed initializer's batch) once; clutter (no label) counts as
    support for no true feature. Ties go to the label it was created with. A feature
    created from one landmark's return that every later scan pairs with its cluster mate
    represents the mate: the pairings that moved it there are the false ones, not the
    many that keep it there. When several features of a type without extent that existed
    at the same time represent one true feature, the one with most support for it is the
    true feature's, the others are *duplicates* (a doubled map); features with an extent
    (segments of one true line) are not duplicates of each other.

    A pairing is true when its measurement's label names the true feature its feature
    represents and that feature is not a duplicate; pairings with a duplicate are false
    and also counted in ``duplicate_pairings``; pairings with a feature that represents
    nothing (born from clutter and confirmed by clutter) are false. The association's
    pairings are scored in ``true_pairings`` / ``false_pairings``, the buffered
    measurements a delayed initializer pairs with each new feature in
    ``batch_true_pairings`` / ``batch_false_pairings``; all four are scored at the end of
    the run, over its whole support. ``label_false_pairings`` counts the association's
    pairings whose measurement label differs from the label the feature was created with
    (what a run's record marks per pairing). Returns JCBB left unpaired because a rival
    hypothesis explained them nearly as well are counted in ``ambiguous_refused``, lone
    relocating pairings it refused in ``relocation_refused``.
    """

    label_true_pairings: int = 0
    label_false_pairings: int = 0
    missed_pairings: int = 0
    spurious_as_features: int = 0
    budget_hits: int = 0
    ambiguous_refused: int = 0
    relocation_refused: int = 0
    world: World | None = field(default=None, repr=False, compare=False)
    _keys: dict[tuple[str, int], object] = field(default_factory=dict, repr=False,
                                                 compare=False)
    #: (feature id, key of the measurement's true feature or None, from a batch) -> count
    _support: Counter[tuple[int, object, bool]] = field(default_factory=Counter, repr=False,
                                                        compare=False)
    _n_support: int = field(default=0, repr=False, compare=False)
    #: feature id -> [key of the label it was created with or None, first step, last step
    #: (None while it is in the map of a run scored step by step), feature type]
    _life: dict[int, list[Any]] = field(default_factory=dict, repr=False, compare=False)
    _scored: tuple[int, int, dict[str, Any]] | None = field(default=None, repr=False,
                                                             compare=False)
    _step: int = field(default=0, repr=False, compare=False)
    #: the map as of the last step: feature id -> (ftype, label), kept up to date step by
    #: step (read again only when the state changed otherwise), with the count of each true
    #: feature's key and of each feature type among its labelled features
    _map: dict[int, tuple[str, int | None]] = field(default_factory=dict, repr=False,
                                                    compare=False)
    _map_keys: Counter[tuple[str, object]] = field(default_factory=Counter, repr=False,
                                                   compare=False)
    _map_types: Counter[str] = field(default_factory=Counter, repr=False, compare=False)
    _synced: bool = field(default=False, repr=False, compare=False)
    _pre: tuple[int, int] = field(default=(0, 0), repr=False, compare=False)

    def feature_key(self, ftype: str, label: int) -> object:
        """What identifies the true feature of type ``ftype`` labelled ``label``: its true
        state rounded to 1e-6 (angles as cosine and sine), or the label when it has none."""
        k = (ftype, int(label))
        if k not in self._keys:
            x = None if self.world is None else true_feature_state(self.world, ftype, label)
            if x is None:
                self._keys[k] = ("label", int(label))
            else:
                x = np.asarray(x, dtype=float)
                angles = list(get_feature_type(ftype).state_angles)
                rest = np.delete(x, angles)
                key = np.concatenate([rest, np.cos(x[angles]), np.sin(x[angles])])
                self._keys[k] = ("state", tuple(np.round(key, 6) + 0.0))
        return self._keys[k]

    def mapped(self, cml: Cml) -> dict[int, tuple[str, int | None]]:
        """``feature id -> (ftype, label)`` of the map now, taken before a step (a step may
        remove a feature it paired, e.g. a sonar front end's free-space rule)."""
        return {e.id: (e.ftype or "", e.label) for e in cml.state.features()}

    def _key(self, ftype: str, label: int | None) -> object:
        return None if label is None else self.feature_key(ftype, label)

    def _seen(self, fid: int, ftype: str, label: int | None, step: int,
              alive: bool = False) -> None:
        """Note that feature ``fid`` was in the map at ``step``; ``alive``: it stays there
        until a resync finds it gone (its last step is then set)."""
        life = self._life.get(fid)
        if life is None:
            self._life[fid] = [self._key(ftype, label), step, None if alive else step, ftype]
        elif alive:
            life[2] = None
        elif life[2] is not None:
            life[2] = max(life[2], step)

    def before_step(self, cml: Cml) -> None:
        """Note the state's size before a step (:class:`cmlkernel.runner.StepObserver`)."""
        s = cml.state
        if not self._synced:
            self._resync(cml)
        self._pre = (s.next_id, len(s))

    def _resync(self, cml: Cml) -> None:
        before = set(self._map)
        self._map.clear()
        self._map_keys.clear()
        self._map_types.clear()
        for e in cml.state.features():
            self._note(e.id, e.ftype or "", e.label)
        for fid in before.difference(self._map):  # removed: its life ends at this step
            life = self._life.get(fid)
            if life is not None and life[2] is None:
                life[2] = self._step
        self._synced = True

    def _note(self, fid: int, ftype: str, label: int | None) -> None:
        self._map[fid] = (ftype, label)
        self._seen(fid, ftype, label, self._step, alive=True)
        if label is not None:
            self._map_keys[(ftype, self.feature_key(ftype, label))] += 1
            self._map_types[ftype] += 1

    def after_step(self, cml: Cml, report: StepReport,
                   measurements: Sequence[Measurement]) -> None:
        """Score a step against the map before it, then bring the map up to date: the
        step's new features are noted (O(new features)); when the state gained or lost
        anything else (ids are never reused: ``next_id`` counts every addition), the map
        is read again (O(map))."""
        self._score_step(cml, report, measurements, self._map, self._map_keys,
                         self._map_types)
        s = cml.state
        added = 0
        for fid in report.new_features:
            if fid in s and fid not in self._map:
                e = s.entity(fid)
                self._note(fid, e.ftype or "", e.label)
                added += 1
        next_id, size = self._pre
        if s.next_id - next_id != added or len(s) - size != added:
            self._resync(cml)

    def add(self, cml: Cml, report: StepReport, measurements: Sequence[Measurement],
            mapped_before: dict[int, tuple[str, int | None]]) -> None:
        """Score one step given the map before it (:meth:`mapped`)."""
        step = int(report.step)
        for fid, (ft, lab) in mapped_before.items():
            self._seen(fid, ft, lab, step)
        keys = Counter((ft, self.feature_key(ft, lab)) for ft, lab in mapped_before.values()
                       if lab is not None)
        types = Counter(ft for ft, _ in keys)
        self._score_step(cml, report, measurements, mapped_before, keys, types)

    def _score_step(self, cml: Cml, report: StepReport, measurements: Sequence[Measurement],
                    mapped_before: dict[int, tuple[str, int | None]],
                    keys: Counter[tuple[str, object]], types: Counter[str]) -> None:
        step = self._step = int(report.step)
        for fid in report.new_features:
            if fid in cml.state:
                ent = cml.state.entity(fid)
                self._seen(fid, ent.ftype or "", ent.label, step)
        paired = set()
        for p in report.pairings:
            ft, lab = self._feature(cml, p, mapped_before)
            self._seen(p.feature_id, ft, lab, step)
            mkey = self._key(ft, p.measurement.label)
            self._support[(p.feature_id, mkey, False)] += 1
            self._n_support += 1
            ok = mkey is not None and mkey == self._key(ft, lab)
            self.label_true_pairings += ok
            self.label_false_pairings += not ok
            paired.add(id(p.measurement))
        for p in report.batch_pairings:
            if p.feature_id not in cml.state:  # a new feature removed in the same step
                continue
            ft, _ = self._feature(cml, p, mapped_before)
            self._support[(p.feature_id, self._key(ft, p.measurement.label), True)] += 1
            self._n_support += 1
        present = [ft for ft, n in types.items() if n > 0]
        for m in measurements:
            if m.label is None or id(m) in paired:
                continue
            if any(keys.get((ft, self.feature_key(ft, m.label)), 0) > 0 for ft in present):
                self.missed_pairings += 1
        for fid in report.new_features:
            if fid in cml.state and cml.state.entity(fid).label is None:
                self.spurious_as_features += 1
        self.budget_hits += bool(getattr(report.hypothesis, "budget_hit", False))
        self.ambiguous_refused += len(getattr(report.hypothesis, "ambiguous", ()))
        self.relocation_refused += len(getattr(report.hypothesis, "relocation_refused", ()))

    def _feature(self, cml: Cml, p: Pairing, mapped_before: dict[int, tuple[str, int | None]]
                 ) -> tuple[str, int | None]:
        if p.feature_id in cml.state:
            ent = cml.state.entity(p.feature_id)
            return ent.ftype or "", ent.label
        return mapped_before[p.feature_id]

    # ---- scoring over the whole run ----------------------------------------------------
    def _score(self) -> dict[str, Any]:
        if self._scored is not None and self._scored[:2] == (self._n_support, self._step):
            return self._scored[2]
        votes: dict[int, Counter[object]] = {}
        for fid, life in self._life.items():
            votes[fid] = Counter({life[0]: 1})  # first: wins ties
        for (fid, mkey, _), n in self._support.items():
            votes.setdefault(fid, Counter())[mkey] += n
        identity = {fid: c.most_common(1)[0][0] for fid, c in votes.items()}
        by_key: dict[object, list[int]] = {}
        for fid, key in identity.items():
            if key is not None and not _has_extent(self._life.get(fid, [None] * 4)[3]):
                by_key.setdefault(key, []).append(fid)
        duplicate: set[int] = set()
        for key, fids in by_key.items():
            if len(fids) < 2:
                continue
            fids.sort(key=lambda f: (-votes[f][key], self._life.get(f, [None, 0])[1]))
            kept: list[int] = []
            for f in fids:  # a later feature of a true feature already mapped then
                if any(self._overlap(f, g) for g in kept):
                    duplicate.add(f)
                else:
                    kept.append(f)
        counts: Counter[str] = Counter()
        for (fid, mkey, batch), n in self._support.items():
            ok = mkey is not None and mkey == identity.get(fid) and fid not in duplicate
            counts[("batch_" if batch else "") + ("true" if ok else "false")] += n
            if not batch and mkey is not None and mkey == identity.get(fid) and not ok:
                counts["duplicate"] += n
        out = {"identity": identity, "duplicate": duplicate, "counts": counts}
        self._scored = (self._n_support, self._step, out)
        return out

    def _overlap(self, a: int, b: int) -> bool:
        la, lb = self._life.get(a), self._life.get(b)
        if la is None or lb is None:
            return True
        end_a = self._step if la[2] is None else la[2]
        end_b = self._step if lb[2] is None else lb[2]
        return bool(la[1] <= end_b and lb[1] <= end_a)

    @property
    def true_pairings(self) -> int:
        return int(self._score()["counts"]["true"])

    @property
    def false_pairings(self) -> int:
        return int(self._score()["counts"]["false"])

    @property
    def duplicate_pairings(self) -> int:
        return int(self._score()["counts"]["duplicate"])

    @property
    def batch_true_pairings(self) -> int:
        return int(self._score()["counts"]["batch_true"])

    @property
    def batch_false_pairings(self) -> int:
        return int(self._score()["counts"]["batch_false"])

    def represents(self, feature_id: int) -> object:
        """The key (:meth:`feature_key`) of the true feature the mapped feature
        ``feature_id`` represents over the run, or None (clutter, or never scored)."""
        return self._score()["identity"].get(feature_id)

    def is_duplicate(self, feature_id: int) -> bool:
        """Whether the feature ``feature_id`` duplicates another that represents the same
        true feature at the same time."""
        return feature_id in self._score()["duplicate"]

    def map_counts(self, features: Sequence[MappedFeature]) -> dict[str, int]:
        """Of the map ``features``: the true features represented (``mapped_true``), the
        features that represent none (``spurious``) and the duplicates (``duplicate``); a
        feature the run never scored (a joined map's own) by the label it carries."""
        ident = self._score()["identity"]
        keys = [ident[f.id] if f.id in ident else self._key(f.ftype, f.label)
                for f in features]
        return {"mapped_true": len({k for k in keys if k is not None}),
                "spurious": sum(k is None for k in keys),
                "duplicate": sum(self.is_duplicate(f.id) for f in features)}

    def as_dict(self) -> dict[str, int]:
        """The counts, as ``summary.json``'s ``association`` object."""
        return {"true_pairings": self.true_pairings, "false_pairings": self.false_pairings,
                "duplicate_pairings": self.duplicate_pairings,
                "label_false_pairings": self.label_false_pairings,
                "missed_pairings": self.missed_pairings,
                "spurious_as_features": self.spurious_as_features,
                "budget_hits": self.budget_hits,
                "batch_true_pairings": self.batch_true_pairings,
                "batch_false_pairings": self.batch_false_pairings,
                "ambiguous_refused": self.ambiguous_refused,
                "relocation_refused": self.relocation_refused}


def _has_extent(ftype: str | None) -> bool:
    """Whether features of type ``ftype`` carry an extent (segments of one true line are
    separate features, not duplicates)."""
    if not ftype:
        return False
    try:
        ft = get_feature_type(ftype)
    except UnknownFeatureTypeError:  # a type the run never registered: none
        return False
    return type(ft).new_extent is not FeatureType.new_extent


@dataclass
class SimulationResult:
    """Everything a run produced. Arrays are per step ``k = 0..K`` (0: the start)."""

    scenario: Scenario
    world: World
    trajectory: Trajectory
    times: Array
    estimate: Array  #: (K+1, 3)
    covariance: Array  #: (K+1, 3, 3)
    robot_nees: Array  #: (K+1,), NaN at k = 0
    step_ms: Array  #: (K,)
    features: list[MappedFeature]
    association: AssociationCounts
    nis: list[tuple[int, float, int]] = field(default_factory=list)  #: (step, nis, dof)
    cml: Cml | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    step_cpu_ms: Array | None = None  #: (K,) CPU time of each filter step
    trace: RunTrace | None = None  #: the runner's record of the run

    def landmark_nees(self) -> Array:
        """NEES (2 dof) of each mapped feature that has a true position (points)."""
        out = []
        for f in self.features:
            tru = true_feature_state(self.world, f.ftype, f.label)
            if tru is None or f.ftype != "point":
                continue
            try:
                out.append(mahalanobis2(f.x - tru, f.cov))
            except CovarianceError:
                out.append(np.inf)
        return np.asarray(out, dtype=float)

    def summary(self) -> dict[str, Any]:
        """The figures of ``summary.json``."""
        truth = self.trajectory.poses[: self.estimate.shape[0]]
        nees = self.robot_nees[1:]
        bound = chi2_bound(3, 0.95)
        lm_nees = self.landmark_nees()
        labels_true = {int(l) for l in self.world.landmark_labels()}
        mapped = self.association.map_counts(self.features)
        out: dict[str, Any] = {
            "scenario": self.scenario.name,
            "seed": self.scenario.seed,
            "steps": int(self.step_ms.size),
            "n_features_true": len(labels_true) + int(self.world.walls.shape[0]),
            "n_features_mapped": len(self.features),
            "n_features_mapped_true": mapped["mapped_true"],
            "n_features_spurious": mapped["spurious"],
            "n_features_duplicate": mapped["duplicate"],
            "ate_rmse_m": ate_rmse(self.estimate, truth),
            "final_position_error_m": float(np.hypot(*(self.estimate[-1, :2] - truth[-1, :2]))),
            "heading_rmse_rad": heading_rmse(self.estimate, truth),
            "robot_nees_mean": float(np.nanmean(nees)) if nees.size else float("nan"),
            "robot_nees_fraction_in_95": float(np.mean(nees[np.isfinite(nees)] <= bound))
            if np.isfinite(nees).any() else float("nan"),
            "landmark_nees_mean": float(np.mean(lm_nees)) if lm_nees.size else float("nan"),
            "step_ms_median": float(np.median(self.step_ms)) if self.step_ms.size else 0.0,
            "step_ms_p95": float(np.percentile(self.step_ms, 95)) if self.step_ms.size else 0.0,
            "association": self.association.as_dict(),
            "linearization": self.scenario.filter.linearization.value,
            "association_method": self.scenario.filter.association,
        }
        out.update(self.extra)
        return out


def simulation_events(
    scenario: Scenario, world: World, traj: Trajectory, sensors: Sequence[Any],
    sensor_rngs: Sequence[np.random.Generator], motion_rng: np.random.Generator,
    steps: int,
) -> Iterator[Motion | Observation]:
    """The simulated event stream of ``steps`` steps: per step ``k`` (1-based, time
    ``k dt``) the noisy odometry of the trajectory's control, then one
    :class:`~cmlkernel.runner.Observation` with the measurements of every sensor due at
    ``k`` (at its rate; none between), their covariances scaled by
    ``measurement_noise_scale**2``, and the step's truth (true poses before and after the
    motion, true feature states by label)."""
    dt = traj.dt
    periods = [max(1, int(round(1.0 / (c.rate_hz * dt)))) for c in scenario.sensors]
    r_scale2 = scenario.measurement_noise_scale**2

    def true_feature(ent: Entity) -> Array | None:
        return true_feature_state(world, ent.ftype or "", ent.label)

    for k in range(steps):
        t = (k + 1) * dt
        v, w = traj.controls[k]
        yield scenario.robot.odometry(v, w, dt, t, motion_rng)
        meas: list[Measurement] = []
        for s, per, rng in zip(sensors, periods, sensor_rngs):
            if (k + 1) % per == 0:
                meas.extend(s.observe(traj.poses[k + 1], t, rng, step=k + 1))
        if r_scale2 != 1.0:
            meas = [dataclasses.replace(m, R=m.R * r_scale2) for m in meas]
        yield Observation(t, tuple(meas), StepTruth(traj.poses[k], traj.poses[k + 1],
                                                    true_feature))


def simulate(
    scenario: Scenario,
    *,
    progress: bool = False,
    keep_cml: bool = True,
    record: bool = True,
    max_steps: int | None = None,
    on_step: Callable[[int, Cml, StepReport, StepTruth], None] | None = None,
    on_sensors: Callable[[list[Any]], None] | None = None,
) -> SimulationResult:
    """Run ``scenario`` end to end through :class:`cmlkernel.runner.Runner` and return
    its :class:`SimulationResult`.

    ``on_step(k, cml, report, truth)``, if given, is called after each filter step ``k``
    (1-based) with the pipeline, its report and the step's truth (per-step statistics of
    the whole map, e.g. the Monte Carlo landmark NEES); ``on_sensors(sensors)`` once with
    the simulated sensors (a live view reads their last scans).
    """
    seq = np.random.SeedSequence(scenario.seed)
    world_ss, motion_ss, *sensor_ss = seq.spawn(2 + len(scenario.sensors))
    traj = generate(scenario.trajectory)
    if traj.steps == 0:
        raise ConfigError("the trajectory has 0 steps (its first waypoint ends the loop: "
                          "waypoints farther apart than switch_distance are needed)",
                          "trajectory")
    world = World.build(scenario.world, np.random.default_rng(world_ss),
                        path=first_lap(traj, scenario.trajectory))
    sensors = [c.make(world) for c in scenario.sensors]
    if on_sensors is not None:
        on_sensors(sensors)
    sensor_rngs = [np.random.default_rng(s) for s in sensor_ss]
    motion_rng = np.random.default_rng(motion_ss)
    K = traj.steps if max_steps is None else min(traj.steps, max_steps)
    start: list[tuple[Array, Array]] = []

    def make_cml(_: Array | None) -> Cml:
        cml = Cml(scenario.filter, traj.poses[0], record=record,
                  front_ends=front_ends_of(sensors))
        start.append(cml.robot_pose())
        return cml

    def hook(cml: Cml, rep: StepReport, ev: Any) -> None:
        assert on_step is not None
        on_step(rep.step, cml, rep, ev.truth)

    counts = AssociationCounts(world=world)
    runner = Runner(make_cml, options=RunnerOptions(max_steps=K), observers=[counts],
                    on_step=None if on_step is None else hook,
                    progress="steps" if progress else None, progress_total=K,
                    progress_label=scenario.name or "simulate", keep_pairings=False)
    events = simulation_events(scenario, world, traj, sensors, sensor_rngs, motion_rng, K)
    if K == 0:
        cml = make_cml(None)
        tr = runner.trace
    else:
        tr = runner.run(events)
        assert runner.cml is not None
        cml = runner.cml
    p0, c0 = start[0]
    est = np.concatenate([p0[None], tr.array("poses", (3,))])
    cov = np.concatenate([c0[None], tr.array("covs", (3, 3))])
    nees = np.concatenate([[np.nan], tr.array("nees")])
    if cml.record is not None:
        cml.record.landmarks_true = {int(i): p.tolist() for i, p in enumerate(world.landmarks)}
        cml.record.meta = {"scenario": scenario.name, "seed": scenario.seed}
    times = np.arange(tr.steps + 1, dtype=np.float64) * traj.dt
    return SimulationResult(scenario, world, traj, times, est, cov, nees,
                            tr.array("step_ms"), cml.map(), counts, list(tr.nis),
                            cml if keep_cml else None,
                            extra={**initializer_summary(cml), **cml.submap_summary()},
                            step_cpu_ms=tr.array("step_cpu_ms"), trace=tr)


