"""``cml nees``: Monte Carlo consistency (NEES) study of a scenario for several filter variants.

``cml nees SCENARIO --runs N --variants ideal,standard,fej --out DIR [--workers K]
[--scheduler tcp://HOST:PORT]`` runs ``N`` seeded simulations of the scenario per variant
(every variant of run ``i`` sees the same noise: the seeds derive from one master seed and
the simulator draws all its noise from streams spawned from the run's seed) and writes, in
``DIR``:

* ``runs/`` -- one file per (variant, run): rerunning the same command resumes a sweep;
* ``nees.json`` -- per-step arrays and summaries per variant (:func:`cmlkernel.montecarlo.
  variant_statistics`), failed runs with their seeds and errors;
* ``nees.png`` -- robot, position and landmark ANEES over time with the chi-square bounds;
* ``errors.png`` -- RMS position and heading errors with the filter's mean 2-sigma;
* ``report.md`` -- the figures and a table.

A variant is a linearization (``ideal``, ``standard``, ``fej``), optionally joined with
``+`` to an association method (``standard+jcbb``).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import resource
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.association import AssociationMethod
from cmlkernel.config import save_yaml, to_mapping
from cmlkernel.ekf import Linearization
from cmlkernel.errors import ConfigError
from cmlkernel.metrics import ate_rmse
from cmlkernel.montecarlo import (
    ResultStore,
    SweepConfig,
    SweepInterrupted,
    SweepResult,
    Task,
    make_tasks,
    run_sweep,
    sweep_statistics,
)
from cmlkernel.outputs import atomic_write, safe_name, save_figure, staged_outputs, write_json
from cmlkernel.pipeline import Cml, StepReport, StepTruth
from sensors.sim.limits import add_force_option, check_resources, check_runs, check_seed
from sensors.sim.scenario import Scenario, load_scenario

Array = NDArray[np.float64]

DEFAULT_VARIANTS = "ideal,standard,fej"


# ---- variants ----------------------------------------------------------------------------
def parse_variant(name: str) -> dict[str, Any]:
    """Filter overrides of a variant name: ``+``-separated linearization and association
    method names, e.g. ``fej`` or ``standard+jcbb``. Raises :class:`ConfigError` naming the
    unknown part."""
    lins = {v.value for v in Linearization}
    assocs = {a.value for a in AssociationMethod}
    out: dict[str, Any] = {}
    for part in name.split("+"):
        if part in lins and "linearization" not in out:
            out["linearization"] = Linearization(part)
        elif part in assocs and "association" not in out:
            out["association"] = part
        else:
            raise ConfigError(f"unknown or repeated part {part!r} in variant {name!r} "
                              f"(linearizations: {', '.join(sorted(lins))}; association: "
                              f"{', '.join(sorted(assocs))})", "variants")
    return out


def parse_variants(text: str) -> list[str]:
    """Comma-separated variant names, each validated by :func:`parse_variant`."""
    names = [v.strip() for v in text.split(",") if v.strip()]
    if not names:
        raise ConfigError("at least one variant is needed", "variants")
    for v in names:
        parse_variant(v)
    return names


def variant_scenario(scenario: Scenario, variant: str, seed: int) -> Scenario:
    """A copy of ``scenario`` with the run's ``seed`` and the variant's filter options."""
    sc = copy.deepcopy(scenario)
    sc.seed = int(seed)
    sc.filter = dataclasses.replace(sc.filter, **parse_variant(variant))
    return sc


# ---- one run -----------------------------------------------------------------------------
class LandmarkNees:
    """``on_step`` hook of :func:`sensors.sim.run.simulate`: after each step, the mean
    2-dof NEES of the mapped point features that have a true position."""

    def __init__(self, steps: int):
        self.mean = np.full(steps + 1, np.nan)
        self.count = np.zeros(steps + 1)
        self._truth: dict[int, Array | None] = {}

    def __call__(self, k: int, cml: Cml, report: StepReport, truth: StepTruth) -> None:
        s = cml.state
        idx, tru = [], []
        for e in s.features():
            if e.ftype != "point":
                continue
            if e.id not in self._truth:
                t = truth.feature(e)
                self._truth[e.id] = None if t is None else np.asarray(t, dtype=float)[:2]
            t = self._truth[e.id]
            if t is not None:
                idx.append(e.offset)
                tru.append(t)
        if not idx or k >= self.mean.size:
            return
        i = np.asarray(idx)
        X = s.mean[np.stack([i, i + 1], 1)]  # (L, 2)
        a, b, d = s.cov[i, i], s.cov[i, i + 1], s.cov[i + 1, i + 1]
        if cml.local_maps is not None:
            # the local map's points in the map frame: through its base, independent of it
            base, Pb = cml.local_maps.base()
            X, Jp, Jx = geo.transform_point(base, X, jacobians=True)
            Pl = np.stack([np.stack([a, b], -1), np.stack([b, d], -1)], -2)  # (L, 2, 2)
            Pg = Jp @ Pb @ np.swapaxes(Jp, 1, 2) + Jx @ Pl @ np.swapaxes(Jx, 1, 2)
            a, b, d = Pg[:, 0, 0], Pg[:, 0, 1], Pg[:, 1, 1]
        err = X - np.asarray(tru)
        det = a * d - b * b
        ok = det > 0
        if not ok.any():
            return
        # e^T P^-1 e of each 2x2 block in closed form
        q = (d * err[:, 0] ** 2 - 2 * b * err[:, 0] * err[:, 1]
             + a * err[:, 1] ** 2)[ok] / det[ok]
        self.mean[k] = float(np.mean(q))
        self.count[k] = q.size


def position_nees(error: Array, cov: Array) -> Array:
    """2-dof NEES of the position part of pose errors ``(K, 3)`` with covariances
    ``(K, 3, 3)``; NaN where the 2x2 block is not positive definite."""
    a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    det = a * d - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        q = (d * error[:, 0] ** 2 - 2 * b * error[:, 0] * error[:, 1]
             + a * error[:, 1] ** 2) / det
    # a numerically singular block (the anchored start) makes the statistic meaningless
    tiny = det <= 1e-18 * np.maximum(a * d, 1e-300)
    q[tiny | ~np.isfinite(q)] = np.nan
    return q


@dataclass
class ScenarioRun:
    """The picklable run function of a scenario sweep: ``run(task) -> per-run arrays``
    (:data:`cmlkernel.montecarlo.RUN_ARRAYS`). ``max_steps`` caps every run."""

    scenario: Scenario
    max_steps: int | None = None

    def __call__(self, task: Task) -> dict[str, Any]:
        res, hook = self.simulate(task)
        return self.arrays(res, hook)

    def simulate(self, task: Task) -> tuple[Any, LandmarkNees]:
        """The task's simulation (:class:`sensors.sim.run.SimulationResult`) and its
        landmark NEES."""
        import features  # noqa: F401 - registers the built-in feature types in the worker
        from sensors.sim.run import simulate
        from sensors.sim.trajectory import generate

        sc = variant_scenario(self.scenario, task.variant, task.seed)
        steps = generate(sc.trajectory).steps
        if self.max_steps is not None:
            steps = min(steps, self.max_steps)
        hook = LandmarkNees(steps)
        res = simulate(sc, record=False, keep_cml=False, max_steps=self.max_steps, on_step=hook)
        return res, hook

    def arrays(self, res: Any, hook: LandmarkNees) -> dict[str, Any]:
        """The per-run arrays of a finished simulation."""
        truth = res.trajectory.poses[: res.estimate.shape[0]]
        err = geo.pose_difference(res.estimate, truth)
        assoc = res.association.as_dict()
        nis = np.asarray(res.nis, dtype=float).reshape(-1, 3)
        return {
            "robot_nees": res.robot_nees,
            "position_nees": position_nees(err, res.covariance),
            "landmark_nees": hook.mean,
            "landmark_count": hook.count,
            "error": err,
            "cov_diag": np.diagonal(res.covariance, axis1=1, axis2=2),
            "nis": nis,
            "association": np.array(list(assoc.values()), dtype=float),
            "association_names": np.array(list(assoc.keys())),
            "step_ms": res.step_ms,
            "ate_rmse_m": ate_rmse(res.estimate, truth),
            # ru_maxrss is in KiB on Linux: the worker's high-water mark after this run
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        }


def explicit_mapping(obj: Any) -> Any:
    """Plain data of a config without the fields left at their defaults (so a field added
    to the schema later, with a default, leaves the mapping unchanged)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out: dict[str, Any] = {}
        tn = getattr(type(obj), "type_name", None)
        if tn is not None:
            out["type"] = tn
        for f in dataclasses.fields(obj):
            if not f.init or f.name.startswith("_"):
                continue
            value = getattr(obj, f.name)
            if f.default is not dataclasses.MISSING:
                default = f.default
            elif f.default_factory is not dataclasses.MISSING:
                default = f.default_factory()
            else:
                default = dataclasses.MISSING
            if default is not dataclasses.MISSING and to_mapping(default) == to_mapping(value):
                continue
            out[f.name] = explicit_mapping(value)
        return out
    if isinstance(obj, (list, tuple)):
        return [explicit_mapping(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): explicit_mapping(v) for k, v in obj.items()}
    return to_mapping(obj)


