"""Real-data runs: ``cml run`` on Victoria Park, UTIAS MRCLAM (robots 1-5), CARMEN, URG.

Usage::

    .venv/bin/python benchmarks/bench_logs.py [--only victoria-park utias carmen urg]
        [--out out/bench_logs] [--max-time S] [--carmen-frontend clusters]
    .venv/bin/python benchmarks/bench_logs.py --carmen-dir DIR [--defects]
    .venv/bin/python benchmarks/bench_logs.py --utias-known [--robots 1 2 3 4 5]

``--carmen-dir DIR`` runs every ``*.log.gz`` (and ``*.log``) in ``DIR`` as a CARMEN log
and tabulates, per log, the ATE and heading RMSE against its corrected poses, the median
robot NEES, the relative pose errors, the scan-match refusals (increments that fell back
to the wheels or had none), the odometry sources chosen and the health warnings (their
kinds). ``--defects`` adds, for every log, the variants of :mod:`sensors.logs.defects`
(zeroed stamps, zeroed odometry stamps, a clock jump that sticks at 4.29e9, six-digit
stamps, no odometry around the largest turn, the log cut off mid-line, a block of
lines written twice, 20 scans missing, 5 scans reading the maximum range everywhere),
written to ``--out``.

``--utias-known`` runs each UTIAS robot with the barcodes as the association (the packaged
configuration with ``filter: {association: known}``) and the smoother's cross-check over
the same run (``--smoothing-check --no-isam2 --robust cauchy``), and tabulates the
filter's and the smoother's ATE against Vicon, their ratio, the pairings and the outliers
the known-association gate refused.

Each run goes through the same code as the ``cml run`` command with the packaged default
configuration (``sensors/logs/configs/*.yaml``) and writes its outputs to ``--out``; the
script prints one table row per run. BLAS is pinned to one thread. Needs the data folder
(``$CML_DATA`` or ``../shared/data``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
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


CARMEN_COLUMNS = ["reference_ate_rmse_m", "reference_heading_rmse_deg",
                  "reference_robot_nees_median", "rpe_trans_m", "rpe_rot_deg"]


def _carmen_row(name: str, s: dict[str, Any]) -> str:
    counts = s.get("odometry_counts", {})
    refused = sum(v for k, v in counts.items() if k.startswith("fallback:"))
    sources = ", ".join(f"{k.split(':', 1)[1]} {v}" for k, v in sorted(counts.items())
                        if k.startswith("source:"))
    health = s.get("log_health", {})
    kinds = [k for k in health.get("warning_kinds", [])
             if k.split(":")[1] not in ("repaired", "duplicates")]
    cells = []
    for c in CARMEN_COLUMNS:
        v = s.get(c)
        cells.append("-" if v is None else f"{v:.3g}" if isinstance(v, float) else str(v))
    clock = "trusted" if health.get("clock_trusted", True) else "not trusted"
    return (f"| {name} | " + " | ".join(cells) + f" | {refused} | {sources} | {clock} | "
            f"{', '.join(kinds) or '-'} |")


def carmen_suite(folder: Path, out: Path, defects: bool) -> int:
    """Every CARMEN log in ``folder`` (and, with ``defects``, its defect variants)."""
    from sensors.logs import defects as D

    logs = sorted([*folder.glob("*.log.gz"), *folder.glob("*.log")])
    if not logs:
        print(f"{folder}: no *.log.gz or *.log files", file=sys.stderr)
        return 2
    runs: list[tuple[str, Path]] = []
    for p in logs:
        name = p.name.removesuffix(".gz").removesuffix(".log")
        runs.append((name, p))
        if defects:
            lines = D.read_lines(p)
            d = out / "defects"
            d.mkdir(parents=True, exist_ok=True)
            gap, turn = D.drop_odometry(lines, 3.0)
            for tag, mutated in (("zero-times", D.zero_times(lines)),
                                 ("zero-odometry-times", D.zero_odometry_times(lines)),
                                 ("clock-jump", D.clock_jump(lines)),
                                 ("six-digit-times", D.coarse_times(lines)),
                                 (f"no-odometry-{math.degrees(turn):.0f}deg-turn", gap),
                                 ("cut-mid-line", D.truncate(lines)),
                                 ("60-lines-twice", D.duplicate_lines(lines)),
                                 ("20-scans-missing", D.drop_scans(lines)),
                                 ("5-blind-scans", D.max_range_scans(lines))):
                runs.append((f"{name} {tag}", D.write_defect(mutated, d / f"{name}-{tag}.log")))
    print("| log | ATE m | heading deg | NEES median | RPE m | RPE deg | refused | "
          "odometry sources | clock | warning kinds |")
    print("|---" * 10 + "|")
    for name, path in runs:
        try:
            s = _one(Dataset.CARMEN, out / name.replace(" ", "-"), None, file=path)
        except Exception as e:  # report and go on with the other logs
            print(f"| {name} | failed: {e} |", flush=True)
            continue
        print(_carmen_row(name, s), flush=True)
    return 0


def utias_known(robots: list[int], out: Path, config: Path | None) -> int:
    """The filter against the smoother on the UTIAS robots, the barcodes as association."""
    from cmlkernel.cli import main as cml

    out.mkdir(parents=True, exist_ok=True)
    cfg = out / "known.yaml"
    cfg.write_text("filter:\n  association: known\n")
    print("| robot | filter ATE m | smoother ATE m | ratio | filter landmark err m | "
          "pairings | outliers | robot NEES median |")
    print("|---|---|---|---|---|---|---|---|")
    for r in robots:
        d = out / f"utias-known-robot{r}"
        argv = ["run", "--dataset", "utias", "--robot", str(r), "--config", str(config or cfg),
                "--smoothing-check", "--no-isam2", "--robust", "cauchy", "--out", str(d),
                "--no-progress", "--no-plot"]
        with threadpool_limits(1):
            code = cml(argv)
        if code != 0:
            print(f"| {r} | failed (exit {code}) |", flush=True)
            continue
        s = json.loads((d / "summary.json").read_text())
        f, m = s["ate_rmse_m"], s["smoothing"]["ate_rmse_m"]
        ka = s.get("known_association", {})
        print(f"| {r} | {f:.3f} | {m:.3f} | {f / m:.2f} | {s['landmark_error_median_m']:.3f} | "
              f"{ka.get('paired', '-')} | {ka.get('outliers', '-')} | "
              f"{s['robot_nees_median']:.1f} |", flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="*", default=[d.value for d in Dataset])
    p.add_argument("--out", type=Path, default=Path("out/bench_logs"))
    p.add_argument("--max-time", type=float, default=None)
    p.add_argument("--robots", type=int, nargs="*", default=[1, 2, 3, 4, 5])
    p.add_argument("--carmen-frontend", default=None, help="segments or clusters")
    p.add_argument("--readers", action="store_true", help="time the readers alone and stop")
    p.add_argument("--carmen-dir", type=Path, default=None,
                   help="run every *.log.gz in this folder as a CARMEN log and stop")
    p.add_argument("--defects", action="store_true",
                   help="with --carmen-dir: also each log's defect variants")
    p.add_argument("--utias-known", action="store_true",
                   help="UTIAS robots with the barcodes as association: filter vs smoother")
    p.add_argument("--utias-config", type=Path, default=None,
                   help="with --utias-known: a --config file instead of association: known")
    a = p.parse_args(argv)
    if a.utias_known:
        return utias_known(a.robots, a.out, a.utias_config)
    if a.carmen_dir is not None:
        return carmen_suite(a.carmen_dir, a.out, a.defects)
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
