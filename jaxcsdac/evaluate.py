"""Test episodes (the paper's Section IV): N episodes of ``episode_length`` steps,
per-episode metrics, their mean and std, and the figures. Any policy over the env state can
be evaluated the same way (the trained CSDAC agent, or a baseline).

The UUB recovery test (the paper's Definition 3): ``recovery_episodes`` more episodes that
start displaced outside the constraint's bound, each recording ``recovery_steps``, the steps
until the plant re-enters the bound for good (-1: it failed or ended outside).

CLI: ``python -m jaxcsdac.evaluate run_dir=DIR [episodes=50] [recovery_episodes=50]
[deterministic=true]`` (``recovery_episodes=0``: no recovery test). With the bound of the
env's constraint (``speed_limit`` for Ant, ``constraint_x`` for cart-pole) and ``out_dir``,
the same policy is tested under another bound into a new run folder: the ablation lambda = 0
trains the same policy at any bound (lambda is 0 and the bound enters only C), so one run
serves every limit. ``out_dir`` alone writes a new test of the same policy there (with
``deterministic=false``: the sampled policy, as training acts, beside the run's own test of
its mode), for any run. A grid folder's points are tested that way as a grid folder of
their own (``grid_points.jsonl``, read by ``report table``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from jaxcsdac import plots
from jaxcsdac.cli import parse_overrides, run_cli
from jaxcsdac.config import ConfigError, check_positive_int, check_type
from jaxcsdac.envs import ICPSAction, ICPSEnv, Weights
from jaxcsdac.envs.allocation import audit
from jaxcsdac.envs.icps import ICPSState
from jaxcsdac.envs.ofdma import channel_gains
from jaxcsdac.train.config import TrainConfig
from jaxcsdac.train.grid import (
    GridConfig,
    GridPoint,
    grid_batches,
    grid_mesh,
    grid_points,
    load_grid_batch,
    point_inputs,
    point_metrics,
    sharded,
    trained_batch_size,
)
from jaxcsdac.train.host_loop import divergence
from jaxcsdac.train.loop import (
    EPISODE_FIELDS,
    Trainer,
    TrainState,
    episode_increments,
    episode_summary,
    make_train,
)
from jaxcsdac.train.records import read_metrics
from jaxcsdac.train.run import load_config, load_run
from jaxcsdac.train.run_folder import RunFolder

Policy = Callable[[ICPSState, jax.Array], ICPSAction]
EVAL_METRICS = ("episode_length", "updates", "delivered_updates", "violations",
                "mean_power_w", "mean_bs_power_w", "control_return", "network_return",
                "qos_ratio", "urllc_power_w", "embb_power_w", "reference_power_w",
                "embb_qos_ratio", "reference_embb_qos_ratio", "mean_speed")
# Per-step sums of the downlink audit (the allocator's minimum beside the policy's power),
# kept in evaluation only: the per-step allocation is not worth its cost in training.
AUDIT_FIELDS = ("urllc_energy", "embb_energy", "reference_energy", "embb_qos",
                "reference_embb_qos", "urllc_margin_db_sum", "urllc_margin_steps",
                "embb_margin_db_sum", "embb_margin_steps")
EVAL_SEED = 12345  # the test episodes' key, the same for every run and grid point
RECOVERY_SEED = 54321  # the displaced episodes' key: other initial states than the standard


def agent_policy(trainer: Trainer, ts: TrainState, deterministic: bool = True) -> Policy:
    """The trained cascade as a policy over one env state."""
    def policy(state: ICPSState, key: jax.Array) -> ICPSAction:
        o0 = ts.obs0_stats.normalize(state.obs.base, trainer.cfg.normalize_obs)
        o1 = ts.obs1_stats.normalize(state.obs.first, trainer.cfg.normalize_obs)
        dec = trainer.agent.decide(ts.params, o0, o1, key, deterministic=deterministic)
        return trainer.to_env_action(dec)

    return policy


def run_episodes(env: ICPSEnv, policy: Policy, key: jax.Array, episodes: int,
                 weights: Weights, displaced: bool = False):
    """Runs ``episodes`` episodes in parallel, each until it ends or reaches the episode
    length. Returns (per-episode metrics {name: (E,)}, per-step trace {name: (E, T, ...)}).
    ``displaced``: every episode starts outside the bound (the UUB recovery test), and the
    metrics add ``recovery_steps`` (E,) int32."""
    return jax.jit(lambda k: episode_rollouts(env, policy, k, episodes, weights,
                                              displaced))(key)


def episode_rollouts(env: ICPSEnv, policy: Policy, key: jax.Array, episodes: int,
                     weights: Weights, displaced: bool = False):
    """The pure (traceable, vmappable) body of ``run_episodes``."""
    steps = env.episode_length

    def one(k):
        k_reset, k_run = jax.random.split(k)
        # explicit, never None: a training-time displaced_fraction stays out of the test
        state = env.reset(k_reset, weights, displaced=displaced)

        def body(carry, kk):
            state, alive, sums = carry
            action = policy(state, kk)
            nxt = env.step(state, action)
            info = nxt.info
            check = audit(channel_gains(state.channel, env.params), action.beta,
                          action.assign, action.power, env.params)
            inc = {**episode_increments(nxt), **audit_increments(check, info.qos, env)}
            sums = jax.tree.map(lambda s, v: s + alive * v, sums, inc)
            trace = {"alive": alive, "plant_obs": nxt.info.final_base_obs[: env.plant.obs_size],
                     "u_applied": info.u_applied, "beta": info.beta,
                     "delivered": info.delivered, "tx_power": info.tx_power,
                     "total_power": info.total_power, "constraint": info.constraint,
                     "qos": info.qos, "speed": info.speed, "user_power": check.user_power,
                     "user_need": check.user_need,
                     "distance": state.channel.distance}
            alive = alive * (1.0 - nxt.done)
            return (nxt, alive, sums), trace

        sums = {f: jnp.float32(0.0) for f in EPISODE_FIELDS + AUDIT_FIELDS}
        (_, _, sums), trace = jax.lax.scan(body, (state, jnp.float32(1.0), sums),
                                           jax.random.split(k_run, steps))
        # the last step (0-based) with C > 0, -1 if none: transient or persistent violations;
        # from the trace, so that the scanned episode is the same program as without it
        hit = (trace["constraint"] > 0) & (trace["alive"] > 0)
        last = jnp.max(jnp.where(hit, jnp.arange(steps, dtype=jnp.int32), -1))
        per = {**episode_summary(sums), **audit_summary(sums),
               "last_violation_step": last}
        if displaced:  # only here: the standard episodes stay the same program
            per["recovery_steps"] = recovery_steps(per["episode_length"], last, steps)
        return per, trace

    return jax.vmap(one)(jax.random.split(key, episodes))


def audit_increments(check, qos: jax.Array, env: ICPSEnv) -> dict:
    """One step's additions to the audit sums: the power radiated to the URLLC and to the
    eMBB users, the allocator's, and the served share of eMBB users (the policy's and the
    allocator's)."""
    nc = env.params.num_urllc
    counted = (check.user_need > 0) & (check.user_power > 0)
    margin = jnp.where(counted, 10.0 * jnp.log10(jnp.where(counted, check.user_power, 1.0)
                                                 / jnp.where(counted, check.user_need, 1.0)),
                       0.0)
    counted = counted.astype(jnp.float32)
    return {
        "urllc_margin_db_sum": margin[:nc].sum(),
        "urllc_margin_steps": counted[:nc].sum(),
        "embb_margin_db_sum": margin[nc:].sum(),
        "embb_margin_steps": counted[nc:].sum(),
        "urllc_energy": check.user_power[:nc].sum(),
        "embb_energy": check.user_power[nc:].sum(),
        "reference_energy": check.reference_power,
        "embb_qos": qos[nc:].mean() if env.num_users > nc else jnp.float32(1.0),
        "reference_embb_qos": check.reference_embb_qos,
    }


