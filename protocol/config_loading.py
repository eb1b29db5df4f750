"""The config loader: typed dataclass sections with one help text per field, read from TOML.

Every section of the system's config is a dataclass whose fields are declared with
:func:`setting`, so each one carries its own documentation (``gcrl config --help``
prints it) and what it may hold (a range, choices, a pattern). :func:`resolve_config`
is the one way a config is built: it reads a TOML file (or a dict of settings), applies
``--set key=value`` overrides, and validates as it builds: an unknown key (with the
closest valid name), a wrong type, a value outside its choices, pattern or range
(``setting(..., ge=0)``) raises :class:`ConfigError` naming the key and what is allowed.
Values are taken by meaning where that is unambiguous: a float that is a whole number
fills an int field (``1e6``), one string fills a list of strings (one Zenoh locator).
Configs are frozen once built; :func:`with_settings` derives a changed one through the
same path.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import re
import types
import typing
from collections.abc import Collection, Iterable
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

import tomllib

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or override names an unknown key or holds an impossible value."""


BOUNDS = ("ge", "gt", "le", "lt")  # >=, >, <=, < : the range a numeric setting may take


def setting(default: Any, help: str, *, ge: float | None = None, gt: float | None = None,
            le: float | None = None, lt: float | None = None, choices: Collection[Any] | None = None,
            pattern: str | None = None, pattern_means: str = "", fix: str = "", **kwargs: Any) -> Any:
    """Declare a config field with its help text and what values it may take: for numbers a
    range (``ge``/``gt``: at least / more than, ``le``/``lt``: at most / less than); for any
    value ``choices`` (a collection, read when checked, so a table that grows, such as the
    detector backends, is always current); for strings a ``pattern`` the whole value must
    match, ``pattern_means`` saying in words what it matches. ``fix`` tells a user what to do
    when a choice or pattern is missed. Every way of building a section checks them
    (:func:`check_settings`), and ``gcrl config`` shows them. Mutable defaults are copied per
    instance."""
    metadata: dict[str, Any] = {"help": help}
    metadata.update({name: bound for name, bound in zip(BOUNDS, (ge, gt, le, lt)) if bound is not None})
    if choices is not None:
        metadata["choices"] = choices
    if pattern is not None:
        metadata["pattern"], metadata["pattern_means"] = pattern, pattern_means or f"a match of {pattern!r}"
    if fix:
        metadata["fix"] = fix
    if isinstance(default, (list, dict)):
        return dataclasses.field(
            default_factory=lambda: type(default)(default), metadata=metadata, **kwargs
        )
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(tp))
    if origin is not None:
        return f"{origin.__name__}[{', '.join(_type_name(a) for a in get_args(tp))}]"
    return getattr(tp, "__name__", str(tp))


