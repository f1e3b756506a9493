"""Run management around the pure trainer: the run folder, chunked jitted execution with
progress, checkpoints and resume, the NaN guard, and the final evaluation.

The run is split into chunks of ``log_every`` iterations only to report, checkpoint and
evaluate; each chunk is one scan of the same iteration, so chunking does not change the
numbers (tests/train/test_run.py checks it).
"""

from __future__ import annotations

import datetime
import importlib.resources
import json
import math
import os
import time
from collections.abc import Callable

import jax
import yaml

from jaxcsdac.config import ConfigError
from jaxcsdac.train.checkpoint import Checkpoints
from jaxcsdac.train.config import TrainConfig
from jaxcsdac.train.loop import Trainer, TrainState, make_train, run_chunks
from jaxcsdac.train.records import MetricsLog, metrics_rows, read_metrics

# Keys that steer a run but do not change its numbers (free to differ on resume).
RUN_KEYS = ("run_dir", "resume", "progress", "eval_episodes", "checkpoint_every",
            "keep_checkpoints", "inject_nan_at")
# Quantities whose non-finite value stops a run.
GUARDED = ("loss_pi_h0", "loss_pi_l0", "loss_v0", "loss_gamma_c", "loss_pi_h1",
           "loss_pi_l1", "loss_v1", "delta", "lambda", "return", "power_w")


class TrainingDiverged(ConfigError):
    """A loss, multiplier or return became NaN or infinite."""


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


def default_run_dir(cfg: TrainConfig) -> str:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return os.path.join("runs", f"{cfg.env}-{stamp}")


def prepare_run_dir(cfg: TrainConfig) -> str:
    """Creates or checks the run folder before anything compiles."""
    run_dir = cfg.run_dir or default_run_dir(cfg)
    try:
        os.makedirs(run_dir, exist_ok=True)
        probe = os.path.join(run_dir, ".write-test")
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as e:
        raise ConfigError(f"run_dir: cannot write to {run_dir!r} ({e.strerror})") from None
    saved = os.path.join(run_dir, "config.yaml")
    has_ckpt = os.path.isdir(os.path.join(run_dir, "checkpoints")) and any(
        n.isdigit() for n in os.listdir(os.path.join(run_dir, "checkpoints")))
    if cfg.resume:
        if not os.path.exists(saved):
            raise ConfigError(f"resume: {run_dir!r} holds no config.yaml to resume from")
        with open(saved) as f:
            before = yaml.safe_load(f)
        now = cfg.to_flat()
        diff = sorted(k for k in set(before) | set(now)
                      if k not in RUN_KEYS and before.get(k) != now.get(k))
        if diff:
            k = diff[0]
            raise ConfigError(f"resume: {k} differs from the run being resumed "
                              f"({before.get(k)!r} there, {now.get(k)!r} now)")
    elif has_ckpt:
        raise ConfigError(f"run_dir: {run_dir!r} already holds a run; pass resume=true to "
                          "continue it or choose another run_dir")
    return run_dir


def save_config(cfg: TrainConfig, run_dir: str) -> None:
    flat = cfg.to_flat()
    flat["run_dir"] = run_dir
    tmp = os.path.join(run_dir, "config.yaml.tmp")
    with open(tmp, "w") as f:
        yaml.safe_dump(flat, f, sort_keys=True)
    os.replace(tmp, os.path.join(run_dir, "config.yaml"))


def check_finite(rows: list[dict]) -> None:
    for row in rows:
        if row.get("state_finite", 1.0) != 1.0:
            raise TrainingDiverged(
                f"training diverged: the physics state is not finite at iteration "
                f"{row['iteration']}; the last good checkpoint is kept")
        for k in GUARDED:
            v = row.get(k, 0.0)
            if v is None or (isinstance(v, float) and not math.isfinite(v)):
                raise TrainingDiverged(
                    f"training diverged: {k} is not finite at iteration {row['iteration']}; "
                    "the last good checkpoint is kept")


