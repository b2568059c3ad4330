"""Planar g2o graph files: read, write, and build the GTSAM factor graph they describe.

The g2o text format (Kuemmerle et al., "g2o: A General Framework for Graph Optimization",
ICRA 2011; ``types_slam2d``) holds one element per line:

* ``VERTEX_SE2 id x y theta`` -- a pose (m, m, rad) in the world frame;
* ``VERTEX_XY id x y`` -- a point landmark (m) in the world frame;
* ``EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33`` -- the pose of ``j`` seen from
  ``i`` with the upper triangle of its information matrix, row by row;
* ``EDGE_SE2_XY i j x y I11 I12 I22`` -- the point ``j`` in the frame of pose ``i``;
* ``EDGE_PRIOR_SE2 i x y theta I11 .. I33`` -- a prior on pose ``i``;
* ``FIX i`` -- vertex ``i`` is held fixed.

An edge's information is in the error coordinates of g2o's ``SE2`` edges, ``(-) z (+) h``
as ``(x, y, theta)``; to first order these are GTSAM's local coordinates of
``BetweenFactorPose2`` and ``PriorFactorPose2``, so the same matrix serves both tools.
Other tags are counted in :attr:`G2oGraph.skipped` and otherwise ignored; a malformed line
of a known tag raises :class:`~cmlkernel.errors.DataFormatError` naming the file and line.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmlkernel.errors import CovarianceError, DataFormatError

Array = NDArray[np.float64]

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())


@dataclass
class EdgeSE2:
    """A relative-pose edge: ``measurement`` ``(3,)`` is pose ``j`` in the frame of pose
    ``i`` (m, m, rad); ``information`` ``(3, 3)`` its information matrix."""

    i: int
    j: int
    measurement: Array
    information: Array


@dataclass
class EdgeSE2XY:
    """A pose-to-point edge: ``measurement`` ``(2,)`` is point ``j`` in the frame of pose
    ``i`` (m); ``information`` ``(2, 2)``."""

    i: int
    j: int
    measurement: Array
    information: Array


@dataclass
class PriorSE2:
    """A pose prior: ``measurement`` ``(3,)`` world pose, ``information`` ``(3, 3)``."""

    i: int
    measurement: Array
    information: Array


@dataclass
class G2oGraph:
    """A planar pose/landmark graph as held in a g2o file.

    Attributes:
        poses: vertex id -> pose ``(3,)`` (x m, y m, theta rad).
        points: vertex id -> point ``(2,)`` (m).
        edges: relative-pose edges.
        landmark_edges: pose-to-point edges.
        priors: pose priors.
        fixed: ids of fixed vertices.
        skipped: tag -> number of lines of tags this module does not read.
    """

    poses: dict[int, Array] = field(default_factory=dict)
    points: dict[int, Array] = field(default_factory=dict)
    edges: list[EdgeSE2] = field(default_factory=list)
    landmark_edges: list[EdgeSE2XY] = field(default_factory=list)
    priors: list[PriorSE2] = field(default_factory=list)
    fixed: set[int] = field(default_factory=set)
    skipped: dict[str, int] = field(default_factory=dict)

    def error(self) -> float:
        """Half the sum of squared Mahalanobis residuals at the vertex estimates, with the
        same residual definitions as GTSAM (``graph.error(values)``), for checks."""
        from cmlkernel import geometry as geo

        total = 0.0
        if self.edges:
            a = np.stack([self.poses[e.i] for e in self.edges])
            b = np.stack([self.poses[e.j] for e in self.edges])
            z = np.stack([e.measurement for e in self.edges])
            info = np.stack([e.information for e in self.edges])
            r = _pose_log(geo.relative(z, geo.relative(a, b)))
            total += 0.5 * float(np.einsum("ni,nij,nj->", r, info, r))
        if self.priors:
            x = np.stack([self.poses[p.i] for p in self.priors])
            z = np.stack([p.measurement for p in self.priors])
            info = np.stack([p.information for p in self.priors])
            r = _pose_log(geo.relative(z, x))
            total += 0.5 * float(np.einsum("ni,nij,nj->", r, info, r))
        if self.landmark_edges:
            pose = np.stack([self.poses[e.i] for e in self.landmark_edges])
            pt = np.stack([self.points[e.j] for e in self.landmark_edges])
            z = np.stack([e.measurement for e in self.landmark_edges])
            info = np.stack([e.information for e in self.landmark_edges])
            r = geo.inverse_transform_point(pose, pt) - z
            total += 0.5 * float(np.einsum("ni,nij,nj->", r, info, r))
        return total


def _pose_log(d: Array) -> Array:
    """SE(2) logarithm ``(..., 3)`` of poses ``(..., 3)``: the tangent vector ``(v, omega)``
    whose exponential is the pose (GTSAM's ``Pose2.Logmap``)."""
    w = d[..., 2]
    half = 0.5 * w
    small = np.abs(w) < 1e-10
    # V^-1 = (w/2) [[cot(w/2), 1], [-1, cot(w/2)]]
    ws = np.where(small, 1.0, half)
    cot = np.where(small, 0.0, np.cos(ws) / np.sin(ws))
    a = np.where(small, 1.0, half * cot)
    x, y = d[..., 0], d[..., 1]
    vx = a * x + half * y
    vy = -half * x + a * y
    return np.stack([vx, vy, w], -1)


# ---- reading -------------------------------------------------------------------------------
def _upper_to_matrix(vals: list[float], n: int) -> Array:
    M = np.zeros((n, n))
    k = 0
    for r in range(n):
        for c in range(r, n):
            M[r, c] = M[c, r] = vals[k]
            k += 1
    return M


def _check_information(M: Array, path: str, line: int) -> None:
    try:
        np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        raise CovarianceError(f"{path}:{line}: information matrix is not positive "
                              f"definite: {M.tolist()}") from None


_ARITY = {"VERTEX_SE2": 4, "VERTEX_XY": 3, "EDGE_SE2": 11, "EDGE_SE2_XY": 7,
          "EDGE_PRIOR_SE2": 10, "FIX": 1}


def read_g2o(path: str | Path) -> G2oGraph:
    """Read a planar g2o file.

    Args:
        path: the ``.g2o`` text file.

    Returns:
        The :class:`G2oGraph`. Vertex ids are the file's; edges must refer to vertices
        declared somewhere in the file.

    Raises:
        DataFormatError: a line of a known tag has the wrong number of fields or a
            non-numeric field, a vertex id repeats, or an edge names an unknown vertex.
        CovarianceError: an information matrix is not positive definite.
    """
    path = Path(path)
    name = str(path)
    g = G2oGraph()
    refs: list[tuple[int, str, int, str]] = []  # (line, tag, id, expected kind)
    with path.open() as f:
        for no, raw in enumerate(f, 1):
            tok = raw.split()
            if not tok or tok[0].startswith("#"):
                continue
            tag = tok[0]
            n = _ARITY.get(tag)
            if n is None:
                g.skipped[tag] = g.skipped.get(tag, 0) + 1
                continue
            if tag == "FIX":
                if len(tok) < 2:
                    raise DataFormatError("FIX needs at least one vertex id", name, no)
                try:
                    g.fixed.update(int(t) for t in tok[1:])
                except ValueError:
                    raise DataFormatError(f"bad vertex id in {raw.strip()!r}", name, no) from None
                continue
            if len(tok) - 1 != n:
                raise DataFormatError(f"{tag} needs {n} fields, got {len(tok) - 1}", name, no)
            try:
                ids = [int(t) for t in tok[1:3]] if tag.startswith("EDGE_SE2") else [int(tok[1])]
                vals = [float(t) for t in tok[1 + len(ids):]]
            except ValueError:
                raise DataFormatError(f"non-numeric field in {tag} line", name, no) from None
            if not np.all(np.isfinite(vals)):
                raise DataFormatError(f"non-finite value in {tag} line", name, no)
            if tag == "VERTEX_SE2":
                if ids[0] in g.poses or ids[0] in g.points:
                    raise DataFormatError(f"vertex {ids[0]} declared twice", name, no)
                g.poses[ids[0]] = np.array(vals)
            elif tag == "VERTEX_XY":
                if ids[0] in g.poses or ids[0] in g.points:
                    raise DataFormatError(f"vertex {ids[0]} declared twice", name, no)
                g.points[ids[0]] = np.array(vals)
            elif tag == "EDGE_SE2":
                info = _upper_to_matrix(vals[3:], 3)
                _check_information(info, name, no)
                g.edges.append(EdgeSE2(ids[0], ids[1], np.array(vals[:3]), info))
                refs += [(no, tag, ids[0], "pose"), (no, tag, ids[1], "pose")]
            elif tag == "EDGE_SE2_XY":
                info = _upper_to_matrix(vals[2:], 2)
                _check_information(info, name, no)
                g.landmark_edges.append(EdgeSE2XY(ids[0], ids[1], np.array(vals[:2]), info))
                refs += [(no, tag, ids[0], "pose"), (no, tag, ids[1], "point")]
            else:  # EDGE_PRIOR_SE2
                info = _upper_to_matrix(vals[3:], 3)
                _check_information(info, name, no)
                g.priors.append(PriorSE2(ids[0], np.array(vals[:3]), info))
                refs.append((no, tag, ids[0], "pose"))
    for no, tag, vid, kind in refs:
        table = g.poses if kind == "pose" else g.points
        if vid not in table:
            raise DataFormatError(f"{tag} refers to {kind} vertex {vid}, which the file "
                                  "does not declare", name, no)
    if g.skipped:
        log.warning("%s: skipped lines with unsupported tags %s", name, g.skipped)
    return g


# ---- writing -------------------------------------------------------------------------------
def _num(v: float) -> str:
    return repr(float(v))


def _upper(M: Array) -> Iterable[str]:
    n = M.shape[0]
    return (_num(M[r, c]) for r in range(n) for c in range(r, n))


def format_g2o(graph: G2oGraph, header: Iterable[str] = ()) -> str:
    """The g2o text of ``graph`` (vertices first, then edges); ``header`` lines are written
    as ``#`` comments (g2o skips them; GTSAM's ``readG2o`` does not accept them, so leave
    ``header`` empty for files meant for GTSAM). Numbers are written with full round-trip
    precision."""
    lines = [f"# {h}" for h in header]
    for i in sorted(graph.poses):
        p = graph.poses[i]
        lines.append(f"VERTEX_SE2 {i} {_num(p[0])} {_num(p[1])} {_num(p[2])}")
    for i in sorted(graph.points):
        p = graph.points[i]
        lines.append(f"VERTEX_XY {i} {_num(p[0])} {_num(p[1])}")
    for i in sorted(graph.fixed):
        lines.append(f"FIX {i}")
    for pr in graph.priors:
        lines.append(" ".join(["EDGE_PRIOR_SE2", str(pr.i), *map(_num, pr.measurement),
                               *_upper(pr.information)]))
    for e in graph.edges:
        lines.append(" ".join(["EDGE_SE2", str(e.i), str(e.j), *map(_num, e.measurement),
                               *_upper(e.information)]))
    for el in graph.landmark_edges:
        lines.append(" ".join(["EDGE_SE2_XY", str(el.i), str(el.j), *map(_num, el.measurement),
                               *_upper(el.information)]))
    return "\n".join(lines) + "\n"


def write_g2o(path: str | Path, graph: G2oGraph, header: Iterable[str] = ()) -> Path:
    """Write ``graph`` to ``path`` (atomically; see :func:`format_g2o`)."""
    from cmlkernel.outputs import atomic_write

    return atomic_write(path, format_g2o(graph, header))


# ---- GTSAM ---------------------------------------------------------------------------------
def to_gtsam(graph: G2oGraph, fix_sigma: float = 1e-6) -> tuple[Any, Any]:
    """The GTSAM problem of ``graph``: a ``NonlinearFactorGraph`` and initial ``Values``.

    Vertex ids are GTSAM keys. Pose edges become ``BetweenFactorPose2``, priors
    ``PriorFactorPose2``, pose-to-point edges ``CustomFactor``s on the point in the pose
    frame (g2o's ``EdgeSE2PointXY``), each with a Gaussian noise of the edge's information.
    Fixed vertices get a prior with standard deviation ``fix_sigma`` (m and rad).

    Args:
        graph: the graph.
        fix_sigma: prior std of ``FIX`` vertices.

    Returns:
        ``(factor_graph, initial_values)``.
    """
    import gtsam

    from cmlkernel import geometry as geo

    fg = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for i, p in graph.poses.items():
        values.insert(i, gtsam.Pose2(*p))
    for i, p in graph.points.items():
        values.insert(i, np.asarray(p, dtype=float))
    for e in graph.edges:
        fg.add(gtsam.BetweenFactorPose2(e.i, e.j, gtsam.Pose2(*e.measurement),
                                        gtsam.noiseModel.Gaussian.Information(e.information)))
    for pr in graph.priors:
        fg.add(gtsam.PriorFactorPose2(pr.i, gtsam.Pose2(*pr.measurement),
                                      gtsam.noiseModel.Gaussian.Information(pr.information)))
    fix_noise = gtsam.noiseModel.Isotropic.Sigma(3, fix_sigma)
    for i in sorted(graph.fixed):
        if i in graph.poses:
            fg.add(gtsam.PriorFactorPose2(i, gtsam.Pose2(*graph.poses[i]), fix_noise))
    for el in graph.landmark_edges:
        z = np.asarray(el.measurement, dtype=float)

        def error(this: Any, v: Any, jac: Any, z: Array = z) -> Array:
            keys = this.keys()
            pose = v.atPose2(keys[0])
            x = np.array([pose.x(), pose.y(), pose.theta()])
            local, J_pose, J_pt = geo.inverse_transform_point(x, v.atVector(keys[1]),
                                                              jacobians=True)
            if jac is not None:
                jac[0] = J_pose @ _tangent_to_world(x[2])
                jac[1] = J_pt
            return local - z

        fg.add(gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Information(el.information),
                                  [el.i, el.j], error))
    return fg, values


def _tangent_to_world(theta: float) -> Array:
    """``d (x (+) delta) / d delta`` at ``delta = 0`` ``(3, 3)``: GTSAM's Pose2 tangent
    (body frame) to world-frame ``(x, y, theta)`` increments."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
