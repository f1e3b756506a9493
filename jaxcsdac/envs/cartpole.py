"""Cart-pole (the paper's Section IV-A): Gym CartPole-v1's equations with a continuous force.

The dynamics are gymnasium's ``CartPoleEnv.step`` (Euler integration) term for term, so that
``tests/envs/test_cartpole.py`` can compare them step for step; only the force differs: a
continuous ``u`` in [-1, 1] scaled by ``force_mag`` instead of a bang-bang +-10 N.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxcsdac.config import check_fields, param
from jaxcsdac.envs.plant import PlantStep


@dataclasses.dataclass(frozen=True)
class CartPoleConfig:
    gravity: float = param(9.8, gt=0.0)
    masscart: float = param(1.0, gt=0.0)
    masspole: float = param(0.1, gt=0.0)
    length: float = param(0.5, gt=0.0)  # half the pole's length, as in gymnasium
    force_mag: float = param(10.0, gt=0.0)
    tau: float = param(0.02, gt=0.0)
    theta_threshold: float = param(0.261, gt=0.0)  # rad (the paper's threshold)
    x_threshold: float = param(2.4, gt=0.0)
    # C = max(|x| - constraint_x, 0)
    constraint_x: float = param(1.1, ge=0.0, relation=("<", "x_threshold"))
    init_range: float = param(0.05, gt=0.0)
    # a displaced start (the UUB recovery test): |x0| ~ U[low, high], random sign
    displaced_low: float = param(1.3, ge=0.0, relation=("<=", "displaced_high"))
    displaced_high: float = param(1.9, ge=0.0, relation=("<", "x_threshold"))

    def __post_init__(self):
        check_fields(self)  # the types and the ranges declared above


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
    """C = max(|x| - constraint_x, 0) (the paper's Section IV-A)."""
    return jnp.maximum(jnp.abs(state[0]) - cfg.constraint_x, 0.0)


@dataclasses.dataclass(frozen=True)
class CartPole:
    """The cart-pole plant; its state is the (4,) vector itself."""

    cfg: CartPoleConfig = CartPoleConfig()
    name: str = "cartpole"
    obs_size: int = 4
    action_size: int = 1

    def reset(self, key: jax.Array, displaced: bool | jax.Array = False
              ) -> tuple[jax.Array, jax.Array]:
        """Gym's reset, U(-init_range, init_range)^4; ``displaced`` (a bool, traced or not)
        moves the cart to |x0| ~ U[displaced_low, displaced_high] with a random sign,
        outside the bound |x| <= constraint_x, the rest of the state as Gym's."""
        r = self.cfg.init_range
        state = jax.random.uniform(key, (4,), jnp.float32, -r, r)
        if displaced is not False:
            k_mag, k_sign = jax.random.split(jax.random.fold_in(key, 1))
            mag = jax.random.uniform(k_mag, (), jnp.float32, self.cfg.displaced_low,
                                     self.cfg.displaced_high)
            x0 = jnp.where(jax.random.bernoulli(k_sign), mag, -mag)
            state = jnp.where(displaced, state.at[0].set(x0), state)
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
            speed=nxt[1],
        )
