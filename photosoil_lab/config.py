"""TOML configuration loaded into typed, frozen dataclasses.

Any frozen dataclass can be loaded: its field annotations are the schema. Supported field types:
bool, int, float, str, Literal[...], tuple[T, ...], tuple[T1, T2, ...], nested dataclasses,
tuples of dataclasses (TOML arrays of tables) and Optional[T]. Unknown keys are errors; a field
without a default is required. A dataclass's own ``__post_init__`` may raise ``ValueError`` to
reject a value; the message is reported with the file and the table it came from.

Every error is one ``ConfigError`` naming the file, the key, the value and what was expected::

    config/rig.toml: [cell] n_acrylic = "glass": expected a number
"""
from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

T = TypeVar("T")

__all__ = ["ConfigError", "load_config", "config_from_dict"]


class ConfigError(ValueError):
    """A configuration file that cannot be used, with where and why."""


def load_config(path: str | Path, cls: type[T]) -> T:
    """Read the TOML file at ``path`` into an instance of the dataclass ``cls``."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the file ({exc.strerror or exc})") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    return config_from_dict(data, cls, source=str(path))


def config_from_dict(data: dict[str, Any], cls: type[T], source: str = "<config>") -> T:
    """Build ``cls`` from an already parsed mapping (as from TOML); errors name ``source``."""
    return _build(data, cls, source, table="")


def _where(source: str, table: str, key: str | None = None) -> str:
    head = f"{source}: [{table}]" if table else f"{source}:"
    return f"{head} {key}" if key else head


def _build(data: Any, cls: type, source: str, table: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{_where(source, table)} = {data!r}: expected a table")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        allowed = ", ".join(sorted(fields)) or "(none)"
        raise ConfigError(
            f"{_where(source, table, unknown[0])}: unknown key (allowed here: {allowed})")
    kwargs = {}
    for name, field in fields.items():
        if name not in data:
            if field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{_where(source, table, name)}: required key is missing")
            continue
        sub = f"{table}.{name}" if table else name
        kwargs[name] = _convert(data[name], hints[name], source, table, name, sub)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{_where(source, table)} {exc}") from exc


def _describe(tp: Any) -> str:
    origin = get_origin(tp)
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is str:
        return "a string"
    if tp is bool:
        return "true or false"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"an array of {_describe(args[0])}s"
        return f"an array of {len(args)} values"
    if dataclasses.is_dataclass(tp):
        return "a table"
    return str(tp)


def _convert(value: Any, tp: Any, source: str, table: str, key: str, sub: str) -> Any:
    origin = get_origin(tp)
    args = get_args(tp)

    def fail(expected: str | None = None) -> typing.NoReturn:
        raise ConfigError(
            f"{_where(source, table, key)} = {value!r}: expected {expected or _describe(tp)}")

    if origin in (typing.Union, types.UnionType):
        non_none = [a for a in args if a is not type(None)]
        if value is None and len(non_none) < len(args):
            return None
        if len(non_none) == 1:
            return _convert(value, non_none[0], source, table, key, sub)
        for alt in non_none:
            try:
                return _convert(value, alt, source, table, key, sub)
            except ConfigError:
                continue
        fail(" or ".join(_describe(a) for a in non_none))
    if dataclasses.is_dataclass(tp):
        return _build(value, tp, source, sub)
    if tp is bool:
        if not isinstance(value, bool):
            fail()
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail()
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail()
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            fail()
        return value
    if origin is Literal:
        if value not in args:
            fail()
        return value
    if origin is tuple:
        if not isinstance(value, list):
            fail()
        if len(args) == 2 and args[1] is Ellipsis:
            item_types = [args[0]] * len(value)
        else:
            if len(value) != len(args):
                fail()
            item_types = list(args)
        out = []
        for i, (item, item_tp) in enumerate(zip(value, item_types)):
            out.append(_convert(item, item_tp, source, table, f"{key}[{i}]", f"{sub}[{i}]"))
        return tuple(out)
    if tp is Any:
        return value
    raise TypeError(f"config schema uses an unsupported type {tp!r} for {key}")


def toml_value(v) -> str:
    """One value in TOML syntax (the writing side of this module's files: camera files, the
    benchmark scenarios' rig and layout files)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) \
            else repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # JSON's escapes are valid TOML basic strings
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} to TOML")
