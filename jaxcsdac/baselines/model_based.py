"""The model-based disjoint baseline for cart-pole (the paper's comparison in Section IV-A,
Luo et al. 2019 + Kai et al. 2019): three designs made separately and run together.

* control: LQR on the cart-pole linearized at its own tau (``lqr``), u = clip(-K x /
  force_mag, -1, 1);
* event trigger: Luo's periodic rule (``etc``), beta = 1 when ||x - x_s|| > sigma ||x||,
  x_s the state at the last delivered update;
* downlink: minimum-power assignment and powers under the rate constraints
  (``allocation``), the URLLC user served when beta = 1, with the current channel gains
  known exactly (the paper's CVX design assumes the same).

The rule needs x_s, which ``ICPSState`` does not carry (it holds the input, not the state it
was computed at). ``ETCEnv`` wraps the env so that its state carries x_s next to the env's,
and ``run_model_based_episodes`` hands that env to ``evaluate.run_episodes``: the same
scan, the same per-episode metrics and trace as every other policy, x_s in the scan carry.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct

from jaxcsdac.baselines.etc import ETCConfig, etc_trigger, last_sent
from jaxcsdac.baselines.lqr import LQRConfig, lqr_gain, lqr_input
from jaxcsdac.config import ConfigError
from jaxcsdac.envs import ICPSAction, ICPSEnv, Weights
from jaxcsdac.envs.allocation import AllocationConfig, allocate
from jaxcsdac.envs.icps import ICPSState
from jaxcsdac.envs.ofdma import channel_gains
from jaxcsdac.evaluate import run_episodes


@struct.dataclass
class ETCState:
    """env: the wrapped ``ICPSState``; x_sent: (obs_size,) the plant state at the last
    delivered update (zeros before the first: the actuator then holds u = 0 = -K 0).

    The properties are the fields ``evaluate.run_episodes`` and
    ``train.loop.episode_increments`` read of a state."""

    env: ICPSState
    x_sent: jax.Array

    @property
    def info(self):
        return self.env.info

    @property
    def done(self) -> jax.Array:
        return self.env.done

    @property
    def channel(self):
        return self.env.channel

    @property
    def reward_base(self) -> jax.Array:
        return self.env.reward_base

    @property
    def reward_first(self) -> jax.Array:
        return self.env.reward_first


@dataclasses.dataclass(frozen=True, eq=False)
class ETCEnv:
    """An ``ICPSEnv`` whose state also remembers x_s; ``reset``/``step`` as the env's."""

    env: ICPSEnv

    @property
    def plant(self):
        return self.env.plant

    @property
    def episode_length(self) -> int:
        return self.env.episode_length

    @property
    def params(self):
        return self.env.params

    @property
    def num_users(self) -> int:
        return self.env.num_users

    def reset(self, key: jax.Array, weights: Weights,
              displaced: bool | jax.Array | None = None) -> ETCState:
        s = self.env.reset(key, weights, displaced=displaced)
        return ETCState(env=s, x_sent=jnp.zeros_like(s.plant_obs))

    def step(self, state: ETCState, action: ICPSAction) -> ETCState:
        nxt = self.env.step(state.env, action)
        x_sent = last_sent(state.x_sent, state.env.plant_obs, nxt.info.delivered)
        # An auto-reset starts a fresh episode: nothing delivered in it yet.
        x_sent = jnp.where(nxt.done > 0, jnp.zeros_like(x_sent), x_sent)
        return ETCState(env=nxt, x_sent=x_sent)


def _check_cartpole(env: ICPSEnv) -> None:
    if env.name != "cartpole":
        raise ConfigError(f"env: the model-based baseline is for cartpole, got {env.name!r}")


def model_based_gain(env: ICPSEnv, cfg: LQRConfig | None = None) -> jax.Array:
    """K (1, 4) float32, newtons per state unit, for the env's cart-pole (cfg None: the
    default ``LQRConfig``)."""
    _check_cartpole(env)
    return jnp.asarray(lqr_gain(env.plant.cfg, cfg), jnp.float32)


def model_based_policy(env: ICPSEnv, k: jax.Array, sigma: float,
                       allocation: AllocationConfig | None = None
                       ) -> Callable[[ETCState, jax.Array], ICPSAction]:
    """The baseline's action from an ``ETCState`` (the key is unused: it is deterministic).

    k: (1, 4) LQR gain in newtons (``model_based_gain``); sigma: the ETC threshold;
    allocation: None, the default ``AllocationConfig``."""
    _check_cartpole(env)
    sigma = ETCConfig(sigma=sigma).sigma  # validated before tracing
    allocation = AllocationConfig() if allocation is None else allocation
    k = jnp.asarray(k, jnp.float32)
    force_mag, params = env.plant.cfg.force_mag, env.params

    def policy(state: ETCState, key: jax.Array) -> ICPSAction:
        del key
        x = state.env.plant_obs
        beta = etc_trigger(x, state.x_sent, sigma)
        alloc = allocate(channel_gains(state.env.channel, params), beta, params, allocation)
        return ICPSAction(beta=beta, u=lqr_input(x, k, force_mag), assign=alloc.assign,
                          power=alloc.power)

    return policy


def run_model_based_episodes(env: ICPSEnv, key: jax.Array, episodes: int, sigma: float,
                             weights: Weights, k: jax.Array | None = None,
                             allocation: AllocationConfig | None = None,
                             displaced: bool = False):
    """``episodes`` test episodes of the baseline; outputs exactly ``evaluate.run_episodes``'
    (per-episode metrics {name: (E,)}, per-step trace {name: (E, T, ...)}); ``displaced``:
    the UUB recovery test's displaced starts, as ``run_episodes``'.

    k: (1, 4) LQR gain; None: ``model_based_gain(env)`` with the default ``LQRConfig``."""

    k = model_based_gain(env) if k is None else k
    policy = model_based_policy(env, k, sigma, allocation)
    return run_episodes(ETCEnv(env), policy, key, episodes, weights, displaced)
