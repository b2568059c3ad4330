"""``cml scanmatch LOG``: the scan-matching baseline of paper 002 on a CARMEN or URG log.

``cml scanmatch LOG [--method dt-simplex | icp] [--icp-variant point-to-line |
point-to-point] [--no-prediction] [--compare] [--config FILE] [--stride N] [--max-scans N]
[--out DIR]``

Outputs in ``--out`` (default ``out/scanmatch/<log name>``):

- ``summary.json``: ``rpe_trans_m``, ``rpe_rot_deg`` (relative pose errors against the
  log's reference poses, :func:`cmlkernel.metrics.relative_pose_errors`, scan pairs 1-10 s
  apart; null without reference), ``scan_ms_median`` (wall time per scan), the refused
  matches by reason, and more. With ``--compare`` the same fields per run under
  ``methods: {odometry, icp, dt_simplex, dt_simplex_no_prediction}``;
- ``map.png``: the global occupancy grid of the (DT-simplex, with ``--compare``) run;
- ``trajectory.tum``: its trajectory (with ``--compare`` also ``trajectory_<run>.tum``);
- with ``--compare``: ``comparison.md`` (one table) and ``overlay.png`` (every run's
  trajectory and the reference over the map: the paper's Figs. 10-12 in one plot);
- ``config.yaml``: the resolved configuration.

The odometry every run starts from is the log's own: for CARMEN, the increments between
successive ``ODOM`` lines (the corrected logs re-base the odometry frame on the corrected
pose after each scan, so the increments between two scans are the raw wheel odometry
over that interval, not the corrected motion); for the URG rover, its encoder ticks.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass, replace
from enum import Enum, unique
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.config import from_mapping, read_mapping, save_yaml
from cmlkernel.errors import ConfigError, DataFormatError
from cmlkernel.metrics import relative_pose_errors
from cmlkernel.outputs import (
    atomic_write,
    safe_name,
    save_figure,
    staged_outputs,
    write_json,
    write_tum,
)
from cmlkernel.types import GroundTruth, Odometry
from sensors.laser import Scan
from sensors.scanmatch.evaluation import all_pair_errors, overlap_residuals
from sensors.scanmatch.grid import OccupancyGrid
from sensors.scanmatch.icp import IcpVariant
from sensors.scanmatch.prediction import PredictionMode
from sensors.scanmatch.slam import Method, ScanMatchConfig, ScanMatchSlam

Array = NDArray[np.float64]
log = logging.getLogger(__name__)

#: run names of ``--compare``, in table order
COMPARE_RUNS = ("odometry", "icp", "dt_simplex", "dt_simplex_no_prediction")


@unique
class LogFormat(str, Enum):
    """Log formats ``cml scanmatch`` reads."""

    AUTO = "auto"
    CARMEN = "carmen"
    URG = "urg"


@dataclass
class LogData:
    """A log held in memory for several runs.

    Attributes:
        path: the file.
        format: its format.
        scans: the scans used (one scanner), time-ordered.
        odometry: robot-frame odometry increment ending at each scan ``(n, 3)`` (zero for
            the first).
        reference: reference robot pose at each scan ``(n, 3)``, or None.
        reader_stats: the reader's counts of dropped readings.
    """

    path: Path
    format: LogFormat
    scans: list[Scan]
    odometry: Array
    reference: Array | None
    reader_stats: dict[str, Any]

    @property
    def times(self) -> Array:
        return np.array([s.time for s in self.scans])


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``cml scanmatch``."""
    p.add_argument("log", type=Path, help="CARMEN log (.log, .gz, .clf) or URG rover log (.dat)")
    p.add_argument("--format", choices=[f.value for f in LogFormat], default="auto",
                   help="log format (default: from the file)")
    p.add_argument("--method", choices=[Method.DT_SIMPLEX.value, Method.ICP.value,
                                        Method.ODOMETRY.value], default=None,
                   help="matcher (default dt-simplex, or the config's)")
    p.add_argument("--icp-variant", choices=[v.value for v in IcpVariant], default=None,
                   help="ICP error metric (default point-to-line)")
    p.add_argument("--no-prediction", action="store_true",
                   help="match without the overlap prediction (paper section 2.2)")
    p.add_argument("--compare", action="store_true",
                   help="run odometry, ICP, DT-simplex with and without prediction")
    p.add_argument("--config", type=Path, default=None,
                   help="YAML/TOML file of ScanMatchConfig values")
    p.add_argument("--sensor-id", default=None,
                   help="scanner to use when the log has several (default: the first seen)")
    p.add_argument("--max-scans", type=int, default=None, help="stop after this many scans")
    p.add_argument("--stride", type=int, default=1,
                   help="use every N-th scan (odometry composed over the skipped ones), e.g. "
                        "to match at the paper's slow sample rate")
    p.add_argument("--skip-bad-lines", action="store_true",
                   help="count malformed log lines instead of stopping")
    p.add_argument("--no-plot", action="store_true", help="skip map.png and overlay.png")
    p.add_argument("--progress", action="store_true", help="show a progress bar")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default out/scanmatch/<log name>)")


