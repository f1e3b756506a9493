"""What a benchmark leaves: NAME.json (every measurement, with its meta) and NAME.md (the
table that ``jaxcsdac.report`` copies into docs/), written side by side."""

from __future__ import annotations

import json
import os
import platform
import shlex


def write_results(results_dir: str, name: str, payload: dict, md: str) -> None:
    """Writes ``results_dir``/NAME.json and NAME.md, and prints the table."""
    os.makedirs(results_dir, exist_ok=True)
    with open(os.path.join(results_dir, f"{name}.json"), "w") as f:
        json.dump(payload, f, indent=1)
    with open(os.path.join(results_dir, f"{name}.md"), "w") as f:
        f.write(md + "\n")
    print(md)


def parse_keys(argv: list[str], keys: tuple[str, ...]) -> dict:
    """``key=value`` arguments as a dict; a key outside ``keys`` is one readable error."""
    from jaxcsdac.cli import parse_overrides

    args = parse_overrides(argv)
    unknown = sorted(set(args) - set(keys))
    if unknown:
        raise SystemExit(f"error: unknown key {unknown[0]!r}; known: {', '.join(keys)}")
    return args


def run_meta(module: str, argv: list[str], **extra) -> dict:
    """The meta of a result: the machine, jax's version, ``extra`` and the command that
    wrote it (``python -m benchmarks.MODULE ARGV``)."""
    import jax

    return {"machine": f"{platform.machine()}, {os.cpu_count()} CPU cores",
            "jax": jax.__version__, **extra,
            "command": shlex.join(["python", "-m", f"benchmarks.{module}", *argv])}
