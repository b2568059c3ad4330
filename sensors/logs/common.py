"""Shared machinery of the log readers: line reading, error reporting, statistics, merging.

Every reader in :mod:`sensors.logs` is a streaming generator of *events* in time order:

* motion: :class:`cmlkernel.types.Odometry` (robot-frame increment) or
  :class:`cmlkernel.types.Velocity`;
* observations: :class:`cmlkernel.types.Detections`, :class:`sensors.laser.Scan`,
  :class:`sensors.sonar.SonarRing` (also known here as :data:`SonarReturns`);
* reference: :class:`cmlkernel.types.GroundTruth` (full pose) and :class:`PositionFix`
  (position only, e.g. GPS).

A malformed line raises :class:`cmlkernel.errors.DataFormatError` naming the file and the
line number. With ``skip_bad_lines=True`` it is counted in the reader's
:class:`ReaderStats` instead (reason ``bad_line``, with the first few messages kept as
examples), next to the other reasons a reading is dropped (other robots seen, unknown
barcodes, ...).
"""

from __future__ import annotations

import dataclasses
import functools
import gzip
import heapq
import io
import logging
import math
import os
import re
import zlib
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from enum import Enum, unique
from pathlib import Path
from typing import IO, Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from cmlkernel.errors import CmlError, ConfigError, DataFormatError
from cmlkernel.types import Detections, GroundTruth, Odometry, Velocity
from sensors.laser import Scan
from sensors.sonar import SonarRing

Array = NDArray[np.float64]
T = TypeVar("T")

_log = logging.getLogger(__name__)

#: Environment variable naming the data folder (overrides the default location).
DATA_ENV = "CML_DATA"


# ----------------------------------------------------------------------------- events


@dataclass(frozen=True, eq=False)
class SonarReturns(SonarRing):
    """The readers' sonar event: a :class:`sensors.sonar.SonarRing` (one firing of a ring
    or set of transducers: time, ranges, validity, transducer poses or None, beam width or
    ``nan``, sensor id), under the name the log readers have always used. It adds nothing:
    everything that takes a ``SonarRing`` (the sonar front end, its measurements) takes it.
    """


@dataclass(frozen=True, eq=False)
class PositionFix:
    """A reference position without heading (a GPS fix).

    Attributes:
        time: time stamp (s).
        xy: position ``(2,)`` (m) in the log's world frame.
        jump: True when the fix moved faster than the reader's plausibility limit from the
            previous fix (a failing receiver); such fixes are kept but flagged.
    """

    time: float
    xy: Array
    jump: bool = False


#: Everything a reader yields.
Event = Odometry | Velocity | Detections | Scan | SonarReturns | GroundTruth | PositionFix


def event_time(event: Event) -> float:
    """Time stamp (s) of any event."""
    return float(event.time)


def merge_by_time(*streams: Iterable[Event]) -> Iterator[Event]:
    """Merge time-ordered event streams lazily into one time-ordered stream.

    Ties keep the order of the arguments (pass motion first, then reference, then
    observations, so that a scan is seen after the motion that ends at its time).
    """
    return heapq.merge(*streams, key=event_time)


def check_covariances(cov: Array, what: str, definite: bool = False) -> None:
    """Vectorized check of a block of covariances ``(k, m, m)``: finite, symmetric and
    positive semi-definite (``definite``: positive definite).

    Readers check a whole block at once and then build events with :func:`prevalidated`,
    which is an order of magnitude faster than validating each event on construction.

    Raises:
        NonFiniteError, CovarianceError: naming ``what``.
    """
    from cmlkernel.errors import CovarianceError, NonFiniteError

    if cov.size == 0:
        return
    if not np.all(np.isfinite(cov)):
        raise NonFiniteError(f"{what}: non-finite covariance")
    scale = max(1.0, float(np.max(np.abs(cov))))
    if np.max(np.abs(cov - np.swapaxes(cov, -1, -2))) > 1e-9 * scale:
        raise CovarianceError(f"{what}: covariance is not symmetric")
    lo = float(np.min(np.linalg.eigvalsh(cov)))
    if lo < (1e-15 * scale if definite else -1e-12 * scale):
        raise CovarianceError(
            f"{what}: covariance is not positive {'' if definite else 'semi-'}definite"
        )


