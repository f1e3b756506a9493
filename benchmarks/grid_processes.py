"""The grid across processes on one machine: the same grid trained by 1 process on 1 and on
P host devices, and by P processes of 1 device each (``grid.processes=P``), each through the
real grid command in a fresh process.

    python -m benchmarks.grid_processes [points=8] [iterations=6] [processes=2]
                                        [env=cartpole] [results=DIR] [KEY=VALUE: train keys]

Speed: env steps/s of the chunks after the first (which compiles; one iteration per chunk),
the median over them, from process 0's metrics log (each chunk ends with every process's
metrics gathered, so it measures the whole group). Wall: the grid command's own, compile and
test included. Writes benchmarks/results/grid_processes.json and .md.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

RESULTS = os.path.join(os.path.dirname(__file__), "results")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def layouts(processes: int) -> list[tuple[int, int]]:
    """(processes, devices per process) of each measured layout."""
    return [(1, 1), (1, processes), (processes, 1)]


def grid_command(env: str, points: int, iterations: int, steps_per_iteration: int,
                 run_dir: str, processes: int, devices: int, train: dict) -> list[str]:
    mu1 = [round(0.01 * 10 ** (4 * i / max(points - 1, 1)), 6) for i in range(points)]
    args = [f"env={env}", f"total_env_steps={iterations * steps_per_iteration}",
            "log_every=1", "progress=false", "eval_episodes=5", f"run_dir={run_dir}",
            f"grid.mu1={json.dumps(mu1).replace(' ', '')}", f"grid.batch_size={points}",
            f"grid.devices={devices}",
            *(f"{k}={json.dumps(v) if isinstance(v, list) else v}" for k, v in train.items())]
    if processes > 1:
        args.append(f"grid.processes={processes}")
    return [sys.executable, "-m", "jaxcsdac.train", *args]


def measure(env: str, points: int, iterations: int, processes: int, devices: int,
            train: dict, work: str) -> dict:
    from jaxcsdac.train.launch import member_env
    from jaxcsdac.train.run import resolve_config

    steps = resolve_config({"env": env, **train}).steps_per_iteration
    run_dir = os.path.join(work, f"p{processes}-d{devices}")
    cmd = grid_command(env, points, iterations, steps, run_dir, processes, devices, train)
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env={**member_env(dict(os.environ)), "JAX_PLATFORMS": "cpu"},
                         capture_output=True, text=True, timeout=3000, cwd=ROOT)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"{processes} x {devices} failed:\n{res.stderr[-3000:]}")
    sps = {}
    with open(os.path.join(run_dir, "batches", "0000", "metrics.jsonl")) as f:
        for line in f:
            r = json.loads(line)
            sps[r["iteration"]] = r["grid_sps"]
    steady = [v for it, v in sorted(sps.items()) if it > 1]
    with open(os.path.join(run_dir, "timing.json")) as f:
        timing = json.load(f)
    return {"processes": processes, "devices_per_process": devices,
            "devices": timing["devices"], "steady_steps_per_s": statistics.median(steady),
            "chunks_timed": len(steady), "command_wall_s": wall,
            "grid_run_wall_s": timing["grid_run_wall_s"], "steps_per_iteration": steps}


def markdown(results: list[dict], meta: dict) -> str:
    base = results[0]
    lines = [f"Grid of {meta['points']} {meta['env']} points ({meta['iterations']} "
             f"iterations of {base['steps_per_iteration']:,} env steps each, one batch) on "
             f"{meta['machine']}; jax {meta['jax']}; `{meta['command']}`", "",
             "| layout | devices in the mesh | env steps/s (steady) | ratio | command wall (s) |",
             "|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['processes']} process(es) x {r['devices_per_process']} "
                     f"device(s) | {r['devices']} | {r['steady_steps_per_s']:,.0f} | "
                     f"{r['steady_steps_per_s'] / base['steady_steps_per_s']:.2f} | "
                     f"{r['command_wall_s']:.0f} |")
    one, many = results[1], results[2]
    lines += ["", f"{many['processes']} processes x 1 device against 1 process x "
                  f"{one['devices_per_process']} devices: "
                  f"**{many['steady_steps_per_s'] / one['steady_steps_per_s']:.2f}x** the "
                  "steady steps/s; wall (compile and test included) "
                  f"{many['command_wall_s'] / one['command_wall_s']:.2f}x as long."]
    return "\n".join(lines)


def main(argv: list[str], results_dir: str = RESULTS) -> int:
    from jaxcsdac.cli import parse_overrides

    args = parse_overrides(argv)
    env = args.pop("env", "cartpole")
    points = int(args.pop("points", 8))
    iterations = int(args.pop("iterations", 6))
    processes = int(args.pop("processes", 2))
    results_dir = str(args.pop("results", results_dir))
    train = args
    import jax

    with tempfile.TemporaryDirectory(prefix="grid-processes-") as work:
        results = [measure(env, points, iterations, p, d, train, work)
                   for p, d in layouts(processes)]
    meta = {"machine": f"{platform.processor() or platform.machine()}, "
                       f"{os.cpu_count()} cores", "jax": jax.__version__, "env": env,
            "points": points, "iterations": iterations,
            "command": "python -m benchmarks.grid_processes " + " ".join(argv)}
    os.makedirs(results_dir, exist_ok=True)
    with open(os.path.join(results_dir, "grid_processes.json"), "w") as f:
        json.dump({"meta": meta, "results": results}, f, indent=1)
    md = markdown(results, meta)
    with open(os.path.join(results_dir, "grid_processes.md"), "w") as f:
        f.write(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
