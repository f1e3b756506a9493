"""Unconstrained RL baseline (the paper's Section IV): Brax's SAC on this project's ICPS env,
through its Brax interface (``jaxcsdac.envs.brax_adapter.BraxICPSEnv``).

SAC learns one policy over the adapter's flat action in [-1, 1]^D (beta, u, the sub-carrier
logits and the power levels, decoded by ``BraxICPSEnv.decode``) from the summed reward
R^0 + first_module_weight * R^1. It has no Lyapunov critic and no constraint: the
speed constraint C of Ant (or the cart position constraint of cart-pole) is only measured.

Training is ``brax.training.agents.sac.train.train`` as it is, with Brax's own wrappers
(``VmapWrapper``, ``EpisodeWrapper`` at ``episode_length``, ``AutoResetWrapper``); the
adapter turns the ICPS env's auto-reset off and reports only terminations as ``done``, so
Brax alone ends and resets episodes (once) and marks time limits as truncations. Brax's
``AutoResetWrapper`` restarts each of the ``num_envs`` envs from its own first state: the
training episodes of one env share their initial plant state and channel draw.

Testing is this project's protocol: ``evaluate_sac`` runs ``jaxcsdac.evaluate.run_episodes``
with ``sac_policy`` (ICPS state -> the adapter's observation -> SAC's deterministic action ->
the adapter's decode -> ``ICPSAction``) and ``summarize``s it into the eval.json structure,
the same metrics and test episodes as CSDAC's.

CLI: ``python -m jaxcsdac.baselines.sac env=ant num_timesteps=200000 run_dir=runs/ant-sac``
(``SACConfig`` keys plus ``env``, ``run_dir``, ``eval_episodes``, ``eval_seed``, the env's
config keys and the trainer's reward weights ``mu1``..``mu3``, with the trainer's defaults).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxcsdac.cli import parse_overrides, run_cli
from jaxcsdac.config import ConfigError, check_fields, check_positive_int, field_names, param
from jaxcsdac.envs import ICPSAction, ICPSEnv, Weights, make_env
from jaxcsdac.envs.brax_adapter import BraxICPSEnv, decode_action
from jaxcsdac.envs.icps import ICPSState
from jaxcsdac.envs.mjx_import import quiet_mjx_import
from jaxcsdac.evaluate import format_table, run_episodes, summarize
from jaxcsdac.train.run import resolve_config
from jaxcsdac.train.run_folder import RunFolder

with quiet_mjx_import():  # brax imports mujoco.mjx
    from brax.io import model as brax_model
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as sac_train


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Brax SAC's hyperparameters (names as ``sac.train``'s arguments).

    The defaults are sized for Ant on a 2-core CPU, not for a converged Ant: the default
    command (200k env steps, then 30 test episodes) took 12 min there with compilation,
    under load from other jobs, training at 428 env steps/s. Gradient steps (batch 256,
    (256, 256) networks) are the cost; MJX's Ant step is latency-bound, so more parallel
    envs per step are nearly free (a probe with 32 envs and 8 updates per step trained at
    160 env steps/s). Hence num_timesteps 200k env steps;
    num_envs 64 with grad_updates_per_step 4, one gradient step per 16 env steps (Brax's
    Ant recipe: 2048 envs, 64 updates per step, one per 32); batch_size 256;
    learning_rate 3e-4 and discounting 0.97 (Brax's Ant values); reward_scaling 1 (the
    summed reward is O(10) per step, the first module's QoS reward dominating);
    min_replay_size 8192 random-policy steps before the first update; max_replay_size
    None: num_timesteps (capped at 2^20); Brax's (256, 256) networks; observations
    normalized; num_evals 1 Brax-side evaluation at the end on num_eval_envs 8 envs (a
    300-step Ant evaluation costs 30-45 s here whatever its width; it is progress
    only: the reported test is ``evaluate_sac``); episode_length None: the ICPS env's (300);
    periodic False: SAC also chooses beta (the paper's comparison); True: beta = 1 at every
    step (the time-triggered SAC, a diagnosis of the trigger's passive trap).
    """

    num_timesteps: int = param(200_000, ge=1)
    num_envs: int = param(64, ge=1, relation=("<=", "num_timesteps"))
    batch_size: int = param(256, ge=1)
    grad_updates_per_step: int = param(4, ge=1)
    learning_rate: float = param(3e-4, gt=0.0)
    discounting: float = param(0.97, gt=0.0, le=1.0)
    reward_scaling: float = param(1.0, gt=0.0)
    tau: float = param(0.005, gt=0.0, le=1.0)
    min_replay_size: int = param(8192, ge=0, relation=("<", "num_timesteps"))
    max_replay_size: int | None = param(None, ge=1,
                                        relation=(">=", "batch_size * grad_updates_per_step"))
    normalize_observations: bool = True
    hidden_layer_sizes: tuple[int, ...] = param((256, 256), ge=1)
    episode_length: int | None = param(None, ge=1)
    num_evals: int = param(1, ge=1)
    num_eval_envs: int = param(8, ge=1)
    deterministic_eval: bool = True
    first_module_weight: float = param(1.0, ge=0.0)
    periodic: bool = False
    seed: int = param(0, ge=0)

    def __post_init__(self):
        if isinstance(self.hidden_layer_sizes, list):  # a CLI list
            object.__setattr__(self, "hidden_layer_sizes", tuple(self.hidden_layer_sizes))
        check_fields(self)

    @property
    def replay_size(self) -> int:
        if self.max_replay_size is not None:
            return self.max_replay_size
        return max(min(self.num_timesteps, 1 << 20), self.batch_size * self.grad_updates_per_step)


