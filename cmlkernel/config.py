"""Typed configuration: dataclasses loaded from YAML/TOML mappings with key-path errors.

One dataclass per subsystem, nested under a root. :func:`from_mapping` walks the type hints
of a dataclass and converts a plain mapping (from YAML, TOML or code), refusing unknown
keys, wrong types and impossible values with a :class:`~cmlkernel.errors.ConfigError` that
names the key path (``sensors[0].sigma_range``). Validation rules live in each dataclass's
``__post_init__`` and raise through :func:`require`; the loader prefixes the path.

Polymorphic fields (a list of sensors of several types) use a :class:`Registry`: the base
class holds the registry and the mapping's ``type`` key picks the subclass.

:func:`to_mapping` turns a config back into plain data, so every run can save the resolved
configuration next to its results.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import enum
import sys
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar, Union, get_args, get_origin

from cmlkernel.errors import ConfigError

T = TypeVar("T")
E = TypeVar("E", bound=enum.Enum)


def coerce_enum(cls: type[E], value: Any, key: str, what: str | None = None) -> E:
    """``value`` as a member of the enum ``cls`` (members pass through), or
    :class:`ConfigError` for ``key`` listing the valid values; ``what`` names the choice in
    the message (default: the key's last part)."""
    try:
        return cls(value)
    except ValueError:
        names = ", ".join(str(m.value) for m in cls)
        label = what or key.rsplit(".", 1)[-1]
        raise ConfigError(f"unknown {label} {value!r} (one of {names})", key=key) from None


def require(condition: bool, key: str, message: str) -> None:
    """Raise :class:`ConfigError` for ``key`` unless ``condition`` holds."""
    if not condition:
        raise ConfigError(message, key)


class Registry:
    """Name -> dataclass registry for polymorphic config fields selected by ``type``."""

    def __init__(self, what: str):
        self.what = what
        self._types: dict[str, type] = {}

    def register(self, name: str):
        def deco(cls: type[T]) -> type[T]:
            self._types[name] = cls
            cls.type_name = name  # type: ignore[attr-defined]
            return cls

        return deco

    def get(self, name: str, key: str) -> type:
        if name not in self._types:
            known = ", ".join(sorted(self._types))
            raise ConfigError(f"unknown {self.what} type {name!r} (known: {known})", key)
        return self._types[name]

    def names(self) -> list[str]:
        return sorted(self._types)


def _join(path: str, key: str) -> str:
    if key.startswith("["):
        return path + key
    return f"{path}.{key}" if path else key


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, path: str) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, path)
            except ConfigError as e:
                errors.append(e)
        if len(errors) == 1:
            raise errors[0]
        # a mapping given where one alternative is a dataclass: that one's error names the key
        shaped = [e for a, e in zip([a for a in args if a is not type(None)], errors)
                  if isinstance(value, Mapping) and dataclasses.is_dataclass(a)]
        if len(shaped) == 1:
            raise shaped[0]
        names = " or ".join(_type_name(a) for a in args if a is not type(None))
        raise ConfigError(f"expected {names}, got {value!r}", path)
    if origin is typing.Literal:
        allowed = get_args(tp)
        if value not in allowed:
            raise ConfigError(f"must be one of {', '.join(map(str, allowed))}; got {value!r}", path)
        return value
    if origin in (list, tuple, collections.abc.Sequence):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"expected a list, got {type(value).__name__} {value!r}", path)
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"expected {len(args)} items, got {len(value)}", path)
            return tuple(_convert(v, a, f"{path}[{i}]")
                         for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [_convert(v, item, f"{path}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin in (dict, collections.abc.Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"expected a mapping, got {value!r}", path)
        kt, vt = get_args(tp) or (Any, Any)
        return {_convert(k, kt, path): _convert(v, vt, _join(path, str(k)))
                for k, v in value.items()}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return from_mapping(tp, value, path)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            names = ", ".join(str(m.value) for m in tp)
            raise ConfigError(f"must be one of {names}; got {value!r}", path) from None
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"expected true or false, got {value!r}", path)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"expected an integer, got {value!r}", path)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"expected a number, got {value!r}", path)
        v = float(value)
        if v != v:
            raise ConfigError("expected a number, got NaN", path)
        return v
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"expected a string, got {value!r}", path)
        return value
    if isinstance(tp, type):
        if not isinstance(value, tp):
            raise ConfigError(f"expected {tp.__name__}, got {value!r}", path)
        return value
    return value


def from_mapping(cls: type[T], data: Any, path: str = "") -> T:
    """Build the dataclass ``cls`` from ``data`` (a mapping), validating every key.

    A base class with a ``registry: ClassVar[Registry]`` is polymorphic: ``data["type"]``
    selects the registered subclass.
    """
    if isinstance(data, cls):
        return data
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"expected a mapping, got {type(data).__name__} {data!r}", path or None)
    reg = cls.__dict__.get("registry")
    if isinstance(reg, Registry):
        if "type" not in data:
            raise ConfigError(f"missing key 'type' (one of {', '.join(reg.names())})", path or None)
        cls = reg.get(data["type"], _join(path, "type"))
        data = {k: v for k, v in data.items() if k != "type"}
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"from_mapping() needs a dataclass type, got {cls!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"unknown key {key!r} (known keys: {known})", _join(path, str(key)))
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _convert(data[name], hints[name], _join(path, name))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError("missing required key", _join(path, name))
    try:
        return cls(**kwargs)
    except ConfigError as e:
        if e.key is None or not path:
            raise ConfigError(e.message, _join(path, e.key or "") or None) from None
        raise ConfigError(e.message, _join(path, e.key)) from None


def to_mapping(obj: Any) -> Any:
    """Plain data (dicts, lists, numbers, strings) of a config, ``type`` keys included."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out: dict[str, Any] = {}
        tn = getattr(type(obj), "type_name", None)
        if tn is not None:
            out["type"] = tn
        for f in dataclasses.fields(obj):
            if f.init and not f.name.startswith("_"):
                out[f.name] = to_mapping(getattr(obj, f.name))
        return out
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (list, tuple)):
        return [to_mapping(v) for v in obj]
    if isinstance(obj, Mapping):
        return {str(k): to_mapping(v) for k, v in obj.items()}
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return obj


def read_mapping(path: str | Path) -> dict[str, Any]:
    """Read a YAML (``.yaml``/``.yml``) or TOML (``.toml``) file into a mapping."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"cannot read: {e.strerror}", source=str(path)) from None
    if path.suffix == ".toml":
        if sys.version_info >= (3, 11):
            import tomllib
        else:  # pragma: no cover - Python 3.10 reads TOML with tomli, the same parser
            import tomli as tomllib

        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"not valid TOML: {e}", source=str(path)) from None
    else:
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            where = f" (line {mark.line + 1})" if mark is not None else ""
            raise ConfigError(f"not valid YAML{where}: {getattr(e, 'problem', e)}",
                              source=str(path)) from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError("the top level must be a mapping", source=str(path))
    return data


def load(cls: type[T], path: str | Path) -> T:
    """Load and validate ``cls`` from a YAML or TOML file; errors name the file and key."""
    data = read_mapping(path)
    try:
        return from_mapping(cls, data)
    except ConfigError as e:
        raise ConfigError(e.message, e.key, str(path)) from None


def save_yaml(obj: Any, path: str | Path) -> None:
    """Write a config (dataclass or mapping) as YAML."""
    import yaml

    Path(path).write_text(yaml.safe_dump(to_mapping(obj), sort_keys=False))

