"""World and trajectory families (sensors.sim.generator): what a seed draws, and the schema."""

import numpy as np
import pytest
from scipy.spatial.distance import cdist, pdist

import features  # noqa: F401  - registers the feature types
from cmlkernel.errors import ConfigError
from sensors.sim.generator import _PathGeometry
from sensors.sim.run import simulate
from sensors.sim.scenario import scenario_from_mapping
from sensors.sim.trajectory import first_lap, generate
from sensors.sim.world import World

SENSOR = [{"type": "range_bearing", "max_range": 12.0, "fov_deg": 180, "rate_hz": 5}]
SQUARE = {"rectangle": {"size": [40.0, 40.0], "start": 0.5}, "speed": 2.0, "loops": 2,
          "dt": 0.2}


def _scenario(world=None, trajectory=None, **kw):
    return scenario_from_mapping({"trajectory": trajectory or SQUARE, "world": world or {},
                                  "sensors": SENSOR, **kw}, "test.yaml")


def _build(sc, seed):
    traj = generate(sc.trajectory)
    lap = first_lap(traj, sc.trajectory)
    return World.build(sc.world, np.random.default_rng(seed), path=lap), lap


def _clusters_of(points, link):
    """Connected components of points closer than ``link`` (single linkage)."""
    n = len(points)
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    d = cdist(points, points)
    for i, j in zip(*np.nonzero(np.triu(d < link, 1)), strict=True):
        parent[find(i)] = find(j)
    groups = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return list(groups.values())


@pytest.mark.parametrize("seed", range(8))
def test_clusters_along_the_path_have_the_drawn_shape(seed):
    spec = {"count": 24, "size": [2, 3], "spacing": [0.5, 0.8], "offset": [3.0, 5.0],
            "separation": 2.0}
    world, lap = _build(_scenario({"landmarks": {"clusters": spec}}), seed)
    lm = world.landmarks
    groups = _clusters_of(lm, 1.5)
    assert len(groups) == 24
    assert all(len(g) in (2, 3) for g in groups)
    for g in groups:
        d = pdist(lm[g])
        # a pair or an equilateral triple: every mate at one spacing in [0.5, 0.8]
        assert d.min() >= 0.5 - 1e-9 and d.max() <= 0.8 + 1e-9
        assert d.max() - d.min() < 1e-9
    for a in range(len(groups)):
        for b in range(a + 1, len(groups)):
            assert cdist(lm[groups[a]], lm[groups[b]]).min() >= 2.0 - 1e-9
    dist = _PathGeometry(lap).distance(lm)
    assert dist.min() >= 3.0 - 1e-9
    assert dist.max() <= 5.0 + 0.8 + 0.5  # offset plus the polygon's radius, near corners


def test_a_seed_draws_the_world():
    sc = _scenario({"landmarks": {"clusters": {"count": 10}}})
    a, _ = _build(sc, 1)
    b, _ = _build(sc, 1)
    c, _ = _build(sc, 2)
    np.testing.assert_array_equal(a.landmarks, b.landmarks)
    assert a.landmarks.shape != c.landmarks.shape or not np.allclose(a.landmarks, c.landmarks)


def test_clusters_in_a_region_and_random_at_a_density():
    world = {"landmarks": {"random": {"density": 1 / 40, "region": [0, 0, 200, 100]},
                           "clusters": {"count": 5, "size": [3, 3], "region": [0, 0, 50, 50]}}}
    w, _ = _build(_scenario(world), 3)
    assert w.landmarks.shape == (500 + 15, 2)
    rand, clus = w.landmarks[:500], w.landmarks[500:]
    assert rand[:, 0].min() >= 0 and rand[:, 0].max() <= 200
    assert rand[:, 1].min() >= 0 and rand[:, 1].max() <= 100
    # uniform: each quarter of the region holds about a quarter (binomial 4-sigma)
    q = np.sum((rand[:, 0] < 100) & (rand[:, 1] < 50))
    assert abs(q - 125) < 4 * np.sqrt(500 * 0.25 * 0.75)
    assert clus.min() >= -1 and clus.max() <= 51


def test_rooms_have_doors_and_pillars_clear_of_the_walls():
    spec = {"grid": [3, 2], "size": [8.0, 6.0], "door_width": 1.2, "corridor": 2.0,
            "pillars": {"count": 2, "radius": [0.1, 0.3], "clearance": 1.0}}
    w, _ = _build(_scenario({"rooms": spec}), 5)
    seg = w.walls
    length = np.hypot(*(seg[:, 1] - seg[:, 0]).T)
    # 7 interior walls (4 vertical, 3 horizontal between the rows) plus 3 doors onto the
    # corridor, each split in two around a 1.2 m door: the wall length missing is 10 doors
    full = 3 * (3 * 8.0) + 4 * (2 * 6.0) + (3 * 8.0 + 2 * 2.0)
    assert np.isclose(length.sum(), full - 10 * 1.2)
    assert seg.shape[0] == 3 * 3 + 4 * 2 + 3 + 10
    pillars = np.asarray(w.config.pillars)
    assert pillars.shape == (12, 3)
    assert w.config.rooms is None  # the drawn world lists what was drawn
    for x, y, r in pillars:
        assert 0.1 <= r <= 0.3
        a, b = seg[:, 0], seg[:, 1]
        t = np.clip(np.einsum("ij,ij->i", [x, y] - a, b - a) / np.sum((b - a) ** 2, 1), 0, 1)
        gap = np.hypot(*(a + t[:, None] * (b - a) - [x, y]).T).min()
        assert gap >= r + 1.0 - 1e-9


