"""``cml run --dataset sonar_uci [FILE]``: the UCI "Wall-Following Robot Navigation" sonar
ring readings (:mod:`sensors.logs.sonar_uci`; ``sonar_ring_uci/sensor_readings_24.csv``
in the data folder unless FILE is given) through the sonar front end
(:class:`sensors.extract.sonar_frontend.SonarFrontEnd`: range-only returns, grouped over
several trajectory states by the Hough transform, delayed initialization).

The data holds no odometry and no time stamps (rows at the ring's 9 Hz): the filter gets
no motion, so the robot stays where it started, and returns taken from one pose cannot
initialize a feature. The run exercises the reader and the front end on the real
readings and reports their counts (``sonar``: rings, returns, groupings, hypotheses); a
map needs a motion source the data does not have.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from cmlkernel.pipeline import FilterConfig
from cmlkernel.types import Measurement
from sensors.extract.sonar_frontend import SonarFrontEnd, SonarFrontEndConfig
from sensors.logs.command import DatasetContext, RunOptions, RunResult, stream_of
from sensors.logs.common import Event, SonarReturns
from sensors.logs.health import ClockMonitor, LogHealth
from sensors.logs.registry import DatasetSpec, InputKind, Reference, register_dataset
from sensors.logs.sonar_uci import UciSonarConfig, UciSonarReader


@dataclass(frozen=True)
class SonarUciRun:
    """``cml run --dataset sonar_uci`` configuration."""

    reader: UciSonarConfig = field(default_factory=UciSonarConfig)
    frontend: SonarFrontEndConfig = field(default_factory=SonarFrontEndConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    run: RunOptions = field(default_factory=RunOptions)


def execute(ctx: DatasetContext) -> tuple[dict[str, Any], RunResult, dict[str, Any],
                                          LogHealth]:
    cfg = ctx.config
    reader = UciSonarReader(ctx.file, ctx.data_dir, cfg.reader, ctx.skip_bad_lines)
    fe = SonarFrontEnd(cfg.reader.model(), cfg.frontend, "ring")

    def of(ev: Event) -> Sequence[Measurement] | None:
        return fe.measurements(ev) if isinstance(ev, SonarReturns) else None

    monitor = ClockMonitor(stream_of)
    res = ctx.run(monitor.watch(reader.events()), of, front_ends=[fe])
    res.reader_stats = reader.stats.as_dict()
    st = fe.stats
    figures = {"file": str(reader.path),
               "sonar": {"rings": st.rings, "returns": st.returns, "groupings": st.groupings,
                         "grouped_returns": st.grouped_returns,
                         "hypotheses": dict(st.hypotheses)}}
    return figures, res, {}, monitor.health(str(reader.path))


SPEC = register_dataset(DatasetSpec(
    name="sonar_uci",
    help="the UCI 24-transducer sonar ring readings (FILE, or sonar_ring_uci/ in "
         "--data-dir); no odometry",
    config=SonarUciRun,
    default_config="sonar_uci.yaml",
    expected="rows of 24 sonar ranges (m) and a class label, comma-separated",
    input=InputKind.FILE,
    reference=Reference.NONE,
    execute=execute,
))
