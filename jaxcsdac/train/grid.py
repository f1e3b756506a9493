"""The mu1..mu3 grid (SPEC §8): every (mu1, mu2, mu3, seed) point trained as one vmapped
``Trainer.train``, the grid axis sharded over devices with ``shard_map``, in batches of
``grid.batch_size`` points so that a sweep larger than memory still runs.

CLI: ``python -m jaxcsdac.train env=cartpole grid.mu1=logspace(0.01,100,25) grid.seeds=5``
(any ``grid.*`` key turns on grid mode). The run folder gets ``grid_points.jsonl`` (one
evaluated row per point and seed, appended as batches finish, so a resumed grid skips them),
``grid.csv`` (mean and std over seeds per weight triple), ``pareto.csv`` (Definition 2's
non-dominated points in (updates, power) among those without failed episodes) and
``figures/pareto_front.png``. On CPU, host devices come from
``--xla_force_host_platform_device_count`` (``grid.devices=N`` sets it before JAX starts; by
default one per core); on several hosts the same code runs after ``jax.distributed.initialize()``.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import itertools
import json
import math
import os
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import yaml
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxcsdac.config import ConfigError, check_positive_int, check_type, split_overrides
from jaxcsdac.envs import Weights
from jaxcsdac.train.checkpoint import Checkpoints
from jaxcsdac.train.config import TrainConfig
from jaxcsdac.train.loop import Trainer, make_train, run_chunks
from jaxcsdac.train.records import MetricsLog, metrics_rows, read_metrics

GRID_AXIS = "grid"
# Per-point evaluation metrics aggregated over seeds in grid.csv.
GRID_METRICS = ("updates", "delivered_updates", "mean_power_w", "mean_bs_power_w",
                "violations", "control_return", "network_return", "qos_ratio",
                "episode_length")


@dataclasses.dataclass(frozen=True)
class GridConfig:
    """mu1/mu2/mu3: the values of each weight (empty: the train config's single value);
    seeds: training seeds per weight triple (``seed``, ``seed + 1``, ...); batch_size: grid
    points per vmapped program (0: all at once); devices: devices to shard over (0: all)."""

    mu1: tuple[float, ...] = ()
    mu2: tuple[float, ...] = ()
    mu3: tuple[float, ...] = ()
    seeds: int = 1
    batch_size: int = 0
    devices: int = 0

    def __post_init__(self):
        for name in ("mu1", "mu2", "mu3"):
            values = getattr(self, name)
            if not isinstance(values, tuple):
                raise ConfigError(f"grid.{name}: expected a list of numbers, got {values!r}")
            for v in values:
                check_type(f"grid.{name}", v, float)
                if v < 0:
                    raise ConfigError(f"grid.{name}: weights must be >= 0, got {v!r}")
            if len(set(values)) != len(values):
                raise ConfigError(f"grid.{name}: repeated value in {list(values)}")
        check_positive_int("grid.seeds", self.seeds)
        check_positive_int("grid.batch_size", self.batch_size, minimum=0)
        check_positive_int("grid.devices", self.devices, minimum=0)

    @classmethod
    def from_flat(cls, flat: dict) -> GridConfig:
        """{'mu1': [..] or a number, 'seeds': 5, ...} (keys without the ``grid.`` prefix)."""
        known = {f.name for f in dataclasses.fields(cls)}
        split_overrides({f"grid.{k}": v for k, v in flat.items()},
                        {"grid": {f"grid.{k}" for k in known}}, "grid")
        kwargs = {}
        for k, v in flat.items():
            if k in ("mu1", "mu2", "mu3"):
                v = tuple(v) if isinstance(v, (list, tuple)) else (v,)
            kwargs[k] = v
        return cls(**kwargs)

    def to_flat(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items()}


def split_grid_overrides(overrides: dict) -> tuple[dict, dict | None]:
    """Separates ``grid.*`` keys from the train config's: (train overrides, grid or None)."""
    grid = {k[len("grid."):]: v for k, v in overrides.items() if k.startswith("grid.")}
    rest = {k: v for k, v in overrides.items() if not k.startswith("grid.")}
    if "grid" in rest:
        raise ConfigError("grid: set its fields as grid.mu1=[...], grid.seeds=N, ...")
    return rest, (grid if grid else None)


@dataclasses.dataclass(frozen=True)
class GridPoint:
    mu1: float
    mu2: float
    mu3: float
    seed: int


def grid_points(cfg: TrainConfig, grid: GridConfig) -> list[GridPoint]:
    """The product mu1 x mu2 x mu3 x seeds, seed fastest."""
    axes = [grid.mu1 or (cfg.mu1,), grid.mu2 or (cfg.mu2,), grid.mu3 or (cfg.mu3,)]
    seeds = [cfg.seed + i for i in range(grid.seeds)]
    return [GridPoint(float(a), float(b), float(c), s)
            for a, b, c, s in itertools.product(*axes, seeds)]


def pareto_mask(costs: np.ndarray) -> np.ndarray:
    """Definition 2 (Pareto optimality) for minimization: row i is kept unless some row j is
    no worse in every column and strictly better in one. Equal rows keep each other.
    costs: (n, m) -> bool (n,)."""
    costs = np.asarray(costs, np.float64)
    n = len(costs)
    keep = np.ones(n, bool)
    for i in range(n):
        no_worse = (costs <= costs[i]).all(axis=1)
        better = (costs < costs[i]).any(axis=1)
        keep[i] = not (no_worse & better).any()
    return keep


# --- the vectorized program ---
def grid_mesh(devices: int = 0) -> Mesh:
    available = jax.devices()
    n = len(available) if devices == 0 else devices
    if n > len(available):
        raise ConfigError(f"grid.devices: {n} requested, {len(available)} visible "
                          f"({jax.default_backend()})")
    return Mesh(np.array(available[:n]), (GRID_AXIS,))


def sharded(fn: Callable, mesh: Mesh) -> Callable:
    """vmap(fn) over the leading (grid) axis of every argument and output, that axis split
    over the mesh's devices: each device runs its slice; nothing is communicated."""
    spec = PartitionSpec(GRID_AXIS)
    return jax.jit(jax.shard_map(jax.vmap(fn), mesh=mesh, in_specs=spec, out_specs=spec,
                                 check_vma=False))


def point_inputs(points: Sequence[GridPoint], mesh: Mesh):
    """(keys (G, 2), Weights of (G,) leaves), placed on the mesh."""
    sharding = NamedSharding(mesh, PartitionSpec(GRID_AXIS))
    keys = jnp.stack([jax.random.PRNGKey(p.seed) for p in points])
    w = Weights.create([p.mu1 for p in points], [p.mu2 for p in points],
                       [p.mu3 for p in points])
    return jax.device_put((keys, w), sharding)


@dataclasses.dataclass(frozen=True, eq=False)
class GridPrograms:
    """The jitted pieces of a grid batch: init, a chunk of iterations, the evaluation."""

    trainer: Trainer
    mesh: Mesh
    eval_episodes: int

    @functools.cached_property
    def init(self):
        return sharded(self.trainer.init, self.mesh)

    @functools.lru_cache(maxsize=4)  # noqa: B019 - one compile per chunk length
    def run(self, num_iterations: int):
        return sharded(lambda ts: self.trainer.run(ts, num_iterations), self.mesh)

    @functools.cached_property
    def evaluate(self):
        from jaxcsdac.evaluate import (
            EVAL_SEED,
            RECOVERY_SEED,
            agent_policy,
            episode_rollouts,
            recovery_rollouts,
        )

        trainer, episodes = self.trainer, self.eval_episodes

        def one(ts, weights):
            """The standard test episodes' metrics {name: (E,)}, and under "recovery" the
            displaced episodes' of the UUB recovery test."""
            policy = agent_policy(trainer, ts, deterministic=True)
            per, _ = episode_rollouts(trainer.env, policy, jax.random.PRNGKey(EVAL_SEED),
                                      episodes, weights)
            per["recovery"] = recovery_rollouts(
                trainer.env, policy, jax.random.PRNGKey(RECOVERY_SEED), episodes, weights)
            return per

        return sharded(one, self.mesh)


def train_grid_batch(programs: GridPrograms, points: Sequence[GridPoint],
                     chunk: int | None = None):
    """Trains and evaluates ``points`` as one vmapped program (no files): returns
    (final stacked TrainState, metrics {name: (G, iterations)}, per-episode {name: (G, E)}).
    ``len(points)`` must be a multiple of the mesh size."""
    trainer = programs.trainer
    keys, weights = point_inputs(points, programs.mesh)
    ts = programs.init(keys, weights)
    total = trainer.num_iterations
    chunked = run_chunks(programs.run, ts, 0, total, chunk or total)
    parts = []
    for state, m, _, _ in chunked:
        ts = state
        parts.append(m)
    metrics = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=1), *parts)
    return ts, metrics, programs.evaluate(ts, weights)


