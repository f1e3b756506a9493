"""The mu1..mu3 grid (Section IV's sweep): every (mu1, mu2, mu3, seed) point trained as one
vmapped ``Trainer.train``, the grid axis sharded over devices with ``shard_map``, in batches
of ``grid.batch_size`` points so that a sweep larger than memory still runs.

This module is the training half: the points, the sharded programs, and the training of one
batch into its run folder through the shared host loop. Evaluating the points, grid.csv and
the Pareto front are ``jaxcsdac.sweep``'s. On CPU, host devices come from
``--xla_force_host_platform_device_count`` (``grid.devices=N`` sets it before JAX starts; by
default one per core). The mesh may span several processes (``train.processes``): each
trains the slots its devices hold, and process 0 writes the folder.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import os
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxcsdac.config import ConfigError, check_positive_int, check_type, split_overrides
from jaxcsdac.envs import Weights
from jaxcsdac.train import processes
from jaxcsdac.train.checkpoint import Checkpoints
from jaxcsdac.train.config import TrainConfig
from jaxcsdac.train.host_loop import fixed_chunks, host_loop, run_chunks
from jaxcsdac.train.loop import Trainer, TrainState, make_train
from jaxcsdac.train.processes import Membership
from jaxcsdac.train.records import MetricsLog, metrics_rows, read_metrics
from jaxcsdac.train.run_folder import RunFolder

GRID_AXIS = "grid"
# The keys that place a process in its group: not part of grid.yaml, free to change on resume.
PROCESS_KEYS = ("processes", "process_id", "coordinator", "join_timeout_s")


@dataclasses.dataclass(frozen=True)
class GridConfig:
    """mu1/mu2/mu3: the values of each weight (empty: the train config's single value);
    seeds: training seeds per weight triple (``seed``, ``seed + 1``, ...); batch_size: grid
    points per vmapped program (0: all at once); devices: devices per process to shard over
    (0: all).

    Several processes (``jaxcsdac.train.processes``): processes=N > 1 alone starts N
    processes on this machine (``train.launch``); with process_id=I and coordinator=HOST:PORT
    this process is member I of a group of N started by hand or by a cluster's launcher;
    processes=0 takes N, I and the coordinator from a cluster launcher's environment (SLURM,
    Open MPI: JAX's own detection). join_timeout_s: how long the processes wait for each
    other at the start."""

    mu1: tuple[float, ...] = ()
    mu2: tuple[float, ...] = ()
    mu3: tuple[float, ...] = ()
    seeds: int = 1
    batch_size: int = 0
    devices: int = 0
    processes: int = 1
    process_id: int = -1
    coordinator: str = ""
    join_timeout_s: int = 300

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
        self._check_processes()

    def _check_processes(self) -> None:
        check_positive_int("grid.processes", self.processes, minimum=0)
        check_positive_int("grid.process_id", self.process_id, minimum=-1)
        check_type("grid.coordinator", self.coordinator, str)
        check_positive_int("grid.join_timeout_s", self.join_timeout_s)
        if self.coordinator:
            processes.parse_address(self.coordinator)
        n, pid = self.processes, self.process_id
        if n == 1 and (pid >= 0 or self.coordinator):
            raise ConfigError("grid.process_id and grid.coordinator: set only with "
                              "grid.processes > 1 (or 0: from a cluster launcher)")
        if n > 1 and pid >= n:
            raise ConfigError(f"grid.process_id: {pid} is not in 0..{n - 1}")
        if n > 1 and pid >= 0 and not self.coordinator:
            raise ConfigError(f"grid.coordinator: process {pid} of a group of {n} needs "
                              "the HOST:PORT of process 0")
        if n > 1 and self.coordinator and pid < 0:
            raise ConfigError(f"grid.process_id: needed with grid.coordinator (0..{n - 1})")

    @property
    def launches_locally(self) -> bool:
        """True for ``grid.processes=N`` alone: start N processes on this machine."""
        return self.processes > 1 and self.process_id < 0 and not self.coordinator

    @property
    def in_group(self) -> bool:
        """True when this process is one member of a group (not a launcher, not alone)."""
        return self.processes != 1 and not self.launches_locally

    def membership(self) -> Membership:
        """This member's place in its group (a cluster launcher's when processes=0)."""
        if self.processes == 0:
            return processes.cluster_membership(self.coordinator, self.process_id,
                                                self.join_timeout_s)
        return Membership(self.coordinator, self.processes, self.process_id)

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
        """The grid's definition (grid.yaml): every key but the process group's."""
        return {k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(self).items() if k not in PROCESS_KEYS}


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


# --- the vectorized program ---
def grid_mesh(devices: int = 0) -> Mesh:
    """The 1-D grid mesh: ``devices`` of each process's devices (0: all; the fewest any
    process has), process by process, so that slot order follows process order."""
    by_process: dict[int, list] = {}
    for d in jax.devices():
        by_process.setdefault(d.process_index, []).append(d)
    fewest = min(len(v) for v in by_process.values())
    n = fewest if devices == 0 else devices
    if n > fewest:
        per = " per process" if len(by_process) > 1 else ""
        raise ConfigError(f"grid.devices: {n} requested, {fewest} visible{per} "
                          f"({jax.default_backend()})")
    return Mesh(np.array([d for p in sorted(by_process) for d in by_process[p][:n]]),
                (GRID_AXIS,))


def sharded(fn: Callable, mesh: Mesh, shared_last: bool = False) -> Callable:
    """vmap(fn) over the leading (grid) axis of every argument and output, that axis split
    over the mesh's devices: each device runs its slice; nothing is communicated.
    ``shared_last``: the last argument is one value for every point (replicated, not
    vmapped)."""
    spec = PartitionSpec(GRID_AXIS)
    if not shared_last:
        return jax.jit(jax.shard_map(jax.vmap(fn), mesh=mesh, in_specs=spec,
                                     out_specs=spec, check_vma=False))
    body = jax.vmap(fn, in_axes=(0, None))
    return jax.jit(jax.shard_map(body, mesh=mesh, in_specs=(spec, PartitionSpec()),
                                 out_specs=spec, check_vma=False))


def point_inputs(points: Sequence[GridPoint], mesh: Mesh):
    """(keys (G, 2), Weights of (G,) leaves), placed on the mesh (each process its own
    devices' slots)."""
    sharding = NamedSharding(mesh, PartitionSpec(GRID_AXIS))
    keys = np.stack([np.asarray(jax.random.PRNGKey(p.seed)) for p in points])
    w = Weights.create([p.mu1 for p in points], [p.mu2 for p in points],
                       [p.mu3 for p in points])
    return jax.tree.map(lambda x: processes.global_array(np.asarray(x), sharding), (keys, w))


@dataclasses.dataclass(frozen=True, eq=False)
class GridPrograms:
    """The jitted pieces of a grid batch's training: init and a chunk of iterations."""

    trainer: Trainer
    mesh: Mesh

    @functools.cached_property
    def init(self):
        return sharded(self.trainer.init, self.mesh)

    @functools.lru_cache(maxsize=4)  # noqa: B019 - one compile per chunk length
    def chunk(self, length: int):
        """The compiled chunk of ``length`` iterations: (stacked state, active) -> (state,
        metrics {name: (G, length)}), ``active`` as in ``Trainer.run``."""
        return sharded(lambda ts, active: self.trainer.run(ts, length, active), self.mesh,
                       shared_last=True)

    def runner(self, length: int):
        """``run(n)`` for the host loop, n <= ``length``, every n one program: metrics
        gathered to this process as numpy {name: (G, n)}."""
        replicated = NamedSharding(self.mesh, PartitionSpec())
        return fixed_chunks(
            self.chunk(length), length, to_host=processes.gather, axis=1,
            active=lambda n: processes.global_array(np.int32(n), replicated))


def train_grid_batch(programs: GridPrograms, points: Sequence[GridPoint],
                     chunk: int | None = None):
    """Trains ``points`` as one vmapped program (no files): returns (final stacked
    TrainState, metrics {name: (G, iterations)}, the points' Weights of (G,) leaves).
    ``len(points)`` must be a multiple of the mesh size."""
    keys, weights = point_inputs(points, programs.mesh)
    ts = programs.init(keys, weights)
    total = programs.trainer.num_iterations
    parts = []
    length = min(chunk or total, total)
    for state, m, _, _ in run_chunks(programs.runner(length), ts, 0, total, length):
        ts = state
        parts.append(m)
    metrics = jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *parts)
    return ts, metrics, weights


