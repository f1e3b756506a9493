"""The grid across processes on one machine: the same grid trained by 1 process on 1 and on
P host devices, and by P processes of 1 device each (``grid.processes=P``), each through the
real grid command in a fresh process.

    python -m benchmarks.grid_processes [points=8] [iterations=6] [processes=2]
                                        [env=cartpole] [results=DIR] [KEY=VALUE: train keys]

Members started by the launcher run each on its own cores; the same group started by hand
shares every core, as it would on hosts of their own (measured beside it).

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

from benchmarks.output import write_results

RESULTS = os.path.join(os.path.dirname(__file__), "results")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def layouts(processes: int) -> list[tuple[int, int, bool]]:
    """(processes, devices per process, pinned) of each measured layout: pinned members are
    the launcher's (each on its own cores); unpinned ones are started here by hand, as
    members of a group across hosts would be, sharing every core."""
    return [(1, 1, False), (1, processes, False), (processes, 1, True),
            (processes, 1, False)]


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
            pinned: bool, train: dict, work: str) -> dict:
    from jaxcsdac.train.launch import free_port, member_env
    from jaxcsdac.train.run import resolve_config

    steps = resolve_config({"env": env, **train}).steps_per_iteration
    run_dir = os.path.join(work, f"p{processes}-d{devices}-{'pinned' if pinned else 'shared'}")
    cmd = grid_command(env, points, iterations, steps, run_dir, processes, devices, train)
    if processes > 1 and not pinned:
        address = f"127.0.0.1:{free_port()}"
        cmds = [[*cmd, f"grid.process_id={i}", f"grid.coordinator={address}"]
                for i in range(processes)]
    else:
        cmds = [cmd]
    env_vars = {**member_env(dict(os.environ)), "JAX_PLATFORMS": "cpu"}
    t0 = time.perf_counter()
    procs = [subprocess.Popen(c, env=env_vars, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True, cwd=ROOT) for c in cmds]
    errs = [p.communicate(timeout=3000)[1] for p in procs]
    wall = time.perf_counter() - t0
    for p, err in zip(procs, errs, strict=True):
        if p.returncode != 0:
            raise RuntimeError(f"{processes} x {devices} failed:\n{err[-3000:]}")
    sps = {}
    with open(os.path.join(run_dir, "batches", "0000", "metrics.jsonl")) as f:
        for line in f:
            r = json.loads(line)
            sps[r["iteration"]] = r["grid_sps"]
    steady = [v for it, v in sorted(sps.items()) if it > 1]
    with open(os.path.join(run_dir, "timing.json")) as f:
        timing = json.load(f)
    return {"processes": processes, "devices_per_process": devices, "pinned": pinned,
            "devices": timing["devices"], "steady_steps_per_s": statistics.median(steady),
            "first_chunk_s": points * steps / sps[1],
            "chunks_timed": len(steady), "command_wall_s": wall,
            "grid_run_wall_s": timing["grid_run_wall_s"], "steps_per_iteration": steps}


def markdown(results: list[dict], meta: dict) -> str:
    base = results[0]
    lines = [f"Grid of {meta['points']} {meta['env']} points ({meta['iterations']} "
             f"iterations of {base['steps_per_iteration']:,} env steps each, one batch) on "
             f"{meta['machine']}; jax {meta['jax']}; `{meta['command']}`", "",
             "| layout | devices in the mesh | env steps/s (steady) | ratio | first chunk, "
             "compile included (s) | command wall (s) |",
             "|---|---|---|---|---|---|"]
    for r in results:
        how = ("" if r["processes"] == 1 else
               ", each on its own core (the launcher)" if r["pinned"] else
               ", sharing the cores (started by hand)")
        lines.append(f"| {r['processes']} process(es) x {r['devices_per_process']} "
                     f"device(s){how} | {r['devices']} | {r['steady_steps_per_s']:,.0f} | "
                     f"{r['steady_steps_per_s'] / base['steady_steps_per_s']:.2f} | "
                     f"{r['first_chunk_s']:.0f} | {r['command_wall_s']:.0f} |")
    one, many, shared = results[1], results[2], results[3]
    lines += ["", f"{many['processes']} processes x 1 device (the launcher's) against 1 "
                  f"process x {one['devices_per_process']} devices: "
                  f"**{many['steady_steps_per_s'] / one['steady_steps_per_s']:.2f}x** the "
                  "steady steps/s; the command's wall (compile and test included) "
                  f"{many['command_wall_s'] / one['command_wall_s']:.2f}x as long. Pinned "
                  "against sharing the cores: "
                  f"{many['steady_steps_per_s'] / shared['steady_steps_per_s']:.2f}x."]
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
        results = [measure(env, points, iterations, p, d, pinned, train, work)
                   for p, d, pinned in layouts(processes)]
    meta = {"machine": f"{platform.processor() or platform.machine()}, "
                       f"{os.cpu_count()} cores", "jax": jax.__version__, "env": env,
            "points": points, "iterations": iterations,
            "command": "python -m benchmarks.grid_processes " + " ".join(argv)}
    md = markdown(results, meta)
    write_results(results_dir, "grid_processes", {"meta": meta, "results": results}, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
