"""Run management around the pure trainer: the config a run resolves to, chunked jitted
execution with progress, checkpoints and resume (``host_loop``), and loading a run back.
The evaluation of a trained state is the caller's (``jaxcsdac.evaluate.evaluate_run``).
"""

from __future__ import annotations

import importlib.resources
import os
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import yaml
from tqdm import tqdm

from jaxcsdac.config import ConfigError
from jaxcsdac.train.checkpoint import Checkpoints
from jaxcsdac.train.config import TrainConfig
from jaxcsdac.train.host_loop import check_finite, fixed_chunks, host_loop
from jaxcsdac.train.loop import Trainer, TrainState, make_train
from jaxcsdac.train.records import MetricsLog, host_cpu, metrics_rows
from jaxcsdac.train.run_folder import RunFolder, prepare_run_folder


def env_defaults(env: str) -> dict:
    """The per-env training defaults shipped in ``jaxcsdac/train/conf/ENV.yaml``."""
    res = importlib.resources.files("jaxcsdac.train") / "conf" / f"{env}.yaml"
    if not res.is_file():
        return {"env": env}
    return yaml.safe_load(res.read_text()) or {}


def resolve_config(overrides: dict) -> TrainConfig:
    """Env defaults, then the user's overrides; validated (ConfigError on any bad key)."""
    env = overrides.get("env", TrainConfig.env)
    if not isinstance(env, str):
        raise ConfigError(f"env: expected a name, got {env!r}")
    return TrainConfig.from_flat({**env_defaults(env), **overrides})


class Progress:
    """A tqdm bar over env steps with the headline metrics."""

    def __init__(self, cfg: TrainConfig, start: int):
        total = cfg.num_iterations * cfg.steps_per_iteration
        self.bar = tqdm(total=total, initial=start * cfg.steps_per_iteration,
                        unit="step", unit_scale=True, dynamic_ncols=True,
                        disable=not cfg.progress)

    def update(self, rows: list[dict], steps: int) -> None:
        r = rows[-1]
        self.bar.set_postfix_str(
            f"ret {r['return']:.1f} upd/ep {r['updates_per_episode']:.1f} "
            f"P {r['power_w']:.2e}W viol {r['violations']:.1f} lam {r['lambda']:.2f} "
            f"sps {r['sps']:.0f}", refresh=False)
        self.bar.update(steps)

    def close(self) -> None:
        self.bar.close()


def placed_as_fresh(ts: TrainState) -> TrainState:
    """A restored state on the default device, uncommitted as a fresh ``init``'s output is:
    orbax restores committed arrays, and a committed state lowers another chunk program
    (with explicit shardings), which a resumed run then compiled a second time."""
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), ts)


def train_run(cfg: TrainConfig,
              progress_fn: Callable[[list[dict]], None] | None = None) -> dict:
    """Trains ``cfg`` into its run folder; returns {"run_dir", "trainer", "state"}.
    ``progress_fn(rows)`` is called after each chunk, once it is logged and checkpointed
    (an exception raised there stops the run as a kill would)."""
    t_start = time.perf_counter()
    folder = prepare_run_folder(cfg)
    trainer = make_train(cfg)
    folder.save_config(cfg)
    ckpt = Checkpoints(folder.checkpoints, keep=cfg.keep_checkpoints)
    log = MetricsLog(folder.path)
    ts = jax.jit(trainer.init)(jax.random.PRNGKey(cfg.seed))
    if cfg.resume:
        step, restored, _ = ckpt.restore_latest(ts)
        ts = placed_as_fresh(restored)
        log.truncate(step)
    elif os.path.exists(log.path):
        os.remove(log.path)
    length = cfg.chunk_length
    run_chunk = jax.jit(trainer.run, static_argnums=1)
    run = fixed_chunks(lambda s, active: run_chunk(s, length, active), length)
    done = int(ts.iteration)
    progress = Progress(cfg, done)

    def record(metrics, n, dt):
        rows = metrics_rows(metrics)
        for row in rows:
            row["sps"] = n * cfg.steps_per_iteration / dt
        check_finite(rows)
        log.write(rows, {"wall_s": round(dt, 4)})
        return rows

    try:
        for state, rows, n in host_loop(run, ts, done, cfg.num_iterations, length,
                                        ckpt, cfg.checkpoint_every, record):
            ts = state
            progress.update(rows, n * cfg.steps_per_iteration)
            if progress_fn is not None:
                progress_fn(rows)
    finally:
        progress.close()
        log.close()
        ckpt.close()
    folder.write_json(folder.timing, {
        "train_run_wall_s": time.perf_counter() - t_start, "resumed": bool(cfg.resume),
        "backend": jax.default_backend(), "devices": jax.device_count(), "cpu": host_cpu()})
    return {"run_dir": folder.path, "trainer": trainer, "state": ts}


def load_config(run_dir: str) -> TrainConfig:
    """The validated TrainConfig a run folder was trained with."""
    return RunFolder(run_dir).load_config()


def load_run(run_dir: str) -> tuple[Trainer, TrainState, int]:
    """The trainer and latest good checkpoint of a run folder (for evaluation)."""
    trainer = make_train(load_config(run_dir))
    ckpt = Checkpoints(RunFolder(run_dir).checkpoints)
    abstract = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    step, ts, _ = ckpt.restore_latest(abstract)
    ckpt.close()
    return trainer, ts, step


__all__ = ["env_defaults", "load_config", "load_run", "resolve_config", "train_run"]
