"""The scanned training loop: ``make_train(config) -> Trainer``; ``Trainer.train(key,
hparams)`` is pure, one ``lax.scan`` over iterations, ``jit``- and ``vmap``-able over keys
and over hparams (the reward weights mu1..mu3, a ``Weights`` pytree).

One iteration: a ``scan`` over ``unroll_length`` steps of ``num_envs`` vmapped envs (the
cascade acts, the env steps), GAE by a reverse scan for both modules, the D^Lambda mask,
then ``update_epochs`` x ``num_minibatches`` steps of every network and of lambda.
This is the one place where an env meets the agent.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxcsdac.agents import lyapunov, ppo
from jaxcsdac.agents.csdac import Batch, CSDACAgent
from jaxcsdac.agents.networks import NetworkSizes
from jaxcsdac.agents.normalization import RunningStats
from jaxcsdac.envs import ICPSAction, ICPSEnv, Weights, make_env
from jaxcsdac.envs.icps import ICPSState
from jaxcsdac.envs.ofdma import power_from_unit, subcarrier_reward
from jaxcsdac.metrics import EPISODE_FIELDS, episode_increments, episode_summary
from jaxcsdac.train.config import TrainConfig


@struct.dataclass
class EpisodeTracker:
    """running: per-env sums (B,) of the episodes in progress; last: the mean of each
    field over the episodes completed in the latest iteration that completed any."""

    running: dict
    last: dict


@struct.dataclass
class TrainState:
    params: dict
    opt_state: Any
    multiplier: lyapunov.Multiplier
    obs0_stats: RunningStats
    obs1_stats: RunningStats
    env_state: ICPSState
    episodes: EpisodeTracker
    key: jax.Array
    iteration: jax.Array


@dataclasses.dataclass(frozen=True, eq=False)
class Trainer:
    cfg: TrainConfig
    env: ICPSEnv
    agent: CSDACAgent

    @property
    def num_iterations(self) -> int:
        return self.cfg.num_iterations

    def default_hparams(self) -> Weights:
        return self.cfg.weights

    # --- helpers ---
    def _optimizer(self) -> optax.GradientTransformation:
        cfg = self.cfg
        updates = cfg.num_iterations * cfg.update_epochs * cfg.num_minibatches

        def chain(scale=1.0):
            lr = cfg.learning_rate * scale
            if cfg.anneal_lr:
                lr = optax.linear_schedule(lr, 0.0, updates)
            return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(lr))

        names = self.agent.network_names
        # One Adam per network, so that each module's gradient clip is its own; pi_L1's
        # log-std has its own, at its own rate.
        transforms = {n: chain() for n in names}
        transforms["power_log_std"] = chain(self.agent.cfg.power_std_lr_scale)

        def labels(params):
            out = {n: n for n in names}
            out["pi_l1"] = jax.tree_util.tree_map_with_path(
                lambda path, _: ("power_log_std" if path[-1].key == "log_std" else "pi_l1"),
                params["pi_l1"])
            return out

        return optax.multi_transform(transforms, labels)

    def _norm0(self, ts: TrainState, x):
        return ts.obs0_stats.normalize(x, self.cfg.normalize_obs)

    def _norm1(self, ts: TrainState, x):
        return ts.obs1_stats.normalize(x, self.cfg.normalize_obs)

    def to_env_action(self, dec) -> ICPSAction:
        return ICPSAction(beta=dec.beta, u=jnp.clip(dec.u_raw, -1.0, 1.0), assign=dec.assign,
                          power=power_from_unit(dec.power_level, self.env.params),
                          u_hold=(None if self.agent.cfg.held_input == "sample"
                                  else jnp.clip(dec.u_hold, -1.0, 1.0)))

    # --- init ---
    def init(self, key: jax.Array, hparams: Weights | None = None) -> TrainState:
        hparams = self.default_hparams() if hparams is None else hparams
        hparams = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), hparams)
        k_params, k_env, key = jax.random.split(key, 3)
        params = self.agent.init(k_params)
        env_keys = jax.random.split(k_env, self.cfg.num_envs)
        env_state = jax.vmap(self.env.reset, in_axes=(0, None))(env_keys, hparams)
        zeros = {k: jnp.zeros((self.cfg.num_envs,)) for k in EPISODE_FIELDS}
        last = {k: jnp.float32(0.0) for k in episode_summary(zeros)}
        return TrainState(
            params=params,
            opt_state=self._optimizer().init(params),
            multiplier=lyapunov.Multiplier.create(self.agent.initial_lambda),
            obs0_stats=RunningStats.create(self.env.base_obs_size),
            obs1_stats=RunningStats.create(self.env.first_obs_size),
            env_state=env_state,
            episodes=EpisodeTracker(running=zeros, last=last),
            key=key,
            iteration=jnp.int32(0),
        )

    # --- one iteration ---
    def progress(self, ts: TrainState) -> jax.Array:
        """The run's progress at this iteration, iteration / iterations in [0, 1)."""
        return ts.iteration.astype(jnp.float32) / jnp.float32(self.num_iterations)

    def send_floor(self, ts: TrainState) -> jax.Array:
        """This iteration's send floor (the trigger's warm start, ``send_floor_at``)."""
        return self.agent.send_floor_at(self.progress(ts))

    def update_price(self, ts: TrainState) -> jax.Array:
        """This iteration's share of mu1 in the base module's training reward (the mu1
        curriculum, ``mu1_ramp_start`` to ``mu1_ramp_end``): 0 before, 1 after."""
        start, end = self.cfg.mu1_ramp_start, self.cfg.mu1_ramp_end
        if end == 0.0:
            return jnp.float32(1.0)
        p = self.progress(ts)
        ramp = jnp.clip((p - start) / max(end - start, 1e-6), 0.0, 1.0)
        return jnp.where(p >= end, 1.0, ramp).astype(jnp.float32)

    def _rollout(self, ts: TrainState, key: jax.Array):
        agent, env, n = self.agent, self.env, self.cfg.num_envs
        floor = self.send_floor(ts)
        act = jax.vmap(lambda p, o0, o1, k: agent.decide(p, o0, o1, k, False, floor),
                       in_axes=(None, 0, 0, 0))

        def step(carry, k):
            env_state, running, done_sums, done_count = carry
            k_act, _ = jax.random.split(k)
            o0 = self._norm0(ts, env_state.obs.base)
            o1 = self._norm1(ts, env_state.obs.first)
            dec = act(ts.params, o0, o1, jax.random.split(k_act, n))
            nxt = jax.vmap(env.step)(env_state, self.to_env_action(dec))
            info = nxt.info
            next_o0 = self._norm0(ts, info.final_base_obs)
            running = jax.tree.map(jnp.add, running, episode_increments(nxt))
            done_sums = jax.tree.map(lambda s, r: s + r * nxt.done, done_sums, running)
            done_count = done_count + nxt.done.sum()
            running = jax.tree.map(lambda r: r * (1.0 - nxt.done), running)
            out = dict(
                raw0=env_state.obs.base, raw1=env_state.obs.first, obs0=o0, obs1=o1,
                next_obs0=next_o0, dec=dec, u_applied=info.u_applied,
                r0=nxt.reward_base, r1=nxt.reward_first, terminated=info.terminated,
                done=nxt.done, constraint=info.constraint, beta=info.beta,
                delivered=info.delivered, tx_power=info.tx_power,
                bs_power=info.total_power, qos=info.qos.mean(-1), user_qos=info.qos,
                cap=info.cap_exceeded,
            )
            return (nxt, running, done_sums, done_count), out

        zeros = jax.tree.map(jnp.zeros_like, ts.episodes.running)
        carry = (ts.env_state, ts.episodes.running, zeros, jnp.float32(0.0))
        carry, traj = jax.lax.scan(step, carry, jax.random.split(key, self.cfg.unroll_length))
        # The critics, once over the whole (T, B) trajectory: acting does not need them.
        params = ts.params
        traj["dec"] = agent.with_values(params, traj["dec"], traj["obs0"], traj["obs1"])
        traj["v0_next"] = agent.base_value(params, traj["next_obs0"])
        traj["vc_next"] = agent.cost_value(params, traj["next_obs0"])
        return carry, traj

    def _multiplier_step(self, ts: TrainState, traj: dict):
        """The contraction form's once-per-iteration lambda step on this rollout's e, or on
        its excess violation rate (``lambda_signal=violation_rate``). Returns (multiplier,
        e, e's samples in Lambda, the rollout's violation rate)."""
        acfg = self.agent.cfg
        c_future, valid = lyapunov.future_cost(traj["constraint"], traj["terminated"],
                                               traj["done"], acfg.lyapunov_horizon)
        e, count = lyapunov.contraction_estimate(traj["constraint"], c_future, valid,
                                                 acfg.rho, acfg.alpha3)
        excess, samples, share = lyapunov.violation_excess(traj["constraint"], acfg.rho,
                                                           acfg.violation_budget)
        signal = (excess, samples) if acfg.lambda_signal == "violation_rate" else (e, count)
        multiplier = self.agent.step_multiplier(ts.multiplier, *signal, self.progress(ts))
        return multiplier, e, count, share

    def _make_batch(self, ts: TrainState, env_state: ICPSState, traj: dict, key,
                    lam: jax.Array) -> Batch:
        cfg, agent = self.cfg, self.agent
        dec = traj["dec"]
        # R^0 = R^ctrl - mu1 beta, its update price scaled by the mu1 curriculum
        refund = (1.0 - self.update_price(ts)) * ts.env_state.weights.mu1 * traj["beta"]
        r0 = (traj["r0"] + refund) * cfg.reward_scale_base
        adv0, target0 = ppo.gae(r0, dec.v0, traj["v0_next"], traj["terminated"],
                                traj["done"], cfg.gamma, cfg.gae_lambda)
        if cfg.value_target == "td":
            target0 = ppo.td_targets(r0, traj["v0_next"], traj["terminated"], cfg.gamma)
        target_c = jnp.zeros_like(r0)
        if agent.cost_critic:
            # The cost on the reward's scale, so that lambda prices C in units of R^0.
            c = agent.stability_cost(traj["constraint"]) * cfg.reward_scale_base
            adv_c, target_c = lyapunov.cost_advantage(
                c, dec.vc, traj["vc_next"], traj["terminated"], traj["done"],
                agent.cfg.lyapunov_discount, cfg.gae_lambda, agent.cfg.terminal_cost)
            adv0 = lyapunov.lagrangian_advantage(adv0, adv_c, lam)
        # The first module's task continues across plant episodes (the network does not
        # terminate): bootstrap through resets, and from V^1 at the rollout's end with
        # beta drawn from the base policy.
        o0 = self._norm0(ts, env_state.obs.base)
        o1 = self._norm1(ts, env_state.obs.first)
        floor = self.send_floor(ts)
        last = jax.vmap(lambda p, a, b, k: agent.act(p, a, b, k, False, floor),
                        in_axes=(None, 0, 0, 0))(
            ts.params, o0, o1, jax.random.split(key, cfg.num_envs))
        v1_next = jnp.concatenate([dec.v1[1:], last.v1[None]], 0)
        r1 = traj["r1"] * cfg.reward_scale_first
        no_end = jnp.zeros_like(r1)
        adv1, target1 = ppo.gae(r1, dec.v1, v1_next, no_end, no_end, cfg.gamma_first,
                                cfg.gae_lambda)
        if cfg.value_target == "td":
            target1 = ppo.td_targets(r1, v1_next, no_end, cfg.gamma_first)
        adv_l1, target_l1 = self._power_credit(traj, env_state.weights)
        in_lambda = (traj["constraint"] >= agent.cfg.rho).astype(jnp.float32)
        replay = lyapunov.replay_mask(in_lambda, traj["done"])
        batch = Batch(
            obs0=traj["obs0"], obs1=traj["obs1"], next_obs0=traj["next_obs0"],
            beta=dec.beta, u_raw=dec.u_raw, u_applied=traj["u_applied"], assign=dec.assign,
            power_level=dec.power_level, logp_h0=dec.logp_h0, logp_l0=dec.logp_l0,
            logp_h1=dec.logp_h1, logp_l1=dec.logp_l1, adv0=adv0, target0=target0,
            adv1=adv1, target1=target1, adv_l1=adv_l1, target_l1=target_l1,
            target_c=target_c, constraint=traj["constraint"],
            terminated=traj["terminated"], replay=replay,
        )
        return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), batch)

    def _power_credit(self, traj: dict, weights: Weights):
        """pi_L1's per-sub-carrier advantage and V^L1's target, (T, B, J): each step's
        ``subcarrier_reward`` on the first module's reward scale, against V^L1 with no
        bootstrap (a sub-carrier's power moves only its own step's reward). Zeros when
        pi_L1 learns from R^1's shared advantage."""
        dec = traj["dec"]
        if not self.agent.subcarrier_credit:
            zeros = jnp.zeros_like(dec.v_l1)
            return zeros, zeros
        params = self.env.params
        reward = jax.vmap(jax.vmap(
            lambda q, c, a, lv, mu2, mu3: subcarrier_reward(
                q, c, a, power_from_unit(lv, params), mu2, mu3,
                self.agent.cfg.power_db_cost, params),
            in_axes=(0, 0, 0, 0, 0, 0)), in_axes=(0, 0, 0, 0, None, None))
        w = weights
        r = reward(traj["user_qos"], traj["cap"], dec.assign, dec.power_level,
                   w.mu2, w.mu3) * self.cfg.reward_scale_first
        return r - dec.v_l1, r

    def _update(self, ts: TrainState, batch: Batch, key: jax.Array, lam: jax.Array):
        cfg, agent, opt = self.cfg, self.agent, self._optimizer()
        size = cfg.steps_per_iteration
        grad_fn = jax.value_and_grad(agent.loss, has_aux=True)

        def minibatch(carry, xs):
            params, opt_state, lam = carry
            mb, k = xs
            (_, diag), grads = grad_fn(params, lam, mb, k)
            updates, opt_state = opt.update(grads, opt_state, params)
            params = optax.apply_updates(params, updates)
            lam = agent.update_lambda(lam, diag["delta"])
            return (params, opt_state, lam), diag

        def epoch(carry, k):
            k_perm, k_mb = jax.random.split(k)
            perm = jax.random.permutation(k_perm, size)
            mbs = jax.tree.map(
                lambda x: x[perm].reshape((cfg.num_minibatches, -1) + x.shape[1:]), batch)
            keys = jax.random.split(k_mb, cfg.num_minibatches)
            return jax.lax.scan(minibatch, carry, (mbs, keys))

        carry = (ts.params, ts.opt_state, lam)
        carry, diag = jax.lax.scan(epoch, carry, jax.random.split(key, cfg.update_epochs))
        return carry, jax.tree.map(jnp.mean, diag)

    def iteration(self, ts: TrainState) -> tuple[TrainState, dict]:
        key, k_roll, k_boot, k_upd = jax.random.split(ts.key, 4)
        (env_state, running, done_sums, done_count), traj = self._rollout(ts, k_roll)
        multiplier, e, e_count, violation_rate = self._multiplier_step(ts, traj)
        batch = self._make_batch(ts, env_state, traj, k_boot, multiplier.value)
        (params, opt_state, lam), diag = self._update(ts, batch, k_upd, multiplier.value)
        multiplier = multiplier.replace(value=lam)  # the paper form steps it per minibatch

        mean_done = episode_summary(
            jax.tree.map(lambda s: s.sum() / jnp.maximum(done_count, 1.0), done_sums))
        last = jax.tree.map(lambda new, old: jnp.where(done_count > 0, new, old),
                            mean_done, ts.episodes.last)
        stats0, stats1 = ts.obs0_stats, ts.obs1_stats
        if self.cfg.normalize_obs:
            stats0, stats1 = stats0.update(traj["raw0"]), stats1.update(traj["raw1"])
        new = TrainState(
            params=params, opt_state=opt_state, multiplier=multiplier, obs0_stats=stats0,
            obs1_stats=stats1, env_state=env_state,
            episodes=EpisodeTracker(running=running, last=last), key=key,
            iteration=ts.iteration + 1,
        )
        beta = traj["beta"]
        dec, params_net = traj["dec"], self.env.params
        sc_power = power_from_unit(dec.power_level, params_net)  # (T, B, J) W
        to_urllc = (dec.assign < params_net.num_urllc).astype(jnp.float32)
        to_embb = (dec.assign < params_net.num_users).astype(jnp.float32) - to_urllc
        metrics = {
            "iteration": new.iteration,
            "env_steps": new.iteration * self.cfg.steps_per_iteration,
            "episodes": done_count,
            "return": last["control_return"],
            "base_return": last["base_return"],
            "network_return": last["network_return"],
            "episode_length": last["episode_length"],
            "updates_per_episode": last["updates"],
            "delivered_per_episode": last["delivered_updates"],
            "violations": last["violations"],
            "episode_power_w": last["mean_power_w"],
            "power_w": traj["tx_power"].mean(),
            "bs_power_w": traj["bs_power"].mean(),
            "urllc_power_w": (sc_power * to_urllc).sum(-1).mean(),
            "embb_power_w": (sc_power * to_embb).sum(-1).mean(),
            "update_rate": beta.mean(),
            "send_floor": self.send_floor(ts),  # the trigger's warm start this iteration
            "update_price": self.update_price(ts),  # mu1's share in R^0 (its curriculum)
            "delivery_ratio": traj["delivered"].sum() / jnp.maximum(beta.sum(), 1.0),
            "qos_ratio": traj["qos"].mean(),
            "cap_exceeded": traj["cap"].mean(),
            "constraint": traj["constraint"].mean(),
            "state_finite": jnp.isfinite(traj["raw0"]).all().astype(jnp.float32),
            "lambda": lam,
            "contraction_e": e,  # the decrease estimate of this rollout (all forms)
            "lambda_samples": e_count,  # its samples in Lambda
            "violation_rate": violation_rate,  # the share of the rollout's samples in Lambda
            **diag,
        }
        return new, metrics

    # --- the whole run ---
    def run(self, ts: TrainState, num_iterations: int,
            active: jax.Array | None = None) -> tuple[TrainState, dict]:
        """``num_iterations`` iterations as one scan; metrics stacked along axis 0.

        ``active`` (an int32 scalar, traced; not batched under ``vmap``): only the first
        ``active`` iterations run, as a loop with that trip count, and the metrics of the
        rest are zero. So one compiled chunk also runs a run's shorter last chunk (the host
        keeps the first ``active`` rows) instead of compiling a second program for it. (A
        ``cond`` around each iteration of the scan measured 8% slower on Ant.)"""
        if active is None:
            return jax.lax.scan(lambda s, _: self.iteration(s), ts, None,
                                length=num_iterations)
        # One jit object for both uses: eval_shape traces the iteration once and the loop's
        # body reuses that trace (tracing it twice doubled the chunk's tracing time).
        iteration = jax.jit(self.iteration)
        shapes = jax.eval_shape(iteration, ts)[1]
        stacked = jax.tree.map(lambda x: jnp.zeros((num_iterations, *x.shape), x.dtype),
                               shapes)

        def body(i, carry):
            s, out = carry
            s, metrics = iteration(s)
            return s, jax.tree.map(lambda o, m: o.at[i].set(m), out, metrics)

        return jax.lax.fori_loop(0, jnp.minimum(active, num_iterations), body, (ts, stacked))

    def train(self, key: jax.Array, hparams: Weights | None = None):
        """The whole training run, pure: (final TrainState, metrics stacked per iteration)."""
        return self.run(self.init(key, hparams), self.num_iterations)


def make_train(config: TrainConfig | dict) -> Trainer:
    """Builds the trainer; a dict is read as flat ``key=value`` overrides."""
    cfg = config if isinstance(config, TrainConfig) else TrainConfig.from_flat(config)
    env = make_env(cfg.env, **cfg.env_kwargs)
    sizes = NetworkSizes(
        base_obs=env.base_obs_size, control=env.control_size, first_obs=env.first_obs_size,
        num_users=env.num_users, num_subcarriers=env.num_subcarriers,
        channel_features=env.channel_feature_size, num_urllc=env.params.num_urllc,
        inversion_slope=env.inversion_slope,
    )
    return Trainer(cfg=cfg, env=env, agent=CSDACAgent(sizes, cfg.agent))


__all__ = ["Trainer", "TrainState", "make_train"]
