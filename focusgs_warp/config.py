"""Strict loading of frozen config dataclasses from YAML / dicts, with layers and dotted overrides.

The type checks of every config live here, once. :func:`from_dict` converts a plain dict (YAML) to a
dataclass; :func:`check_fields`, called first in a config's ``__post_init__``, applies the same conversion
to a config built in Python, so both paths give the same errors and the same values (lists become tuples,
strings enums, ints floats, dicts nested configs; a dict changes only the keys it states of the field's
default). A config's own ``__post_init__`` then checks only ranges and how its fields relate. Unknown keys, wrong types and bad values fail with the full field path in the
message (``model.completion.n_queries: expected int, got str``). Nested dataclasses, tuples, lists, enums,
``Literal`` choices and ``X | None`` are supported.

A composed config (:mod:`focusgs_warp.presets`) is a stack of partial YAML files: :func:`check_layer`
checks one file on its own (keys and types, naming the file), :func:`merge` puts a layer on top of another.
"""

from __future__ import annotations

import copy
import dataclasses
import enum
import functools
import os
import re
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

import yaml

from focusgs_warp.errors import UserError

T = TypeVar("T")


class ConfigError(UserError):
    """A config value or key is invalid; the message starts with the field path."""


class ConfigTypeError(ConfigError, TypeError):
    """A config value has the wrong type (also a ``TypeError``, what Python code building a config expects)."""


