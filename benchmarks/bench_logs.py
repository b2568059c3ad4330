"""Real-data runs: ``cml run`` on Victoria Park, UTIAS MRCLAM (robots 1-5), CARMEN, URG.

Usage::

    .venv/bin/python benchmarks/bench_logs.py [--only victoria-park utias carmen urg]
        [--out out/bench_logs] [--max-time S] [--carmen-frontend clusters]

Each run goes through the same code as the ``cml run`` command with the packaged default
configuration (``sensors/logs/configs/*.yaml``) and writes its outputs to ``--out``; the
script prints one table row per run. BLAS is pinned to one thread. Needs the data folder
(``$CML_DATA`` or ``../shared/data``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from threadpoolctl import threadpool_limits

import features  # noqa: F401  - registers the built-in feature types
from cmlkernel.outputs import write_json, write_tum
from sensors.logs.command import Dataset, execute, load_run_config

COLUMNS = [
    "n_features_mapped",
    "realtime_factor",
    "realtime_factor_cpu",
    "ate_vs_gps_m",
    "ate_vs_gps_all_m",
    "ate_rmse_m",
    "ate_rmse_unaligned_m",
    "robot_nees_mean",
    "landmark_error_median_m",
    "false_association_rate",
    "false_association_rate_clusters",
    "rpe_trans_m",
    "rpe_rot_deg",
]


def _one(dataset: Dataset, out: Path, max_time: float | None, **kw: Any) -> dict[str, Any]:
    cfg = load_run_config(dataset)
    if max_time is not None:
        cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, max_time=max_time))
    if dataset in (Dataset.CARMEN, Dataset.URG) and kw.get("frontend"):
        cfg = dataclasses.replace(
            cfg, frontend=dataclasses.replace(cfg.frontend, kind=kw["frontend"])
        )
    args = argparse.Namespace(
        data_dir=None,
        no_progress=True,
        skip_bad_lines=False,
        robot=kw.get("robot"),
        file=kw.get("file"),
    )
    with threadpool_limits(1):
        summary, res, _ = execute(dataset, cfg, args)
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "trajectory.tum", res.times, res.poses)
    write_json(out / "summary.json", summary)
    return summary


def time_readers(data: Path) -> None:
    """Stream every reader over its whole log; print events and CPU seconds (median of 3)."""
    import statistics
    import time

    from sensors.logs.carmen import CarmenReader
    from sensors.logs.sonar_uci import UciSonarReader
    from sensors.logs.urg import UrgReader
    from sensors.logs.utias import UtiasReader
    from sensors.logs.victoria_park import VictoriaParkReader

    makers = [
        ("victoria_park", lambda: VictoriaParkReader(data)),
        ("utias robot 2", lambda: UtiasReader(2, data)),
        ("carmen intel", lambda: CarmenReader(data / "carmen" / "intel-corrected.log.gz")),
        ("carmen fr079", lambda: CarmenReader(data / "carmen" / "freiburg-079-corrected.log.gz")),
        ("urg exp1", lambda: UrgReader(data / "urg04lx" / "exp1.dat")),
        ("sonar uci", lambda: UciSonarReader(data_dir=data)),
    ]
    print("| reader | events | cpu s (median of 3) | events/s |")
    print("|---|---|---|---|")
    for name, make in makers:
        times, n = [], 0
        for _ in range(3):
            t0 = time.process_time()
            n = sum(1 for _ in make().events())
            times.append(time.process_time() - t0)
        med = statistics.median(times)
        print(f"| {name} | {n} | {med:.2f} | {n / med:,.0f} |", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="*", default=[d.value for d in Dataset])
    p.add_argument("--out", type=Path, default=Path("out/bench_logs"))
    p.add_argument("--max-time", type=float, default=None)
    p.add_argument("--robots", type=int, nargs="*", default=[1, 2, 3, 4, 5])
    p.add_argument("--carmen-frontend", default=None, help="segments or clusters")
    p.add_argument("--readers", action="store_true", help="time the readers alone and stop")
    a = p.parse_args(argv)
    from sensors.logs.common import resolve_data_dir

    data = resolve_data_dir()
    if a.readers:
        time_readers(data)
        return 0
    runs: list[tuple[str, Dataset, dict[str, Any]]] = []
    if "victoria-park" in a.only:
        runs.append(("victoria-park", Dataset.VICTORIA_PARK, {}))
    if "utias" in a.only:
        runs += [(f"utias robot {r}", Dataset.UTIAS, {"robot": r}) for r in a.robots]
    if "carmen" in a.only:
        runs.append(
            (
                "carmen intel",
                Dataset.CARMEN,
                {"file": data / "carmen" / "intel-corrected.log.gz", "frontend": a.carmen_frontend},
            )
        )
    if "urg" in a.only:
        runs.append(
            (
                "urg exp1",
                Dataset.URG,
                {"file": data / "urg04lx" / "exp1.dat", "frontend": a.carmen_frontend},
            )
        )
    print("| run | " + " | ".join(COLUMNS) + " |")
    print("|---" * (len(COLUMNS) + 1) + "|")
    for name, ds, kw in runs:
        try:
            s = _one(ds, a.out / name.replace(" ", "-"), a.max_time, **kw)
        except Exception as e:  # report and go on with the other runs
            print(f"| {name} | failed: {e} |", flush=True)
            continue
        cells = []
        for c in COLUMNS:
            v = s.get(c)
            cells.append("-" if v is None else f"{v:.3g}" if isinstance(v, float) else str(v))
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
        print(
            json.dumps(
                {
                    k: s.get(k)
                    for k in (
                        "dataset",
                        "robot",
                        "steps",
                        "log_duration_s",
                        "processing_s",
                        "processing_cpu_s",
                    )
                }
            ),
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
