"""``cml bench --suite stress``: the generated stress suite (:mod:`sensors.sim.stress`).

``cml bench --suite stress [--seeds N] [--workers K] [--out DIR] [--families a,b]
[--max-steps S] [--scenarios FOLDER] [--quick]`` runs every family of ``FOLDER`` (default
``benchmarks/scenarios/stress``) over ``N`` seeds (50) and writes, in ``DIR`` (default
``benchmarks/results/stress-<date>``):

* ``stress.json`` -- per family: the figures of :func:`sensors.sim.stress.family_scores`,
  every seed's row and every divergence with the command that reproduces it;
* ``stress.md`` -- one table row per family, the divergences, the figures;
* ``<family>.png`` -- one figure per family: ANEES of the standard and ideal EKF over
  time with the bounds, ATE against the known-association ATE per seed, features mapped
  per landmark seen, and each run's robot-NEES share in bound;
* ``runs/<family>/`` -- the stored runs (a rerun resumes).

``--quick`` runs 3 seeds of at most 300 steps. Every family file is validated before
the first run.
"""

from __future__ import annotations

import argparse
import datetime
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cmlkernel.errors import ConfigError
from cmlkernel.montecarlo import SweepConfig, SweepInterrupted, sweep_statistics
from cmlkernel.outputs import atomic_write, write_json
from sensors.sim.nees_command import markdown_table, plain_log_axis
from sensors.sim.stress import (
    DEFAULT_SEEDS,
    DIVERGED_ATE_M,
    DIVERGED_NEES_SHARE,
    Family,
    family_scores,
    load_families,
    run_family,
)

DEFAULT_FOLDER = Path("benchmarks/scenarios/stress")
#: ``--quick``: seeds per family and steps per run
QUICK_SEEDS = 3
QUICK_MAX_STEPS = 300


def run_stress(args: argparse.Namespace) -> int:
    """The suite for the parsed ``cml bench`` arguments."""
    if args.runs is not None:
        raise ConfigError("not with --suite stress (give --seeds)", "--runs")
    quick = bool(getattr(args, "quick", False))
    seeds = (QUICK_SEEDS if quick else DEFAULT_SEEDS) if args.seeds is None else args.seeds
    if quick and args.max_steps is None:
        args.max_steps = QUICK_MAX_STEPS
    if seeds < 1:
        raise ConfigError(f"must be >= 1, got {seeds}", "--seeds")
    if args.max_steps is not None and args.max_steps < 1:
        raise ConfigError(f"must be >= 1, got {args.max_steps}", "--max-steps")
    names = [n.strip() for n in (args.families or "").split(",") if n.strip()]
    families = load_families(args.scenarios or DEFAULT_FOLDER, names or None)
    out = args.out or Path("benchmarks") / "results" / f"stress-{datetime.date.today()}"
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    for fam in families:
        cfg = SweepConfig(workers=args.workers, scheduler=args.scheduler,
                          progress=not args.no_progress, description=f"stress {fam.name}")
        try:
            res = run_family(fam, seeds, out / "runs" / fam.name, cfg, args.max_steps)
        except SweepInterrupted as e:
            print(f"cml bench: {e}", file=sys.stderr)
            return 130
        scores = family_scores(fam, res)
        scores["wall_s"] = res.wall_s
        rows.append(scores)
        plot_family(out / f"{fam.name}.png", fam, res, scores)
        print(f"  {fam.name}: {format_row(scores)}", flush=True)
    meta = {"date": datetime.date.today().isoformat(), "seeds": seeds,
            "max_steps": args.max_steps, "workers": args.workers,
            "diverged_ate_m": DIVERGED_ATE_M, "diverged_nees_share": DIVERGED_NEES_SHARE,
            "command": command_line(args, seeds)}
    write_json(out / "stress.json", {**meta, "families": rows})
    atomic_write(out / "stress.md", stress_markdown(meta, rows))
    print(f"outputs in {out}/")
    return 0


def command_line(args: argparse.Namespace, seeds: int) -> str:
    parts = ["cml bench --suite stress", f"--seeds {seeds}"]
    if getattr(args, "quick", False):
        parts.append("--quick")
    if args.families:
        parts.append(f"--families {args.families}")
    if args.max_steps is not None:
        parts.append(f"--max-steps {args.max_steps}")
    if args.scenarios is not None:
        parts.append(f"--scenarios {args.scenarios}")
    return " ".join(parts)


def _p(x: Any) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{100 * x:.1f}%"


def _g(x: Any, fmt: str = ".3f") -> str:
    return "-" if x is None or not np.isfinite(x) else format(x, fmt)


HEADER = ("family", "seeds", "variant", "false pairings (rate), runs with any",
          "delayed batch false", "runs with a duplicate", "mapped / seen (min-max)",
          "mapped within 5%", "ATE median (m)", "ATE / known: median, in 1.2x",
          "NEES share median", "diverged", "standard EKF ANEES in (mean)",
          "ideal EKF ANEES in (mean)")


def _cells(r: dict[str, Any]) -> list[str]:
    k, i = r["known"], r["ideal"]
    return [r["family"], str(r["seeds"]), r["variant"],
            f"{r['false_pairings']} of {r['pairings']} ({_p(r['false_pairing_rate'])}), "
            f"{r['runs_with_false_pairings']}",
            f"{r.get('batch_false_pairings', 0)} of {r.get('batch_pairings', 0)}",
            str(r.get("runs_with_duplicates", 0)),
            f"{_g(r['mapped_ratio_median'], '.2f')} ({_g(r['mapped_ratio_min'], '.2f')}-"
            f"{_g(r['mapped_ratio_max'], '.2f')})",
            _p(r["runs_mapped_within_5pct"]), _g(r["ate_median_m"]),
            f"{_g(r['ate_ratio_median'], '.2f')}, {_p(r['runs_ate_within_1.2x'])}",
            _p(r["robot_nees_share_median"]), str(len(r["divergences"])),
            f"{_p(k['inside'])} ({_g(k['anees_mean'], '.2f')})",
            f"{_p(i['inside'])} ({_g(i['anees_mean'], '.2f')})"]


