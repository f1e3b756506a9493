"""Cart-pole (SPEC §3.2): Gym CartPole-v1's equations with a continuous force.

The dynamics are gymnasium's ``CartPoleEnv.step`` (Euler integration) term for term, so that
``tests/envs/test_cartpole.py`` can compare them step for step; only the force differs: a
continuous ``u`` in [-1, 1] scaled by ``force_mag`` instead of a bang-bang +-10 N.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxcsdac.config import ConfigError, check_fields, check_range
from jaxcsdac.envs.plant import PlantStep


@dataclasses.dataclass(frozen=True)
class CartPoleConfig:
    gravity: float = 9.8
    masscart: float = 1.0
    masspole: float = 0.1
    length: float = 0.5  # half the pole's length, as in gymnasium
    force_mag: float = 10.0
    tau: float = 0.02
    theta_threshold: float = 0.261  # rad (the paper's threshold)
    x_threshold: float = 2.4
    constraint_x: float = 1.1  # C = max(|x| - constraint_x, 0)
    init_range: float = 0.05

    def __post_init__(self):
        check_fields(self)
        for name in ("gravity", "masscart", "masspole", "length", "force_mag", "tau",
                     "theta_threshold", "x_threshold", "init_range"):
            check_range(name, getattr(self, name), 0.0, low_open=True)
        check_range("constraint_x", self.constraint_x, 0.0)
        if self.constraint_x >= self.x_threshold:
            raise ConfigError(
                f"constraint_x: must be below x_threshold ({self.x_threshold}), "
                f"got {self.constraint_x}"
            )


def cartpole_dynamics(
    state: jax.Array, force: jax.Array, cfg: CartPoleConfig = CartPoleConfig()
) -> jax.Array:
    """One Euler step of tau seconds.

    Args:
      state: (4,) [x, x_dot, theta, theta_dot].
      force: scalar force on the cart in newtons.
    Returns:
      (4,) the next state.
    """
    x, x_dot, theta, theta_dot = state[0], state[1], state[2], state[3]
    total_mass = cfg.masspole + cfg.masscart
    polemass_length = cfg.masspole * cfg.length
    costheta = jnp.cos(theta)
    sintheta = jnp.sin(theta)
    temp = (force + polemass_length * theta_dot**2 * sintheta) / total_mass
    thetaacc = (cfg.gravity * sintheta - costheta * temp) / (
        cfg.length * (4.0 / 3.0 - cfg.masspole * costheta**2 / total_mass)
    )
    xacc = temp - polemass_length * thetaacc * costheta / total_mass
    x = x + cfg.tau * x_dot
    x_dot = x_dot + cfg.tau * xacc
    theta = theta + cfg.tau * theta_dot
    theta_dot = theta_dot + cfg.tau * thetaacc
    return jnp.stack([x, x_dot, theta, theta_dot])


def cartpole_terminated(state: jax.Array, cfg: CartPoleConfig = CartPoleConfig()) -> jax.Array:
    """1.0 when the pole fell past theta_threshold or the cart left |x| <= x_threshold."""
    out = (jnp.abs(state[0]) > cfg.x_threshold) | (jnp.abs(state[2]) > cfg.theta_threshold)
    return out.astype(jnp.float32)


def cartpole_constraint(state: jax.Array, cfg: CartPoleConfig = CartPoleConfig()) -> jax.Array:
    """C = max(|x| - constraint_x, 0) (SPEC §3.2)."""
    return jnp.maximum(jnp.abs(state[0]) - cfg.constraint_x, 0.0)


@dataclasses.dataclass(frozen=True)
class CartPole:
    """The cart-pole plant; its state is the (4,) vector itself."""

    cfg: CartPoleConfig = CartPoleConfig()
    name: str = "cartpole"
    obs_size: int = 4
    action_size: int = 1

    def reset(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        r = self.cfg.init_range
        state = jax.random.uniform(key, (4,), jnp.float32, -r, r)
        return state, state

    def step(self, state: jax.Array, u: jax.Array) -> PlantStep:
        force = self.cfg.force_mag * jnp.clip(u[0], -1.0, 1.0)
        nxt = cartpole_dynamics(state, force, self.cfg)
        return PlantStep(
            state=nxt,
            obs=nxt,
            reward=jnp.float32(1.0),  # Gym's +1 per step, the terminal step included
            terminated=cartpole_terminated(nxt, self.cfg),
            constraint=cartpole_constraint(nxt, self.cfg),
        )
