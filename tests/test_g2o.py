"""g2o graph files: round trip, GTSAM's own reader as the reference on the shared pose
graphs, residuals against GTSAM factors, bad files."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.errors import CovarianceError, DataFormatError
from cmlkernel.g2o import (
    EdgeSE2,
    EdgeSE2XY,
    G2oGraph,
    PriorSE2,
    format_g2o,
    read_g2o,
    to_gtsam,
    write_g2o,
)

SHARED = {"intel": "intel.g2o", "m3500": "freiburg_course_input_M3500_g2o.g2o"}


def _info(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


def random_graph(seed: int = 0, n_poses: int = 12, n_points: int = 5) -> G2oGraph:
    rng = np.random.default_rng(seed)
    g = G2oGraph()
    pose = np.zeros(3)
    for i in range(n_poses):
        g.poses[i] = pose.copy()
        pose = geo.compose(pose, np.array([1.0, 0.0, 0.3]) + rng.normal(0, 0.05, 3))
    for k in range(n_points):
        g.points[n_poses + k] = rng.uniform(-5, 5, 2)
    for i in range(n_poses - 1):
        z = geo.relative(g.poses[i], g.poses[i + 1]) + rng.normal(0, 0.01, 3)
        g.edges.append(EdgeSE2(i, i + 1, z, _info(rng, 3)))
    g.edges.append(EdgeSE2(n_poses - 1, 0, geo.relative(g.poses[n_poses - 1], g.poses[0]),
                           _info(rng, 3)))
    for i in range(n_poses):
        j = n_poses + int(rng.integers(n_points))
        z = geo.inverse_transform_point(g.poses[i], g.points[j]) + rng.normal(0, 0.02, 2)
        g.landmark_edges.append(EdgeSE2XY(i, j, z, _info(rng, 2)))
    g.priors.append(PriorSE2(0, np.array([0.01, -0.02, 0.03]), _info(rng, 3)))
    g.fixed.add(3)
    return g


def assert_same_graph(a: G2oGraph, b: G2oGraph) -> None:
    assert a.poses.keys() == b.poses.keys() and a.points.keys() == b.points.keys()
    for k in a.poses:
        np.testing.assert_array_equal(a.poses[k], b.poses[k])
    for k in a.points:
        np.testing.assert_array_equal(a.points[k], b.points[k])
    assert len(a.edges) == len(b.edges) and len(a.landmark_edges) == len(b.landmark_edges)
    assert len(a.priors) == len(b.priors) and a.fixed == b.fixed
    for ea, eb in zip(a.edges + a.landmark_edges + a.priors,
                      b.edges + b.landmark_edges + b.priors, strict=True):
        assert type(ea) is type(eb)
        assert ea.i == eb.i and getattr(ea, "j", None) == getattr(eb, "j", None)
        np.testing.assert_array_equal(ea.measurement, eb.measurement)
        np.testing.assert_array_equal(ea.information, eb.information)


def test_round_trip_is_exact(tmp_path):
    g = random_graph()
    path = write_g2o(tmp_path / "g.g2o", g, header=["a test graph"])
    back = read_g2o(path)
    assert_same_graph(g, back)
    assert back.skipped == {}
    # writing the read graph again gives the same text
    assert format_g2o(back) == format_g2o(g)


def test_error_matches_gtsam_factors():
    g = random_graph(seed=2)
    fg, values = to_gtsam(g)
    # one factor per edge and prior, plus a prior for each FIX vertex at its own estimate
    assert fg.size() == len(g.edges) + len(g.landmark_edges) + len(g.priors) + len(g.fixed)
    assert fg.error(values) == pytest.approx(g.error(), rel=1e-10)
    # and at perturbed estimates (FIX priors left out: they are not residuals of the file)
    g.fixed.clear()
    rng = np.random.default_rng(5)
    for k in g.poses:
        g.poses[k] = g.poses[k] + rng.normal(0, 0.1, 3)
    for k in g.points:
        g.points[k] = g.points[k] + rng.normal(0, 0.1, 2)
    fg, moved = to_gtsam(g)
    assert fg.error(moved) == pytest.approx(g.error(), rel=1e-10)
    assert g.error() > 1.0


def test_landmark_edge_jacobians_match_finite_differences():
    g = random_graph(seed=3, n_poses=3, n_points=2)
    g.edges.clear()
    g.priors.clear()
    g.fixed.clear()
    fg, values = to_gtsam(g)
    for i in range(fg.size()):
        f = fg.at(i)
        A, _ = f.linearize(values).jacobian()
        keys = list(f.keys())
        eps = 1e-6
        num = []
        for key, dim in zip(keys, (3, 2), strict=False):
            for d in range(dim):
                cols = []
                for sgn in (1, -1):
                    delta = gtsam.VectorValues()
                    for k2, dim2 in zip(keys, (3, 2), strict=False):
                        v = np.zeros(dim2)
                        if k2 == key:
                            v[d] = sgn * eps
                        delta.insert(k2, v)
                    cols.append(f.whitenedError(values.retract(delta)))
                num.append((cols[0] - cols[1]) / (2 * eps))
        np.testing.assert_allclose(A, np.column_stack(num), atol=1e-6)


def test_bad_files(tmp_path):
    p = tmp_path / "bad.g2o"
    p.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0\n")
    with pytest.raises(DataFormatError, match=r"bad.g2o:2: VERTEX_SE2 needs 4 fields"):
        read_g2o(p)
    p.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 x\n")
    with pytest.raises(DataFormatError, match=r":2: non-numeric"):
        read_g2o(p)
    p.write_text("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 7 1 0 0 1 0 0 1 0 1\n")
    with pytest.raises(DataFormatError, match=r":2: EDGE_SE2 refers to pose vertex 7"):
        read_g2o(p)
    p.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 -1 0 1\n")
    with pytest.raises(CovarianceError, match=r":3: information matrix is not positive"):
        read_g2o(p)
    p.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_XY 0 1 1\n")
    with pytest.raises(DataFormatError, match=r":2: vertex 0 declared twice"):
        read_g2o(p)
    p.write_text("# comment\nVERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE2 0 0 0 0\n\n")
    g = read_g2o(p)
    assert g.skipped == {"VERTEX_SE3:QUAT": 1} and list(g.poses) == [0]


@pytest.mark.realdata
@pytest.mark.parametrize("name", sorted(SHARED))
def test_shared_pose_graphs_match_gtsam_reader(real_data, tmp_path, name):
    path = real_data / "pose_graphs" / SHARED[name]
    if not path.is_file():
        pytest.skip(f"{path} not found")
    g = read_g2o(path)
    ref_graph, ref_values = gtsam.readG2o(str(path), False)
    assert len(g.poses) == ref_values.size()
    assert len(g.edges) == ref_graph.size()
    assert not g.points and not g.landmark_edges and g.skipped == {}
    # same residuals at the file's estimates as GTSAM's own parser gives
    assert g.error() == pytest.approx(ref_graph.error(ref_values), rel=1e-9)
    fg, values = to_gtsam(g)
    assert fg.error(values) == pytest.approx(ref_graph.error(ref_values), rel=1e-9)
    # and the same optimum
    anchor = gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)
    first = min(g.poses)
    fg.add(gtsam.PriorFactorPose2(first, values.atPose2(first), anchor))
    ref_graph.add(gtsam.PriorFactorPose2(first, ref_values.atPose2(first), anchor))
    ours = gtsam.LevenbergMarquardtOptimizer(fg, values).optimize()
    ref = gtsam.LevenbergMarquardtOptimizer(ref_graph, ref_values).optimize()
    assert fg.error(ours) < 0.2 * fg.error(values)
    assert fg.error(ours) == pytest.approx(ref_graph.error(ref), rel=1e-6)
    last = max(g.poses)
    assert ours.atPose2(last).equals(ref.atPose2(last), 1e-6)
    # a written copy reads back as the same graph, and GTSAM's reader agrees with it
    copy = write_g2o(tmp_path / SHARED[name], g)
    assert_same_graph(g, read_g2o(copy))
    g2, v2 = gtsam.readG2o(str(copy), False)
    assert g2.size() == len(g.edges) and g2.error(v2) == pytest.approx(g.error(), rel=1e-12)