# --- a batch in its run folder ---
def check_grid_resume(folder: RunFolder, grid: GridConfig, resume: bool) -> None:
    """The grid a resumed folder holds must be this one; a fresh grid needs a fresh folder.
    Writes grid.yaml."""
    if resume and os.path.exists(folder.grid_config):
        before = folder.read_yaml(folder.grid_config)
        now = grid.to_flat()
        for k in ("mu1", "mu2", "mu3", "seeds", "batch_size"):
            if before.get(k) != now.get(k):
                raise ConfigError(f"resume: grid.{k} differs from the grid being resumed "
                                  f"({before.get(k)!r} there, {now.get(k)!r} now)")
    elif not resume and (os.path.exists(folder.grid_config) or folder.read_point_rows()):
        raise ConfigError(f"run_dir: {folder.path!r} already holds a grid; pass resume=true "
                          "to continue it or choose another run_dir")
    folder.write_yaml(folder.grid_config, grid.to_flat())


def batch_layout(num_points: int, grid: GridConfig, devices: int) -> int:
    """Points per batch: ``grid.batch_size`` (0: all), rounded up to a multiple of the
    devices. Batch b holds points b * size ... (b + 1) * size - 1, point p in slot p % size;
    the last batch is padded by repeating its last point, so every batch has the same shapes
    and compiles once."""
    batch = grid.batch_size or num_points
    return devices * math.ceil(batch / devices)


