"""``cml regions SCENARIO.yaml``: build the stochastic obstacle-region map of a scenario.

Loads an ordinary scenario (:func:`sensors.sim.scenario.load_scenario`; it needs a
``{type: laser, ...}`` sensor and may set the ``regions`` key,
:class:`sensors.regions_config.RegionsConfig`), simulates its laser in its quasi-static
world and builds the region map of paper 000 along the true trajectory (``--mode map``)
or the one CML estimates with region features (``--mode cml``). Outputs in ``--out DIR``
(default ``out/<name>``): ``scenario.yaml`` (the resolved scenario, its ``regions`` key
with the options of the command line), ``regions.json``, ``changes.json`` (the change
log), ``regions.png`` and, last, ``summary.json`` (change counts, how each world change was
detected, deletions of regions still present and visible, timing, ATE in ``cml`` mode).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from cmlkernel.config import save_yaml
from cmlkernel.errors import ConfigError
from cmlkernel.outputs import safe_name, staged_outputs, write_json
from sensors import regions_run
from sensors.region_outputs import plot_regions, write_changes, write_regions
from sensors.regions_config import RegionMode
from sensors.regions_eval import DeletionAudit, change_detection
from sensors.sim.limits import add_force_option, check_resources, check_seed
from sensors.sim.scenario import load_scenario


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path,
                   help="scenario file (YAML or TOML) with a laser sensor")
    p.add_argument("--out", type=Path, default=None, help="output folder (default out/<name>)")
    p.add_argument("--mode", choices=[m.value for m in RegionMode], default=None,
                   help="map: along the true trajectory; cml: along the CML estimate with "
                   "region features (default: the scenario's regions.mode)")
    p.add_argument("--d-th", type=float, default=None, help="override D_th (m)")
    p.add_argument("--n-l", type=int, default=None, help="override n_l (points)")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--progress", action="store_true", help="show a progress bar")
    p.add_argument("--no-plot", action="store_true", help="skip regions.png")
    add_force_option(p)


def run(args: argparse.Namespace) -> int:
    """Run ``cml regions`` (the module must not export another ``run_regions``: the CLI
    dispatches to ``run_<command>`` first)."""
    check_seed(args.seed)
    sc = load_scenario(args.scenario)
    if args.seed is not None:
        sc.seed = args.seed
    check_resources(sc, force=args.force, source=str(args.scenario))
    try:  # refuse a scenario without a laser before any output
        regions_run.laser_sensor(sc)
    except ConfigError as e:
        raise ConfigError(e.message, e.key, str(args.scenario)) from None
    base = regions_run.regions_config(sc)
    mode = RegionMode(args.mode) if args.mode else base.mode
    cfg = dataclasses.replace(base, mode=mode,
                              d_th=base.d_th if args.d_th is None else args.d_th,
                              n_l=base.n_l if args.n_l is None else args.n_l)
    sc.regions = cfg
    out = args.out or Path("out") / safe_name(sc.name or args.scenario.stem)
    with staged_outputs(out, "regions") as folder:
        stage = folder.path
        save_yaml(sc, stage / "scenario.yaml")
        audit = DeletionAudit()
        res = regions_run.run_regions(sc, mode, progress=args.progress, on_scan=audit)
        write_regions(stage / "regions.json", res.map, cfg.draw)
        write_changes(stage / "changes.json", res.map.changes)
        if not args.no_plot:
            title = (f"{sc.name or args.scenario.stem} ({mode.value}): {len(res.map)} regions, "
                     f"D_th = {cfg.d_th:g} m, n_l = {cfg.n_l}")
            plot_regions(stage / "regions.png", res.map, res.world.segments,
                         res.initial_segments, res.trajectory.poses,
                         res.estimate if mode is RegionMode.CML else None, cfg.draw, title)
        summary = res.summary()
        checks = change_detection(res.map, res.world_changes, res.world, res.initial_segments)
        summary["change_detection"] = [
            {"step": c.step, "action": c.change.action.value, "id": c.change.id,
             "detected": c.detected, **c.detail} for c in checks]
        summary["deletions"] = audit.deletions
        summary["deletions_of_present_visible_regions"] = len(audit.false)
        write_json(stage / "summary.json", summary)
    kinds = ", ".join(f"{k} {v}" for k, v in sorted(summary["changes"].items()))
    print(f"{summary['n_regions']} regions from {summary['scans']} scans; changes: {kinds}")
    for c in checks:
        print(f"  world change at step {c.step}: {c.change.action.value} {c.change.id}: "
              f"{'detected' if c.detected else 'NOT detected'}")
    if mode is RegionMode.CML:
        print(f"  ATE {summary['ate_rmse_m']:.3f} m (odometry {summary['ate_rmse_odometry_m']:.3f}"
              f" m), {summary['n_region_features']} region features")
    print(f"outputs in {out}/")
    return 0
