"""``cml demo`` and ``cml simulate``: run a scenario and write its outputs.

Outputs in ``--out DIR``: ``scenario.yaml`` (the resolved scenario, to repeat the run),
``trajectory.tum``, ``map.png``, ``record.jsonl`` (the run record, for cross-checks) and,
last, ``summary.json``.
"""

from __future__ import annotations

import argparse
from importlib import resources
from pathlib import Path
from typing import Any

from cmlkernel import liveview
from cmlkernel.config import save_yaml
from cmlkernel.outputs import plot_map, safe_name, staged_outputs, write_json, write_tum
from cmlkernel.smoothing_command import add_options as add_smoothing_options
from cmlkernel.smoothing_command import require_check
from cmlkernel.smoothing_command import simulation_hook as smoothing_hook
from sensors.sim.limits import add_force_option, check_resources, check_seed
from sensors.sim.scenario import Scenario, load_scenario

DEMO = "demo.yaml"


def demo_scenario() -> Scenario:
    """The built-in demo scenario (a 200 m loop with 100 point landmarks)."""
    ref = resources.files("sensors.sim") / "scenarios" / DEMO
    with resources.as_file(ref) as path:
        return load_scenario(path)


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    _common(p)


def add_simulate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path, help="scenario file (YAML or TOML)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default out/<name>)")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    _common(p)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--progress", action="store_true", help="show a progress bar")
    p.add_argument("--no-plot", action="store_true", help="skip map.png")
    add_force_option(p)
    p.add_argument("--smoothing-check", action="store_true",
                   help="cross-check the run with GTSAM smoothing (smoothing.json)")
    add_smoothing_options(p)
    liveview.add_options(p)


def run_demo(args: argparse.Namespace) -> int:
    return _run(demo_scenario(), args.out, args)


def run_simulate(args: argparse.Namespace) -> int:
    check_seed(args.seed)
    sc = load_scenario(args.scenario)
    if args.seed is not None:
        sc.seed = args.seed
    out = args.out or Path("out") / safe_name(sc.name or args.scenario.stem)
    return _run(sc, out, args, source=str(args.scenario))


def _run(sc: Scenario, out: Path, args: argparse.Namespace, source: str | None = None) -> int:
    from sensors.sim.run import simulate

    require_check(args)
    check_resources(sc, force=args.force, source=source)
    view = liveview.from_args(args, f"cml {getattr(args, 'command', None) or 'simulate'}")
    with staged_outputs(out, args.command) as folder:
        stage = folder.path
        save_yaml(sc, stage / "scenario.yaml")
        if view is None:
            res = simulate(sc, progress=args.progress)
        else:
            from sensors.sim.live import simulate_hooks

            on_sensors, on_step = simulate_hooks(view)
            with liveview.recording(view):
                res = simulate(sc, progress=args.progress, on_step=on_step,
                               on_sensors=on_sensors)
        summary = res.summary()
        write_outputs(res, stage, plot=not args.no_plot)
        for hook in POST_RUN_HOOKS:
            summary.update(hook(res, stage, args) or {})
        write_json(stage / "summary.json", summary)
    print(format_table(summary))
    print(f"outputs in {out}/")
    return 0


#: ``hook(result, out_dir, args) -> extra summary entries``, run after each simulation
#: (for example the smoothing cross-check).
POST_RUN_HOOKS: list[Any] = [smoothing_hook]


def write_outputs(res: Any, out: Path, plot: bool = True) -> None:
    """Trajectory, run record and map plot of a :class:`SimulationResult`."""
    write_tum(out / "trajectory.tum", res.times, res.estimate)
    write_tum(out / "trajectory_true.tum", res.times, res.trajectory.poses[: res.times.size])
    if res.cml is not None and res.cml.record is not None:
        res.cml.record.save(out / "record.jsonl")
    if plot:
        plot_map(out / "map.png", est_traj=res.estimate,
                 true_traj=res.trajectory.poses[: res.times.size], features=res.features,
                 true_points=res.world.landmarks, true_segments=res.world.walls,
                 title=res.scenario.name or "cml")


def format_table(summary: dict[str, Any]) -> str:
    """A short two-column table of the main figures."""
    keys = ["steps", "n_features_true", "n_features_mapped", "ate_rmse_m",
            "final_position_error_m", "heading_rmse_rad", "robot_nees_mean",
            "robot_nees_fraction_in_95", "landmark_nees_mean", "step_ms_median", "step_ms_p95"]
    rows = []
    for k in keys:
        v = summary.get(k)
        rows.append(f"  {k:<28} {v:.4g}" if isinstance(v, float) else f"  {k:<28} {v}")
    assoc = summary.get("association")
    if isinstance(assoc, dict):
        counts = ", ".join(f"{k}={v}" for k, v in assoc.items())
        rows.append(f"  {'association':<28} {counts}")
    return "\n".join(rows)