def detect_format(path: Path) -> LogFormat:
    """CARMEN or URG from the file name, else from the first data line."""
    name = path.name.lower()
    if name.endswith((".log", ".log.gz", ".clf", ".clf.gz")):
        return LogFormat.CARMEN
    if name.endswith((".dat", ".dat.gz")):
        return LogFormat.URG
    from sensors.logs.common import open_text

    with open_text(path) as fh:
        for lineno, line in enumerate(fh, 1):
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            if tok[0].isalpha() or tok[0].isupper():
                return LogFormat.CARMEN
            if tok[0].isdigit():
                return LogFormat.URG
            raise DataFormatError("cannot tell CARMEN from URG; pass --format", str(path), lineno)
    raise DataFormatError("empty log", str(path))


def load_log(path: Path, fmt: LogFormat = LogFormat.AUTO, sensor_id: str | None = None,
             max_scans: int | None = None, skip_bad_lines: bool = False,
             stride: int = 1) -> LogData:
    """Read a log into scans, per-scan odometry increments and reference poses.

    Odometry increments between the scans kept (every ``stride``-th of the chosen sensor)
    are composed; a reference pose counts for a scan when the reader gives it at the
    scan's time (CARMEN corrected logs).
    """
    if stride < 1:
        raise ConfigError(f"must be >= 1, got {stride}", key="--stride")
    if not path.exists():
        raise DataFormatError("no such file", str(path))
    if fmt is LogFormat.AUTO:
        fmt = detect_format(path)
    if fmt is LogFormat.CARMEN:
        from sensors.logs.carmen import CarmenReader

        reader: Any = CarmenReader(path, skip_bad_lines=skip_bad_lines)
    else:
        from sensors.logs.urg import UrgReader

        reader = UrgReader(path, skip_bad_lines=skip_bad_lines)
    scans: list[Scan] = []
    odo: list[Array] = []
    refs: list[Array | None] = []
    acc = np.zeros(3)
    seen = 0
    last_truth: GroundTruth | None = None
    for ev in reader:
        if isinstance(ev, Odometry):
            acc = geo.compose(acc, ev.delta)
        elif isinstance(ev, GroundTruth):
            last_truth = ev
        elif isinstance(ev, Scan):
            if sensor_id is None:
                sensor_id = ev.sensor_id
            if ev.sensor_id != sensor_id:
                continue
            seen += 1
            if (seen - 1) % stride:
                continue
            scans.append(ev)
            odo.append(acc if scans[1:] else np.zeros(3))
            acc = np.zeros(3)
            same = last_truth is not None and abs(last_truth.time - ev.time) < 1e-9
            refs.append(np.asarray(last_truth.pose, float) if same else None)  # type: ignore[union-attr]
            if max_scans is not None and len(scans) >= max_scans:
                break
    if len(scans) < 2:
        raise DataFormatError(f"{len(scans)} scans of sensor {sensor_id!r}: need at least 2",
                              str(path))
    have = [r is not None for r in refs]
    reference = np.array(refs, dtype=float) if all(have) else None
    if any(have) and not all(have):
        log.warning("%s: reference poses for %d of %d scans only: RPE not computed",
                    path, sum(have), len(have))
    return LogData(path, fmt, scans, np.array(odo), reference, reader.stats.as_dict())


def run_slam(data: LogData, config: ScanMatchConfig, progress: bool = False,
             label: str = "") -> ScanMatchSlam:
    """One run over the scans of ``data``, starting at the first reference pose (or 0)."""
    start = data.reference[0] if data.reference is not None else np.zeros(3)
    slam = ScanMatchSlam(config, initial_pose=start)
    items = zip(data.scans, data.odometry, strict=True)
    if progress:
        from tqdm import tqdm

        items = tqdm(items, total=len(data.scans), desc=label or config.method.value, unit="scan")
    for scan, u in items:
        slam.step(scan, u)
    return slam


