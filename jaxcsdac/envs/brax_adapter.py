"""The ICPS env behind Brax's ``Env`` interface, so that Brax's own PPO and SAC can train
on it as baselines (the paper's Section IV: unconstrained RL).

Brax's learners emit one flat action in [-1, 1]^D, decoded here into the cascade's action:
  a[0] > 0                      -> beta = 1 (always 1 when ``periodic``: a[0] is ignored)
  a[1 : 1+m]                    -> u
  a[1+m : 1+m+J(N+1)] (J, N+1)  -> A = argmax per sub-carrier (N: unassigned)
  a[-J:]                        -> P on the env's log power scale ((a + 1) / 2 in [0, 1])
The reward is R^0 + first_module_weight * R^1 under the reward weights the adapter is
built with (the trainer's mu1..mu3, so that a Brax learner and CSDAC optimize the same
rewards); the observation is the base observation
followed by the first module's. The inner env does not auto-reset: Brax's training
wrappers (``EpisodeWrapper``, ``AutoResetWrapper``) do that. ``done`` is the plant's
termination only: truncation belongs to Brax's ``EpisodeWrapper``, which marks a step
``truncation = 1 - done`` when it reaches its episode length; reporting the ICPS env's own
truncation as done there would make that 0, and Brax's learners would treat every
time-limit step as terminal (no bootstrap).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxcsdac.envs.icps import ICPSAction, ICPSEnv, Weights
from jaxcsdac.envs.mjx_import import quiet_mjx_import
from jaxcsdac.envs.ofdma import power_from_unit

with quiet_mjx_import():  # brax imports mujoco.mjx
    from brax.envs.base import Env, State


def flat_action_size(icps: ICPSEnv) -> int:
    j, n, m = icps.num_subcarriers, icps.num_users, icps.control_size
    return 1 + m + j * (n + 1) + j


def decode_action(icps: ICPSEnv, action: jax.Array, periodic: bool = False) -> ICPSAction:
    """(flat_action_size,) in [-1, 1] -> the cascade's action (the module docstring's map).

    ``periodic``: beta = 1 at every step (the time-triggered learner, as CSDAC's
    ``periodic``), so the learner only chooses u and the downlink."""
    j, n, m = icps.num_subcarriers, icps.num_users, icps.control_size
    logits = action[1 + m: 1 + m + j * (n + 1)].reshape(j, n + 1)
    level = (jnp.clip(action[-j:], -1.0, 1.0) + 1.0) / 2.0
    beta = jnp.ones((), jnp.int32) if periodic else (action[0] > 0).astype(jnp.int32)
    return ICPSAction(
        beta=beta,
        u=jnp.clip(action[1: 1 + m], -1.0, 1.0),
        assign=jnp.argmax(logits, -1).astype(jnp.int32),
        power=power_from_unit(level, icps.params),
    )


class BraxICPSEnv(Env):
    def __init__(self, env: ICPSEnv, weights: Weights, first_module_weight: float = 1.0,
                 periodic: bool = False):
        if env.cfg.auto_reset:
            env = dataclasses.replace(env, cfg=dataclasses.replace(env.cfg, auto_reset=False))
        self.icps = env
        self.weights = weights
        self.first_module_weight = float(first_module_weight)
        self.periodic = bool(periodic)

    @property
    def observation_size(self) -> int:
        return self.icps.base_obs_size + self.icps.first_obs_size

    @property
    def action_size(self) -> int:
        return flat_action_size(self.icps)

    @property
    def backend(self) -> str:
        return "mjx" if self.icps.name == "ant" else "jax"

    def decode(self, action: jax.Array) -> ICPSAction:
        return decode_action(self.icps, action, self.periodic)

    def _obs(self, s) -> jax.Array:
        return jnp.concatenate([s.obs.base, s.obs.first])

    def _metrics(self, s) -> dict:
        info = s.info
        return {"beta": info.beta, "delivered": info.delivered, "tx_power": info.tx_power,
                "constraint": info.constraint, "reward_base": s.reward_base,
                "reward_first": s.reward_first}

    def reset(self, rng: jax.Array) -> State:
        s = self.icps.reset(rng, self.weights)
        zero = jnp.float32(0.0)
        return State(pipeline_state=s, obs=self._obs(s), reward=zero, done=zero,
                     metrics=self._metrics(s), info={})

    def step(self, state: State, action: jax.Array) -> State:
        s = self.icps.step(state.pipeline_state, self.decode(action))
        reward = s.reward_base + self.first_module_weight * s.reward_first
        # Keep the keys wrappers added (Brax's EvalWrapper adds 'reward'): a scan carry.
        metrics = {**state.metrics, **self._metrics(s)}
        return state.replace(pipeline_state=s, obs=self._obs(s), reward=reward,
                             done=s.info.terminated, metrics=metrics)