def prevalidated(cls: type[T], **values: object) -> T:
    """Build a frozen event dataclass from values already checked in bulk (see
    :func:`check_covariances`), skipping its per-object ``__post_init__`` checks.

    Fields not given take their declared defaults. Arrays must already have the dtype and
    shape the class's own constructor would produce; they are made read-only.
    """
    obj = object.__new__(cls)
    for name, default, factory in _field_defaults(cls):  # type: ignore[arg-type]
        if name in values:
            v = values[name]
        elif default is not dataclasses.MISSING:
            v = default
        elif factory is not dataclasses.MISSING:
            v = factory()
        else:
            raise TypeError(f"{cls.__name__}: missing value for {name}")
        if isinstance(v, np.ndarray):
            v.setflags(write=False)
        object.__setattr__(obj, name, v)
    return obj


@functools.cache
def _field_defaults(cls: type) -> tuple[tuple[str, Any, Any], ...]:
    return tuple((f.name, f.default, f.default_factory) for f in dataclasses.fields(cls))


# ----------------------------------------------------------------------------- statistics


@unique
class Reason(str, Enum):
    """Why a reader dropped, changed or ignored a reading (keys of :class:`ReaderStats`)."""

    BAD_LINE = "bad_line"  #: malformed line, skipped in skip-bad-lines mode
    OTHER_ROBOT = "other_robot"  #: UTIAS: a sighting of another robot
    UNKNOWN_BARCODE = "unknown_barcode"  #: UTIAS: a barcode that matches no subject
    NO_TRUTH = "no_truth"  #: no reference pose covers this time
    TIME_BACKWARDS = "time_backwards"  #: a time stamp earlier than the previous one (clamped)
    ODOMETRY_RESET = "odometry_reset"  #: CARMEN: odometry frame re-based after a correction
    IGNORED_MESSAGE = "ignored_message"  #: a message type the reader does not use
    TRUNCATED = "truncated"  #: the compressed file ends early; skip-bad-lines mode ends there
    GPS_JUMP = "gps_jump"  #: Victoria Park: GPS fix moving implausibly fast (kept, flagged)


@dataclass
class ReaderStats:
    """Counts of dropped, changed or ignored readings, per reason.

    Attributes:
        counts: ``reason -> count``; reasons are :class:`Reason` values or free-form strings
            (``ignored_message:NEFF``).
        examples: the first ``max_examples`` bad-line messages (file:line: message).
        max_examples: how many examples to keep.
    """

    counts: Counter[str] = field(default_factory=Counter)
    examples: list[str] = field(default_factory=list)
    max_examples: int = 5

    def add(self, reason: Reason | str, n: int = 1) -> None:
        """Count ``n`` readings for ``reason``."""
        self.counts[reason.value if isinstance(reason, Reason) else str(reason)] += n

    def bad_line(self, error: DataFormatError) -> None:
        """Count a malformed line and keep its message as an example."""
        self.add(Reason.BAD_LINE)
        if len(self.examples) < self.max_examples:
            self.examples.append(str(error))

    def __getitem__(self, reason: Reason | str) -> int:
        return int(self.counts[reason.value if isinstance(reason, Reason) else str(reason)])

    def as_dict(self) -> dict[str, object]:
        """JSON-ready form: ``{"counts": {...}, "bad_line_examples": [...]}``."""
        return {
            "counts": dict(sorted(self.counts.items())),
            "bad_line_examples": list(self.examples),
        }

    def report(self) -> str:
        """One line per reason, for a terminal."""
        if not self.counts:
            return "no readings dropped"
        lines = [f"{k}: {v}" for k, v in sorted(self.counts.items())]
        lines += [f"  e.g. {e}" for e in self.examples]
        return "\n".join(lines)


# ----------------------------------------------------------------------------- lines


