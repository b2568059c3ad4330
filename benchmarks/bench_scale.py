"""Scale: the full-map filter and local maps with Map Joining, side by side.

Generated worlds of 500, 1000, 2000 and 5000 point landmarks (1 per 40 m^2, uniform),
a loop and a lawnmower path (:mod:`sensors.sim.scale`), a 15 m range-bearing sensor, known
association inside a map. Each variant runs in its own subprocess (its peak memory is its
own): ``full`` (one map), ``sequential`` and ``divide_and_conquer`` (local maps of
``--max-features`` features, joined in that order).

Per run: the median CPU time of a filter step (``time.process_time``), the total CPU of
the filter (the steps, which hold the joins made when a local map closes and the on-line
base of divide and conquer, plus the joins of the map at the end), the joins' CPU time
spread over the steps, the on-line base's joins of marginal maps per step, the
final map size n, ATE, the robot's NEES in the 95 % bound, duplicated landmarks (two map
features of one true landmark) and the peak memory the run added (peak resident set size
minus the resident size before the run) per element of the final n x n covariance. BLAS
is pinned to one thread.

Run: ``.venv/bin/python benchmarks/bench_scale.py [--sizes 500 1000] [--paths loop]
[--variants full divide_and_conquer] [--seeds 1 2 3] [--max-features 60]
[--skip-full-above 2000]``
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from typing import Any


def rss_kb() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def one(size: int, path: str, variant: str, seed: int, max_features: int) -> dict:
    """One run in this process (the subprocess's work)."""
    import numpy as np
    from threadpoolctl import threadpool_limits

    from sensors.sim.run import simulate
    from sensors.sim.scale import scale_scenario

    submaps = None if variant == "full" else {"max_features": max_features, "joining": variant}
    sc = scale_scenario(size, path, seed=seed, submaps=submaps)
    in_steps = [0.0]  # join CPU (ms) spent inside the steps, as of the last step

    def last_step(k: int, cml: Any, rep: Any, truth: Any) -> None:
        if cml.local_maps is not None:
            in_steps[0] = cml.local_maps.stats.join_cpu_ms_total

    with threadpool_limits(1):
        base = rss_kb()
        c0 = time.process_time()
        res = simulate(sc, record=False, on_step=last_step)
        cpu = time.process_time() - c0
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kB
    s = res.summary()
    cml = res.cml
    n = cml.global_state().n if cml is not None else 0
    labels = [f.label for f in res.features]
    step_cpu = res.step_cpu_ms if res.step_cpu_ms is not None else res.step_ms
    lm = cml.local_maps if cml is not None else None
    join_cpu = lm.stats.join_cpu_ms_total if lm is not None else 0.0
    online_cpu = lm.stats.online_cpu_ms_total if lm is not None else 0.0
    final_join_cpu = join_cpu - in_steps[0]  # the joins of the map at the end
    return {
        "size": size, "path": path, "variant": variant, "seed": seed,
        "steps": s["steps"], "n": n,
        "step_cpu_ms_median": float(np.median(step_cpu)),
        "filter_cpu_s": float(np.sum(step_cpu) / 1e3 + final_join_cpu / 1e3),
        "run_cpu_s": cpu,
        "join_cpu_ms_total": join_cpu,
        "join_cpu_ms_per_step": join_cpu / max(s["steps"], 1),
        "online_cpu_ms_per_step": online_cpu / max(s["steps"], 1),
        "submaps": s["submaps"], "joins": s["joins"],
        "shared_features_fused": s["shared_features_fused"],
        "ate_rmse_m": s["ate_rmse_m"],
        "robot_nees_fraction_in_95": s["robot_nees_fraction_in_95"],
        "landmark_nees_mean": s["landmark_nees_mean"],
        "duplicates": len(labels) - len(set(labels)),
        "bytes_per_cov_element": (peak - base) * 1024.0 / max(n * n, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 2000, 5000])
    ap.add_argument("--paths", nargs="+", default=["loop", "lawnmower"])
    ap.add_argument("--variants", nargs="+",
                    default=["full", "sequential", "divide_and_conquer"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--max-features", type=int, default=60)
    ap.add_argument("--skip-full-above", type=int, default=None,
                    help="leave out full-map runs of worlds larger than this")
    ap.add_argument("--one", nargs=4, metavar=("SIZE", "PATH", "VARIANT", "SEED"),
                    help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        size, path, variant, seed = args.one
        print(json.dumps(one(int(size), path, variant, int(seed), args.max_features)))
        return
    cols = ("size", "path", "variant", "seed", "steps", "n", "step_cpu_ms_median",
            "filter_cpu_s", "join_cpu_ms_per_step", "online_cpu_ms_per_step", "ate_rmse_m",
            "robot_nees_fraction_in_95", "landmark_nees_mean", "duplicates",
            "bytes_per_cov_element")
    print(" | ".join(cols), flush=True)
    for size in args.sizes:
        for path in args.paths:
            for seed, variant in ((s, v) for s in args.seeds for v in args.variants):
                if (variant == "full" and args.skip_full_above is not None
                        and size > args.skip_full_above):
                    continue
                out = subprocess.run(
                    [sys.executable, __file__, "--max-features", str(args.max_features),
                     "--one", str(size), path, variant, str(seed)],
                    capture_output=True, text=True, check=False,
                    env={"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
                         **{k: v for k, v in __import__("os").environ.items()
                            if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}})
                if out.returncode != 0:
                    print(f"{size} | {path} | {variant} | failed: "
                          f"{out.stderr.strip().splitlines()[-1:]}", flush=True)
                    continue
                r = json.loads(out.stdout.strip().splitlines()[-1])
                print(" | ".join(f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c])
                                 for c in cols), flush=True)


if __name__ == "__main__":
    main()
