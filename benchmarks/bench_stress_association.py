"""Association and delayed initialization on generated worlds, over many seeds.

Families (``benchmarks/stress_worlds.py``, ordinary scenario mappings):

* ``pairs``: a 40 m square loop, two laps, landmarks in close pairs and triples
  (0.5-0.8 m apart, 56 landmarks), range-bearing 12 m, 180 deg, 1 deg / 8 cm, JCBB;
  variants ``pairs_tight`` (0.3-0.5 m), ``pairs_long`` (15 m range, 0.5 deg / 5 cm),
  ``pairs_noisy`` (1.5 deg / 12 cm, 3 deg/s turn-rate noise), ``pairs_clutter2``
  (2 clutter points per scan, delayed initialization so that clutter does not become
  features);
* ``uniform``: uniform landmarks at 1 per 40 m^2, a lawnmower path, 15 m range, JCBB;
* ``range_only`` / ``bearing_only``: 25 landmarks around a 30 x 20 m rectangle, the robot
  starting along the 30 m side, 2 Hz, known association, delayed initialization.

Each JCBB run is paired with the known-association run of the same seed (same world,
same noise). Per family the table gives the false-pairing rate, the worst features
mapped / true, the share of runs with ATE <= 1.2x the known-association ATE, the
ambiguities refused, and the seeds of failing runs; the delayed families give the share
of runs with >= 90 % of landmarks mapped and robot NEES in bound on >= 80 % of steps,
divergences (ATE > 1 m or NEES share < 0.5) and the deferred / resolved ambiguities.

Run: ``.venv/bin/python benchmarks/bench_stress_association.py --seeds 30 --family pairs``
(one family takes a few minutes per 10 seeds on one core).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent))

import stress_worlds as sw  # noqa: E402

from sensors.sim.run import simulate  # noqa: E402
from sensors.sim.scenario import scenario_from_mapping  # noqa: E402

FAMILIES: dict[str, Any] = {
    "pairs": lambda s, a: sw.clustered_loop(s, association=a),
    "pairs_tight": lambda s, a: sw.clustered_loop(s, association=a, spacing=(0.3, 0.5)),
    "pairs_long": lambda s, a: sw.clustered_loop(s, association=a, max_range=15.0,
                                                 sigma_range=0.05, sigma_bearing_deg=0.5),
    "pairs_noisy": lambda s, a: sw.clustered_loop(s, association=a, sigma_range=0.12,
                                                  sigma_bearing_deg=1.5, sigma_omega_deg=3.0),
    "pairs_clutter2": lambda s, a: sw.clustered_loop(s, association=a, clutter=2.0,
                                                     initialization="delayed"),
    "uniform": lambda s, a: sw.uniform_lawnmower(s, association=a),
    "uniform_1000": lambda s, a: sw.uniform_lawnmower(s, association=a, n_landmarks=1000),
    "range_only": lambda s, a: sw.rectangle_point_sensor(s, sensor="range_only"),
    "bearing_only": lambda s, a: sw.rectangle_point_sensor(s, sensor="bearing_only"),
}
DELAYED = {"range_only", "bearing_only"}


def run(mapping: dict[str, Any]) -> dict[str, Any]:
    res = simulate(scenario_from_mapping(mapping), keep_cml=False, record=False)
    return res.summary()


def association_family(name: str, seeds: list[int]) -> dict[str, Any]:
    rows = []
    for s in seeds:
        j = run(FAMILIES[name](s, "jcbb"))
        k = run(FAMILIES[name](s, "known"))
        a = j["association"]
        rows.append({"seed": s, "false": a["false_pairings"], "true": a["true_pairings"],
                     "mapped": j["n_features_mapped"], "n_true": j["n_features_true"],
                     "ate": j["ate_rmse_m"], "ate_known": k["ate_rmse_m"],
                     "refused": a.get("ambiguous_refused", 0) + a.get("relocation_refused", 0),
                     "spurious": a["spurious_as_features"]})
        print(json.dumps(rows[-1]), flush=True)
    false = sum(r["false"] for r in rows)
    total = sum(r["false"] + r["true"] for r in rows)
    ratio = [r["mapped"] / r["n_true"] for r in rows]
    ate_ok = [r["ate"] <= 1.2 * r["ate_known"] for r in rows]
    return {
        "family": name, "runs": len(rows), "false_pairings": false, "pairings": total,
        "false_rate": false / max(total, 1),
        "mapped_ratio_min": min(ratio), "mapped_ratio_max": max(ratio),
        "runs_mapped_within_5pct": sum(abs(x - 1) <= 0.05 for x in ratio),
        "ate_within_1.2x_share": float(np.mean(ate_ok)),
        "refused": sum(r["refused"] for r in rows),
        "seeds_false": [r["seed"] for r in rows if r["false"]],
        "seeds_ate": [r["seed"] for r, ok in zip(rows, ate_ok) if not ok],
    }


def delayed_family(name: str, seeds: list[int]) -> dict[str, Any]:
    rows = []
    for s in seeds:
        d = run(FAMILIES[name](s, "known"))
        rows.append({"seed": s, "ate": d["ate_rmse_m"],
                     "mapped_share": d["n_features_mapped_true"] / d["n_features_true"],
                     "nees_share": d["robot_nees_fraction_in_95"],
                     "deferred": d.get("ambiguities_deferred", 0),
                     "resolved": d.get("ambiguities_resolved", 0)})
        print(json.dumps(rows[-1]), flush=True)
    good = [r["mapped_share"] >= 0.9 and r["nees_share"] >= 0.8 for r in rows]
    div = [r["ate"] > 1.0 or r["nees_share"] < 0.5 for r in rows]
    return {
        "family": name, "runs": len(rows), "good_share": float(np.mean(good)),
        "divergences": sum(div), "seeds_diverged": [r["seed"] for r, d in zip(rows, div) if d],
        "seeds_not_good": [r["seed"] for r, g in zip(rows, good) if not g],
        "ate_median": float(np.median([r["ate"] for r in rows])),
        "ate_max": float(max(r["ate"] for r in rows)),
        "deferred": sum(r["deferred"] for r in rows),
        "resolved": sum(r["resolved"] for r in rows),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", action="append", choices=sorted(FAMILIES))
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    args = ap.parse_args(argv)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    out = []
    with threadpool_limits(1):
        for fam in args.family or ["pairs"]:
            fn = delayed_family if fam in DELAYED else association_family
            out.append(fn(fam, seeds))
            print("SUMMARY " + json.dumps(out[-1]), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
