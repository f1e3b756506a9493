"""Validation helpers shared by every configuration dataclass.

Configuration is frozen dataclasses checked once, at the edge (construction), so that a bad
value fails with one readable line naming the key before anything is traced or compiled.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from typing import Any


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or out of range."""


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_type(name: str, value: Any, kind: type | tuple[type, ...]) -> None:
    """Raises ConfigError unless ``value`` is of ``kind`` (bools are not numbers here)."""
    kinds = kind if isinstance(kind, tuple) else (kind,)
    ok = False
    for k in kinds:
        if k is float:
            ok = ok or _is_number(value)
        elif k is int:
            ok = ok or (isinstance(value, int) and not isinstance(value, bool))
        else:
            ok = ok or isinstance(value, k)
    if not ok:
        names = " or ".join(k.__name__ for k in kinds)
        raise ConfigError(f"{name}: expected {names}, got {value!r} ({type(value).__name__})")
    if _is_number(value) and not math.isfinite(value):
        raise ConfigError(f"{name}: must be finite, got {value!r}")


def check_range(
    name: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> None:
    """Raises ConfigError unless low <= value <= high (or strict where ``*_open``)."""
    check_type(name, value, float)
    if low is not None and (value <= low if low_open else value < low):
        op = ">" if low_open else ">="
        raise ConfigError(f"{name}: must be {op} {low}, got {value!r}")
    if high is not None and (value >= high if high_open else value > high):
        op = "<" if high_open else "<="
        raise ConfigError(f"{name}: must be {op} {high}, got {value!r}")


def check_positive_int(name: str, value: Any, minimum: int = 1) -> None:
    check_type(name, value, int)
    if value < minimum:
        raise ConfigError(f"{name}: must be an integer >= {minimum}, got {value!r}")


def check_fields(cfg: Any, prefix: str = "") -> None:
    """Type-checks every field of a dataclass against its annotation (int, float, bool, str)."""
    hints = {f.name: f.type for f in dataclasses.fields(cfg)}
    for name, hint in hints.items():
        value = getattr(cfg, name)
        hint = hint if isinstance(hint, str) else getattr(hint, "__name__", str(hint))
        optional = "None" in hint
        if optional and value is None:
            continue
        base = hint.replace("| None", "").replace("None |", "").strip()
        kind = {"int": int, "float": float, "bool": bool, "str": str}.get(base)
        if kind is not None:
            check_type(prefix + name, value, kind)


def field_names(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def split_overrides(
    overrides: dict[str, Any], groups: dict[str, type | set[str]], what: str
) -> dict[str, dict[str, Any]]:
    """Sorts flat ``key=value`` overrides into the group (a dataclass, or a set of key
    names) each key belongs to; the first group naming a key owns it.

    Raises ConfigError naming the first unknown key (and the closest known ones).
    """
    owners: dict[str, str] = {}
    for group, keys in groups.items():
        for name in keys if isinstance(keys, set) else field_names(keys):
            owners.setdefault(name, group)
    out: dict[str, dict[str, Any]] = {g: {} for g in groups}
    for key, value in overrides.items():
        if key not in owners:
            close = difflib.get_close_matches(str(key), list(owners), n=3)
            hint = f"; did you mean {' or '.join(close)}?" if close else ""
            raise ConfigError(f"unknown {what} key {key!r}{hint}")
        out[owners[key]][key] = value
    return out
