"""Delayed stochastic mapping: trajectory states, buffered measurements, multi-view
initialization and the batch update (paper 001, section 4).

A measurement that pairs with no mapped feature (or that gates with one while a new
feature is also plausible) is not turned into a feature at once. It is *buffered* with the
id of a **trajectory state**: a copy of the robot pose at the time it was taken, added to
the state with the paper's expansion (the new rows and columns equal the robot's, so
``P_tt = P_rr`` and ``P_t* = P_r*``; :meth:`cmlkernel.state.State.add_pose_copy`). As the
robot moves the trajectory state stays correlated with the robot and the map, so a later
initialization from measurements taken at several trajectory states gets the right
cross-covariances (equation 11 and the G_x with "additional non-zero terms corresponding
to the trajectory states").

Each step :class:`DelayedInitializer`

1. buffers the new unpaired measurements (one trajectory state per step that buffers
   any; none while the robot has not moved ``min_spacing``; the window is never exceeded:
   when full, the :class:`KeepPolicy` picks the state to evict with its measurements);
2. groups the buffer into **candidate features** (:class:`Grouping`): by label (known
   association), by geometry (pairs of the new measurements with those of the trajectory
   states of largest baseline, supported by the rest of the buffer), or from an external
   source (sonar Hough hypotheses: :meth:`DelayedInitializer.initialize_from_candidates`);
3. for each candidate evaluates initializing subsets -- a single measurement when the
   feature type can invert one, pairs through the type's closed form (two circles, two
   rays; :mod:`cmlkernel.multiview`), or non-linear least squares over many measurements --
   and keeps the solution whose initialization Jacobian is best conditioned
   (:func:`cmlkernel.multiview.conditioning`), refusing while none meets
   ``max_condition`` (the paper's "well-conditioned" rule: a short baseline waits);
   several solutions (the two circle intersections) are told apart by a likelihood ratio
   of robust fits to the other buffered measurements, and wait while the data cannot
   (poses on a line see a mirror image);
4. adds the feature (equations 5-6 with the trajectory-state Jacobians) and makes one
   **batch update** with every other buffered measurement of the candidate that passes the
   joint chi-square test against the new feature (computed before the feature is added,
   with all cross-covariances), linearized at a refined estimate and iterated
   (:func:`iterated_update`), since many measurements then correct a first estimate from
   two;
5. releases every trajectory state that no buffered measurement refers to any more -- in
   any order, not first-in first-out as a fixed-lag smoother would (:meth:`prune`).

Nothing non-finite reaches the state: circles that do not meet, parallel rays and
singular geometry give no feature and a counted :class:`~cmlkernel.multiview.Refusal`
(``summary()["delayed_refusals"]``). Each delayed feature's entity ``info`` says when
(``initialized_step``, ``initialized_time``, ``first_seen_step``) and from how many
measurements and poses it was initialized (``n_measurements``, ``n_poses``,
``n_initializing``, ``n_batch``, ``pose_steps``, ``condition``, ``method``).

Perceptual grouping front ends (sonar Hough voting, paper 001 section 3) feed the same
machinery: either as a :data:`CandidateSource` given to the initializer (a front end's
``candidates``, which the pipeline passes when the front end is given to it; called every
step with a read-only :class:`BufferView` and the ids of the measurements just buffered;
``grouping: external`` turns the built-in grouping off), or by calling
:meth:`DelayedInitializer.initialize_from_candidates` with the buffered ids of the returns
that voted for a hypothesis, the hypothesis as a starting state ``x0`` and, optionally,
initializing subsets to try. The buffer (:attr:`DelayedInitializer.buffer`, ids ->
:class:`BufferedMeasurement` with the trajectory state each return was taken from) and
:attr:`DelayedInitializer.trajectory_states` are public for that. The initializer never
writes the filter state: the trajectory states, evictions, new features and their batch
updates are decisions (:mod:`cmlkernel.stages`) that the pipeline applies.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable, Hashable, Iterable, Iterator, Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from enum import Enum, unique
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.association.base import ChiSquareTable
from cmlkernel.config import require
from cmlkernel.ekf import Ekf, Linearization, Linearized, UpdateResult, linearize_pairings
from cmlkernel.errors import UnknownFeatureTypeError
from cmlkernel.feature import FeatureType, Initialization
from cmlkernel.linalg import mahalanobis_squared, symmetrized
from cmlkernel.multiview import (
    Refusal,
    Solutions,
    conditioning,
    least_squares_initialization,
)
from cmlkernel.stages import (
    BatchPairing,
    Decisions,
    NewFeature,
    NewTrajectoryState,
    Removal,
    StateReader,
    StepView,
)
from cmlkernel.types import Measurement, Pairing, prediction_group

if TYPE_CHECKING:
    from cmlkernel.pipeline import FilterConfig

Array = NDArray[np.float64]

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())


@unique
class KeepPolicy(str, Enum):
    """Which trajectory state to evict when the window is full (the states nobody needs
    are released anyway, whatever their age)."""

    USEFUL = "useful"  #: the one carrying the fewest buffered measurements (oldest on ties)
    OLDEST = "oldest"  #: the oldest (fixed-lag behaviour, for comparison)


@unique
class InitMethod(str, Enum):
    """How an initialization was computed (a feature's ``info["method"]``)."""

    SINGLE = "single"  #: one measurement (the type's inverse model)
    CLOSED_FORM = "closed_form"  #: the type's multi-view solution (two circles, two rays)
    LEAST_SQUARES = "least_squares"  #: non-linear least squares over many measurements
    NONE = "none"  #: no closed form for these measurements (least squares comes next)


@unique
class Grouping(str, Enum):
    """How buffered measurements are grouped into candidate features."""

    AUTO = "auto"  #: ``label`` with ``association: known``, else ``geometric``
    LABEL = "label"  #: by measurement label (simulation truth, barcodes)
    GEOMETRIC = "geometric"  #: new measurement x trajectory states of largest baseline
    EXTERNAL = "external"  #: only candidates from a candidate source (sonar Hough)


@dataclass
class DelayedConfig:
    """Delayed-mapping options (the scenario's ``filter.delayed`` key).

    Attributes:
        window: most trajectory states in the state at once. At least 1 with
            ``initialization: delayed`` (refused at load otherwise). Default 40.
        keep: :class:`KeepPolicy` when the window is full. Default ``useful``.
        max_condition: conditioning threshold: the largest condition number (>= 1) of the
            whitened initialization Jacobian accepted; two rays (or two circles at the
            feature) crossing at an angle ``a`` give ``cot(a / 2)``, so 6 needs about 19 deg.
            Default 6.
        max_condition_all: the largest condition number of all the measurements an
            initialization would use (initializing subset and batch) at the refined
            estimate: a noisy pair may cross at a good angle in a geometry that does not
            (a landmark straight ahead). Many views of one side make this ratio grow even
            when every direction is well determined, hence a looser bound. Default 20.
        min_baseline: least distance (m) between the sensor positions of a multi-view
            initializing subset. Default 0.5 m.
        min_spacing: a new trajectory state is added only once the robot is this far (m)
            from the newest one; measurements taken closer are not buffered (counted as
            ``thinned``). Default 0.25 m.
        max_buffered_per_candidate: most buffered measurements kept for one candidate
            feature (a label group), the oldest dropped beyond. Default 30.
        batch_gate_probability: probability in (0, 1) of the chi-square gates of the batch
            update (joint test of buffered measurements against the new feature), of the
            duplicate test and of the least-squares residual test. Default 0.99.
        min_measurements: a candidate is initialized only when at least this many of its
            measurements (initializing subset plus batch) are jointly compatible. Default 3.
        max_subsets: initializing subsets evaluated per candidate and step: the newest
            measurement with the one of largest baseline and with others spread evenly
            over the candidate's history. Default 3.
        partner_states: geometric grouping: trajectory states (largest baseline first)
            whose measurements are paired with each new measurement. Default 2.
        grouping: :class:`Grouping`. Default ``auto``.
        ls_max_evaluations: residual evaluations allowed to the least-squares
            initializer. Default 50.
        batch_iterations: linearizations of the batch update (iterated EKF,
            :func:`iterated_update`; 1 = the plain EKF update; the first linearization
            is at the refined estimate of the new feature). Default 2.
        refine_iterations: robust Gauss-Newton steps refining a new feature's
            linearization point for the support tests and the batch update (0: none;
            the choice between two circle intersections fits with at least 3). Default 3.
        retry_spacing: a label group refused for its geometry (ill conditioned, short
            baseline, ambiguous, no intersection, ...) is evaluated again only once the
            robot has moved this far (m): new views add information only with motion.
            Default 1 m.
        min_separation: with label grouping, the alternative solutions of a multi-view
            problem (mirror images across a straight baseline, the second circle
            intersection) are told apart only when their predicted measurements differ,
            in squared Mahalanobis distance with the pose and measurement uncertainty, by
            at least this many times the one-dof chi-square quantile of
            ``batch_gate_probability`` (26.5 with the defaults); the candidate is deferred
            (ambiguous) until then, and then the better solution must win by a likelihood
            ratio of that quantile. Default 4.
        max_travel: a buffered measurement is dropped (counted as ``aged``) once the
            robot has travelled this far (m, along its estimated path) since it was taken;
            None keeps it until the window evicts it. Views of one feature from one pass
            lie within a few sensor ranges of travel; older ones come from an earlier pass,
            and combining them rests on the relative pose of the two passes, which after a
            long loop the filter knows less well than it claims: a feature seen only from
            one straight line (never separable from its mirror image) then looks separable
            and is initialized at the mirror. Default 50 m.
    """

    window: int = 40
    keep: KeepPolicy = KeepPolicy.USEFUL
    max_condition: float = 6.0
    max_condition_all: float = 20.0
    min_baseline: float = 0.5
    min_spacing: float = 0.25
    max_buffered_per_candidate: int = 30
    batch_gate_probability: float = 0.99
    min_measurements: int = 3
    max_subsets: int = 3
    partner_states: int = 2
    grouping: Grouping = Grouping.AUTO
    ls_max_evaluations: int = 50
    batch_iterations: int = 2
    refine_iterations: int = 3
    retry_spacing: float = 1.0
    min_separation: float = 4.0
    max_travel: float | None = 50.0

    def __post_init__(self) -> None:
        require(_int(self.window) and self.window >= 0, "window",
                f"must be an integer >= 0, got {self.window!r}")
        require(self.max_condition >= 1.0, "max_condition",
                f"must be >= 1 (a condition number), got {self.max_condition!r}")
        require(self.max_condition_all >= 1.0, "max_condition_all",
                f"must be >= 1 (a condition number), got {self.max_condition_all!r}")
        require(self.min_baseline >= 0.0, "min_baseline",
                f"must be >= 0 m, got {self.min_baseline!r}")
        require(self.min_spacing >= 0.0, "min_spacing",
                f"must be >= 0 m, got {self.min_spacing!r}")
        require(_int(self.max_buffered_per_candidate) and self.max_buffered_per_candidate >= 2,
                "max_buffered_per_candidate",
                f"must be an integer >= 2, got {self.max_buffered_per_candidate!r}")
        require(0.0 < self.batch_gate_probability < 1.0, "batch_gate_probability",
                f"must be a probability in (0, 1), got {self.batch_gate_probability!r}")
        require(_int(self.min_measurements) and self.min_measurements >= 1, "min_measurements",
                f"must be an integer >= 1, got {self.min_measurements!r}")
        require(_int(self.max_subsets) and self.max_subsets >= 1, "max_subsets",
                f"must be an integer >= 1, got {self.max_subsets!r}")
        require(_int(self.partner_states) and self.partner_states >= 1, "partner_states",
                f"must be an integer >= 1, got {self.partner_states!r}")
        require(_int(self.ls_max_evaluations) and self.ls_max_evaluations >= 1,
                "ls_max_evaluations", f"must be an integer >= 1, got {self.ls_max_evaluations!r}")
        require(_int(self.batch_iterations) and self.batch_iterations >= 1, "batch_iterations",
                f"must be an integer >= 1, got {self.batch_iterations!r}")
        require(_int(self.refine_iterations) and self.refine_iterations >= 0,
                "refine_iterations", f"must be an integer >= 0, got {self.refine_iterations!r}")
        require(self.retry_spacing >= 0.0, "retry_spacing",
                f"must be >= 0 m, got {self.retry_spacing!r}")
        require(self.min_separation >= 0.0, "min_separation",
                f"must be >= 0, got {self.min_separation!r}")
        require(self.max_travel is None or (isinstance(self.max_travel, (int, float))
                                             and not isinstance(self.max_travel, bool)
                                             and self.max_travel > 0.0), "max_travel",
                f"must be a distance > 0 m or null, got {self.max_travel!r}")
        for key, enum_t in (("keep", KeepPolicy), ("grouping", Grouping)):
            value = getattr(self, key)
            try:
                setattr(self, key, enum_t(value))
            except ValueError:
                allowed = ", ".join(m.value for m in enum_t)
                require(False, key, f"must be one of {allowed}; got {value!r}")


def _int(v: object) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


# ---------------------------------------------------------------------------------------
# buffer, candidates, outcomes, statistics
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class BufferedMeasurement:
    """A measurement waiting for its feature: taken from trajectory state ``pose_id`` at
    step ``step``; ``ftype`` is the feature type that would explain it."""

    id: int
    measurement: Measurement
    pose_id: int
    step: int
    ftype: str


@dataclass(frozen=True)
class Candidate:
    """A candidate new feature: buffered measurements believed to come from one feature.

    Attributes:
        feature_type: the type (instance or registered name).
        buffered_ids: ids of buffered measurements (:attr:`DelayedInitializer.buffer`).
        x0: optional starting state ``(dim,)`` for least squares (a Hough cell centre).
        subsets: optional initializing subsets (tuples of buffered ids) to evaluate
            instead of the default enumeration.
        strict: the subsets are unvouched guesses (see
            :meth:`DelayedInitializer.initialize_from_candidates`).
    """

    feature_type: FeatureType | str
    buffered_ids: tuple[int, ...]
    x0: Array | None = None
    subsets: tuple[tuple[int, ...], ...] | None = None
    strict: bool = False


@dataclass(frozen=True)
class BufferView:
    """The delayed initializer's buffer as a candidate source reads it.

    Attributes:
        buffer: buffered ids -> :class:`BufferedMeasurement` (read-only mapping).
        trajectory_states: ids of the trajectory states held for them, oldest first.
    """

    buffer: Mapping[int, BufferedMeasurement]
    trajectory_states: tuple[int, ...]


#: ``source(view, buffer, fresh_ids) -> candidates``: called each step after the new
#: measurements were buffered (``fresh_ids``), before the built-in grouping
#: (:meth:`cmlkernel.stages.FrontEnd.candidates`).
CandidateSource = Callable[[StepView, BufferView, Sequence[int]], Iterable[Candidate]]


@dataclass(frozen=True)
class InitOutcome:
    """What became of one candidate.

    Attributes:
        feature_id: the new feature, or None.
        reason: why not (None on success).
        condition: condition number of the initialization used (inf when none).
        initialized_from: buffered ids of the initializing subset.
        batch: buffered ids used in the batch update.
        rejected: buffered ids of the candidate that failed the batch gate.
        tested: options whose support (the batch tests) was evaluated.
    """

    feature_id: int | None
    reason: Refusal | None = None
    condition: float = float("inf")
    initialized_from: tuple[int, ...] = ()
    batch: tuple[int, ...] = ()
    rejected: tuple[int, ...] = ()
    tested: int = 0


@dataclass
class DelayedStats:
    """Counters of a run (``summary.json`` gets :meth:`DelayedInitializer.summary`)."""

    features_initialized: int = 0
    measurements_buffered: int = 0
    batch_updated_measurements: int = 0
    trajectory_states_added: int = 0
    trajectory_states_released: int = 0
    trajectory_states_evicted: int = 0
    trajectory_states_max: int = 0
    buffered_max: int = 0
    #: candidates deferred as ambiguous (several solutions the buffer cannot tell apart),
    #: each counted once, and those of them initialized later
    ambiguities_deferred: int = 0
    ambiguities_resolved: int = 0
    #: one reason per candidate evaluation that gave no feature, and per dropped measurement
    refusals: Counter[str] = field(default_factory=Counter)
    #: every initializing subset refused, by reason
    subset_refusals: Counter[str] = field(default_factory=Counter)


@dataclass
class _Option:
    """One initialization of a candidate: a subset and one of its solutions."""

    subset: tuple[BufferedMeasurement, ...]
    init: Initialization
    condition: float
    method: InitMethod
    group: int  #: options of one subset share a group (alternative solutions)
    accepted: list[BufferedMeasurement] | None = None
    rejected: list[BufferedMeasurement] | None = None
    hyp: _Hypothesis | None = None
    sup: _Support | None = None

    @property
    def support(self) -> int:
        return len(self.subset) + len(self.accepted or ())


class _Hypothesis:
    """A feature as it would be added by ``State.add`` (equations 5-6), without adding it:
    its mean, its cross-covariance with the whole state ``(d, n)`` and its covariance."""

    def __init__(self, state: StateReader, init: Initialization,
                 pose_ids: Sequence[int], measurements: Sequence[Measurement]):
        d = init.x.size
        self.x = np.asarray(init.x, dtype=float)
        cross = np.zeros((d, state.n))
        slices = [state.slice(pid) for pid in pose_ids]
        for sl, G in zip(slices, init.G_poses, strict=True):
            cross += G @ state.cov_rows(np.arange(sl.start, sl.stop))
        Sff = init.noise_covariance(measurements)
        for sl, G in zip(slices, init.G_poses, strict=True):
            Sff = Sff + cross[:, sl] @ G.T
        self.cross = cross
        self.Sff = symmetrized(Sff)


def _groups(bs: Sequence[BufferedMeasurement]) -> list[list[int]]:
    """Indices of ``bs`` grouped by measurement kind and sensor mounting (one batched
    ``predict`` per group)."""
    groups: dict[tuple[Hashable, int, bytes], list[int]] = {}
    for k, b in enumerate(bs):
        groups.setdefault(prediction_group(b.measurement), []).append(k)
    return list(groups.values())


class _Support:
    """Buffered measurements against a hypothetical feature: their innovations, Jacobians
    and individual distances, the joint NIS of any subset of them (all cross-covariances:
    the trajectory states among themselves and with the new feature), and the subset
    accepted greedily in order of individual distance while the joint chi-square test
    passes (all at once when the whole set passes).

    The first estimate of a feature from two measurements can be far enough off that
    measurements taken close to it look inconsistent when linearized there. So the
    feature's linearization point ``x_lin`` is first refined by a few robust (Huber)
    Gauss-Newton steps on the initializing measurements and the individually compatible
    members, with the poses at their estimates; the tests then use the innovation of an
    iterated EKF linearized at ``x_lin``: ``z - h(x_lin) - H_f (x_f - x_lin)``.

    Args:
        state: the filter state.
        ft: the feature type.
        hyp: the hypothetical feature.
        members: the buffered measurements to test.
        chi2: chi-square quantiles of the gates.
        subset: the initializing measurements (used by the refinement only).
        refine: Gauss-Newton steps of the refinement (0: linearize at the first estimate).
    """

    def __init__(self, state: StateReader, ft: FeatureType, hyp: _Hypothesis,
                 members: Sequence[BufferedMeasurement], chi2: ChiSquareTable,
                 subset: Sequence[BufferedMeasurement] = (), refine: int = 0):
        self.state = state
        self.ft = ft
        self.hyp = hyp
        self.members = list(members)
        self.chi2 = chi2
        self.x_lin = np.asarray(hyp.x, dtype=float).copy()
        self._linearize(self.x_lin)
        gate = np.array([chi2(b.measurement.dim) for b in self.members])
        passing = [k for k in range(len(self.members)) if self.d2[k] <= gate[k]]
        if refine > 0:  # refine on the compatible members, then test at the new point
            self.x_lin, _, _ = self.fit([self.members[k] for k in passing] + list(subset),
                                     refine)
            self._linearize(self.x_lin)
        order = [int(k) for k in np.argsort(self.d2, kind="stable")]
        self.passing = [k for k in order if self.d2[k] <= gate[k]]
        self.accepted_rows = self._greedy(self.passing)
        self.subset = list(subset)
        self.refine = refine

    def _linearize(self, x_lin: Array) -> None:
        """Innovations, Jacobians (at the pose estimates and ``x_lin``) and individual
        distances of every member."""
        state, hyp, ft = self.state, self.hyp, self.ft
        n = len(self.members)
        d = hyp.x.size
        self.nu: list[Array] = [np.zeros(0)] * n
        self.Hp: list[Array] = [np.zeros((0, 3))] * n
        self.Hf: list[Array] = [np.zeros((0, d))] * n
        self.d2 = np.full(n, np.inf)
        shift = ft.wrap_state(hyp.x - x_lin)
        for ks in _groups(self.members):
            bs = [self.members[k] for k in ks]
            kind = bs[0].measurement.kind
            off = np.array([state.entity(b.pose_id).offset for b in bs])
            idx = off[:, None] + np.arange(3)  # (g, 3)
            pred = ft.predict(state.mean[idx], x_lin, kind, bs[0].measurement.sensor)
            Z = np.stack([b.measurement.z for b in bs])
            g, m = Z.shape
            Hp = np.broadcast_to(pred.H_pose, (g, m, 3))
            Hf = np.broadcast_to(pred.H_feature, (g, m, d))
            nu = ft.innovation(Z, pred.z, kind) - Hf @ shift  # (g, m)
            Pee = state.cov_at(idx[:, :, None], idx[:, None, :])  # (g, 3, 3)
            Sfe = np.moveaxis(hyp.cross[:, idx], 1, 0)  # (g, d, 3)
            HPe = Hp @ Pee + Hf @ Sfe  # (g, m, 3)
            HPf = Hp @ np.swapaxes(Sfe, 1, 2) + Hf @ hyp.Sff  # (g, m, d)
            S = HPe @ np.swapaxes(Hp, 1, 2) + HPf @ np.swapaxes(Hf, 1, 2)
            S = S + np.stack([b.measurement.R for b in bs])
            S = 0.5 * (S + np.swapaxes(S, 1, 2))
            try:
                sol = np.linalg.solve(S, nu[..., None])[..., 0]
            except np.linalg.LinAlgError:
                continue
            dist = np.einsum("gm,gm->g", nu, sol)
            for a, k in enumerate(ks):
                self.nu[k], self.Hp[k], self.Hf[k] = nu[a], Hp[a], Hf[a]
                self.d2[k] = dist[a] if np.isfinite(dist[a]) else np.inf

    def fit(self, bs: Sequence[BufferedMeasurement], steps: int, x0: Array | None = None,
            huber: float = 2.0, tol: float = 1e-6) -> tuple[Array, float, Array]:
        """:func:`robust_fit` of ``bs`` from ``x0`` (default ``x_lin``)."""
        return robust_fit(self.state, self.ft, bs, self.x_lin if x0 is None else x0, steps,
                          huber, tol)

    def _stack(self, rows: Sequence[int]) -> tuple[Array, Array, Array]:
        """Joint innovation ``(M,)``, its covariance ``S`` ``(M, M)`` and the row starts."""
        state, hyp = self.state, self.hyp
        d = hyp.x.size
        col: dict[int, int] = {}
        for k in rows:
            col.setdefault(self.members[k].pose_id, 3 * len(col))
        idx = state.indices(list(col))
        w = idx.size
        C = np.empty((w + d, w + d))
        C[:w, :w] = state.cov_block(idx)
        C[w:, :w] = hyp.cross[:, idx]
        C[:w, w:] = C[w:, :w].T
        C[w:, w:] = hyp.Sff
        sizes = [self.members[k].measurement.dim for k in rows]
        starts = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        M = int(starts[-1])
        H = np.zeros((M, w + d))
        nu = np.zeros(M)
        R = np.zeros((M, M))
        for r, k in enumerate(rows):
            sl = slice(starts[r], starts[r + 1])
            c = col[self.members[k].pose_id]
            H[sl, c : c + 3] = self.Hp[k]
            H[sl, w:] = self.Hf[k]
            nu[sl] = self.nu[k]
            R[sl, sl] = self.members[k].measurement.R
        S = H @ C @ H.T + R
        return nu, symmetrized(S), starts

    def condition(self, without: BufferedMeasurement | None = None) -> float:
        """Condition number of the whitened measurement Jacobian of the initializing
        subset and the accepted members at ``x_lin`` (how well all the measurements used
        determine the feature; near-collinear views stay ill conditioned even when the
        noisy pair happened to intersect at a good angle), optionally ``without`` one of
        them."""
        bs = [b for b in list(self.subset) + [self.members[k] for k in self.accepted_rows]
              if b is not without]
        _, _, A = self.fit(bs, 0)
        w = _local_eigvals(A, self.ft, self.x_lin, self.state, bs)
        if not np.all(np.isfinite(w)) or w[0] <= w[-1] * 1e-14:
            return float("inf")
        return float(np.sqrt(w[-1] / w[0]))

    def seeds_consistent(self, max_condition: float, steps: int) -> bool:
        """Whether every initializing measurement agrees with the feature estimated from
        the accepted members alone (which must determine it, condition number at most
        ``max_condition``): its innovation there, with the variance of that estimate, of
        its pose and of the measurement, inside the individual gate."""
        acc = [self.members[k] for k in self.accepted_rows]
        if not acc:
            return False
        x, _, A = self.fit(acc, steps)
        w = _local_eigvals(A, self.ft, x, self.state, acc)
        if not np.all(np.isfinite(w)) or w[0] <= 0 or np.sqrt(w[-1] / w[0]) > max_condition:
            return False
        Pf = np.linalg.solve(A, np.eye(A.shape[0]))  # covariance of the estimate (dim, dim)
        state, ft = self.state, self.ft
        for b in self.subset:
            m = b.measurement
            pose_sl = state.slice(b.pose_id)
            pred = ft.predict(state.mean[pose_sl], x, m.kind, m.sensor)
            nu = ft.innovation(m.z, pred.z, m.kind)
            S = (m.R + pred.H_feature @ Pf @ pred.H_feature.T
                 + pred.H_pose @ state.cov_block(np.arange(pose_sl.start, pose_sl.stop))
                 @ pred.H_pose.T)
            try:
                d2 = float(nu @ np.linalg.solve(S, nu))
            except np.linalg.LinAlgError:
                return False
            if not d2 <= self.chi2(m.dim):
                return False
        return True

    def joint_nis(self, rows: Sequence[int]) -> float | None:
        """Joint NIS of the members ``rows`` (None if their ``S`` is not PD)."""
        if not rows:
            return 0.0
        nu, S, _ = self._stack(rows)
        return _nis(S, nu)

    def _greedy(self, rows: list[int]) -> list[int]:
        if not rows:
            return []
        nu, S, starts = self._stack(rows)
        nis = _nis(S, nu)
        if nis is not None and nis <= self.chi2(int(nu.size)):
            return list(rows)
        acc: list[int] = []
        sel: list[int] = []
        for r, k in enumerate(rows):
            trial = sel + list(range(int(starts[r]), int(starts[r + 1])))
            t = np.array(trial)
            val = _nis(S[np.ix_(t, t)], nu[t])
            if val is not None and val <= self.chi2(len(trial)):
                acc.append(k)
                sel = trial
        return acc


def _local_eigvals(A: Array, ft: FeatureType, x: Array, state: StateReader,
                   bs: Sequence[BufferedMeasurement]) -> Array:
    """Eigenvalues (ascending) of a feature's normal matrix ``A`` ``(dim, dim)`` in the
    frame local to the views of ``bs`` (:meth:`FeatureType.conditioning_frame` ``T``:
    ``T^-T A T^-1``), for the conditioning rule."""
    T = ft.conditioning_frame(x, DelayedInitializer._sensor_xys(state, bs)) if bs else None
    if T is not None:
        Ti = np.linalg.solve(np.asarray(T, dtype=float), np.eye(A.shape[0]))
        A = Ti.T @ A @ Ti
    return cast(Array, np.linalg.eigvalsh(symmetrized(A)))


def pose_marginal_cost(state: StateReader, ft: FeatureType, bs: Sequence[BufferedMeasurement],
                       x: Array, x_ref: Array | None = None) -> float | None:
    """``-2 ln`` likelihood (up to a constant) of the buffered measurements ``bs`` given a
    feature state ``x`` ``(dim,)``, with the uncertainty of the poses they were taken from:
    ``r^T C^-1 r`` with ``r`` the stacked innovations at the pose estimates and
    ``C = H_p P_pp H_p^T + R`` (``H_p`` the Jacobians w.r.t. the trajectory states,
    ``P_pp`` their joint covariance, cross terms included), by one Cholesky factorization.
    None when ``C`` is not positive definite.

    This is the score that tells the solutions of a multi-view problem apart (mirror
    images across a straight baseline, the second circle intersection). Poses held fixed
    at their estimates make the test overconfident: along a straight leg the estimated
    poses wander sideways by the odometry's heading drift, which the mirror images
    explain differently, and a mirror was taken with 30 ranges of 5 cm at a likelihood
    ratio that the pose errors alone produce.
    """
    cols: dict[int, int] = {}
    for b in bs:
        cols.setdefault(b.pose_id, 3 * len(cols))
    M = sum(b.measurement.dim for b in bs)
    H = np.zeros((M, 3 * len(cols)))
    r = np.zeros(M)
    R = np.zeros((M, M))
    row = 0
    for b in bs:
        m = b.measurement
        pred = ft.predict(state.x(b.pose_id), np.asarray(x, dtype=float), m.kind, m.sensor)
        k = m.dim
        z = m.z if x_ref is None else np.asarray(ft.predict(
            state.x(b.pose_id), np.asarray(x_ref, dtype=float), m.kind, m.sensor).z).reshape(k)
        r[row : row + k] = ft.innovation(z, np.asarray(pred.z).reshape(k), m.kind)
        c = cols[b.pose_id]
        H[row : row + k, c : c + 3] = np.asarray(pred.H_pose).reshape(k, 3)
        R[row : row + k, row : row + k] = m.R
        row += k
    idx = np.concatenate([np.arange(state.entity(pid).offset, state.entity(pid).offset + 3)
                          for pid in cols])
    C = H @ state.cov_block(idx) @ H.T + R
    return _nis(symmetrized(C), r)


def robust_fit(state: StateReader, ft: FeatureType, bs: Sequence[BufferedMeasurement], x0: Array,
               steps: int, huber: float = 2.0, tol: float = 1e-6) -> tuple[Array, float, Array]:
    """Robust (Huber, threshold ``huber`` in whitened units) Gauss-Newton estimate of a
    feature of type ``ft`` from the buffered measurements ``bs``, the poses fixed at their
    estimates, from ``x0`` ``(dim,)``, with step halving, until a step is below ``tol``
    (state units) or after ``steps`` steps.

    Returns:
        the estimate ``(dim,)``, its robust cost ``sum_j rho(|L_j^-1 nu_j|)`` (``R_j = L_j
        L_j^T``; ``rho(a) = a^2`` up to ``huber``, linear beyond) and the weighted normal
        matrix ``J^T W J`` ``(dim, dim)`` there. A linearization point and a likelihood
        score only: nothing enters the state.
    """
    x = np.asarray(x0, dtype=float).copy()
    groups = []
    for ks in _groups(bs):
        g = [bs[k] for k in ks]
        off = np.array([state.entity(b.pose_id).offset for b in g])
        poses = state.mean[off[:, None] + np.arange(3)]
        Z = np.stack([b.measurement.z for b in g])
        R = np.stack([b.measurement.R for b in g])  # (g, m, m)
        # whitening by R = L L^T: scalar measurements divide by the std
        L = np.asarray(1.0 / np.sqrt(R) if R.shape[1] == 1 else np.linalg.cholesky(R), float)
        groups.append((g[0].measurement.kind, g[0].measurement.sensor, poses, Z, L))

    def whiten(L: Array, v: Array) -> Array:
        return np.asarray(L * v if L.shape[1] == 1 else np.linalg.solve(L, v), dtype=float)

    def evaluate(x: Array) -> tuple[float, Array, Array]:
        cost = 0.0
        A = np.zeros((x.size, x.size))
        rhs = np.zeros(x.size)
        for kind, sensor, poses, Z, L in groups:
            pred = ft.predict(poses, x, kind, sensor)
            # whitened residual and Jacobian: L^-1 nu, L^-1 H_f
            r = whiten(L, ft.innovation(Z, pred.z, kind)[..., None])  # (g, m, 1)
            J = whiten(L, np.broadcast_to(pred.H_feature, r.shape[:2] + (x.size,)))
            a = np.sqrt(np.sum(r * r, axis=(1, 2)))
            cost += float(np.sum(np.where(a > huber, 2.0 * huber * a - huber * huber, a * a)))
            w = np.where(a > huber, huber / np.maximum(a, 1e-300), 1.0)[:, None, None]
            A += np.einsum("gmi,gmj->ij", w * J, J)
            rhs += np.einsum("gmi,gm->i", w * J, r[..., 0])
        return cost, A, rhs

    cost, A, rhs = evaluate(x)
    for _ in range(steps):
        try:
            dx = np.linalg.solve(A, rhs)
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(dx)):
            break
        for _halve in range(6):
            x_new = ft.wrap_state(x + dx)
            new = evaluate(x_new)
            if new[0] <= cost:
                break
            dx = 0.5 * dx
        else:
            break
        x, (cost, A, rhs) = x_new, new
        if float(np.max(np.abs(dx))) < tol:
            break
    return x, cost, A