def _number(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else repr(x)


def range_text(metadata: Any) -> str:
    """The range a field declares, in words ("" when it declares none): 'between 0 and 1',
    '1 or more', 'more than 0', 'more than 0 and at most 1'."""
    lo = (("ge", metadata["ge"]) if "ge" in metadata else ("gt", metadata["gt"]) if "gt" in metadata else None)
    hi = (("le", metadata["le"]) if "le" in metadata else ("lt", metadata["lt"]) if "lt" in metadata else None)
    if lo and hi and lo[0] == "ge" and hi[0] == "le":
        return f"between {_number(lo[1])} and {_number(hi[1])}"
    words = {"ge": "at least", "gt": "more than", "le": "at most", "lt": "less than"}
    if lo and not hi:
        return f"{_number(lo[1])} or more" if lo[0] == "ge" else f"more than {_number(lo[1])}"
    if hi and not lo:
        return f"{_number(hi[1])} or less" if hi[0] == "le" else f"less than {_number(hi[1])}"
    if lo and hi:
        return f"{words[lo[0]]} {_number(lo[1])} and {words[hi[0]]} {_number(hi[1])}"
    return ""


def allowed_text(metadata: Any) -> str:
    """What a field declares it may hold, in words ("" when it declares nothing): its range,
    its choices or what its pattern means."""
    if "choices" in metadata:
        return "one of " + ", ".join(map(repr, metadata["choices"]))
    if "pattern" in metadata:
        return str(metadata["pattern_means"])
    return range_text(metadata)


def check_declared(value: Any, metadata: Any, key: str) -> None:
    """Raise ConfigError when a value lies outside what its field declares: its range (numbers),
    its choices, its pattern (strings). The message names the key, the value and what is allowed."""
    fix = f"; {metadata['fix']}" if "fix" in metadata else ""
    if "choices" in metadata and value not in metadata["choices"]:
        raise ConfigError(
            f"'{key}' = {value!r} is not allowed; choose one of {', '.join(map(repr, metadata['choices']))}{fix}"
        )
    if "pattern" in metadata and isinstance(value, str) and not re.fullmatch(metadata["pattern"], value):
        raise ConfigError(f"{key} = {value!r} is not {metadata['pattern_means']}{fix}")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    inside = (("ge" not in metadata or value >= metadata["ge"]) and ("gt" not in metadata or value > metadata["gt"])
              and ("le" not in metadata or value <= metadata["le"]) and ("lt" not in metadata or value < metadata["lt"]))
    if not inside:  # NaN too: it compares false with every bound
        raise ConfigError(f"{key} = {value!r} must be {range_text(metadata)}")


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against annotation ``tp``; return it (ints widen to float, a whole
    float narrows to int, one string becomes a list of one)."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"'{key}' must be a table of settings, got {value!r}")
        return _build(tp, value, key)
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise ConfigError(
                f"'{key}' = {value!r} is not allowed; choose one of {', '.join(map(repr, choices))}"
            )
        return value
    if origin in (Union, types.UnionType):
        for option in get_args(tp):
            if option is type(None) and value is None:
                return None
            try:
                return _coerce(value, option, key)
            except ConfigError:
                continue
        raise ConfigError(f"'{key}' = {value!r} must be {_type_name(tp)}")
    if origin is list:
        (item_tp,) = get_args(tp)
        if isinstance(value, str) and item_tp is str:
            value = [value]  # zenoh.connect=tcp/host:7447: one locator
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"'{key}' must be a list of {_type_name(item_tp)}, got {value!r}")
        return [_coerce(v, item_tp, f"{key}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        key_tp, val_tp = get_args(tp)
        if not isinstance(value, dict):
            raise ConfigError(f"'{key}' must be a table, got {value!r}")
        return {_coerce(k, key_tp, key): _coerce(v, val_tp, f"{key}.{k}") for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"'{key}' must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, float) and value.is_integer():
            return int(value)  # run.total_steps=1e6
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"'{key}' must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"'{key}' must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"'{key}' must be a string, got {value!r}")
        return value
    raise ConfigError(f"'{key}': unsupported setting type {tp!r}")


def check_settings(instance: Any) -> None:
    """Check every field of a built section against its annotation (types, Literal choices).

    Sections call it from ``__post_init__``, so a value is checked the same way however the
    section was made: by the loader, by hand, or with ``dataclasses.replace``."""
    hints = typing.get_type_hints(type(instance))
    for f in dataclasses.fields(instance):
        value = getattr(instance, f.name)
        checked = _coerce(value, hints[f.name], f.name)
        check_declared(checked, f.metadata, f.name)
        if checked is not value and not dataclasses.is_dataclass(checked):
            object.__setattr__(instance, f.name, checked)  # ints widen to float, as the loader does


def _build(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        full = f"{prefix}.{key}" if prefix else key
        if key not in fields:
            close = difflib.get_close_matches(key, list(fields), n=1, cutoff=0.6)
            hint = f"did you mean '{prefix + '.' if prefix else ''}{close[0]}'? " if close else ""
            raise ConfigError(f"unknown key '{full}'; {hint}valid keys here: {', '.join(sorted(fields))}")
        kwargs[key] = _coerce(value, hints[key], full)
        check_declared(kwargs[key], fields[key].metadata, full)
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        if prefix and not str(exc).startswith(f"'{prefix}"):
            raise ConfigError(f"in [{prefix}]: {exc}") from None
        raise


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"actors.count=8"`` -> (["actors", "count"], 8); values are TOML, else plain strings."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like section.key=value")
    key, raw = text.split("=", 1)
    path = [p for p in key.strip().split(".") if p]
    if not path:
        raise ConfigError(f"override {text!r} has an empty key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return path, value


Override = Union[str, tuple[str, Any]]  # "section.key=value" as --set takes it, or ("section.key", value)


def apply_overrides(data: dict[str, Any], overrides: Iterable[Override]) -> dict[str, Any]:
    """``data`` with each override written in, as ``--set`` writes it (nested tables made as needed)."""
    for override in overrides:
        if isinstance(override, str):
            path, value = parse_override(override)
        else:
            path, value = [p for p in override[0].split(".") if p], override[1]
        node = data
        for part in path[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"override {override!r}: '{part}' is a value, not a section")
            node = child
        node[path[-1]] = value
    return data


def read_toml(path: str | Path, _chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A TOML config as a dict. A top-level ``extends = "other.toml"`` (relative to this
    file) starts from that file's settings, section by section, and this file's win."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {str(path)!r} is not valid TOML: {exc}") from None
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str):
        raise ConfigError(f"{str(path)!r}: extends must be a file name (a string), not {base!r}")
    chain = (*_chain, path.resolve())
    parent = (path.parent / base).resolve()
    if parent in chain:
        raise ConfigError(f"{str(path)!r}: extends {base!r} makes a cycle ({' -> '.join(p.name for p in chain)})")
    return _merged(read_toml(parent, chain), data)


def _merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merged(merged[key], value)
        else:
            merged[key] = value
    return merged


def resolve_config(cls: type[T], path: str | Path | None = None, overrides: Iterable[Override] = (), *,
                   settings: dict[str, Any] | None = None, where: str = "") -> T:
    """Build a config the one way every config is built (a role's command line, the launcher,
    eval, the report, the tests): the defaults, under the settings of a TOML file (``path``,
    with its ``extends`` chain) or of a dict (``settings``, e.g. a run's saved config; not
    changed), under ``overrides`` (``--set`` strings or ``(key, value)`` pairs). Every value is
    checked as its field declares; the sections' cross-field rules and derived values (e.g.
    ``SystemConfig.__post_init__``) apply on construction. ``where`` prefixes every key named."""
    if settings is not None:
        data = copy.deepcopy(settings)
    else:
        data = read_toml(path) if path is not None else {}
    return _build(cls, apply_overrides(data, overrides), where)


def with_settings(config: T, changes: dict[str, Any]) -> T:
    """A new config: ``config`` with ``changes`` (``{"zenoh.connect": [hub]}``) applied as
    ``--set`` applies them, then checked and derived again by :func:`resolve_config`. Configs
    are frozen once built, so this is how a role or a tool derives one from another."""
    return resolve_config(type(config), settings=to_dict(config), overrides=list(changes.items()))


def load_config(cls: type[T], path: str | Path | None = None, overrides: list[str] | None = None) -> T:
    """:func:`resolve_config` of a TOML file (or the defaults) plus ``key=value`` overrides."""
    return resolve_config(cls, path, list(overrides or []))


def from_dict(cls: type[T], data: dict[str, Any], where: str = "") -> T:
    """:func:`resolve_config` of a dict of settings; ``where`` prefixes every key named."""
    return resolve_config(cls, settings=data, where=where)


def to_dict(config: Any) -> dict[str, Any]:
    return dataclasses.asdict(config)


def describe(cls: type, prefix: str = "") -> list[tuple[str, str, Any, str]]:
    """(key, type, default, help) for every setting, recursing into sections; the type
    names the range a number may take ('float, more than 0')."""
    rows = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            rows.extend(describe(tp, key + "."))  # type: ignore[arg-type]
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc,operator]
        allowed = allowed_text(f.metadata)
        type_name = f"{_type_name(tp)}, {allowed}" if allowed else _type_name(tp)
        rows.append((key, type_name, default, str(f.metadata.get("help", ""))))
    return rows


def add_config_arguments(parser: Any, default_config: str | None = None, connect: bool = False) -> None:
    """The ``CONFIG [--set key=value ...]`` arguments every gcrl role takes; ``connect``
    adds ``--connect ENDPOINT`` (repeatable: ``zenoh.connect``), for the commands that
    start a role on the Zenoh network (actor, learner, detector, router, launch)."""
    parser.add_argument(
        "config", nargs="?", default=default_config,
        help="TOML config file (see deploy/configs/); omitted: built-in defaults",
    )
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
        help="override one setting, e.g. --set actors.count=8 (repeatable)",
    )
    if connect:
        parser.add_argument(
            "--connect", action="append", default=[], metavar="ENDPOINT",
            help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable; replaces zenoh.connect)",
        )


def config_from_args(cls: type[T], args: Any) -> T:
    """The config a command's arguments name (:func:`resolve_config`): file, then ``--set``, then ``--connect``."""
    overrides: list[Override] = list(args.overrides or [])
    endpoints = list(getattr(args, "connect", None) or [])
    if endpoints:
        overrides.append(("zenoh.connect", endpoints))
    return resolve_config(cls, args.config, overrides)
