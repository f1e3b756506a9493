"""What one config key's value costs a training iteration: the iteration at each value,
the programs called in interleaved rounds in one process, each as a ratio to the first.
An A/B of any trainer key (``power_std_floor``, ``num_epochs``, ``power_hidden``, ...);
``benchmarks.power_network`` is its preset for the per-sub-carrier networks' size.

``python -m benchmarks.config_speedup key=KEY values=[A,B,...] [env=ant] [physics=native]
[num_envs=128] [rounds=8] [min_s=60] [out=benchmarks/results]`` writes
OUT/config_speedup_KEY.json and .md. Each value is the env's trainer config
(``conf/<env>.yaml``) with KEY replaced; ``physics`` applies to Ant only. Every value is
validated before anything compiles.
"""

from __future__ import annotations

import statistics
import sys
from typing import NamedTuple

from benchmarks.output import parse_keys, run_meta, write_results
from benchmarks.worker import config_for, interleave, train_program

KEYS = ("env", "physics", "num_envs", "key", "values", "rounds", "min_s", "out")
# set by the benchmark itself: an A/B of these would not time what it names
FIXED = ("env", "physics", "num_envs", "unroll_length", "total_env_steps", "progress")


def check_physics(physics) -> str:
    if physics not in ("mjx", "native"):
        raise SystemExit(f"error: physics must be mjx or native, got {physics!r}")
    return physics


def measure(env: str, physics: str, num_envs: int, key: str, values: list, rounds: int,
            min_s: float) -> list[dict]:
    """One row per value: its ``Program.result()``, ``speedup_vs_first`` (the median over
    rounds of the first value's call time over this value's) and that ratio's range."""
    from jaxcsdac.config import JaxcsdacError
    from jaxcsdac.train import make_train

    env_kw = {"physics": physics} if env == "ant" else {}
    try:  # all values first, so a bad one fails before the first compile
        cfgs = [config_for(env, num_envs, 1, {**env_kw, key: v}) for v in values]
    except JaxcsdacError as e:
        raise SystemExit(f"error: {e}") from None
    progs = [train_program(make_train(c), num_envs, 1, str(v))
             for c, v in zip(cfgs, values, strict=True)]
    interleave(progs, rounds, min_s)
    first = progs[0]
    rows = []
    for v, p in zip(values, progs, strict=True):
        # call i of each program ran in round i: the ratio per round, then its median
        ratios = [a / b for a, b in zip(first.times, p.times, strict=False)]
        rows.append({key: v, **p.result(), "speedup_vs_first": statistics.median(ratios),
                     "speedup_range": [min(ratios), max(ratios)]})
    return rows


def markdown(rows: list[dict], meta: dict, key: str, label: str | None = None,
             noun: str = "value") -> str:
    lines = [f"{meta['env']} ({meta['physics']}), {meta['num_envs']} envs, one training "
             f"iteration per call, 1 device, {meta['machine']}; jax {meta['jax']}; "
             f"`{meta['command']}`", "",
             f"| {label or key} | env steps/s | speedup (median of rounds) | "
             "range | calls | compile s |", "|---|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r["speedup_range"]
        lines.append(f"| {r[key]} | {r['env_steps_per_s']:,.0f} | "
                     f"{r['speedup_vs_first']:.3f} | {lo:.2f}-{hi:.2f} | {r['calls']} | "
                     f"{r['compile_s']:.1f} |")
    lines += ["", f"Speedup: the first {noun}'s call time over this {noun}'s, round by round "
              "(the programs called in turn, each compiled once and called twice first)."]
    return "\n".join(lines)


class Settings(NamedTuple):
    """The keys both this module and its presets read."""
    env: str
    physics: str
    num_envs: int
    rounds: int
    min_s: float
    out: str


def common(args: dict) -> Settings:
    return Settings(str(args.get("env", "ant")), check_physics(str(args.get("physics", "native"))),
                    int(args.get("num_envs", 128)), int(args.get("rounds", 8)),
                    float(args.get("min_s", 60.0)), str(args.get("out", "benchmarks/results")))


def report(module: str, argv: list[str], name: str, s: Settings, key: str, values: list,
           label: str | None = None, noun: str = "value", meta_extra: dict | None = None
           ) -> int:
    """Measures ``values`` of ``key`` under ``s`` and writes OUT/NAME.json and .md, with
    the meta of ``python -m benchmarks.MODULE ARGV``: what this module and its presets
    share."""
    rows = measure(s.env, s.physics, s.num_envs, key, values, s.rounds, s.min_s)
    meta = run_meta(module, argv, env=s.env, physics=s.physics if s.env == "ant" else "jax",
                    num_envs=s.num_envs, **(meta_extra or {}))
    write_results(s.out, name, {"meta": meta, "rows": rows},
                  markdown(rows, meta, key, label=label, noun=noun))
    return 0


def main(argv: list[str]) -> int:
    args = parse_keys(argv, KEYS)
    settings = common(args)  # env, physics and the numbers checked before key and values
    key, values = args.get("key"), args.get("values")
    if not isinstance(key, str) or not key:
        raise SystemExit("error: key must name one trainer config key, e.g. key=num_epochs")
    if key in FIXED:
        raise SystemExit(f"error: key {key!r} is set by the benchmark; "
                         f"it cannot be A/B'd here ({', '.join(FIXED)})")
    if not isinstance(values, list) or len(values) < 2:
        raise SystemExit(f"error: values needs a list of at least two values, got {values!r}")
    return report("config_speedup", argv, f"config_speedup_{key}", settings, key,
                  values, meta_extra={"key": key})


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
