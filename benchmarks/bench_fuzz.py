"""Deep fuzzing of the input boundary: at least 10^4 hypothesis inputs per target.

Usage::

    .venv/bin/python benchmarks/bench_fuzz.py [--inputs 10000] [--only scenario carmen ...]
        [--deadline 10] [--out out/bench_fuzz.json]

The targets are those of the bounded test (``tests/test_fuzz.py``, defined in
``tests/fuzz_targets.py``): the scenario loader, every log reader (CARMEN, URG, UCI sonar,
UTIAS odometry and measurements, Victoria Park inputs, measurements and GPS; plain or
gzip, cut short or not, with and without skip-bad-lines), the SCIP decoder and the
run-record loader. An input's outcome is ``ok`` (a result of finite numbers), ``refused``
(the project's own one-line error naming the place) or a failure: another exception, a
non-finite number reaching the filter, an error naming no place, or no outcome within
``--deadline`` seconds. Failures do not stop the run; the first few of each kind are kept
with their input. The script prints one row per target (inputs, outcomes, median and
maximum CPU time per input) and exits 1 when any target failed. BLAS is pinned to one
thread.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from tests import fuzz_targets as ft  # noqa: E402


def targets(work: ft.Workdir) -> dict[str, tuple[Any, Any]]:
    """name -> (strategy, function of one drawn input returning the outcome)."""
    out: dict[str, tuple[Any, Any]] = {
        "scenario": (ft.scenario_texts(), lambda text: ft.scenario_target(work, text)),
        "scip": (ft.scip_replies(), ft.scip_target),
    }
    for reader in sorted(ft.LOG_SEEDS):
        out[f"log:{reader}"] = (
            st.tuples(ft.log_inputs(reader), st.booleans()),
            lambda x, r=reader: ft.log_target(work, r, x[0][0], x[1]))
    seed = ft.make_record(work.path)
    out["record"] = (ft.record_inputs(seed), lambda data: ft.record_target(work, data))
    return out


def fuzz(name: str, strategy: Any, fn: Any, n: int, deadline_s: float) -> dict[str, Any]:
    outcomes: Counter[str] = Counter()
    cpu: list[float] = []
    examples: dict[str, str] = {}

    @settings(max_examples=n, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(strategy)
    def one(x: Any) -> None:
        c0 = time.process_time()
        try:
            with ft.deadline(deadline_s):
                outcomes[fn(x)] += 1
        except ft.Hang:
            outcomes["failure:hang"] += 1
            examples.setdefault("hang", repr(x)[:400])
        except Exception as e:  # noqa: BLE001 - every other outcome is a failure to report
            kind = f"failure:{type(e).__name__}"
            outcomes[kind] += 1
            examples.setdefault(kind, f"{e} <- {repr(x)[:400]}")
        cpu.append(time.process_time() - c0)

    wall0 = time.perf_counter()
    one()
    cpu.sort()
    return {
        "target": name, "inputs": sum(outcomes.values()), "outcomes": dict(outcomes),
        "cpu_ms_median": 1e3 * cpu[len(cpu) // 2] if cpu else None,
        "cpu_ms_max": 1e3 * cpu[-1] if cpu else None,
        "wall_s": time.perf_counter() - wall0, "failure_examples": examples,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--inputs", type=int, default=10_000, help="inputs per target (10^4)")
    ap.add_argument("--only", nargs="*", default=None,
                    help="targets: names, or 'log' for every reader")
    ap.add_argument("--deadline", type=float, default=10.0, help="seconds per input (10)")
    ap.add_argument("--out", type=Path, default=Path("out/bench_fuzz.json"))
    args = ap.parse_args()
    import logging

    logging.disable(logging.WARNING)  # truncated-log warnings of skip-bad-lines inputs
    work = ft.Workdir()
    rows = []
    try:
        with threadpool_limits(1):
            for name, (strategy, fn) in targets(work).items():
                if args.only and not any(name == o or name.startswith(o + ":")
                                         for o in args.only):
                    continue
                row = fuzz(name, strategy, fn, args.inputs, args.deadline)
                rows.append(row)
                fails = sum(v for k, v in row["outcomes"].items() if k.startswith("failure"))
                print(f"{name:<30} {row['inputs']:>6} inputs  ok {row['outcomes'].get('ok', 0):>6}"
                      f"  refused {row['outcomes'].get('refused', 0):>6}  failures {fails:>4}  "
                      f"cpu/input median {row['cpu_ms_median']:.2f} ms max "
                      f"{row['cpu_ms_max']:.0f} ms  ({row['wall_s']:.0f} s)", flush=True)
                for kind, ex in row["failure_examples"].items():
                    print(f"    {kind}: {ex[:300]}", flush=True)
    finally:
        work.close()
    from cmlkernel.outputs import write_json

    write_json(args.out, {"command": " ".join(sys.argv), "targets": rows})
    failed = any(k.startswith("failure") for r in rows for k in r["outcomes"])
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
