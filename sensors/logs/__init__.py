"""Readers of real robot logs, each a streaming generator of time-ordered events.

* :mod:`sensors.logs.victoria_park` -- Victoria Park car odometry, tree detections, GPS;
* :mod:`sensors.logs.utias` -- UTIAS MRCLAM, one robot at a time, with Vicon truth;
* :mod:`sensors.logs.carmen` -- CARMEN logs (odometry, lasers, sonar, corrected poses);
* :mod:`sensors.logs.urg` -- the URG-04LX rover logs (encoder ticks and 682-beam scans);
* :mod:`sensors.logs.rosbag` -- ROS 1 / ROS 2 bags (optional extra ``ros``);
* :mod:`sensors.logs.sonar_uci` -- the UCI 24-transducer sonar ring readings.

Each dataset ``cml run --dataset NAME`` knows registers itself
(:func:`~sensors.logs.registry.register_dataset`; the built-in ones are the modules of
:mod:`sensors.logs.datasets`, others come from the ``cmlkernel.datasets`` entry-point
group), so a new log format is one module.

The shared machinery (line reading, :class:`~sensors.logs.common.ReaderStats`, the event
types :class:`~sensors.logs.common.SonarReturns` and
:class:`~sensors.logs.common.PositionFix`, the data-folder resolver) is in
:mod:`sensors.logs.common`.
"""

from sensors.logs.common import (
    DataNotFoundError,
    Event,
    IncrementNoise,
    PositionFix,
    ReaderStats,
    Reason,
    SonarReturns,
    merge_by_time,
    resolve_data_dir,
)
from sensors.logs.registry import DatasetSpec, dataset_names, get_dataset, register_dataset

__all__ = [
    "DataNotFoundError",
    "DatasetSpec",
    "Event",
    "IncrementNoise",
    "PositionFix",
    "ReaderStats",
    "Reason",
    "SonarReturns",
    "dataset_names",
    "get_dataset",
    "merge_by_time",
    "register_dataset",
    "resolve_data_dir",
]
