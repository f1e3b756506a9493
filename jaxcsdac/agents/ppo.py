"""PPO's pieces shared by all four actors: log-probabilities, GAE, the clipped surrogate
(eqs. objective func1/func2 without their lambda term) and the value loss
(eq. objective_omaga)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_LOG_2PI = math.log(2.0 * math.pi)


def gaussian_log_prob(x: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Element-wise log N(x; mean, exp(log_std)^2), no sum over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return -0.5 * (z * z + _LOG_2PI) - log_std


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Element-wise entropy of a Gaussian."""
    return 0.5 * (1.0 + _LOG_2PI) + log_std


def categorical_log_prob(logits: jax.Array, index: jax.Array) -> jax.Array:
    """log softmax(logits)[index] over the last axis; ``index`` has logits' leading shape."""
    logp = jax.nn.log_softmax(logits)
    return jnp.take_along_axis(logp, index[..., None], axis=-1)[..., 0]


def categorical_entropy(logits: jax.Array) -> jax.Array:
    logp = jax.nn.log_softmax(logits)
    return -(jnp.exp(logp) * logp).sum(-1)


def gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminations: jax.Array,
    episode_ends: jax.Array,
    gamma: float,
    lam: float,
) -> tuple[jax.Array, jax.Array]:
    """Generalized advantage estimation (eq. advantag_0) by a reverse ``lax.scan``.

    All inputs are (T, ...) with time leading. ``next_values[t]`` is V(s_{t+1}), the state
    the step reached before any auto-reset; a termination zeroes it, and an episode end
    (termination or truncation) stops the advantage from flowing back across it.
    Returns (advantages, value targets = advantages + values).
    """
    deltas = rewards + gamma * (1.0 - terminations) * next_values - values

    def body(acc, xs):
        delta, end = xs
        acc = delta + gamma * lam * (1.0 - end) * acc
        return acc, acc

    _, adv = jax.lax.scan(
        body, jnp.zeros_like(deltas[0]), (deltas, episode_ends), reverse=True
    )
    return adv, adv + values


def td_targets(rewards, next_values, terminations, gamma):
    """The one-step TD target R + gamma V(s') of eq. objective_omaga."""
    return rewards + gamma * (1.0 - terminations) * next_values


def masked_mean(x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    if mask is None:
        return x.mean()
    return (x * mask).sum() / jnp.maximum(mask.sum(), 1.0)


def clipped_surrogate(
    logp: jax.Array,
    logp_old: jax.Array,
    advantages: jax.Array,
    clip_eps: float,
    mask: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """PPO's clipped objective, negated to a loss; ``mask`` drops samples (pi_L0 at beta=0).

    Returns (loss, fraction of samples whose ratio was clipped).
    """
    ratio = jnp.exp(logp - logp_old)
    unclipped = ratio * advantages
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages
    loss = -masked_mean(jnp.minimum(unclipped, clipped), mask)
    clip_frac = masked_mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32), mask)
    return loss, clip_frac


def value_loss(pred: jax.Array, target: jax.Array, kind: str) -> jax.Array:
    """Absolute error (the paper's eq. objective_omaga) or half squared error."""
    err = pred - jax.lax.stop_gradient(target)
    if kind == "abs":
        return jnp.abs(err).mean()
    return 0.5 * (err * err).mean()


def normalize(x: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    mean = masked_mean(x, mask)
    var = masked_mean((x - mean) ** 2, mask)
    return (x - mean) / (jnp.sqrt(var) + 1e-8)