# ---------------------------------------------------------------------------------------
# the initializer
# ---------------------------------------------------------------------------------------
class DelayedInitializer:
    """Delayed stochastic mapping for :class:`cmlkernel.pipeline.Cml` (see the module).

    Args:
        config: the filter config (its ``delayed`` and ``association`` keys) or a
            :class:`DelayedConfig`.
        candidate_sources: :data:`CandidateSource` objects (e.g. a sonar front end's
            Hough grouping) whose candidates are tried every step, in order, before the
            built-in grouping; with ``grouping: auto`` they replace it.
        association: the association method, to resolve ``grouping: auto`` when
            ``config`` is a bare :class:`DelayedConfig` (default ``known``).

    Every method that would change the filter state is a generator of decisions
    (:mod:`cmlkernel.stages`) that the pipeline applies (:meth:`cmlkernel.pipeline.Cml.apply`):
    :meth:`decide` (the step's stage), :meth:`buffer_measurements` (a trajectory state,
    evictions) and :meth:`initialize_from_candidates` (the new feature with its batch
    update). Extension point for other front ends: buffer measurements, then pass any
    subset of :attr:`buffer` ids that a perceptual grouping (Hough votes) believes to come
    from one feature to :meth:`initialize_from_candidates`; it runs the conditioning rule,
    the disambiguation, the initialization and the batch update, and returns an
    :class:`InitOutcome`. :meth:`prune` names the trajectory states nobody needs.
    """

    #: the pipeline passes also the measurements that gate with a feature but were left
    #: unpaired: they may come from a new feature (paper 001, section 4)
    buffers_ambiguous = True

    def __init__(
        self,
        config: FilterConfig | DelayedConfig | None = None,
        candidate_sources: Sequence[CandidateSource] = (),
        association: str = "known",
    ):
        if isinstance(config, DelayedConfig) or config is None:
            self.config = config or DelayedConfig()
        else:
            self.config = config.delayed
            association = str(config.association)
        cfg = self.config
        if cfg.window < 1:
            require(False, "delayed.window", "must be >= 1 with initialization: delayed")
        grouping = cfg.grouping
        self.candidate_sources = tuple(candidate_sources)
        if grouping is Grouping.AUTO and self.candidate_sources:
            grouping = Grouping.EXTERNAL  # the sources group
        elif grouping is Grouping.AUTO:
            grouping = Grouping.LABEL if association == "known" else Grouping.GEOMETRIC
        self.grouping = grouping
        self.buffer: dict[int, BufferedMeasurement] = {}
        self.stats = DelayedStats()
        #: buffered ids of the candidates deferred as ambiguous and not initialized yet
        self._deferred: set[int] = set()
        self._by_pose: dict[int, list[int]] = {}  # my trajectory states -> buffered ids
        self._pose_step: dict[int, int] = {}
        self._by_label: dict[tuple[str, Hashable], list[int]] = {}
        self._retry: dict[tuple[str, Hashable], Array] = {}  # label group -> robot xy
        self._fits: dict[frozenset[int], tuple[dict[int, float], bool]] = {}
        self._separations: dict[frozenset[int], tuple[dict[int, float], bool, bool]] = {}
        self._next = 0
        self._chi2 = ChiSquareTable(cfg.batch_gate_probability)
        self._travel = 0.0  # robot path length (estimate), for max_travel
        self._last_xy: Array | None = None
        self._pose_travel: dict[int, float] = {}  # trajectory state -> travel when added

    # ---- pipeline stages ---------------------------------------------------------------
    def decide(self, view: StepView, measurements: Sequence[Measurement],
               unpaired: Sequence[int], gated: AbstractSet[int] = frozenset()
               ) -> Decisions[list[int]]:
        """Buffer the measurements ``unpaired`` of this step -- those that gate with a
        mapped feature (``gated``) too, since they may come from a new feature -- then
        initialize every candidate feature that has become well conditioned. Returns the
        new feature ids."""
        fresh = yield from self.buffer_measurements(view, [measurements[i] for i in unpaired])
        new: list[int] = []
        for cand, key in self._candidates(view, fresh):
            out = yield from self.initialize_from_candidates(
                view, cand.feature_type, cand.buffered_ids, cand.x0, subsets=cand.subsets,
                strict=cand.strict)
            if out.feature_id is not None:
                new.append(out.feature_id)
                if key is not None:
                    self._retry.pop(key, None)
            elif key is not None and out.reason is not Refusal.TOO_FEW:
                # refused for its geometry: retry once the robot has moved on
                self._retry[key] = view.state.robot[:2].copy()
        self._track_sizes()
        return new

    def prune(self, view: StepView) -> Removal | None:
        """Release (marginalize) every trajectory state no buffered measurement refers to."""
        idle = [pid for pid, ids in self._by_pose.items() if not ids]
        if not idle:
            return None
        live = tuple(pid for pid in idle if pid in view.state)
        for pid in idle:
            del self._by_pose[pid]
            del self._pose_step[pid]
            self._pose_travel.pop(pid, None)
        self.stats.trajectory_states_released += len(idle)
        return Removal(live, "trajectory states released")

    # ---- buffering ---------------------------------------------------------------------
    @property
    def trajectory_states(self) -> list[int]:
        """Ids of the trajectory states held for buffered measurements, oldest first."""
        return list(self._by_pose)

    def buffer_view(self) -> BufferView:
        """The buffer and trajectory states, read-only (what a candidate source reads)."""
        return BufferView(MappingProxyType(self.buffer), tuple(self._by_pose))

    def buffer_measurements(self, view: StepView, measurements: Sequence[Measurement]
                            ) -> Decisions[list[int]]:
        """Buffer measurements taken at the robot's current pose; returns their buffered ids.

        A trajectory state (a copy of the robot pose) is added for them, unless one was
        added at this step already (then it is shared) or the robot is closer than
        ``min_spacing`` to the newest one (then nothing is buffered). Measurements older
        than ``max_travel`` of robot travel are dropped first.
        """
        self._age(view)
        keep: list[tuple[Measurement, str]] = []
        for m in measurements:
            try:
                ft = view.feature_type_for(m.kind)
            except UnknownFeatureTypeError:
                self.stats.refusals[Refusal.NO_FEATURE_TYPE.value] += 1
                continue
            if self.grouping is Grouping.LABEL and m.label is None:
                self.stats.refusals[Refusal.UNLABELED.value] += 1
                continue
            keep.append((m, ft.name))
        if not keep:
            return []
        pid = yield from self._trajectory_state(view)
        if pid is None:
            self.stats.refusals[Refusal.THINNED.value] += len(keep)
            return []
        out = []
        for m, name in keep:
            b = BufferedMeasurement(self._next, m, pid, view.step, name)
            self._next += 1
            self.buffer[b.id] = b
            self._by_pose[pid].append(b.id)
            if self.grouping is Grouping.LABEL:
                group = self._by_label.setdefault((name, m.label), [])
                group.append(b.id)
                while len(group) > self.config.max_buffered_per_candidate:
                    self._drop(group[0], Refusal.CAPPED)
            out.append(b.id)
        self.stats.measurements_buffered += len(out)
        return [i for i in out if i in self.buffer]

    def _age(self, view: StepView) -> None:
        """Advance the odometer and drop the measurements older than ``max_travel``."""
        xy = view.state.robot[:2]
        if self._last_xy is not None:
            self._travel += float(np.hypot(*(xy - self._last_xy)))
        self._last_xy = xy.copy()
        limit = self.config.max_travel
        if limit is None:
            return
        for pid, ids in self._by_pose.items():
            if ids and self._travel - self._pose_travel.get(pid, self._travel) > limit:
                for bid in list(ids):
                    self._drop(bid, Refusal.AGED)

    def _trajectory_state(self, view: StepView) -> Decisions[int | None]:
        state = view.state
        if self._by_pose:
            newest = next(reversed(self._by_pose))
            if self._pose_step[newest] == view.step:
                return newest
            gap = state.robot[:2] - state.x(newest)[:2]
            if float(np.hypot(gap[0], gap[1])) < self.config.min_spacing:
                return None
        while len(self._by_pose) >= self.config.window:
            yield self._evict()
        pid = yield NewTrajectoryState()
        assert pid is not None
        self._by_pose[pid] = []
        self._pose_step[pid] = view.step
        self._pose_travel[pid] = self._travel
        self.stats.trajectory_states_added += 1
        self.stats.trajectory_states_max = max(self.stats.trajectory_states_max,
                                               len(self._by_pose))
        return pid

    def _evict(self) -> Removal:
        if self.config.keep is KeepPolicy.OLDEST:
            victim = next(iter(self._by_pose))
        else:
            victim = min(self._by_pose, key=lambda p: (len(self._by_pose[p]), self._pose_step[p]))
        for bid in list(self._by_pose[victim]):
            self._drop(bid, Refusal.EVICTED)
        del self._by_pose[victim]
        del self._pose_step[victim]
        self._pose_travel.pop(victim, None)
        self.stats.trajectory_states_evicted += 1
        return Removal((victim,), "trajectory state evicted")

    def _drop(self, bid: int, reason: Refusal | None) -> None:
        b = self.buffer.pop(bid, None)
        if b is None:
            return
        self._by_pose[b.pose_id].remove(bid)
        if self.grouping is Grouping.LABEL:
            key = (b.ftype, b.measurement.label)
            group = self._by_label.get(key)
            if group is not None:
                group.remove(bid)
                if not group:
                    del self._by_label[key]
                    self._retry.pop(key, None)
        if reason is not None:
            self.stats.refusals[reason.value] += 1

    def _track_sizes(self) -> None:
        self.stats.buffered_max = max(self.stats.buffered_max, len(self.buffer))

    # ---- grouping ----------------------------------------------------------------------
    def _candidates(self, view: StepView, fresh: Sequence[int]
                    ) -> Iterator[tuple[Candidate, tuple[str, Hashable] | None]]:
        """This step's candidates, each with its label-group key (None otherwise)."""
        for source in self.candidate_sources:
            for cand in source(view, self.buffer_view(), fresh):
                yield cand, None
        if self.grouping is Grouping.LABEL:
            seen: set[tuple[str, Hashable]] = set()
            here = view.state.robot[:2]
            for bid in fresh:
                b = self.buffer.get(bid)
                if b is None:
                    continue
                key = (b.ftype, b.measurement.label)
                if key in seen or key not in self._by_label:
                    continue
                seen.add(key)
                last = self._retry.get(key)
                if last is not None and np.hypot(*(here - last)) < self.config.retry_spacing:
                    continue
                yield Candidate(b.ftype, tuple(self._by_label[key])), key
        elif self.grouping is Grouping.GEOMETRIC:
            for bid in fresh:
                geo_cand = self._geometric_candidate(view, bid)
                if geo_cand is not None:
                    yield geo_cand, None

    def _geometric_candidate(self, view: StepView, bid: int) -> Candidate | None:
        """The buffer of ``bid``'s feature type, with ``bid`` paired with the measurements
        of the ``partner_states`` trajectory states of largest baseline as seeds."""
        a = self.buffer.get(bid)
        if a is None:
            return None
        same = [b for b in self.buffer.values() if b.ftype == a.ftype and b.id != a.id]
        if not same:
            return None
        ids = tuple(b.id for b in same) + (a.id,)
        ft = view.feature_type(a.ftype)
        state = view.state
        if ft.initialize(state.x(a.pose_id), a.measurement) is not None:
            return Candidate(ft, ids, subsets=((a.id,),), strict=True)
        here = state.x(a.pose_id)[:2]
        base = {}
        for b in same:
            if b.pose_id != a.pose_id and b.pose_id not in base:
                dv = state.x(b.pose_id)[:2] - here
                base[b.pose_id] = float(np.hypot(dv[0], dv[1]))
        partners = [p for p in sorted(base, key=lambda p: -base[p])
                    if base[p] >= self.config.min_baseline][: self.config.partner_states]
        if not partners:
            return None
        chosen = set(partners)
        subsets = tuple((b.id, a.id) for b in same if b.pose_id in chosen)
        return Candidate(ft, ids, subsets=subsets, strict=True)

    # ---- one candidate -----------------------------------------------------------------
    def initialize_from_candidates(
        self,
        view: StepView,
        feature_type: FeatureType | str,
        buffered_ids: Sequence[int],
        x0: Array | None = None,
        *,
        subsets: Sequence[Sequence[int]] | None = None,
        strict: bool = False,
    ) -> Decisions[InitOutcome]:
        """Initialize one feature from a candidate set of buffered measurements.

        This is the entry point for perceptual grouping (a sonar Hough hypothesis carries
        the returns, from several trajectory states, that voted for it): the set is
        screened with the conditioning rule, ambiguous solutions are resolved by the
        rest of the set, the best-conditioned initialization is added to the map and one
        batch update is made with every other member of the set that passes the joint
        chi-square test against the new feature. Members used leave the buffer; with label
        grouping the members that failed the test are dropped too, otherwise they stay.

        Args:
            view: the step's view of the filter.
            feature_type: the type of the new feature (instance or registered name).
            buffered_ids: ids in :attr:`buffer` (unknown ids are ignored).
            x0: optional starting state for least squares (types without a closed form).
            subsets: optional initializing subsets (tuples of buffered ids) to evaluate;
                default: the newest member alone when one measurement determines the
                feature, else the newest with ``max_subsets`` others (the one of largest
                baseline, the rest spread over the candidate's history), or least squares
                over all members when the type has no closed form.
            strict: the subsets are guesses nobody vouches for (the built-in geometric
                grouping pairs measurements of possibly different features): also require
                the initialization to survive dropping either seed (see :meth:`_choose`).

        Returns:
            the :class:`InitOutcome` (the generator's value; a feature is added, and
            batch-updated with, by the :class:`~cmlkernel.stages.NewFeature` it yields).
        """
        ft = view.feature_type(feature_type) if isinstance(feature_type, str) else feature_type
        cfg = self.config
        members = [self.buffer[i] for i in dict.fromkeys(buffered_ids) if i in self.buffer]
        members.sort(key=lambda b: b.id)
        if len(members) < cfg.min_measurements:
            return InitOutcome(None, Refusal.TOO_FEW)
        options, reasons = self._options(view, ft, members, x0, subsets)
        chosen, reason = self._choose(view, ft, members, options, reasons, strict)
        tested = sum(o.sup is not None for o in options)
        ids = {b.id for b in members}
        if chosen is None:
            reason = reason or Refusal.TOO_FEW
            self.stats.refusals[reason.value] += 1
            if reason is Refusal.AMBIGUOUS:
                if not ids & self._deferred:
                    self.stats.ambiguities_deferred += 1
                self._deferred |= ids
            return InitOutcome(None, reason, tested=tested)
        if ids & self._deferred:
            self.stats.ambiguities_resolved += 1
            self._deferred -= ids
        return (yield from self._commit(view, ft, chosen))

    # ---- options: initializing subsets and their solutions ------------------------------
    def _options(
        self, cml: StepView, ft: FeatureType, members: list[BufferedMeasurement],
        x0: Array | None, subsets: Sequence[Sequence[int]] | None,
    ) -> tuple[list[_Option], Counter[Refusal]]:
        cfg = self.config
        state = cml.state
        reasons: Counter[Refusal] = Counter()
        by_id = {b.id: b for b in members}
        row = {b.id: i for i, b in enumerate(members)}
        xy = self._sensor_xys(state, members)
        newest = members[-1]
        if subsets is not None:
            subs = [tuple(by_id[i] for i in s if i in by_id) for s in subsets]
            subs = [s for s in subs if s]
        elif ft.initialize(state.x(newest.pose_id), newest.measurement) is not None:
            subs = [(b,) for b in members[::-1][: cfg.max_subsets]]
        else:
            dist = np.hypot(xy[:, 0] - xy[-1, 0], xy[:, 1] - xy[-1, 1])
            ok = [i for i in range(len(members) - 1)
                  if members[i].pose_id != newest.pose_id and dist[i] >= cfg.min_baseline]
            # partners of the newest: the one of largest baseline, then others spread
            # evenly over the candidate's history (its views from every part of the path)
            picks = [max(ok, key=lambda i: dist[i])] if ok else []
            if len(ok) > 1 and cfg.max_subsets > 1:
                spread = np.linspace(0, len(ok) - 1, cfg.max_subsets).round().astype(int)
                picks += [ok[j] for j in spread if ok[j] not in picks]
            subs = [(members[i], newest) for i in picks[: cfg.max_subsets]]
            if not subs:
                reasons[Refusal.SHORT_BASELINE] += 1
        options: list[_Option] = []
        for g, sub in enumerate(subs):
            if len(sub) > 1:
                pts = xy[[row[b.id] for b in sub]]
                gap = pts[:, None, :] - pts[None, :, :]
                if float(np.sqrt(np.max(np.sum(gap * gap, axis=-1)))) < cfg.min_baseline:
                    reasons[Refusal.SHORT_BASELINE] += 1
                    continue
            sols, method = self._solve(cml, ft, sub, x0)
            if method is InitMethod.NONE:  # no closed form: least squares over the given subset,
                if subsets is None:  # or over every member by default
                    sub = tuple(members)
                sols, method = self._solve(cml, ft, sub, x0, least_squares=True)
            if not sols:
                reasons[getattr(sols, "reason", None) or Refusal.NO_INITIAL_GUESS] += 1
                if method is InitMethod.LEAST_SQUARES:
                    break
                continue
            ms = [b.measurement for b in sub]
            views = xy[[row[b.id] for b in sub]]
            for init in sols:
                kappa = conditioning(init, ms, ft.conditioning_frame(init.x, views))
                if not np.isfinite(kappa) or kappa > cfg.max_condition:
                    reasons[Refusal.ILL_CONDITIONED] += 1
                    # keep it as a placeholder so its sibling is not taken as unique
                    options.append(_Option(sub, init, float("inf"), method, g))
                    continue
                options.append(_Option(sub, init, kappa, method, g))
            if method is InitMethod.LEAST_SQUARES:
                break
        for r, k in reasons.items():
            self.stats.subset_refusals[r.value] += k
        return options, reasons

    def _solve(
        self, cml: StepView, ft: FeatureType, sub: tuple[BufferedMeasurement, ...],
        x0: Array | None, least_squares: bool = False,
    ) -> tuple[Sequence[Initialization], InitMethod]:
        """Solutions of one subset and the :class:`InitMethod` (``NONE``: no closed form;
        the caller turns to least squares)."""
        state = cml.state
        poses = np.stack([state.x(b.pose_id) for b in sub])
        ms = [b.measurement for b in sub]
        if len(sub) == 1 and not least_squares:
            init = ft.initialize(poses[0], ms[0])
            return ([] if init is None else [init]), InitMethod.SINGLE
        if not least_squares:
            sols = multi_view_solutions(ft, poses, ms)
            if len(sols) or sols.reason is not None:
                return sols, InitMethod.CLOSED_FORM
            return Solutions(), InitMethod.NONE
        guesses = [np.asarray(x0, dtype=float)] if x0 is not None else self._guesses(cml, ft, sub)
        if not guesses:
            return Solutions(reason=Refusal.NO_INITIAL_GUESS), InitMethod.LEAST_SQUARES
        last: Sequence[Initialization] = Solutions(reason=Refusal.NO_INITIAL_GUESS)
        for g in guesses:
            last = least_squares_initialization(
                ft, poses, ms, g, max_evaluations=self.config.ls_max_evaluations,
                gate_probability=self.config.batch_gate_probability)
            if last:
                break
        return last, InitMethod.LEAST_SQUARES

    def _guesses(self, cml: StepView, ft: FeatureType,
                 sub: tuple[BufferedMeasurement, ...]) -> list[Array]:
        """Starting states for least squares: one-measurement inversions of members, else
        the closed-form solutions of the first pair of members from two poses."""
        state = cml.state
        for b in sub:
            init = ft.initialize(state.x(b.pose_id), b.measurement)
            if init is not None:
                return [np.asarray(init.x, dtype=float)]
        for i, a in enumerate(sub):
            for b in sub[i + 1:]:
                if a.pose_id == b.pose_id:
                    continue
                sols, _ = self._solve(cml, ft, (a, b), None)
                if len(sols):
                    return [np.asarray(s.x, dtype=float) for s in sols]
        return []

    @staticmethod
    def _sensor_xys(state: StateReader, members: Sequence[BufferedMeasurement]) -> Array:
        """World sensor positions ``(k, 2)`` of buffered measurements (current estimates)."""
        off = np.array([state.entity(b.pose_id).offset for b in members])
        poses = state.mean[off[:, None] + np.arange(3)]
        sensors = np.stack([b.measurement.sensor for b in members])
        if not np.any(sensors):
            return cast(Array, poses[:, :2].copy())
        return geo.compose(poses, sensors)[:, :2]

    # ---- choice: support by the other members, disambiguation, conditioning -------------
    def _choose(
        self, cml: StepView, ft: FeatureType, members: list[BufferedMeasurement],
        options: list[_Option], reasons: Counter[Refusal], strict: bool = False,
    ) -> tuple[_Option | None, Refusal | None]:
        """The option to initialize from, or None and the reason.

        Options are evaluated in order of condition number; each gets its support (its
        subset plus the other members jointly compatible with it). An option is valid when
        its support reaches ``min_measurements``, all the measurements it would use are
        still well conditioned at the refined estimate (:meth:`_Support.condition`), and it
        beats every alternative solution of its subset (the mirror intersection of two
        circles) by a likelihood ratio (:meth:`_separates` with label grouping, before any
        support test; :meth:`_beats` otherwise); if not, the candidate is ambiguous and
        waits. The valid option of largest support, then smallest condition number, wins;
        with label grouping the first (best conditioned) valid option that every member
        supports is taken at once.

        Without labels the choice must not duplicate a mapped feature; with ``strict``
        (seeds nobody vouches for: the geometric grouping) a closed-form choice must also
        stay well conditioned without either of its initializing measurements, and each
        of them must agree with the feature estimated from the accepted members alone.
        """
        cfg = self.config
        self._fits = {}  # the likelihood-ratio fits of sibling options, for this call
        self._separations = {}  # the same, with the solutions' separation (label grouping)
        usable = sorted((o for o in options if np.isfinite(o.condition)),
                        key=lambda o: o.condition)
        if not usable:
            reason = reasons.most_common(1)[0][0] if reasons else Refusal.TOO_FEW
            return None, reason
        groups: dict[int, list[_Option]] = {}
        for o in options:
            groups.setdefault(o.group, []).append(o)
        full = len(members)
        label_mode = self.grouping is Grouping.LABEL
        valid: list[_Option] = []
        ambiguous = ill = False
        for o in usable:
            siblings = [s for s in groups[o.group] if s is not o]
            if label_mode and not all(self._separates(cml, ft, o, s, members)
                                      for s in siblings):
                ambiguous = True  # told apart before any support test
                continue
            self._evaluate(cml, ft, o, members)
            if o.support < cfg.min_measurements:
                continue
            assert o.sup is not None
            if o.sup.condition() > cfg.max_condition_all:
                ill = True
                continue
            if not label_mode and not all(self._beats(cml, ft, o, s, members)
                                          for s in siblings):
                ambiguous = True
                continue
            if label_mode and o.support == full:
                return o, None  # best conditioned, with every member consistent
            valid.append(o)
        if not valid:
            if ambiguous:
                return None, Refusal.AMBIGUOUS
            return None, Refusal.ILL_CONDITIONED if ill else Refusal.TOO_FEW
        best = max(o.support for o in valid)
        choice = min((o for o in valid if o.support == best), key=lambda o: o.condition)
        if strict and choice.method is InitMethod.CLOSED_FORM:
            # a wrong seed (measurements of two features) can gather support along one of
            # them: the feature must stay determined without either seed, and each seed
            # must agree with the feature the supporters give
            assert choice.sup is not None
            if any(choice.sup.condition(b) > cfg.max_condition for b in choice.subset):
                return None, Refusal.ILL_CONDITIONED
            if not choice.sup.seeds_consistent(cfg.max_condition,
                                               max(cfg.refine_iterations, 3)):
                return None, Refusal.INCONSISTENT
        if not label_mode:
            if self._duplicate(cml, ft, choice):
                return None, Refusal.DUPLICATE
        return choice, None

    def _beats(self, cml: StepView, ft: FeatureType, o: _Option, alt: _Option,
               members: list[BufferedMeasurement]) -> bool:
        """Whether option ``o`` is clearly more likely than the alternative solution ``alt``
        of the same subset: ``alt`` must not explain more members, and both are fitted
        (robust Gauss-Newton, poses at their estimates) to the subset and every member
        compatible with either; ``o`` must have the lower cost by at least the one-dof
        chi-square quantile of ``batch_gate_probability`` (a likelihood-ratio test), unless
        both fits meet."""
        self._evaluate(cml, ft, alt, members)
        assert o.sup is not None and alt.sup is not None
        if alt.support > o.support:
            return False  # the alternative explains more of the buffer
        rows = sorted(set(o.sup.passing) | set(alt.sup.passing))
        if not rows:
            return False  # nothing but the subset: the solutions explain it equally
        key = frozenset((id(o), id(alt)))
        cached = self._fits.get(key)
        if cached is None:
            bs = [o.sup.members[k] for k in rows] + list(o.subset)
            steps = max(self.config.refine_iterations, 3)
            x_o, c_o, _ = o.sup.fit(bs, steps)
            x_a, c_a, _ = alt.sup.fit(bs, steps)
            gap = ft.wrap_state(x_a - x_o)
            assert o.hyp is not None
            try:
                meet = float(gap @ np.linalg.solve(o.hyp.Sff, gap)) < 1.0
            except np.linalg.LinAlgError:
                meet = False
            cached = self._fits[key] = ({id(o): c_o, id(alt): c_a}, meet)
        costs, meet = cached
        return meet or costs[id(alt)] - costs[id(o)] >= self._chi2(1)

    def _separates(self, cml: StepView, ft: FeatureType, o: _Option, alt: _Option,
                   members: list[BufferedMeasurement]) -> bool:
        """Label grouping (every member comes from the feature): whether option ``o`` is
        clearly more likely than the alternative solution ``alt`` of its subset -- both
        fitted (:func:`robust_fit`) to every member from their own first estimates and
        scored with the poses' uncertainty (:func:`pose_marginal_cost`), ``o`` with the
        lower cost by at least the one-dof chi-square quantile ``q`` of
        ``batch_gate_probability`` (a likelihood ratio of 27 at 0.99), unless the two
        fits meet (within one standard deviation of each other).

        The views must also be able to tell the solutions apart: the squared
        Mahalanobis distance between the two solutions' predicted measurements (pose and
        measurement uncertainty) must be at least ``min_separation * q``. Along a straight
        leg the mirror images predict nearly the same ranges, their cost gap is noise and
        the pose errors' sideways wander, and one 8.6 in favour of the mirror was seen
        with a separation of 7.3: the candidate waits for the turn."""
        key = frozenset((id(o), id(alt)))
        cached = self._separations.get(key)
        if cached is None:
            steps = max(self.config.refine_iterations, 3)
            x_o, c_o, A = robust_fit(cml.state, ft, members, o.init.x, steps)
            x_a, c_a, _ = robust_fit(cml.state, ft, members, alt.init.x, steps)
            gap = ft.wrap_state(x_a - x_o)
            meet = float(gap @ A @ gap) < 1.0
            # the likelihoods with the poses' uncertainty (robust costs if singular)
            m_o = pose_marginal_cost(cml.state, ft, members, x_o)
            m_a = pose_marginal_cost(cml.state, ft, members, x_a)
            if m_o is not None and m_a is not None:
                c_o, c_a = m_o, m_a
            # how far apart the two solutions' predictions are, in the same metric: the
            # cost gap the data can be expected to show when one of them is true
            sep = pose_marginal_cost(cml.state, ft, members, x_a, x_ref=x_o)
            distinct = sep is not None and sep >= self.config.min_separation * self._chi2(1)
            cached = self._separations[key] = ({id(o): c_o, id(alt): c_a}, meet, distinct)
        costs, meet, distinct = cached
        if meet:
            return True
        return distinct and costs[id(alt)] - costs[id(o)] >= self._chi2(1)

    def _evaluate(self, cml: StepView, ft: FeatureType, o: _Option,
                  members: list[BufferedMeasurement]) -> int:
        """Support of an option (its subset plus the members jointly compatible with it)."""
        if o.sup is None:
            used = {b.id for b in o.subset}
            others = [b for b in members if b.id not in used]
            o.hyp = _Hypothesis(cml.state, o.init, [b.pose_id for b in o.subset],
                                [b.measurement for b in o.subset])
            o.sup = _Support(cml.state, ft, o.hyp, others, self._chi2, o.subset,
                             self.config.refine_iterations)
            o.accepted = [others[k] for k in o.sup.accepted_rows]
            acc = set(o.sup.accepted_rows)
            o.rejected = [b for k, b in enumerate(others) if k not in acc]
        return o.support

    def _duplicate(self, cml: StepView, ft: FeatureType, o: _Option) -> bool:
        """True when the new feature is compatible with a mapped feature of its type (the
        difference inside the chi-square gate of ``dim`` dof, cross-covariances included)."""
        state = cml.state
        hyp = o.hyp
        assert hyp is not None
        feats = [e for e in state.features() if e.ftype == ft.name]
        if not feats:
            return False
        d = hyp.x.size
        idx = np.array([np.arange(e.offset, e.offset + d) for e in feats])  # (F, d)
        X = state.mean[idx]
        D = ft.wrap_state(hyp.x[None, :] - X)
        Pjj = state.cov_at(idx[:, :, None], idx[:, None, :])
        Cfj = np.moveaxis(hyp.cross[:, idx], 1, 0)  # (F, d, d)
        C = hyp.Sff[None] + Pjj - Cfj - np.swapaxes(Cfj, 1, 2)
        try:
            sol = np.linalg.solve(C, D[..., None])[..., 0]
        except np.linalg.LinAlgError:
            return False
        d2 = np.einsum("fd,fd->f", D, sol)
        return bool(np.any(d2 <= self._chi2(d)))

    # ---- commit: add the feature, batch update, release ---------------------------------
    def _commit(self, view: StepView, ft: FeatureType, o: _Option) -> Decisions[InitOutcome]:
        accepted = o.accepted or []
        rejected = o.rejected or []
        used = list(o.subset) + accepted
        poses = {b.pose_id for b in used}
        info: dict[str, Any] = {
            "initialization": "delayed",
            "initialized_step": view.step,
            "initialized_time": view.time,
            "first_seen_step": min(b.step for b in used),
            "n_measurements": len(used),
            "n_poses": len(poses),
            "n_initializing": len(o.subset),
            "n_batch": len(accepted),
            "pose_steps": sorted({self._pose_step.get(b.pose_id, b.step) for b in used}),
            "condition": o.condition,
            "method": o.method.value,
        }
        # the feature (equations 5-6) and one batch update with the accepted members
        fid = yield NewFeature(
            ft, o.init, tuple(b.measurement for b in o.subset),
            tuple(b.pose_id for b in o.subset), info=info,
            batch=tuple(BatchPairing(b.measurement, b.pose_id) for b in accepted),
            iterations=self.config.batch_iterations,
            start=o.sup.x_lin if o.sup is not None else None)
        assert fid is not None
        for b in used:
            self._drop(b.id, None)
        if self.grouping is Grouping.LABEL:
            for b in rejected:
                self._drop(b.id, Refusal.BATCH_REJECTED)
        self.stats.features_initialized += 1
        self.stats.batch_updated_measurements += len(accepted)
        log.debug("feature %d (%s) from %d measurements at %d poses, condition %.3g",
                  fid, ft.name, len(used), len(poses), o.condition)
        return InitOutcome(fid, None, o.condition, tuple(b.id for b in o.subset),
                           tuple(b.id for b in accepted),
                           tuple(b.id for b in rejected))

    # ---- diagnostics -------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """Figures for ``summary.json``."""
        s = self.stats
        return {
            "trajectory_states_max": s.trajectory_states_max,
            "features_initialized_delayed": s.features_initialized,
            "trajectory_states_added": s.trajectory_states_added,
            "trajectory_states_evicted": s.trajectory_states_evicted,
            "measurements_buffered": s.measurements_buffered,
            "batch_updated_measurements": s.batch_updated_measurements,
            "buffered_max": s.buffered_max,
            "delayed_refusals": dict(sorted(s.refusals.items())),
            "ambiguities_deferred": s.ambiguities_deferred,
            "ambiguities_resolved": s.ambiguities_resolved,
        }


