"""A mu-grid run (Section IV's sweep): train every batch of points (``train.grid``), test
each point on the standard episodes and the UUB recovery test as one sharded program, and
summarize the folder: ``grid_points.jsonl`` (one row per point and seed, appended as batches
finish, so that a resumed grid skips them), ``grid.csv`` (mean and std over seeds per weight
triple), ``pareto.csv`` (Definition 2's non-dominated points in (updates, power) among those
without failed episodes) and ``figures/pareto_front.png``.

CLI: ``python -m jaxcsdac.train env=cartpole grid.mu1=logspace(0.01,100,25) grid.seeds=5``.
"""

from __future__ import annotations

import csv
import os
import time
from collections.abc import Callable

import jax
import numpy as np
from tqdm import tqdm

from jaxcsdac import plots
from jaxcsdac.config import ConfigError
from jaxcsdac.evaluate import batch_point_rows, evaluation_program
from jaxcsdac.metrics import aggregate, pareto_rows, weight_key
from jaxcsdac.train import processes
from jaxcsdac.train.config import TrainConfig
from jaxcsdac.train.grid import (
    GridConfig,
    GridPrograms,
    batch_layout,
    check_grid_resume,
    grid_batches,
    grid_mesh,
    grid_points,
    resumed_batch_layout,
    train_batch,
)
from jaxcsdac.train.loop import make_train
from jaxcsdac.train.records import host_cpu
from jaxcsdac.train.run_folder import RunFolder, prepare_run_folder


def write_csv(path: str, rows: list[dict]) -> None:
    with open(path + ".tmp", "w", newline="") as f:
        if rows:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    os.replace(path + ".tmp", path)


def summarize_points(point_rows: list[dict]) -> dict:
    """{"grid": mean and std over seeds per weight triple, "pareto": its front}."""
    rows = aggregate(point_rows)
    return {"grid": rows, "pareto": pareto_rows(rows)}


def write_outputs(folder: RunFolder, point_rows: list[dict]) -> dict:
    """grid.csv, pareto.csv and the front's figure from the evaluated points."""
    out = summarize_points(point_rows)
    rows, front = out["grid"], out["pareto"]
    write_csv(folder.grid_csv, rows)
    write_csv(folder.pareto_csv, front)
    plots.pareto_front(rows, front, folder.figure("pareto_front.png"))
    plots.power_qos_front(rows, folder.figure("power_qos_front.png"))
    return out