def audit_summary(sums: dict) -> dict:
    """Per-episode means of the audit sums, and the margin sums as they are (pooled over
    episodes by ``summarize``: an episode without updates has no URLLC margin)."""
    n = jnp.maximum(sums["episode_length"], 1.0)
    return {
        **{k: sums[k] for k in ("urllc_margin_db_sum", "urllc_margin_steps",
                                "embb_margin_db_sum", "embb_margin_steps")},
        "urllc_power_w": sums["urllc_energy"] / n,
        "embb_power_w": sums["embb_energy"] / n,
        "reference_power_w": sums["reference_energy"] / n,
        "embb_qos_ratio": sums["embb_qos"] / n,
        "reference_embb_qos_ratio": sums["reference_embb_qos"] / n,
    }


def user_power_rows(trace: dict, num_urllc: int) -> list[dict]:
    """Per user, over the test steps where it needed service and held a sub-carrier: the
    mean power radiated to it and the least that meets its rate there (W), and the margin
    10 log10(power / need) in dB (mean, min, max). trace: ``run_episodes``'s, with
    user_power and user_need (E, T, N). Numpy in, JSON-ready rows out."""
    power = np.asarray(trace["user_power"], np.float64)
    need = np.asarray(trace["user_need"], np.float64)
    counted = (np.asarray(trace["alive"])[..., None] > 0) & (need > 0) & (power > 0)
    rows = []
    for n in range(power.shape[-1]):
        m = counted[..., n]
        margin = 10.0 * np.log10(power[..., n][m] / need[..., n][m])
        any_ = bool(m.any())
        rows.append({
            "user": n, "kind": "urllc" if n < num_urllc else "embb", "steps": int(m.sum()),
            "power_w": float(power[..., n][m].mean()) if any_ else None,
            "need_w": float(need[..., n][m].mean()) if any_ else None,
            "margin_db": float(margin.mean()) if any_ else None,
            "min_margin_db": float(margin.min()) if any_ else None,
            "max_margin_db": float(margin.max()) if any_ else None,
        })
    return rows


