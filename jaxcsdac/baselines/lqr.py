"""LQR for the cart-pole, the controller of the model-based disjoint baseline (the paper's
Section IV-A).

We linearize **this project's** cart-pole (``cartpole_dynamics``: Gym's equations, Euler
step tau = 0.02 s, masses from ``CartPoleConfig``) at its upright equilibrium, rather than use
the paper's linear model (eq. pl2, Shi 2009's plant at a 0.1 s sample time). The learners
(CSDAC, the periodic baseline) control this plant at this tau; a controller designed for
another plant's model would make the comparison one of models, not of methods. Same plant,
same sample time: a fair comparison.

Everything here is numpy float64 and runs once, at construction; the jitted path sees only
the gain K.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxcsdac.config import ConfigError, check_fields, check_positive_int, check_range
from jaxcsdac.envs.cartpole import CartPoleConfig, cartpole_dynamics


@dataclasses.dataclass(frozen=True)
class LQRConfig:
    """Cost sum_k x' Q x + r F^2, Q = diag(q_x, q_x_dot, q_theta, q_theta_dot), F in newtons.

    The defaults weight the pole angle most (the episode ends at |theta| > 0.261 rad) and
    r so that the initial offsets of Gym's reset (|x_i| <= 0.05) ask for forces well inside
    force_mag, so that saturation (u clipped to [-1, 1]) rarely binds.
    """

    q_x: float = 1.0
    q_x_dot: float = 1.0
    q_theta: float = 10.0
    q_theta_dot: float = 1.0
    r: float = 0.1
    dare_iterations: int = 60  # doubling steps; each squares the contraction (converges in ~10)

    def __post_init__(self):
        check_fields(self)
        for name in ("q_x", "q_x_dot", "q_theta", "q_theta_dot"):
            check_range(name, getattr(self, name), 0.0)
        check_range("r", self.r, 0.0, low_open=True)
        check_positive_int("dare_iterations", self.dare_iterations)

    @property
    def q(self) -> np.ndarray:
        """(4, 4) state weight."""
        return np.diag([self.q_x, self.q_x_dot, self.q_theta, self.q_theta_dot])

    @property
    def r_matrix(self) -> np.ndarray:
        """(1, 1) input weight, per newton squared."""
        return np.array([[self.r]])


def linearize(cfg: CartPoleConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Discrete-time (A, B) of one Euler step at the upright equilibrium (x = 0, F = 0).

    The Jacobians of ``cartpole_dynamics`` itself (forward-mode AD, exact up to float32), so
    that the model is the plant's code, not a re-derivation of it.

    Returns:
      A: (4, 4) and B: (4, 1), float64; x[k+1] ~ A x[k] + B F[k], F in newtons.
    """
    cfg = CartPoleConfig() if cfg is None else cfg
    x0, f0 = jnp.zeros((4,), jnp.float32), jnp.float32(0.0)
    a, b = jax.jacfwd(cartpole_dynamics, argnums=(0, 1))(x0, f0, cfg)
    return np.asarray(a, np.float64), np.asarray(b, np.float64).reshape(4, 1)


def solve_dare(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray,
               iterations: int = 60) -> np.ndarray:
    """The stabilizing solution X of X = A'XA - A'XB (R + B'XB)^-1 B'XA + Q.

    Structure-preserving doubling (Chu et al. 2005) in numpy, so that the package needs no
    scipy at run time (scipy is a test dependency; the tests check against
    ``scipy.linalg.solve_discrete_are``). Assumes (A, B) stabilizable, (A, Q^1/2) detectable.

    Args: a (n, n), b (n, m), q (n, n) symmetric >= 0, r (m, m) symmetric > 0.
    Returns: X (n, n) symmetric.
    """
    n = a.shape[0]
    eye = np.eye(n)
    ak, gk, hk = a.copy(), b @ np.linalg.solve(r, b.T), q.copy()
    for _ in range(iterations):
        w = np.linalg.inv(eye + gk @ hk)
        a_next = ak @ w @ ak
        g_next = gk + ak @ w @ gk @ ak.T
        h_next = hk + ak.T @ hk @ w @ ak
        done = np.allclose(h_next, hk, rtol=1e-13, atol=1e-14)
        ak, gk, hk = a_next, g_next, h_next
        if done:
            break
    x = 0.5 * (hk + hk.T)
    if not np.all(np.isfinite(x)):
        raise ConfigError("lqr: the Riccati iteration diverged; is (A, B) stabilizable?")
    return x


def dlqr(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray,
         iterations: int = 60) -> np.ndarray:
    """Discrete LQR gain K (m, n): F = -K x minimizes sum x'Qx + F'RF."""
    x = solve_dare(a, b, q, r, iterations)
    return np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a)


def lqr_gain(plant: CartPoleConfig | None = None, cfg: LQRConfig | None = None
             ) -> np.ndarray:
    """K (1, 4) in newtons per state unit for the linearized cart-pole: F = -K x.

    The env's input is u = F / force_mag in [-1, 1] (``lqr_input``). None: the defaults.
    """
    cfg = LQRConfig() if cfg is None else cfg
    a, b = linearize(plant)
    k = dlqr(a, b, cfg.q, cfg.r_matrix, cfg.dare_iterations)
    rho = spectral_radius(a - b @ k)
    if not rho < 1.0:
        raise ConfigError(f"lqr: the gain does not stabilize the model (spectral radius {rho})")
    return k


def spectral_radius(m: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(m))))


def lqr_input(x: jax.Array, k: jax.Array, force_mag: float) -> jax.Array:
    """The env's input u = clip(-K x / force_mag, -1, 1), (m,), from the state x (4,)."""
    return jnp.clip(-(k @ x) / force_mag, -1.0, 1.0)