def from_dict(cls: type[T], data: Mapping[str, Any] | None, *, path: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; missing keys take the defaults, unknown keys fail."""
    if data is None:
        data = {}
    hints, names = _check_keys(cls, data, path)
    kwargs = {k: _convert(hints[k], _over_default(cls, k, v), _join(path, k)) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        field_name = re.split(r"[\[.:\s]", str(exc), maxsplit=1)[0]
        if field_name in names:  # "kernel_size: expected ..." -> "model.ambiguity.kernel_size: expected ..."
            raise ConfigError(_join(path, str(exc))) from exc
        raise ConfigError(f"{path or cls.__name__}: {exc}") from exc


def check_fields(cfg) -> None:
    """Type-check and convert the fields of ``cfg`` (a frozen dataclass) as :func:`from_dict` does.

    Call it first in ``__post_init__``: a config built in Python (``PixelBranchConfig(unet_channels=[32, 64])``,
    ``dataclasses.replace(cfg, query_source="oracle")``) then holds the values the loader would build, or
    fails with the loader's message naming the field.
    """
    hints, _ = _fields(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        converted = _convert(hints[f.name], _over_default(type(cfg), f.name, value), f.name)
        if converted is not value:
            object.__setattr__(cfg, f.name, converted)


def check_layer(cls: type, data: Mapping[str, Any] | None, *, path: str = "") -> None:
    """Check one layer of a composed config (a partial mapping of ``cls``) on its own: every key is a field
    and every value has its field's type. Nothing is built, so a layer may leave anything out, and checks
    that relate several fields wait until the layers are merged."""
    if data is None:
        return
    hints, _ = _check_keys(cls, data, path)
    for key, value in data.items():
        section = _section(hints[key])
        if section is not None and isinstance(value, Mapping):
            check_layer(section, value, path=_join(path, key))
        else:
            _convert(hints[key], value, _join(path, key))


def merge(base: Mapping[str, Any], layer: Mapping[str, Any]) -> dict:
    """``base`` with ``layer`` on top (copies): mappings merge key by key; any other value of ``layer`` (a
    number, a list, ``null``) replaces what ``base`` had, so ``completion: null`` removes a whole section."""
    out = copy.deepcopy(dict(base))
    for key, value in layer.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def to_dict(cfg) -> dict:
    """Plain-data view of a config (enums as their values, tuples as lists), YAML-safe."""
    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, enum.Enum):
            return v.value
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    return plain(cfg)


def read_yaml(path: str) -> dict:
    """The top-level mapping of a YAML file ({} for an empty file); a missing, unreadable or malformed file
    is a :class:`ConfigError` naming it."""
    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: expected a YAML file, got a folder") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text (YAML) file ({exc.reason})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({' '.join(str(exc).split())})") from exc
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a mapping of sections (model, loss, trainer, ...) at the top level, "
                          f"got a {type(data).__name__}")
    return dict(data)


def load_yaml(cls: type[T], path: str, overrides: Sequence[str] = ()) -> T:
    """Load ``cls`` from a YAML file, then apply ``key.sub=value`` overrides (values parsed as YAML)."""
    return from_dict(cls, apply_overrides(read_yaml(path), overrides))


def apply_overrides(data: Mapping[str, Any], overrides: Sequence[str]) -> dict:
    """A copy of ``data`` with each ``a.b.c=value`` override set (value parsed as YAML)."""
    out = copy.deepcopy(dict(data))
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected key.path=value")
        key, raw = item.split("=", 1)
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: {p} is not a section")
        node[parts[-1]] = yaml.safe_load(raw)
    return out


@functools.cache
def _fields(cls: type) -> tuple[dict[str, Any], frozenset[str]]:
    """(type hints, names of the init fields) of dataclass ``cls``."""
    return typing.get_type_hints(cls), frozenset(f.name for f in dataclasses.fields(cls) if f.init)


def _over_default(cls: type, name: str, value):
    """A mapping given for a nested config field, on top of that field's default: a partial section changes only
    the keys it states, also where the parent's default differs from the nested class's own defaults (e.g.
    ``CompletionConfig.attention``, whose default concatenates while the attention class's default adds)."""
    if not isinstance(value, Mapping):
        return value
    default = _field_default(next(f for f in dataclasses.fields(cls) if f.name == name))
    if not dataclasses.is_dataclass(default) or isinstance(default, type):
        return value
    return merge(to_dict(default), value)


def _field_default(f: dataclasses.Field):
    """The default value of dataclass field ``f`` (``dataclasses.MISSING`` when it has none)."""
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def fill_defaults(cls: type, data: dict, default=None) -> None:
    """Write into ``data`` (a plain dict of dataclass ``cls``, in place) every init field it lacks, at the value
    :func:`from_dict` would give it: the field's default, or inside a nested section the parent field's default
    (``default``, as :func:`_over_default` merges it). Present sections are filled the same way; fields without
    a default are left out."""
    hints, names = _fields(cls)
    for f in dataclasses.fields(cls):
        if f.name not in names:
            continue
        value = _field_default(f) if default is None else getattr(default, f.name)
        if f.name in data:
            section = _section(hints[f.name])
            if section is not None and isinstance(data[f.name], Mapping):
                fill_defaults(section, data[f.name], value if dataclasses.is_dataclass(value) else None)
        elif value is not dataclasses.MISSING:
            data[f.name] = to_dict(value)


def _check_keys(cls: type, data, path: str) -> tuple[dict[str, Any], frozenset[str]]:
    if not isinstance(data, Mapping):
        raise ConfigTypeError(f"{path or cls.__name__}: expected a mapping, got {type(data).__name__}")
    hints, names = _fields(cls)
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{_join(path, unknown[0])}: unknown key (known: {', '.join(sorted(names))})")
    return hints, names


def _section(tp) -> type | None:
    """The dataclass of a field typed ``Config`` or ``Config | None``, else None."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        tp = inner[0] if len(inner) == 1 else None
    return tp if dataclasses.is_dataclass(tp) else None


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _convert(tp, value, path: str):
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return _convert(arg, value, path)
            except ConfigError as exc:
                errors.append(exc)
        if len(errors) == 1:
            raise errors[0]
        error = ConfigTypeError if all(isinstance(e, ConfigTypeError) for e in errors) else ConfigError
        raise error(f"{path}: no type of {tp} accepts {value!r}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{path}: expected one of {list(args)}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        return value if isinstance(value, tp) else from_dict(tp, value, path=path)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            raise ConfigError(f"{path}: expected one of {[e.value for e in tp]}, got {value!r}") from None
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigTypeError(f"{path}: expected a list, got {type(value).__name__}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{path}: expected {len(args)} items, got {len(value)}")
            return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
        item = args[0] if args else Any
        seq = [_convert(item, v, f"{path}[{i}]") for i, v in enumerate(value)]
        return tuple(seq) if origin is tuple else seq
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigTypeError(f"{path}: expected float, got {type(value).__name__}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigTypeError(f"{path}: expected int, got {type(value).__name__}")
        return value
    if tp is str and isinstance(value, os.PathLike):  # a pathlib.Path given in Python is stored as its string
        return os.fspath(value)
    if tp in (str, bool):
        if not isinstance(value, tp):
            raise ConfigTypeError(f"{path}: expected {tp.__name__}, got {type(value).__name__}")
        return value
    return value