def recovery_steps(episode_length, last_violation_step, steps: int):
    """The UUB recovery test (Definition 3): the steps until the plant re-enters the bound
    for good, (last step with C > 0) + 1, or -1 where it did not recover: the episode
    ended early (failed) or its last step still had C > 0. 0: it never left the bound.

    episode_length, last_violation_step: (E,) (or scalars), jax or numpy; steps: the
    episode length T. Returns (E,) int32 (numpy in, numpy out)."""
    xp = jnp if isinstance(episode_length, jax.Array) else np  # a tracer is a jax.Array
    last = xp.asarray(last_violation_step).astype(xp.int32)
    ok = (xp.asarray(episode_length) >= steps) & (last < steps - 1)
    return xp.where(ok, last + 1, -1).astype(xp.int32)


def recovery_rollouts(env: ICPSEnv, policy: Policy, key: jax.Array, episodes: int,
                      weights: Weights) -> dict:
    """The displaced episodes of the UUB recovery test, pure (traceable, vmappable, as
    ``episode_rollouts``): per-episode metrics {name: (E,)} with ``recovery_steps``; the
    trace is dropped (under jit, what is unused is not computed). key:
    ``PRNGKey(RECOVERY_SEED)`` in the test protocol."""
    per, _ = episode_rollouts(env, policy, key, episodes, weights, displaced=True)
    return per


def summarize(per_episode: dict, episode_length: int) -> dict:
    """The eval.json structure: episodes, mean, std, per_episode rows, and the full-length
    and delivery counts the docs' tables report."""
    per = {k: np.asarray(v, np.float64) for k, v in per_episode.items() if k in EVAL_METRICS}
    n = len(per["episode_length"])
    rows = [{k: float(per[k][i]) for k in EVAL_METRICS} for i in range(n)]
    full = int((per["episode_length"] >= episode_length).sum())
    updates = per["updates"]
    steps = per["episode_length"]
    reference = (per["reference_power_w"] * steps).sum()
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
        # radiated power over the allocator's on the same steps (None: it needs none)
        "power_ratio": (float((per["mean_power_w"] * steps).sum() / reference)
                        if reference > 0 else None),
        # the mean margin 10 log10(power / need) over the steps where users of each kind
        # needed service and held a sub-carrier (None: no such step)
        **{f"{kind}_margin_db": _pooled_margin(per_episode, kind) for kind in ("urllc", "embb")},
        # the latest step of any test episode with C > 0 (None: no violation at all)
        "last_violation_step": _last_violation(per_episode),
        "per_episode": rows,
    }