def run_figures(data: LogData, slam: ScanMatchSlam) -> dict[str, Any]:
    """The summary fields of one run."""
    times, poses = slam.trajectory
    out: dict[str, Any] = {
        "method": slam.config.method.value,
        "prediction": slam.config.prediction.mode.value,
        "rpe_trans_m": None,
        "rpe_rot_deg": None,
        "scan_ms_median": 1e3 * float(np.median(slam.step_seconds)),
        "scan_ms_p90": 1e3 * float(np.percentile(slam.step_seconds, 90)),
        "n_scans": len(times),
        "matches": dict(sorted(slam.status_counts.items())),
        "refused_examples": [
            {"time": t, "status": s, "reason": r} for t, s, r in slam.reasons[:5]
        ],
    }
    if slam.config.method is Method.ICP:
        out["icp_variant"] = slam.config.icp.variant.value
    if data.reference is not None:
        tr, rot = relative_pose_errors(poses, data.reference, times)
        out["rpe_trans_m"] = float(np.mean(tr)) if tr.size else None
        out["rpe_rot_deg"] = float(np.rad2deg(np.mean(rot))) if rot.size else None
        out["rpe_trans_rmse_m"] = float(np.sqrt(np.mean(tr**2))) if tr.size else None
        out["rpe_pairs"] = int(tr.size)
        ta, ra = all_pair_errors(poses, data.reference, times)
        out["rpe_all_pairs_trans_m"] = float(np.mean(ta)) if ta.size else None
        out["rpe_all_pairs_rot_deg"] = float(np.rad2deg(np.mean(ra))) if ra.size else None
        out["rpe_all_pairs"] = int(ta.size)
    return out


def compare_configs(base: ScanMatchConfig) -> dict[str, ScanMatchConfig]:
    """The four runs of ``--compare`` derived from one configuration.

    ``icp`` and ``dt_simplex`` use the configured prediction (the field-of-view mode when
    the configuration switches it off); ``dt_simplex_no_prediction`` switches it off.
    """
    pred = base.prediction
    if pred.mode is PredictionMode.OFF:
        pred = replace(pred, mode=PredictionMode.FIELD_OF_VIEW)
    return {
        "odometry": replace(base, method=Method.ODOMETRY),
        "icp": replace(base, method=Method.ICP, prediction=pred),
        "dt_simplex": replace(base, method=Method.DT_SIMPLEX, prediction=pred),
        "dt_simplex_no_prediction": replace(
            base, method=Method.DT_SIMPLEX, prediction=replace(pred, mode=PredictionMode.OFF)
        ),
    }


def resolve_config(args: argparse.Namespace) -> ScanMatchConfig:
    """The configuration from ``--config`` and the command-line overrides."""
    cfg = ScanMatchConfig()
    if args.config is not None:
        try:
            cfg = from_mapping(ScanMatchConfig, read_mapping(args.config))
        except ConfigError as e:
            raise ConfigError(e.message, e.key, str(args.config)) from None
    if args.method is not None:
        cfg = replace(cfg, method=Method(args.method))
    if args.icp_variant is not None:
        cfg = replace(cfg, icp=replace(cfg.icp, variant=IcpVariant(args.icp_variant)))
    if args.no_prediction:
        cfg = replace(cfg, prediction=replace(cfg.prediction, mode=PredictionMode.OFF))
    return cfg


def run(args: argparse.Namespace) -> int:
    """Entry point of ``cml scanmatch``."""
    cfg = resolve_config(args)
    if args.max_scans is not None and args.max_scans < 2:
        raise ConfigError(f"must be >= 2, got {args.max_scans}", key="--max-scans")
    stem = args.log.name.split(".")[0]
    out: Path = args.out or Path("out") / "scanmatch" / safe_name(stem, "log")
    with staged_outputs(out, "scanmatch") as folder:
        write_run(args, cfg, folder.path)
    print(f"outputs in {out}/")
    return 0


