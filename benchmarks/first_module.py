"""The first module's price: one cart-pole training iteration with the paper's power policy
(one joint MLP over s^1 and A, R^1's shared advantage) against the default (the
per-sub-carrier pi_L1 and its baseline V^L1), in the same process, as a ratio.

``python -m benchmarks.first_module [num_envs=256] [rounds=5] [min_s=10] [out=benchmarks/results]``
writes OUT/first_module.json and OUT/first_module.md. Each program is compiled once, called
twice to warm up, then both are called in interleaved rounds and each one's median call
time kept (``benchmarks.worker.interleave``), so that other load hits both alike.
"""

from __future__ import annotations

import sys

from benchmarks.output import run_meta, write_results
from benchmarks.worker import interleave, rollout_program, train_program, trainer_for

# The paper's first module: what the default departs from (docs/power.md).
PAPER_FIRST_MODULE = {"power_policy": "joint", "power_advantage": "shared",
                      "power_std_lr_scale": 1.0, "mask_idle_urllc": False}
VARIANTS = (("paper's first module", PAPER_FIRST_MODULE), ("default (per sub-carrier)", {}))


def measure(num_envs: int, rounds: int, min_s: float = 10.0) -> list[dict]:
    programs = []
    for label, overrides in VARIANTS:
        trainer = trainer_for("cartpole", num_envs, 1, overrides)
        programs.append((label, "training iteration",
                         train_program(trainer, num_envs, 1, f"{label}: train")))
        programs.append((label, "rollout", rollout_program(trainer, num_envs, 1,
                                                           f"{label}: rollout")))
    interleave([p for _, _, p in programs], rounds, min_s=min_s)
    return [{"variant": label, "program": what, **p.result()} for label, what, p in programs]


def markdown(rows: list[dict], meta: dict) -> str:
    base = {r["program"]: r for r in rows if r["variant"] == VARIANTS[0][0]}
    lines = [f"Cart-pole, {meta['num_envs']} envs x 32 steps per iteration, 1 device, "
             f"{meta['machine']}; jax {meta['jax']}; `{meta['command']}`", "",
             "| first module | program | median call (s) | env steps/s | vs the paper's | "
             "compile (s) |", "|---|---|---|---|---|---|"]
    for r in rows:
        ratio = r["env_steps_per_s"] / base[r["program"]]["env_steps_per_s"]
        lines.append(f"| {r['variant']} | {r['program']} | {r['median_call_s']:.3f} | "
                     f"{r['env_steps_per_s']:,.0f} | {ratio:.2f} | {r['compile_s']:.1f} |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    from jaxcsdac.cli import parse_overrides

    args = parse_overrides(argv)
    num_envs = int(args.pop("num_envs", 256))
    rounds = int(args.pop("rounds", 5))
    min_s = float(args.pop("min_s", 10.0))
    out = str(args.pop("out", "benchmarks/results"))
    if args:
        raise SystemExit(f"error: unknown key {sorted(args)[0]!r}; known: num_envs, rounds, "
                         "min_s, out")
    rows = measure(num_envs, rounds, min_s)
    meta = run_meta("first_module", argv, num_envs=num_envs)
    md = markdown(rows, meta)
    write_results(out, "first_module", {"meta": meta, "rows": rows}, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