def recovery_summary(per_episode: dict, episode_length: int, rows: bool = True) -> dict:
    """The eval.json ``recovery`` block of the UUB recovery test (Definition 3) from the
    displaced episodes' per-episode metrics {name: (E,)} (``recovery_rollouts``; recovery
    steps derived from episode_length and last_violation_step, as the rollout does):
    episodes, recovered, failed (ended before ``episode_length``), max and mean
    recovery_steps over the recovered episodes (None if none recovered), the mean of the
    usual metrics (``summarize``'s) and, with ``rows``, per_episode rows with
    recovery_steps (-1: not recovered). Pure: numpy in, JSON-ready dict out."""
    rec = recovery_steps(np.asarray(per_episode["episode_length"]),
                         np.asarray(per_episode["last_violation_step"]), episode_length)
    usual = summarize(per_episode, episode_length)
    ok = rec >= 0
    out = {
        "episodes": usual["episodes"],
        "recovered": int(ok.sum()),
        "failed": usual["episodes"] - usual["full_length_episodes"],
        "max_recovery_steps": int(rec[ok].max()) if ok.any() else None,
        "mean_recovery_steps": float(rec[ok].mean()) if ok.any() else None,
        "mean": usual["mean"],
    }
    if rows:
        out["per_episode"] = [{**r, "recovery_steps": int(n)}
                              for r, n in zip(usual["per_episode"], rec, strict=True)]
    return out


def pool_recovery(blocks: list[dict | None]) -> dict | None:
    """Several ``recovery_summary`` blocks (one per training seed) as one: episodes,
    recovered and failed summed, max_recovery_steps the max, mean_recovery_steps and the
    usual metrics' ``mean`` over all their episodes. None if there is none, or if any block
    is None (a run without the test: a partial count would read as a whole one)."""
    if not blocks or any(b is None for b in blocks):
        return None
    episodes = sum(b["episodes"] for b in blocks)
    recovered = sum(b["recovered"] for b in blocks)
    maxes = [b["max_recovery_steps"] for b in blocks if b["max_recovery_steps"] is not None]
    return {
        "episodes": episodes,
        "recovered": recovered,
        "failed": sum(b["failed"] for b in blocks),
        "max_recovery_steps": max(maxes) if maxes else None,
        # each block's mean over its recovered episodes, weighted by how many
        "mean_recovery_steps": (sum(b["mean_recovery_steps"] * b["recovered"] for b in blocks
                                    if b["recovered"]) / recovered if recovered else None),
        "mean": {k: sum(b["mean"][k] * b["episodes"] for b in blocks) / episodes
                 for k in blocks[0]["mean"]},
    }


def run_recovery(env: ICPSEnv, policy: Policy, episodes: int, weights: Weights,
                 seed: int = RECOVERY_SEED) -> tuple[dict, dict]:
    """The UUB recovery test of one policy, jitted: (``recovery_summary``'s block, the
    displaced episodes' trace {name: (E, T, ...)}). The same for every method."""
    per, trace = run_episodes(env, policy, jax.random.PRNGKey(seed), episodes, weights,
                              displaced=True)
    per = jax.tree.map(np.asarray, per)
    return recovery_summary(per, env.episode_length), trace


def _pooled_margin(per_episode: dict, kind: str) -> float | None:
    if f"{kind}_margin_steps" not in per_episode:
        return None
    steps = float(np.sum(np.asarray(per_episode[f"{kind}_margin_steps"], np.float64)))
    total = float(np.sum(np.asarray(per_episode[f"{kind}_margin_db_sum"], np.float64)))
    return total / steps if steps > 0 else None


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
    if summary.get("power_ratio") is not None:
        lines.append(f"radiated power / the allocator's on the same steps: "
                     f"{summary['power_ratio']:.3g}")
    if summary.get("recovery"):
        lines.append(format_recovery(summary["recovery"]))
    return "\n".join(lines)


