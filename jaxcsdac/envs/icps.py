"""The fused ICPS environment: plant + event trigger + OFDMA downlink (the paper's Section II-A).

One control step k, in the cascade's order:
  1. the base module chose beta[k] and u[k], the first module A[k] and P[k] (an ICPSAction);
  2. the downlink gives each user its rate; the update is *delivered* when beta[k] = 1 and
     every URLLC user's rate carries the control packet (C6), or whenever beta[k] = 1 if
     ``drop_on_outage`` is false;
  3. zero-order hold: the actuator applies u[k] if delivered, else keeps what it held (the
     input last delivered, or the ``u_hold`` that came with it);
  4. the plant steps; the eMBB users move.

The env is MuJoCo-Playground-shaped: ``reset(key, weights) -> ICPSState`` and
``step(state, action) -> ICPSState``, the state carrying obs, rewards, done and info. It
auto-resets: when an episode ends (termination, or truncation at ``episode_length``) the
returned state is a fresh episode's, and ``info`` describes the step that ended.
The weights mu1..mu3 travel in the state (traced), so a grid can vmap over them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxcsdac.config import check_fields, param
from jaxcsdac.envs import ofdma
from jaxcsdac.envs.plant import Plant

# The first obs' gain feature per user: (10 log10(g / N0) - 40 dB) / 20 dB, O(1) over the
# cell (g the channel's power gain, N0 the noise power).
GAIN_FEATURE_OFFSET_DB = 40.0
GAIN_FEATURE_DB = 20.0


@struct.dataclass
class Weights:
    """The reward weights, float32 scalars: mu1 per update, mu2 power-cap penalty, mu3 QoS."""

    mu1: jax.Array
    mu2: jax.Array
    mu3: jax.Array

    @classmethod
    def create(cls, mu1: float, mu2: float, mu3: float) -> Weights:
        f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        return cls(mu1=f(mu1), mu2=f(mu2), mu3=f(mu3))


@struct.dataclass
class ICPSAction:
    """beta: int32 () in {0, 1}; u: (m,) in [-1, 1]; assign: int32 (J,) in [0, N] (N: none);
    power: (J,) watts; u_hold: (m,) what the actuator keeps after a delivered u (applied
    from the next step until the next delivery), None: u itself (the paper's ZOH)."""

    beta: jax.Array
    u: jax.Array
    assign: jax.Array
    power: jax.Array
    u_hold: jax.Array | None = None


@struct.dataclass
class ICPSObs:
    """base: s^0 = (plant obs, beta[k-1], u_held), (base_size,); u_held is what the actuator
    applies at beta = 0 (u_applied[k-1] under the paper's ZOH).
    first: s^1 without beta[k] = (s^N[k-1], onehot A[k-1], channel features), (first_size,).
    The first module appends beta[k] itself (``agents.csdac.cascade_first_obs``): it is the
    base module's decision of the same step, which the env cannot know when it emits the
    observation."""

    base: jax.Array
    first: jax.Array


@struct.dataclass
class StepInfo:
    """What a trainer and an evaluator need of the step that produced a state (scalars are
    float32): beta, delivered, u_applied (m,), tx_power sum a p (W), total_power P_total (W),
    cap_exceeded, user_rate (N,), qos (N,), constraint C, speed (the plant's forward speed),
    control_reward R^ctrl, terminated,
    truncated, episode_step (steps of the episode so far, this one included), final_base_obs
    (the base obs reached before any auto-reset, for bootstrapping at truncation)."""

    beta: jax.Array
    delivered: jax.Array
    u_applied: jax.Array
    tx_power: jax.Array
    total_power: jax.Array
    cap_exceeded: jax.Array
    user_rate: jax.Array
    qos: jax.Array
    constraint: jax.Array
    speed: jax.Array
    control_reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    episode_step: jax.Array
    final_base_obs: jax.Array


@struct.dataclass
class ICPSState:
    """plant: the plant's pytree; channel: distances and fading; prev_beta, u_held (m,),
    prev_assign (J,), qos (N,): the memory of step k-1; t: steps into the episode;
    reward_base R^0 and reward_first R^1 of the last step; done = terminated or truncated."""

    plant: Any
    plant_obs: jax.Array
    channel: ofdma.ChannelState
    prev_beta: jax.Array
    u_held: jax.Array
    prev_assign: jax.Array
    qos: jax.Array
    t: jax.Array
    key: jax.Array
    weights: Weights
    obs: ICPSObs
    reward_base: jax.Array
    reward_first: jax.Array
    done: jax.Array
    info: StepInfo


@dataclasses.dataclass(frozen=True)
class ICPSConfig:
    episode_length: int = param(300, ge=1)
    drop_on_outage: bool = True
    paper_obs: bool = False  # true: the first module sees no channel gains (the paper's S^1)
    auto_reset: bool = True
    # the share of episodes (training resets included) that start displaced outside the
    # bound (the plant's displaced reset; LAC trains from wide initial states)
    displaced_fraction: float = param(0.0, ge=0.0, le=1.0)
    # reward shaping for a steadier gait: R^0 also pays this weight x (v[k] - v[k-1])^2,
    # the change of the plant's forward speed between control steps (not on an episode's
    # first step). Only R^0 changes: the control return, C and the tests' metrics do not.
    speed_steadiness: float = param(0.0, ge=0.0)

    def __post_init__(self):
        check_fields(self)  # the types and the ranges declared above


def _reset_where_done(env, done, k_reset, weights, key, nxt):
    """The auto-reset of one env: a fresh episode's state where ``done``, else ``nxt``."""
    fresh = env.reset(k_reset, weights).replace(key=key)
    return jax.tree.map(lambda a, b: jnp.where(done > 0, a, b).astype(b.dtype), fresh, nxt)


def _auto_reset(env, done, k_reset, weights, key, nxt):
    """``_reset_where_done`` whose vmapped form skips the reset when no env of the batch is
    done. Under ``vmap`` a ``lax.cond`` on a per-env predicate becomes a select that computes
    both branches, so a plain auto-reset computes a fresh episode for every env at every
    step. Here the batched rule computes them (all, vmapped, then the same per-env select)
    only behind one ``lax.cond`` on ``any(done)`` of the batch: the numbers are bit for bit
    those of the plain select; the work is skipped on steps where no episode ended."""

    @jax.custom_batching.custom_vmap
    def f(done, k_reset, weights, key, nxt):
        return _reset_where_done(env, done, k_reset, weights, key, nxt)

    @f.def_vmap
    def rule(axis_size, in_batched, done, k_reset, weights, key, nxt):
        args = (done, k_reset, weights, key, nxt)
        args = jax.tree.map(
            lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)),
            args, tuple(in_batched))
        batched = jax.vmap(lambda *a: _reset_where_done(env, *a))
        out = jax.lax.cond(jnp.any(args[0] > 0), lambda a: batched(*a), lambda a: a[-1], args)
        return out, jax.tree.map(lambda _: True, out)

    return f(done, k_reset, weights, key, nxt)