def grid_batches(num_points: int, batch: int) -> list[tuple[int, list[int], list[int]]]:
    """The batches of ``batch_layout``: (batch number, its points, its slots' points) per
    batch, the last point repeated to fill the last batch's slots."""
    out = []
    for b0 in range(0, num_points, batch):
        idx = list(range(b0, min(b0 + batch, num_points)))
        out.append((b0 // batch, idx, idx + [idx[-1]] * (batch - len(idx))))
    return out


def trained_batch_size(run_dir: str) -> int | None:
    """The points per batch a grid folder's batches were trained with: timing.json's, else
    the slots in its first batch's metrics log (an interrupted grid); None for no batch."""
    folder = RunFolder(run_dir)
    if os.path.exists(folder.timing):
        return int(folder.read_json(folder.timing)["batch_size"])
    first = folder.batch(0)
    if not os.path.exists(os.path.join(first.path, "metrics.jsonl")):
        return None
    slots = {r["slot"] for r in read_metrics(first.path)}
    return max(slots) + 1 if slots else None


def resumed_batch_layout(run_dir: str, batch: int, devices: int) -> int:
    """The points per batch for resuming the grid in ``run_dir`` on ``devices`` devices: the
    layout its batches were trained with (their checkpoints hold that many slots), which
    may differ from ``batch`` when the device count did (the train CLI asks for one host
    device per core). A layout the devices cannot split is refused, before compiling."""
    old = trained_batch_size(run_dir)
    if old is None or old == batch:
        return batch
    if old % devices:
        raise ConfigError(f"resume: the grid in {run_dir!r} was trained in batches of {old} "
                          f"points, which {devices} devices cannot split; resume it with "
                          f"grid.devices set to a divisor of {old}")
    return old


def train_batch(programs: GridPrograms, cfg: TrainConfig, points: list[GridPoint],
                idx: list[int], folder: RunFolder,
                on_chunk: Callable[[int, float, list[dict]], None] | None = None):
    """Trains one (padded) batch into ``folder`` (metrics of every slot, checkpoints of the
    stacked state), resuming from its latest checkpoint. ``on_chunk(steps, sps, last_rows)``
    after each chunk. Returns (stacked final TrainState, Weights, per-slot metrics rows).

    Across processes every one calls this: each trains its slots, every chunk's metrics are
    gathered to all (so every process holds the same rows), orbax writes each process's
    shards of the checkpoints, and process 0 alone writes the metrics log."""
    keys, weights = point_inputs(points, programs.mesh)
    ts = programs.init(keys, weights)
    ckpt = Checkpoints(folder.checkpoints, keep=cfg.keep_checkpoints)
    writer = processes.is_writer()
    log = MetricsLog(folder.path, tensorboard=False)  # rows of every slot, "slot" field
    step = 0
    if ckpt.steps():
        step, restored, _ = ckpt.restore_latest(ts)
        ts = jax.device_put(restored, NamedSharding(programs.mesh, PartitionSpec(GRID_AXIS)))
        if on_chunk is not None:
            on_chunk(len(idx) * step * cfg.steps_per_iteration, math.nan, [])
    if writer:
        log.truncate(step)  # rows past the restored state (or a killed first chunk's) go
    processes.barrier(f"{folder.path}: log truncated")
    history: list[list[dict]] = [[] for _ in points]
    for r in read_metrics(folder.path) if os.path.exists(log.path) else []:
        history[r["slot"]].append(r)

    def record(metrics, n, dt):
        sps = len(points) * n * cfg.steps_per_iteration / dt
        new = []
        for slot in range(len(points)):
            rows = metrics_rows(jax.tree.map(lambda x, s=slot: x[s], metrics))
            for r in rows:
                r.update(slot=slot, point=idx[min(slot, len(idx) - 1)], grid_sps=sps)
            history[slot] += rows
            new += rows
        if writer:
            log.write(new)
        return sps

    done = int(processes.first_local(ts.iteration)[0])
    try:
        run = programs.runner(cfg.chunk_length)
        for state, sps, n in host_loop(run, ts, done, cfg.num_iterations,
                                       cfg.chunk_length, ckpt, cfg.checkpoint_every, record):
            ts = state
            if on_chunk is not None:
                on_chunk(len(idx) * n * cfg.steps_per_iteration, sps,
                         [h[-1] for h in history[: len(idx)]])
    finally:
        ckpt.close()
        log.close()
    return ts, weights, history


def default_host_devices(grid: GridConfig, local_processes: int = 1) -> int:
    """Host devices per process for a CPU grid when ``grid.devices=0``: one per core (the
    cores shared by the ``local_processes`` started on this machine), but no more than a
    process has points of a batch (measured: 2 host devices beat 1 on this 2-core CPU, 1.28x
    at 256 envs per point and 1.50x at 32; benchmarks/grid_speedup.py)."""
    n = max(len(grid.mu1), 1) * max(len(grid.mu2), 1) * max(len(grid.mu3), 1) * grid.seeds
    per_process = math.ceil(min(grid.batch_size or n, n) / max(grid.processes, 1))
    return max(1, min((os.cpu_count() or 1) // local_processes, per_process))


def request_host_devices(devices: int) -> None:
    """Asks XLA's CPU backend for ``devices`` host devices (``grid.devices=N`` on CPU);
    takes effect only before JAX first starts its backend, and is left alone if XLA_FLAGS
    already sets a count. A GPU or TPU run is unaffected."""
    flag = "--xla_force_host_platform_device_count"
    flags = os.environ.get("XLA_FLAGS", "")
    if devices > 1 and flag not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {flag}={devices}".strip()


def _batch_size(run_dir: str) -> int:
    """The points per batch a grid run folder was trained with."""
    batch = trained_batch_size(run_dir)
    if batch is None:
        raise ConfigError(f"run_dir: {run_dir!r} holds no trained grid batch")
    return batch


def point_metrics(run_dir: str, point: int = 0) -> list[dict]:
    """The training metrics rows of one grid point (its batch's log, its slot)."""
    b, slot = divmod(point, _batch_size(run_dir))
    return [r for r in read_metrics(RunFolder(run_dir).batch(b).path) if r["slot"] == slot]


def load_grid_batch(run_dir: str, batch_index: int, trainer: Trainer
                    ) -> tuple[TrainState, int]:
    """The stacked TrainState (leaves (B, ...)) of one batch of a grid run folder, from its
    latest checkpoint, restored into ``trainer``'s structure: (state, iteration)."""
    batch = _batch_size(run_dir)
    keys = jnp.stack([jax.random.PRNGKey(0)] * batch)
    w = Weights.create(*([jnp.zeros(batch)] * 3))
    abstract = jax.eval_shape(jax.vmap(trainer.init), keys, w)
    ckpt = Checkpoints(RunFolder(run_dir).batch(batch_index).checkpoints)
    try:
        step, ts, _ = ckpt.restore_latest(abstract)
    finally:
        ckpt.close()
    return ts, step


def load_grid_point(run_dir: str, point: int) -> tuple[Trainer, TrainState, int]:
    """The trainer and final TrainState of one grid point of a finished (or interrupted)
    grid run, for evaluation or figures: (trainer, state, iteration)."""
    folder = RunFolder(run_dir)
    cfg = folder.load_config()
    grid = GridConfig.from_flat(folder.read_yaml(folder.grid_config))
    points = grid_points(cfg, grid)
    if not 0 <= point < len(points):
        raise ConfigError(f"point: {point} is not in this grid of {len(points)} points")
    trainer = make_train(cfg)
    b, slot = divmod(point, _batch_size(run_dir))
    ts, step = load_grid_batch(run_dir, b, trainer)
    return trainer, jax.tree.map(lambda x: x[slot], ts), step


__all__ = ["GridConfig", "GridPoint", "GridPrograms", "batch_layout", "check_grid_resume",
           "resumed_batch_layout", "trained_batch_size",
           "default_host_devices", "grid_mesh", "grid_points", "load_grid_batch", "load_grid_point",
           "point_inputs", "point_metrics", "request_host_devices", "sharded",
           "split_grid_overrides", "train_batch", "train_grid_batch"]
