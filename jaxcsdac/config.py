"""Validation helpers shared by every configuration dataclass.

Configuration is frozen dataclasses checked once, at the edge (construction), so that a bad
value fails with one readable line naming the key before anything is traced or compiled.

Each field's allowed values are declared once, as a ``Spec`` in the field's metadata
(``param(default, ge=0)``) or, for a dataclass defined elsewhere, registered with
``register_specs``. ``check_fields`` (the validation) and the table of keys in docs/config.md
(``jaxcsdac.report keys``) both read ``field_specs``, so the two cannot drift apart.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from typing import Any

INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1


class JaxcsdacError(Exception):
    """An error a user can act on: a CLI prints its one line and exits with ``exit_code``."""

    exit_code = 1


class ConfigError(JaxcsdacError, ValueError):
    """A configuration value is unknown, of the wrong type or out of range."""

    exit_code = 2


class RunError(JaxcsdacError):
    """A run cannot go on: its training diverged, or no checkpoint of it can be read."""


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


def _fmt(x: Any) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


_RELATIONS = ("<", "<=", ">=", "divides")


@dataclasses.dataclass(frozen=True)
class Spec:
    """The allowed values of one field (beyond its annotated type).

    ``ge``/``gt``/``le``/``lt``: bounds; ``choices``: the allowed values; ``relation``:
    ``(op, ref)`` with ``op`` one of ``<``, ``<=``, ``>=``, ``divides`` and ``ref`` a field of
    the same config or a product of fields (``"num_envs * unroll_length"``). For a tuple
    field the bounds hold for each element.
    """

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    choices: tuple[Any, ...] | None = None
    relation: tuple[str, str] | None = None

    def __post_init__(self):
        if self.relation is not None and self.relation[0] not in _RELATIONS:
            raise ValueError(f"relation: unknown op {self.relation[0]!r}")

    def check(self, name: str, value: Any) -> None:
        """The value's own bounds and choices (``relation`` needs the whole config)."""
        if self.choices is not None:
            if value not in self.choices or type(value) is bool:
                allowed = ", ".join(repr(c) for c in self.choices)
                raise ConfigError(f"{name}: must be one of {allowed}, got {value!r}")
            return
        if any(b is not None for b in (self.ge, self.gt, self.le, self.lt)):
            low, low_open = (self.gt, True) if self.gt is not None else (self.ge, False)
            high, high_open = (self.lt, True) if self.lt is not None else (self.le, False)
            check_range(name, value, low, high, low_open=low_open, high_open=high_open)

    def check_relation(self, name: str, value: Any, cfg: Any) -> None:
        if self.relation is None:
            return
        op, ref = self.relation
        refs = [getattr(cfg, f.strip()) for f in ref.split("*")]
        if any(r is None for r in refs):  # an optional field left unset: nothing to compare
            return
        other = math.prod(refs)
        if op == "divides":
            ok = other % value == 0
        else:
            ok = value < other if op == "<" else value <= other if op == "<=" else value >= other
        if not ok:
            what = "divide" if op == "divides" else f"be {op}"
            shown = f"{ref} (= {_fmt(other)})" if "*" in ref else f"{ref} ({_fmt(other)})"
            raise ConfigError(f"{name}: must {what} {shown}, got {value!r}")

    def describe(self) -> str:
        """The allowed values in words (the ``allowed`` column of docs/config.md)."""
        parts = []
        if self.choices is not None:
            parts.append("one of " + ", ".join(f"`{c}`" for c in self.choices))
        low = (">", self.gt) if self.gt is not None else (">=", self.ge)
        high = ("<", self.lt) if self.lt is not None else ("<=", self.le)
        if low[1] is not None and high[1] is not None:
            parts.append(f"{'(' if low[0] == '>' else '['}{_fmt(low[1])}, "
                         f"{_fmt(high[1])}{')' if high[0] == '<' else ']'}")
        elif low[1] is not None:
            parts.append(f"{low[0]} {_fmt(low[1])}")
        elif high[1] is not None:
            parts.append(f"{high[0]} {_fmt(high[1])}")
        if self.relation is not None:
            op, ref = self.relation
            parts.append(f"divides {ref}" if op == "divides" else f"{op} {ref}")
        return ", ".join(parts)


def param(default: Any, **spec: Any) -> Any:
    """A dataclass field with ``default`` and the allowed values ``Spec(**spec)``."""
    return dataclasses.field(default=default, metadata={"spec": Spec(**spec)})


_REGISTERED: dict[type, dict[str, Spec]] = {}


