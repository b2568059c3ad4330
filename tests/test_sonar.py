"""Sonar ring model, specular simulator and Hough perceptual grouping."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError, ShapeError
from sensors.extract.hough import HoughConfig, HypothesisKind, hough_group
from sensors.sim.geometry_world import GeometryWorld
from sensors.sim.sonar import VERTEX_LABEL_BASE, SonarSimConfig, SonarSimulator
from sensors.sonar import SonarRingModel, line_constraint, point_constraint


def test_ring_layout_and_reading_validation():
    m = SonarRingModel(count=8, radius=0.2)
    P = m.poses()
    np.testing.assert_allclose(np.hypot(P[:, 0], P[:, 1]), 0.2)
    np.testing.assert_allclose(np.diff(np.unwrap(P[:, 2])), np.pi / 4)
    cw = SonarRingModel(count=8, clockwise=True).poses()
    assert cw[1, 2] == pytest.approx(-np.pi / 4)
    ring = m.reading(1.0, [0.1, 0.5, 10.7, 12.0, np.nan, 3.0, 0.15, 10.69])
    np.testing.assert_array_equal(ring.valid, [False, True, False, False, False, True, True, True])
    with pytest.raises(ShapeError, match="7 readings for 8 transducers"):
        m.reading(1.0, np.ones(7))
    with pytest.raises(ConfigError):
        SonarRingModel(beam_width_deg=0)


def test_return_constraints():
    s = np.array([1.0, 2.0, 0.3])
    th, rho = line_constraint(s, 2.5, np.deg2rad(30))
    # every candidate line lies at distance 2.5 from the sensor
    np.testing.assert_allclose(rho - s[0] * np.cos(th) - s[1] * np.sin(th), 2.5)
    pts = point_constraint(s, 2.5, np.deg2rad(30))
    np.testing.assert_allclose(np.hypot(*(pts - s[:2]).T), 2.5)
    b = geo.wrap_angle(np.arctan2(*(pts - s[:2]).T[::-1]) - s[2])
    assert np.all(np.abs(b) <= np.deg2rad(15) + 1e-12)


def _one_transducer(beam=30.0):
    return SonarRingModel(count=1, radius=0.0, beam_width_deg=beam)


def test_oblique_wall_is_silent_and_corner_answers():
    sim = SonarSimulator(_one_transducer(), SonarSimConfig(incidence_tol_deg=5.0))
    wall = GeometryWorld.from_mapping(walls=[[[3.0, -5.0], [3.0, 5.0]]])
    # normal incidence: the wall answers at its distance
    r, lab = sim.echo(wall, [0.0, 0.0, 0.0])
    assert r == pytest.approx(3.0) and lab == 0
    # within the beam (15 deg) plus tolerance: still an echo, along the edge ray
    r, lab = sim.echo(wall, [0.0, 0.0, np.deg2rad(19.0)])
    assert lab == 0 and r == pytest.approx(3.0 / np.cos(np.deg2rad(4.0)))
    # seen obliquely beyond the tolerance: silent
    r, lab = sim.echo(wall, [0.0, 0.0, np.deg2rad(21.0)])
    assert lab is None and np.isinf(r)
    # a corner in the beam answers as a point even though both walls are oblique
    corner = GeometryWorld.from_mapping(
        walls=[[[3.0, 3.0], [3.0, -3.0]], [[3.0, 3.0], [-3.0, 3.0]]])
    r, lab = sim.echo(corner, [0.0, 0.0, np.pi / 4])
    assert lab is not None and lab >= VERTEX_LABEL_BASE
    assert r == pytest.approx(np.hypot(3.0, 3.0))
    # occluded corner: a wall in between takes the echo
    corner.add_wall("screen", [1.0, 0.0], [0.0, 1.0])
    r, lab = sim.echo(corner, [0.0, 0.0, np.pi / 4])
    assert r == pytest.approx(np.sqrt(0.5)) and lab is not None and lab < VERTEX_LABEL_BASE


def test_range_noise_statistics_match_the_model():
    model = SonarRingModel(count=1, radius=0.0, sigma_range_frac=0.01)
    sim = SonarSimulator(model)
    wall = GeometryWorld.from_mapping(walls=[[[4.0, -5.0], [4.0, 5.0]]])
    rng = np.random.default_rng(0)
    r = np.array([sim.fire(wall, [0, 0, 0], 0.0, rng).ranges[0] for _ in range(3000)])
    assert np.mean(r) == pytest.approx(4.0, abs=3 * 0.04 / np.sqrt(3000) + 1e-4)
    assert np.std(r) == pytest.approx(0.04, rel=0.06)


def test_multipath_rate():
    sim = SonarSimulator(_one_transducer(), SonarSimConfig(multipath_rate=0.3))
    empty = GeometryWorld()
    rng = np.random.default_rng(1)
    rings = [sim.fire(empty, [0, 0, 0], 0.0, rng) for _ in range(2000)]
    frac = np.mean([r.valid[0] for r in rings])
    assert frac == pytest.approx(0.3, abs=0.04)
    assert all(r.labels[0] is None for r in rings)


def _fig10_batch(seed=1):
    """Two walls meeting in a corner, a free wall end, and a box: returns of a 24-sonar ring
    from 20 positions along a 3 m path (like the paper's Fig. 10)."""
    world = GeometryWorld.from_mapping(walls=[[[-1, 3], [6, 3]], [[6, 3], [6, -3]]])
    model = SonarRingModel()
    sim = SonarSimulator(model)
    rng = np.random.default_rng(seed)
    P, R, L, pos = [], [], [], []
    for k in range(20):
        pose = np.array([0.15 * k, 0.0, 0.0])
        ring = sim.fire(world, pose, 0.0, rng)
        sp = geo.compose(pose, ring.sensors)
        for i in np.flatnonzero(ring.valid):
            P.append(sp[i]), R.append(ring.ranges[i]), L.append(ring.labels[i]), pos.append(k)
    return model, np.array(P), np.array(R), L, np.array(pos)


def test_hough_finds_two_walls_and_two_corners_with_their_votes():
    model, P, R, L, pos = _fig10_batch()
    hyps = hough_group(P, R, model.beam_width, pos, HoughConfig(), sigma=model.sigma(R))
    truth = Counter(L)
    lines = [h for h in hyps if h.kind is HypothesisKind.LINE]
    points = [h for h in hyps if h.kind is HypothesisKind.POINT]
    assert len(lines) == 2
    by_label = {}
    for h in hyps:
        labs = Counter(L[i] for i in h.members)
        lab, n = labs.most_common(1)[0]
        assert n == h.votes, "a hypothesis mixes returns of different origins"
        by_label[lab] = h
    # each wall: one line hypothesis holding every return of that wall, at the true line
    for lab, (rho, theta) in {0: (3.0, np.pi / 2), 1: (6.0, 0.0)}.items():
        h = by_label[lab]
        assert h.kind is HypothesisKind.LINE and h.votes == truth[lab]
        assert h.params[0] == pytest.approx(rho, abs=0.05)
        assert abs(geo.wrap_angle(h.params[1] - theta)) < np.deg2rad(2)
    # the corner (6, 3) and the free end (-1, 3) of the walls: point hypotheses
    corner_labels = [lab for lab in truth if lab is not None and lab >= VERTEX_LABEL_BASE]
    found = [by_label[lab] for lab in corner_labels if lab in by_label and truth[lab] >= 8]
    assert len(found) >= 2 and len(points) >= 2
    for h in found:
        assert h.kind is HypothesisKind.POINT
        d = np.min([np.hypot(*(h.params - c)) for c in ([6, 3], [-1, 3], [6, -3])])
        assert d < 0.1


def test_hough_empty_and_threshold():
    assert hough_group(np.zeros((0, 3)), np.zeros(0), 0.5) == []
    model, P, R, L, pos = _fig10_batch()
    strict = hough_group(P, R, model.beam_width, pos, HoughConfig(line_votes=1000,
                                                                   point_votes=1000))
    assert strict == []
