"""Association scoring of simulated runs: which pairings count as true."""

import numpy as np

import features  # noqa: F401  - registers the feature types
from sensors.sim.laser_sensor import register_hooks
from sensors.sim.run import AssociationCounts
from sensors.sim.world import WALL_LABEL_BASE, World, WorldConfig


def _world() -> World:
    register_hooks()  # the true line of a wall edge (done when a laser sensor is made)
    # 0, 1: two collinear pieces of the wall y = 1.2 (drawn in opposite directions);
    # 2: the parallel recess back y = 1.5; 3: the end wall x = 0 (normal along -x)
    cfg = WorldConfig(landmarks=[(1.0, 0.0), (1.0, 0.3)],
                      walls=[((0, 1.2), (4, 1.2)), ((10, 1.2), (5, 1.2)),
                             ((4, 1.5), (5, 1.5)), ((0, -1.2), (0, 1.2))])
    return World.build(cfg, np.random.default_rng(0))


def test_collinear_wall_edges_are_one_true_line():
    c = AssociationCounts(world=_world())
    w = WALL_LABEL_BASE
    assert c.feature_key("line", w + 0) == c.feature_key("line", w + 1)
    assert c.feature_key("line", w + 0) != c.feature_key("line", w + 2)
    assert c.feature_key("line", w + 3) != c.feature_key("line", w + 0)
    # points: distinct landmarks stay distinct, a label with no true state is itself
    assert c.feature_key("point", 0) != c.feature_key("point", 1)
    assert c.feature_key("point", 7) == ("label", 7)
    # without a world, labels alone decide
    bare = AssociationCounts()
    assert bare.feature_key("line", w + 0) != bare.feature_key("line", w + 1)


def test_theta_at_plus_and_minus_pi_is_one_line():
    c = AssociationCounts(world=_world())
    x_pos, x_neg = np.array([2.0, np.pi - 1e-12]), np.array([2.0, -np.pi + 1e-12])
    import sensors.sim.run as run
    saved = run.TRUE_FEATURES.get("line")
    try:
        run.TRUE_FEATURES["line"] = lambda world, lab: x_pos if lab == 1 else x_neg
        assert c.feature_key("line", 1) == c.feature_key("line", 2)
    finally:
        if saved is None:
            del run.TRUE_FEATURES["line"]
        else:
            run.TRUE_FEATURES["line"] = saved
