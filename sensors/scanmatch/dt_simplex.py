"""Scan matching by distance transform and Nelder-Mead simplex (paper 002, section 2.3).

The reference points become a distance-transform map (:class:`~sensors.scanmatch.grid.
DistanceGrid`); the cost of a candidate pose ``T = (x, y, theta)`` is the sum of the map's
distances at the current points moved by ``T`` (eq. 5, Fig. 6), optionally truncated so
that unmatched points (new structure, moving people) cost a constant instead of pulling
the pose. The simplex starts at the odometry estimate, as in the paper.

The cost is evaluated as a mean over the points: the same minimizer as the paper's
``D_sum``, with tolerances that do not depend on the point count.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum, unique

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError
from sensors.scanmatch.grid import DistanceGrid, GridConfig
from sensors.scanmatch.result import MatchResult, judge, prepare_match

Array = NDArray[np.float64]


@unique
class CostKind(str, Enum):
    """How the distances of the moved points are combined."""

    SUM = "sum"  #: the paper's D_sum of distances
    TRUNCATED = "truncated"  #: sum of min(distance, truncation): robust to unmatched points


@dataclass(frozen=True)
class DtSimplexConfig:
    """Distance-transform + simplex matcher.

    Attributes:
        grid: raster of the distance map.
        cost: plain or truncated sum of distances.
        truncation: distance at which the truncated cost saturates (m).
        initial_step: edge of the initial simplex around the start pose
            ``(dx m, dy m, dtheta rad)``.
        xatol: simplex size at convergence (m and rad, per coordinate).
        fatol: cost spread at convergence (m, mean distance).
        max_iterations: Nelder-Mead iterations per run; hitting it means not converged.
        restarts: extra runs from the best vertex with a fresh simplex of half the size,
            guarding against a simplex collapsed early.
        subsample_cell: keep one current point per square of this edge (m); 0 keeps all.
        min_points: fewest current points to attempt a match.
        inlier_distance: a moved point closer than this to an obstacle is an inlier (m).
        min_inlier_fraction: below this share of inliers the result is a poor fit.
    """

    grid: GridConfig = field(default_factory=GridConfig)
    cost: CostKind = CostKind.TRUNCATED
    truncation: float = 0.3
    initial_step: tuple[float, float, float] = (0.1, 0.1, 0.05)
    xatol: float = 1e-4
    fatol: float = 1e-7
    max_iterations: int = 600
    restarts: int = 0
    subsample_cell: float = 0.0
    min_points: int = 20
    inlier_distance: float = 0.1
    min_inlier_fraction: float = 0.3

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "cost", CostKind(self.cost))
        except ValueError:
            raise ConfigError(
                f"unknown cost {self.cost!r} (sum or truncated)", key="dt_simplex.cost"
            ) from None
        for key in ("truncation", "xatol", "fatol", "inlier_distance"):
            if not getattr(self, key) > 0:
                raise ConfigError(f"must be > 0, got {getattr(self, key)}", key=f"dt_simplex.{key}")
        if len(self.initial_step) != 3 or min(self.initial_step) <= 0:
            raise ConfigError(
                f"must be three positive steps, got {self.initial_step}",
                key="dt_simplex.initial_step",
            )
        if self.max_iterations < 1 or self.restarts < 0 or self.min_points < 3:
            raise ConfigError(
                "max_iterations >= 1, restarts >= 0 and min_points >= 3 required",
                key="dt_simplex.max_iterations",
            )


class DtSimplexMatcher:
    """Registers point sets by minimizing the distance-transform cost with Nelder-Mead.

    Args:
        config: matcher parameters.
    """

    def __init__(self, config: DtSimplexConfig | None = None):
        self.config = config or DtSimplexConfig()

    def prepare(self, reference: Array) -> DistanceGrid:
        """The distance map of reference points ``(m, 2)`` (section 2.1)."""
        return DistanceGrid(reference, self.config.grid)

    def cost(self, grid: DistanceGrid, current: Array, pose: Array) -> float:
        """Mean (truncated) distance of ``current`` ``(k, 2)`` moved by ``pose`` ``(3,)``."""
        return float(self._cost_fn(grid, np.asarray(current, dtype=float))(pose))

    def _cost_fn(self, grid: DistanceGrid, current: Array) -> Callable[[Array], float]:
        """The cost of section 2.3 as a closure over the prepared grid (hot path: the
        current points are pre-scaled to cells so one evaluation is a 2 x 2 product, a
        bilinear gather and a mean)."""
        h = grid.cell_size
        p = np.ascontiguousarray(current.T / h)  # (2, k) in cell units
        offset = (-grid.origin / h)[:, None]
        trunc = self.config.truncation if self.config.cost is CostKind.TRUNCATED else None
        rot = np.empty((2, 2))
        inv_k = 1.0 / max(1, int(p.shape[1]))
        lookup = grid.lookup_cells
        # the border of the grid is at least `margin` from every obstacle, so a cost
        # truncated below it needs no extrapolation outside the grid
        extrapolate = trunc is None or trunc > self.config.grid.margin - 2 * h

        def f(T: Array) -> float:
            c, s = math.cos(T[2]), math.sin(T[2])
            rot[0, 0] = c
            rot[0, 1] = -s
            rot[1, 0] = s
            rot[1, 1] = c
            q = rot @ p
            q += offset
            q[0] += T[0] / h
            q[1] += T[1] / h
            d = lookup(q, extrapolate)
            if trunc is not None:
                np.minimum(d, trunc, out=d)
            return float(d.sum()) * inv_k

        return f

    def distances(self, grid: DistanceGrid, current: Array, pose: Array) -> Array:
        """Distance-map values ``(k,)`` (m) at ``current`` ``(k, 2)`` moved by ``pose``."""
        return grid.lookup(geo.transform_point(np.asarray(pose, dtype=float), current))

    def match(self, reference: Array | DistanceGrid, current: Array, initial: Array) -> MatchResult:
        """Find ``T`` with ``T (+) current`` on the reference (eq. 5), starting at ``initial``.

        Args:
            reference: reference points ``(m, 2)`` or their prepared :class:`DistanceGrid`.
            current: current points ``(k, 2)`` in their own frame (m).
            initial: start pose ``(3,)`` (the odometry estimate).

        Returns:
            The :class:`MatchResult`; its pose is ``initial`` unless the status is OK.
        """
        cfg = self.config
        cur, x0, refused = prepare_match(current, initial, cfg.subsample_cell, cfg.min_points)
        if refused is not None:
            return refused
        grid = reference if isinstance(reference, DistanceGrid) else self.prepare(reference)
        f = self._cost_fn(grid, cur)
        step = np.asarray(cfg.initial_step, dtype=float)
        best, fbest = x0, f(x0)
        iterations = evaluations = 0
        converged = True
        for run in range(cfg.restarts + 1):
            simplex = np.vstack([best, best + np.diag(step * 0.5**run)])
            res = minimize(
                f,
                best,
                method="Nelder-Mead",
                options={
                    "initial_simplex": simplex,
                    "xatol": cfg.xatol,
                    "fatol": cfg.fatol,
                    "maxiter": cfg.max_iterations,
                    "maxfev": 4 * cfg.max_iterations,
                },
            )
            iterations += int(res.nit)
            evaluations += int(res.nfev)
            converged = bool(res.success)
            if res.fun <= fbest:
                best, fbest = np.asarray(res.x, dtype=float), float(res.fun)
            if not converged:
                break
        pose = best.copy()
        pose[2] = float(geo.wrap_angle(pose[2]))
        d = self.distances(grid, cur, pose)
        n_in = int(np.count_nonzero(d < cfg.inlier_distance))
        return judge(
            pose,
            x0,
            converged,
            f"Nelder-Mead stopped after {iterations} iterations: {res.message}",
            len(cur),
            n_in,
            cfg.inlier_distance,
            cfg.min_inlier_fraction,
            fbest,
            iterations,
            evaluations,
        )
