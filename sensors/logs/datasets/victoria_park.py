"""``cml run --dataset victoria-park``: the Victoria Park car (odometry, tree detections,
GPS); the steering parameters may be estimated with the map."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from cmlkernel.pipeline import FilterConfig
from sensors.logs.command import (
    DatasetContext,
    RunOptions,
    RunResult,
    detections,
    gps_figures,
    parameter_figures,
    steer_bias_parameters,
    stream_of,
)
from sensors.logs.health import ClockMonitor, LogHealth
from sensors.logs.registry import DatasetSpec, InputKind, Reference, register_dataset
from sensors.logs.victoria_park import VictoriaParkConfig, VictoriaParkReader


@dataclass(frozen=True)
class VictoriaParkRun:
    """``cml run --dataset victoria-park`` configuration."""

    reader: VictoriaParkConfig = field(default_factory=VictoriaParkConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    run: RunOptions = field(default_factory=RunOptions)


def execute(ctx: DatasetContext) -> tuple[dict[str, Any], RunResult, dict[str, Any],
                                          LogHealth]:
    cfg = ctx.config
    vp = VictoriaParkReader(ctx.data_folder(), cfg.reader, ctx.skip_bad_lines)
    monitor = ClockMonitor(stream_of)
    res = ctx.run(monitor.watch(vp.events()), detections,
                  parameters=steer_bias_parameters(cfg.reader.steer_bias))
    res.reader_stats = vp.stats.as_dict()
    return (gps_figures(res) | parameter_figures(res), res, {"fixes": res.fix_xy},
            monitor.health("victoria-park"))


SPEC = register_dataset(DatasetSpec(
    name="victoria-park",
    help="the Victoria Park car log in --data-dir (odometry, tree detections, GPS)",
    config=VictoriaParkRun,
    default_config="victoria_park.yaml",
    expected="the Victoria Park text files of odometry, laser and GPS",
    input=InputKind.DATA_DIR,
    reference=Reference.GPS,
    execute=execute,
))
