"""What the per-sub-carrier networks' size costs a training iteration: pi_L1 and V^L1 run once
per sub-carrier (J rows a sample), so their hidden layers are paid J times in the rollout
and in every minibatch. The iteration at each ``power_hidden`` in interleaved rounds, one
process, as a ratio to the first.

``python -m benchmarks.power_network [env=ant] [physics=native] [num_envs=128]
[sizes=[[32,32],[16,16],[16]]] [rounds=8] [min_s=60] [out=benchmarks/results]`` writes
OUT/power_network.json and OUT/power_network.md. Each size is the env's trainer config
(``conf/<env>.yaml``) with ``power_hidden`` replaced; ``physics`` applies to Ant only.
"""

from __future__ import annotations

import statistics
import sys

from benchmarks.output import parse_keys, run_meta, write_results
from benchmarks.worker import interleave, train_program, trainer_for

KEYS = ("env", "physics", "num_envs", "sizes", "rounds", "min_s", "out")
DEFAULT_SIZES = ((32, 32), (16, 16), (16,))


def check_sizes(sizes) -> tuple[tuple[int, ...], ...]:
    """[[32, 32], [16]] -> ((32, 32), (16,)); at least two, each a non-empty list of
    positive widths."""
    try:
        out = tuple(tuple(int(w) for w in s) for s in sizes)
    except TypeError:
        raise SystemExit(f"error: sizes must be a list of lists of widths, got {sizes!r}"
                         ) from None
    if len(out) < 2 or any(not s or min(s) < 1 for s in out):
        raise SystemExit("error: sizes needs at least two non-empty lists of widths >= 1, "
                         f"got {sizes!r}")
    return out


def measure(env: str, physics: str, num_envs: int, sizes, rounds: int, min_s: float
            ) -> list[dict]:
    env_kw = {"physics": physics} if env == "ant" else {}
    progs = []
    for size in sizes:
        trainer = trainer_for(env, num_envs, 1, {**env_kw, "power_hidden": list(size)})
        progs.append(train_program(trainer, num_envs, 1, str(list(size))))
    interleave(progs, rounds, min_s)
    first = progs[0]
    rows = []
    for size, p in zip(sizes, progs, strict=True):
        # call i of each program ran in round i: the ratio per round, then its median
        ratios = [a / b for a, b in zip(first.times, p.times, strict=False)]
        rows.append({"power_hidden": list(size), **p.result(),
                     "speedup_vs_first": statistics.median(ratios),
                     "speedup_range": [min(ratios), max(ratios)]})
    return rows


def markdown(rows: list[dict], meta: dict) -> str:
    lines = [f"{meta['env']} ({meta['physics']}), {meta['num_envs']} envs, one training "
             f"iteration per call, 1 device, {meta['machine']}; jax {meta['jax']}; "
             f"`{meta['command']}`", "",
             "| power_hidden (pi_L1, V^L1) | env steps/s | speedup (median of rounds) | "
             "range | calls | compile s |", "|---|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r["speedup_range"]
        lines.append(f"| {r['power_hidden']} | {r['env_steps_per_s']:,.0f} | "
                     f"{r['speedup_vs_first']:.3f} | {lo:.2f}-{hi:.2f} | {r['calls']} | "
                     f"{r['compile_s']:.1f} |")
    lines += ["", "Speedup: the first size's call time over this size's, round by round "
              "(the programs called in turn, each compiled once and called twice first)."]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = parse_keys(argv, KEYS)
    env, physics = str(args.get("env", "ant")), str(args.get("physics", "native"))
    if physics not in ("mjx", "native"):
        raise SystemExit(f"error: physics must be mjx or native, got {physics!r}")
    sizes = check_sizes(args.get("sizes", DEFAULT_SIZES))
    num_envs = int(args.get("num_envs", 128))
    rows = measure(env, physics, num_envs, sizes, int(args.get("rounds", 8)),
                   float(args.get("min_s", 60.0)))
    meta = run_meta("power_network", argv, env=env,
                    physics=physics if env == "ant" else "jax", num_envs=num_envs)
    write_results(str(args.get("out", "benchmarks/results")), "power_network",
                  {"meta": meta, "rows": rows}, markdown(rows, meta))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