def sweep_fingerprint(scenario: Scenario, master_seed: int,
                      max_steps: int | None) -> dict[str, Any]:
    """What identifies a sweep's stored runs (variants and run count may grow): the
    scenario's explicit settings, the master seed and the step cap."""
    return {"scenario": explicit_mapping(scenario), "master_seed": int(master_seed),
            "max_steps": max_steps, "kind": "scenario-nees"}


def run_scenario_sweep(
    scenario: Scenario,
    variants: Sequence[str],
    runs: int,
    store_dir: Path,
    config: SweepConfig,
    master_seed: int | None = None,
    max_steps: int | None = None,
    client: Any = None,
) -> SweepResult:
    """The sweep of ``runs`` runs of each variant (master seed: the scenario's unless
    given), stored in ``store_dir``."""
    seed = scenario.seed if master_seed is None else master_seed
    store = ResultStore(store_dir, sweep_fingerprint(scenario, seed, max_steps))
    tasks = make_tasks(list(variants), runs, seed)
    return run_sweep(ScenarioRun(scenario, max_steps), tasks, store, config, client=client)


# ---- command line ------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path, help="scenario file (YAML or TOML)")
    p.add_argument("--runs", type=int, default=50, help="Monte Carlo runs per variant (50)")
    p.add_argument("--variants", default=DEFAULT_VARIANTS,
                   help=f"comma-separated variants ({DEFAULT_VARIANTS}); a variant is a "
                   "linearization, optionally +association (standard+jcbb)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default out/nees/<name>)")
    p.add_argument("--workers", type=int, default=1, help="local worker processes (1)")
    p.add_argument("--scheduler", default=None,
                   help="Dask scheduler address tcp://HOST:PORT (needs the 'dask' extra)")
    p.add_argument("--seed", type=int, default=None,
                   help="master seed of the run seeds (default: the scenario's seed)")
    p.add_argument("--max-steps", type=int, default=None, help="cap the steps of every run")
    p.add_argument("--probability", type=float, default=0.95,
                   help="probability of the chi-square bounds (0.95)")
    p.add_argument("--retry-failed", action="store_true", help="recompute failed runs")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_force_option(p)