# --- the run folder ---
def _point_row(point: GridPoint, index: int, per: dict, rows: list[dict],
               episode_length: int, diverged: str | None) -> dict:
    from jaxcsdac.evaluate import EVAL_METRICS, recovery_summary, summarize

    per = dict(per)
    recovery = per.pop("recovery", None)
    summary = summarize(per, episode_length)
    row = {"point": index, **dataclasses.asdict(point),
           "episodes": summary["episodes"],
           "failed_episodes": summary["episodes"] - summary["full_length_episodes"],
           "diverged": diverged,
           "final_return": rows[-1]["return"] if rows else None,
           "final_lambda": rows[-1]["lambda"] if rows else None,
           "last_violation_step": summary["last_violation_step"]}
    for k in EVAL_METRICS:
        v = summary["mean"][k]
        row[k] = v if math.isfinite(v) else None
    if recovery is not None:
        block = recovery_summary(recovery, episode_length, rows=False)
        block["mean"] = {k: (v if math.isfinite(v) else None)
                         for k, v in block["mean"].items()}
        row["recovery"] = block
    return row


def _divergence(rows: list[dict]) -> str | None:
    from jaxcsdac.train.run import TrainingDiverged, check_finite

    try:
        check_finite(rows)
    except TrainingDiverged as e:
        return str(e)
    return None