def register_specs(cls: type, specs: dict[str, Spec]) -> None:
    """Declares the specs of a dataclass whose fields carry none (defined elsewhere)."""
    unknown = set(specs) - field_names(cls)
    if unknown:
        raise ValueError(f"{cls.__name__} has no field {sorted(unknown)}")
    _REGISTERED[cls] = dict(specs)


def field_specs(cls: type) -> dict[str, Spec]:
    """{field: Spec} of a config dataclass (an empty Spec where none is declared)."""
    registered = _REGISTERED.get(cls, {})
    return {f.name: registered.get(f.name, f.metadata.get("spec", Spec()))
            for f in dataclasses.fields(cls)}


def _hint(f: dataclasses.Field) -> str:
    return f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))


_KINDS = {"int": int, "float": float, "bool": bool, "str": str}


def field_kind(f: dataclasses.Field) -> tuple[type | None, bool, bool]:
    """(element kind, optional, is a tuple of that kind) from a field's annotation."""
    hint = _hint(f).replace(" ", "")
    optional = "None" in hint.split("|")
    base = "|".join(p for p in hint.split("|") if p != "None")
    if base.startswith("tuple[") and base.endswith(",...]"):
        inner = _KINDS.get(base[len("tuple["):-len(",...]")])
        return inner, optional, inner is not None  # tuples of other things: not checked
    return _KINDS.get(base), optional, False


def _check_scalar(name: str, value: Any, kind: type | None, spec: Spec) -> None:
    if kind is not None:
        check_type(name, value, kind)
        if kind is int and not INT32_MIN <= value <= INT32_MAX:
            raise ConfigError(f"{name}: must fit in int32 "
                              f"([{INT32_MIN}, {INT32_MAX}]), got {value!r}")
    spec.check(name, value)


def check_fields(cfg: Any, prefix: str = "") -> None:
    """Checks every field of a dataclass against its annotation (int, float, bool, str, an
    optional one, or a non-empty ``tuple[int, ...]``) and its ``Spec``: the types and bounds
    of all fields first, then the relations between them."""
    specs = field_specs(type(cfg))
    fields = dataclasses.fields(cfg)
    for f in fields:
        name, value, spec = prefix + f.name, getattr(cfg, f.name), specs[f.name]
        kind, optional, is_tuple = field_kind(f)
        if optional and value is None:
            continue
        if is_tuple:
            if not isinstance(value, tuple) or not value:
                raise ConfigError(f"{name}: expected a non-empty list, got {value!r}")
            for item in value:
                _check_scalar(name, item, kind, spec)
        else:
            _check_scalar(name, value, kind, spec)
    for f in fields:
        value = getattr(cfg, f.name)
        if value is not None:
            specs[f.name].check_relation(prefix + f.name, value, cfg)


def describe_field(f: dataclasses.Field, spec: Spec) -> str:
    """A field's allowed values in words, as ``check_fields`` enforces them."""
    kind, optional, is_tuple = field_kind(f)
    text = spec.describe()
    if kind is bool and not text:
        text = "`true`, `false`"
    elif kind is int and not text:
        text = "any integer"
    elif kind is float and not text:
        text = "any finite"
    elif kind is str and not text:
        text = "any string"
    if is_tuple:
        text = f"non-empty list, each {text}"
    if optional:
        text += ", or `null`"
    return text


def field_names(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


def split_overrides(
    overrides: dict[str, Any], groups: dict[str, type | set[str]], what: str,
    elsewhere: dict[str, str] | None = None,
) -> dict[str, dict[str, Any]]:
    """Sorts flat ``key=value`` overrides into the group (a dataclass, or a set of key
    names) each key belongs to; the first group naming a key owns it.

    Raises ConfigError naming the first unknown key: where ``elsewhere`` knows it (key ->
    "a key of env=ant, not of env=cartpole"), whose it is; else the closest known ones.
    """
    owners: dict[str, str] = {}
    for group, keys in groups.items():
        for name in keys if isinstance(keys, set) else field_names(keys):
            owners.setdefault(name, group)
    out: dict[str, dict[str, Any]] = {g: {} for g in groups}
    for key, value in overrides.items():
        if key not in owners and key in (elsewhere or {}):
            raise ConfigError(f"{key!r} is {elsewhere[key]}")
        if key not in owners:
            close = difflib.get_close_matches(str(key), list(owners), n=3)
            hint = f"; did you mean {' or '.join(close)}?" if close else ""
            raise ConfigError(f"unknown {what} key {key!r}{hint}")
        out[owners[key]][key] = value
    return out
