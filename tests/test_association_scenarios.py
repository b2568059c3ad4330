"""Association on the ambiguity scenarios of ``benchmarks/scenarios`` over 10 seeds.

(a) landmarks in close pairs and triples: JCBB makes no false pairing. (b) the same with
clutter: JCBB's false pairings stay under 0.1% of its pairings and at most a fifth of
nearest neighbour's on the same seeds (a clutter return can fall inside a gate, so zero is
not required). A pairing is false when the measurement's label (the simulated landmark;
none for clutter) differs from the feature's.
"""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import pytest

from sensors.sim.run import simulate
from sensors.sim.scenario import Scenario, load_scenario

pytestmark = pytest.mark.slow

SCENARIOS = Path(__file__).resolve().parents[1] / "benchmarks" / "scenarios"
SEEDS = range(1, 11)


def run(name: str, seed: int, association: str) -> dict[str, int]:
    sc: Scenario = load_scenario(SCENARIOS / name)
    sc.seed = seed
    sc.filter = dataclasses.replace(sc.filter, association=association)
    res = simulate(sc, record=False, keep_cml=False)
    return res.association.as_dict()


def test_pairs_and_triples_jcbb_makes_no_false_pairing():
    totals = {"true_pairings": 0, "false_pairings": 0, "budget_hits": 0}
    for seed in SEEDS:
        counts = run("ambiguity_pairs.yaml", seed, "jcbb")
        assert counts["false_pairings"] == 0, f"seed {seed}: {counts}"
        for k in totals:
            totals[k] += counts[k]
    # the scenario exercises the association: hundreds of pairings per run
    assert totals["true_pairings"] > 10 * 800


def test_pairs_and_triples_defeat_nearest_neighbour():
    # guard: the ambiguity is real, nearest neighbour pairs wrongly on every seed tried
    for seed in (1, 2):
        assert run("ambiguity_pairs.yaml", seed, "nn")["false_pairings"] > 10


@pytest.fixture(scope="module")
def clutter_totals() -> dict[str, dict[str, int]]:
    """True and false pairings of JCBB and NN on scenario (b), summed over the seeds."""
    if importlib.util.find_spec("cmlkernel.delayed") is None:
        pytest.skip("scenario (b) uses delayed initialization (cmlkernel.delayed)")
    totals = {m: {"true": 0, "false": 0} for m in ("jcbb", "nn")}
    for seed in SEEDS:
        for method, acc in totals.items():
            counts = run("ambiguity_clutter.yaml", seed, method)
            acc["true"] += counts["true_pairings"]
            acc["false"] += counts["false_pairings"]
    return totals


def test_clutter_jcbb_false_pairings_at_most_a_fifth_of_nn(clutter_totals):
    jcbb, nn = clutter_totals["jcbb"], clutter_totals["nn"]
    assert jcbb["true"] + jcbb["false"] > 10 * 600
    assert nn["false"] > 0 and jcbb["false"] <= nn["false"] / 5, clutter_totals


def test_clutter_jcbb_false_pairings_under_a_thousandth(clutter_totals):
    jcbb = clutter_totals["jcbb"]
    assert jcbb["false"] < 0.001 * (jcbb["true"] + jcbb["false"]), clutter_totals