def write_run(args: argparse.Namespace, cfg: ScanMatchConfig, out: Path) -> None:
    """Load the log, run the scan matcher(s) of ``cfg`` and write every output into
    ``out``."""
    t0 = time.perf_counter()
    data = load_log(args.log, LogFormat(args.format), args.sensor_id, args.max_scans,
                    args.skip_bad_lines, args.stride)
    load_s = time.perf_counter() - t0
    summary: dict[str, Any] = {
        "log": str(args.log),
        "format": data.format.value,
        "n_scans": len(data.scans),
        "stride": args.stride,
        "duration_s": float(data.times[-1] - data.times[0]),
        "reference": data.reference is not None,
        "odometry_source": (
            "CARMEN ODOM increments (raw odometry re-based after each corrected scan)"
            if data.format is LogFormat.CARMEN
            else "URG wheel encoder ticks"
        ),
        "reader": data.reader_stats,
        "load_s": load_s,
    }
    if args.compare:
        runs = {
            name: run_slam(data, c, args.progress, name)
            for name, c in compare_configs(cfg).items()
        }
        main_name = "dt_simplex" if cfg.method is not Method.ICP else "icp"
        save_yaml(compare_configs(cfg)[main_name], out / "config.yaml")
    else:
        runs = {"run": run_slam(data, cfg, args.progress)}
        main_name = "run"
        save_yaml(cfg, out / "config.yaml")
    figures = {name: run_figures(data, s) for name, s in runs.items()}
    points = [_robot_points(s, runs[main_name].config) for s in data.scans]
    residuals = overlap_residuals(points, data.times, {k: s.trajectory[1] for k, s in runs.items()})
    if data.reference is not None:
        residuals["reference"] = overlap_residuals(
            points, data.times, {"reference": data.reference})["reference"]
    for name, fig in figures.items():
        fig["overlap_residual_m"] = residuals[name]
    if args.compare:
        summary["methods"] = figures
        if "reference" in residuals:
            summary["reference_overlap_residual_m"] = residuals["reference"]
        for name, s in runs.items():
            t, p = s.trajectory
            write_tum(out / f"trajectory_{name}.tum", t, p)
        table = comparison_table(figures, data)
        atomic_write(out / "comparison.md", table)
        print(table)
    else:
        summary.update(figures["run"])
    main = runs[main_name]
    t, p = main.trajectory
    write_tum(out / "trajectory.tum", t, p)
    if not args.no_plot:
        grid = main.occupancy_grid()
        grid.save_png(str(out / "map.png"))
        if args.compare:
            plot_overlay(out / "overlay.png", grid, runs, data, main_name)
    summary["wall_s"] = time.perf_counter() - t0
    write_json(out / "summary.json", summary)
    if not args.compare:
        print(_one_line(summary))


def _robot_points(scan: Scan, cfg: ScanMatchConfig) -> Array:
    v = scan.valid.copy()  # type: ignore[union-attr]
    if cfg.max_valid_range is not None:
        v &= scan.ranges < cfg.max_valid_range
    a, r = scan.angles[v], scan.ranges[v]
    return geo.transform_point(scan.sensor, np.stack([r * np.cos(a), r * np.sin(a)], -1))


def _fmt(v: Any, digits: int = 3) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{digits}f}"


def comparison_table(figures: dict[str, dict[str, Any]], data: LogData) -> str:
    """One Markdown table of the runs of ``--compare``."""
    lines = [
        f"Scan matching on `{data.path.name}` ({len(data.scans)} scans, "
        f"{data.times[-1] - data.times[0]:.0f} s)",
        "",
        "| run | RPE trans (m) | RPE rot (deg) | all-pairs RPE (m) | overlap residual (m) "
        "| scan ms (median) | refused |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in COMPARE_RUNS:
        f = figures[name]
        refused = sum(v for k, v in f["matches"].items() if k not in ("ok", "odometry",
                                                                        "prediction_fallback"))
        lines.append(
            f"| {name} | {_fmt(f['rpe_trans_m'])} | {_fmt(f['rpe_rot_deg'], 2)} "
            f"| {_fmt(f.get('rpe_all_pairs_trans_m'))} | {_fmt(f['overlap_residual_m'], 4)} "
            f"| {_fmt(f['scan_ms_median'], 1)} | {refused} |"
        )
    return "\n".join(lines) + "\n"


def plot_overlay(path: Path, grid: OccupancyGrid, runs: dict[str, ScanMatchSlam],
                 data: LogData, map_run: str) -> None:
    """Every run's trajectory (and the reference) over the occupancy map of the main run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 8))
    ax.imshow(1.0 - grid.probability(), cmap="gray", origin="lower", extent=grid.extent(),
              vmin=0.0, vmax=1.0, alpha=0.6)
    styles = {"odometry": ("tab:red", "--"), "icp": ("tab:orange", "-"),
              "dt_simplex": ("tab:blue", "-"), "dt_simplex_no_prediction": ("tab:green", "-.")}
    if data.reference is not None:
        ax.plot(data.reference[:, 0], data.reference[:, 1], color="k", lw=1.2, label="reference")
    for name, s in runs.items():
        _, p = s.trajectory
        color, ls = styles.get(name, ("tab:purple", "-"))
        ax.plot(p[:, 0], p[:, 1], color=color, ls=ls, lw=1.0, label=name.replace("_", " "))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{data.path.name}: trajectories over the {map_run.replace('_', ' ')} map")
    ax.legend(loc="best", fontsize=8)
    save_figure(fig, path, dpi=120)


def _one_line(s: dict[str, Any]) -> str:
    return (
        f"{s['method']} ({s['prediction']}): {s['n_scans']} scans, "
        f"RPE {_fmt(s['rpe_trans_m'])} m / {_fmt(s['rpe_rot_deg'], 2)} deg, "
        f"overlap residual {_fmt(s['overlap_residual_m'], 4)} m, "
        f"{_fmt(s['scan_ms_median'], 1)} ms/scan, matches {s['matches']}"
    )
