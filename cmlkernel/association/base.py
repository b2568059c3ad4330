"""Data-association types: the hypothesis, the associator protocol and its configuration.

An associator decides, for the measurements of one sensor reading, which existing map
feature explains each of them (paper 001, sections 1 and 4: nearest-neighbour gating and
its failure modes; joint compatibility after Neira & Tardos 2001). It returns a
:class:`Hypothesis`; the pipeline updates the filter with its pairings and decides what
to do with the unpaired measurements.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum, unique
from typing import Any

import numpy as np
from scipy.special import chdtri

from cmlkernel.errors import AssociationError, ConfigError
from cmlkernel.stages import Associator as Associator  # the protocol of every associator
from cmlkernel.types import Measurement, Pairing


@unique
class AssociationMethod(str, Enum):
    """Association algorithms selectable by ``filter.association``."""

    KNOWN = "known"  #: pair by measurement label (simulation truth, barcodes)
    NN = "nn"  #: nearest neighbour with the individual gate
    SCNN = "scnn"  #: sequential compatibility nearest neighbour
    JCBB = "jcbb"  #: joint compatibility branch and bound


@unique
class FallbackPolicy(str, Enum):
    """What JCBB returns when its node or time budget runs out.

    ``best``: the best hypothesis found so far (never worse than the sequential nearest
    neighbour, since the search dives first along the individually nearest candidates).
    ``scnn``: the sequential compatibility nearest-neighbour hypothesis.
    """

    BEST = "best"
    SCNN = "scnn"


@dataclass(frozen=True)
class AssociationConfig:
    """Parameters of every associator.

    Attributes:
        gate_probability: probability of the chi-square gates in (0, 1), used for the
            individual gate of each pairing (dof = measurement size) and for JCBB's joint
            test (dof = stacked size). Default 0.99.
        new_feature_probability: probability, in [gate_probability, 1), of the wider gate
            that keeps an unpaired measurement from becoming a new feature: an unpaired
            measurement inside it for some feature, given the hypothesis's pairings, is
            reported in ``Hypothesis.gated``. Default 0.99999 (a squared distance of 23
            for 2 dof, close to the usual 25).
        node_budget: JCBB stops after visiting this many interpretation-tree nodes.
            Default 3000.
        time_budget: JCBB stops after this many seconds of CPU time of the calling thread
            (the wall time on an unloaded machine; CPU time keeps results independent of
            other load). Default 0.04 s, so that with the set-up of a 40-measurement batch
            a scan stays under 60 ms.
        fallback: what JCBB returns when a budget is hit. Default ``best``.
        view_margin: metres added to the sensor range (and as an angular margin at the
            feature's distance) by the field-of-view pre-filter. Default 0.5 m, about three
            times the median predicted position sigma of a return (0.18 m) in the
            ambiguity scenarios: a wider margin lets a return near the edge of the view
            (clutter) pair with a feature just outside it that cannot have produced it,
            which broke a loop closure of scenario (b) with 1 m. The angular test is
            widened further by the robot's heading uncertainty (:func:`candidate_features`).
        max_range: sensor range in metres when a measurement's ``attrs`` carry no
            ``max_range``. Default infinite (no range pre-filter).
        fov: sensor field of view in radians when a measurement's ``attrs`` carry no
            ``fov``. Default 2 pi (no angular pre-filter).
        unique_features: a feature explains at most one measurement of a batch.
            Default True.
        ambiguity_odds: JCBB keeps a pairing of its best hypothesis only when that
            hypothesis is at least this many times as likely (Gaussian density of the
            stacked innovation, determinant included) as the rival that pairs the same
            measurement with another free, individually compatible feature and stays
            jointly compatible; otherwise the measurement is left unpaired (ambiguous, and
            held back from becoming a feature). Default 9 (the kept pairing has a
            probability of at least 0.9 against each rival); 0 disables the rule.
            Committing to a coin flip is irreversible in an EKF, leaving a return out only
            loses its information.
        relocation_ratio: a pairing *relocates* when its predicted measurement is much
            less certain than the measurement itself: the geometric mean of the std's of
            ``S`` (``det(S)^(1/2k)``, k = measurement size) is more than this many times
            that of ``R`` -- a feature re-observed after a long absence, a loop closure.
            Default 4; 0 disables the relocation rule.
        known_gate_probability: probability in (0, 1) of the individual chi-square gate that
            known association applies to every pairing it makes by label: a pairing whose
            NIS (against the prior of the step) is beyond it is an outlier -- a misread
            label -- left unpaired and held back from becoming a feature, and counted in
            ``Hypothesis.outliers``. Default 0: off, every label is taken as true
            (simulation truth).
        min_relocation_pairings: JCBB keeps relocating pairings only when its hypothesis
            holds at least this many of them (distinct features): one return inside a wide
            gate is as easily clutter or a neighbour as the feature, and it would move
            the robot by the whole gate; two or more must agree on the pose (the joint
            test). Default 2; fewer are left unpaired and held back from becoming
            features, and counted in ``Hypothesis.relocation_refused``.
    """

    gate_probability: float = 0.99
    new_feature_probability: float = 0.99999
    node_budget: int = 3000
    time_budget: float = 0.04
    fallback: FallbackPolicy = FallbackPolicy.BEST
    view_margin: float = 0.5
    max_range: float = math.inf
    fov: float = 2.0 * math.pi
    unique_features: bool = True
    ambiguity_odds: float = 9.0
    relocation_ratio: float = 4.0
    min_relocation_pairings: int = 2
    known_gate_probability: float = 0.0

    def __post_init__(self) -> None:
        p = self.gate_probability
        if not isinstance(p, (int, float)) or isinstance(p, bool) or not 0.0 < float(p) < 1.0:
            raise ConfigError(f"must be a probability in (0, 1), got {p!r}", key="gate_probability")
        q = self.new_feature_probability
        if (not isinstance(q, (int, float)) or isinstance(q, bool)
                or not float(p) <= float(q) < 1.0):
            raise ConfigError(f"must be a probability in [gate_probability, 1), got {q!r}",
                              key="new_feature_probability")
        if not isinstance(self.node_budget, int) or self.node_budget < 1:
            raise ConfigError(f"must be a positive integer, got {self.node_budget!r}",
                              key="node_budget")
        if not _positive(self.time_budget):
            raise ConfigError(f"must be a positive number of seconds, got {self.time_budget!r}",
                              key="time_budget")
        try:
            object.__setattr__(self, "fallback", FallbackPolicy(self.fallback))
        except ValueError:
            choices = ", ".join(f.value for f in FallbackPolicy)
            raise ConfigError(f"unknown fallback {self.fallback!r} (choose {choices})",
                              key="fallback") from None
        if not isinstance(self.view_margin, (int, float)) or not self.view_margin >= 0.0:
            raise ConfigError(f"must be >= 0 metres, got {self.view_margin!r}", key="view_margin")
        if not _positive(self.max_range):
            raise ConfigError(f"must be > 0 metres, got {self.max_range!r}", key="max_range")
        if not _positive(self.fov):
            raise ConfigError(f"must be > 0 radians, got {self.fov!r}", key="fov")
        a = self.ambiguity_odds
        if (not isinstance(a, (int, float)) or isinstance(a, bool) or not math.isfinite(a)
                or not (a == 0.0 or a >= 1.0)):
            raise ConfigError(f"must be 0 (off) or a finite number >= 1, got {a!r}",
                              key="ambiguity_odds")

        r = self.relocation_ratio
        if (not isinstance(r, (int, float)) or isinstance(r, bool) or not math.isfinite(r)
                or not (r == 0.0 or r >= 1.0)):
            raise ConfigError(f"must be 0 (off) or a finite number >= 1, got {r!r}",
                              key="relocation_ratio")
        n = self.min_relocation_pairings
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise ConfigError(f"must be an integer >= 1, got {n!r}",
                              key="min_relocation_pairings")
        k = self.known_gate_probability
        if (not isinstance(k, (int, float)) or isinstance(k, bool)
                or not (k == 0.0 or 0.0 < float(k) < 1.0)):
            raise ConfigError(f"must be 0 (off) or a probability in (0, 1), got {k!r}",
                              key="known_gate_probability")

    @classmethod
    def from_mapping(
        cls, values: Mapping[str, Any], prefix: str = "", source: str | None = None
    ) -> AssociationConfig:
        """Build from a mapping (a YAML section); unknown keys and bad values raise
        :class:`ConfigError` with the dotted key ``prefix.key`` and ``source``."""
        known = set(cls.__dataclass_fields__)
        for k in values:
            if k not in known:
                raise ConfigError(f"unknown key (known: {', '.join(sorted(known))})",
                                  key=_join(prefix, str(k)), source=source)
        try:
            return cls(**dict(values))
        except ConfigError as e:
            raise ConfigError(e.message, key=_join(prefix, e.key or ""), source=source) from None


def _positive(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and float(v) > 0.0


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix and key else prefix or key


@dataclass(frozen=True)
class Hypothesis:
    """The result of associating one batch of measurements.

    Attributes:
        pairings: measurement-feature pairings, in measurement order.
        unpaired: indices (into the measurement batch) of measurements paired with nothing.
        gated: the unpaired measurements that must not initialize a feature in this step:
            those that gate with some existing feature -- inside the ``new_feature_probability``
            gate of the pairing's Mahalanobis distance conditioned on the hypothesis's
            pairings (the increment of the joint NIS that pairing would add) -- and, for
            known association, those without a label (no true feature: clutter).
        joint_nis: joint normalized innovation squared of the pairings
            (``nu^T S^-1 nu`` of the stacked innovation); 0 when there are none.
        dof: stacked measurement size of the pairings (degrees of freedom of joint_nis).
        nodes: interpretation-tree nodes visited (JCBB; pairs tested for the others).
        budget_hit: True when JCBB ran out of its node or time budget.
        fallback: the fallback policy used when the budget was hit, else None.
        ambiguous: measurements that the search paired but that were left unpaired
            because a rival feature explained them nearly as well
            (``AssociationConfig.ambiguity_odds``); they are in ``unpaired`` and ``gated``.
        relocation_refused: measurements whose relocating pairings were too few to keep
            (``AssociationConfig.min_relocation_pairings``); in ``unpaired`` and ``gated``.
        outliers: measurements that known association paired by label but whose NIS was
            beyond ``AssociationConfig.known_gate_probability``; in ``unpaired`` and
            ``gated``.
    """

    pairings: tuple[Pairing, ...] = ()
    unpaired: tuple[int, ...] = ()
    gated: frozenset[int] = field(default_factory=frozenset)
    joint_nis: float = 0.0
    dof: int = 0
    nodes: int = 0
    budget_hit: bool = False
    fallback: str | None = None
    ambiguous: tuple[int, ...] = ()
    relocation_refused: tuple[int, ...] = ()
    outliers: tuple[int, ...] = ()

    @property
    def n_pairings(self) -> int:
        return len(self.pairings)


class ChiSquareTable:
    """Chi-square quantiles ``chi2.ppf(probability, dof)`` cached by dof.

    Args:
        probability: the gate probability in (0, 1).
    """

    def __init__(self, probability: float):
        self.probability = float(probability)
        self._values = np.zeros(1)

    def upto(self, dof: int) -> np.ndarray:
        """Quantiles for dof ``0..dof`` (entry 0 is 0); grows the cache when needed."""
        if dof >= self._values.size:
            n = max(dof + 1, 2 * self._values.size)
            vals = np.zeros(n)
            vals[1:] = chdtri(np.arange(1, n), 1.0 - self.probability)  # upper-tail inverse
            self._values = vals
        return self._values

    def __call__(self, dof: int) -> float:
        return float(self.upto(dof)[dof])


def validate_measurements(measurements: Sequence[Measurement]) -> None:
    """Raise :class:`AssociationError` naming the measurement (index, kind, time) when its
    ``z``, ``R`` or sensor pose is not a finite array of consistent shape."""
    for i, m in enumerate(measurements):
        what = f"measurement {i} ({getattr(m, 'kind', '?')}, t={getattr(m, 'time', '?')})"
        try:
            z = np.asarray(m.z, dtype=float)
            R = np.asarray(m.R, dtype=float)
            s = np.asarray(m.sensor, dtype=float)
        except (AttributeError, TypeError, ValueError) as e:
            raise AssociationError(f"{what}: not a measurement ({e})") from None
        if z.ndim != 1 or R.shape != (z.size, z.size) or s.shape != (3,):
            raise AssociationError(
                f"{what}: inconsistent shapes z {z.shape}, R {R.shape}, sensor {s.shape}"
            )
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R)) and np.all(np.isfinite(s))):
            raise AssociationError(f"{what}: holds NaN or infinite values (z = {z})")