def test_rectangle_starts_along_its_first_side():
    sc = _scenario(trajectory={"rectangle": {"size": [30.0, 20.0], "start": 0.5},
                               "speed": 1.0, "loops": 1, "dt": 0.5})
    traj = generate(sc.trajectory)
    np.testing.assert_allclose(traj.poses[0], [15.0, 0.0, 0.0])
    xy = traj.poses[:, :2]
    assert xy[:, 0].max() == pytest.approx(30.0, abs=1.5)
    assert xy[:, 1].max() == pytest.approx(20.0, abs=1.5)
    assert np.hypot(*(xy[-1] - xy[0])) < 1.5  # one closed lap
    # a 1 s-class step does not make the heading controller oscillate on the legs
    assert np.abs(np.diff(traj.controls[:, 1])).max() < np.deg2rad(61)


def test_figure_eight_and_lawnmower():
    sc = _scenario(trajectory={"figure_eight": {"radius": 5.0}, "speed": 1.0, "loops": 1,
                               "dt": 0.05})
    traj = generate(sc.trajectory)
    xy = traj.poses[:, :2]
    assert xy[:, 1].max() == pytest.approx(10.0, abs=0.05)
    assert xy[:, 1].min() == pytest.approx(-10.0, abs=0.05)
    assert np.hypot(*xy[-1]) < 0.1
    sc = _scenario(trajectory={"lawnmower": {"region": [0, 0, 60, 40], "spacing": 20.0},
                               "speed": 2.0, "dt": 0.2})
    traj = generate(sc.trajectory)
    y = traj.poses[:, 1]
    for leg in (0.0, 20.0, 40.0):  # every leg is driven
        assert np.sum(np.abs(y - leg) < 1.0) > 100
    assert np.hypot(*(traj.poses[-1, :2] - traj.poses[0, :2])) < 1.5


@pytest.mark.parametrize(("world", "trajectory", "key"), [
    ({"landmarks": {"clusters": {"count": 3, "sizes": [2, 3]}}}, None,
     "world.landmarks.clusters.sizes"),
    ({"landmarks": {"clusters": {"count": 3, "spacing": [0.8, 0.5]}}}, None,
     "world.landmarks.clusters.spacing"),
    ({"landmarks": {"clusters": {"count": 0}}}, None, "world.landmarks.clusters.count"),
    ({"landmarks": {"random": {"density": -1, "region": [0, 0, 1, 1]}}}, None,
     "world.landmarks.random.density"),
    ({"landmarks": {"random": {"count": 3, "density": 1, "region": [0, 0, 1, 1]}}}, None,
     "world.landmarks.random.count"),
    ({"rooms": {"grid": [2, 0]}}, None, "world.rooms.grid"),
    ({"rooms": {"door_width": 9}}, None, "world.rooms.door_width"),
    ({}, {"rectangle": {"size": [30, 20], "start": 1.0}}, "trajectory.rectangle.start"),
    ({}, {"lawnmower": {"region": [0, 0, 10, 10], "spacing": 20}},
     "trajectory.lawnmower.spacing"),
    ({}, {"circle": {"radius": 5}, "figure_eight": {"radius": 5}}, "trajectory.waypoints"),
])
def test_bad_families_name_the_key(world, trajectory, key):
    with pytest.raises(ConfigError) as e:
        _scenario(world, trajectory)
    assert e.value.key == key
    assert "test.yaml" in str(e.value)


def test_an_impossible_layout_is_refused_before_the_run():
    sc = _scenario({"landmarks": {"clusters": {"count": 50, "region": [0, 0, 3, 3]}}})
    with pytest.raises(ConfigError, match="cannot place cluster"):
        _build(sc, 0)


def test_a_generated_scenario_runs():
    sc = _scenario({"landmarks": {"clusters": {"count": 24, "spacing": [0.5, 0.8]}}},
                   filter={"association": "known"})
    res = simulate(sc, record=False, keep_cml=False, max_steps=150)
    s = res.summary()
    assert s["n_features_mapped"] > 10
    assert s["association"]["false_pairings"] == 0
    assert s["ate_rmse_m"] < 0.5