def _icps_env(env: str | ICPSEnv | BraxICPSEnv) -> ICPSEnv:
    if isinstance(env, BraxICPSEnv):
        return env.icps
    if isinstance(env, str):
        return make_env(env)
    if isinstance(env, ICPSEnv):
        return env
    raise ConfigError(f"env: expected an env name, an ICPSEnv or a BraxICPSEnv, got "
                      f"{type(env).__name__}")


def make_brax_env(env: str | ICPSEnv | BraxICPSEnv, weights: Weights,
                  cfg: SACConfig | None = None) -> BraxICPSEnv:
    """The adapter SAC trains on (auto-reset off, reward R^0 + w R^1 under ``weights``)."""
    cfg = SACConfig() if cfg is None else cfg
    return BraxICPSEnv(_icps_env(env), weights, first_module_weight=cfg.first_module_weight,
                       periodic=cfg.periodic)


def train_sac(env: str | ICPSEnv | BraxICPSEnv, weights: Weights, cfg: SACConfig | None = None,
              progress_fn: Callable[[int, dict], None] | None = None):
    """Trains Brax's SAC on the ICPS env ``env`` (a name for ``make_env``, or an env) under
    the reward weights ``weights`` (the trainer's, ``TrainConfig.weights``).

    Returns Brax's (make_policy, params, metrics): ``make_policy(params, deterministic)``
    -> policy(obs (D_obs,), key) -> (action (D_act,), extras); params = (normalizer
    params, policy params); metrics: the last Brax evaluation, with ``training/sps``
    (env steps per second of the last training epoch) and ``training/walltime``, plus
    ``sac/wall_s`` (the whole call, compilation included) and ``sac/env_steps_per_s``
    (num_timesteps / sac/wall_s)."""
    cfg = SACConfig() if cfg is None else cfg
    benv = make_brax_env(env, weights, cfg)
    episode_length = cfg.episode_length or benv.icps.episode_length
    network_factory = functools.partial(sac_networks.make_sac_networks,
                                        hidden_layer_sizes=cfg.hidden_layer_sizes)
    t0 = time.time()
    make_policy, params, metrics = sac_train.train(
        environment=benv,
        num_timesteps=cfg.num_timesteps,
        episode_length=episode_length,
        num_envs=cfg.num_envs,
        num_eval_envs=cfg.num_eval_envs,
        learning_rate=cfg.learning_rate,
        discounting=cfg.discounting,
        seed=cfg.seed,
        batch_size=cfg.batch_size,
        num_evals=cfg.num_evals,
        normalize_observations=cfg.normalize_observations,
        reward_scaling=cfg.reward_scaling,
        tau=cfg.tau,
        min_replay_size=cfg.min_replay_size,
        max_replay_size=cfg.replay_size,
        grad_updates_per_step=cfg.grad_updates_per_step,
        deterministic_eval=cfg.deterministic_eval,
        network_factory=network_factory,
        progress_fn=progress_fn or (lambda *args: None),
        max_devices_per_host=1,
    )
    wall = time.time() - t0
    metrics = {k: float(np.asarray(v)) for k, v in metrics.items()}
    metrics["sac/wall_s"] = wall
    metrics["sac/env_steps_per_s"] = cfg.num_timesteps / wall
    return make_policy, params, metrics


