"""What a run's shorter last chunk costs: before, a second program compiled for it; now, the
run's one chunk program with fewer active iterations (``Trainer.run``'s ``active``). And the
price of the active count in every chunk: the plain scan against the counted loop, in
interleaved rounds, as a ratio.

``python -m benchmarks.last_chunk [env=ant] [num_envs=128] [length=7] [remainder=3]
[rounds=5] [min_s=10] [out=benchmarks/results]`` writes OUT/last_chunk.json and
OUT/last_chunk.md. ``length`` is the chunk (``log_every``), ``remainder`` the iterations
left for the last chunk (a run of k x length + remainder iterations).
"""

from __future__ import annotations

import sys
import time

from benchmarks.output import parse_keys, run_meta, write_results
from benchmarks.worker import Program, _strip, interleave, trainer_for

KEYS = ("env", "num_envs", "length", "remainder", "rounds", "min_s", "out")


def measure(env: str, num_envs: int, length: int, remainder: int, rounds: int,
            min_s: float) -> dict:
    import jax
    import numpy as np

    trainer = trainer_for(env, num_envs, 1, {})
    ts = jax.block_until_ready(jax.jit(trainer.init)(jax.random.PRNGKey(0)))
    steps = length * trainer.cfg.steps_per_iteration
    plain = Program("plain scan", lambda s: trainer.run(s, length), (ts,), steps)
    counted = Program("counted loop", lambda s, a: trainer.run(s, length, a),
                      (ts, np.int32(length)), steps)
    interleave([plain, counted], rounds, min_s=min_s)

    # The last chunk, as each way runs it: a fresh program of ``remainder`` iterations
    # (lowered, compiled, called), or the compiled chunk called with ``remainder`` active.
    t0 = time.perf_counter()
    second = jax.jit(lambda s: trainer.run(s, remainder)).lower(*_strip((ts,))).compile()
    jax.block_until_ready(second(*_strip((ts,))))
    before = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(counted.compiled(*_strip((ts, np.int32(remainder)))))
    after = time.perf_counter() - t0
    return {"chunk": {p.name: p.result() for p in (plain, counted)},
            "last_chunk_s": {"second program": before, "same program": after},
            "iteration_s": plain.result()["median_call_s"] / length}


def markdown(res: dict, meta: dict) -> str:
    plain, counted = res["chunk"]["plain scan"], res["chunk"]["counted loop"]
    last = res["last_chunk_s"]
    lines = [f"{meta['env']}, {meta['num_envs']} envs, chunks of {meta['length']} "
             f"iterations, a last chunk of {meta['remainder']}, 1 device, {meta['machine']}; "
             f"jax {meta['jax']}; `{meta['command']}`", "",
             "| what | second program (before) | one program (now) | now / before |",
             "|---|---|---|---|",
             f"| the last chunk, s (compile included) | {last['second program']:.1f} | "
             f"{last['same program']:.1f} | {last['same program'] / last['second program']:.2f} |",
             f"| a full chunk, env steps/s (median of {counted['calls']} interleaved calls) | "
             f"{plain['env_steps_per_s']:,.0f} | {counted['env_steps_per_s']:,.0f} | "
             f"{counted['env_steps_per_s'] / plain['env_steps_per_s']:.2f} |",
             f"| the chunk program's compile, s | {plain['compile_s']:.1f} | "
             f"{counted['compile_s']:.1f} | {counted['compile_s'] / plain['compile_s']:.2f} |",
             "", f"One iteration takes {res['iteration_s']:.2f} s here, so the last chunk's "
             f"{meta['remainder']} iterations alone take about "
             f"{meta['remainder'] * res['iteration_s']:.1f} s; the rest of the first "
             "column is its program's compile."]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    args = parse_keys(argv, KEYS)
    env = str(args.get("env", "ant"))
    num_envs, length = int(args.get("num_envs", 128)), int(args.get("length", 7))
    remainder = int(args.get("remainder", 3))
    if not 0 < remainder < length:
        raise SystemExit(f"error: remainder must be in 1..{length - 1} (length - 1), "
                         f"got {remainder}")
    res = measure(env, num_envs, length, remainder, int(args.get("rounds", 5)),
                  float(args.get("min_s", 10.0)))
    meta = run_meta("last_chunk", argv, env=env, num_envs=num_envs, length=length,
                    remainder=remainder)
    write_results(str(args.get("out", "benchmarks/results")), "last_chunk",
                  {"meta": meta, **res}, markdown(res, meta))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