def format_recovery(block: dict) -> str:
    """One line for a ``recovery_summary`` block."""
    steps = ("" if block["max_recovery_steps"] is None else
             f" (recovery steps: max {block['max_recovery_steps']}, "
             f"mean {block['mean_recovery_steps']:.1f})")
    return (f"UUB recovery from displaced starts: {block['recovered']}/{block['episodes']} "
            f"recovered{steps}; {block['failed']} failed")


def evaluate_run(trainer: Trainer, ts: TrainState, run_dir: str | None, episodes: int,
                 seed: int = EVAL_SEED, deterministic: bool = True, metrics_rows=None,
                 recovery_episodes: int | None = None) -> dict:
    """Evaluates a trained state; writes eval.json and figures into run_dir if given.
    recovery_episodes: displaced episodes of the UUB recovery test (None: ``episodes``;
    0: none), under ``summary["recovery"]``."""
    policy = agent_policy(trainer, ts, deterministic)
    weights = trainer.default_hparams()
    per, trace = run_episodes(trainer.env, policy, jax.random.PRNGKey(seed), episodes,
                              weights, displaced=False)
    summary = summarize(per, trainer.env.episode_length)
    summary["deterministic"] = deterministic
    summary["users"] = user_power_rows(trace, trainer.env.params.num_urllc)
    recovery_episodes = episodes if recovery_episodes is None else recovery_episodes
    rec_trace = None
    if recovery_episodes > 0:
        summary["recovery"], rec_trace = run_recovery(trainer.env, policy, recovery_episodes,
                                                      weights)
    if run_dir is not None:
        folder = RunFolder(run_dir)
        folder.write_json(folder.eval, summary)
        trace = jax.tree.map(np.asarray, trace)
        plots.episode_figures(trace, trainer.env, folder.figures())
        plots.power_against_need(trace, trainer.env.params.num_urllc,
                                 folder.figure("power_vs_need.png"))
        if rec_trace is not None:
            plots.recovery_figure(jax.tree.map(np.asarray, rec_trace), trainer.env,
                                  folder.figure("recovery.png"))
        if metrics_rows:
            plots.learning_curves(metrics_rows, folder.figure("learning_curves.png"))
    return summary


def evaluation_program(trainer: Trainer, mesh: Mesh, episodes: int,
                       deterministic: bool = True) -> Callable:
    """(stacked TrainState, Weights) -> per-episode metrics {name: (G, E)}, with under
    "recovery" the displaced episodes' of the UUB recovery test; sharded as the training.
    ``deterministic=False``: the sampled policy, as training acts."""

    def one(ts, weights):
        policy = agent_policy(trainer, ts, deterministic=deterministic)
        per, _ = episode_rollouts(trainer.env, policy, jax.random.PRNGKey(EVAL_SEED),
                                  episodes, weights)
        per["recovery"] = recovery_rollouts(
            trainer.env, policy, jax.random.PRNGKey(RECOVERY_SEED), episodes, weights)
        return per

    return sharded(one, mesh)


def point_row(point: GridPoint, index: int, per: dict, rows: list[dict],
              episode_length: int) -> dict:
    """One grid_points.jsonl row: the point, its test summary, its recovery block and its
    training's end (final return and lambda, divergence)."""
    per = dict(per)
    recovery = per.pop("recovery", None)
    summary = summarize(per, episode_length)
    row = {"point": index, **dataclasses.asdict(point),
           "episodes": summary["episodes"],
           "failed_episodes": summary["episodes"] - summary["full_length_episodes"],
           "diverged": divergence(rows),
           "final_return": rows[-1]["return"] if rows else None,
           "final_lambda": rows[-1]["lambda"] if rows else None,
           "last_violation_step": summary["last_violation_step"],
           **{k: summary[k] for k in ("delivery_ratio", "power_ratio", "urllc_margin_db",
                                      "embb_margin_db")}}
    for k in EVAL_METRICS:
        v = summary["mean"][k]
        row[k] = v if math.isfinite(v) else None
    if recovery is not None:
        block = recovery_summary(recovery, episode_length, rows=False)
        block["mean"] = {k: (v if math.isfinite(v) else None)
                         for k, v in block["mean"].items()}
        row["recovery"] = block
    return row


