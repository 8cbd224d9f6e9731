"""Config dataclasses to and from TOML: conversion to the annotated types, unknown and missing
fields refused, and every error a ``ConfigError`` whose message names the file, the field and
the reason, so that a typo never silently falls back to a default."""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message says file, field and reason."""


class FieldError(ValueError):
    """A field that fails its check; ``load_toml`` turns it into a ``ConfigError`` naming
    the file."""

    def __init__(self, path: str, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = path
        self.reason = reason


def require(ok: bool, name: str, reason: str) -> None:
    """Raise ``FieldError`` for field ``name`` unless ``ok`` (used in ``__post_init__``)."""
    if not ok:
        raise FieldError(name, reason)


def convert(tp: Any, value: Any, path: str) -> Any:
    """``value`` checked against and converted to the type annotation ``tp``."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return build(tp, value, path)
    if origin is Literal:
        choices = typing.get_args(tp)
        require(value in choices, path, f"{value!r} is not one of {', '.join(map(str, choices))}")
        return value
    if tp is bool:
        require(isinstance(value, bool), path, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        require(
            isinstance(value, int) and not isinstance(value, bool),
            path,
            f"expected an integer, got {value!r}",
        )
        return value
    if tp is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        require(ok, path, f"expected a number, got {value!r}")
        try:
            number = float(value)
        except OverflowError:  # an integer literal beyond any float
            raise FieldError(path, "is out of range for a number") from None
        require(math.isfinite(number), path, f"{value} is not finite")
        return number
    if tp is str:
        require(isinstance(value, str), path, f"expected a string, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        require(isinstance(value, list | tuple), path, f"expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        require(len(value) == len(args), path, f"expected {len(args)} values, got {len(value)}")
        return tuple(
            convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin is dict:
        _, vt = typing.get_args(tp)
        require(isinstance(value, dict), path, "expected a table")
        return {k: convert(vt, v, f"{path}.{k}") for k, v in value.items()}
    raise TypeError(f"unsupported config type {tp!r}")


def build(cls: type[T], data: Any, path: str) -> T:
    """A config dataclass from parsed TOML ``data``: every field converted to its annotated
    type, unknown and missing fields refused (``FieldError`` at ``path``)."""
    prefix = f"{path}." if path else ""
    require(isinstance(data, dict), path or "(top level)", "expected a table")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.name != "path"}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    require(
        not unknown,
        f"{prefix}{unknown[0] if unknown else ''}",
        f"unknown field (known: {', '.join(sorted(names))})",
    )
    required = [
        f.name
        for f in dataclasses.fields(cls)  # type: ignore[arg-type]
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    for name in required:
        require(name in data, f"{prefix}{name}", "required field is missing")
    kwargs = {k: convert(hints[k], v, f"{prefix}{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except FieldError as exc:
        raise FieldError(f"{prefix}{exc.path}", exc.reason) from None


def load_toml(cls: type[T], path: Path, others: tuple[str, ...] = ()) -> T:
    """A config dataclass read from the TOML file ``path`` and validated (``path`` set on it);
    raise ``ConfigError`` naming the file, the field and the reason. ``others``: top-level
    tables of the file that another reader owns and validates, left out here."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    for name in others:
        data.pop(name, None)
    try:
        obj = build(cls, data, "")
    except FieldError as exc:
        raise ConfigError(f"{path}: {exc.path}: {exc.reason}") from None
    return dataclasses.replace(obj, path=str(path))  # type: ignore[type-var]


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # a JSON string is a TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def to_toml(obj: Any) -> str:
    """A config dataclass (``Scenario``, …) as TOML that loads back to an equal object
    (``path`` is left out): what a recording keeps of the scenario it ran."""
    top, sections = [], []
    for f in dataclasses.fields(obj):
        if f.name == "path":
            continue
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            lines = [f"[{f.name}]"]
            for g in dataclasses.fields(value):
                v = getattr(value, g.name)
                if isinstance(v, dict):
                    raise TypeError(f"{f.name}.{g.name}: nested tables are not written")
                lines.append(f"{g.name} = {_toml_value(v)}")
            sections.append("\n".join(lines))
        else:
            top.append(f"{f.name} = {_toml_value(value)}")
    return "\n".join(top) + "\n\n" + "\n\n".join(sections) + "\n"
