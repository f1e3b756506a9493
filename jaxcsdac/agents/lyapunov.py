"""The stability machinery of Section III-A: Gamma_C's regression (eq. upsilon), the
decrease term Delta of Theorem 1 (eq. stability) and lambda's dual step (eq. lambda)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxcsdac.agents.ppo import masked_mean


def replay_mask(in_lambda: jax.Array, episode_ends: jax.Array) -> jax.Array:
    """D^Lambda of Algorithm 1: the samples up to the last in-Lambda step of each episode.

    in_lambda, episode_ends: (T, B). A reverse scan marks step t when some step t' >= t of
    the same episode (within this rollout) is in Lambda.
    """

    def body(seen_later, xs):
        inside, end = xs
        seen = jnp.maximum(inside, seen_later * (1.0 - end))
        return seen, seen

    _, mask = jax.lax.scan(
        body, jnp.zeros_like(in_lambda[0]), (in_lambda, episode_ends), reverse=True
    )
    return mask


def lyapunov_loss(gamma_sa: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """L(upsilon) = mean over Lambda of 1/2 (Gamma_C(s, a) - C(s, a))^2."""
    err = gamma_sa - jax.lax.stop_gradient(target)
    return masked_mean(0.5 * err * err, mask)


def stability_delta(
    gamma_next: jax.Array,
    gamma_now: jax.Array,
    c_now: jax.Array,
    in_next: jax.Array,
    in_now: jax.Array,
    alpha3: float,
    mask: jax.Array,
) -> jax.Array:
    """Delta = mean_D [Gamma_C(s',a') I(s') - (Gamma_C(s,a) - alpha3 C(s)) I(s)].

    Theorem 1 asks Delta < 0. ``gamma_next`` should carry the actors' gradient (a' drawn
    from the current policies); ``gamma_now`` and ``c_now`` are data.
    """
    term = gamma_next * in_next - (gamma_now - alpha3 * c_now) * in_now
    return masked_mean(term, mask)


def lambda_step(
    log_lambda: jax.Array, delta: jax.Array, lr: float, lambda_max: float
) -> jax.Array:
    """Dual ascent on lambda * Delta in log space: lambda rises while Delta > 0 (the
    decrease condition is violated) and falls while it holds; lambda stays in (0, max]."""
    log_max = jnp.log(jnp.float32(lambda_max))
    return jnp.clip(log_lambda + lr * jax.lax.stop_gradient(delta), -20.0, log_max)