def read_point_rows(run_dir: str) -> list[dict]:
    path = os.path.join(run_dir, "grid_points.jsonl")
    if not os.path.exists(path):
        return []
    out = []
    with open(path) as f:
        for line in f:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break  # cut by a kill: that batch is trained again
    return out


def _append_rows(run_dir: str, rows: list[dict]) -> None:
    path = os.path.join(run_dir, "grid_points.jsonl")
    with open(path, "a") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
        f.flush()
        os.fsync(f.fileno())


def aggregate(point_rows: list[dict]) -> list[dict]:
    """grid.csv rows: per weight triple, mean and std over seeds of each metric."""
    groups: dict[tuple, list[dict]] = {}
    for r in point_rows:
        groups.setdefault((r["mu1"], r["mu2"], r["mu3"]), []).append(r)
    out = []
    for (mu1, mu2, mu3), rs in groups.items():
        row = {"mu1": mu1, "mu2": mu2, "mu3": mu3, "seeds": len(rs),
               "failed_episodes": sum(r["failed_episodes"] for r in rs),
               "diverged_seeds": sum(r["diverged"] is not None for r in rs)}
        for k in GRID_METRICS:
            vals = np.array([np.nan if r[k] is None else r[k] for r in rs], np.float64)
            row[f"{k}_mean"] = float(vals.mean())
            row[f"{k}_std"] = float(vals.std())
        out.append(row)
    return out


def pareto_rows(grid_rows: list[dict]) -> list[dict]:
    """The Pareto-optimal weight triples in (updates, radiated power), among those whose
    every seed trained without divergence and kept every test episode to full length."""
    ok = [r for r in grid_rows if r["failed_episodes"] == 0 and r["diverged_seeds"] == 0
          and math.isfinite(r["updates_mean"]) and math.isfinite(r["mean_power_w_mean"])]
    if not ok:
        return []
    costs = np.array([[r["updates_mean"], r["mean_power_w_mean"]] for r in ok])
    keep = pareto_mask(costs)
    front = [r for r, k in zip(ok, keep, strict=True) if k]
    return sorted(front, key=lambda r: (r["updates_mean"], r["mean_power_w_mean"]))


