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
import math
import sys
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar, Union, cast, get_args, get_origin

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

    def register(self, name: str) -> Callable[[type[T]], type[T]]:
        def deco(cls: type[T]) -> type[T]:
            self._types[name] = cls
            cls.type_name = name  # type: ignore[attr-defined]
            return cls

        return deco

    def get(self, name: str, key: str) -> type:
        if not isinstance(name, str):
            raise ConfigError(f"expected a {self.what} type name, got {_short(name)}", key)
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


def _describe(tp: Any) -> str:
    """The accepted form of a value of type ``tp``, for messages."""
    origin = get_origin(tp)
    if origin in (list, tuple, collections.abc.Sequence):
        return "a list"
    if origin in (dict, collections.abc.Mapping):
        return "a mapping"
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        keys = ", ".join(f.name for f in dataclasses.fields(tp) if f.init)
        return f"a mapping {{{keys}}}"
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false"}.get(
        tp, _type_name(tp))


def _convert(value: Any, tp: Any, path: str, allow_inf: bool = False) -> Any:
    """``value`` converted to ``tp``; numbers must be finite unless ``allow_inf`` (the
    key's default is itself infinite: an unlimited bound)."""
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
                return _convert(value, a, path, allow_inf)
            except ConfigError as e:
                errors.append((a, e))
        if len(errors) == 1:
            raise errors[0][1]
        # the branch of the value's own kind explains best what is wrong inside it
        same_kind = [e for a, e in errors if _same_kind(value, a)]
        forms = " or ".join(_describe(a) for a in args if a is not type(None))
        if len(same_kind) == 1:
            err = same_kind[0]
            if err.key is not None and err.key.rsplit(".", 1)[0] == path:  # a key of this level
                raise ConfigError(f"{err.message}; {path} is {forms}", err.key) from None
            raise err
        raise ConfigError(f"expected {forms}; got {_short(value)}", path)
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
            return tuple(_convert(v, a, f"{path}[{i}]", allow_inf)
                         for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [_convert(v, item, f"{path}[{i}]", allow_inf) for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin in (dict, collections.abc.Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"expected a mapping, got {value!r}", path)
        kt, vt = get_args(tp) or (Any, Any)
        return {_convert(k, kt, path): _convert(v, vt, _join(path, str(k)), allow_inf)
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
        try:
            v = float(value)
        except OverflowError:  # an integer beyond the float range
            raise ConfigError(f"{_short(value)} is out of range", path) from None
        if v != v:
            raise ConfigError("expected a number, got NaN", path)
        if math.isinf(v) and not allow_inf:
            raise ConfigError(f"must be finite, got {v}", path)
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


def _same_kind(value: Any, tp: Any) -> bool:
    """True when ``value`` is the kind of data ``tp`` is read from (a mapping for a
    dataclass or mapping type, a list for a list type)."""
    origin = get_origin(tp)
    if isinstance(value, Mapping):
        return origin in (dict, collections.abc.Mapping) or (
            isinstance(tp, type) and dataclasses.is_dataclass(tp))
    if isinstance(value, (list, tuple)):
        return origin in (list, tuple, collections.abc.Sequence)
    return False


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _infinite_default(f: dataclasses.Field[Any]) -> bool:
    d = f.default
    return isinstance(d, float) and math.isinf(d)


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
            kwargs[name] = _convert(data[name], hints[name], _join(path, name),
                                    allow_inf=_infinite_default(f))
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
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"cannot read: {e.strerror}", source=str(path)) from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"not a YAML or TOML text file (byte 0x{e.object[e.start]:02x} at "
                          f"offset {e.start} is not UTF-8)", source=str(path)) from None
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
            data = yaml.load(text, Loader=StrictLoader)  # noqa: S506 - a SafeLoader
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            where = f" (line {mark.line + 1})" if mark is not None else ""
            if isinstance(e, yaml.reader.ReaderError):
                problem = f"character {e.character!r} at offset {e.position} is not allowed"
            else:
                problem = " ".join(str(getattr(e, "problem", None) or e).split())
            raise ConfigError(f"not valid YAML{where}: {problem}", source=str(path)) from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError("the top level must be a mapping", source=str(path))
    return data


def _strict_loader() -> type:
    """A ``yaml.SafeLoader`` that refuses a key given twice in one mapping (naming the line)
    and reads numbers as YAML 1.2 does (``1e9``, ``1.0e9`` and ``-2E-3`` are numbers, not
    the strings YAML 1.1 makes of them); ``.inf`` and ``.nan`` keep their YAML meaning."""
    import re

    import yaml

    class Loader(yaml.SafeLoader):  # type: ignore[misc]  # PyYAML ships no type stubs
        pass

    def mapping(loader: yaml.SafeLoader, node: yaml.MappingNode) -> dict[Any, Any]:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            key = loader.construct_object(key_node, deep=True)
            line = key_node.start_mark.line + 1
            try:
                first = seen.setdefault(key, line)
            except TypeError:
                continue  # an unhashable key: construct_mapping refuses it below
            if first != line:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicated key {key!r} (first given on line {first})",
                    key_node.start_mark)
        return cast(dict[Any, Any], loader.construct_mapping(node, deep=True))

    Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, mapping)
    Loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
        list("-+0123456789"))
    return Loader


StrictLoader = _strict_loader()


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

