"""cmlkernel: feature-based concurrent mapping and localization (2-D EKF SLAM).

The supported names of the kernel, importable from the package itself::

    from cmlkernel import Cml, FilterConfig, Measurement, Odometry

    cml = Cml(FilterConfig())
    report = cml.step(Odometry(...), measurements)
    pose, cov = cml.robot_pose()

- the pipeline: :class:`Cml` (one filter cycle per :meth:`Cml.step`), :class:`FilterConfig`,
  :class:`StepReport`, :class:`MappedFeature`;
- events and measurements: :class:`Measurement`, :class:`MeasurementKind`,
  :class:`Odometry`, :class:`Velocity`, :class:`Pairing`;
- the feature-type contract: :class:`FeatureType`, :func:`register_feature`,
  :class:`Prediction`, :class:`Initialization`, :func:`feature_types`;
- the state: :class:`State`, :class:`EntityKind`, :data:`ROBOT_ID`;
- stages and their decisions (:mod:`cmlkernel.stages`): :class:`Associator`,
  :class:`Initializer`, :class:`FrontEnd`, :class:`StepView`, :class:`NewFeature`,
  :class:`NewTrajectoryState`, :class:`Removal`, :class:`BatchPairing`; the feature-type
  instances of a pipeline: :class:`FeatureTypes`;
- consistency statistics: :func:`nees`, :func:`nis`, :func:`pose_nees`,
  :func:`chi2_bound`, :func:`anees`, :func:`anees_bounds`;
- the errors: :class:`CmlError` and its family;
- the run loop over an event stream: :func:`run`, :class:`Runner`, :class:`RunnerOptions`,
  :class:`RunTrace`, and the events :class:`Observation`, :class:`GroundTruth`,
  :class:`Detections` (``cmlkernel.runner``).

Names are resolved on first use (PEP 562), so ``import cmlkernel.geometry`` stays light.
The built-in feature types live in the ``features`` package and the front ends, readers
and simulators in ``sensors``; both import from here, never the other way round.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING

from cmlkernel._lazy import lazy_exports

try:
    __version__ = version("cmlkernel")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0+unknown"

#: public name -> the module that defines it
_EXPORTS: dict[str, str] = {
    "Cml": "cmlkernel.pipeline",
    "FilterConfig": "cmlkernel.pipeline",
    "StepReport": "cmlkernel.pipeline",
    "StepTruth": "cmlkernel.pipeline",
    "MappedFeature": "cmlkernel.pipeline",
    "Measurement": "cmlkernel.types",
    "MeasurementKind": "cmlkernel.types",
    "Odometry": "cmlkernel.types",
    "Velocity": "cmlkernel.types",
    "Pairing": "cmlkernel.types",
    "FeatureType": "cmlkernel.feature",
    "Prediction": "cmlkernel.feature",
    "Initialization": "cmlkernel.feature",
    "register_feature": "cmlkernel.feature",
    "feature_types": "cmlkernel.feature",
    "State": "cmlkernel.state",
    "EntityKind": "cmlkernel.state",
    "ROBOT_ID": "cmlkernel.state",
    "nees": "cmlkernel.consistency",
    "nis": "cmlkernel.consistency",
    "pose_nees": "cmlkernel.consistency",
    "chi2_bound": "cmlkernel.consistency",
    "anees": "cmlkernel.consistency",
    "anees_bounds": "cmlkernel.consistency",
    "CmlError": "cmlkernel.errors",
    "ConfigError": "cmlkernel.errors",
    "DataFormatError": "cmlkernel.errors",
    "ShapeError": "cmlkernel.errors",
    "NonFiniteError": "cmlkernel.errors",
    "CovarianceError": "cmlkernel.errors",
    "UnknownEntityError": "cmlkernel.errors",
    "UnknownFeatureTypeError": "cmlkernel.errors",
    "AssociationError": "cmlkernel.errors",
    "GroundTruth": "cmlkernel.types",
    "Detections": "cmlkernel.types",
    "run": "cmlkernel.runner",
    "Runner": "cmlkernel.runner",
    "RunnerOptions": "cmlkernel.runner",
    "RunTrace": "cmlkernel.runner",
    "Observation": "cmlkernel.runner",
    "FeatureTypes": "cmlkernel.feature",
    "Associator": "cmlkernel.stages",
    "Initializer": "cmlkernel.stages",
    "FrontEnd": "cmlkernel.stages",
    "StepView": "cmlkernel.stages",
    "NewFeature": "cmlkernel.stages",
    "NewTrajectoryState": "cmlkernel.stages",
    "Removal": "cmlkernel.stages",
    "BatchPairing": "cmlkernel.stages",
}

__all__ = [
    "__version__", "Cml", "FilterConfig", "StepReport", "StepTruth", "MappedFeature",
    "Measurement", "MeasurementKind", "Odometry", "Velocity", "Pairing", "FeatureType",
    "Prediction", "Initialization", "register_feature", "feature_types", "State",
    "EntityKind", "ROBOT_ID", "nees", "nis", "pose_nees", "chi2_bound", "anees",
    "anees_bounds", "CmlError", "ConfigError", "DataFormatError", "ShapeError",
    "NonFiniteError", "CovarianceError", "UnknownEntityError", "UnknownFeatureTypeError",
    "AssociationError", "GroundTruth", "Detections", "run", "Runner", "RunnerOptions",
    "RunTrace", "Observation", "FeatureTypes", "Associator", "Initializer", "FrontEnd",
    "StepView", "NewFeature", "NewTrajectoryState", "Removal", "BatchPairing",
]

if TYPE_CHECKING:  # what a type checker sees; at run time the names load lazily
    from cmlkernel.consistency import anees, anees_bounds, chi2_bound, nees, nis, pose_nees
    from cmlkernel.errors import (
        AssociationError,
        CmlError,
        ConfigError,
        CovarianceError,
        DataFormatError,
        NonFiniteError,
        ShapeError,
        UnknownEntityError,
        UnknownFeatureTypeError,
    )
    from cmlkernel.feature import (
        FeatureType,
        FeatureTypes,
        Initialization,
        Prediction,
        feature_types,
        register_feature,
    )
    from cmlkernel.pipeline import Cml, FilterConfig, MappedFeature, StepReport, StepTruth
    from cmlkernel.runner import Observation, Runner, RunnerOptions, RunTrace, run
    from cmlkernel.stages import (
        Associator,
        BatchPairing,
        FrontEnd,
        Initializer,
        NewFeature,
        NewTrajectoryState,
        Removal,
        StepView,
    )
    from cmlkernel.state import ROBOT_ID, EntityKind, State
    from cmlkernel.types import (
        Detections,
        GroundTruth,
        Measurement,
        MeasurementKind,
        Odometry,
        Pairing,
        Velocity,
    )


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals(), __all__)
