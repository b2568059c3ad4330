"""Defects of real CARMEN logs, made on purpose from sound ones (robustness checks).

Each function takes the lines of a CARMEN log and returns new lines with one kind of
defect that real logs show (see :mod:`sensors.logs.health`):

* :func:`zero_times` -- every stamp 0 (a logger without a clock);
* :func:`zero_odometry_times` -- every ``ODOM`` stamp 0;
* :func:`clock_jump` -- the clock steps back by some seconds, runs on, then sticks at
  ``4294967295`` (an unsigned 32-bit counter at its end);
* :func:`coarse_times` -- the stamps as epoch seconds printed with six significant digits
  (``1.13486e+09``);
* :func:`drop_odometry` -- no odometry for the scan intervals around the largest turn of
  the reference poses, ``seconds`` long at least;
* :func:`truncate` -- the log cut off in the middle of a line (a logger killed, a copy
  interrupted);
* :func:`duplicate_lines` -- a block of data lines written twice (a logger's buffer
  flushed again);
* :func:`drop_scans` -- the laser lines of a span of the log missing, the odometry kept (a
  scanner that stopped for a while);
* :func:`max_range_scans` -- scans whose every beam reads the scanner's maximum range (a
  blinded or disconnected scanner that still reports).

:func:`write_defect` writes one to a file. Stamps are the third token from the end (ipc)
and the last (logger) of every data line.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Sequence
from pathlib import Path

from cmlkernel import geometry as geo
from sensors.logs.carmen import LASER_MESSAGES, laser_pose_tokens
from sensors.logs.common import open_text

Lines = list[str]

_DATA = ("ODOM", *LASER_MESSAGES, "SONAR", "NEFF", "TRUEPOS")
#: the value a stuck 32-bit clock reads
STUCK = 4294967295.0


def read_lines(path: str | os.PathLike[str]) -> Lines:
    """The lines of a log (plain or gzip), without line ends."""
    with open_text(path) as fh:
        return [ln.rstrip("\n") for ln in fh]


def _stamped(line: str) -> bool:
    tk = line.split()
    return bool(tk) and tk[0] in _DATA and len(tk) >= 4


def _set_times(line: str, f: Callable[[float], str]) -> str:
    tk = line.split()
    for i in (-3, -1):
        try:
            tk[i] = f(float(tk[i]))
        except ValueError:
            pass
    return " ".join(tk)


def _at_index(f: Callable[[int, float], str], k: int, t: float) -> str:
    return f(k, t)


def _map_times(lines: Sequence[str], f: Callable[[int, float], str],
               kinds: tuple[str, ...] = _DATA) -> Lines:
    out, k = [], 0
    for ln in lines:
        if _stamped(ln) and ln.split()[0] in kinds:
            out.append(_set_times(ln, functools.partial(_at_index, f, k)))
            k += 1
        else:
            out.append(ln)
    return out


def zero_times(lines: Sequence[str]) -> Lines:
    """Every stamp of every data line 0."""
    return _map_times(lines, lambda k, t: "0")


def zero_odometry_times(lines: Sequence[str]) -> Lines:
    """Every ``ODOM`` stamp 0."""
    return _map_times(lines, lambda k, t: "0", ("ODOM",))


def clock_jump(lines: Sequence[str], back_at: float = 0.3, back_s: float = 200.0,
               stuck_at: float = 0.6) -> Lines:
    """From ``back_at`` (fraction of the data lines) on, stamps ``back_s`` seconds early;
    from ``stuck_at`` on, every stamp :data:`STUCK`. Stamps that are 0 stay 0."""
    n = sum(1 for ln in lines if _stamped(ln))

    def f(k: int, t: float) -> str:
        if t == 0:
            return "0"
        if k >= stuck_at * n:
            return f"{STUCK:.6f}"
        if k >= back_at * n:
            return f"{t - back_s:.6f}"
        return f"{t:.6f}"

    return _map_times(lines, f)


def coarse_times(lines: Sequence[str], epoch: float = 1134863807.0) -> Lines:
    """Stamps as ``epoch + t`` printed with six significant digits (0 stays 0)."""
    return _map_times(lines, lambda k, t: "0" if t == 0 else f"{epoch + t:.6g}")


def largest_turn(lines: Sequence[str], seconds: float = 3.0) -> tuple[int, int, float]:
    """Laser line indices ``(i, j)`` (j > i) of the span of at least ``seconds`` (by the
    laser stamps; one interval where they do not advance) with the largest reference
    turn, and the turn (rad)."""
    poses, times = [], []
    for ln in lines:
        tk = ln.split()
        if tk and tk[0] in LASER_MESSAGES:
            p = laser_pose_tokens(tk)
            if p is not None and len(p) == 3:
                poses.append(p)
                times.append(float(tk[-3]))
    best = (0, 1, 0.0)
    for i in range(len(poses) - 1):
        j = i + 1
        # a clock that does not advance (coarse or stuck stamps) counts one interval
        while j < len(poses) - 1 and times[i] < times[j] and times[j] - times[i] < seconds:
            j += 1
        turn = abs(float(geo.wrap_angle(poses[j][2] - poses[i][2])))
        if turn > best[2]:
            best = (i, j, turn)
    return best


def drop_odometry(lines: Sequence[str], seconds: float = 3.0) -> tuple[Lines, float]:
    """Remove every ``ODOM`` line (except the re-basing ones right after a laser line)
    between the laser lines of :func:`largest_turn`; the lines and the turn (rad)."""
    i, j, turn = largest_turn(lines, seconds)
    out, k, prev_laser = [], -1, False
    for ln in lines:
        tk = ln.split()
        kind = tk[0] if tk else ""
        if kind in LASER_MESSAGES:
            k += 1
            prev_laser = True
            out.append(ln)
            continue
        if kind == "ODOM" and i <= k < j and not prev_laser:
            continue
        if kind == "ODOM":
            prev_laser = False
        out.append(ln)
    return out, turn


def _laser_indices(lines: Sequence[str]) -> list[int]:
    return [k for k, ln in enumerate(lines) if ln.split()[:1] and ln.split()[0] in LASER_MESSAGES]


def truncate(lines: Sequence[str], fraction: float = 0.5) -> Lines:
    """The first ``fraction`` of the lines, the last of them a laser line cut after half
    of its characters (no line end)."""
    lasers = [k for k in _laser_indices(lines) if k >= fraction * len(lines)]
    k = lasers[0] if lasers else len(lines) - 1
    return [*lines[:k], lines[k][: len(lines[k]) // 2]]


def duplicate_lines(lines: Sequence[str], start: float = 0.3, count: int = 60) -> Lines:
    """Every data line of a block of ``count`` data lines from ``start`` (fraction of the
    lines) written twice, each copy right after its original."""
    out: Lines = []
    first = int(start * len(lines))
    done = 0
    for k, ln in enumerate(lines):
        out.append(ln)
        if k >= first and done < count and _stamped(ln):
            out.append(ln)
            done += 1
    return out


def drop_scans(lines: Sequence[str], start: float = 0.4, scans: int = 20) -> Lines:
    """Remove ``scans`` successive laser lines from the first one at ``start`` (fraction of
    the lines) on; the odometry lines stay."""
    lasers = [k for k in _laser_indices(lines) if k >= start * len(lines)][:scans]
    gone = set(lasers)
    return [ln for k, ln in enumerate(lines) if k not in gone]


def max_range_scans(lines: Sequence[str], start: float = 0.5, scans: int = 5,
                    max_range: float = 81.91) -> Lines:
    """Set every beam of ``scans`` successive ``FLASER`` / ``RLASER`` lines from ``start``
    (fraction of the lines) on to ``max_range`` (m; the SICK LMS's no-return reading is
    81.91 m, beyond the reader's default 50 m limit)."""
    chosen = set([k for k in _laser_indices(lines)
                  if k >= start * len(lines) and lines[k].split()[0] != "ROBOTLASER1"][:scans])
    out: Lines = []
    for k, ln in enumerate(lines):
        if k in chosen:
            tk = ln.split()
            n = int(tk[1])
            tk[2:2 + n] = [f"{max_range:g}"] * n
            ln = " ".join(tk)
        out.append(ln)
    return out


def write_defect(lines: Sequence[str], path: str | os.PathLike[str]) -> Path:
    """Write ``lines`` as a plain-text log."""
    p = Path(path)
    p.write_text("\n".join(lines) + "\n")
    return p