def write_csv(path: str, rows: list[dict]) -> None:
    with open(path + ".tmp", "w", newline="") as f:
        if rows:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    os.replace(path + ".tmp", path)


def write_outputs(run_dir: str, point_rows: list[dict]) -> dict:
    rows = aggregate(point_rows)
    front = pareto_rows(rows)
    write_csv(os.path.join(run_dir, "grid.csv"), rows)
    write_csv(os.path.join(run_dir, "pareto.csv"), front)
    from jaxcsdac import plots

    figs = os.path.join(run_dir, "figures")
    os.makedirs(figs, exist_ok=True)
    plots.pareto_front(rows, front, os.path.join(figs, "pareto_front.png"))
    return {"grid": rows, "pareto": front}


def _check_grid_resume(run_dir: str, grid: GridConfig, resume: bool) -> None:
    path = os.path.join(run_dir, "grid.yaml")
    if resume and os.path.exists(path):
        with open(path) as f:
            before = yaml.safe_load(f)
        now = grid.to_flat()
        for k in ("mu1", "mu2", "mu3", "seeds", "batch_size"):
            if before.get(k) != now.get(k):
                raise ConfigError(f"resume: grid.{k} differs from the grid being resumed "
                                  f"({before.get(k)!r} there, {now.get(k)!r} now)")
    elif not resume and (os.path.exists(path) or read_point_rows(run_dir)):
        raise ConfigError(f"run_dir: {run_dir!r} already holds a grid; pass resume=true to "
                          "continue it or choose another run_dir")
    with open(path + ".tmp", "w") as f:
        yaml.safe_dump(grid.to_flat(), f, sort_keys=True)
    os.replace(path + ".tmp", path)


def grid_run(cfg: TrainConfig, grid: GridConfig,
             progress_fn: Callable[[dict], None] | None = None,
             stop_after: int | None = None) -> dict | None:
    """Trains and evaluates the whole grid into ``cfg.run_dir``; returns
    {"run_dir", "points", "grid", "pareto", "wall_s"}.

    Batches of ``grid.batch_size`` points run one after another, each as one sharded
    program (the last batch padded by repeating its last point, so every batch has the same
    shapes and compiles once). Within a batch, chunks of ``log_every`` iterations report
    progress and checkpoint the stacked state; a resumed grid skips finished batches and
    restores the interrupted one. ``stop_after``: return None after that many chunks (as if
    killed), for tests of resume.
    """
    from jaxcsdac.train.run import prepare_run_dir, save_config

    t_start = time.perf_counter()
    points = grid_points(cfg, grid)
    mesh = grid_mesh(grid.devices)
    ndev = mesh.devices.size
    batch = grid.batch_size or len(points)
    batch = ndev * math.ceil(batch / ndev)
    run_dir = prepare_run_dir(cfg)
    _check_grid_resume(run_dir, grid, cfg.resume)
    trainer = make_train(cfg)
    save_config(cfg, run_dir)
    programs = GridPrograms(trainer, mesh, cfg.eval_episodes)
    done_rows = read_point_rows(run_dir) if cfg.resume else []
    done = {r["point"] for r in done_rows}
    budget = [math.inf if stop_after is None else stop_after]  # chunks left, shared
    from tqdm import tqdm

    per_point = cfg.num_iterations * cfg.steps_per_iteration
    bar = tqdm(total=len(points) * per_point, unit="step", unit_scale=True,
               dynamic_ncols=True, disable=not cfg.progress,
               initial=len(done) * per_point)
    try:
        for b0 in range(0, len(points), batch):
            idx = list(range(b0, min(b0 + batch, len(points))))
            if all(i in done for i in idx):
                continue
            padded = idx + [idx[-1]] * (batch - len(idx))
            rows = _run_batch(programs, cfg, [points[i] for i in padded], idx,
                              os.path.join(run_dir, "batches", f"{b0 // batch:04d}"),
                              bar, progress_fn, budget)
            if rows is None:
                return None
            _append_rows(run_dir, rows)
            done_rows += rows
    finally:
        bar.close()
    done_rows = sorted({r["point"]: r for r in done_rows}.values(), key=lambda r: r["point"])
    out = write_outputs(run_dir, done_rows)
    wall = time.perf_counter() - t_start
    with open(os.path.join(run_dir, "timing.json"), "w") as f:
        json.dump({"grid_run_wall_s": wall, "points": len(points), "batch_size": batch,
                   "devices": ndev, "backend": jax.default_backend(),
                   "resumed": bool(cfg.resume)}, f, indent=1)
    return {"run_dir": run_dir, "points": done_rows, **out, "wall_s": wall}


