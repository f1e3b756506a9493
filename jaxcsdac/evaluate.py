"""Test episodes (SPEC §9): N episodes of ``episode_length`` steps, per-episode metrics,
their mean and std, and the figures. Any policy over the env state can be evaluated the
same way (the trained CSDAC agent, or a baseline).

CLI: ``python -m jaxcsdac.evaluate run_dir=DIR [episodes=50] [deterministic=true]``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxcsdac.config import ConfigError, check_positive_int, check_type
from jaxcsdac.envs import ICPSAction, ICPSEnv, Weights
from jaxcsdac.envs.icps import ICPSState
from jaxcsdac.train.loop import (
    EPISODE_FIELDS,
    Trainer,
    TrainState,
    episode_increments,
    episode_summary,
)

Policy = Callable[[ICPSState, jax.Array], ICPSAction]
EVAL_METRICS = ("episode_length", "updates", "delivered_updates", "violations",
                "mean_power_w", "mean_bs_power_w", "control_return", "network_return",
                "qos_ratio")
EVAL_SEED = 12345  # the test episodes' key, the same for every run and grid point


def agent_policy(trainer: Trainer, ts: TrainState, deterministic: bool = True) -> Policy:
    """The trained cascade as a policy over one env state."""

    def policy(state: ICPSState, key: jax.Array) -> ICPSAction:
        o0 = ts.obs0_stats.normalize(state.obs.base, trainer.cfg.normalize_obs)
        o1 = ts.obs1_stats.normalize(state.obs.first, trainer.cfg.normalize_obs)
        dec = trainer.agent.act(ts.params, o0, o1, key, deterministic=deterministic)
        return trainer.to_env_action(dec)

    return policy


def run_episodes(env: ICPSEnv, policy: Policy, key: jax.Array, episodes: int,
                 weights: Weights | None = None):
    """Runs ``episodes`` episodes in parallel, each until it ends or reaches the episode
    length. Returns (per-episode metrics {name: (E,)}, per-step trace {name: (E, T, ...)})."""
    return jax.jit(lambda k: episode_rollouts(env, policy, k, episodes, weights))(key)


def episode_rollouts(env: ICPSEnv, policy: Policy, key: jax.Array, episodes: int,
                     weights: Weights | None = None):
    """The pure (traceable, vmappable) body of ``run_episodes``."""
    steps = env.episode_length

    def one(k):
        k_reset, k_run = jax.random.split(k)
        state = env.reset(k_reset, weights)

        def body(carry, kk):
            state, alive, sums = carry
            nxt = env.step(state, policy(state, kk))
            inc = episode_increments(nxt)
            sums = jax.tree.map(lambda s, v: s + alive * v, sums, inc)
            info = nxt.info
            trace = {"alive": alive, "plant_obs": nxt.info.final_base_obs[: env.plant.obs_size],
                     "u_applied": info.u_applied, "beta": info.beta,
                     "delivered": info.delivered, "tx_power": info.tx_power,
                     "total_power": info.total_power, "constraint": info.constraint,
                     "qos": info.qos}
            alive = alive * (1.0 - nxt.done)
            return (nxt, alive, sums), trace

        sums = {f: jnp.float32(0.0) for f in EPISODE_FIELDS}
        (_, _, sums), trace = jax.lax.scan(body, (state, jnp.float32(1.0), sums),
                                           jax.random.split(k_run, steps))
        # the last step (0-based) with C > 0, -1 if none: transient or persistent violations;
        # from the trace, so that the scanned episode is the same program as without it
        hit = (trace["constraint"] > 0) & (trace["alive"] > 0)
        last = jnp.max(jnp.where(hit, jnp.arange(steps, dtype=jnp.int32), -1))
        return {**episode_summary(sums), "last_violation_step": last}, trace

    return jax.vmap(one)(jax.random.split(key, episodes))


def summarize(per_episode: dict, episode_length: int) -> dict:
    """The eval.json structure: episodes, mean, std, per_episode rows, and the full-length
    and delivery counts the README reports."""
    per = {k: np.asarray(v, np.float64) for k, v in per_episode.items() if k in EVAL_METRICS}
    n = len(per["episode_length"])
    rows = [{k: float(per[k][i]) for k in EVAL_METRICS} for i in range(n)]
    full = int((per["episode_length"] >= episode_length).sum())
    updates = per["updates"]
    delivered_all = (per["delivered_updates"] >= updates).astype(float)
    ratio = np.where(updates > 0, per["delivered_updates"] / np.maximum(updates, 1), 1.0)
    return {
        "episodes": n,
        "mean": {k: float(per[k].mean()) for k in EVAL_METRICS},
        "std": {k: float(per[k].std()) for k in EVAL_METRICS},
        "full_length_episodes": full,
        # None when no update was sent: no ratio to report
        "delivery_ratio": (float(per["delivered_updates"].sum() / updates.sum())
                           if updates.sum() > 0 else None),
        "episodes_all_delivered": int(delivered_all.sum()),
        "min_episode_delivery_ratio": float(ratio.min()),
        # the latest step of any test episode with C > 0 (None: no violation at all)
        "last_violation_step": _last_violation(per_episode),
        "per_episode": rows,
    }


def _last_violation(per_episode: dict) -> int | None:
    last = int(np.max(np.asarray(per_episode["last_violation_step"])))
    return last if last >= 0 else None


def format_table(summary: dict, title: str = "") -> str:
    lines = [title] if title else []
    lines.append(f"{'metric':<20} {'mean':>12} {'std':>12}")
    for k in EVAL_METRICS:
        lines.append(f"{k:<20} {summary['mean'][k]:>12.4g} {summary['std'][k]:>12.4g}")
    ratio = summary["delivery_ratio"]
    delivered = "n/a (no update sent)" if ratio is None else f"{100 * ratio:.2f}%"
    lines.append(f"full-length episodes: {summary['full_length_episodes']}/{summary['episodes']}"
                 f"; updates delivered: {delivered}")
    return "\n".join(lines)


def evaluate_run(trainer: Trainer, ts: TrainState, run_dir: str | None, episodes: int,
                 seed: int = EVAL_SEED, deterministic: bool = True, metrics_rows=None) -> dict:
    """Evaluates a trained state; writes eval.json and figures into run_dir if given."""
    policy = agent_policy(trainer, ts, deterministic)
    per, trace = run_episodes(trainer.env, policy, jax.random.PRNGKey(seed), episodes,
                              trainer.default_hparams())
    summary = summarize(per, trainer.env.episode_length)
    summary["deterministic"] = deterministic
    if run_dir is not None:
        with open(os.path.join(run_dir, "eval.json"), "w") as f:
            json.dump(summary, f, indent=1)
        from jaxcsdac import plots

        figs = os.path.join(run_dir, "figures")
        os.makedirs(figs, exist_ok=True)
        trace = jax.tree.map(np.asarray, trace)
        plots.episode_figures(trace, trainer.env, figs)
        if metrics_rows:
            plots.learning_curves(metrics_rows, os.path.join(figs, "learning_curves.png"))
    return summary


def main(argv: list[str]) -> int:
    from jaxcsdac.cli import parse_overrides
    from jaxcsdac.train.records import read_metrics
    from jaxcsdac.train.run import load_run

    args = parse_overrides(argv)
    unknown = set(args) - {"run_dir", "episodes", "deterministic", "seed"}
    if unknown:
        raise ConfigError(f"unknown evaluate key {sorted(unknown)[0]!r}; known: run_dir, "
                          "episodes, deterministic, seed")
    if "run_dir" not in args:
        raise ConfigError("run_dir: required (the folder a training run wrote)")
    episodes = args.get("episodes", 50)
    check_positive_int("episodes", episodes)
    deterministic = args.get("deterministic", True)
    check_type("deterministic", deterministic, bool)
    seed = args.get("seed", EVAL_SEED)
    check_positive_int("seed", seed, minimum=0)
    trainer, ts, step = load_run(str(args["run_dir"]))
    summary = evaluate_run(trainer, ts, str(args["run_dir"]), episodes,
                           seed=seed, deterministic=deterministic,
                           metrics_rows=read_metrics(str(args["run_dir"])))
    print(format_table(summary, f"{trainer.cfg.env}: {episodes} test episodes, "
                                f"checkpoint iteration {step}"))
    return 0


def entry() -> None:
    from jaxcsdac.cli import run_cli

    raise SystemExit(run_cli(main))


if __name__ == "__main__":
    entry()
