"""Hough perceptual grouping of sonar returns (paper 001 section 3, Figs. 10-12).

A batch of returns from many robot positions (about 20) votes into two tables: ``(rho,
theta)`` cells for lines and ``(x, y)`` cells for points. Each return votes once for every
cell its constraint allows (:func:`sensors.sonar.line_constraint`,
:func:`sensors.sonar.point_constraint`): a sinusoid segment across the beam in the line
table, an arc in the point table. Peaks above a vote threshold become feature hypotheses
carrying the returns that voted for them; the hypotheses are then confirmed (or not) by the
filter's delayed initialization and batch update.

Peaks are taken greedily: the strongest cell (votes summed over a 3 x 3 neighbourhood, so a
peak split across cell borders is not lost) becomes a hypothesis, its returns withdraw all
their votes, and the next peak is searched, until none reaches the threshold. Inside
the grouping a line is ``(rho, theta)`` with ``theta`` the direction of its normal *from
the sensors* (a return votes along its beam), so ``rho = x_s cos theta + y_s sin theta +
r`` may be negative and runs continuously through 0: a wall through the map origin keeps
its votes in one cell and its fit in one branch. Hypotheses are reported with ``rho >= 0``
(``(rho, theta)`` and ``(-rho, theta + pi)`` are one line).

Cost: the evaluation of a candidate cell (a fit to the returns voting near it, which
then gathers every alive return it explains; a refit; the model selection) depends only
on the returns still alive among those it involved, so both stages are cached across
rounds and redone only when one of those returns was taken by a hypothesis. A candidate
whose gathered returns cannot outnumber the best hypothesis of the round skips the
second stage (its score is at most their number). The fits are Gauss-Newton steps with
the 2 x 2 normal equations solved in closed form.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum, unique
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel import geometry as geo
from cmlkernel.config import require

Array = NDArray[np.float64]


@unique
class HypothesisKind(str, Enum):
    LINE = "line"
    POINT = "point"


@dataclass(frozen=True)
class HoughConfig:
    """Grouping parameters (the paper leaves them to the implementer).

    Attributes:
        rho_cell: line table cell size in rho (m).
        theta_cell_deg: line table cell size in theta (deg).
        point_cell: point table cell size (m).
        line_votes: least number of returns voting for a line hypothesis.
        point_votes: least number of returns voting for a point hypothesis.
        min_positions: least number of distinct robot positions among a hypothesis's
            returns (a wall seen from one place is not yet a wall).
        batch_positions: robot positions per batch (about 20 in the paper).
        candidates: peaks of each table examined per extracted hypothesis.
        beam_margin_deg: margin added to each side of a beam when testing whether a
            fitted feature lies inside it (specular echoes come from the beam's edge too).
        line_selection_margin: when a point explains as many of a line candidate's
            returns, the line is kept only if the point's sum of squared normalized
            residuals is larger by at least this much. A wall's returns (nearly constant
            ranges along the path) fit no point, but the returns of a corner seen far
            ahead over a short baseline fit a line through the beam edges almost as well
            as the point: such returns wait for a better vantage point rather than make
            a spurious wall. (A point candidate only needs a smaller sum than the line.)
    """

    rho_cell: float = 0.05
    theta_cell_deg: float = 2.0
    point_cell: float = 0.05
    line_votes: int = 8
    point_votes: int = 6
    min_positions: int = 4
    batch_positions: int = 20
    candidates: int = 4
    beam_margin_deg: float = 5.0
    line_selection_margin: float = 9.0

    def __post_init__(self) -> None:
        require(self.rho_cell > 0, "rho_cell", "must be > 0")
        require(0 < self.theta_cell_deg <= 45, "theta_cell_deg", "must be in (0, 45]")
        require(self.point_cell > 0, "point_cell", "must be > 0")
        require(self.line_votes >= 2, "line_votes", "must be >= 2")
        require(self.point_votes >= 2, "point_votes", "must be >= 2")
        require(self.min_positions >= 1, "min_positions", "must be >= 1")
        require(self.batch_positions >= 2, "batch_positions", "must be >= 2")
        require(self.line_selection_margin >= 0, "line_selection_margin", "must be >= 0")


@dataclass(frozen=True)
class HoughHypothesis:
    """A grouped feature: ``kind``, its parameters (``(rho m, theta rad)`` of a line or
    ``(x, y)`` m of a point, at the cell centre), the number of votes and the indices of the
    returns (into the batch) that voted for it."""

    kind: HypothesisKind
    params: Array
    votes: int
    members: NDArray[np.intp]


#: rho cell indices are offset by this so that cell keys stay non-negative
_RHO_OFFSET = 1 << 20


def _line_votes(poses: Array, ranges: Array, widths: Array, cfg: HoughConfig,
                ) -> tuple[NDArray[np.int64], NDArray[np.intp]]:
    """Keys of the (rho, theta) cells each return votes for (``theta`` the normal's
    direction from the sensor, signed ``rho``), and the voting return."""
    dth = np.deg2rad(cfg.theta_cell_deg)
    n_th = int(np.ceil(2 * np.pi / dth))
    lo = np.floor((poses[:, 2] - widths / 2) / dth).astype(np.int64)
    hi = np.floor((poses[:, 2] + widths / 2) / dth).astype(np.int64)
    counts = hi - lo + 1
    owner = np.repeat(np.arange(poses.shape[0]), counts)
    start = np.repeat(lo - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    cell = np.arange(owner.size) + start
    th = (cell + 0.5) * dth
    rho = poses[owner, 0] * np.cos(th) + poses[owner, 1] * np.sin(th) + ranges[owner]
    ti = np.mod(cell, n_th).astype(np.int64)
    ri = np.floor(rho / cfg.rho_cell).astype(np.int64) + _RHO_OFFSET
    return ri * n_th + ti, owner


def _point_votes(poses: Array, ranges: Array, widths: Array, cfg: HoughConfig,
                 ) -> tuple[NDArray[np.int64], NDArray[np.intp], int]:
    """Keys of the (x, y) cells each return's arc crosses, and the voting return."""
    n = np.maximum(np.ceil(ranges * widths / (0.5 * cfg.point_cell)).astype(np.int64), 1) + 1
    owner = np.repeat(np.arange(poses.shape[0]), n)
    frac = (np.arange(owner.size) - np.repeat(np.concatenate([[0], np.cumsum(n)[:-1]]), n)) \
        / np.repeat(n - 1, n)
    th = poses[owner, 2] + (frac - 0.5) * widths[owner]
    x = poses[owner, 0] + ranges[owner] * np.cos(th)
    y = poses[owner, 1] + ranges[owner] * np.sin(th)
    xi = np.floor(x / cfg.point_cell).astype(np.int64)
    yi = np.floor(y / cfg.point_cell).astype(np.int64)
    span = int(2**20)
    return (xi + span // 2) * span + (yi + span // 2), owner, span


class _Table:
    """One vote table: votes sorted by cell, per-cell vote ranges, neighbourhoods."""

    def __init__(self, key: NDArray[np.int64], owner: NDArray[np.intp],
                 neigh: Callable[[np.int64], NDArray[np.int64]]) -> None:
        order = np.argsort(key, kind="stable")
        self.key = key[order]
        self.owner = owner[order]
        self.cells, self.start, self.vote_cell = np.unique(
            self.key, return_index=True, return_inverse=True)
        self.end = np.append(self.start[1:], self.key.size)
        self.neigh = neigh

    def counts(self, alive: NDArray[np.bool_]) -> Array:
        # weighted, so float64 (the stubs type every bincount as integer); no copy made
        return np.bincount(self.vote_cell, weights=alive[self.owner],
                           minlength=self.cells.size).astype(np.float64, copy=False)

    def members(self, ci: int, alive: NDArray[np.bool_]) -> NDArray[np.intp]:
        """Alive returns voting in cell ``ci`` or its 3 x 3 neighbourhood."""
        nk = self.neigh(self.cells[ci])
        j = np.searchsorted(self.cells, nk)
        ok = j < self.cells.size
        j, nk = j[ok], nk[ok]
        j = j[self.cells[j] == nk]
        if j.size == 0:
            return np.zeros(0, np.intp)
        mark = np.zeros(alive.size, dtype=bool)
        for c in j:
            mark[self.owner[self.start[c]:self.end[c]]] = True
        return np.flatnonzero(mark & alive)


def _wrap(a: Array) -> Array:
    """Angles wrapped to ``[-pi, pi)`` (cheap form for the fits)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _residuals(kind: HypothesisKind, x: Array, P: Array, r: Array, w: Array,
               sig: Array) -> tuple[Array, NDArray[np.bool_]]:
    """Normalized range residuals of returns under a line ``(rho, theta)`` or point
    ``(x, y)``, and whether the feature lies inside each return's beam."""
    if kind is HypothesisKind.LINE:
        res = x[0] - P[:, 0] * math.cos(x[1]) - P[:, 1] * math.sin(x[1]) - r
        ang = _wrap(x[1] - P[:, 2])
    else:
        dx, dy = x[0] - P[:, 0], x[1] - P[:, 1]
        res = np.sqrt(dx * dx + dy * dy) - r
        ang = _wrap(np.arctan2(dy, dx) - P[:, 2])
    return res / sig, np.abs(ang) <= 0.5 * w


def _fit(kind: HypothesisKind, x0: Array, P: Array, r: Array, w: Array, sig: Array,
         iterations: int = 5) -> tuple[Array, NDArray[np.bool_], float]:
    """Gauss-Newton fit of a line ``(rho, theta)`` or point ``(x, y)`` to returns; returns
    the parameters, the inliers (within 3 sigma, and the feature inside each beam) and
    the mean squared normalized residual of the inliers."""
    x0_, x1_ = float(x0[0]), float(x0[1])
    px, py = P[:, 0], P[:, 1]
    iw2 = 1.0 / (sig * sig)
    sum_w = float(iw2.sum())
    for _ in range(iterations):
        if kind is HypothesisKind.LINE:
            c, s_ = math.cos(x1_), math.sin(x1_)
            res = x0_ - px * c - py * s_ - r
            j1 = px * s_ - py * c
            wj1 = iw2 * j1
            a = sum_w + 1e-9  # d res / d rho = 1
            b = float(wj1.sum())
            g0 = float(np.dot(iw2, res))
        else:
            dx, dy = x0_ - px, x1_ - py
            dist = np.maximum(np.sqrt(dx * dx + dy * dy), 1e-9)
            res = dist - r
            wj0 = iw2 * dx / dist
            j1 = dy / dist
            wj1 = iw2 * j1
            a = float(np.dot(wj0, dx / dist)) + 1e-9
            b = float(np.dot(wj0, j1))
            g0 = float(np.dot(wj0, res))
        # normal equations (J^T W J + 1e-9 I) step = J^T W res, 2 x 2, in closed form
        c2 = float(np.dot(wj1, j1)) + 1e-9
        g1 = float(np.dot(wj1, res))
        det = a * c2 - b * b
        if not det > 0:
            break
        s0, s1 = (c2 * g0 - b * g1) / det, (a * g1 - b * g0) / det
        x0_ -= s0
        x1_ -= s1
        if max(abs(s0), abs(s1)) < 1e-6:
            break
    x = np.array([x0_, x1_])
    z, inside = _residuals(kind, x, P, r, w, sig)
    inl = (np.abs(z) < 3.0) & inside
    chi = float(np.mean(z[inl] ** 2)) if inl.any() else np.inf
    return x, inl, chi


def hough_group(
    sensor_poses: ArrayLike,
    ranges: ArrayLike,
    beam_widths: ArrayLike | float,
    position_ids: ArrayLike | None = None,
    config: HoughConfig | None = None,
    sigma: ArrayLike | None = None,
) -> list[HoughHypothesis]:
    """Group a batch of sonar returns into line and point hypotheses.

    Candidate peaks of both tables are refined by a least-squares fit of their model to
    the returns that voted for them; a candidate is kept only when its model explains its
    returns better than the other model does (returns from a corner also vote for the lines
    through the corner): more of them, or as many with a smaller sum of squared normalized
    residuals (by ``line_selection_margin`` for a line); and its score is the number of
    returns it explains within 3 sigma
    with the feature inside each return's beam.

    Args:
        sensor_poses: ``(k, 3)`` world poses of the transducers at each return.
        ranges: ``(k,)`` ranges (m).
        beam_widths: ``(k,)`` or one beam width (rad).
        position_ids: ``(k,)`` robot position (step) of each return, for the
            ``min_positions`` rule (default: every return its own position).
        config: grouping parameters.
        sigma: ``(k,)`` range std of each return (m); default 1 % of range, at least 1 cm.

    Returns:
        Hypotheses, strongest first; their ``members`` index the batch.
    """
    cfg = config or HoughConfig()
    P = np.asarray(sensor_poses, dtype=float).reshape(-1, 3)
    r = np.asarray(ranges, dtype=float).reshape(-1)
    k = r.size
    if k == 0:
        return []
    w = np.broadcast_to(np.asarray(beam_widths, dtype=float), (k,)).astype(float)
    w_fit = w + 2 * np.deg2rad(cfg.beam_margin_deg)  # beams as the fits test them
    sig = (np.maximum(0.01 * r, 0.01) if sigma is None
           else np.broadcast_to(np.asarray(sigma, dtype=float), (k,)))
    pos = np.arange(k) if position_ids is None else np.asarray(position_ids).reshape(-1)
    dth = np.deg2rad(cfg.theta_cell_deg)
    n_th = int(np.ceil(2 * np.pi / dth))

    lkey, lown = _unique_votes(*_line_votes(P, r, w, cfg))
    pk, po, span = _point_votes(P, r, w, cfg)
    pkey, pown = _unique_votes(pk, po)
    offs = np.array([(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)])

    def line_neigh(c: np.int64) -> NDArray[np.int64]:
        ri, ti = c // n_th, c % n_th
        return np.unique((ri + offs[:, 0]) * n_th + np.mod(ti + offs[:, 1], n_th))

    def point_neigh(c: np.int64) -> NDArray[np.int64]:
        return np.unique(c + offs[:, 0] * span + offs[:, 1])

    def centre(kind: HypothesisKind, c: np.int64) -> Array:
        if kind is HypothesisKind.LINE:
            return np.array([(c // n_th - _RHO_OFFSET + 0.5) * cfg.rho_cell,
                             (c % n_th + 0.5) * dth])
        return np.array([(c // span - span // 2 + 0.5) * cfg.point_cell,
                         (c % span - span // 2 + 0.5) * cfg.point_cell])

    tables = {HypothesisKind.LINE: (_Table(lkey, lown, line_neigh), cfg.line_votes),
              HypothesisKind.POINT: (_Table(pkey, pown, point_neigh), cfg.point_votes)}
    other = {HypothesisKind.LINE: HypothesisKind.POINT, HypothesisKind.POINT: HypothesisKind.LINE}
    alive = np.ones(k, dtype=bool)
    out: list[HoughHypothesis] = []
    # (kind, cell) -> (returns stage 1 involved, its result): valid while all are alive
    gathered: dict[tuple[HypothesisKind, int], tuple[NDArray[np.intp], Any]] = {}
    # (kind, cell) -> (the stage-1 result it was computed from, its result)
    scored: dict[tuple[HypothesisKind, int], tuple[Any, Any]] = {}

    def gather(kind: HypothesisKind, table: _Table, need: int, ci: int
               ) -> tuple[NDArray[np.intp], tuple[Array, NDArray[np.intp]] | None]:
        """Stage 1 of a candidate cell: a fit to the alive returns voting in its
        neighbourhood, then every alive return that fit explains: ``(x, returns)``."""
        mem = table.members(ci, alive)
        if mem.size < need:
            return mem, None
        x, inl, chi = _fit(kind, centre(kind, table.cells[ci]), P[mem], r[mem], w_fit[mem],
                           sig[mem])
        if not inl.any():
            return mem, None
        # every alive return the fitted feature explains joins, then one refit
        live = np.flatnonzero(alive)
        z, inside = _residuals(kind, x, P[live], r[live], w_fit[live], sig[live])
        first = mem
        mem = live[(np.abs(z) < 3.0) & inside]
        mark = np.zeros(k, dtype=bool)
        mark[first] = True
        mark[mem] = True
        involved = np.flatnonzero(mark)
        if mem.size < need:
            return involved, None
        return involved, (x, mem)

    def score(kind: HypothesisKind, need: int, x: Array, mem: NDArray[np.intp]
              ) -> tuple[Array, int, NDArray[np.intp]] | None:
        """Stage 2: refit to the gathered returns and model selection: ``(x, n_in,
        members)`` or None."""
        x, inl, chi = _fit(kind, x, P[mem], r[mem], w_fit[mem], sig[mem], iterations=3)
        n_in = int(inl.sum())
        if n_in < need or np.unique(pos[mem[inl]]).size < cfg.min_positions:
            return None
        # the other model on the same returns: keep this one only if it explains more
        alt_start = (_line_through(x, P[mem]) if kind is HypothesisKind.POINT
                     else _point_on(x, P[mem], r[mem]))
        _, inl2, chi2 = _fit(other[kind], alt_start, P[mem], r[mem], w_fit[mem], sig[mem])
        n_alt = int(inl2.sum())
        margin = cfg.line_selection_margin if kind is HypothesisKind.LINE else 0.0
        if n_alt > n_in or (n_alt == n_in and n_alt * chi2 < n_in * chi + margin):
            return None
        return x, n_in, mem[inl]

    def cached(key: tuple[HypothesisKind, int], compute: Any) -> Any:
        hit = gathered.get(key)
        if hit is None or not alive[hit[0]].all():
            hit = compute()
            gathered[key] = hit
        return hit[1]

    while alive.sum() >= min(cfg.line_votes, cfg.point_votes):
        # stage 1 for the strongest cells of both tables, in table order
        cands: list[tuple[int, HypothesisKind, int, tuple[HypothesisKind, int],
                          tuple[Array, NDArray[np.intp]]]] = []
        for kind, (table, need) in tables.items():
            counts = table.counts(alive)
            top = min(cfg.candidates, counts.size)
            best_cells = np.argpartition(-counts, top - 1)[:top] if top else counts[:0]
            # strongest first; ties by cell order, as a stable sort of all counts would
            order = np.lexsort((-best_cells, counts[best_cells]))[::-1]
            for ci in best_cells[order]:
                if counts[ci] < need / 3:
                    break
                key = (kind, int(ci))
                g = cached(key, lambda: gather(kind, table, need, int(ci)))
                if g is not None:
                    cands.append((len(cands), kind, need, key, g))
        # stage 2 by number of gathered returns: the score cannot exceed it; ties go to
        # the earlier candidate (table order, then votes)
        best = None
        best_rank = (0, 0)
        for seq, kind, need, key, g in sorted(cands, key=lambda c: -c[4][1].size):
            x0, mem0 = g
            if best is not None and (mem0.size, -seq) <= best_rank:
                break
            hit = scored.get(key)
            if hit is None or hit[0] is not g:
                hit = (g, score(kind, need, x0, mem0))
                scored[key] = hit
            res = hit[1]
            if res is None or (best is not None and (res[1], -seq) <= best_rank):
                continue
            best = (kind, res[0], res[1], res[2])
            best_rank = (res[1], -seq)
        if best is None:
            break
        kind, x, n_in, members = best
        if kind is HypothesisKind.LINE:  # reported with rho >= 0
            x = np.array([-x[0], x[1] + np.pi]) if x[0] < 0 else x
            x = np.array([x[0], geo.wrap_angle(x[1])])
        out.append(HoughHypothesis(kind, x, n_in, members))
        alive[members] = False
    return out


def _line_through(p: Array, P: Array) -> Array:
    """Start of a line fit for returns explained by point ``p``: the line through ``p``
    whose normal is the mean bearing from the sensors."""
    d = p - P[:, :2]
    th = np.arctan2(np.mean(np.sin(np.arctan2(d[:, 1], d[:, 0]))),
                    np.mean(np.cos(np.arctan2(d[:, 1], d[:, 0]))))
    return np.array([p[0] * np.cos(th) + p[1] * np.sin(th), th])


def _point_on(line: Array, P: Array, r: Array) -> Array:
    """Start of a point fit for returns explained by ``line``: the mean foot point."""
    n = np.array([np.cos(line[1]), np.sin(line[1])])
    feet = P[:, :2] + r[:, None] * n
    return cast(Array, feet.mean(axis=0))


def _unique_votes(key: NDArray[np.int64], owner: NDArray[np.intp]
                  ) -> tuple[NDArray[np.int64], NDArray[np.intp]]:
    """Drop repeated votes of one return for one cell (keys are non-negative)."""
    if key.size == 0:
        return key, owner
    width = int(key.max()) + 1
    both = np.unique(owner.astype(np.int64) * width + key)
    return both % width, (both // width).astype(np.intp)
