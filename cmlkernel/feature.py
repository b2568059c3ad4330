"""The feature-type contract and its registry.

A feature type says how a feature of the map is parametrized (``dim`` numbers in the
world frame), how a sensor measures it (prediction with Jacobians), how to build it back
from one or several measurements (inverse model), and what non-stochastic attributes it
keeps outside the filter (its *extent*: segment endpoints, region shape). The kernel --
state, EKF, association, delayed mapping, smoothing -- works only through this contract,
so a user's own type plugs in by subclassing :class:`FeatureType` and decorating it with
:func:`register_feature`.

Feature types implement the sensor-frame model (:meth:`FeatureType.measure`,
:meth:`FeatureType.invert`); the robot-frame versions with the chain rule through the
sensor mounting (:meth:`FeatureType.predict`, :meth:`FeatureType.initialize`) are shared.

Types living outside this package are found through the ``cmlkernel.features`` entry-point
group, so the kernel never imports a concrete type by name.

The registry holds classes, never shared instances: each pipeline builds its own
instances from configuration (:class:`FeatureTypes`, from ``filter.feature_types``:
type name -> options, passed to :meth:`FeatureType.from_options`), and every mapped
feature keeps the instance that made it (:meth:`cmlkernel.state.Entity.feature_type`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Hashable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from importlib import metadata
from typing import Any, ClassVar, TypeVar

import numpy as np
from numpy.typing import NDArray

from cmlkernel import geometry as geo
from cmlkernel.errors import ConfigError, UnknownFeatureTypeError
from cmlkernel.types import Measurement

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Prediction:
    """A predicted measurement with Jacobians.

    ``z`` is ``(..., m)``; ``H_pose`` ``(..., m, 3)`` w.r.t. the robot (or trajectory) pose
    in the world frame; ``H_feature`` ``(..., m, dim)`` w.r.t. the feature state.
    """

    z: Array
    H_pose: Array
    H_feature: Array


@dataclass(frozen=True)
class Initialization:
    """A feature state from measurements, with the Jacobians of the inverse model.

    ``x`` is ``(dim,)``. ``G_poses`` holds one ``(dim, 3)`` Jacobian per pose used (the
    paper's G_x blocks), ``G_measurements`` one ``(dim, m_i)`` per measurement (G_z).
    """

    x: Array
    G_poses: tuple[Array, ...]
    G_measurements: tuple[Array, ...]

    def noise_covariance(self, measurements: Sequence[Measurement]) -> Array:
        """``sum_i G_z,i R_i G_z,i^T`` (``dim x dim``): measurement noise of the new feature."""
        d = self.x.size
        out = np.zeros((d, d))
        for G, m in zip(self.G_measurements, measurements):
            out += G @ m.R @ G.T
        return out


class FeatureType(ABC):
    """Base of every feature type. Subclasses set the class constants and implement
    :meth:`measure` (and :meth:`invert` when one measurement determines the feature).

    Class constants:
        name: registry name (``"point"``, ``"line"``, ...).
        dim: size of the feature's state block.
        measurement_kinds: the measurement kinds this type explains.
        state_angles: indices of angle components of the state (wrapped after updates).
        new_feature_kinds: the kinds for which this type is a default type of new
            features (:func:`feature_type_for`); ``None``: every kind it explains, as long
            as no other type explains that kind too. A type that explains a kind only
            secondarily (a line explaining sonar ranges, whose new features are points
            unless a front end says otherwise) leaves it out.
    """

    name: ClassVar[str]
    dim: ClassVar[int]
    measurement_kinds: ClassVar[frozenset[Hashable]]
    state_angles: ClassVar[tuple[int, ...]] = ()
    new_feature_kinds: ClassVar[frozenset[Hashable] | None] = None

    # ---- configuration -----------------------------------------------------------------
    @classmethod
    def from_options(cls, options: Mapping[str, object]) -> FeatureType:
        """An instance configured by ``options`` (the type's entry of
        ``filter.feature_types``). The default takes no options; a configurable type
        overrides it (validating every key, :func:`cmlkernel.config.from_mapping`).

        Raises:
            ConfigError: an unknown or invalid option (its key).
        """
        if options:
            raise ConfigError(f"feature type {cls.name!r} takes no options "
                              f"(got {', '.join(sorted(map(str, options)))})")
        return cls()

    # ---- sensor-frame model (implemented by each type) ---------------------------------
    @abstractmethod
    def measure(self, sensor_pose: Array, x: Array, kind: Hashable) -> Prediction:
        """Predict a measurement of kind ``kind`` from a sensor at world pose ``sensor_pose``.

        Args:
            sensor_pose: ``(..., 3)`` world pose of the sensor.
            x: ``(..., dim)`` feature states; leading axes broadcast with ``sensor_pose``.
            kind: one of :attr:`measurement_kinds`.

        Returns:
            :class:`Prediction` with ``H_pose`` w.r.t. the *sensor* pose.
        """

    def measurement_angles(self, kind: Hashable) -> tuple[int, ...]:
        """Indices of angle components in a measurement of ``kind`` (wrapped in innovations)."""
        return ()

    def innovation(self, z: Array, z_hat: Array, kind: Hashable) -> Array:
        """``z - z_hat`` (``(..., m)``) with angle components wrapped."""
        nu = np.asarray(z, dtype=float) - z_hat
        idx = self.measurement_angles(kind)
        if idx:
            nu = nu.copy()
            nu[..., idx] = geo.wrap_angle(nu[..., idx])
        return nu

    def invert(self, sensor_pose: Array, measurement: Measurement) -> Initialization | None:
        """Feature state from one measurement taken at world sensor pose ``sensor_pose``
        (``G_poses`` w.r.t. the sensor pose), or ``None`` when one measurement cannot
        determine it (range-only, bearing-only)."""
        return None

    def invert_multi(
        self, sensor_poses: Array, measurements: Sequence[Measurement]
    ) -> Initialization | None:
        """Feature state from several measurements at world sensor poses ``(k, 3)``, in closed
        form where the type has one (``G_poses`` w.r.t. the sensor poses). ``None`` defers
        to the generic least-squares initializer of :mod:`cmlkernel.delayed`."""
        return None

    def invert_multi_solutions(
        self, sensor_poses: Array, measurements: Sequence[Measurement]
    ) -> Sequence[Initialization]:
        """Every solution of the multi-view inverse model at world sensor poses ``(k, 3)``
        (two range-only circles meet twice; delayed mapping picks one with the other
        buffered measurements). An empty result defers to least squares; a
        :class:`cmlkernel.multiview.Solutions` may carry the reason there is none. The
        default wraps :meth:`invert_multi`."""
        init = self.invert_multi(sensor_poses, measurements)
        return [] if init is None else [init]

    # ---- non-stochastic attributes -----------------------------------------------------
    def new_extent(self, x: Array, measurement: Measurement, sensor_pose: Array) -> Any:
        """Extent of a feature created from ``measurement`` (segment endpoints, shape)."""
        return None

    def update_extent(
        self, extent: Any, x: Array, measurement: Measurement, sensor_pose: Array
    ) -> Any:
        """Extent after ``measurement`` was paired with the feature (SPMap-style)."""
        return extent

    def pregate(self, x: Array, extent: Any, measurement: Measurement, sensor_pose: Array) -> bool:
        """Cheap geometric test before Mahalanobis gating (segment overlap, region tests)."""
        return True

    def pregate_batch(
        self,
        X: Array,
        extents: Sequence[Any],
        measurements: Sequence[Measurement],
        sensor_poses: Array,
    ) -> NDArray[np.bool_]:
        """:meth:`pregate` of ``m`` measurements against ``f`` features of this type at once:
        states ``X`` ``(f, dim)`` (world frame) with their ``extents`` ``(f)``, measurement
        ``i`` taken from the world sensor pose ``sensor_poses[i]`` (``(m, 3)``). Returns the
        ``(m, f)`` bool mask of the pairs that pass. Association calls it once per group of
        measurements; the default loops over :meth:`pregate`, a type may vectorize it."""
        f = len(extents)
        X = np.asarray(X, dtype=float).reshape(f, -1)
        sps = np.asarray(sensor_poses, dtype=float).reshape(len(measurements), 3)
        out = np.ones((len(measurements), f), dtype=bool)
        for a, (m, sp) in enumerate(zip(measurements, sps, strict=True)):
            for b in range(f):
                out[a, b] = bool(self.pregate(X[b], extents[b], m, sp))
        return out

    def conditioning_frame(self, x: Array, sensor_xy: Array) -> Array | None:
        """The matrix ``T`` ``(dim, dim)`` that re-expresses a small change of the state
        ``x`` in a frame local to the views -- sensor positions ``(k, 2)``, world frame --
        for the conditioning rule of delayed mapping (paper 001, section 4: "well
        conditioned" must not depend on where the map origin is), or None: the state's
        own coordinates are local already (a point). Default None."""
        return None

    def pregates(self, measurement: Measurement) -> bool:
        """Whether :meth:`pregate` may refuse pairs with ``measurement``; association skips
        the per-pair test when it cannot. Default: whenever the type overrides
        :meth:`pregate` or :meth:`pregate_batch`."""
        return (type(self).pregate is not FeatureType.pregate
                or type(self).pregate_batch is not FeatureType.pregate_batch)

    def in_view(
        self, sensor_pose: Array, x: Array, max_range: float, fov: float, margin: float = 0.0
    ) -> NDArray[np.bool_]:
        """Which features ``(f, dim)`` may be seen by a sensor at ``sensor_pose`` with range
        ``max_range`` (m) and field of view ``fov`` (rad, centred on the sensor axis).
        The default keeps every feature."""
        return np.ones(np.asarray(x).shape[0], dtype=bool)

    def geometry(self, x: Array, extent: Any = None) -> Any:
        """A shapely geometry of the feature in the world frame, for plots and view tests."""
        from shapely.geometry import Point

        return Point(float(x[0]), float(x[1]))

    def position(self, x: Array, extent: Any = None) -> Array:
        """A representative world point ``(2,)`` of the feature (for plots and metrics)."""
        return np.asarray(x[:2], dtype=float)

    def to_parent(self, pose: Array, x: Array) -> tuple[Array, Array, Array]:
        """States ``x`` ``(k, dim)`` given in a frame whose pose in its parent frame is
        ``pose`` ``(3,)``, expressed in the parent frame (map joining), with the Jacobians
        w.r.t. the pose ``(k, dim, 3)`` and w.r.t. the states ``(k, dim, dim)``.

        Types whose state is not frame-free implement it; the default refuses."""
        raise NotImplementedError(f"feature type {self.name!r} cannot change frames "
                                  "(to_parent), which map joining needs")

    def extent_to_parent(self, pose: Array, extent: Any) -> Any:
        """The non-stochastic extent in the parent frame of ``pose`` ``(3,)`` (the default
        keeps it: frame-free or absent)."""
        return extent

    # ---- robot-frame versions (shared) -------------------------------------------------
    def predict(
        self, pose: Array, x: Array, kind: Hashable, sensor: Array | None = None
    ) -> Prediction:
        """Predict a measurement from robot pose ``pose`` ``(..., 3)`` with the sensor mounted
        at ``sensor`` ``(3,)`` on the robot; ``H_pose`` is w.r.t. the robot pose."""
        if sensor is None or not np.any(sensor):
            return self.measure(np.asarray(pose, dtype=float), x, kind)
        sp, J_pose, _ = geo.compose(pose, sensor, jacobians=True)
        pred = self.measure(sp, x, kind)
        return Prediction(pred.z, pred.H_pose @ J_pose, pred.H_feature)

    def initialize(self, pose: Array, measurement: Measurement) -> Initialization | None:
        """:meth:`invert` from the robot pose ``pose`` (``G_poses`` w.r.t. the robot pose)."""
        sp, J_pose, _ = geo.compose(pose, measurement.sensor, jacobians=True)
        init = self.invert(sp, measurement)
        if init is None:
            return None
        return Initialization(init.x, (init.G_poses[0] @ J_pose,), init.G_measurements)

    def initialize_multi(
        self, poses: Array, measurements: Sequence[Measurement]
    ) -> Initialization | None:
        """:meth:`invert_multi` from robot poses ``(k, 3)`` (Jacobians w.r.t. robot poses)."""
        poses = np.asarray(poses, dtype=float)
        sensors = np.stack([m.sensor for m in measurements])
        sp, J_pose, _ = geo.compose(poses, sensors, jacobians=True)
        init = self.invert_multi(sp, measurements)
        if init is None:
            return None
        G = tuple(g @ J for g, J in zip(init.G_poses, J_pose))
        return Initialization(init.x, G, init.G_measurements)

    def sample(self, rng: np.random.Generator, size: int | None = None) -> Array:
        """Random plausible feature states ``(dim,)`` or ``(size, dim)`` within a few metres
        of the origin, for property and Jacobian tests of a type."""
        shape = (self.dim,) if size is None else (size, self.dim)
        return rng.uniform(-5.0, 5.0, shape)

    def wrap_state(self, x: Array) -> Array:
        """Wrap the angle components of a state ``(..., dim)`` in place and return it."""
        if self.state_angles:
            x[..., self.state_angles] = geo.wrap_angle(x[..., self.state_angles])
        return x

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

    def __deepcopy__(self, memo: dict[int, object]) -> FeatureType:
        # an instance is configuration, shared by the features it models: copies of a
        # state (snapshots, joined maps) keep it
        return self


_REGISTRY: dict[str, type[FeatureType]] = {}
ENTRY_POINT_GROUP = "cmlkernel.features"

F = TypeVar("F", bound=type[FeatureType])


def register_feature(cls: F) -> F:
    """Class decorator: register a feature type under its ``name``."""
    for const in ("name", "dim", "measurement_kinds"):
        if not hasattr(cls, const):
            raise TypeError(f"feature type {cls.__name__} must define the class constant {const!r}")
    existing = _REGISTRY.get(cls.name)
    if existing is not None and existing.__qualname__ != cls.__qualname__:
        raise TypeError(f"feature type name {cls.name!r} is already registered by {existing}")
    _REGISTRY[cls.name] = cls
    return cls


_ENTRY_POINTS_LOADED = False


def _load_entry_points(force: bool = False) -> None:
    """Import the modules of ``cmlkernel.features`` entry points (once per process)."""
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED and not force:
        return
    _ENTRY_POINTS_LOADED = True
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name not in _REGISTRY:
            ep.load()  # importing the module registers the type


def feature_types() -> dict[str, type[FeatureType]]:
    """All registered feature types by name (entry-point plug-ins included)."""
    _load_entry_points()
    return dict(_REGISTRY)


def feature_class(name: str) -> type[FeatureType]:
    """The registered feature type class ``name`` (entry-point plug-ins included).

    Raises:
        UnknownFeatureTypeError: no type of that name is registered.
    """
    if name not in _REGISTRY:
        _load_entry_points(force=True)
    if name not in _REGISTRY:
        known = ", ".join(sorted(_REGISTRY)) or "none"
        raise UnknownFeatureTypeError(f"unknown feature type {name!r} (registered: {known})")
    return _REGISTRY[name]


def get_feature_type(name: str) -> FeatureType:
    """A new instance of the registered feature type ``name`` with its default options
    (a pipeline's configured instances come from its :class:`FeatureTypes`)."""
    return feature_class(name)()


def default_feature_type(kind: Hashable) -> str:
    """The name of the registered feature type that new features of measurement ``kind``
    get when the configuration names none.

    The default is declared, never taken from the order of registration: the one type whose
    :attr:`FeatureType.new_feature_kinds` names ``kind``; else, among the types that leave
    ``new_feature_kinds`` unset, the one type explaining ``kind``. Several candidates are
    an error asking for a choice (``filter.new_features: {kind: name}``).
    """
    types_ = feature_types()
    declared = [n for n, c in types_.items()
                if c.new_feature_kinds is not None and kind in c.new_feature_kinds]
    implied = [n for n, c in types_.items()
               if c.new_feature_kinds is None and kind in c.measurement_kinds]
    for names in (declared, implied):
        if len(names) == 1:
            return names[0]
        if len(names) > 1:
            key = kind.value if isinstance(kind, Enum) else kind
            raise UnknownFeatureTypeError(
                f"several feature types explain measurements of kind {key!r} "
                f"({', '.join(sorted(names))}): choose one with filter.new_features: "
                f"{{{key}: NAME}}")
    raise UnknownFeatureTypeError(
        f"no registered feature type makes new features of kind {kind!r}")


def feature_type_for(kind: Hashable, initializable: bool = True) -> FeatureType:
    """A new default-options instance of :func:`default_feature_type` for ``kind``."""
    return get_feature_type(default_feature_type(kind))


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _kind_key(kind: Hashable) -> str:
    return str(kind.value) if isinstance(kind, Enum) else str(kind)


class FeatureTypes:
    """The feature-type instances of one pipeline, built from configuration.

    Args:
        options: type name -> options (``filter.feature_types``), given to
            :meth:`FeatureType.from_options`; types not named get their defaults.
        new_features: measurement kind -> the type name new features of that kind get
            (``filter.new_features``; default :func:`default_feature_type`).
        key: the configuration key the two come from, for error messages.

    Every named type and option is checked at construction; an instance is built once
    per pipeline, on first use, and shared by every feature it maps.

    Raises:
        ConfigError: an unknown type name or option (its key path).
    """

    def __init__(self, options: Mapping[str, Mapping[str, object] | None] | None = None,
                 new_features: Mapping[str, str] | None = None, key: str = ""):
        self._key = key
        self._options = {str(n): dict(o or {}) for n, o in (options or {}).items()}
        self._new = {str(k): str(v) for k, v in (new_features or {}).items()}
        self._instances: dict[str, FeatureType] = {}
        for name in self._options:
            self.get(name)
        for kind, name in self._new.items():
            try:
                feature_class(name)
            except UnknownFeatureTypeError as e:
                raise ConfigError(str(e), _join(key, f"new_features.{kind}")) from None

    def get(self, name: str) -> FeatureType:
        """This pipeline's instance of the feature type ``name``."""
        inst = self._instances.get(name)
        if inst is not None:
            return inst
        path = _join(self._key, f"feature_types.{name}")
        try:
            cls = feature_class(name)
        except UnknownFeatureTypeError as e:
            if name not in self._options:
                raise
            raise ConfigError(str(e), path) from None
        try:
            inst = cls.from_options(self._options.get(name, {}))
        except ConfigError as e:
            raise ConfigError(e.message, f"{path}.{e.key}" if e.key else path) from None
        self._instances[name] = inst
        return inst

    def for_kind(self, kind: Hashable) -> FeatureType:
        """The instance new features of measurement ``kind`` get."""
        name = self._new.get(_kind_key(kind))
        return self.get(name if name else default_feature_type(kind))

    def __iter__(self) -> Iterator[FeatureType]:
        """The instances built so far."""
        return iter(list(self._instances.values()))

    def __repr__(self) -> str:
        return f"FeatureTypes({sorted(self._instances)})"
