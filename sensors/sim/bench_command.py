"""``cml bench [--quick]``: run every shipped benchmark scenario and tabulate the results.

Every ``*.yaml`` in ``--scenarios`` (default ``benchmarks/scenarios``) runs ``--runs``
seeded times with the standard configuration (the scenario's own filter options with
``linearization: standard``) through the Monte Carlo runner, and ``--out`` (default
``benchmarks/results/<date>``) receives:

* ``summary.md`` / ``summary.json`` -- one row per scenario: ATE (mean over runs), the
  share of steps whose robot ANEES is inside the 95% bounds for the run count, association
  errors, step time median / p95, peak resident memory of the worker processes, wall time;
* ``anees.png`` -- robot ANEES over time per scenario with its bounds;
* ``step_time.png`` -- the distribution of filter step times per scenario;
* ``runs/<scenario>/`` -- the stored runs (a rerun resumes).

``--quick`` runs 2 runs per scenario capped at 500 steps (under 2 minutes on a 2-core
machine). All scenarios are loaded before the first run, so a bad file stops the suite
before anything runs.
"""

from __future__ import annotations

import argparse
import datetime
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cmlkernel.errors import ConfigError
from cmlkernel.montecarlo import SweepConfig, SweepInterrupted, sweep_statistics
from cmlkernel.outputs import atomic_write, safe_name, save_figure, staged_outputs, write_json
from sensors.sim.limits import add_force_option, check_resources, check_runs
from sensors.sim.nees_command import markdown_table, plain_log_axis, run_scenario_sweep
from sensors.sim.scenario import Scenario, load_scenario

VARIANT = "standard"


