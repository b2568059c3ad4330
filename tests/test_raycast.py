"""Ray casting against shapely, the simulated laser and quasi-static world changes."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import LineString, Point, Polygon

from cmlkernel.errors import ConfigError, ShapeError, UnknownEntityError
from sensors.laser import CustomScannerConfig, custom_scanner, urg04lx
from sensors.sim.geometry_world import ChangeSchedule, GeometryWorld, ObjectKind
from sensors.sim.raycast import LaserSimConfig, LaserSimulator, cast_rays


def shapely_first_hit(origin, angle, geoms, max_range):
    """Independent reference: intersect a long LineString ray with every geometry."""
    ray = LineString([origin, (origin[0] + max_range * np.cos(angle),
                               origin[1] + max_range * np.sin(angle))])
    best = np.inf
    o = Point(origin)
    for g in geoms:
        inter = ray.intersection(g.boundary if g.geom_type in ("Polygon",) else g)
        if inter.is_empty:
            continue
        best = min(best, o.distance(inter))
    return best


def test_cast_rays_matches_shapely():
    rng = np.random.default_rng(7)
    for trial in range(5):
        segs = rng.uniform(-8, 8, (30, 2, 2))
        circles = np.column_stack([rng.uniform(-8, 8, (6, 2)), rng.uniform(0.1, 0.8, 6)])
        origin = rng.uniform(-1, 1, 2)
        # keep the origin outside the circles
        circles = circles[np.hypot(*(circles[:, :2] - origin).T) > circles[:, 2] + 0.05]
        angles = np.sort(rng.uniform(-np.pi, np.pi, 120))
        max_range = 9.0
        hits = cast_rays(origin, angles, segs, circles, max_range)
        geoms = [LineString(s) for s in segs] + [Point(c[:2]).buffer(c[2], 256).exterior
                                                 for c in circles]
        for k, a in enumerate(angles):
            ref = shapely_first_hit(origin, a, geoms, max_range)
            if np.isinf(ref):
                assert np.isinf(hits.ranges[k]) and hits.index[k] == -1
            else:
                # the buffered circle is a polygon: allow its chord error
                assert hits.ranges[k] == pytest.approx(ref, abs=2e-4), (trial, k)
                assert hits.index[k] >= 0


def test_cast_rays_index_and_unsorted_angles():
    segs = np.array([[[2.0, -1.0], [2.0, 1.0]], [[4.0, -5.0], [4.0, 5.0]]])
    circles = np.array([[0.0, 3.0, 0.5]])
    angles = np.array([np.pi / 2, 0.0, np.pi, np.arctan2(3, 4), -0.01])
    h = cast_rays((0.0, 0.0), angles, segs, circles)
    np.testing.assert_allclose(h.ranges[[0, 1]], [2.5, 2.0])
    assert h.index.tolist() == [2, 0, -1, 1, 0]
    assert np.isinf(h.ranges[2])
    np.testing.assert_allclose(h.ranges[3], 5.0)
    # behind the ray origin nothing is hit; out of range nothing is hit
    h2 = cast_rays((5.0, 0.0), np.array([0.0]), segs)
    assert h2.index[0] == -1
    h3 = cast_rays((0.0, 0.0), np.array([0.0]), segs[1:], max_range=3.9)
    assert h3.index[0] == -1 and np.isinf(h3.ranges[0])


def test_rays_across_the_angle_wrap():
    # a wall behind the sensor spans the +-pi cut
    segs = np.array([[[-3.0, 2.0], [-3.0, -2.0]]])
    angles = np.linspace(np.pi - 0.5, np.pi + 0.5, 21)
    h = cast_rays((0.0, 0.0), angles, segs)
    np.testing.assert_allclose(h.ranges, 3.0 / np.abs(np.cos(angles)))


def _office(n_boxes=10, seed=0):
    rng = np.random.default_rng(seed)
    w = GeometryWorld(label_base=100)
    w.add_polygon("room", [(0, 0), (20, 0), (20, 10), (0, 10)])
    for i in range(n_boxes):
        cx, cy = rng.uniform(3, 17), rng.uniform(3, 7)
        w.add(f"box{i}", Polygon([(cx - .3, cy - .3), (cx + .3, cy - .3), (cx + .3, cy + .3),
                                  (cx - .3, cy + .3)]))
    return w


def test_world_objects_by_id():
    w = GeometryWorld(label_base=100)
    w.add_wall("w", (0, 0), (5, 0))
    w.add_polygon("box", [(1, 1), (2, 1), (2, 2), (1, 2)])
    w.add_pillar("p", 3.0, 3.0, 0.2)
    w.add("shape", Polygon([(5, 5), (6, 5), (6, 6)], holes=[[(5.5, 5.2), (5.8, 5.2),
                                                              (5.8, 5.4)]]))
    w.add("poly", LineString([(7, 0), (8, 0), (8, 1)]))
    assert w["box"].kind is ObjectKind.POLYGON and w["poly"].kind is ObjectKind.WALL
    assert w.segments.shape == (1 + 4 + 6 + 2, 2, 2)
    assert w.circles.shape == (1, 3)
    labels = np.concatenate([w.segment_labels, w.circle_labels])
    assert len(set(labels.tolist())) == labels.size and labels.min() == 100
    box_labels = w["box"].labels.copy()
    w.move("box", (1.0, -0.5))
    np.testing.assert_allclose(w["box"].segments[0, 0], (2.0, 0.5))
    np.testing.assert_array_equal(w["box"].labels, box_labels)  # labels survive moves
    w.move("p", (0.5, 0.0))
    np.testing.assert_allclose(w.circles[0], (3.5, 3.0, 0.2))
    w.remove("shape")
    assert "shape" not in w and w.segments.shape[0] == 1 + 4 + 2
    with pytest.raises(UnknownEntityError):
        w.remove("shape")
    with pytest.raises(ConfigError):
        w.add_wall("w", (0, 0), (1, 1))
    with pytest.raises(ShapeError):
        w.add("bad", (0, 0, -1.0))


def test_changes_are_seen_by_the_simulator():
    model = custom_scanner(CustomScannerConfig(fov_deg=10, resolution_deg=1, max_range=20))
    sim = LaserSimulator(model, LaserSimConfig(noise_scale=0.0))
    world = GeometryWorld.from_mapping(
        walls=[[[10, -5], [10, 5]]],
        polygons=[{"id": "box1", "points": [[4, -1], [5, -1], [5, 1], [4, 1]]}])
    sched = ChangeSchedule.from_mapping([
        {"step": 5, "id": "box1", "action": "move", "by": [2.0, 0.0]},
        {"step": 9, "id": "box1", "action": "remove"},
        {"step": 12, "action": "add", "polygon": {"id": "chair5",
                                                  "points": [[2, -1], [3, -1], [3, 1]]}},
    ])
    rng = np.random.default_rng(0)
    pose = np.zeros(3)
    centre = model.n_beams // 2
    seen = {}
    for step in range(15):
        sched.advance(world, step)
        seen[step] = sim.simulate(world, pose, step * 0.1, rng).scan.ranges[centre]
    assert seen[0] == pytest.approx(4.0) and seen[4] == pytest.approx(4.0)
    assert seen[5] == pytest.approx(6.0) and seen[8] == pytest.approx(6.0)
    assert seen[9] == pytest.approx(10.0) and seen[11] == pytest.approx(10.0)
    assert seen[12] == pytest.approx(2.5)  # the edge (2, -1)-(3, 1) crosses y = 0 at 2.5
    with pytest.raises(ConfigError) as ei:
        ChangeSchedule.from_mapping([{"step": 1, "id": "x", "action": "teleport"}])
    assert ei.value.key == "changes[0].action"
    with pytest.raises(ConfigError) as ei:
        ChangeSchedule.from_mapping([{"step": 1, "id": "x", "action": "move"}])
    assert ei.value.key == "changes[0].by"


def test_noise_dropouts_and_labels():
    world = _office()
    model = urg04lx()
    rng = np.random.default_rng(1)
    pose = np.array([10.0, 5.0, 0.3])
    exact = LaserSimulator(model, LaserSimConfig(noise_scale=0.0)).simulate(world, pose, 0.0, rng)
    noisy_sim = LaserSimulator(model)
    errs = []
    for _ in range(40):
        s = noisy_sim.simulate(world, pose, 0.0, rng)
        v = s.scan.valid & np.isfinite(exact.true_ranges)
        errs.append((s.scan.ranges[v] - exact.true_ranges[v]) / model.noise.std(
            exact.true_ranges[v]))
    z = np.concatenate(errs)
    assert abs(z.mean()) < 0.05 and z.std() == pytest.approx(1.0, abs=0.05)
    # beyond 5.6 m the URG returns nothing
    far = ~np.isfinite(exact.true_ranges)
    assert exact.scan.valid is not None
    assert far.any() and not exact.scan.valid[far].any()
    # labels name the edges hit: those of the room or a box
    hit = exact.labels[exact.labels >= 0]
    assert set(hit.tolist()) <= set(world.segment_labels.tolist())
    dropped = LaserSimulator(model, LaserSimConfig(dropout=0.3)).simulate(world, pose, 0.0, rng)
    frac = 1 - dropped.scan.n_valid / exact.scan.n_valid
    assert 0.2 < frac < 0.4


def test_points_lie_on_the_walls():
    world = _office(seed=3)
    model = urg04lx(sensor=(0.2, 0.0, 0.1))
    sim = LaserSimulator(model, LaserSimConfig(noise_scale=0.0))
    pose = np.array([6.0, 4.0, -0.7])
    s = sim.simulate(world, pose, 0.0, np.random.default_rng(0))
    pts = s.scan.points("world", pose)
    segs = world.labelled_segments()
    labs = s.labels[s.scan.valid]
    for p, lab in zip(pts, labs, strict=True):
        assert LineString(segs[int(lab)]).distance(Point(p)) < 1e-9