def batch_point_rows(per: dict, points: list[GridPoint], slots: list[int], idx: list[int],
                     history: Callable[[int], list[dict]], episode_length: int) -> list[dict]:
    """``point_row`` of each point in ``idx`` from one batch's test (``evaluation_program``'s
    {name: (G, E)}, slot s holding point ``slots[s]``); ``history(i)``: point i's training
    metrics rows."""
    def slot(i):
        return jax.tree.map(lambda v: v[slots.index(i)], per)

    return [point_row(points[i], i, slot(i), history(i), episode_length) for i in idx]


# The key of each env's constraint bound: it enters C alone (and the displaced starts).
CONSTRAINT_BOUND = {"ant": "speed_limit", "cartpole": "constraint_x"}


def retest_config(run_dir: str, out_dir: str, bound: tuple[str, float] | None = None
                  ) -> TrainConfig:
    """A trained run's config with its run_dir ``out_dir``, where a new test of its policy
    is written, and with ``bound`` = (key, value) the constraint bound set to that value.
    Only the unconstrained ablation (``lyapunov=false``) trains the same policy whatever
    the bound, so only its runs are accepted for another bound."""
    cfg = load_config(run_dir)
    changed = {}
    if bound is not None:
        key, value = bound
        if key != CONSTRAINT_BOUND[cfg.env]:
            raise ConfigError(f"{key}: not the bound of env={cfg.env} "
                              f"({CONSTRAINT_BOUND[cfg.env]})")
        if cfg.agent.lyapunov:
            raise ConfigError(f"{key}: {run_dir} trained with lambda (lyapunov=true), whose "
                              f"policy depends on the bound; train it at {key}={value} "
                              "instead")
        changed[key] = value
    if os.path.abspath(out_dir) == os.path.abspath(run_dir):
        raise ConfigError("out_dir: must differ from run_dir (its eval.json is kept)")
    folder = RunFolder(out_dir)
    if os.path.exists(folder.eval) or os.path.exists(folder.grid_points):
        raise ConfigError(f"out_dir: {out_dir!r} already holds a test; choose another")
    return TrainConfig.from_flat({**cfg.to_flat(), **changed, "run_dir": out_dir,
                                  "resume": False})