def sac_policy(env: ICPSEnv | BraxICPSEnv, make_policy: Callable, params: Any,
               deterministic: bool = True, periodic: bool = False
               ) -> Callable[[ICPSState, jax.Array], ICPSAction]:
    """A trained SAC policy as a ``jaxcsdac.evaluate.Policy`` over one ICPS state;
    ``periodic``: the ``SACConfig.periodic`` it was trained with (beta = 1 at every step)."""
    if isinstance(env, BraxICPSEnv) and env.periodic != periodic:
        raise ConfigError(f"periodic={periodic}, but the SAC env was built with "
                          f"periodic={env.periodic}")
    icps = _icps_env(env)
    inference = make_policy(params, deterministic=deterministic)

    def policy(state: ICPSState, key: jax.Array) -> ICPSAction:
        obs = jnp.concatenate([state.obs.base, state.obs.first])
        action, _ = inference(obs, key)
        return decode_action(icps, action, periodic)

    return policy


def evaluate_sac(env: ICPSEnv | BraxICPSEnv, make_policy: Callable, params: Any,
                 weights: Weights, episodes: int = 50, seed: int = 12345,
                 deterministic: bool = True, run_dir: str | None = None,
                 periodic: bool = False) -> dict:
    """The test protocol of CSDAC (``evaluate.run_episodes``, ``episodes`` episodes of the
    env's episode length) with the SAC policy (``periodic``: as ``sac_policy``); returns
    ``evaluate.summarize``'s eval.json structure (plus ``deterministic``), written to
    ``run_dir/eval.json`` when given."""

    check_positive_int("episodes", episodes)
    icps = _icps_env(env)
    policy = sac_policy(env, make_policy, params, deterministic, periodic)
    per, _ = run_episodes(icps, policy, jax.random.PRNGKey(seed), episodes, weights)
    summary = summarize(per, icps.episode_length)
    summary["deterministic"] = deterministic
    if run_dir is not None:
        os.makedirs(run_dir, exist_ok=True)
        folder = RunFolder(run_dir)
        folder.write_json(folder.eval, summary)
    return summary


_CLI_KEYS = {"env", "run_dir", "eval_episodes", "eval_seed"}


def run_record(cfg: SACConfig, env: str, env_overrides: dict, weights: Weights,
               eval_episodes: int, eval_seed: int, metrics: dict) -> dict:
    """What a SAC run folder's train_metrics.json holds: everything the command set (SAC's
    config, the env and its overrides, the reward weights, the test's episodes and seed),
    so that the folder alone says what was run, and Brax's final metrics."""
    return {"config": dataclasses.asdict(cfg), "env": env, "env_overrides": dict(env_overrides),
            "weights": {k: float(getattr(weights, k)) for k in ("mu1", "mu2", "mu3")},
            "eval_episodes": eval_episodes, "eval_seed": eval_seed, "metrics": metrics}


def main(argv: list[str]) -> int:
    args = parse_overrides(argv)
    name = str(args.pop("env", "cartpole"))
    run_dir = args.pop("run_dir", None)
    episodes = args.pop("eval_episodes", 50)
    check_positive_int("eval_episodes", episodes)
    eval_seed = args.pop("eval_seed", 12345)
    check_positive_int("eval_seed", eval_seed, minimum=0)
    # mu1..mu3 are the trainer's keys, with its per-env defaults: SAC optimizes CSDAC's rewards
    weights = resolve_config({"env": name, **{k: args.pop(k) for k in ("mu1", "mu2", "mu3")
                                              if k in args}}).weights
    sac_keys = field_names(SACConfig)
    cfg = SACConfig(**{k: v for k, v in args.items() if k in sac_keys})
    env_overrides = {k: v for k, v in args.items() if k not in sac_keys}
    env = make_env(name, **env_overrides)

    def progress(step: int, m: dict) -> None:
        ret = m.get("eval/episode_reward", math.nan)
        sps = m.get("training/sps", math.nan)
        print(f"step {step}: eval return {float(ret):.1f}, training sps {float(sps):.0f}",
              flush=True)

    make_policy, params, metrics = train_sac(env, weights, cfg, progress)
    summary = evaluate_sac(env, make_policy, params, weights, episodes, seed=eval_seed,
                           run_dir=run_dir, periodic=cfg.periodic)
    if run_dir is not None:
        with open(os.path.join(run_dir, "train_metrics.json"), "w") as f:
            json.dump(run_record(cfg, name, env_overrides, weights, episodes, eval_seed,
                                 metrics), f, indent=1)
        brax_model.save_params(os.path.join(run_dir, "sac_params"), params)
    print(f"SAC: {cfg.num_timesteps} env steps in {metrics['sac/wall_s']:.0f} s "
          f"({metrics['sac/env_steps_per_s']:.0f} steps/s overall, "
          f"{metrics.get('training/sps', math.nan):.0f} in the last epoch)")
    print(format_table(summary, f"{name} SAC: {episodes} test episodes"))
    return 0


def entry() -> None:
    raise SystemExit(run_cli(main))


if __name__ == "__main__":
    entry()
