"""``key=value`` command lines, parsed with Hydra's override grammar (typed values, lists,
quoted strings), and the one-line error contract: a bad input prints one line naming the
problem and exits non-zero, with no traceback, before anything compiles."""

from __future__ import annotations

import inspect
import math
import sys
from collections.abc import Callable, Sequence
from typing import Any

from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import OverrideType
from hydra.errors import HydraException

from jaxcsdac.config import ConfigError, JaxcsdacError

MAX_POINTS = 10_000  # the most values one logspace/linspace may give
MAX_DEPTH = 32  # the deepest nesting of brackets an argument may have


def _check_space(name: str, start: float, stop: float, num: int) -> None:
    if not (math.isfinite(start) and math.isfinite(stop)):
        raise ValueError(f"{name} needs finite ends, got {start}, {stop}")
    if not 1 <= num <= MAX_POINTS:
        raise ValueError(f"{name} needs 1 <= num <= {MAX_POINTS}, got {num}")


def logspace(start: float, stop: float, num: int) -> list[float]:
    """``num`` values from ``start`` to ``stop``, evenly spaced in log10 (both ends kept)."""
    _check_space("logspace", start, stop, num)
    if not (start > 0 and stop > 0):
        raise ValueError(f"logspace needs positive ends, got {start}, {stop}")
    if num == 1:
        return [float(start)]
    a, b = math.log10(start), math.log10(stop)
    inner = [float(10 ** (a + (b - a) * i / (num - 1))) for i in range(1, num - 1)]
    return [float(start), *inner, float(stop)]


def linspace(start: float, stop: float, num: int) -> list[float]:
    """``num`` evenly spaced values from ``start`` to ``stop`` (both ends kept)."""
    _check_space("linspace", start, stop, num)
    if num == 1:
        return [float(start)]
    # start (1 - t) + stop t: no overflow of stop - start, and exact at both ends
    inner = [float(start * (1 - i / (num - 1)) + stop * (i / (num - 1)))
             for i in range(1, num - 1)]
    if not all(map(math.isfinite, inner)):
        raise ValueError(f"linspace({start}, {stop}, {num}) overflows")
    # rounding (subnormal ends: 5e-324 * 0.5 == 0) must not step outside [start, stop]
    lo, hi = min(start, stop), max(start, stop)
    inner = [min(max(v, lo), hi) for v in inner]
    return [float(start), *inner, float(stop)]


def _depth(text: str) -> int:
    depth = deepest = 0
    for ch in text:
        depth += ch in "[{("
        depth -= ch in "]})"
        deepest = max(deepest, depth)
    return deepest


def _parser():
    parser = OverridesParser.create()
    # Value functions for grid axes, beside Hydra's own (which are sweeps and refused here).
    for func in (logspace, linspace):
        parser.functions.register(func.__name__, _typed(func))
    return parser


def _typed(func: Callable) -> Callable:
    """``func`` with real (not string) annotations, which Hydra's type check needs."""
    number = inspect.Parameter.POSITIONAL_OR_KEYWORD
    sig = inspect.Signature([
        inspect.Parameter("start", number, annotation=float | int),
        inspect.Parameter("stop", number, annotation=float | int),
        inspect.Parameter("num", number, annotation=int),
    ])

    def wrapped(start, stop, num):
        return func(start, stop, num)

    wrapped.__signature__ = sig
    return wrapped


def parse_overrides(argv: Sequence[str]) -> dict[str, Any]:
    """['a=1', 'b=[1,2]', 'c=x'] -> {'a': 1, 'b': [1, 2], 'c': 'x'} (Hydra's grammar, plus
    ``logspace(a,b,n)`` and ``linspace(a,b,n)`` list values for grid axes)."""
    parser = _parser()
    out: dict[str, Any] = {}
    for arg in argv:
        if arg in ("-h", "--help"):
            raise SystemExit(0)
        if not isinstance(arg, str) or "=" not in arg or arg.startswith("="):
            raise ConfigError(f"argument {arg!r}: expected key=value")
        if _depth(arg) > MAX_DEPTH:
            raise ConfigError(f"argument {arg!r:.60}: nested deeper than {MAX_DEPTH} levels")
        try:
            (ov,) = parser.parse_overrides([arg])
            value = ov.value()
        except HydraException as e:
            msg = " ".join(str(e).split())
            raise ConfigError(f"argument {arg!r}: {msg}") from None
        except RecursionError:
            raise ConfigError(f"argument {arg!r:.60}: nested too deeply") from None
        key = ov.key_or_group
        if ov.type != OverrideType.CHANGE or ov.package is not None:
            raise ConfigError(f"argument {arg!r}: Hydra's +, ++, ~ and @package forms are "
                              "not supported here; use key=value")
        if ov.is_sweep_override():
            raise ConfigError(f"argument {arg!r}: sweeps are not supported here; use grid")
        if key in out:
            raise ConfigError(f"argument {arg!r}: key {key!r} given twice")
        out[key] = _plain(value)
    return out


def _plain(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def run_cli(main: Callable[[list[str]], int | None], argv: Sequence[str] | None = None) -> int:
    """Runs ``main``; a ``JaxcsdacError`` (or Ctrl-C) becomes one line on stderr and an exit
    code: 2 for a configuration error, 1 for a run that cannot go on."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return int(main(argv) or 0)
    except JaxcsdacError as e:
        print(f"error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("interrupted: resume with resume=true and the same run_dir", file=sys.stderr)
        return 130