@dataclasses.dataclass(frozen=True, eq=False)
class ICPSEnv:
    """Plant + event trigger + downlink; see the module docstring."""

    plant: Plant
    network: ofdma.NetworkConfig
    cfg: ICPSConfig

    def __post_init__(self):
        object.__setattr__(self, "params", ofdma.NetworkParams.from_config(self.network))

    # --- sizes the agent sees ---
    @property
    def name(self) -> str:
        return self.plant.name

    @property
    def control_size(self) -> int:
        return self.plant.action_size

    @property
    def num_users(self) -> int:
        return self.params.num_users

    @property
    def num_subcarriers(self) -> int:
        return self.params.num_subcarriers

    @property
    def base_obs_size(self) -> int:
        return self.plant.obs_size + 1 + self.plant.action_size

    @property
    def first_obs_size(self) -> int:
        """Size of ``ICPSObs.first``; the first module's input is one more (beta[k])."""
        n, j = self.num_users, self.num_subcarriers
        return n + j * (n + 1) + self.channel_feature_size

    @property
    def channel_feature_size(self) -> int:
        """The first obs' last entries: one gain feature per user, per (user, sub-carrier)
        pair under fading (user-major), or none (``paper_obs``)."""
        if self.cfg.paper_obs:
            return 0
        n, j = self.num_users, self.num_subcarriers
        return n * j if self.params.rayleigh_fading else n

    @property
    def inversion_slope(self) -> float:
        """The change of the unit power level (``ofdma.power_from_unit``) that keeps a
        sub-carrier's SNR constant when its user's gain feature rises by one: channel
        inversion's slope, GAIN_FEATURE_DB over the power range in dB (0 without features)."""
        if self.channel_feature_size == 0:
            return 0.0
        p = self.params
        return GAIN_FEATURE_DB / (10.0 * math.log10(p.max_power_w / p.min_power_w))

    @property
    def episode_length(self) -> int:
        return self.cfg.episode_length

    # --- observations ---
    def _channel_features(self, channel: ofdma.ChannelState) -> jax.Array:
        if self.cfg.paper_obs:
            return jnp.zeros((0,), jnp.float32)
        g = ofdma.channel_gains(channel, self.params)
        if not self.params.rayleigh_fading:
            g = g[:, 0]
        # log10 of the SNR per watt: ~3 (50 m) to ~5 (10 m); scaled to O(1).
        bels = jnp.log10(g.reshape(-1) / self.params.noise_w)
        return (bels - GAIN_FEATURE_OFFSET_DB / 10.0) / (GAIN_FEATURE_DB / 10.0)

    def _observe(self, plant_obs, prev_beta, u_held, qos, prev_assign, channel) -> ICPSObs:
        base = jnp.concatenate([plant_obs, prev_beta[None], u_held])
        onehot = jax.nn.one_hot(prev_assign, self.num_users + 1, dtype=jnp.float32)
        first = jnp.concatenate([qos, onehot.reshape(-1), self._channel_features(channel)])
        return ICPSObs(base=base.astype(jnp.float32), first=first.astype(jnp.float32))

    # --- reset / step ---
    def reset(self, key: jax.Array, weights: Weights,
              displaced: bool | jax.Array | None = None) -> ICPSState:
        """A fresh episode under the reward weights ``weights`` (the trainer owns them; the
        env keeps none). ``displaced``: start outside the bound (True), inside (False), or
        None: displaced with probability ``displaced_fraction``."""
        key, k_plant, k_chan = jax.random.split(key, 3)
        if displaced is None:
            frac = self.cfg.displaced_fraction
            displaced = (False if frac == 0.0
                         else jax.random.bernoulli(jax.random.fold_in(k_chan, 7), frac))
        plant_state, plant_obs = self.plant.reset(k_plant, displaced)
        channel = ofdma.channel_reset(k_chan, self.params)
        m, n, j = self.control_size, self.num_users, self.num_subcarriers
        prev_beta = jnp.float32(0.0)
        u_held = jnp.zeros((m,), jnp.float32)
        prev_assign = jnp.full((j,), n, jnp.int32)
        qos = jnp.zeros((n,), jnp.float32)
        obs = self._observe(plant_obs, prev_beta, u_held, qos, prev_assign, channel)
        zero = jnp.float32(0.0)
        info = StepInfo(
            beta=zero, delivered=zero, u_applied=u_held, tx_power=zero, total_power=zero,
            cap_exceeded=zero, user_rate=jnp.zeros((n,), jnp.float32), qos=qos,
            constraint=zero, speed=zero, control_reward=zero, terminated=zero, truncated=zero,
            episode_step=jnp.int32(0), final_base_obs=obs.base,
        )
        return ICPSState(
            plant=plant_state, plant_obs=plant_obs, channel=channel, prev_beta=prev_beta,
            u_held=u_held, prev_assign=prev_assign, qos=qos, t=jnp.int32(0), key=key,
            weights=weights, obs=obs, reward_base=zero, reward_first=zero, done=zero,
            info=info,
        )

    def step(self, state: ICPSState, action: ICPSAction) -> ICPSState:
        params, w = self.params, state.weights
        key, k_chan, k_reset = jax.random.split(state.key, 3)
        beta = jnp.asarray(action.beta, jnp.float32)
        gains = ofdma.channel_gains(state.channel, params)
        link = ofdma.downlink(action.assign, action.power, beta, gains, params)
        if self.cfg.drop_on_outage:
            delivered = beta * ofdma.urllc_delivered(link, params)
        else:
            delivered = beta
        u_applied = jnp.where(delivered > 0, jnp.clip(action.u, -1.0, 1.0), state.u_held)
        u_next = u_applied if action.u_hold is None else jnp.where(
            delivered > 0, jnp.clip(action.u_hold, -1.0, 1.0), state.u_held)
        ps = self.plant.step(state.plant, u_applied)

        t = state.t + 1
        terminated = ps.terminated
        truncated = jnp.where(t >= self.cfg.episode_length, 1.0 - terminated, 0.0)
        done = jnp.maximum(terminated, truncated)
        channel = ofdma.channel_step(state.channel, k_chan, params)
        assign = jnp.asarray(action.assign, jnp.int32)
        obs = self._observe(ps.obs, beta, u_next, link.qos, assign, channel)

        nxt = state.replace(
            plant=ps.state, plant_obs=ps.obs, channel=channel, prev_beta=beta,
            u_held=u_next, prev_assign=assign, qos=link.qos, t=t, key=key, obs=obs,
        )
        if self.cfg.auto_reset:
            nxt = _auto_reset(self, done, k_reset, w, key, nxt)

        info = StepInfo(
            beta=beta, delivered=delivered, u_applied=u_applied, tx_power=link.tx_power,
            total_power=link.total_power, cap_exceeded=link.cap_exceeded,
            user_rate=link.user_rate, qos=link.qos, constraint=ps.constraint, speed=ps.speed,
            control_reward=ps.reward, terminated=terminated, truncated=truncated,
            episode_step=t, final_base_obs=obs.base,
        )
        reward_base = ps.reward - w.mu1 * beta
        if self.cfg.speed_steadiness > 0.0:
            # state.info.speed is v[k-1]; t = 0 at a fresh episode, where there is none
            dv = jnp.where(state.t > 0, ps.speed - state.info.speed, 0.0)
            reward_base = reward_base - self.cfg.speed_steadiness * jnp.square(dv)
        return nxt.replace(
            reward_base=reward_base,
            reward_first=ofdma.network_reward(link, w.mu2, w.mu3, params),
            done=done,
            info=info,
        )

    def random_action(self, key: jax.Array) -> ICPSAction:
        """A uniformly random valid action (power log-uniform between floor and cap)."""
        kb, ku, ka, kp = jax.random.split(key, 4)
        j = self.num_subcarriers
        return ICPSAction(
            beta=jax.random.bernoulli(kb).astype(jnp.int32),
            u=jax.random.uniform(ku, (self.control_size,), jnp.float32, -1.0, 1.0),
            assign=jax.random.randint(ka, (j,), 0, self.num_users + 1, jnp.int32),
            power=ofdma.power_from_unit(jax.random.uniform(kp, (j,)), self.params),
        )
