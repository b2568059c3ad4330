"""The delayed initializer's buffer age limit (``filter.delayed.max_travel``): a buffered
measurement is dropped once the robot has travelled that far since it was taken."""

from __future__ import annotations

import numpy as np
import pytest

import features  # noqa: F401  - registers the point feature
from cmlkernel import geometry as geo
from cmlkernel.config import from_mapping
from cmlkernel.delayed import DelayedConfig
from cmlkernel.errors import ConfigError
from cmlkernel.pipeline import Cml, FilterConfig, InitializationMode
from cmlkernel.types import Measurement, MeasurementKind, Odometry

SIG_R = 0.05


def _cml(**kw: object) -> Cml:
    cfg = FilterConfig(initialization=InitializationMode.DELAYED, association="known",
                       delayed=DelayedConfig(**kw))  # type: ignore[arg-type]
    return Cml(cfg, record=False)


def _odo(dx: float) -> Odometry:
    return Odometry(np.array([dx, 0.0, 0.0]), np.diag([1e-4, 1e-4, 2.5e-5]))


def _range(pose: np.ndarray, p: np.ndarray, label: int) -> Measurement:
    return Measurement(MeasurementKind.RANGE, [float(np.hypot(*(p - pose[:2])))],
                       [[SIG_R**2]], sensor=np.zeros(3), label=label)


def _drive_straight(cml: Cml, steps: int, step_m: float, landmark: np.ndarray) -> list[int]:
    """Drive along the x axis seeing ``landmark`` by range only (never separable from its
    mirror image across the path); returns the buffered counts after each step."""
    counts = []
    for _ in range(steps):
        odo = _odo(step_m)
        pose = geo.compose(cml.state.robot, odo.delta)
        cml.step(odo, [_range(pose, landmark, label=7)])
        counts.append(len(cml.initializer.buffer))
    return counts


def test_measurements_older_than_max_travel_are_dropped_and_counted():
    landmark = np.array([6.0, 2.5])  # seen from a straight line: always ambiguous
    cml = _cml(max_travel=3.0, min_spacing=0.0, max_buffered_per_candidate=1000)
    counts = _drive_straight(cml, 40, 0.5, landmark)
    init = cml.initializer
    # 3 m of travel at 0.5 m a step: the buffer holds the last 7 measurements (taken 0-3 m
    # ago), never more, and everything older was dropped as aged
    assert max(counts) == 7 and counts[-1] == 7
    assert init.stats.refusals["aged"] == 40 - 7
    assert len(cml.state.features()) == 0  # the mirror ambiguity is never resolved
    # the trajectory states of the aged measurements are released too
    assert len(init.trajectory_states) == 7 and len(cml.state.poses()) == 7


def test_without_a_travel_limit_the_buffer_keeps_them():
    landmark = np.array([6.0, 2.5])
    cml = _cml(max_travel=None, min_spacing=0.0, max_buffered_per_candidate=1000, window=100)
    counts = _drive_straight(cml, 40, 0.5, landmark)
    assert counts[-1] == 40
    assert cml.initializer.stats.refusals["aged"] == 0


@pytest.mark.parametrize("value", [0.0, -1.0, "far", True])
def test_impossible_travel_limits_are_refused(value: object):
    with pytest.raises(ConfigError, match="max_travel"):
        from_mapping(DelayedConfig, {"max_travel": value})


def test_default_limit_and_null():
    assert DelayedConfig().max_travel == 50.0
    assert from_mapping(DelayedConfig, {"max_travel": None}).max_travel is None
