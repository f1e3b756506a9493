"""``python -m jaxcsdac.train env=cartpole [key=value ...]``: train CSDAC into a run folder,
then test it (``jaxcsdac.evaluate``).

Any ``grid.*`` key (``grid.mu1=logspace(0.01,100,25) grid.seeds=5 ...``) trains the grid of
reward weights x seeds instead, as one vmapped program (``jaxcsdac.sweep``);
``grid.processes=N`` runs it as N processes on this machine, and ``grid.process_id`` with
``grid.coordinator`` makes this process one member of a group across hosts.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

from jaxcsdac.cli import parse_overrides, run_cli
from jaxcsdac.evaluate import evaluate_run, format_table
from jaxcsdac.sweep import format_grid_table, grid_run
from jaxcsdac.train import processes
from jaxcsdac.train.grid import (
    GridConfig,
    default_host_devices,
    grid_mesh,
    grid_points,
    request_host_devices,
    split_grid_overrides,
)
from jaxcsdac.train.launch import launch_local
from jaxcsdac.train.records import read_metrics
from jaxcsdac.train.run import resolve_config, train_run
from jaxcsdac.train.run_folder import RunFolder, prepare_run_folder


def main(argv: list[str]) -> int:
    overrides, grid = split_grid_overrides(parse_overrides(argv))
    if grid is not None:
        return grid_main(overrides, grid, argv)
    cfg = resolve_config(overrides)
    # writable, resumable: checked before anything is printed; the folder named once
    cfg = dataclasses.replace(cfg, run_dir=prepare_run_folder(cfg).path)
    print(f"training {cfg.env}: {cfg.num_iterations} iterations x {cfg.num_envs} envs x "
          f"{cfg.unroll_length} steps", file=sys.stderr)
    out = train_run(cfg)
    t0 = time.perf_counter()
    summary = evaluate_run(out["trainer"], out["state"], out["run_dir"], cfg.eval_episodes,
                           metrics_rows=read_metrics(out["run_dir"]))
    folder = RunFolder(out["run_dir"])  # the command's wall time: training, then this
    folder.write_json(folder.timing, {**folder.read_json(folder.timing),
                                      "eval_wall_s": time.perf_counter() - t0})
    print(format_table(summary, f"{cfg.env}: {summary['episodes']} test episodes "
                                f"({out['run_dir']})"))
    return 0


def grid_main(overrides: dict, grid_flat: dict, argv: list[str]) -> int:
    grid = GridConfig.from_flat(grid_flat)
    if grid.launches_locally:  # grid.processes=N: N members on this machine
        cfg = resolve_config(overrides)
        folder = prepare_run_folder(cfg)  # checked, and named once for every member
        devices = grid.devices or default_host_devices(grid, local_processes=grid.processes)
        print(f"starting {grid.processes} grid processes on this machine, {devices} "
              f"device(s) each ({folder.path})", file=sys.stderr)
        return launch_local(argv, grid.processes, folder.path, devices)
    # before JAX starts its CPU backend; 0: one host device per core (GPUs: all visible)
    request_host_devices(grid.devices or default_host_devices(grid))
    cfg = resolve_config(overrides)
    if grid.in_group:
        processes.join(grid.membership(), grid.join_timeout_s)
    grid_mesh(grid.devices)  # enough devices? (checked before the run folder is touched)
    if not grid.in_group:
        cfg = dataclasses.replace(cfg, run_dir=prepare_run_folder(cfg).path)
    writer = processes.is_writer()
    n = len(grid_points(cfg, grid))
    if writer:
        print(f"training a {cfg.env} grid of {n} points: {cfg.num_iterations} iterations x "
              f"{cfg.num_envs} envs x {cfg.unroll_length} steps each", file=sys.stderr)
    try:
        with processes.group_errors():
            out = grid_run(cfg, grid)
    except processes.GroupBrokeOff as e:
        # JAX's client would wait at its shutdown barrier for the process that is gone and
        # abort with a stack trace after its heartbeat timeout; the checkpoints are on disk
        print(f"error: {e}; resume with resume=true run_dir={cfg.run_dir}", file=sys.stderr,
              flush=True)
        os._exit(e.exit_code)
    if writer:
        print(format_grid_table(out["grid"], out["pareto"], out["run_dir"]))
    return 0


def entry() -> None:
    raise SystemExit(run_cli(main))


if __name__ == "__main__":
    entry()