def retest_run(run_dir: str, out_dir: str, bound: tuple[str, float] | None = None
               ) -> tuple[Trainer, TrainState, int]:
    """A trained run's policy in its env (with another constraint bound: ``retest_config``),
    and a new run folder ``out_dir`` for its test (that config, the training metrics
    copied)."""
    new = retest_config(run_dir, out_dir, bound)
    _, ts, step = load_run(run_dir)
    folder = RunFolder(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    folder.save_config(new)
    shutil.copyfile(RunFolder(run_dir).metrics, folder.metrics)
    return make_train(new), ts, step


def retest_grid(run_dir: str, out_dir: str, episodes: int,
                bound: tuple[str, float] | None = None, deterministic: bool = True
                ) -> list[dict]:
    """Every point of a trained grid folder tested again (under another constraint bound:
    ``retest_config``; ``deterministic=False``: the sampled policy), as a grid folder
    ``out_dir``: its config, grid.yaml, timing.json and the batches' training logs copied,
    and ``grid_points.jsonl`` (``point_row``) from the new test episodes and recovery test.
    Returns those rows."""
    new = retest_config(run_dir, out_dir, bound)
    src, folder = RunFolder(run_dir), RunFolder(out_dir)
    batch = trained_batch_size(run_dir)
    if batch is None or not os.path.exists(src.grid_points):
        raise ConfigError(f"run_dir: {run_dir!r} holds no finished grid batch")
    grid = GridConfig.from_flat(src.read_yaml(src.grid_config))
    points = grid_points(new, grid)
    trained = {r["point"] for r in src.read_point_rows()}
    trainer = make_train(new)
    mesh = grid_mesh(1)
    evaluate = evaluation_program(trainer, mesh, episodes, deterministic)
    os.makedirs(out_dir, exist_ok=True)
    folder.save_config(new)
    for name in (src.grid_config, src.timing):
        shutil.copyfile(name, os.path.join(out_dir, os.path.basename(name)))
    rows = []
    for b, idx, slots in grid_batches(len(points), batch):
        idx = [i for i in idx if i in trained]
        if not idx:
            continue
        os.makedirs(folder.batch(b).path, exist_ok=True)
        shutil.copyfile(src.batch(b).metrics, folder.batch(b).metrics)
        ts, _ = load_grid_batch(run_dir, b, trainer)
        _, weights = point_inputs([points[i] for i in slots], mesh)
        batch_rows = batch_point_rows(evaluate(ts, weights), points, slots, idx,
                                      lambda i: point_metrics(run_dir, i),
                                      trainer.env.episode_length)
        folder.append_point_rows(batch_rows)
        rows += batch_rows
    return rows


def main(argv: list[str]) -> int:
    args = parse_overrides(argv)
    known = ("run_dir", "episodes", "recovery_episodes", "deterministic", "seed", "out_dir",
             *sorted(set(CONSTRAINT_BOUND.values())))
    unknown = set(args) - set(known)
    if unknown:
        raise ConfigError(f"unknown evaluate key {sorted(unknown)[0]!r}; known: "
                          f"{', '.join(known)}")
    if "run_dir" not in args:
        raise ConfigError("run_dir: required (the folder a training run wrote)")
    episodes = args.get("episodes", 50)
    check_positive_int("episodes", episodes)
    recovery_episodes = args.get("recovery_episodes", episodes)
    check_positive_int("recovery_episodes", recovery_episodes, minimum=0)
    deterministic = args.get("deterministic", True)
    check_type("deterministic", deterministic, bool)
    seed = args.get("seed", EVAL_SEED)
    check_positive_int("seed", seed, minimum=0)
    bounds = [k for k in set(CONSTRAINT_BOUND.values()) if k in args]
    run_dir = out_dir = str(args["run_dir"])
    if bounds and "out_dir" not in args:
        raise ConfigError("out_dir: a test under another bound needs both the bound "
                          f"({' or '.join(sorted(set(CONSTRAINT_BOUND.values())))}) and "
                          "out_dir, the folder it is written to")
    if "out_dir" in args:
        if len(bounds) > 1:
            raise ConfigError(f"{bounds[1]}: one bound at a time, got {', '.join(bounds)}")
        bound = None
        if bounds:
            check_type(bounds[0], args[bounds[0]], (int, float))
            bound = (bounds[0], float(args[bounds[0]]))
        out_dir = str(args["out_dir"])
        if os.path.exists(RunFolder(run_dir).grid_config):
            # a grid's points are tested as its training tested them (evaluation_program)
            for key in ("seed", "recovery_episodes"):
                if key in args:
                    raise ConfigError(f"{key}: a grid folder's points are tested with the "
                                      "training's test key and as many recovery episodes "
                                      "as test episodes; drop it")
            rows = retest_grid(run_dir, out_dir, episodes, bound, deterministic)
            under = f" at {bound[0]}={bound[1]:g}" if bound else ""
            how = "" if deterministic else " (sampled policy)"
            print(f"{out_dir}: {len(rows)} grid points tested{under}{how}, "
                  f"{episodes} episodes each")
            for r in rows:
                print(f"  point {r['point']} (seed {r['seed']}): {r['violations']:.1f} "
                      f"violating steps per episode, {r['failed_episodes']} failed episodes")
            return 0
        trainer, ts, step = retest_run(run_dir, out_dir, bound)
    else:
        trainer, ts, step = load_run(run_dir)
    summary = evaluate_run(trainer, ts, out_dir, episodes,
                           seed=seed, deterministic=deterministic,
                           metrics_rows=read_metrics(run_dir),
                           recovery_episodes=recovery_episodes)
    print(format_table(summary, f"{trainer.cfg.env}: {episodes} test episodes, "
                                f"checkpoint iteration {step}"))
    return 0


def entry() -> None:
    raise SystemExit(run_cli(main))


if __name__ == "__main__":
    entry()
