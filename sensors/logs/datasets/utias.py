"""``cml run --dataset utias --robot N``: one robot of UTIAS MRCLAM (odometry, barcode
detections), scored against Vicon and the landmark survey."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cmlkernel.pipeline import FilterConfig
from sensors.logs.command import (
    DatasetContext,
    RunOptions,
    RunResult,
    association_figures,
    detections,
    landmark_figures,
    stream_of,
    truth_figures,
)
from sensors.logs.health import ClockMonitor, LogHealth
from sensors.logs.registry import DatasetSpec, InputKind, Reference, register_dataset
from sensors.logs.utias import UtiasConfig, UtiasReader


@dataclass(frozen=True)
class UtiasRun:
    """``cml run --dataset utias`` configuration."""

    reader: UtiasConfig = field(default_factory=UtiasConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    run: RunOptions = field(default_factory=RunOptions)


def execute(ctx: DatasetContext) -> tuple[dict[str, Any], RunResult, dict[str, Any],
                                          LogHealth]:
    assert ctx.robot is not None  # the spec needs --robot
    ut = UtiasReader(ctx.robot, ctx.data_folder(), ctx.config.reader, ctx.skip_bad_lines)
    monitor = ClockMonitor(stream_of)
    res = ctx.run(monitor.watch(ut.events()), detections, start_from_truth=True)
    res.reader_stats = ut.stats.as_dict()
    lm = {s: l.xy for s, l in ut.landmarks.items()}
    figures = ({"robot": ctx.robot} | truth_figures(res) | landmark_figures(res, lm)
               | association_figures(res, lm))
    extras = {"landmarks": np.array(list(lm.values())), "landmark_truth": lm}
    return figures, res, extras, monitor.health(f"utias robot {ctx.robot}")


SPEC = register_dataset(DatasetSpec(
    name="utias",
    help="one robot (--robot N) of UTIAS MRCLAM in --data-dir, against Vicon",
    config=UtiasRun,
    default_config="utias.yaml",
    expected="the UTIAS MRCLAM robot files of odometry and measurements",
    input=InputKind.DATA_DIR,
    reference=Reference.TRUTH,
    execute=execute,
    needs_robot=True,
    reference_label="reference trajectory (Vicon)",
))
