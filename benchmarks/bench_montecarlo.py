"""Monte Carlo throughput: runs per minute with 1 and 2 local worker processes.

Runs the same sweep (Huang et al.'s circle, ``standard`` linearization, ``--runs`` whole
runs of 2500 steps unless ``--max-steps``) with each worker count into a fresh temporary
store, ``--repeats`` times, and reports the median runs per minute (wall time, including
the start of the worker processes: a few seconds each, which short runs do not amortize)
and the speed-up. One worker runs in the calling process, as ``cml nees --workers 1``
does. BLAS is pinned to one thread per worker.

    .venv/bin/python benchmarks/bench_montecarlo.py [--runs 8] [--repeats 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
from pathlib import Path

from threadpoolctl import threadpool_limits

import features  # noqa: F401 - registers the built-in feature types
from cmlkernel.montecarlo import SweepConfig
from sensors.sim.nees_command import run_scenario_sweep
from sensors.sim.scenario import load_scenario

HERE = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=Path, default=HERE / "scenarios" / "huang_circle.yaml")
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--workers", default="1,2")
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    rates: dict[int, list[float]] = {}
    with threadpool_limits(1):
        for rep in range(args.repeats):
            for k in (int(w) for w in args.workers.split(",")):
                load = os.getloadavg()[0]
                with tempfile.TemporaryDirectory() as tmp:
                    res = run_scenario_sweep(sc, ["standard"], args.runs, Path(tmp),
                                             SweepConfig(workers=k, progress=False),
                                             max_steps=args.max_steps)
                assert res.computed == args.runs and not res.failures()
                rates.setdefault(k, []).append(res.runs_per_minute())
                per_run = statistics.median(o.elapsed_s for o in res.outcomes)
                print(f"repeat {rep}: {k} worker(s): {res.runs_per_minute():.1f} runs/min "
                      f"({res.wall_s:.1f} s; one run {per_run:.1f} s median inside its worker; "
                      f"load average before {load:.1f})", flush=True)
    med = {k: statistics.median(v) for k, v in rates.items()}
    base = med.get(1)
    steps = args.max_steps or "all"
    print(f"\n{sc.name}: {args.runs} runs x {steps} steps, median of {args.repeats}")
    for k, r in med.items():
        speed = f", speed-up {r / base:.2f}x" if base and k != 1 else ""
        print(f"  {k} worker(s): {r:.1f} runs/min{speed}")


if __name__ == "__main__":
    main()