def grid_run(cfg: TrainConfig, grid: GridConfig,
             progress_fn: Callable[[dict], None] | None = None) -> dict:
    """Trains and evaluates the whole grid into ``cfg.run_dir``; returns
    {"run_dir", "points", "grid", "pareto", "wall_s"}.

    Batches of ``grid.batch_size`` points run one after another, each as one sharded
    program (``train.grid.batch_layout``). Within a batch, chunks of ``log_every``
    iterations report progress and checkpoint the stacked state; a resumed grid skips
    evaluated batches and restores the interrupted one. ``progress_fn`` gets {"points",
    "iteration", "sps", "rows"} after each chunk (an exception there stops the grid as a kill
    would).

    In a group of processes (``jaxcsdac.train.processes``) every process calls this with
    the same config and run_dir (checked first): the mesh spans all their devices, each
    trains its slots, every process returns the same result, and process 0 alone writes
    the folder (orbax writes each process's shards of the checkpoints)."""
    t_start = time.perf_counter()
    points = grid_points(cfg, grid)
    mesh = grid_mesh(grid.devices)
    ndev = mesh.devices.size
    batch = batch_layout(len(points), grid, ndev)
    if cfg.resume and cfg.run_dir:
        batch = resumed_batch_layout(cfg.run_dir, batch, ndev)
    group = jax.process_count()
    if group > 1:
        if not cfg.run_dir:
            raise ConfigError("run_dir: a grid over several processes needs run_dir= (the "
                              "same folder, shared by every process)")
        # every process trains the same grid into the same folder (process 0's is the one)
        flat = {k: v for k, v in cfg.to_flat().items() if k != "progress"}
        processes.check_same("config", {**flat, **{f"grid.{k}": v for k, v in
                                                   grid.to_flat().items() if k != "devices"}})

    def prepare() -> tuple[str, list[dict]]:
        folder = prepare_run_folder(cfg)
        check_grid_resume(folder, grid, cfg.resume)
        folder.save_config(cfg)
        return folder.path, folder.read_point_rows() if cfg.resume else []

    path, done_rows = processes.on_writer(prepare)  # checked and written by process 0 alone
    folder = RunFolder(path)
    writer = processes.is_writer()
    trainer = make_train(cfg)
    programs = GridPrograms(trainer, mesh)
    evaluate = evaluation_program(trainer, mesh, cfg.eval_episodes)
    done = {r["point"] for r in done_rows}
    per_point = cfg.num_iterations * cfg.steps_per_iteration
    bar = tqdm(total=len(points) * per_point, unit="step", unit_scale=True,
               dynamic_ncols=True, disable=not (cfg.progress and writer),
               initial=len(done) * per_point)
    try:
        for b, idx, slots in grid_batches(len(points), batch):
            if all(i in done for i in idx):
                continue
            padded = [points[i] for i in slots]

            def on_chunk(steps, sps, last, idx=idx):
                bar.update(steps)
                if not last:
                    return
                bar.set_postfix_str(
                    f"points {idx[0]}-{idx[-1]} "
                    f"ret {np.mean([r['return'] or 0 for r in last]):.1f} "
                    f"upd/ep {np.mean([r['updates_per_episode'] or 0 for r in last]):.1f} "
                    f"sps {sps:.0f}", refresh=False)
                if progress_fn is not None:
                    progress_fn({"points": idx, "iteration": last[0]["iteration"],
                                 "sps": sps, "rows": last})

            ts, weights, history = train_batch(programs, cfg, padded, idx, folder.batch(b),
                                               on_chunk)
            rows = batch_point_rows(processes.gather(evaluate(ts, weights)), points, slots,
                                    idx, lambda i, h=history, b0=idx[0]: h[i - b0],
                                    trainer.env.episode_length)
            if writer:
                folder.append_point_rows(rows)
            done_rows += rows
    finally:
        bar.close()
    done_rows = sorted({r["point"]: r for r in done_rows}.values(), key=lambda r: r["point"])
    out = write_outputs(folder, done_rows) if writer else summarize_points(done_rows)
    wall = time.perf_counter() - t_start
    if writer:
        folder.write_json(folder.timing, {
            "grid_run_wall_s": wall, "points": len(points), "batch_size": batch,
            "devices": ndev, "processes": group, "backend": jax.default_backend(),
            "resumed": bool(cfg.resume), "cpu": host_cpu()})
    return {"run_dir": folder.path, "points": done_rows, **out, "wall_s": wall}


def format_grid_table(grid_rows: list[dict], front: list[dict], run_dir: str = "") -> str:
    """The grid as a text table (mean over seeds), Pareto-optimal rows starred."""
    on_front = {weight_key(r) for r in front}
    head = (f"{'':1} {'mu1':>8} {'mu2':>8} {'mu3':>8} {'updates':>9} {'power_w':>10} "
            f"{'viol':>7} {'return':>8} {'failed':>6}")
    lines = [f"grid ({run_dir}): {len(grid_rows)} weight triples, * = Pareto-optimal", head]
    for r in grid_rows:
        star = "*" if weight_key(r) in on_front else ""
        lines.append(f"{star:1} {r['mu1']:>8.3g} {r['mu2']:>8.3g} {r['mu3']:>8.3g} "
                     f"{r['updates_mean']:>9.2f} {r['mean_power_w_mean']:>10.3e} "
                     f"{r['violations_mean']:>7.1f} {r['control_return_mean']:>8.1f} "
                     f"{r['failed_episodes']:>6d}")
    return "\n".join(lines)