class BadLine(ValueError):
    """Raised by a line parser for a malformed line; turned into a
    :class:`DataFormatError` with the file and line number (or counted) by
    :class:`LineSource`."""


def open_text(path: str | os.PathLike[str]) -> IO[str]:
    """Open a text log, plain or gzip-compressed (detected from the magic bytes).

    Raises:
        DataFormatError: the file does not exist or cannot be read.
    """
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            magic = fh.read(2)
        if magic == b"\x1f\x8b":
            return io.TextIOWrapper(gzip.open(p, "rb"), encoding="utf-8", errors="replace")
        return open(p, encoding="utf-8", errors="replace")
    except OSError as e:
        raise DataFormatError(f"cannot open: {e.strerror or e}", str(p)) from None


_NOT_TEXT = re.compile("[\ufffd\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")


def not_text(line: str) -> bool:
    """True when ``line`` holds bytes that were not UTF-8 (decoded as U+FFFD) or control
    characters other than tab and line ends: a line of binary data, not a message."""
    return _NOT_TEXT.search(line) is not None


def floats(tokens: Sequence[str], start: int, count: int, what: str) -> Array:
    """Parse ``tokens[start:start+count]`` as finite floats.

    Raises:
        BadLine: too few tokens, or a token that is not a finite number (``what`` names the
            field in the message).
    """
    if len(tokens) < start + count:
        raise BadLine(f"{what}: expected {count} values from token {start}, line has {len(tokens)}")
    part = tokens[start : start + count]
    try:
        if count <= 16:  # short lines: Python floats are faster than an array round trip
            vals = [float(t) for t in part]
            if not all(math.isfinite(v) for v in vals):
                raise BadLine(f"{what}: non-finite value")
            return np.array(vals)
        out = np.array(part, dtype=float)
    except BadLine:
        raise
    except ValueError:
        bad = next((t for t in part if not _is_float(t)), "?")
        raise BadLine(f"{what}: {bad!r} is not a number") from None
    if not np.all(np.isfinite(out)):
        raise BadLine(f"{what}: non-finite value")
    return out


def integer(token: str, what: str) -> int:
    """Parse one token as an integer (``"5"`` or ``"5.0"``).

    Raises:
        BadLine: not an integer.
    """
    try:
        v = float(token)
    except ValueError:
        raise BadLine(f"{what}: {token!r} is not a number") from None
    if not np.isfinite(v) or v != int(v):
        raise BadLine(f"{what}: {token!r} is not an integer")
    return int(v)


def _is_float(t: str) -> bool:
    try:
        float(t)
    except ValueError:
        return False
    return True


