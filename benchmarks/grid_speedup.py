"""The grid's speed-up: G grid points trained as one vmapped program
against the same G points run one after another, and the vmapped grid sharded over 1 against
2 host devices. Each device count runs in its own process (XLA reads the host device count
once, at start).

    python -m benchmarks.grid_speedup [points=16] [iterations=4] [devices=[1,2]] [env=cartpole]
                                      [results=DIR] [KEY=VALUE: train config keys, e.g. num_envs=64]

Writes benchmarks/results/grid_speedup.json and .md. Timings: every program is warmed up
twice first (the second call must not recompile; it is checked), then timed over
``repeats`` calls; the fastest is kept.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time

from benchmarks.output import write_results
from benchmarks.worker import _memory, _rss_mb

RESULTS = os.path.join(os.path.dirname(__file__), "results")


def _timed(fn, repeats: int) -> float:
    import jax

    for _ in range(2):  # warm-up: compile, then a call that must hit the cache
        jax.block_until_ready(fn())
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def measure(env: str, points: int, iterations: int, sequential: bool, repeats: int,
            train: dict | None = None) -> dict:
    """In this process: the vmapped grid over all visible devices, and (if asked) the same
    points one after another on one device."""
    import jax
    import numpy as np
    from jax.sharding import NamedSharding, PartitionSpec

    from jaxcsdac.envs import Weights
    from jaxcsdac.train import processes
    from jaxcsdac.train.grid import GridConfig, GridPrograms, grid_mesh, grid_points
    from jaxcsdac.train.run import resolve_config

    train = train or {}
    base = resolve_config({"env": env, **train})
    cfg = resolve_config({"env": env, **train, "progress": False,
                          "total_env_steps": iterations * base.steps_per_iteration})
    from jaxcsdac.train.loop import make_train

    trainer = make_train(cfg)
    mu1 = [0.01 * 10 ** (4 * i / max(points - 1, 1)) for i in range(points)]  # 0.01..100
    grid = GridConfig(mu1=tuple(mu1))
    pts = grid_points(cfg, grid)
    mesh = grid_mesh(0)
    programs = GridPrograms(trainer, mesh)
    from jaxcsdac.train.grid import point_inputs

    keys, weights = point_inputs(pts, mesh)
    t0 = time.perf_counter()
    state0 = jax.block_until_ready(programs.init(keys, weights))
    chunk = programs.chunk(iterations)  # the program a grid's training calls
    active = processes.global_array(np.int32(iterations),
                                    NamedSharding(mesh, PartitionSpec()))

    def run(state):
        return chunk(state, active)

    jax.block_until_ready(run(state0))
    compile_s = time.perf_counter() - t0
    out = {"env": env, "points": points, "iterations": iterations,
           "num_envs": cfg.num_envs, "unroll_length": cfg.unroll_length,
           "devices": mesh.devices.size, "grid_compile_s": compile_s}
    mem = _memory(chunk.lower(state0, active).compile())  # XLA's own accounting of the buffers
    if mem:
        out["program_bytes"] = int(sum(mem.values()) * 2**20)
        out["program_bytes_per_point"] = out["program_bytes"] / points
    out["vmapped_s"] = _timed(lambda: run(state0), repeats)
    out["vmapped_cache_size"] = chunk._cache_size()
    steps = points * iterations * cfg.steps_per_iteration
    out["vmapped_steps_per_s"] = steps / out["vmapped_s"]
    if sequential:
        init = jax.jit(trainer.init)
        run1 = jax.jit(trainer.run, static_argnums=1)
        states = [jax.block_until_ready(init(jax.random.PRNGKey(p.seed),
                                             Weights.create(p.mu1, p.mu2, p.mu3)))
                  for p in pts]

        def one_after_another():
            return [run1(s, iterations, np.int32(iterations)) for s in states]

        out["sequential_s"] = _timed(one_after_another, repeats)
        out["sequential_cache_size"] = run1._cache_size()
        out["sequential_steps_per_s"] = steps / out["sequential_s"]
        out["vmapped_over_sequential"] = out["sequential_s"] / out["vmapped_s"]
    out["peak_rss_bytes"] = _rss_mb() * 2**20
    return out


def _child(args: dict) -> dict:
    n = int(args["devices"])
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                        f" --xla_force_host_platform_device_count={n}").strip()
    env.setdefault("JAX_PLATFORMS", "cpu")
    cmd = [sys.executable, "-m", "benchmarks.grid_speedup", "child=true",
           *(f"{k}={json.dumps(v) if isinstance(v, list) else v}" for k, v in args.items())]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=3000,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    if res.returncode != 0:
        raise RuntimeError(f"devices={n} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def markdown(results: list[dict], meta: dict) -> str:
    one = next(r for r in results if r["devices"] == 1)
    lines = [f"Grid of {one['points']} {one['env']} points ({one['num_envs']} envs x "
             f"{one['unroll_length']} steps, {one['iterations']} iterations each) on "
             f"{meta['machine']}; jax {meta['jax']}; `{meta['command']}`", "",
             "| program | devices | wall (s) | env steps/s | ratio |", "|---|---|---|---|---|",
             f"| {one['points']} points one after another | 1 | {one['sequential_s']:.2f} | "
             f"{one['sequential_steps_per_s']:,.0f} | 1.00 |"]
    for r in results:
        lines.append(f"| {r['points']} points vmapped | {r['devices']} | {r['vmapped_s']:.2f} |"
                     f" {r['vmapped_steps_per_s']:,.0f} | "
                     f"{one['sequential_s'] / r['vmapped_s']:.2f} |")
    lines += ["", "Compile of the vmapped grid (init + first chunk): " + ", ".join(
        f"{r['grid_compile_s']:.0f} s on {r['devices']} device(s)" for r in results) + "."]
    if "program_bytes_per_point" in one:
        per = one["program_bytes_per_point"]
        lines.append(f"Memory: XLA's buffers for the {one['points']}-point program "
                     f"{one['program_bytes'] / 2**20:.0f} MiB ({per / 2**20:.1f} MiB per "
                     f"point, so the paper's 125-point sweep of one weight needs about "
                     f"{125 * per / 2**30:.2f} GiB in one batch); peak RSS of the process "
                     f"{one['peak_rss_bytes'] / 2**30:.2f} GiB.")
    return "\n".join(lines)


def main(argv: list[str], results_dir: str = RESULTS) -> int:
    from jaxcsdac.cli import parse_overrides

    args = parse_overrides(argv)
    env = args.pop("env", "cartpole")
    points = int(args.pop("points", 16))
    iterations = int(args.pop("iterations", 4))
    repeats = int(args.pop("repeats", 2))
    child = args.pop("child", False)
    results_dir = str(args.pop("results", results_dir))
    devices = args.pop("devices", [1, 2])
    train = args  # the rest: train config keys (num_envs=64, ...)
    if child:
        out = measure(env, points, iterations, int(devices) == 1, repeats, train)
        print(json.dumps(out))
        return 0
    import jax

    devices = devices if isinstance(devices, list) else [devices]
    results = [_child({"env": env, "points": points, "iterations": iterations,
                       "repeats": repeats, "devices": d, **train}) for d in devices]
    meta = {"machine": f"{platform.processor() or platform.machine()}, "
                       f"{os.cpu_count()} cores", "jax": jax.__version__,
            "command": "python -m benchmarks.grid_speedup " + " ".join(argv)}
    md = markdown(results, meta)
    write_results(results_dir, "grid_speedup", {"meta": meta, "results": results}, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