def run(args: argparse.Namespace) -> int:
    if args.runs < 1:
        raise ConfigError(f"must be >= 1, got {args.runs}", "--runs")
    if args.max_steps is not None and args.max_steps < 1:
        raise ConfigError(f"must be >= 1, got {args.max_steps}", "--max-steps")
    if not 0 < args.probability < 1:
        raise ConfigError(f"must be in (0, 1), got {args.probability}", "--probability")
    check_seed(args.seed)
    variants = parse_variants(args.variants)
    check_runs(args.runs * len(variants), args.force, "--runs x variants")
    scenario = load_scenario(args.scenario)  # a bad file stops here, before any run
    check_resources(scenario, args.runs * len(variants), args.force, str(args.scenario),
                    args.max_steps)
    name = scenario.name or args.scenario.stem
    out = args.out or Path("out") / "nees" / safe_name(name)
    cfg = SweepConfig(workers=args.workers, scheduler=args.scheduler,
                      progress=not args.no_progress, retry_failed=args.retry_failed,
                      description=f"nees {name}")
    # finished runs are kept in place in out/runs (a later sweep reuses them); the report
    # is staged and replaces the previous one only when the sweep completes
    try:
        with staged_outputs(out, "nees", keep=("runs",), markers=("nees.json",)) as folder:
            result = run_scenario_sweep(scenario, variants, args.runs,
                                        folder.persistent("runs"), cfg, args.seed,
                                        args.max_steps)
            seed = scenario.seed if args.seed is None else args.seed
            save_yaml(scenario, folder.path / "scenario.yaml")
            stats = sweep_statistics(result, args.probability)
            meta = {
                "scenario": name, "scenario_file": str(args.scenario), "runs": args.runs,
                "variants": variants, "master_seed": seed, "max_steps": args.max_steps,
                "probability": args.probability, "dt": scenario.trajectory.dt,
                "executor": result.executor, "computed": result.computed, "reused": result.reused,
                "wall_s": result.wall_s, "runs_per_minute": result.runs_per_minute(),
                "command": command_line(args),
            }
            write_report(folder.path, meta, stats)
    except SweepInterrupted as e:  # the previous report stays
        print(f"cml nees: {e}", file=sys.stderr)
        return 130
    print(format_summary_table(stats))
    failed = sum(s["summary"]["failed"] for s in stats.values())
    print(f"{result.computed} runs computed, {result.reused} reused, {failed} failed "
          f"({result.wall_s:.1f} s, {result.executor}); outputs in {out}/")
    return 0


