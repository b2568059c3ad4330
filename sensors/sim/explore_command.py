"""``cml explore SCENARIO``: explore a scenario's path, then return home on the estimate.

Outputs in ``--out DIR`` (default ``out/<name>``): ``scenario.yaml`` (the resolved
scenario), ``trajectory.tum`` and ``trajectory_true.tum``, ``homing.png`` (map, markers,
roadmap, outbound and return paths, final pose against the start) and, last,
``homing.json`` (``true_final_error_m``, ``estimated_final_error_m``,
``final_heading_error_deg``, ``path_length_m``, ``duration_s``, ``markers``,
``people_refused``, ...) and ``summary.json`` (the filter's figures, the transient-feature
counts and the homing figures). ``--rerun FILE.rrd`` / ``--rerun-connect`` log the run for
the Rerun viewer (:mod:`cmlkernel.liveview`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cmlkernel import liveview
from cmlkernel.config import save_yaml
from cmlkernel.outputs import safe_name, staged_outputs, write_json, write_tum
from sensors.sim.limits import add_force_option, check_resources, check_seed
from sensors.sim.scenario import load_scenario


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path, help="scenario file (YAML or TOML)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default out/<name>)")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--progress", action="store_true", help="show a progress bar")
    p.add_argument("--no-plot", action="store_true", help="skip homing.png")
    add_force_option(p)
    liveview.add_options(p)


def run(args: argparse.Namespace) -> int:
    from sensors.sim.explore import explore
    from sensors.sim.explore_plot import plot_homing
    from sensors.sim.live import explore_hook

    check_seed(args.seed)
    sc = load_scenario(args.scenario)
    if args.seed is not None:
        sc.seed = args.seed
    check_resources(sc, force=args.force, source=str(args.scenario))
    out = args.out or Path("out") / safe_name(sc.name or args.scenario.stem)
    view = liveview.from_args(args, "cml explore")
    with staged_outputs(out, "explore", markers=("homing.json", "summary.json")) as folder:
        stage = folder.path
        save_yaml(sc, stage / "scenario.yaml")
        hook = None if view is None else explore_hook(view)
        with liveview.recording(view):
            res = explore(sc, progress=args.progress, on_step=hook)
        write_tum(stage / "trajectory.tum", res.times, res.estimate)
        write_tum(stage / "trajectory_true.tum", res.times, res.truth)
        if not args.no_plot:
            plot_homing(stage / "homing.png", res)
        write_json(stage / "homing.json", res.homing)
        write_json(stage / "summary.json", res.summary)
    h = res.homing
    for k in ("true_final_error_m", "estimated_final_error_m", "final_heading_error_deg",
              "path_length_m", "duration_s", "markers", "people_refused", "people_mapped",
              "real_time_factor"):
        v = h[k]
        print(f"  {k:<28} {v:.4g}" if isinstance(v, float) else f"  {k:<28} {v}")
    print(f"outputs in {out}/")
    return 0