class Progress:
    """A tqdm bar over env steps with the headline metrics."""

    def __init__(self, cfg: TrainConfig, start: int):
        from tqdm import tqdm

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


def train_run(cfg: TrainConfig, progress_fn: Callable[[list[dict]], None] | None = None,
              stop_after: int | None = None) -> dict:
    """Trains ``cfg`` into its run folder; returns {"run_dir", "state", "eval"}.

    ``stop_after``: stop (as if killed) after that many chunks, for tests of resume.
    """
    t_start = time.perf_counter()
    run_dir = prepare_run_dir(cfg)
    trainer = make_train(cfg)
    save_config(cfg, run_dir)
    ckpt = Checkpoints(os.path.join(run_dir, "checkpoints"), keep=cfg.keep_checkpoints)
    log = MetricsLog(run_dir)
    init = jax.jit(trainer.init)
    run_chunk = jax.jit(trainer.run, static_argnums=1)
    ts = init(jax.random.PRNGKey(cfg.seed))
    if cfg.resume:
        step, ts, _ = ckpt.restore_latest(ts)
        log.truncate(step)
    elif os.path.exists(log.path):
        os.remove(log.path)
    done_iters = int(ts.iteration)
    progress = Progress(cfg, done_iters)
    chunks = 0
    try:
        chunked = run_chunks(lambda n: lambda s: run_chunk(s, n), ts, done_iters,
                             cfg.num_iterations, cfg.log_every)
        for ts, metrics, n, dt in chunked:
            rows = metrics_rows(metrics)
            sps = n * cfg.steps_per_iteration / dt
            for row in rows:
                row["sps"] = sps
            check_finite(rows)
            log.write(rows, {"wall_s": round(dt, 4)})
            done_iters += n
            chunks += 1
            if chunks % cfg.checkpoint_every == 0 or done_iters == cfg.num_iterations:
                ckpt.save(done_iters, ts, {"iteration": done_iters})
            progress.update(rows, n * cfg.steps_per_iteration)
            if progress_fn is not None:
                progress_fn(rows)
            if stop_after is not None and chunks >= stop_after:
                return {"run_dir": run_dir, "state": ts, "eval": None}
    finally:
        progress.close()
        log.close()
    from jaxcsdac.evaluate import evaluate_run

    summary = evaluate_run(trainer, ts, run_dir, cfg.eval_episodes,
                           metrics_rows=read_metrics(run_dir))
    ckpt.close()
    with open(os.path.join(run_dir, "timing.json"), "w") as f:
        json.dump({"train_run_wall_s": time.perf_counter() - t_start,
                   "resumed": bool(cfg.resume), "backend": jax.default_backend(),
                   "devices": jax.device_count()}, f, indent=1)
    return {"run_dir": run_dir, "state": ts, "eval": summary}


def load_config(run_dir: str) -> TrainConfig:
    """The validated TrainConfig a run folder was trained with."""
    saved = os.path.join(run_dir, "config.yaml")
    if not os.path.exists(saved):
        raise ConfigError(f"run_dir: {run_dir!r} holds no config.yaml (not a run folder)")
    try:
        with open(saved) as f:
            flat = yaml.safe_load(f)
    except yaml.YAMLError as e:
        raise ConfigError(f"run_dir: {saved} is not valid YAML ({e.__class__.__name__})") from None
    if not isinstance(flat, dict):
        raise ConfigError(f"run_dir: {saved} does not hold a config mapping")
    return TrainConfig.from_flat({k: v for k, v in flat.items() if k != "resume"})


def load_run(run_dir: str) -> tuple[Trainer, TrainState, int]:
    """The trainer and latest good checkpoint of a run folder (for evaluation)."""
    trainer = make_train(load_config(run_dir))
    ckpt = Checkpoints(os.path.join(run_dir, "checkpoints"))
    abstract = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    step, ts, _ = ckpt.restore_latest(abstract)
    ckpt.close()
    return trainer, ts, step


__all__ = ["load_config", "load_run", "prepare_run_dir", "resolve_config", "train_run"]