class LineSource:
    """Reads one text file line by line and routes parse errors.

    Blank lines and lines starting with ``comment`` are skipped. :meth:`records` applies a
    parser to the tokens of each line; a :class:`BadLine` from the parser becomes a
    :class:`DataFormatError` naming ``path:line``, or, with ``skip_bad_lines``, a count in
    ``stats``.

    Args:
        path: the file (plain or gzip).
        stats: where skipped lines are counted.
        skip_bad_lines: count malformed lines instead of raising.
        comment: comment prefix, or ``None`` for none.
        delimiter: token separator; ``None`` splits on any whitespace.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        stats: ReaderStats,
        skip_bad_lines: bool = False,
        comment: str | None = "#",
        delimiter: str | None = None,
    ):
        self.path = Path(path)
        self.stats = stats
        self.skip_bad_lines = skip_bad_lines
        self.comment = comment
        self.delimiter = delimiter

    def lines(self) -> Iterator[tuple[int, list[str]]]:
        """``(line number from 1, tokens)`` of every non-blank, non-comment line.

        A line that is not text (bytes that are not UTF-8, control characters) is a bad
        line. A compressed file that ends early or is corrupt raises a
        :class:`DataFormatError` naming the last line read; with ``skip_bad_lines`` the
        stream ends there instead, counted as ``truncated`` and logged."""
        lineno = 0
        with open_text(self.path) as fh:
            try:
                for lineno, text in enumerate(fh, 1):
                    s = text.strip()
                    if not s or (self.comment is not None and s.startswith(self.comment)):
                        continue
                    if not_text(s):
                        self.fail("not a line of text (bytes that are not UTF-8 or control "
                                  "characters)", lineno)
                        continue
                    yield lineno, [t.strip() for t in s.split(self.delimiter)]
            except (EOFError, OSError, zlib.error) as e:
                after = f"after line {lineno}" if lineno else "before the first line"
                message = f"compressed data truncated or corrupt {after} ({e})"
                if not self.skip_bad_lines:
                    raise DataFormatError(f"{message}; --skip-bad-lines reads the log up to "
                                          "there", str(self.path), lineno or None) from None
                self.stats.add(Reason.TRUNCATED)
                _log.warning("%s: %s; the log ends there", self.path, message)

    def fail(self, message: str, lineno: int | None) -> None:
        """Raise (or count) a malformed line at ``lineno``."""
        err = DataFormatError(message, str(self.path), lineno)
        if not self.skip_bad_lines:
            raise err
        self.stats.bad_line(err)

    def records(self, parse: Callable[[list[str]], T | None]) -> Iterator[tuple[int, T]]:
        """``(line number, parse(tokens))`` for every line whose parser returned a value."""
        for lineno, tokens in self.lines():
            try:
                rec = parse(tokens)
            except BadLine as e:
                self.fail(str(e), lineno)
                continue
            if rec is not None:
                yield lineno, rec


class Clock:
    """Checks that time stamps of one stream do not go backwards.

    Args:
        source: the stream's :class:`LineSource` (for error messages and counts).
        clamp: when True a backward stamp is replaced by the previous one and counted
            (``time_backwards``); when False it is a malformed line.
    """

    def __init__(self, source: LineSource, clamp: bool = False):
        self.source = source
        self.clamp = clamp
        self.last = -np.inf

    def check(self, t: float, lineno: int) -> float | None:
        """The accepted time for a stamp ``t`` read at ``lineno``, or ``None`` when the line
        was counted as bad (skip mode)."""
        if t >= self.last:
            self.last = t
            return t
        if self.clamp:
            self.source.stats.add(Reason.TIME_BACKWARDS)
            return self.last
        self.source.fail(f"time {t!r} is before the previous time {self.last!r}", lineno)
        return None


# ----------------------------------------------------------------------------- motion


def split_at(
    starts: Array, ends: Array, cuts: Iterator[float], pending: list[float]
) -> Iterator[tuple[int, float, float]]:
    """Cut intervals ``[starts[i], ends[i])`` at the times of a sorted stream.

    Used to end motion exactly at observation times, so that the filter predicts to the
    instant of each scan.

    Args:
        starts: interval starts ``(k,)`` (s), non-decreasing.
        ends: interval ends ``(k,)`` (s), ``ends[i] >= starts[i]``.
        cuts: sorted cut times (s), consumed lazily and shared across calls.
        pending: a one-element look-ahead buffer shared across calls (start with ``[]``).

    Returns:
        ``(i, t0, t1)`` sub-intervals, in order.
    """
    for i in range(starts.size):
        t0, t_end = float(starts[i]), float(ends[i])
        while True:
            if not pending:
                nxt = next(cuts, None)
                if nxt is None:
                    pending.append(np.inf)
                else:
                    pending.append(float(nxt))
            c = pending[0]
            if c <= t0:
                pending.pop()
                continue
            if c < t_end:
                yield i, t0, c
                t0 = c
                pending.pop()
                continue
            break
        if t_end > t0:
            yield i, t0, t_end


# ----------------------------------------------------------------------------- noise


@dataclass(frozen=True)
class IncrementNoise:
    """Covariance of a measured pose increment (wheel odometry read as poses).

    A random-walk model, so that the covariance of a path does not depend on how finely
    the log samples it: with ``d`` the distance and ``a`` the absolute turn of an
    increment,
    ``var(dx) = var(dy) = trans_per_m**2 * d + trans_floor**2`` and
    ``var(dtheta) = rot_per_m**2 * d + rot_per_rad**2 * a + rot_floor**2``.

    Attributes:
        trans_per_m: translation noise density (m per sqrt(m)).
        rot_per_m: heading noise from translation (rad per sqrt(m)).
        rot_per_rad: heading noise from turning (rad per sqrt(rad)).
        trans_floor: translation standard deviation of any increment (m), keeps it
            positive definite.
        rot_floor: heading standard deviation of any increment (rad).
    """

    trans_per_m: float = 0.05
    rot_per_m: float = 0.02
    rot_per_rad: float = 0.05
    trans_floor: float = 1e-3
    rot_floor: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("trans_per_m", "rot_per_m", "rot_per_rad", "trans_floor", "rot_floor"):
            if not (getattr(self, name) >= 0 and np.isfinite(getattr(self, name))):
                raise ConfigError(f"must be finite and >= 0, got {getattr(self, name)}", name)

    def covariance(self, delta: Array) -> Array:
        """Covariances ``(..., 3, 3)`` (robot frame) of increments ``delta`` ``(..., 3)``."""
        d = np.hypot(delta[..., 0], delta[..., 1])
        a = np.abs(delta[..., 2])
        vt = self.trans_per_m**2 * d + self.trans_floor**2
        vr = self.rot_per_m**2 * d + self.rot_per_rad**2 * a + self.rot_floor**2
        cov = np.zeros(delta.shape[:-1] + (3, 3))
        cov[..., 0, 0] = vt
        cov[..., 1, 1] = vt
        cov[..., 2, 2] = vr
        return cov


def pose_increments(
    poses: Iterable[tuple[float, Array]], noise: IncrementNoise
) -> Iterator[Odometry]:
    """Odometry increments between successive absolute odometry poses.

    Args:
        poses: ``(time s, pose (3,))`` in time order, in the odometry frame.
        noise: covariance model of each increment.

    Returns:
        One :class:`Odometry` per pose after the first, ``delta = (-)p_{k-1} (+) p_k``.
    """
    from cmlkernel import geometry as geo

    prev: Array | None = None
    for t, p in poses:
        if prev is not None:
            d = geo.relative(prev, p)
            yield Odometry(delta=d, cov=noise.covariance(d), time=t)
        prev = p


# ----------------------------------------------------------------------------- data folder


class DataNotFoundError(CmlError, FileNotFoundError):
    """The data folder (or a file expected in it) does not exist."""


def _repo_root() -> Path:
    return Path(__file__).resolve().parents[2]


def data_dir_candidates(data_dir: str | os.PathLike[str] | None = None) -> list[Path]:
    """Where the data folder is looked for, in order: ``data_dir``, ``$CML_DATA``,
    ``<repo root>/../shared/data``, ``<cwd>/../shared/data``."""
    if data_dir is not None:
        return [Path(data_dir)]
    out = []
    env = os.environ.get(DATA_ENV)
    if env:
        return [Path(env)]
    out.append(_repo_root().parent / "shared" / "data")
    out.append(Path.cwd().parent / "shared" / "data")
    return out


def resolve_data_dir(data_dir: str | os.PathLike[str] | None = None) -> Path:
    """The data folder: ``data_dir`` when given, else ``$CML_DATA``, else ``../shared/data``
    relative to the repository root or to the current directory.

    Raises:
        DataNotFoundError: none of the candidates is a directory.
    """
    cands = data_dir_candidates(data_dir)
    for c in cands:
        if c.is_dir():
            return c
    raise DataNotFoundError(
        "data folder not found; looked in "
        + ", ".join(str(c) for c in cands)
        + f" (give --data-dir or set {DATA_ENV})"
    )


def dataset_path(
    sub: str | os.PathLike[str], data_dir: str | os.PathLike[str] | None = None
) -> Path:
    """``<data folder>/sub``, checked to exist.

    Raises:
        DataNotFoundError: the data folder or ``sub`` inside it is missing.
    """
    p = resolve_data_dir(data_dir) / sub
    if not p.exists():
        raise DataNotFoundError(f"{p} does not exist")
    return p
