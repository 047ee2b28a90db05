"""Typed dataclass configs built from plain mappings (TOML files, CLI overrides), validated on load.

``from_mapping`` checks that every key names a field and that every value has the field's type, and
fails with a :class:`~crowdpilot.errors.ConfigError` naming the source, the dotted field and the value.
Two checks hold for every config: a float is finite (TOML writes ``inf`` and ``nan``; no field
means them, and ``inf`` passes range checks such as ``>= 0``), and a field named ``seed`` or
``*_seed`` is not negative (NumPy and Gymnasium refuse negative seeds).
Range checks live in each dataclass's ``__post_init__`` and call :func:`require`. A field retired
from a config is unknown to it (a file naming it is refused); records made before it was retired
are read through :func:`without_retired`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from crowdpilot.data.files import standard_json
from crowdpilot.errors import ConfigError

T = TypeVar("T")


def require(condition: bool, field: str, value: Any, expectation: str) -> None:
    """Raise ConfigError ``field=value: expectation`` unless ``condition`` holds."""
    if not condition:
        raise ConfigError(f"{field}={value!r}: {expectation}")


def require_positive(obj: Any, prefix: str, names: tuple[str, ...]) -> None:
    """``require`` that each named field of ``obj`` is above zero; errors read ``prefix.field=value``."""
    for name in names:
        value = getattr(obj, name)
        require(value > 0, f"{prefix}.{name}", value, "must be positive")


def _convert(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return _build(tp, value, where)
    if origin in (types.UnionType, typing.Union):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value, where)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}={value!r}: expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}={value!r}: expected {len(args)} values")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}={value!r}: expected a number")
        if not math.isfinite(value):
            raise ConfigError(f"{where}={value!r}: expected a finite number")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}={value!r}: expected an integer")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}={value!r}: expected true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}={value!r}: expected a string")
        return value
    return value


def _at(where: str, message: str) -> str:
    """``message`` said at ``where`` (a dotted place in the config; empty at the top)."""
    return f"{where}: {message}" if where else message


def _placed(where: str, fields: Mapping[str, Any], message: str) -> str:
    """A ``__post_init__`` message of the dataclass at ``where`` with its field's full dotted name.

    A dataclass names its own fields under its usual prefix (``train.epochs``, ``layout.surface``)
    or none (``split``); nested as ``bc`` or ``dagger.train`` the field is ``bc.epochs`` or
    ``dagger.train.epochs``, and saying the place twice (``layout: layout.surface``) helps nobody.
    """
    head = re.match(r"(?:[A-Za-z_]\w*\.)?([A-Za-z_]\w*)(?=[=:\[ ]|$)", message)
    if where and head and head.group(1) in fields:
        return f"{where}.{message[len(head.group(0)) - len(head.group(1)):]}"
    return _at(where, message)


def _build(cls: type[T], data: Mapping[str, Any], where: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(_at(where, f"unknown field {unknown[0]!r} (known: {', '.join(sorted(fields))})"))
    required = [n for n, f in fields.items() if f.default is dataclasses.MISSING
                and f.default_factory is dataclasses.MISSING and n not in data]
    if required:
        raise ConfigError(_at(where, f"no {required[0]!r} field (it has no default)"))
    kwargs = {}
    for name, value in data.items():
        field = f"{where}.{name}" if where else name
        kwargs[name] = _convert(hints[name], value, field)
        if (name == "seed" or name.endswith("_seed")) and isinstance(kwargs[name], int):
            require(kwargs[name] >= 0, field, kwargs[name], "a seed is a non-negative integer")
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(_placed(where, fields, str(exc))) from None


def from_mapping(cls: type[T], data: Mapping[str, Any], source: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; ``source`` (a file name) prefixes every error."""
    try:
        return _build(cls, data, "")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}" if source else str(exc)) from None


def without_retired(cls: Any, data: Any) -> Any:
    """``data``, a recorded mapping of dataclass ``cls`` (a run's ``run.json`` config, a checkpoint's
    training config), less the fields that ``cls`` or a dataclass nested in it has retired, where a
    field holds the value that always runs now (``cls.RETIRED``: name -> that value): a record made
    before a toggle was retired, at the setting kept, reads as one made now. A retired field at
    another value stays, so loading names it (an unknown field) and a comparison shows it."""
    if not isinstance(data, Mapping) or not dataclasses.is_dataclass(cls):
        return data
    retired = getattr(cls, "RETIRED", {})
    hints = typing.get_type_hints(cls)
    out = {}
    for key, value in data.items():
        if key in retired and type(value) is type(retired[key]) and value == retired[key]:
            continue
        out[key] = without_retired(hints[key], value) if key in hints else value
    return out


def with_added(cls: Any, data: Any) -> Any:
    """``data``, a recorded mapping of dataclass ``cls``, with each field ``cls`` added since at the
    value records made before it ran with (``cls.ADDED``: name -> that value, where the field's
    default does something else): so an old run reads as what it was, not as the new default."""
    if not isinstance(data, Mapping):
        return data
    added = getattr(cls, "ADDED", {})
    return {**{k: v for k, v in added.items() if k not in data}, **data}


def read_as_now(cls: Any, recorded: Any, source: str) -> Any:
    """``recorded``, a mapping of dataclass ``cls`` as a record keeps it, as this crowdpilot reads
    it: the fields added since at their defaults, in JSON's types (what a record written now holds);
    as recorded when it does not load (a field since removed, a value now refused), so a comparison
    with the settings asked for now names the difference."""
    if not isinstance(recorded, Mapping):
        return recorded
    try:
        loaded = from_mapping(cls, recorded, source=source)
    except ConfigError:
        return recorded
    return json.loads(standard_json(dataclasses.asdict(loaded)))


def first_difference(have: Any, want: Any, where: str = "config") -> str:
    """The first place where two JSON-like values differ, as "where: <have> there, <want> now" (a
    recorded setting against the one asked for now; nested dicts walked key by key)."""
    if isinstance(have, dict) and isinstance(want, dict):
        for k in sorted(set(have) | set(want)):
            if have.get(k) != want.get(k):
                return first_difference(have.get(k), want.get(k), f"{where}.{k}")
    return f"{where}: {_short(have)} there, {_short(want)} now"


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."