def _run_batch(programs: GridPrograms, cfg: TrainConfig, points: list[GridPoint],
               idx: list[int], batch_dir: str, bar, progress_fn,
               budget: list) -> list[dict] | None:
    trainer = programs.trainer
    keys, weights = point_inputs(points, programs.mesh)
    ts = programs.init(keys, weights)
    ckpt = Checkpoints(os.path.join(batch_dir, "checkpoints"), keep=cfg.keep_checkpoints)
    log = MetricsLog(batch_dir, tensorboard=False)  # rows of every slot, "slot" field
    step = 0
    if ckpt.steps():
        step, restored, _ = ckpt.restore_latest(ts)
        ts = jax.device_put(restored, NamedSharding(programs.mesh, PartitionSpec(GRID_AXIS)))
        bar.update(len(idx) * step * cfg.steps_per_iteration)
    log.truncate(step)  # rows past the restored state (or a killed first chunk's) go
    history: list[list[dict]] = [[] for _ in points]
    for r in read_metrics(batch_dir) if os.path.exists(log.path) else []:
        history[r["slot"]].append(r)
    done_iters = int(np.asarray(ts.iteration)[0])
    chunks = 0
    chunked = run_chunks(programs.run, ts, done_iters, cfg.num_iterations, cfg.log_every)
    for ts, metrics, n, dt in chunked:
        sps = len(points) * n * cfg.steps_per_iteration / dt
        new = []
        for slot in range(len(points)):
            rows = metrics_rows(jax.tree.map(lambda x, s=slot: x[s], metrics))
            for r in rows:
                r.update(slot=slot, point=idx[min(slot, len(idx) - 1)], grid_sps=sps)
            history[slot] += rows
            new += rows
        log.write(new)
        done_iters += n
        chunks += 1
        if chunks % cfg.checkpoint_every == 0 or done_iters == cfg.num_iterations:
            ckpt.save(done_iters, ts, {"iteration": done_iters})
        bar.update(len(idx) * n * cfg.steps_per_iteration)
        last = [h[-1] for h in history[: len(idx)]]
        bar.set_postfix_str(
            f"points {idx[0]}-{idx[-1]} ret {np.mean([r['return'] or 0 for r in last]):.1f} "
            f"upd/ep {np.mean([r['updates_per_episode'] or 0 for r in last]):.1f} "
            f"sps {sps:.0f}", refresh=False)
        if progress_fn is not None:
            progress_fn({"points": idx, "iteration": done_iters, "sps": sps, "rows": last})
        budget[0] -= 1
        if budget[0] <= 0 and done_iters < cfg.num_iterations:
            ckpt.close()
            return None
    ckpt.close()
    per = programs.evaluate(ts, weights)
    per = jax.tree.map(np.asarray, per)
    out = []
    for slot, i in enumerate(idx):
        per_i = jax.tree.map(lambda v, s=slot: v[s], per)
        out.append(_point_row(points[slot], i, per_i, history[slot],
                              trainer.env.episode_length, _divergence(history[slot])))
    return out


