"""JCBB on a square loop among close pairs and triples of landmarks: the map is not
doubled, pairings are (almost) never false, the estimate does not jump.

The world: a 40 m square driven twice at 2 m/s, 24 clusters of 2-3 landmarks whose mates
are 0.5-0.8 m apart, 2-5 m beside the path; range-bearing 12 m, 180 deg, 8 cm / 1 deg at
2.5 Hz, no clutter; odometry 0.05 m/s and 2 deg/s per 0.2 s step. Every seed draws its own
layout. On such a world an earlier version accepted a wrong joint hypothesis at a corner of
the first lap on one seed of three: the estimate jumped about 2 m, 11 % of the pairings
were false and 110 features were mapped for 56 landmarks.
"""

from __future__ import annotations

import pytest

import features  # noqa: F401  - registers the feature types
from cmlkernel.montecarlo import derive_seeds
from sensors.sim.run import simulate
from sensors.sim.scenario import scenario_from_mapping
from sensors.sim.stress import observed_landmarks

WORLD = {
    "name": "close_pairs_loop",
    "seed": 16,
    "world": {"landmarks": {"clusters": {"count": 24, "size": [2, 3], "spacing": [0.5, 0.8],
                                         "offset": [2.0, 5.0], "separation": 2.0}}},
    "trajectory": {"rectangle": {"size": [40.0, 40.0]}, "speed": 2.0, "loops": 2, "dt": 0.2,
                   "switch_distance": 1.5},
    "robot": {"sigma_v": 0.05, "sigma_omega_deg": 2.0},
    "sensors": [{"type": "range_bearing", "max_range": 12.0, "fov_deg": 180, "rate_hz": 2.5,
                 "sigma_range": 0.08, "sigma_bearing_deg": 1.0, "clutter": 0}],
    "filter": {"linearization": "standard", "association": "jcbb"},
}

SEEDS = derive_seeds(WORLD["seed"], 3)


def _run(seed: int):
    sc = scenario_from_mapping(WORLD)
    sc.seed = seed
    return simulate(sc, record=False, keep_cml=False)


@pytest.mark.parametrize("seed", SEEDS)
def test_jcbb_does_not_double_the_map_of_close_pairs(seed):
    res = _run(seed)
    s = res.summary()
    a = s["association"]
    observed = observed_landmarks(res.world, res.trajectory, res.scenario, s["steps"])
    assert observed >= 50
    # no map doubling: every landmark seen once in the map, no duplicate, no clutter
    assert abs(s["n_features_mapped"] - observed) <= 0.05 * observed
    assert s["n_features_duplicate"] == 0 and s["n_features_spurious"] == 0
    assert s["n_features_mapped_true"] >= 0.95 * observed
    # pairings: thousands, false ones at most 0.5 % (the failure above: 11 %)
    n = a["true_pairings"] + a["false_pairings"]
    assert n > 1200
    assert a["false_pairings"] <= 0.005 * n
    assert a["duplicate_pairings"] == 0
    # no jump (known association on these draws: ATE 0.4-1.0 m)
    assert s["ate_rmse_m"] < 1.2
