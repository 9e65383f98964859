"""Typed, validated configuration loaded from TOML.

A configuration section is a frozen dataclass whose fields carry their unit,
bounds and a one-line description in ``dataclasses.field(metadata=...)``
(built with :func:`param`).  :func:`build` turns a TOML table into such an
object and rejects, with a :class:`ConfigError` that names the file, the
dotted key and the allowed range:

- unknown keys (typos must not silently fall back to defaults),
- wrong types, non-finite numbers, values outside ``[lo, hi]``,
- vectors of the wrong length, strings outside their allowed choices.

Supported field types: ``float``, ``int``, ``bool``, ``str`` (optionally with
``choices``), ``tuple[float, ...]`` (a vector; its length is ``shape``), a
nested config dataclass, and ``tuple[<dataclass>, ...]`` (a TOML array of
tables).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import typing
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10: the same parser, from PyPI
    import tomli as tomllib


class ConfigError(ValueError):
    """A configuration problem, reported as ``file: key: what is wrong``."""

    def __init__(self, file: str | Path | None, key: str, message: str):
        self.file = str(file) if file is not None else "<config>"
        self.key = key
        self.message = message
        super().__init__(f"{self.file}: {key}: {message}")


def param(
    default: Any = dataclasses.MISSING,
    *,
    unit: str = "",
    lo: float | None = None,
    hi: float | None = None,
    doc: str = "",
    shape: int | None = None,
    choices: tuple[str, ...] | None = None,
    default_factory: Any = dataclasses.MISSING,
) -> Any:
    """A dataclass field with unit, bounds and description."""
    meta = {"unit": unit, "lo": lo, "hi": hi, "doc": doc, "shape": shape, "choices": choices}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _range_text(meta: dict) -> str:
    lo, hi, unit = meta.get("lo"), meta.get("hi"), meta.get("unit") or ""
    unit = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f"[{lo:g}, {hi:g}]{unit}"
    if lo is not None:
        return f">= {lo:g}{unit}"
    if hi is not None:
        return f"<= {hi:g}{unit}"
    return f"any finite value{unit}"


def _check_number(x: Any, meta: dict, file, key: str, integer: bool = False) -> float | int:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        kind = "an integer" if integer else "a number"
        raise ConfigError(file, key, f"expected {kind} in {_range_text(meta)}, got {x!r}")
    if integer and not isinstance(x, int):
        raise ConfigError(file, key, f"expected an integer in {_range_text(meta)}, got {x!r}")
    if not math.isfinite(x):
        raise ConfigError(file, key, f"must be finite, allowed {_range_text(meta)}, got {x!r}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise ConfigError(file, key, f"value {x!r} out of range {_range_text(meta)}")
    return int(x) if integer else float(x)


def _is_config(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _convert(tp: Any, value: Any, meta: dict, file, key: str, base: Any = None) -> Any:
    origin = typing.get_origin(tp)
    if tp is float:
        return _check_number(value, meta, file, key)
    if tp is int:
        return _check_number(value, meta, file, key, integer=True)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(file, key, f"expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(file, key, f"expected a string, got {value!r}")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ConfigError(file, key, f"{value!r} is not one of {', '.join(choices)}")
        return value
    if _is_config(tp):
        if not isinstance(value, dict):
            raise ConfigError(file, key, f"expected a table, got {value!r}")
        return build(tp, value, file=file, prefix=key, base=base)
    if origin is tuple:
        args = typing.get_args(tp)
        inner = args[0]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(file, key, f"expected a list, got {value!r}")
        shape = meta.get("shape")
        if shape is not None and len(value) != shape:
            raise ConfigError(file, key, f"expected {shape} values, got {len(value)}")
        return tuple(_convert(inner, v, meta, file, f"{key}[{i}]") for i, v in enumerate(value))
    if origin is typing.Union or origin is getattr(__import__("types"), "UnionType", None):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(args[0], value, meta, file, key)
    raise TypeError(f"unsupported config field type {tp!r} for {key}")  # programming error


def build(cls: type, data: dict, *, file: str | Path | None = None, prefix: str = "",
          base: Any = None) -> Any:
    """Build config dataclass ``cls`` from a TOML table, validating every key.

    Keys absent from ``data`` take their value from ``base`` (an instance of
    ``cls``) when given, else the field default; a nested table given in part
    keeps the defaults of the keys it leaves out.
    """
    if not isinstance(data, dict):
        raise ConfigError(file, prefix or "<root>", f"expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for k in data:
        if k not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(file, _join(prefix, k), f"unknown key (allowed: {known})")
    kwargs = {}
    for name, f in fields.items():
        key = _join(prefix, name)
        if base is not None:
            default = getattr(base, name)
        elif f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = dataclasses.MISSING
        if name in data:
            sub_base = default if _is_config(hints[name]) and default is not dataclasses.MISSING else None
            kwargs[name] = _convert(hints[name], data[name], dict(f.metadata), file, key, sub_base)
        elif default is dataclasses.MISSING:
            raise ConfigError(file, key, "required key is missing")
        elif base is not None:
            kwargs[name] = default
    try:
        obj = cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:  # cross-field checks in __post_init__
        raise ConfigError(file, prefix or "<root>", str(exc)) from None
    check = getattr(obj, "validate", None)
    if check is not None:
        check(file=file, prefix=prefix)
    return obj


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def load_toml(path: str | Path) -> dict:
    """Read a TOML file; a missing or malformed file is a :class:`ConfigError`."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(path, "<file>", "no such file") from None
    except IsADirectoryError:
        raise ConfigError(path, "<file>", "is a directory, expected a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "<toml>", f"malformed TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(path, "<toml>", "malformed TOML: nested too deeply") from None
    except UnicodeDecodeError:
        raise ConfigError(path, "<file>", "not a UTF-8 text file") from None


def describe(cls: type, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """Rows (key, default, range, doc) documenting a config class."""
    rows = []
    for f in dataclasses.fields(cls):
        key = _join(prefix, f.name)
        tp = typing.get_type_hints(cls)[f.name]
        if _is_config(tp):
            rows.extend(describe(tp, key))
            continue
        if f.default is not dataclasses.MISSING:
            default = repr(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            default = repr(f.default_factory())
        else:
            default = "(required)"
        meta = dict(f.metadata)
        rng = ", ".join(meta["choices"]) if meta.get("choices") else _range_text(meta)
        rows.append((key, default, rng, meta.get("doc", "")))
    return rows
