"""Transient features kept out of the map: a feature is confirmed only once seen static.

People walking through a laser's view return small arcs that look like pillars (and,
seen side on, like short walls). Mapping them would put features in the state that then
move away, corrupting the estimate. :class:`ConfirmingInitializer` wraps an initializer:
a measurement that pairs with no map feature first becomes (or joins) a *candidate*; the
candidate is handed to the wrapped initializer, and so enters the map, only after it was
seen ``confirm_views`` times over at least ``confirm_time_s`` seconds with every view
consistent with its first one (a static object). A candidate whose views drift beyond
that gate -- yet stay within reach of an object moving at up to ``max_speed`` -- is
*refused* as moving, and stays refused (later views of it are absorbed) until it has not
been seen for ``expire_s``; an unconfirmed candidate not seen for ``expire_s`` expires.

Consistency of two views ``x_a``, ``x_b`` of a feature (its state in the map frame, from
the type's one-measurement inverse model at the robot's estimate):
``(x_a - x_b)^T (C_a + C_b + T)^-1 (x_a - x_b) <= chi2(dim, gate_probability)`` with angle
components wrapped, ``C = G_z R G_z^T`` each view's measurement noise and ``T`` the
diagonal static tolerance (``static_tolerance_m`` squared for lengths,
``static_tolerance_deg`` squared for angles) that absorbs the robot's estimate drift
between views. Tracking a moving candidate uses the type's ``position``: a view within
``max_speed * dt + static_tolerance_m`` of its last position is the same object.

The counts (``transient_candidates``, ``transient_confirmed``, ``transient_refused``,
``transient_expired``) go to ``summary.json`` through :meth:`ConfirmingInitializer.summary`.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from collections.abc import Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.config import require
from cmlkernel.consistency import chi2_bound, mahalanobis2
from cmlkernel.errors import CovarianceError
from cmlkernel.types import Measurement

if TYPE_CHECKING:
    from cmlkernel.feature import FeatureType
    from cmlkernel.stages import Decisions, Initializer, Removal, StepView

Array = NDArray[np.float64]


@dataclass
class TransientConfig:
    """The filter's ``transient`` key: confirmation of new features over static views.

    Attributes:
        confirm_views: views a candidate needs before it is mapped (1 maps at once).
        confirm_time_s: least time (s) between its first and its confirming view.
        static_tolerance_m: drift (m) allowed between views of a static object.
        static_tolerance_deg: the same for angle components (deg).
        gate_probability: probability of the chi-square gate between views.
        max_speed: fastest moving object (m/s) followed as one candidate.
        expire_s: a candidate not seen for this long (s) is dropped.
    """

    confirm_views: int = 4
    confirm_time_s: float = 1.0
    static_tolerance_m: float = 0.05
    static_tolerance_deg: float = 2.0
    gate_probability: float = 0.99
    max_speed: float = 2.0
    expire_s: float = 2.0

    def __post_init__(self) -> None:
        require(self.confirm_views >= 1, "confirm_views", "must be >= 1")
        require(self.confirm_time_s >= 0, "confirm_time_s", "must be >= 0")
        require(self.static_tolerance_m >= 0, "static_tolerance_m", "must be >= 0")
        require(self.static_tolerance_deg >= 0, "static_tolerance_deg", "must be >= 0")
        require(0 < self.gate_probability < 1, "gate_probability", "must be in (0, 1)")
        require(self.max_speed >= 0, "max_speed", "must be >= 0")
        require(self.expire_s > 0, "expire_s", "must be > 0")


@dataclass(eq=False)
class Candidate:
    """A feature seen but not mapped yet: its first view ``x0`` (map frame) with noise
    ``C0``, its last position ``position`` (m), views, times and the labels it carried."""

    ftype: str
    x0: Array
    C0: Array
    position: Array
    t_first: float
    t_last: float
    views: int = 1
    moving: bool = False
    labels: Counter[int] = field(default_factory=Counter)

    @property
    def label(self) -> int | None:
        """The label most of its views carried (simulation), or None."""
        return self.labels.most_common(1)[0][0] if self.labels else None


class ConfirmingInitializer:
    """Wraps an :class:`~cmlkernel.stages.Initializer` so that only measurements of
    confirmed static candidates reach it (the wrapped initializer's decisions pass
    through unchanged).

    Args:
        inner: the wrapped initializer.
        config: :class:`TransientConfig`.
    """

    def __init__(self, inner: Initializer, config: TransientConfig | None = None):
        self.inner = inner
        self.config = config or TransientConfig()
        self.candidates: list[Candidate] = []
        #: candidates refused as moving and those that expired, when dropped
        self.refused: list[Candidate] = []
        self.expired: list[Candidate] = []
        self.n_candidates = 0
        self.n_confirmed = 0

    @property
    def buffers_ambiguous(self) -> bool:
        return self.inner.buffers_ambiguous

    def decide(self, view: StepView, measurements: Sequence[Measurement],
               unpaired: Sequence[int], gated: AbstractSet[int] = frozenset()
               ) -> Decisions[list[int]]:
        """Match each unpaired measurement the wrapped initializer would use (the gated
        ones only when it buffers ambiguous measurements) to the candidates; pass on the
        confirmed."""
        now = float(view.time)
        self._expire(now)
        if self.config.confirm_views <= 1:
            return (yield from self.inner.decide(view, measurements, unpaired, gated))
        indices = (list(unpaired) if self.inner.buffers_ambiguous
                   else [i for i in unpaired if i not in gated])
        confirmed: list[int] = []
        relabel: dict[int, int] = {}
        used: set[int] = set()
        for i in indices:
            m = measurements[i]
            ft = view.feature_type_for(m.kind)
            init = ft.initialize(view.state.robot, m)
            if init is None:  # one view cannot place it: the wrapped initializer decides
                confirmed.append(i)
                continue
            x = ft.wrap_state(np.array(init.x, dtype=float))
            C = init.noise_covariance([m])
            sensor_pose = geo.compose(view.state.robot, m.sensor)
            pos = np.asarray(ft.position(x, ft.new_extent(x, m, sensor_pose)), dtype=float)
            cand = self._match(ft, x, C, pos, now, used)
            if cand is None:
                cand = Candidate(ft.name, x, C, pos, now, now)
                self.candidates.append(cand)
                self.n_candidates += 1
            used.add(id(cand))
            if m.label is not None:
                cand.labels[int(m.label)] += 1
            if (not cand.moving and cand.views >= self.config.confirm_views
                    and cand.t_last - cand.t_first >= self.config.confirm_time_s):
                confirmed.append(i)
                if cand.label is not None and cand.label != m.label:
                    relabel[i] = cand.label
                self.candidates.remove(cand)
                self.n_confirmed += 1
        if not confirmed:
            return []
        if relabel:  # a feature carries the label most of its views carried
            measurements = [dataclasses.replace(m, label=relabel[j]) if j in relabel else m
                            for j, m in enumerate(measurements)]
        return (yield from self.inner.decide(view, measurements, confirmed, gated))

    def _match(self, ft: FeatureType, x: Array, C: Array, pos: Array, now: float,
               used: set[int]) -> Candidate | None:
        """The candidate this view belongs to (updated), or None for a new one."""
        c = self.config
        tol = np.full(x.size, c.static_tolerance_m**2)
        angles = list(ft.state_angles)
        tol[angles] = np.deg2rad(c.static_tolerance_deg) ** 2
        gate = chi2_bound(x.size, c.gate_probability)
        best, best_d = None, np.inf
        for cand in self.candidates:
            if cand.ftype != ft.name or id(cand) in used:
                continue
            dx = x - cand.x0
            dx[angles] = geo.wrap_angle(dx[angles])
            try:
                d2 = mahalanobis2(dx, cand.C0 + C + np.diag(tol))
            except CovarianceError:
                continue
            if d2 <= gate and not cand.moving and d2 < best_d:
                best, best_d = cand, d2
        if best is not None:
            best.views += 1
            best.t_last, best.position = now, pos
            return best
        # not static with any candidate: the nearest one within walking reach moved
        best, best_d = None, np.inf
        for cand in self.candidates:
            if cand.ftype != ft.name or id(cand) in used:
                continue
            reach = c.max_speed * (now - cand.t_last) + c.static_tolerance_m
            d = float(np.hypot(*(pos[:2] - cand.position[:2])))
            if d <= reach and d < best_d:
                best, best_d = cand, d
        if best is not None:
            best.moving = True
            best.views += 1
            best.t_last, best.position = now, pos
        return best

    def _expire(self, now: float) -> None:
        keep = []
        for cand in self.candidates:
            if now - cand.t_last <= self.config.expire_s:
                keep.append(cand)
            elif cand.moving:
                self.refused.append(cand)
            else:
                self.expired.append(cand)
        self.candidates = keep

    def finish(self) -> None:
        """End of the run: every open candidate is dropped (refused or expired)."""
        self._expire(np.inf)

    def prune(self, view: StepView) -> Removal | None:
        return self.inner.prune(view)

    def refused_labels(self) -> list[int | None]:
        """Majority label of each refused candidate, open ones that are moving included."""
        return [c.label for c in self.refused + [c for c in self.candidates if c.moving]]

    def summary(self) -> dict[str, Any]:
        """Counts for ``summary.json`` (and the wrapped initializer's own figures)."""
        out: dict[str, Any] = {}
        fn = getattr(self.inner, "summary", None)
        if callable(fn):
            out.update(fn())
        moving_open = sum(c.moving for c in self.candidates)
        out.update({
            "transient_candidates": self.n_candidates,
            "transient_confirmed": self.n_confirmed,
            "transient_refused": len(self.refused) + moving_open,
            "transient_expired": len(self.expired),
        })
        return out


def confirming(inner: Initializer, config: TransientConfig | None) -> Initializer:
    """``inner`` wrapped in a :class:`ConfirmingInitializer` when ``config`` is given."""
    return inner if config is None else ConfirmingInitializer(inner, config)


__all__ = ["Candidate", "ConfirmingInitializer", "TransientConfig", "confirming"]
