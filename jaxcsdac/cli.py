"""``key=value`` command lines, parsed with Hydra's override grammar (typed values, lists,
quoted strings), and the one-line error contract: a bad input prints one line naming the
problem and exits non-zero, with no traceback, before anything compiles."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any

from jaxcsdac.config import ConfigError


def parse_overrides(argv: Sequence[str]) -> dict[str, Any]:
    """['a=1', 'b=[1,2]', 'c=x'] -> {'a': 1, 'b': [1, 2], 'c': 'x'} (Hydra's grammar)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    out: dict[str, Any] = {}
    for arg in argv:
        if arg in ("-h", "--help"):
            raise SystemExit(0)
        if "=" not in arg:
            raise ConfigError(f"argument {arg!r}: expected key=value")
        try:
            (ov,) = OverridesParser.create().parse_overrides([arg])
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
