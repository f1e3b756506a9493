"""The periodic event-triggered rule of Luo et al. 2019 (the paper's model-based baseline,
Section IV-A).

Every control step (the period is the env's tau) the controller compares the plant state
x[k] with x_s, the state at which the actuator's held input was computed (the state at the
last *delivered* update), and transmits (beta = 1) when

    ||x[k] - x_s|| > sigma ||x[k]||        (Euclidean norms of the raw plant state).

A relative threshold: near the equilibrium the rule still fires, at a rate set by sigma and
by how fast the closed loop moves. Before any delivery the actuator holds u = 0, which is the
LQR input at x = 0: x_s starts at 0, so the first step of an episode always transmits.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxcsdac.config import check_fields, check_range


@dataclasses.dataclass(frozen=True)
class ETCConfig:
    """sigma in [0, 1): 0 transmits whenever the state moved at all (about every step); the
    larger, the fewer updates. At sigma >= 1 the first update (from x_s = 0) never fires.

    Measured on the default cart-pole with the default LQR (300-step episodes): about 120
    updates per episode at sigma 0.05, 43 at 0.2, 40 at 0.5; past about 0.3 the loop is
    poorly damped and updates come in bursts, and near 0.8 the pole falls."""

    sigma: float = 0.2

    def __post_init__(self):
        check_fields(self)
        check_range("sigma", self.sigma, 0.0, 1.0, high_open=True)


def etc_trigger(x: jax.Array, x_sent: jax.Array, sigma: float | jax.Array) -> jax.Array:
    """beta[k], int32 (): 1 when ||x - x_sent|| > sigma ||x||. x, x_sent: (n,)."""
    err = jnp.linalg.norm(x - x_sent)
    return (err > sigma * jnp.linalg.norm(x)).astype(jnp.int32)


def last_sent(x_sent: jax.Array, x: jax.Array, delivered: jax.Array) -> jax.Array:
    """x_s after step k: x[k] if its update was delivered, else unchanged (a lost update
    leaves the actuator on the input computed at the old x_s). x_sent, x: (n,)."""
    return jnp.where(delivered > 0, x, x_sent)