def command_line(args: argparse.Namespace) -> str:
    """The ``cml nees`` command that repeats (or resumes) this sweep."""
    parts = ["cml nees", str(args.scenario), f"--runs {args.runs}", f"--variants {args.variants}"]
    if args.out is not None:
        parts.append(f"--out {args.out}")
    parts.append(f"--workers {args.workers}")
    for flag, val in (("--scheduler", args.scheduler), ("--seed", args.seed),
                      ("--max-steps", args.max_steps)):
        if val is not None:
            parts.append(f"{flag} {val}")
    if args.probability != 0.95:
        parts.append(f"--probability {args.probability}")
    return " ".join(parts)


# ---- reports -----------------------------------------------------------------------------
def write_report(out: Path, meta: dict[str, Any], stats: dict[str, Any]) -> None:
    """``nees.json``, ``nees.png``, ``errors.png`` and ``report.md`` of a sweep."""
    plot_nees(out / "nees.png", stats, meta["dt"], meta["scenario"])
    plot_errors(out / "errors.png", stats, meta["dt"], meta["scenario"])
    per_variant = {}
    for v, s in stats.items():
        per_variant[v] = {"summary": s["summary"], "failures": s["failures"],
                          "per_step": {k: val for k, val in s.items()
                                       if k not in ("summary", "failures")}}
    atomic_write(out / "report.md", report_markdown(meta, stats))
    write_json(out / "nees.json", {**meta, "variants": per_variant})


def _time_axis(n: int, dt: float) -> Array:
    return np.arange(n, dtype=np.float64) * dt


def plain_log_axis(ax: Any) -> None:
    """Log y axis labelled with plain numbers (1, 2, 3, 5, 10, ...)."""
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 3.0, 5.0)))
    fmt = ScalarFormatter()
    fmt.set_scientific(False)
    ax.yaxis.set_major_formatter(fmt)
    ax.yaxis.set_minor_formatter(NullFormatter())


def plot_nees(path: Path, stats: dict[str, Any], dt: float, title: str) -> None:
    """ANEES (robot 3 dof, position 2 dof, landmark 2 dof) over time, one line per variant,
    with the two-sided chi-square bounds (dashed) of the run count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("robot", "robot pose ANEES (3 dof)"), ("position", "position ANEES (2 dof)"),
              ("landmark", "landmark ANEES (2 dof, mean over mapped)")]
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 9), sharex=True)
    for ax, (q, label) in zip(axes, panels, strict=True):
        bounds_drawn = False
        for i, (v, s) in enumerate(stats.items()):
            a = s.get(f"anees_{q}")
            if a is None:
                continue
            t = _time_axis(a.size, dt)
            ax.plot(t, a, lw=0.8, color=f"C{i}",
                    label=f"{v} ({100 * s['summary'].get(f'{q}_inside', math.nan):.0f}% in)")
            if not bounds_drawn:
                ax.plot(t, s[f"lo_{q}"], "k--", lw=0.8, label="95% bounds")
                ax.plot(t, s[f"hi_{q}"], "k--", lw=0.8)
                bounds_drawn = True
        plain_log_axis(ax)
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    axes[-1].set_xlabel("time (s)")
    runs = next(iter(stats.values()))["summary"].get("runs", 0)
    fig.suptitle(f"{title}: ANEES over {runs} runs")
    fig.tight_layout()
    save_figure(fig, path, dpi=72, bbox_inches=None)


def plot_errors(path: Path, stats: dict[str, Any], dt: float, title: str) -> None:
    """RMS position and heading errors across runs (solid) with the filter's mean 2-sigma
    (dashed), one colour per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    for i, (v, s) in enumerate(stats.items()):
        if "rms_position" not in s:
            continue
        t = _time_axis(s["rms_position"].size, dt)
        axes[0].plot(t, s["rms_position"], color=f"C{i}", lw=0.9, label=f"{v} RMS error")
        axes[0].plot(t, s["sigma2_position"], "--", color=f"C{i}", lw=0.9,
                     label=f"{v} filter 2-sigma")
        axes[1].plot(t, np.rad2deg(s["rms_heading"]), color=f"C{i}", lw=0.9)
        axes[1].plot(t, np.rad2deg(s["sigma2_heading"]), "--", color=f"C{i}", lw=0.9)
    axes[0].set_ylabel("position (m)")
    axes[1].set_ylabel("heading (deg)")
    axes[1].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8, ncol=2, loc="upper left")
    fig.suptitle(f"{title}: RMS errors (solid) and the filter's mean 2-sigma (dashed)")
    fig.tight_layout()
    save_figure(fig, path, dpi=72, bbox_inches=None)