def default_host_devices(grid: GridConfig) -> int:
    """Host devices for a CPU grid when ``grid.devices=0``: one per core, but no more than a
    batch has points (measured: 2 host devices beat 1 on this 2-core CPU, 1.28x at 256 envs
    per point and 1.50x at 32; benchmarks/grid_speedup.py)."""
    n = max(len(grid.mu1), 1) * max(len(grid.mu2), 1) * max(len(grid.mu3), 1) * grid.seeds
    return max(1, min(os.cpu_count() or 1, grid.batch_size or n, n))


def request_host_devices(devices: int) -> None:
    """Asks XLA's CPU backend for ``devices`` host devices (``grid.devices=N`` on CPU);
    takes effect only before JAX first starts its backend, and is left alone if XLA_FLAGS
    already sets a count. A GPU or TPU run is unaffected."""
    flag = "--xla_force_host_platform_device_count"
    flags = os.environ.get("XLA_FLAGS", "")
    if devices > 1 and flag not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {flag}={devices}".strip()


def format_grid_table(grid_rows: list[dict], front: list[dict], run_dir: str = "") -> str:
    """The grid as a text table (mean over seeds), Pareto-optimal rows starred."""
    on_front = {(r["mu1"], r["mu2"], r["mu3"]) for r in front}
    head = (f"{'':1} {'mu1':>8} {'mu2':>8} {'mu3':>8} {'updates':>9} {'power_w':>10} "
            f"{'viol':>7} {'return':>8} {'failed':>6}")
    lines = [f"grid ({run_dir}): {len(grid_rows)} weight triples, * = Pareto-optimal", head]
    for r in grid_rows:
        star = "*" if (r["mu1"], r["mu2"], r["mu3"]) in on_front else ""
        lines.append(f"{star:1} {r['mu1']:>8.3g} {r['mu2']:>8.3g} {r['mu3']:>8.3g} "
                     f"{r['updates_mean']:>9.2f} {r['mean_power_w_mean']:>10.3e} "
                     f"{r['violations_mean']:>7.1f} {r['control_return_mean']:>8.1f} "
                     f"{r['failed_episodes']:>6d}")
    return "\n".join(lines)


__all__ = ["GridConfig", "GridPoint", "format_grid_table", "grid_points", "grid_run",
           "pareto_mask", "pareto_rows", "point_metrics", "request_host_devices",
           "split_grid_overrides", "train_grid_batch"]


def _batch_size(run_dir: str) -> int:
    """The points per batch a grid run folder was trained with (batch b holds points
    b * size ... (b + 1) * size - 1, point p in slot p % size)."""
    with open(os.path.join(run_dir, "timing.json")) as f:
        return json.load(f)["batch_size"]


def point_metrics(run_dir: str, point: int = 0) -> list[dict]:
    """The training metrics rows of one grid point (its batch's log, its slot)."""
    b, slot = divmod(point, _batch_size(run_dir))
    return [r for r in read_metrics(os.path.join(run_dir, "batches", f"{b:04d}"))
            if r["slot"] == slot]


def load_grid_point(run_dir: str, point: int):
    """The trainer and final TrainState of one grid point of a finished (or interrupted)
    grid run, for evaluation or figures: (trainer, state, iteration)."""
    from jaxcsdac.train.run import load_config

    cfg = load_config(run_dir)
    with open(os.path.join(run_dir, "grid.yaml")) as f:
        grid = GridConfig.from_flat(yaml.safe_load(f))
    points = grid_points(cfg, grid)
    if not 0 <= point < len(points):
        raise ConfigError(f"point: {point} is not in this grid of {len(points)} points")
    batch = _batch_size(run_dir)
    trainer = make_train(cfg)
    b, slot = divmod(point, batch)
    keys = jnp.stack([jax.random.PRNGKey(0)] * batch)
    w = Weights.create(*([jnp.zeros(batch)] * 3))
    abstract = jax.eval_shape(jax.vmap(trainer.init), keys, w)
    ckpt = Checkpoints(os.path.join(run_dir, "batches", f"{b:04d}", "checkpoints"))
    step, ts, _ = ckpt.restore_latest(abstract)
    ckpt.close()
    return trainer, jax.tree.map(lambda x: x[slot], ts), step
