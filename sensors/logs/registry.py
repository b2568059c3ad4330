"""The datasets ``cml run --dataset NAME`` knows: each registers itself.

A dataset is one module that calls :func:`register_dataset` with a :class:`DatasetSpec`:
its name, its run configuration (a dataclass with at least ``filter`` and ``run`` keys),
its packaged default configuration, what its input looks like and the function that turns
the input into events for :class:`cmlkernel.runner.Runner` and scores the run. The
built-in datasets live in :mod:`sensors.logs.datasets`; a package of one's own registers
its module under the entry-point group ``cmlkernel.datasets``::

    [project.entry-points."cmlkernel.datasets"]
    my_robot = "my_package.my_robot_dataset"

Modules are imported on first lookup (:func:`dataset_names`, :func:`get_dataset`), so
``cml --help`` stays fast.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum, unique
from importlib import metadata
from typing import Any

from cmlkernel.errors import ConfigError

#: entry-point group of third-party datasets
ENTRY_POINT_GROUP = "cmlkernel.datasets"

#: the modules of the built-in datasets
BUILTIN_MODULES = (
    "sensors.logs.datasets.victoria_park",
    "sensors.logs.datasets.utias",
    "sensors.logs.datasets.laser",
    "sensors.logs.datasets.rosbag",
    "sensors.logs.datasets.sonar_uci",
)


@unique
class InputKind(str, Enum):
    """What a dataset reads."""

    FILE = "file"  #: the positional FILE of ``cml run`` (a log file, a bag)
    DATA_DIR = "data_dir"  #: a folder under ``--data-dir`` (default ``$CML_DATA``)


@unique
class Reference(str, Enum):
    """What a dataset's reference is, which decides how a run (and a smoothing
    cross-check of it) is scored."""

    NONE = "none"  #: no reference
    GPS = "gps"  #: position fixes (ATE after rigid alignment)
    TRUTH = "truth"  #: reference poses (ATE, NEES, landmark survey)
    CORRECTED = "corrected"  #: corrected poses (relative pose errors, ``reference_`` ATE)


@dataclass(frozen=True)
class DatasetSpec:
    """One dataset of ``cml run``.

    Attributes:
        name: the ``--dataset`` value.
        help: one line for the command's help.
        config: the run configuration dataclass (keys ``filter`` and ``run``, and the
            reader's and front end's own).
        default_config: file name of the packaged default configuration in
            ``sensors/logs/configs`` (``None``: the dataclass defaults).
        expected: what the input looks like (for the message on input of another format).
        input: what the dataset reads.
        reference: what its reference is.
        execute: ``execute(context) -> (summary, result, extras, health)`` with a
            :class:`sensors.logs.command.DatasetContext`: reads the input, runs it through
            the context's runner and scores it.
        needs_robot: ``--robot N`` is required.
        reference_label: legend of the reference trajectory on ``map.png``.
    """

    name: str
    help: str
    config: type
    default_config: str | None
    expected: str
    input: InputKind
    reference: Reference
    execute: Callable[[Any], tuple[dict[str, Any], Any, dict[str, Any], Any]]
    needs_robot: bool = False
    reference_label: str = "reference trajectory"


_REGISTRY: dict[str, DatasetSpec] = {}
_loaded = False


def register_dataset(spec: DatasetSpec) -> DatasetSpec:
    """Register ``spec`` under its name (a module registering itself again, on a reload,
    replaces its entry).

    Raises:
        ConfigError: another module registered the name already.
    """
    old = _REGISTRY.get(spec.name)
    if old is not None and old.execute.__module__ != spec.execute.__module__:
        raise ConfigError(f"dataset {spec.name!r} is registered twice "
                          f"({old.execute.__module__} and {spec.execute.__module__})",
                          "dataset")
    _REGISTRY[spec.name] = spec
    return spec


def _load() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    for mod in BUILTIN_MODULES:
        importlib.import_module(mod)
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        ep.load()


def dataset_names() -> list[str]:
    """The registered dataset names, built-in first."""
    _load()
    return list(_REGISTRY)


def get_dataset(name: str) -> DatasetSpec:
    """The dataset registered as ``name``.

    Raises:
        ConfigError: (key ``--dataset``) no dataset has that name.
    """
    _load()
    spec = _REGISTRY.get(str(name))
    if spec is None:
        raise ConfigError(f"unknown dataset {name!r}; known: {', '.join(_REGISTRY)}",
                          "--dataset")
    return spec


__all__ = ["BUILTIN_MODULES", "DatasetSpec", "ENTRY_POINT_GROUP", "InputKind", "Reference",
           "dataset_names", "get_dataset", "register_dataset"]
