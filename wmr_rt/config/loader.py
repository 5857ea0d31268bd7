"""Typed, validated loading of TOML tables into frozen dataclasses.

Every error is a :class:`ConfigError` whose message names the file, the table and the key, e.g.
``paper-multi.toml: [controller.dynamic] K_v: must be > 0, got -1.0``.

A dataclass field is described by its type annotation and by ``metadata``:

- ``check``: ``"positive"`` (> 0), ``"nonnegative"`` (>= 0) or absent;
- ``range``: ``(lo, hi)``, the physical range a value must lie in (both ends included unless ``lo_open`` /
  ``hi_open``), for every key that can move a motor or switch off a protection (:func:`quantity` builds it; the
  range, with its unit, is in the error message and in ``docs/config.md``);
- ``length``: the exact length of a tuple field (vectors), or ``(rows, cols)`` for a matrix;
- ``unit``: documentation only.

Supported field types: ``float`` (an int in the file is accepted), ``int``, ``bool``, ``str``,
``tuple[float, ...]`` (a vector), ``tuple[tuple[float, ...], ...]`` (a matrix or a list of vectors),
and nested dataclasses (a sub-table).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import tomllib
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from wmr_rt.errors import WmrRtError

T = TypeVar("T")


class ConfigError(WmrRtError, ValueError):
    """A configuration file or table is invalid. The message names the file and the key."""


def quantity(
    unit: str, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False, why: str = ""
) -> dict[str, Any]:
    """Field metadata of a bounded quantity: ``lo <= x <= hi`` in ``unit`` (``lo_open``: ``lo < x``)."""
    return {"range": (lo, hi), "lo_open": lo_open, "hi_open": hi_open, "unit": unit, "why": why}


def range_text(meta: Mapping[str, Any]) -> str:
    """The range of ``meta`` as written in messages and docs, e.g. ``(0, 100] N m``."""
    lo, hi = meta["range"]
    left = "(" if meta.get("lo_open") else "["
    right = ")" if meta.get("hi_open") else "]"
    unit = meta.get("unit", "")
    return f"{left}{lo:g}, {hi:g}{right}" + (f" {unit}" if unit else "")


def in_range(x: float, meta: Mapping[str, Any]) -> bool:
    """Whether ``x`` lies in the range of ``meta`` (NaN never does)."""
    lo, hi = meta["range"]
    above = bool(x > lo if meta.get("lo_open") else x >= lo)
    below = bool(x < hi if meta.get("hi_open") else x <= hi)
    return above and below


MAX_TOML_BYTES = 1 << 20  # a configuration is a few kB; a larger file is not one


def read_bounded(path: str | Path, what: str, kind: str, limit: int = MAX_TOML_BYTES) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes (``what``: "a configuration", in the message that
    refuses a larger one; ``kind``: "a TOML file", in the one that refuses a directory), read with one bounded read,
    so that a file that grows while it is read is refused too: the one reader of the configuration and trajectory
    files. Every problem is a :class:`ConfigError` naming the file."""
    p = Path(path)
    try:
        if p.exists() and not p.is_dir() and not p.is_file():  # a device or a pipe: never read to its end
            raise ConfigError(f"{p}: not a regular file")
        if p.is_file() and p.stat().st_size > limit:
            raise ConfigError(f"{p}: {p.stat().st_size} bytes, too large for {what} (at most {limit >> 20} MiB)")
        with p.open("rb") as fh:
            raw = fh.read(limit + 1)
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a directory, not {kind}") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot be read ({exc.strerror or exc})") from None
    if len(raw) > limit:
        raise ConfigError(f"{p}: too large for {what} (at most {limit >> 20} MiB)")
    return raw


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a missing file or a syntax error becomes a :class:`ConfigError` naming it."""
    p = Path(path)
    raw = read_bounded(p, "a configuration", "a TOML file")
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text ({exc.reason})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(f"{p}: invalid TOML: arrays or tables nested too deeply") from None


def check_root(
    data: Mapping[str, Any],
    source: str,
    keys: Sequence[str],
    required: Sequence[str] = (),
    why: Mapping[str, str] | None = None,
) -> None:
    """The top level of a file of one of the project's TOML kinds (decision D86: a robot configuration, a scenario, a
    bank generator's robot description; each its own root, the tables they share one schema each): every key one of
    ``keys``, every table of ``required`` there. Raises :class:`ConfigError` naming the key, with ``why[key]``
    added where given (what the key is, or why it is needed)."""
    notes = why or {}
    for key in data:
        if key not in keys:
            raise ConfigError(f"{source}: unknown key {key!r}{notes.get(key, '')} (expected one of: {', '.join(keys)})")
    for key in required:
        if key not in data:
            raise ConfigError(f"{source}: missing table [{key}]{notes.get(key, '')}")


def _where(source: str, table: str) -> str:
    return f"{source}: [{table}]" if table else f"{source}:"


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _as_float(value: Any, loc: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{loc}: expected a number, got {type(value).__name__} {value!r}")
    try:
        f = float(value)
    except OverflowError:
        raise ConfigError(f"{loc}: too large for a number, got {shown(value)}") from None
    if not math.isfinite(f):
        raise ConfigError(f"{loc}: must be finite, got {f!r}")
    return f


def _convert(tp: Any, value: Any, loc: str, meta: Mapping[str, Any], source: str, table: str) -> Any:
    origin = typing.get_origin(tp)
    if _is_dataclass_type(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{loc}: expected a table, got {type(value).__name__}")
        return build(tp, value, source, table)
    if tp is float:
        return _as_float(value, loc)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{loc}: expected an integer, got {type(value).__name__} {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{loc}: expected true or false, got {type(value).__name__} {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{loc}: expected a string, got {type(value).__name__} {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        inner = args[0]
        if not isinstance(value, list):
            raise ConfigError(f"{loc}: expected an array, got {type(value).__name__} {value!r}")
        length = meta.get("length")
        outer_len = length[0] if isinstance(length, tuple) else length
        if outer_len is not None and len(value) != outer_len:
            raise ConfigError(f"{loc}: expected {outer_len} entries, got {len(value)}")
        if typing.get_origin(inner) is tuple:
            inner_meta = {"length": length[1]} if isinstance(length, tuple) else dict(meta.get("row", {}))
            return tuple(
                _convert(inner, item, f"{loc}[{i}]", inner_meta, source, table) for i, item in enumerate(value)
            )
        return tuple(_convert(inner, item, f"{loc}[{i}]", {}, source, table) for i, item in enumerate(value))
    raise TypeError(f"unsupported config field type {tp!r}")  # a programming error, not a user error


def _flat_numbers(value: Any) -> list[float | int]:
    if isinstance(value, tuple):
        out: list[float | int] = []
        for item in value:
            out.extend(_flat_numbers(item))
        return out
    if isinstance(value, int) and not isinstance(value, bool):
        return [value]  # an int stays one: TOML integers have no size limit, a float has
    if isinstance(value, float):
        return [value]
    return []


def shown(x: float | int) -> str:
    """A number for an error line: as it is, or its first digits and its length when it is very long."""
    text = repr(x)
    return text if len(text) <= 24 else f"{text[:12]}... ({len(text)} digits)"


def _check(value: Any, meta: Mapping[str, Any], loc: str) -> None:
    for x in _flat_numbers(value):
        if isinstance(x, float) and x != 0.0 and abs(x) < sys.float_info.min:
            # 1e-320: no limit, gain or time means it, and arithmetic on it is slow and inexact
            raise ConfigError(
                f"{loc}: {shown(x)} is a subnormal number (under {sys.float_info.min:.3g}): use 0 or a real value"
            )
    check = meta.get("check")
    if "range" in meta:
        for x in _flat_numbers(value):
            if not in_range(x, meta):
                why = f" ({meta['why']})" if meta.get("why") else ""
                raise ConfigError(f"{loc}: must be in {range_text(meta)}{why}, got {shown(x)}")
    if check is None:
        return
    for x in _flat_numbers(value):
        if check == "positive" and not x > 0.0:
            raise ConfigError(f"{loc}: must be > 0, got {shown(x)}")
        if check == "nonnegative" and not x >= 0.0:
            raise ConfigError(f"{loc}: must be >= 0, got {shown(x)}")


def check_values(obj: Any, source: str, name: str) -> None:
    """Check an already built dataclass (one made in code, or changed with ``dataclasses.replace``) as
    :func:`build` checks a file's: every field's type class, range and check, nested tables, then ``validate``.
    Raises :class:`ConfigError` naming ``source``, the table and the key."""
    where = _where(source, name)
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        loc = f"{where} {f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            check_values(value, source, f"{name}.{f.name}" if name else f.name)
            continue
        for x in _flat_numbers(value):
            if isinstance(x, float) and not math.isfinite(x):
                raise ConfigError(f"{loc}: must be finite, got {x!r}")
        _check(value, f.metadata, loc)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        validate(where)


def _required_fields(cls: type) -> list[str]:
    return [
        f.name
        for f in dataclasses.fields(cls)
        if f.init and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]


def build(cls: type[T], table: Mapping[str, Any], source: str, name: str) -> T:
    """Build dataclass ``cls`` from TOML ``table`` (found in ``source`` under ``[name]``).

    Unknown keys, missing keys, wrong types and failed checks raise :class:`ConfigError`. After the
    fields are converted, the class's own ``validate(where)`` method (if any) checks relations
    between fields.
    """
    where = _where(source, name)
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in table if k not in fields]
    if unknown:
        raise ConfigError(f"{where} unknown key {unknown[0]!r} (expected one of: {', '.join(fields)})")
    kwargs: dict[str, Any] = {}
    for fname, f in fields.items():
        sub = f"{name}.{fname}" if name else fname
        loc = f"{where} {fname}"
        if fname not in table:
            has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
            if has_default:
                continue
            tp = hints[fname]
            if _is_dataclass_type(tp) and not _required_fields(tp):
                # A sub-table whose fields all have defaults may be omitted.
                kwargs[fname] = build(tp, {}, source, sub)
                continue
            raise ConfigError(f"{where} missing key {fname!r}")
        value = _convert(hints[fname], table[fname], loc, f.metadata, source, sub)
        _check(value, f.metadata, loc)
        kwargs[fname] = value
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        validate(where)
    return obj
