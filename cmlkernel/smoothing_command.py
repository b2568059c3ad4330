"""``cml cross-check RECORD``: the GTSAM smoothing cross-check of a saved run record, and the
``--smoothing-check`` hook that runs it after ``cml simulate`` / ``cml demo``.

Outputs (in ``--out``, default the record's folder): ``smoothing.json`` (figures and
verdicts), ``smoothing.png`` (trajectories and maps of the EKF and the smoother, final
pose ellipses), ``smoothing.g2o`` (the factor graph at the smoother's solution) and
``smoothing_trajectory.tum`` (the smoother's poses). The solver is imported only when the
check runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from cmlkernel.errors import DataFormatError

#: figures printed after a cross-check
_SHOWN = ("poses", "landmarks", "measurement_factors", "ekf_ate_rmse_m", "smoother_ate_rmse_m",
          "final_pose_mahalanobis", "final_pose_outside_99", "landmark_mahalanobis_median",
          "landmark_mahalanobis_p95", "motion_chi2_per_dof", "measurement_chi2_per_dof",
          "ekf_agrees_with_smoother", "noise_model_consistent", "consistent", "solve_s",
          "isam2_update_ms_median", "total_s")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("record", type=Path, help="run record (record.jsonl of a cml run)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: the record's folder)")
    add_options(p)
    p.add_argument("--no-plot", action="store_true", help="skip smoothing.png")
    p.add_argument("--strict", action="store_true",
                   help="exit with code 1 when the run is not consistent")


def add_options(p: argparse.ArgumentParser) -> None:
    """Options shared by ``cml cross-check`` and ``--smoothing-check``."""
    p.add_argument("--every-step", action="store_true",
                   help="cross-check: a pose per step instead of per keyframe")
    p.add_argument("--no-isam2", action="store_true",
                   help="cross-check: skip the incremental iSAM2 run")
    p.add_argument("--robust", choices=["none", "huber", "cauchy"], default="none",
                   help="cross-check: robust kernel on the measurement factors (no residual "
                   "test then)")
    p.add_argument("--robust-threshold", type=float, default=None,
                   help="cross-check: the kernel's threshold in standard deviations "
                   "(default 1.345, Huber's)")


def require_check(args: argparse.Namespace) -> None:
    """Refuse the cross-check options of ``cml simulate`` / ``cml run`` without
    ``--smoothing-check`` (they would be ignored)."""
    check_threshold(args)
    if getattr(args, "smoothing_check", False):
        return
    given = [flag for flag, on in (
        ("--every-step", getattr(args, "every_step", False)),
        ("--no-isam2", getattr(args, "no_isam2", False)),
        ("--robust", getattr(args, "robust", "none") != "none"),
        ("--robust-threshold", getattr(args, "robust_threshold", None) is not None),
    ) if on]
    if given:
        from cmlkernel.errors import ConfigError

        verb = "needs" if len(given) == 1 else "need"
        raise ConfigError(f"{', '.join(given)} {verb} --smoothing-check", given[0].lstrip("-"))


def check_threshold(args: argparse.Namespace) -> None:
    """Refuse a ``--robust-threshold`` that is not a finite number > 0, before any run."""
    import math

    t = getattr(args, "robust_threshold", None)
    if t is not None and not (math.isfinite(t) and t > 0):
        from cmlkernel.errors import ConfigError

        raise ConfigError(f"must be a finite number > 0 (standard deviations), got {t}",
                          "--robust-threshold")


def smoothing_config(args: argparse.Namespace) -> Any:
    """The :class:`~cmlkernel.smoothing.SmoothingConfig` of the command-line options."""
    from cmlkernel.smoothing import (
        ROBUST_THRESHOLD,
        PoseSelection,
        RobustKernel,
        SmoothingConfig,
    )

    threshold = getattr(args, "robust_threshold", None)
    return SmoothingConfig(
        poses=PoseSelection.EVERY_STEP if getattr(args, "every_step", False)
        else PoseSelection.KEYFRAMES,
        isam2=not getattr(args, "no_isam2", False),
        robust=RobustKernel(getattr(args, "robust", "none")),
        robust_threshold=ROBUST_THRESHOLD if threshold is None else threshold)


def format_figures(figures: dict[str, Any]) -> str:
    """A short two-column table of the main cross-check figures."""
    rows = []
    for k in _SHOWN:
        if k not in figures:
            continue
        v = figures[k]
        rows.append(f"  {k:<34} {v:.4g}" if isinstance(v, float) else f"  {k:<34} {v}")
    return "\n".join(rows)


def run(args: argparse.Namespace) -> int:
    from cmlkernel.outputs import staged_outputs
    from cmlkernel.record import RunRecord
    from cmlkernel.smoothing import cross_check, write_cross_check

    check_threshold(args)
    path: Path = args.record
    if not path.is_file():
        raise DataFormatError("no such run record", str(path))
    record = RunRecord.load(path)
    out = args.out or path.parent
    with staged_outputs(out, "cross-check", markers=("smoothing.json",)) as folder:
        check = cross_check(record, smoothing_config(args), source=str(path))
        write_cross_check(check, folder.path, plot=not getattr(args, "no_plot", False))
    print(format_figures(check.figures))
    print(f"smoothing cross-check in {out}/")
    if getattr(args, "strict", False) and not check.figures.get("consistent", False):
        return 1
    return 0


def simulation_hook(result: Any, out: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Post-run hook of ``cml simulate`` / ``cml demo``: with ``--smoothing-check``, the
    cross-check of the run just made, written beside its outputs; returns the main figures
    for ``summary.json`` under ``"smoothing"``."""
    if not getattr(args, "smoothing_check", False):
        return {}
    from cmlkernel.smoothing import cross_check, summary_figures, write_cross_check

    cml = getattr(result, "cml", None)
    record = None if cml is None else cml.record
    if record is None:
        raise DataFormatError("the run kept no record to cross-check", str(out))
    check = cross_check(record, smoothing_config(args), source=str(Path(out) / "record.jsonl"),
                        ekf_step_ms=getattr(result, "step_ms", None))
    write_cross_check(check, out, plot=not getattr(args, "no_plot", False))
    print("smoothing cross-check:")
    print(format_figures(check.figures))
    return {"smoothing": summary_figures(check)}
