"""Local maps and their joining into one global map (paper 001, section 5; Tardos, Neira,
Newman & Leonard 2002; divide and conquer: Paz, Tardos & Neira 2008).

The filter's state is the *current local map*: the robot and the features seen since the
map began, in the map's base frame. When the map reaches a bound (``max_features``
features, or ``max_distance`` metres travelled by the robot estimate) it is closed: kept,
with its covariance, as a finished map, and the state restarts with the robot at the
origin of the next base (the robot's pose at the close) with zero covariance. Every local
map therefore holds only its own measurements; maps are independent, and each map's
robot is the transformation to the next map's base.

Finished maps are joined (:mod:`cmlkernel.mapjoin`) in one of two orders:

* ``sequential`` -- each closed map is joined into the global map at once (a join costs
  O(n^2) in the global map's size, so a run costs O(n^3) over its maps);
* ``divide_and_conquer`` -- maps wait on a stack; whenever the newest two hold as many
  local maps each, they are joined (a binary counter: joins of maps of equal size), which
  keeps the total cost of joining O(n^2) amortized.

:meth:`LocalMaps.joined` gives the joined map of everything so far (the finished maps and
a copy of the current local map) without changing what the run goes on with. The robot's
pose in the global frame is its local pose compounded onto the current map's base
(independent pieces, so the covariances add through the Jacobians): the robot of the
finished maps joined, which for divide and conquer (finished maps not yet joined with
each other) comes from a join of their marginal maps over the features they may share
(:meth:`LocalMaps.base`), computed when a map closes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import Enum, unique
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from cmlkernel import geometry as geo
from cmlkernel.config import require
from cmlkernel.consistency import chi2_bound
from cmlkernel.errors import CmlError
from cmlkernel.feature import get_feature_type
from cmlkernel.linalg import symmetrized
from cmlkernel.mapjoin import NODE_BUDGET, join, marginal_map
from cmlkernel.state import EntityKind, State

Array = NDArray[np.float64]


@unique
class Joining(str, Enum):
    SEQUENTIAL = "sequential"
    DIVIDE_AND_CONQUER = "divide_and_conquer"


@dataclass
class SubmapConfig:
    """Local-map options (the scenario's ``filter.submaps`` key).

    Attributes:
        max_features: close the local map when it holds this many features (0: no bound).
        max_distance: close it when the robot has travelled this far in it (m; 0: no
            bound).
        joining: ``sequential`` or ``divide_and_conquer``.
        gate_probability: probability of the individual and joint chi-square tests that
            find the features two maps share.
        node_budget: interpretation-tree nodes a between-maps search may visit.
    """

    max_features: int = 0
    max_distance: float = 0.0
    joining: Joining = Joining.SEQUENTIAL
    gate_probability: float = 0.999
    node_budget: int = NODE_BUDGET

    def __post_init__(self) -> None:
        try:
            self.joining = Joining(self.joining)
        except ValueError:
            allowed = ", ".join(m.value for m in Joining)
            require(False, "joining", f"must be one of {allowed}; got {self.joining!r}")
        require(self.max_features >= 0, "max_features", f"must be >= 0, got {self.max_features}")
        require(self.max_distance >= 0, "max_distance", f"must be >= 0, got {self.max_distance}")
        require(self.max_features > 0 or self.max_distance > 0, "max_features",
                "a local map needs a bound: max_features > 0 or max_distance > 0")
        require(0 < self.gate_probability < 1, "gate_probability", "must be in (0, 1)")
        require(self.node_budget >= 1, "node_budget", "must be >= 1")


@dataclass
class _Finished:
    """A finished (possibly already joined) map and how many local maps it holds."""

    state: State
    count: int


@dataclass
class SubmapStats:
    """Counts of a run: local maps made, joins, their total time and the shared features
    they fused."""

    submaps: int = 1
    joins: int = 0
    join_ms_total: float = 0.0
    shared_features_fused: int = 0
    budget_hits: int = 0
    join_cpu_ms_total: float = 0.0
    #: joins of marginal maps for the on-line base of divide and conquer (not counted in
    #: ``joins``) and their CPU time
    online_joins: int = 0
    online_cpu_ms_total: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"submaps": self.submaps, "joins": self.joins,
                "join_ms_total": self.join_ms_total,
                "shared_features_fused": self.shared_features_fused}


@dataclass
class LocalMaps:
    """The finished maps of a run and the bookkeeping of the current one.

    Args:
        config: the bounds and the joining order.
    """

    config: SubmapConfig
    stats: SubmapStats = field(default_factory=SubmapStats)
    finished: list[_Finished] = field(default_factory=list)
    distance: float = 0.0
    _last_xy: Array | None = None
    _base: tuple[Array, Array] | None = None
    _joined: tuple[tuple[int, int], State] | None = None

    def full(self, state: State) -> bool:
        """Account the robot's motion in the local map since the last call; whether the
        map has reached a bound (checked before each step)."""
        xy = state.robot[:2]
        if self._last_xy is not None:
            self.distance += float(np.hypot(*(xy - self._last_xy)))
        self._last_xy = xy.copy()
        cfg = self.config
        if cfg.max_distance > 0 and self.distance >= cfg.max_distance:
            return True
        if cfg.max_features > 0:
            count = sum(1 for e in state if e.kind is EntityKind.FEATURE)
            return count >= cfg.max_features
        return False

    def close(self, state: State) -> None:
        """Keep the current local map (a compact copy) and restart ``state`` as the next
        one, its base at the robot's pose."""
        other = [e for e in state if e.kind not in (EntityKind.ROBOT, EntityKind.FEATURE)]
        if other:
            raise CmlError(f"a local map cannot close while the state holds "
                           f"{other[0].kind.value} entities")
        self.finished.append(_Finished(state.snapshot(), 1))
        self.stats.submaps += 1
        self._reduce()
        state.restart(np.zeros(3), np.zeros((3, 3)))
        self.distance = 0.0
        self._last_xy = state.robot[:2].copy()
        self._base = None
        self.base()  # within the step that closed the map

    def _join(self, a: State, b: State) -> State:
        joined, js = join(a, b, self.config.gate_probability, self.config.node_budget)
        self.stats.joins += 1
        self.stats.join_ms_total += js.ms
        self.stats.join_cpu_ms_total += js.cpu_ms
        self.stats.shared_features_fused += js.shared
        self.stats.budget_hits += js.budget_hit
        return joined

    def _reduce(self) -> None:
        """Join finished maps as the order says."""
        st = self.finished
        if self.config.joining is Joining.SEQUENTIAL:
            while len(st) > 1:
                b = st.pop()
                st[-1] = _Finished(self._join(st[-1].state, b.state), st[-1].count + b.count)
            return
        while len(st) > 1 and st[-1].count >= st[-2].count:
            b = st.pop()
            st[-1] = _Finished(self._join(st[-1].state, b.state), st[-1].count + b.count)

    def base(self) -> tuple[Array, Array]:
        """The current local map's base in the global frame ``(3,)`` and its covariance
        ``(3, 3)``: the robot of the finished maps joined (computed when a map closes).

        Sequential joining holds one finished map, whose robot it is. Divide and conquer
        holds several, not yet joined with each other: compounding their robots in order
        would leave out every feature they share (the overlap of adjacent lanes, a loop),
        which the full join applies only when their turn comes. The base is instead the
        robot of the sequential join of their *marginal* maps (:func:`marginal_map`): each
        holds its robot and the features that may be shared with another finished map
        (within the individual gate of any of that map's features, through the chain of
        robots between the two).
        The features left out enter no pairing, so (for the same pairings) the robot's
        joined estimate is the full join's, at a cost that follows the overlap instead of
        the map (:func:`shared_candidates`)."""
        if self._base is None:
            self._base = self._online_base()
        return self._base

    def _online_base(self) -> tuple[Array, Array]:
        maps = [f.state for f in self.finished]
        if not maps:
            return np.zeros(3), np.zeros((3, 3))
        if len(maps) == 1:
            return maps[0].robot.copy(), maps[0].cov[:3, :3].copy()
        c0 = time.process_time()
        keep = shared_candidates(maps, self.config.gate_probability)
        acc = marginal_map(maps[0], keep[0])
        for m, ids in zip(maps[1:], keep[1:], strict=True):
            acc, _ = join(acc, marginal_map(m, ids), self.config.gate_probability,
                          self.config.node_budget)
        self.stats.online_joins += len(maps) - 1
        self.stats.online_cpu_ms_total += (time.process_time() - c0) * 1e3
        return acc.robot.copy(), acc.cov[:3, :3].copy()

    def robot(self, state: State) -> tuple[Array, Array]:
        """The robot's global pose ``(3,)`` and covariance ``(3, 3)`` from the local
        ``state``."""
        if not self.finished:
            return state.robot.copy(), state.cov[:3, :3].copy()
        pose, cov = self.base()
        return compound(pose, cov, state.robot, state.cov[:3, :3])

    def joined(self, state: State, key: int) -> State:
        """The joined map of the finished maps and (a copy of) the current local ``state``;
        cached for the same ``key`` (the step) and number of finished maps."""
        tag = (key, len(self.finished))
        if self._joined is not None and self._joined[0] == tag:
            return self._joined[1]
        out = state.snapshot()
        if self.finished:
            parts = [f.state for f in self.finished] + [out]
            # the newest first: equal-size joins stay balanced for divide and conquer,
            # and sequential holds a single finished map
            while len(parts) > 1:
                b = parts.pop()
                parts[-1] = self._join(parts[-1], b)
            out = parts[0]
        self._joined = (tag, out)
        return out


def shared_candidates(maps: list[State], probability: float) -> list[list[int]]:
    """Per map of a chain (each map's base the robot of the one before), the ids of its
    features that may be shared with another map of the chain.

    For maps ``i < j``, ``j``'s features are brought into ``i``'s base through the chain
    of robots between them (the relative transform ``T_ij`` with covariance ``C_ij``); a
    feature of ``j`` bounds its uncertainty there by ``s_j = sqrt(tr P_f) + sqrt(tr
    C_ij[:2, :2]) + sqrt(C_ij[2, 2]) |p_f|`` (its own, the transform's position and its
    heading through the lever arm), one of ``i`` by its own ``s_i``; a pair can pass the
    individual gate only within ``sqrt(chi2) (s_i + s_j)``, and each feature within that
    radius of the other map's (bounded by its largest ``s``) is kept."""
    g = float(np.sqrt(chi2_bound(2, probability)))
    loc: list[Array] = []
    own: list[Array] = []
    ids: list[list[int]] = []
    for m in maps:
        feats = m.features()
        ids.append([e.id for e in feats])
        loc.append(np.stack([get_feature_type(e.ftype or "").position(m.x(e.id), e.extent)
                             for e in feats]) if feats else np.zeros((0, 2)))
        own.append(np.sqrt([np.trace(m.cov[e.slice, e.slice]) for e in feats]))
    near = [np.zeros(len(i), dtype=bool) for i in ids]
    for i in range(len(maps)):
        pose, cov = np.zeros(3), np.zeros((3, 3))
        for j in range(i + 1, len(maps)):
            prev = maps[j - 1]
            pose, cov = compound(pose, cov, prev.robot, prev.cov[:3, :3])
            if not ids[i] or not ids[j]:
                continue
            pj = geo.transform_point(pose, loc[j])
            sj = (own[j] + np.sqrt(np.trace(cov[:2, :2]))
                  + np.sqrt(cov[2, 2]) * np.hypot(loc[j][:, 0], loc[j][:, 1]))
            si = own[i]
            tree_i, tree_j = cKDTree(loc[i]), cKDTree(pj)
            near[i] |= tree_j.query_ball_point(loc[i], g * (si + sj.max()),
                                               return_length=True) > 0
            near[j] |= tree_i.query_ball_point(pj, g * (sj + si.max()),
                                               return_length=True) > 0
    return [[e for e, k in zip(ids[i], near[i], strict=True) if k] for i in range(len(maps))]


def compound(a: Array, Pa: Array, b: Array, Pb: Array) -> tuple[Array, Array]:
    """``a (+) b`` of independent poses ``(3,)`` with covariances ``(3, 3)``."""
    pose, ja, jb = geo.compose(a, b, jacobians=True)
    cov = ja @ Pa @ ja.T + jb @ Pb @ jb.T
    return pose, symmetrized(cov)