def format_row(r: dict[str, Any]) -> str:
    return ", ".join(f"{h} {c}" for h, c in zip(HEADER[1:], _cells(r)[1:], strict=True))


def stress_markdown(meta: dict[str, Any], rows: list[dict[str, Any]]) -> str:
    lines = [
        f"# Stress suite, {meta['date']}", "",
        f"`{meta['command']}`: {meta['seeds']} seeds per family"
        + (f", at most {meta['max_steps']} steps" if meta["max_steps"] else "") + ".",
        "False pairings: of the family's own association, against the true feature each "
        "mapped feature represents over the run (most of its support; a duplicate's "
        "pairings and a clutter-born feature's are false); delayed batch: the buffered "
        "measurements a delayed initializer paired with its new features, scored alike. "
        "Mapped / seen: features in the final map per landmark some sensor had in range and "
        "view. ATE / known: the run's ATE over the known-association ATE of the same seed. "
        "NEES share: per run, the share of steps whose robot NEES is inside its 95% bound. "
        f"Diverged: ATE > {meta['diverged_ate_m']} m or NEES share < "
        f"{meta['diverged_nees_share']} (any variant). ANEES in: share of steps whose robot "
        "ANEES over the seeds is inside the two-sided 95% bounds (standard: standard EKF, "
        "known association; ideal: Jacobians at the truth).", "",
        markdown_table(HEADER, [_cells(r) for r in rows]), ""]
    div = [(r["family"], d) for r in rows for d in r["divergences"]]
    if div:
        lines += ["## Divergences", "",
                  markdown_table(("family", "variant", "seed", "ATE (m)", "NEES share",
                                  "reproduce"),
                                 [[f, d["variant"], str(d["seed"]), _g(d["ate_m"]),
                                   _p(d["robot_nees_share"]), f"`{d['reproduce']}`"]
                                  for f, d in div]), ""]
    lines += [f"![{r['family']}]({r['family']}.png)" for r in rows]
    return "\n".join(lines) + "\n"


def plot_family(path: Path, family: Family, result: Any, scores: dict[str, Any]) -> None:
    """One figure per family: ANEES with bounds (standard and ideal, known association),
    ATE against the known-association ATE per seed, features mapped per landmark seen,
    per-run NEES share in bound."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cmlkernel.outputs import save_figure

    stats = sweep_statistics(result)
    dt = family.scenario.trajectory.dt
    fig, ax = plt.subplots(2, 2, figsize=(11, 7))
    a = ax[0, 0]
    for role, color in (("known", "C0"), ("ideal", "C2")):
        st = stats.get(scores[role]["variant"], {})
        if "anees_robot" not in st:
            continue
        t = np.arange(st["anees_robot"].size) * dt
        a.plot(t, st["anees_robot"], color=color, lw=0.7,
               label=f"{'standard' if role == 'known' else 'ideal'} "
                     f"({_p(scores[role]['inside'])} in)")
        a.plot(t, st["lo_robot"], "k--", lw=0.6)
        a.plot(t, st["hi_robot"], "k--", lw=0.6)
    plain_log_axis(a)
    a.set_xlabel("time (s)")
    a.set_ylabel("robot ANEES (3 dof)")
    if a.get_legend_handles_labels()[0]:
        a.legend(fontsize=8)
    per = scores["per_seed"]
    a = ax[0, 1]
    x = np.array([p["ate_known_m"] for p in per])
    y = np.array([p["ate_m"] for p in per])
    div = np.array([p["diverged"] for p in per], dtype=bool)
    a.scatter(x[~div], y[~div], s=12, label="run")
    a.scatter(x[div], y[div], s=16, color="C3", label="diverged")
    hi = float(np.nanmax(np.concatenate([x, y, [1e-3]])))
    a.plot([0, hi], [0, hi], "k-", lw=0.6)
    a.plot([0, hi], [0, 1.2 * hi], "k:", lw=0.6, label="1.2x")
    a.set_xlabel("ATE, known association (m)")
    a.set_ylabel(f"ATE, {scores['variant']} (m)")
    a.legend(fontsize=8)
    a = ax[1, 0]
    a.hist([p["mapped_ratio"] for p in per if math.isfinite(p["mapped_ratio"])], bins=20)
    a.axvspan(0.95, 1.05, color="C2", alpha=0.2)
    a.set_xlabel("features mapped / landmarks seen")
    a.set_ylabel("runs")
    a = ax[1, 1]
    a.hist([p["robot_nees_share"] for p in per if math.isfinite(p["robot_nees_share"])],
           bins=20, range=(0, 1))
    a.axvline(DIVERGED_NEES_SHARE, color="C3", lw=0.8)
    a.set_xlabel("share of steps with robot NEES inside the 95% bound")
    a.set_ylabel("runs")
    fig.suptitle(f"{family.name}: {scores['seeds']} seeds, "
                 f"{scores['false_pairings']} false pairings, "
                 f"{len(scores['divergences'])} diverged", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=80)
    plt.close(fig)
