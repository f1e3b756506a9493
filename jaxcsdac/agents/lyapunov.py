"""The stability machinery of Section III-A, in two forms (``lyapunov_form``).

``paper``: Gamma_C's regression (eq. upsilon), the decrease term Delta of Theorem 1
(eq. stability) and lambda's dual step (eq. lambda), per minibatch.
``contraction``: the decrease condition as a scale-free estimate e over each rollout's
samples in Lambda = {C >= rho}, lambda by a PI step on e once per iteration, and Gamma_C
as a cost critic whose GAE advantage enters both base actors' surrogates.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jaxcsdac.agents.ppo import gae, masked_mean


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
    """Dual ascent on lambda * Delta in log space (eq. lambda): lambda rises while Delta > 0
    (the decrease condition is violated) and falls while it holds; lambda in (0, max]."""
    log_max = jnp.log(jnp.float32(lambda_max))
    return jnp.clip(log_lambda + lr * jax.lax.stop_gradient(delta), -20.0, log_max)


# --- the contraction form: the decrease condition as a scale-free estimate over the rollout,
# lambda by a PI step on it, Gamma_C as a cost critic (a deviation from eq. stability, whose
# batch mean telescopes on on-policy samples; see docs/stability.md)


@struct.dataclass
class Multiplier:
    """lambda and the state of its PI controller (float32 scalars).

    value: lambda >= 0. integral: the PI's integral term, in [0, lambda_max].
    e_avg: a moving average of the contraction estimate e (the proportional term's input).
    """

    value: jax.Array
    integral: jax.Array
    e_avg: jax.Array

    @classmethod
    def create(cls, lambda_init: float) -> Multiplier:
        lam = jnp.float32(lambda_init)
        return cls(value=lam, integral=lam, e_avg=jnp.float32(0.0))


def future_cost(cost: jax.Array, terminated: jax.Array, done: jax.Array, horizon: int
                ) -> tuple[jax.Array, jax.Array]:
    """C_{k+N} for every sample k of a rollout, and whether its window was observed.

    cost, terminated, done: (T, B); ``cost[k]`` is C after step k, ``done[k]`` ends the
    episode at step k. After a termination the window holds the terminal cost repeated (a
    fall is expensive, not free). A window cut by the rollout's end, or by a truncation (the
    plant's future is unobserved), is not valid. Returns (c_future, valid), both (T, B).
    """
    t_len = cost.shape[0]

    def ahead(x, n):  # x[k + n], padded with zeros past the rollout's end
        return jnp.concatenate([x[n:], jnp.zeros((min(n, t_len),) + x.shape[1:], x.dtype)])

    ended = done
    trunc = done * (1.0 - terminated)  # the episode ended by truncation (future unseen)
    cut = jnp.zeros_like(cost)
    cur = cost
    for n in range(1, horizon + 1):
        cut = jnp.maximum(cut, trunc)  # step k + n is needed but lies past a truncation
        take = 1.0 - ended
        seen = (jnp.arange(t_len) + n < t_len).astype(cost.dtype)
        seen = seen.reshape((t_len,) + (1,) * (cost.ndim - 1))
        cut = jnp.maximum(cut, take * (1.0 - seen))
        step = take * seen
        cur = jnp.where(step > 0, ahead(cost, n), cur)
        end_n = step * ahead(done, n)
        trunc = jnp.maximum(trunc, end_n * (1.0 - ahead(terminated, n)))
        ended = jnp.maximum(ended, end_n)
    return cur, 1.0 - cut


def contraction_estimate(cost: jax.Array, c_future: jax.Array, valid: jax.Array, rho: float,
                         alpha3: float) -> tuple[jax.Array, jax.Array]:
    """e = mean_Lambda(C_{k+N} - (1 - alpha3) C_k) / mean_Lambda(C_k), Lambda = {C >= rho}.

    e < 0: the plant leaves the set {C >= rho} faster than C decays by (1 - alpha3) in N
    steps (the decrease condition of Theorem 1 holds); e > 0: it drifts. Returns (e, the
    number of valid samples in Lambda); e is 0 when there are none.
    """
    w = valid * (cost >= rho).astype(cost.dtype)
    count = w.sum()
    num = (w * (c_future - (1.0 - alpha3) * cost)).sum()
    den = (w * cost).sum()
    e = jnp.where(count > 0, num / jnp.maximum(den, 1e-12), 0.0)
    return e, count


def violation_excess(cost: jax.Array, rho: float, budget: float
                     ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The share of a rollout's samples in Lambda = {C >= rho} relative to ``budget``,
    share / budget - 1: positive while the plant violates more often than allowed (the
    error of lambda's PI step with ``lambda_signal=violation_rate``; scale-free, as e is,
    so that one set of PI gains serves both). cost: (T, B); budget > 0. Returns (error,
    number of samples, share)."""
    share = (cost >= rho).astype(cost.dtype).mean()
    return share / jnp.float32(budget) - 1.0, jnp.float32(cost.size), share


def pi_step(m: Multiplier, e: jax.Array, count: jax.Array, ki: float, kp: float, ema: float,
            lambda_max: float, min_samples: int) -> Multiplier:
    """One PI step of lambda on e (Stooke et al. 2020's PID Lagrangian, without D):
    integral += ki e, clipped to [0, lambda_max]; lambda = clip(integral + kp e_avg).
    No step at all while Lambda holds fewer than ``min_samples`` samples."""
    e = jax.lax.stop_gradient(e)
    e_avg = (1.0 - ema) * m.e_avg + ema * e
    integral = jnp.clip(m.integral + ki * e, 0.0, lambda_max)
    value = jnp.clip(integral + kp * e_avg, 0.0, lambda_max)
    new = Multiplier(value=value, integral=integral, e_avg=e_avg)
    go = count >= min_samples
    return jax.tree.map(lambda a, b: jnp.where(go, a, b), new, m)


def cost_advantage(cost: jax.Array, values: jax.Array, next_values: jax.Array,
                   terminated: jax.Array, done: jax.Array, discount: float, gae_lambda: float,
                   terminal_cost: str = "zero") -> tuple[jax.Array, jax.Array]:
    """A^C and Gamma_C's target by GAE on the cost, all (T, B).

    ``terminal_cost="repeat"``: a termination leads to an absorbing state whose cost C stays
    forever, worth C / (1 - gamma_C), as the contraction estimate's window holds the
    terminal cost repeated. ``"zero"``: nothing after a termination, as for the reward (a
    plant outside the bound escapes its cost by falling; the reward's lost future is what
    forbids that).
    """
    if terminal_cost == "zero":
        return gae(cost, values, next_values, terminated, done, discount, gae_lambda)
    absorbed = cost / (1.0 - discount)
    next_values = jnp.where(terminated > 0, absorbed, next_values)
    return gae(cost, values, next_values, jnp.zeros_like(terminated), done, discount,
               gae_lambda)


def lagrangian_advantage(adv_reward: jax.Array, adv_cost: jax.Array, lam: jax.Array
                         ) -> jax.Array:
    """(A_r - lambda A^C) / (1 + lambda): PPO-Lagrangian's surrogate advantage."""
    lam = jax.lax.stop_gradient(lam)
    return (adv_reward - lam * adv_cost) / (1.0 + lam)