def _pct(x: Any) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{100 * x:.1f}%"


def _num(x: Any, fmt: str = ".3g") -> str:
    return "-" if x is None or not np.isfinite(x) else format(x, fmt)


TABLE_COLUMNS = ("variant", "runs", "failed", "robot in", "robot above", "position in",
                 "landmark in", "NIS in", "mean ANEES", "final RMS pos (m)",
                 "final RMS hdg (deg)", "assoc. errors")


def table_rows(stats: dict[str, Any]) -> list[list[str]]:
    rows = []
    for v, s in stats.items():
        m = s["summary"]
        a = m.get("association", {})
        errors = (a.get("false_pairings", 0) + a.get("missed_pairings", 0)
                  + a.get("spurious_as_features", 0))
        rows.append([v, str(m.get("runs", 0)), str(m.get("failed", 0)),
                     _pct(m.get("robot_inside")), _pct(m.get("robot_above")),
                     _pct(m.get("position_inside")), _pct(m.get("landmark_inside")),
                     _pct(m.get("nis_inside")), _num(m.get("robot_anees_mean")),
                     _num(m.get("rms_position_final_m")),
                     _num(np.rad2deg(m.get("rms_heading_final_rad", math.nan))),
                     str(errors) if a else "-"])
    return rows


def format_summary_table(stats: dict[str, Any]) -> str:
    rows = [list(TABLE_COLUMNS)] + table_rows(stats)
    widths = [max(len(r[i]) for r in rows) for i in range(len(TABLE_COLUMNS))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def report_markdown(meta: dict[str, Any], stats: dict[str, Any]) -> str:
    """``report.md``: what ran, the table, the figures, failed runs."""
    first = next(iter(stats.values()))["summary"]
    rb = first.get("robot_bounds", [math.nan, math.nan])
    lines = [
        f"# Consistency of `{meta['scenario']}`", "",
        f"{meta['runs']} Monte Carlo runs per variant, master seed {meta['master_seed']}"
        + (f", at most {meta['max_steps']} steps" if meta.get("max_steps") else "")
        + f"; executor {meta['executor']} ({meta['computed']} runs computed, "
        f"{meta['reused']} reused, {meta['wall_s']:.0f} s).", "",
        f"Shares are of the steps whose ANEES lies inside the two-sided "
        f"{100 * meta['probability']:.0f}% chi-square bounds for the run count (robot, 3 dof: "
        f"[{rb[0]:.2f}, {rb[1]:.2f}]); *above* = optimistic (the filter claims more "
        "certainty than it has). NIS: per step, the sum of the runs' NIS over the sum of "
        "their dof against chi2(D)/D. Association errors: false + missed pairings + "
        "spurious features, all runs.", "",
        markdown_table(TABLE_COLUMNS, table_rows(stats)), "",
        "![ANEES over time](nees.png)", "",
        "![RMS errors and the filter's 2-sigma](errors.png)", "",
    ]
    failures = [(v, f) for v, s in stats.items() for f in s["failures"]]
    if failures:
        lines += ["## Failed runs", ""]
        lines += [f"- {v} run {f['index']} (seed {f['seed']}): {f['error']}"
                  for v, f in failures]
        lines.append("")
    lines += [f"Command: `{meta['command']}`", ""]
    return "\n".join(lines)
