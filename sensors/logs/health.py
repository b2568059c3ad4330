"""Log health: what a log's clock looks like, and the stated rules that repair it.

A log reader hands the filter time-ordered events; the filter, the pruning of provisional
features (a window in seconds), the relative pose errors (pairs 1 to 10 s apart) and the
real-time factor all read that clock. Real logs break it in a few known ways: stamps that
go backwards or jump and then stick at a constant (``4294967295``, an unsigned 32-bit
counter at its end), stamps that are all 0, stamps printed with too few significant
digits (``1.13486e+09``: ten-thousand-second steps), and stretches without odometry.

:func:`repair_clock` checks the stamps of one sensor stream (the scans, which carry the
reference poses) and repairs them by these rules:

* an interval between successive stamps is *kept* when it is positive and below the jump
  limit (``jump_factor`` times the median positive interval, never below
  ``min_jump_s``); kept intervals longer than ``gap_factor`` times the median are reported
  as gaps (a pause in logging is real time);
* any other interval (backwards, repeated stamp, zero, jump) is replaced by the stream's
  period, the median kept interval (``nominal_period`` when fewer than
  ``min_kept_intervals`` are kept): the clock is continued from message order at the
  scanner's logged rate;
* a clock whose stamps are coarser than ``max_resolution_fraction`` of the period (read
  from the text of the stamps) carries no usable interval at all and is rebuilt from
  message order entirely, from its first stamp.

A clock with more than ``max_repaired_fraction`` of its intervals replaced (or rebuilt) is
*not trusted*: a run says so and leaves out the figures that need real seconds (log
duration, real-time factor, relative pose errors) while it still scores what does not
(errors against reference poses attached to the scans).

:func:`retime_between` places the stamps of the other lines (odometry, sonar) between
the repaired stamps of the sensor lines around them: a line whose own stamp lies inside
its interval (after the same shift as the interval's start) keeps it; any other (zero,
outside, or in a replaced interval) is spaced evenly by message order.

:class:`ClockMonitor` reports (without repairing) the clock of any event stream, for the
readers that enforce their own ordering.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from cmlkernel.errors import ConfigError

Array = NDArray[np.float64]
E = TypeVar("E")


@dataclass(frozen=True)
class HealthConfig:
    """Rules of the clock check and repair (``reader.health`` in a ``cml run`` config).

    Attributes:
        gap_factor: a kept interval longer than this many periods is reported as a gap.
        jump_factor: an interval longer than this many periods is a clock jump (replaced) ...
        min_jump_s: ... but never one shorter than this (s).
        max_resolution_fraction: stamps coarser than this fraction of the period carry no
            usable interval; the clock is rebuilt from message order.
        nominal_period: time between two sensor lines (s) when the log itself does not
            tell (too few usable intervals, or stamps too coarse): 3 s, the spacing of
            the corrected CARMEN logs' scans (Intel 3.4 s, ACES 2.2 s median). The
            pruning of provisional features counts this clock's seconds.
        min_kept_intervals: fewest kept intervals whose median sets the period.
        max_repaired_fraction: a clock with more of its intervals replaced is not trusted.
    """

    gap_factor: float = 5.0
    jump_factor: float = 50.0
    min_jump_s: float = 60.0
    max_resolution_fraction: float = 0.1
    nominal_period: float = 3.0
    min_kept_intervals: int = 10
    max_repaired_fraction: float = 0.01

    def __post_init__(self) -> None:
        for key in ("gap_factor", "jump_factor", "min_jump_s", "max_resolution_fraction",
                    "nominal_period"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"must be finite and > 0, got {v}", f"health.{key}")
        if self.jump_factor <= self.gap_factor:
            raise ConfigError("must exceed gap_factor", "health.jump_factor")
        if not 0 <= self.max_repaired_fraction < 1:
            raise ConfigError(f"must be in [0, 1), got {self.max_repaired_fraction}",
                              "health.max_repaired_fraction")
        if self.min_kept_intervals < 1:
            raise ConfigError("must be >= 1", "health.min_kept_intervals")


def stamp_resolution(token: str) -> float:
    """The resolution (s) a time stamp's text can express: ``"11.2459"`` -> 1e-4,
    ``"1.13486e+09"`` -> 1e4, ``"1234"`` -> 1; ``nan`` for text that is not a number."""
    s = token.strip().lower()
    mant, _, exp = s.partition("e")
    try:
        e = int(exp) if exp else 0
        float(mant)
    except ValueError:
        return math.nan
    _, dot, dec = mant.partition(".")
    return 10.0 ** (e - (len(dec) if dot else 0))


@dataclass
class ClockReport:
    """The health of one stream's clock.

    Attributes:
        stream: what the stamps belong to (``laser``, ``odometry``, ...).
        n: stamps seen.
        backwards: stamps earlier than the one before.
        duplicates: stamps equal to the one before.
        zero: stamps that are exactly 0.
        jumps: intervals beyond the jump limit.
        gaps: kept intervals longer than ``gap_factor`` periods; ``max_gap_s`` the longest.
        resolution_s: median resolution of the stamps' text (s).
        period_s: the stream's period (median kept interval, or the nominal one).
        repaired: stamps given a new time by a repair rule.
        rebuilt: the whole clock was rebuilt from message order.
        trusted: the repaired clock measures real seconds.
        reason: why it is not trusted ("" when it is).
        rule: the repair rule applied, for the warning.
    """

    stream: str
    n: int = 0
    backwards: int = 0
    duplicates: int = 0
    zero: int = 0
    jumps: int = 0
    gaps: int = 0
    max_gap_s: float = 0.0
    resolution_s: float = math.nan
    period_s: float = math.nan
    repaired: int = 0
    rebuilt: bool = False
    trusted: bool = True
    reason: str = ""
    rule: str = ""

    @property
    def monotonic(self) -> bool:
        return self.backwards == 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "n": self.n, "monotonic": self.monotonic, "backwards": self.backwards,
            "duplicates": self.duplicates, "zero": self.zero, "jumps": self.jumps,
            "gaps": self.gaps, "max_gap_s": self.max_gap_s,
            "resolution_s": self.resolution_s, "period_s": self.period_s,
            "repaired": self.repaired, "rebuilt": self.rebuilt, "trusted": self.trusted,
            "reason": self.reason, "rule": self.rule,
        }

    def warnings(self) -> list[tuple[str, str]]:
        """``(kind, text)`` of every defect found, one per kind."""
        s, out = self.stream, []
        if self.rebuilt:
            out.append(("resolution", f"{s} clock: stamps resolve {self.resolution_s:.3g} s, "
                        f"coarser than the {self.period_s:.3g} s period; rebuilt from "
                        f"message order at {self.period_s:.3g} s per line"))
        if self.zero and not self.rebuilt:
            out.append(("zero", f"{s} clock: {self.zero} of {self.n} stamps are 0"))
        if self.backwards and not self.rebuilt:
            out.append(("backwards", f"{s} clock: {self.backwards} stamps go backwards"))
        if self.duplicates and self.repaired and not self.rebuilt:
            out.append(("duplicates", f"{s} clock: {self.duplicates} stamps repeat the one "
                        "before"))
        if self.jumps and not self.rebuilt:
            out.append(("jumps", f"{s} clock: {self.jumps} jumps beyond the jump limit"))
        if self.gaps:
            out.append(("gaps", f"{s} clock: {self.gaps} gaps longer than the gap limit "
                        f"(longest {self.max_gap_s:.3g} s)"))
        if self.repaired and not self.rebuilt:
            out.append(("repaired", f"{s} clock: {self.repaired} stamps repaired"
                        + (f" ({self.rule})" if self.rule else "")))
        if not self.trusted:
            out.append(("untrusted", f"{s} clock not trusted ({self.reason}): no log "
                        "duration, real-time factor or relative pose errors"))
        return out


def _median_positive(d: Array) -> float:
    pos = d[d > 0]
    return float(np.median(pos)) if pos.size else math.nan


def _mend_single_outliers(s: Array, limit: float) -> tuple[Array, int]:
    """Stamps out of line with both neighbours while the neighbours agree with each other
    (one stamp backwards or far ahead, the next back on the clock) become the midpoint of
    their neighbours; how many."""
    if s.size < 3 or not limit > 0:
        return s, 0
    a, b, c = s[:-2], s[1:-1], s[2:]
    bad_b = ((b < a) | (b > c) | (b - a > limit)) & (c > a) & (c - a <= limit)
    # of two neighbours both out of line, the one further from its neighbours' midpoint
    dev = np.where(bad_b, np.abs(b - 0.5 * (a + c)), -1.0)
    left = np.concatenate([[-1.0], dev[:-1]])
    right = np.concatenate([dev[1:], [-1.0]])
    bad_b &= (dev >= left) & (dev > right)
    i = np.flatnonzero(bad_b) + 1
    if i.size == 0:
        return s, 0
    out = s.copy()
    out[i] = 0.5 * (s[i - 1] + s[i + 1])
    return out, int(i.size)


def repair_clock(
    stamps: Sequence[float] | Array,
    resolutions: Sequence[float] | Array | None,
    config: HealthConfig,
    stream: str = "laser",
) -> tuple[Array, ClockReport, NDArray[np.bool_]]:
    """Check and repair the stamps of one sensor stream (module text for the rules).

    Args:
        stamps: the stamps ``(k,)`` in message order (s; non-finite ones count as 0).
        resolutions: the resolution of each stamp's text ``(k,)`` (s; ``nan`` unknown), or
            None when not known.
        config: the rules.
        stream: the stream's name in the report.

    Returns:
        ``(times (k,), report, kept (k - 1,))``: the repaired stamps (non-decreasing), the
        report, and which intervals kept their own length.
    """
    s = np.asarray(stamps, dtype=float).copy()
    s[~np.isfinite(s)] = 0.0
    k = s.size
    rep = ClockReport(stream, n=int(k), zero=int(np.count_nonzero(s == 0)))
    if k == 0:
        return s, rep, np.zeros(0, bool)
    d = np.diff(s)
    rep.backwards = int(np.count_nonzero(d < 0))
    rep.duplicates = int(np.count_nonzero(d == 0))
    res = (np.asarray(resolutions, dtype=float) if resolutions is not None
           else np.full(k, np.nan))
    finite = res[np.isfinite(res) & (s != 0)]
    rep.resolution_s = float(np.median(finite)) if finite.size else math.nan
    typical = _median_positive(d)
    limit = max(config.jump_factor * typical, config.min_jump_s) if typical == typical else 0.0
    s, n_single = _mend_single_outliers(s, limit)
    d = np.diff(s)
    kept = (d > 0) & (d <= limit)
    rep.jumps = int(np.count_nonzero(d > limit)) if typical == typical else 0
    period = (float(np.median(d[kept])) if np.count_nonzero(kept) >= config.min_kept_intervals
              else config.nominal_period)
    coarse = (rep.resolution_s == rep.resolution_s
              and rep.resolution_s > config.max_resolution_fraction * period)
    if coarse or period <= 0:
        period = config.nominal_period
        kept[:] = False
        rep.rebuilt = True
    rep.period_s = period
    rep.rule = f"intervals replaced by the {period:.3g} s period"
    step = np.where(kept, d, period)
    gaps = kept & (d > config.gap_factor * period)
    rep.gaps = int(np.count_nonzero(gaps))
    rep.max_gap_s = float(d[gaps].max()) if rep.gaps else 0.0
    if rep.rebuilt:
        t = s[0] + period * np.arange(k, dtype=float)
        rep.repaired = int(k)
    else:
        # kept intervals keep their stamps exactly: the clock only shifts where one is
        # replaced
        t = s + np.concatenate([[0.0], np.cumsum(np.where(kept, 0.0, step - d))])
        rep.repaired = n_single + int(np.count_nonzero(~kept))
    n_int = max(k - 1, 1)
    replaced = n_single + int(np.count_nonzero(~kept))
    if rep.rebuilt:
        rep.trusted = False
        rep.reason = (f"stamps resolve {rep.resolution_s:.3g} s" if coarse
                      else "no usable interval")
    elif replaced > max(1.0, config.max_repaired_fraction * n_int):
        rep.trusted = False
        rep.reason = f"{replaced} of {k - 1} intervals replaced"
    return t, rep, kept


def retime_between(
    raw: Array, slot: NDArray[np.intp], anchors: Array, anchor_raw: Array,
    kept: NDArray[np.bool_], period: float,
) -> tuple[Array, int]:
    """Stamps of the lines between the sensor lines (odometry, sonar), on the repaired
    clock.

    Args:
        raw: their own stamps ``(m,)`` in message order (0 or non-finite: missing).
        slot: index of the last sensor line before each ``(m,)`` (-1: before the first).
        anchors: the repaired sensor stamps ``(k,)``.
        anchor_raw: the sensor lines' own stamps ``(k,)``.
        kept: which sensor intervals kept their own length ``(k - 1,)``.
        period: the sensor stream's period (s), spacing lines before the first and after
            the last sensor line.

    Returns:
        ``(times (m,), repaired)``: non-decreasing stamps and how many differ from ``raw``.
    """
    m, k = raw.size, anchors.size
    out = np.empty(m)
    if m == 0:
        return out, 0
    if k == 0:
        good = np.where(np.isfinite(raw), raw, 0.0)
        return np.maximum.accumulate(good), 0
    lo_t = np.where(slot >= 0, anchors[np.clip(slot, 0, k - 1)], anchors[0] - period)
    hi_t = np.where(slot + 1 < k, anchors[np.clip(slot + 1, 0, k - 1)], lo_t + period)
    shift = np.where(slot >= 0, anchors[np.clip(slot, 0, k - 1)]
                     - anchor_raw[np.clip(slot, 0, k - 1)], anchors[0] - anchor_raw[0])
    interior = (slot >= 0) & (slot + 1 < k)
    ok_interval = np.ones(m, bool)
    ok_interval[interior] = kept[slot[interior]]
    own = raw + shift
    fits = np.isfinite(raw) & (raw != 0) & ok_interval & (own >= lo_t - period) & (own <= hi_t)
    # position of each line within its slot, for the even spacing by message order
    _, first, counts = np.unique(slot, return_index=True, return_counts=True)
    idx = np.arange(m) - np.repeat(first, counts)
    cnt = np.repeat(counts, counts)
    even = lo_t + (idx + 1) / (cnt + 1) * (hi_t - lo_t)
    out = np.where(fits, np.clip(own, lo_t, hi_t), even)
    out = np.maximum.accumulate(out)
    repaired = int(np.count_nonzero(out != raw))
    return out, repaired


@dataclass
class LogHealth:
    """The health of a log: one :class:`ClockReport` per stream plus other findings.

    Attributes:
        clocks: ``stream -> report``.
        counts: other findings (``scan_intervals_without_odometry``, ``odometry_resets``).
        source: the log file.
    """

    clocks: dict[str, ClockReport] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    source: str = ""

    @property
    def trusted(self) -> bool:
        """The clock of the run measures real seconds (every stream's clock is trusted)."""
        return all(c.trusted for c in self.clocks.values())

    @property
    def reason(self) -> str:
        return "; ".join(f"{c.stream}: {c.reason}" for c in self.clocks.values() if c.reason)

    def warnings(self) -> list[str]:
        """One line per kind of defect and stream."""
        head = f"warning: {self.source}: " if self.source else "warning: "
        lines = [head + text for c in self.clocks.values() for _, text in c.warnings()]
        n = self.counts.get("scan_intervals_without_odometry", 0)
        if n:
            lines.append(head + f"odometry: {n} scan intervals without odometry (matched "
                         "from the scans alone)")
        return lines

    def kinds(self) -> list[str]:
        """``stream:kind`` of every warning (``laser:jumps``, ``odometry:missing``)."""
        out = [f"{c.stream}:{k}" for c in self.clocks.values() for k, _ in c.warnings()]
        if self.counts.get("scan_intervals_without_odometry", 0):
            out.append("odometry:missing")
        return out

    def as_dict(self) -> dict[str, Any]:
        return {
            "clock_trusted": self.trusted,
            "warning_kinds": self.kinds(),
            "reason": self.reason,
            "clocks": {k: v.as_dict() for k, v in self.clocks.items()},
            **{k: v for k, v in sorted(self.counts.items())},
            "warnings": self.warnings(),
        }


class ClockMonitor:
    """Reports the clock of an event stream as it passes (no repair).

    Args:
        stream_of: names the stream of an event (``None``: not timed).
        config: the gap rule (``gap_factor``).
    """

    def __init__(self, stream_of: Any, config: HealthConfig | None = None):
        self.stream_of = stream_of
        self.config = config or HealthConfig()
        self._times: dict[str, list[float]] = {}

    def watch(self, events: Iterable[E]) -> Iterator[E]:
        for ev in events:
            name = self.stream_of(ev)
            if name is not None:
                self._times.setdefault(name, []).append(float(ev.time))  # type: ignore[attr-defined]
            yield ev

    def health(self, source: str = "") -> LogHealth:
        out = LogHealth(source=source)
        for name, ts in self._times.items():
            t = np.asarray(ts)
            d = np.diff(t)
            typical = _median_positive(d)
            rep = ClockReport(name, n=int(t.size), zero=int(np.count_nonzero(t == 0)),
                              backwards=int(np.count_nonzero(d < 0)),
                              duplicates=int(np.count_nonzero(d == 0)), period_s=typical)
            if typical == typical:
                gaps = d > self.config.gap_factor * typical
                rep.gaps = int(np.count_nonzero(gaps))
                rep.max_gap_s = float(d[gaps].max()) if rep.gaps else 0.0
            else:
                rep.trusted, rep.reason = (t.size < 2), ("" if t.size < 2 else "no interval")
            out.clocks[name] = rep
        return out