def _nis(S: Array, nu: Array) -> float | None:
    """``nu^T S^-1 nu`` by Cholesky, or None when ``S`` is not positive definite."""
    return mahalanobis_squared(S, nu)


def multi_view_solutions(
    ft: FeatureType, poses: Array, measurements: Sequence[Measurement]
) -> Solutions:
    """Every closed-form solution of ``ft``'s multi-view inverse model from robot (or
    trajectory-state) poses: :meth:`~cmlkernel.feature.FeatureType.invert_multi_solutions`
    at the sensor poses ``x_i (+) s_i``, with the chain rule through the sensor mountings
    so that ``G_poses`` are w.r.t. the robot poses (paper 001, section 4, eq. 11).

    Args:
        ft: the feature type.
        poses: ``(k, 3)`` robot poses at which the measurements were taken.
        measurements: the ``k`` measurements (their ``sensor`` is the mounting).

    Returns:
        :class:`~cmlkernel.multiview.Solutions`; empty without a reason when the type has
        no closed form for these measurements (least squares is the fallback).
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    sensors = np.stack([m.sensor for m in measurements])
    sp, J_pose, _ = geo.compose(poses, sensors, jacobians=True)
    sols = ft.invert_multi_solutions(sp, measurements)
    chained = [Initialization(s.x, tuple(g @ J for g, J in zip(s.G_poses, J_pose, strict=True)),
                              s.G_measurements) for s in sols]
    return Solutions(chained, getattr(sols, "reason", None))


def iterated_update(ekf: Ekf, pairings: Sequence[Pairing], iterations: int = 5,
                    tol: float = 1e-6, start: Mapping[int, Array] | None = None) -> UpdateResult:
    """One joint update with ``pairings``, relinearized until it settles (iterated EKF).

    The batch update of a new feature applies many measurements at once to a feature whose
    first estimate came from two of them; linearizing only there leaves a bias when the
    feature is close to the robot's path. The iterated EKF (Gauss-Newton on the measurement
    model with the prior ``(x, P)``) evaluates the Jacobians ``H_i`` and predictions at the
    current iterate ``x_i``:

        x_{i+1} = x + K_i (z - h(x_i) - H_i (x - x_i)),   K_i = P H_i^T (H_i P H_i^T + R)^-1,

    and updates the covariance with the last ``H_i``. With ``iterations = 1`` (or a
    linearization other than ``standard``) this is the ordinary EKF update.

    Args:
        ekf: the filter.
        pairings: the measurements with their features and pose entities.
        iterations: at most this many linearizations.
        tol: stop when an iterate moves less than this (state units).
        start: first linearization point of some entities (``{id: block}``), e.g. a
            refined estimate of the new feature; the others start at their estimates.

    Returns:
        the :class:`~cmlkernel.ekf.UpdateResult` of the final update (its innovation is
        the linearized one, ``z - h(x_i) - H_i (x - x_i)``).
    """
    if iterations <= 1 or ekf.linearization is not Linearization.STANDARD or not pairings:
        return ekf.update(pairings)
    s = ekf.state
    x_bar = s.mean.copy()
    x_i = x_bar
    angle = np.zeros(s.n, dtype=bool)
    angle[s.angle_indices] = True
    if start:
        x_i = x_bar.copy()
        for eid, block in start.items():
            x_i[s.slice(eid)] = block
    lin, r = _linearize_at(ekf, pairings, x_bar, x_i, angle)
    for _ in range(iterations - 1):
        PHt, S = ekf.innovation_covariance(lin)
        try:
            step = PHt @ np.linalg.solve(S, r)
        except np.linalg.LinAlgError:
            break
        x_next = x_bar + step
        x_next[angle] = geo.wrap_angle(x_next[angle])
        delta = x_next - x_i
        delta[angle] = geo.wrap_angle(delta[angle])
        x_i = x_next
        lin, r = _linearize_at(ekf, pairings, x_bar, x_i, angle)
        if float(np.max(np.abs(delta))) < tol:
            break
    return ekf.update_linearized(Linearized(r, lin.H, lin.cols, lin.R, lin.rows), pairings)


def _linearize_at(ekf: Ekf, pairings: Sequence[Pairing], x_bar: Array, x_i: Array,
                  angle: NDArray[np.bool_]) -> tuple[Linearized, Array]:
    """The linearization of ``pairings`` at ``x_i`` and the iterated-EKF innovation
    ``z - h(x_i) - H (x_bar - x_i)`` (predicted at ``x_i``; the state is not written)."""
    s = ekf.state
    if x_i is x_bar:
        lin = linearize_pairings(s, pairings)
        return lin, lin.nu
    lin = linearize_pairings(s, pairings, mean=x_i)
    diff = x_bar[lin.cols] - x_i[lin.cols]
    a = angle[lin.cols]
    diff[a] = geo.wrap_angle(diff[a])
    return lin, lin.nu - lin.H @ diff
