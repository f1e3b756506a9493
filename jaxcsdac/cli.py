"""``key=value`` command lines, parsed with Hydra's override grammar (typed values, lists,
quoted strings), and the one-line error contract: a bad input prints one line naming the
problem and exits non-zero, with no traceback, before anything compiles."""

from __future__ import annotations

import inspect
import math
import sys
from collections.abc import Callable, Sequence
from typing import Any

from jaxcsdac.config import ConfigError


def logspace(start: float, stop: float, num: int) -> list[float]:
    """``num`` values from ``start`` to ``stop``, evenly spaced in log10 (both ends kept)."""
    if not (start > 0 and stop > 0):
        raise ValueError(f"logspace needs positive ends, got {start}, {stop}")
    if num < 1:
        raise ValueError(f"logspace needs num >= 1, got {num}")
    if num == 1:
        return [float(start)]
    a, b = math.log10(start), math.log10(stop)
    return [float(10 ** (a + (b - a) * i / (num - 1))) for i in range(num)]


def linspace(start: float, stop: float, num: int) -> list[float]:
    """``num`` evenly spaced values from ``start`` to ``stop`` (both ends kept)."""
    if num < 1:
        raise ValueError(f"linspace needs num >= 1, got {num}")
    if num == 1:
        return [float(start)]
    return [float(start + (stop - start) * i / (num - 1)) for i in range(num)]


def _parser():
    from hydra.core.override_parser.overrides_parser import OverridesParser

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
    from hydra.errors import HydraException

    parser = _parser()
    out: dict[str, Any] = {}
    for arg in argv:
        if arg in ("-h", "--help"):
            raise SystemExit(0)
        if "=" not in arg:
            raise ConfigError(f"argument {arg!r}: expected key=value")
        try:
            (ov,) = parser.parse_overrides([arg])
            value = ov.value()
        except HydraException as e:
            msg = " ".join(str(e).split())
            raise ConfigError(f"argument {arg!r}: {msg}") from None
        key = ov.key_or_group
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
    """Runs ``main``; a ConfigError (or Ctrl-C) becomes one line on stderr and an exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return int(main(argv) or 0)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: resume with resume=true and the same run_dir", file=sys.stderr)
        return 130