@dataclass(frozen=True)
class BenchConfig:
    """Suite size: ``runs`` per scenario, ``max_steps`` per run (None: the whole run).
    ``full()``: 10 whole runs; ``quick()``: 2 runs of at most 500 steps."""

    runs: int = 10
    max_steps: int | None = None

    @classmethod
    def full(cls) -> BenchConfig:
        return cls()

    @classmethod
    def quick(cls) -> BenchConfig:
        return cls(runs=2, max_steps=500)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true",
                   help="2 runs of at most 500 steps per scenario (CI-like, < 2 min)")
    p.add_argument("--suite", choices=("scenarios", "stress"), default="scenarios",
                   help="scenarios: the shipped scenarios (default); stress: the generated "
                   "world families x seeds (sensors.sim.stress_command)")
    p.add_argument("--scenarios", type=Path, default=None,
                   help="folder of scenario files (every *.yaml; default benchmarks/scenarios, "
                   "with --suite stress benchmarks/scenarios/stress)")
    p.add_argument("--seeds", type=int, default=None,
                   help="--suite stress: seeds per family (50)")
    p.add_argument("--families", default=None,
                   help="--suite stress: comma-separated family names (default: all)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default benchmarks/results/<date>[-quick])")
    p.add_argument("--runs", type=int, default=None, help="runs per scenario (10; quick 2)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="cap the steps of every run (none; quick 500)")
    p.add_argument("--workers", type=int, default=2, help="local worker processes (2)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address tcp://HOST:PORT")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_force_option(p)


def load_suite(folder: Path) -> list[tuple[Path, Scenario]]:
    """Every ``*.yaml`` scenario of ``folder`` in name order, all validated first."""
    if not folder.is_dir():
        raise ConfigError(f"no scenario folder {folder}", "--scenarios")
    files = sorted(folder.glob("*.yaml"))
    if not files:
        raise ConfigError(f"no *.yaml scenario in {folder}", "--scenarios")
    return [(f, load_scenario(f)) for f in files]


def run(args: argparse.Namespace) -> int:
    if args.suite == "stress":
        from sensors.sim.stress_command import run_stress

        return run_stress(args)
    for opt in ("seeds", "families"):
        if getattr(args, opt) is not None:
            raise ConfigError("only with --suite stress", f"--{opt}")
    args.scenarios = args.scenarios or Path("benchmarks/scenarios")
    base = BenchConfig.quick() if args.quick else BenchConfig.full()
    runs = base.runs if args.runs is None else args.runs
    max_steps = base.max_steps if args.max_steps is None else args.max_steps
    if runs < 1:
        raise ConfigError(f"must be >= 1, got {runs}", "--runs")
    if max_steps is not None and max_steps < 1:
        raise ConfigError(f"must be >= 1, got {max_steps}", "--max-steps")
    check_runs(runs, args.force)
    suite = load_suite(args.scenarios)
    for path, sc in suite:  # every scenario is checked before the first runs
        check_resources(sc, runs, args.force, str(path), max_steps)
    stamp = datetime.date.today().isoformat() + ("-quick" if args.quick else "")
    out = args.out or Path("benchmarks") / "results" / stamp
    # finished runs are kept in place in out/runs; the tables and figures are staged
    try:
        with staged_outputs(out, "bench", keep=("runs",)) as folder:
            stage = folder.path
            runs_dir = folder.persistent("runs")
            rows: list[dict[str, Any]] = []
            curves: dict[str, dict[str, Any]] = {}
            for path, sc in suite:
                name = safe_name(sc.name or path.stem)
                cfg = SweepConfig(workers=args.workers, scheduler=args.scheduler,
                                  progress=not args.no_progress, description=f"bench {name}")
                res = run_scenario_sweep(sc, [VARIANT], runs, runs_dir / name, cfg,
                                         max_steps=max_steps)
                st = sweep_statistics(res)[VARIANT]
                rows.append(scenario_row(name, path, st, res.wall_s))
                curves[name] = st
                print(f"  {name}: {format_row(rows[-1])}", flush=True)
            meta = {"date": datetime.date.today().isoformat(), "quick": bool(args.quick),
                    "runs": runs, "max_steps": max_steps, "variant": VARIANT,
                    "workers": args.workers, "scheduler": args.scheduler,
                    "command": "cml bench" + (" --quick" if args.quick else "")}
            write_json(stage / "summary.json", {**meta, "scenarios": rows})
            plot_anees_grid(stage / "anees.png", curves, suite)
            plot_step_times(stage / "step_time.png", runs_dir, [r["scenario"] for r in rows])
            atomic_write(stage / "summary.md", summary_markdown(meta, rows))
    except SweepInterrupted as e:  # the previous report stays
        print(f"cml bench: {e}", file=sys.stderr)
        return 130
    print(f"outputs in {out}/")
    return 0


def scenario_row(name: str, path: Path, st: dict[str, Any], wall_s: float) -> dict[str, Any]:
    m = st["summary"]
    a = m.get("association", {})
    n = max(int(m.get("runs", 0)), 1)
    return {
        "scenario": name, "file": path.name, "steps": int(st["steps"].size - 1)
        if "steps" in st else 0, "runs": int(m.get("runs", 0)), "failed": int(m["failed"]),
        "ate_rmse_m": m.get("ate_rmse_m_mean", math.nan),
        "robot_nees_inside": m.get("robot_inside", math.nan),
        "robot_nees_above": m.get("robot_above", math.nan),
        "nis_inside": m.get("nis_inside", math.nan),
        "false_pairings_per_run": a.get("false_pairings", 0) / n,
        "missed_pairings_per_run": a.get("missed_pairings", 0) / n,
        "spurious_features_per_run": a.get("spurious_as_features", 0) / n,
        "budget_hits_per_run": a.get("budget_hits", 0) / n,
        "step_ms_median": m.get("step_ms_median", math.nan),
        "step_ms_p95": m.get("step_ms_p95", math.nan),
        "peak_rss_mb": m.get("peak_rss_mb_max", math.nan),
        "wall_s": wall_s,
    }


def _f(x: Any, fmt: str) -> str:
    return "-" if x is None or not np.isfinite(x) else format(x, fmt)


HEADER = ("scenario", "steps", "runs (failed)", "ATE (m)", "ANEES in 95%", "ANEES above",
          "NIS in", "false / missed / spurious per run", "step ms median", "step ms p95",
          "peak RSS (MB)", "wall (s)")


def _cells(r: dict[str, Any]) -> list[str]:
    return [r["scenario"], str(r["steps"]), f"{r['runs']} ({r['failed']})",
            _f(r["ate_rmse_m"], ".3f"), _f(100 * r["robot_nees_inside"], ".1f") + "%",
            _f(100 * r["robot_nees_above"], ".1f") + "%", _f(100 * r["nis_inside"], ".1f") + "%",
            f"{r['false_pairings_per_run']:.1f} / {r['missed_pairings_per_run']:.1f} / "
            f"{r['spurious_features_per_run']:.1f}",
            _f(r["step_ms_median"], ".3f"), _f(r["step_ms_p95"], ".3f"),
            _f(r["peak_rss_mb"], ".0f"), _f(r["wall_s"], ".1f")]


def format_row(r: dict[str, Any]) -> str:
    return ", ".join(f"{h} {c}" for h, c in zip(HEADER[1:], _cells(r)[1:], strict=True))


def summary_markdown(meta: dict[str, Any], rows: list[dict[str, Any]]) -> str:
    steps = f", at most {meta['max_steps']} steps" if meta["max_steps"] else ""
    return "\n".join([
        f"# Benchmark suite, {meta['date']}" + (" (quick)" if meta["quick"] else ""), "",
        f"`{meta['command']}`: {meta['runs']} runs per scenario{steps}, linearization "
        f"`{meta['variant']}`, {meta['workers']} worker process(es), one BLAS thread each.",
        "ATE: RMS position error over a run, mean over runs. ANEES in / above: share of steps "
        "whose robot ANEES (3 dof) is inside / above the 95% chi-square bounds for the run "
        "count. Association errors per run against the simulation labels. Step time: one "
        "filter step (predict, associate, update, initialize), all steps of all runs. Peak "
        "RSS: the worker processes' high-water mark (getrusage; includes the interpreter "
        "and libraries).", "",
        markdown_table(HEADER, [_cells(r) for r in rows]), "",
        "![robot ANEES per scenario](anees.png)", "",
        "![step times](step_time.png)", ""])


def plot_anees_grid(path: Path, curves: dict[str, dict[str, Any]],
                    suite: list[tuple[Path, Scenario]]) -> None:
    """Robot ANEES over time with its bounds, one panel per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dts = {(sc.name or p.stem): sc.trajectory.dt for p, sc in suite}
    n = max(len(curves), 1)
    cols = 2 if n > 1 else 1
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 2.6 * rows), squeeze=False)
    for ax, (name, st) in zip(axes.flat, curves.items(), strict=False):
        if "anees_robot" not in st:
            ax.set_title(f"{name}: no finished runs")
            continue
        t = np.arange(st["anees_robot"].size) * dts.get(name, 1.0)
        ax.plot(t, st["anees_robot"], lw=0.7)
        ax.plot(t, st["lo_robot"], "k--", lw=0.7)
        ax.plot(t, st["hi_robot"], "k--", lw=0.7)
        plain_log_axis(ax)
        ax.set_title(f"{name} ({100 * st['summary'].get('robot_inside', math.nan):.0f}% in)",
                     fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.set_xlabel("time (s)", fontsize=8)
    for ax in list(axes.flat)[len(curves):]:
        ax.axis("off")
    fig.tight_layout()
    save_figure(fig, path, dpi=80, bbox_inches=None)


def plot_step_times(path: Path, runs_dir: Path, names: list[str]) -> None:
    """Box plot of the filter step times (ms) of every stored run, per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = []
    for name in names:
        ms = []
        for f in sorted((runs_dir / name / VARIANT).glob("run_*.npz")):
            with np.load(f, allow_pickle=False) as z:
                if "step_ms" in z.files:
                    ms.append(z["step_ms"])
        data.append(np.concatenate(ms) if ms else np.zeros(1))
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(names)), 4))
    ax.boxplot(data, showfliers=False)
    ax.set_xticks(range(1, len(names) + 1), names, rotation=30, ha="right", fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("filter step (ms)")
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    save_figure(fig, path, dpi=80, bbox_inches=None)
