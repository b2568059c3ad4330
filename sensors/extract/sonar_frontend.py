"""The sonar front end: ring firings -> range returns, and Hough grouping of the returns
nobody explains into candidate features for delayed mapping (paper 001, sections 3-4).

Sonar CML works as follows.

1. Each firing of the ring (:class:`~sensors.sonar.SonarRing`) becomes one range-only
   measurement per valid return (:meth:`SonarFrontEnd.measurements`), carrying the beam
   width and a margin, so that the line and point features pre-gate it by the beam.
2. The filter pairs returns with mapped features by joint compatibility (JCBB) and updates.
3. The returns left unpaired are buffered by the delayed initializer
   (:class:`cmlkernel.delayed.DelayedInitializer`) with the trajectory state (a copy of the
   robot pose in the state) they were taken from.
4. Every ``every`` new trajectory states this front end -- the initializer's candidate
   source -- runs the Hough perceptual grouping (:func:`sensors.extract.hough.hough_group`)
   over the buffered returns of the newest ``hough.batch_positions`` trajectory states,
   with the transducer poses taken from the *current* estimates of those states. Each line
   or point hypothesis, whose returns come from several trajectory states, becomes a
   :class:`~cmlkernel.delayed.Candidate`: the feature type, the returns that voted, the
   hypothesis as the starting state, and two initializing subsets -- three returns spread
   along the feature, and all of them. The initializer keeps the better-conditioned
   initialization that the most returns support, adds the feature with the cross-
   covariances of every trajectory state used, batch-updates with the rest of the set
   that passes the joint chi-square test, and releases the trajectory states no buffered
   return refers to any more.

A hypothesis is passed on only when its returns constrain it well, in physical terms: the
feet of a line's returns span ``min_line_extent`` along the line, and a point's range
Jacobian (the unit vectors from its transducers, whitened by the range noise) has a
condition number of at most ``max_point_condition`` -- the paper's "well-conditioned"
rule, for a state in metres. (The delayed initializer's own condition number of a line
in ``(rho, theta)`` grows with the line's distance from the map origin, so sonar
scenarios raise ``delayed.max_condition`` and rely on this screen.)

First echo: a ring reports the *nearest* echo in each beam. A return that the association
paired with a point feature while another mapped point lies inside the same beam clearly
nearer (by three range standard deviations) cannot have come from the farther one (the
nearer corner would have answered first); the front end's review of the association
(:meth:`SonarFrontEnd.review`, ``first_echo``; :func:`first_echo`) leaves such a return
unpaired. (Lines are not used as occluders: a mapped wall's
extent spans the doors in it.)

Free space: the robot cannot drive through a wall nor over a corner. A line feature whose
mapped extent (lengthened by the ring radius at each end) crosses the robot's estimated
path, or a point feature within the ring radius of it, is removed from the map
(``prune_free_space``): such features come from returns that fit them by chance (a corner
far ahead fits a line across the corridor). Each step the newest piece of the path is
tested against every feature, and a feature that is new or whose extent has grown is
tested against the whole path so far (the positions as estimated when the robot was
there).

The front end is a :class:`cmlkernel.stages.FrontEnd`, given to the pipeline at
construction (``Cml(..., front_ends=[front_end])``, which needs ``initialization:
delayed``): it reviews the association (first echo), names the features the path rules
out (free space) and groups the buffered returns into candidates; the pipeline applies
what it decides. It keeps the rings it turned into measurements
(:attr:`SonarFrontEnd.rings`) for the plots of raw returns over the map
(:mod:`sensors.sonar_outputs`).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.association.compatibility import joint_nis
from cmlkernel.config import require
from cmlkernel.stages import Associator, FilterReader, Removal, StepView
from cmlkernel.types import Measurement, MeasurementKind
from sensors.extract.hough import HoughConfig, HoughHypothesis, HypothesisKind, hough_group
from sensors.sonar import SonarRing, SonarRingModel

if TYPE_CHECKING:
    from cmlkernel.association.base import Hypothesis
    from cmlkernel.delayed import BufferView, Candidate

Array = NDArray[np.float64]

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: feature type of each hypothesis kind
FEATURE_OF = {HypothesisKind.LINE: "line", HypothesisKind.POINT: "point"}


@dataclass(frozen=True)
class SonarFrontEndConfig:
    """Sonar front-end options (the scenario's ``frontend`` key of a ``sonar_ring``).

    Attributes:
        hough: the grouping parameters; ``hough.batch_positions`` is the number of newest
            trajectory states whose buffered returns make one batch (about 20).
        every: run the grouping once this many new trajectory states have been added
            since the last run (batches overlap when it is below ``batch_positions``).
        beam_margin_deg: margin (deg) each side of a beam within which a mapped feature
            may have answered; the features' beam pre-gates read it from the returns.
        min_line_extent: least spread (m) of the feet of a line hypothesis's returns
            along the line.
        max_point_condition: largest condition number (>= 1) of a point hypothesis's
            whitened range Jacobian (10: the bearings to its transducers spread over
            about 20 deg; returns taken moving straight towards a point do not fix it).
        subset_size: returns in the spread initializing subset.
        prune_free_space: remove features the robot's estimated path runs through.
        first_echo: refuse pairings of returns with points that a nearer mapped point in
            the same beam would have hidden (:class:`FirstEchoAssociator`).
        keep_rings: keep the rings turned into measurements (for the plots).
    """

    hough: HoughConfig = field(default_factory=HoughConfig)
    every: int = 5
    beam_margin_deg: float = 5.0
    min_line_extent: float = 0.4
    max_point_condition: float = 10.0
    subset_size: int = 3
    prune_free_space: bool = True
    first_echo: bool = True
    spread_subsets: bool = False
    keep_rings: bool = True

    def __post_init__(self) -> None:
        require(isinstance(self.every, int) and self.every >= 1, "every",
                f"must be an integer >= 1, got {self.every!r}")
        require(0 <= self.beam_margin_deg < 90, "beam_margin_deg",
                f"must be in [0, 90), got {self.beam_margin_deg}")
        require(self.min_line_extent >= 0, "min_line_extent", "must be >= 0 m")
        require(self.max_point_condition >= 1, "max_point_condition", "must be >= 1")
        require(isinstance(self.subset_size, int) and self.subset_size >= 2, "subset_size",
                f"must be an integer >= 2, got {self.subset_size!r}")


@dataclass(frozen=True, eq=False)
class RingRecord:
    """The valid returns of one firing as the filter got them: the step they were taken
    at, time (s), transducer indices ``(k,)``, ranges ``(k,)`` (m), transducer poses on
    the robot ``(k, 3)``, beam width (rad) and simulated labels (or None)."""

    step: int
    time: float
    transducers: NDArray[np.intp]
    ranges: Array
    mounts: Array
    beam_width: float
    labels: tuple[int | None, ...]


@dataclass
class SonarFrontEndStats:
    """Counters of a run (``summary.json`` gets :meth:`SonarFrontEnd.summary`)."""

    rings: int = 0
    returns: int = 0
    groupings: int = 0
    grouped_returns: int = 0
    hypotheses: Counter[str] = field(default_factory=Counter)
    screened: Counter[str] = field(default_factory=Counter)
    pruned: Counter[str] = field(default_factory=Counter)
    hidden: int = 0
    grouping_ms: list[float] = field(default_factory=list)


def _is_sonar(m: Measurement) -> bool:
    return m.kind == MeasurementKind.RANGE and "beam_width" in (m.attrs or {})


class SonarFrontEnd:
    """Turns ring firings into range returns and groups unexplained returns (see module);
    a :class:`cmlkernel.stages.FrontEnd` of the pipeline.

    Args:
        model: the ring (noise, range limits, and the layout of rings that carry none).
        config: :class:`SonarFrontEndConfig`.
        sensor_id: only buffered returns of this sensor are grouped (None: every sonar
            return).
    """

    def __init__(self, model: SonarRingModel, config: SonarFrontEndConfig | None = None,
                 sensor_id: str | None = None):
        self.model = model
        self.config = config or SonarFrontEndConfig()
        self.sensor_id = sensor_id
        self.rings: list[RingRecord] = []
        self.stats = SonarFrontEndStats()
        self._states_seen: set[int] = set()
        self._new_states = 0
        self._path = np.empty((256, 2))  # estimated robot positions, one per step
        self._n_path = 0
        self._checked: dict[int, Array | None] = {}  # extent when last tested on the path

    # ---- returns -----------------------------------------------------------------------
    @property
    def beam_margin(self) -> float:
        """The beam margin (rad)."""
        return float(np.deg2rad(self.config.beam_margin_deg))

    def measurements(self, ring: SonarRing, step: int = 0) -> list[Measurement]:
        """The valid returns of ``ring`` (taken at filter step ``step``) as range-only
        measurements (:meth:`sensors.sonar.SonarRing.measurements` with this front end's
        beam margin); the ring is kept for the plots."""
        ms = ring.measurements(self.model, self.beam_margin)
        self.stats.rings += 1
        self.stats.returns += len(ms)
        if self.config.keep_rings and ms:
            idx = np.array([m.attrs["transducer"] for m in ms], dtype=np.intp)
            self.rings.append(RingRecord(
                int(step), float(ring.time), idx, np.array([m.z[0] for m in ms]),
                np.stack([m.sensor for m in ms]), float(ms[0].attrs["beam_width"]),
                tuple(m.label for m in ms)))
        return ms

    # ---- pipeline stage ----------------------------------------------------------------
    #: groups buffered returns into candidates (the pipeline needs initialization: delayed)
    groups_measurements = True

    def review(self, view: StepView, measurements: Sequence[Measurement],
               hypothesis: Hypothesis) -> Hypothesis:
        """The association's hypothesis without the pairings the first echo rules out
        (``first_echo``; see the module)."""
        if not self.config.first_echo:
            return hypothesis
        return first_echo(view, measurements, hypothesis, stats=self.stats)

    def removals(self, view: StepView) -> Removal | None:
        """The features the robot's estimated path runs through (``prune_free_space``)."""
        if not self.config.prune_free_space:
            return None
        gone = self.prune_free_space(view)
        return Removal(tuple(gone), "free space") if gone else None

    def candidates(self, view: StepView, buffer: BufferView,
                   fresh: Sequence[int]) -> list[Candidate]:
        """Candidates for this step: the Hough hypotheses of the newest batch, when
        ``every`` new trajectory states have been added since the last grouping."""
        states = buffer.trajectory_states
        for pid in states:
            if pid not in self._states_seen:
                self._states_seen.add(pid)
                self._new_states += 1
        self._states_seen.intersection_update(states)
        if self._new_states < self.config.every:
            return []
        self._new_states = 0
        return self.group(view, buffer, states[-self.config.hough.batch_positions:])

    def group(self, view: StepView, buffer: BufferView,
              pose_ids: Sequence[int]) -> list[Candidate]:
        """Group the buffered sonar returns taken at the trajectory states ``pose_ids``
        and turn the hypotheses that pass the geometric screen into candidates."""
        import time

        from cmlkernel.delayed import Candidate

        t0 = time.perf_counter()
        wanted = set(pose_ids)
        batch = [b for b in buffer.buffer.values()
                 if b.pose_id in wanted and _is_sonar(b.measurement)
                 and (self.sensor_id is None or b.measurement.sensor_id == self.sensor_id)]
        if len(batch) < min(self.config.hough.line_votes, self.config.hough.point_votes):
            return []
        state = view.state
        off = np.array([state.entity(b.pose_id).offset for b in batch])
        poses = state.mean[off[:, None] + np.arange(3)]
        mounts = np.stack([b.measurement.sensor for b in batch])
        sp = geo.compose(poses, mounts)
        r = np.array([b.measurement.z[0] for b in batch])
        w = np.array([float(b.measurement.attrs["beam_width"]) for b in batch])
        sig = np.sqrt(np.array([b.measurement.R[0, 0] for b in batch]))
        pos = np.array([b.pose_id for b in batch])
        hyps = hough_group(sp, r, w, pos, self.config.hough, sigma=sig)
        out: list[Candidate] = []
        for h in hyps:
            kind = h.kind.value
            self.stats.hypotheses[kind] += 1
            reason = self._screen(h, sp, sig)
            if reason is not None:
                self.stats.screened[reason] += 1
                continue
            ids = tuple(batch[i].id for i in h.members)
            subsets: tuple[tuple[int, ...], ...] = (ids,)
            if h.kind is HypothesisKind.LINE and self.config.spread_subsets:
                subsets = (tuple(batch[i].id for i in self._spread_subset(h, sp)), ids)
            out.append(Candidate(view.feature_type(FEATURE_OF[h.kind]), ids,
                                 x0=np.asarray(h.params, dtype=float), subsets=subsets))
            self.stats.grouped_returns += len(ids)
        self.stats.groupings += 1
        self.stats.grouping_ms.append((time.perf_counter() - t0) * 1e3)
        log.debug("sonar grouping over %d returns: %d hypotheses, %d candidates",
                  len(batch), len(hyps), len(out))
        return out

    # ---- free space --------------------------------------------------------------------
    def prune_free_space(self, view: StepView) -> list[int]:
        """The features that the robot's estimated path runs through (see the module), to
        remove; the robot's position is added to the path."""
        state = view.state
        if self._n_path == self._path.shape[0]:  # grow the path buffer by doubling
            self._path = np.concatenate([self._path, np.empty_like(self._path)])
        self._path[self._n_path] = state.robot[:2]
        self._n_path += 1
        if self._n_path < 2:
            return []
        path = self._path[:self._n_path]
        whole = (path[:-1], path[1:])
        newest = (path[-2:-1], path[-1:])
        rad = self.model.radius
        gone: list[tuple[int, str]] = []
        checked: dict[int, Array | None] = {}
        points = [e for e in state.features() if e.ftype == "point"]
        if points:
            X = state.mean[np.array([e.offset for e in points])[:, None] + np.arange(2)]
            near = _point_segment_distance(X, path[-2], path[-1]) < rad
            for e, x, hit in zip(points, X, near, strict=True):
                if not hit and e.id not in self._checked:  # new: the whole path so far
                    hit = bool(np.any(_point_segment_distance(x, *whole) < rad))
                if hit:
                    gone.append((e.id, "point"))
                else:
                    checked[e.id] = None
        for e in state.features():
            if e.ftype != "line" or e.extent is None:
                continue
            ext = np.asarray(e.extent, dtype=float)
            seen = self._checked.get(e.id)
            a, b = newest if seen is not None and np.array_equal(seen, ext) else whole
            p, q = ext
            d = q - p
            n = float(np.hypot(d[0], d[1]))
            th = float(state.mean[e.offset + 1])
            u = d / n if n > 0 else np.array([-np.sin(th), np.cos(th)])
            if np.any(_segments_cross(a, b, p - rad * u, q + rad * u)):
                gone.append((e.id, "line"))
            else:
                checked[e.id] = ext
        self._checked = checked
        if gone:
            for _, kind in gone:
                self.stats.pruned[kind] += 1
            log.debug("free space: removed features %s", [fid for fid, _ in gone])
        return [fid for fid, _ in gone]

    # ---- screening ---------------------------------------------------------------------
    def _screen(self, h: HoughHypothesis, sp: Array, sig: Array) -> str | None:
        """Why a hypothesis is too poorly constrained to initialize (None: it is not)."""
        P = sp[h.members]
        if h.kind is HypothesisKind.LINE:
            a = _along(h.params, P[:, :2])
            if float(a.max() - a.min()) < self.config.min_line_extent:
                return "line_extent"
            return None
        if point_condition(h.params, P[:, :2], sig[h.members]) > self.config.max_point_condition:
            return "point_condition"
        return None

    def _spread_subset(self, h: HoughHypothesis, sp: Array) -> NDArray[np.intp]:
        """Members (indices into the batch) spread along the feature: the extremes and
        evenly spaced ones between, by position along a line or bearing from a point."""
        P = sp[h.members]
        key = (_along(h.params, P[:, :2]) if h.kind is HypothesisKind.LINE
               else geo.wrap_angle(_bearings(h.params, P[:, :2]) - _mean_angle(
                   _bearings(h.params, P[:, :2]))))
        order = np.argsort(key, kind="stable")
        n = min(self.config.subset_size, order.size)
        picks = np.unique(np.round(np.linspace(0, order.size - 1, n)).astype(int))
        return cast(NDArray[np.intp], np.asarray(h.members)[order[picks]])

    # ---- diagnostics -------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        """Figures for ``summary.json``."""
        s = self.stats
        ms = np.asarray(s.grouping_ms)
        return {
            "sonar_rings": s.rings,
            "sonar_returns": s.returns,
            "sonar_groupings": s.groupings,
            "sonar_grouped_returns": s.grouped_returns,
            "sonar_hypotheses": dict(sorted(s.hypotheses.items())),
            "sonar_screened": dict(sorted(s.screened.items())),
            "sonar_pruned": dict(sorted(s.pruned.items())),
            "sonar_hidden_pairings": s.hidden,
            "sonar_grouping_ms_median": float(np.median(ms)) if ms.size else float("nan"),
        }


def first_echo(ekf: FilterReader, measurements: Sequence[Measurement], hyp: Hypothesis,
               n_sigma: float = 3.0, stats: SonarFrontEndStats | None = None) -> Hypothesis:
    """``hyp`` with a pairing of a sonar return with a point feature kept only when no
    other mapped point lies inside the return's beam (the bare beam, no margin) nearer
    than the paired one by ``n_sigma`` range standard deviations (see the module). The
    joint NIS is recomputed for the pairings kept; the refused returns are unpaired (and
    may be buffered for new features); ``stats.hidden`` counts them."""
    state = ekf.state
    pts = [e for e in state.features() if e.ftype == "point"]
    if len(pts) < 2 or not hyp.pairings:
        return hyp
    P = state.mean[np.array([e.offset for e in pts])[:, None] + np.arange(2)]
    row = {e.id: k for k, e in enumerate(pts)}
    robot = state.robot
    keep, hidden = [], []
    for p in hyp.pairings:
        m = p.measurement
        k = row.get(p.feature_id)
        if k is None or p.pose_id is not None or not _is_sonar(m):
            keep.append(p)
            continue
        s = geo.compose(robot, m.sensor)
        d = P - s[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        b = geo.wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - s[2])
        inside = np.abs(b) <= 0.5 * float(m.attrs["beam_width"])
        inside[k] = False
        if np.any(inside & (r < r[k] - n_sigma * float(np.sqrt(m.R[0, 0])))):
            hidden.append(p)
        else:
            keep.append(p)
    if not hidden:
        return hyp
    if stats is not None:
        stats.hidden += len(hidden)
    index = {id(m): i for i, m in enumerate(measurements)}
    gone = {index[id(p.measurement)] for p in hidden}
    nis, dof = joint_nis(ekf, keep) if keep else (0.0, 0)
    return replace(
        hyp, pairings=tuple(keep), unpaired=tuple(sorted(set(hyp.unpaired) | gone)),
        joint_nis=float(nis), dof=int(dof))


class FirstEchoAssociator:
    """Wraps an associator with the :func:`first_echo` review of its hypotheses (for an
    associator used on its own; in the pipeline the sonar front end reviews).

    Args:
        inner: the associator, e.g. JCBB.
        stats: counters to add the refused pairings to (``hidden``).
        n_sigma: how much nearer (in range standard deviations) the hiding point must be.
    """

    def __init__(self, inner: Associator, stats: SonarFrontEndStats | None = None,
                 n_sigma: float = 3.0):
        self.inner = inner
        self.stats = stats
        self.n_sigma = n_sigma

    def associate(self, ekf: FilterReader, measurements: Sequence[Measurement],
                  candidates: Sequence[int] | None = None) -> Hypothesis:
        hyp = self.inner.associate(ekf, measurements, candidates)
        return first_echo(ekf, measurements, hyp, self.n_sigma, self.stats)


def _segments_cross(a: Array, b: Array, p: Array, q: Array) -> NDArray[np.bool_]:
    """Which of the segments ``a``-``b`` (endpoints ``(k, 2)``) cross the segment
    ``p``-``q`` (points ``(2,)``); ``(k,)``."""
    def side(o: Array, s: Array, t: Array) -> Array:
        return (s[..., 0] - o[..., 0]) * (t[..., 1] - o[..., 1]) - \
            (s[..., 1] - o[..., 1]) * (t[..., 0] - o[..., 0])

    d1, d2 = side(p, q, a), side(p, q, b)
    d3, d4 = side(a, b, p), side(a, b, q)
    return (d1 * d2 < 0) & (d3 * d4 < 0)


def _point_segment_distance(x: Array, a: Array, b: Array) -> Array:
    """Distances (m) from points ``x`` to segments ``a``-``b``, all ``(..., 2)`` broadcast
    against each other (one point against many segments, many points against one)."""
    d = b - a
    dd = np.sum(d * d, axis=-1)
    s = np.clip(np.sum((x - a) * d, axis=-1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    e = x - (a + s[..., None] * d)
    return cast(Array, np.hypot(e[..., 0], e[..., 1]))


def _along(line: Array, pts: Array) -> Array:
    """Coordinates (m) of points ``(k, 2)`` along a line ``(rho, theta)``."""
    return cast(Array, pts @ np.array([-np.sin(line[1]), np.cos(line[1])]))


def _bearings(point: Array, pts: Array) -> Array:
    """Bearings (rad) from ``point`` to points ``(k, 2)``."""
    d = pts - np.asarray(point, dtype=float)[:2]
    return cast(Array, np.arctan2(d[:, 1], d[:, 0]))


def point_condition(point: Array, sensors: Array, sigma: Array) -> float:
    """Condition number of the whitened range Jacobian of a point ``(2,)`` seen from
    sensor positions ``(k, 2)`` with range stds ``(k,)`` (m): rows ``u_i / sigma_i``,
    ``u_i`` the unit vector from sensor ``i`` to the point (``inf`` when singular)."""
    d = np.asarray(point, dtype=float)[:2] - sensors
    u = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
    sv = np.linalg.svd(u / sigma[:, None], compute_uv=False)
    return float(sv[0] / sv[-1]) if sv.size == 2 and sv[-1] > 1e-12 * sv[0] else float("inf")


def _mean_angle(a: Array) -> float:
    return float(np.arctan2(np.mean(np.sin(a)), np.mean(np.cos(a))))


