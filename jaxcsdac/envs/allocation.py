"""Minimum-power downlink allocation under the rate constraints, in the kind of Kai et al.
2019: alternate sub-carrier assignment and power allocation until the assignment settles
(the paper's model-based baseline, Section IV-A; the paper solved the power step with MATLAB/CVX).

The downlink (the paper's Section II-A) has no interference between sub-carriers, and every user's
requirement fits one sub-carrier (9 users share 8, so none can be spared for a second), so
each step has a closed form:

* power, given the assignment: user n on sub-carrier j needs p = gamma_n N0 / g_{n,j}, with
  gamma_n the least SNR meeting its rate: eMBB, the Shannon inverse 2^(R/w) - 1; URLLC, the
  finite-blocklength rate is zero up to its root and increasing after it, so "rate >= L_c/T_c"
  is monotone in the SNR and a fixed-length bisection in log-SNR finds gamma, in JAX, with
  the env's own float32 ``fbl_rate``;
* assignment, given the powers: greedy, cheapest (user, sub-carrier) pair first, URLLC users
  (the actuator's gateways, served only when beta = 1) before any eMBB user. With more users
  than sub-carriers the eMBB users left over are those whose service would cost most;
* then alternate: re-assign by the best exchange (two users trade sub-carriers, a user takes
  a free one, or an unserved eMBB user takes a served one's place), re-compute the powers,
  and stop when no exchange lowers the total power (the assignment stops changing), or after
  ``max_exchanges``. Without fading (the default) every sub-carrier costs a user the same and
  the greedy assignment is already optimal; with Rayleigh fading the exchanges matter.

Powers carry a safety ``margin`` (1.01x) so that the rate still holds after float32 rounding
of the env's rate formulas. A pair whose power exceeds P_BS max is infeasible; the sum over
sub-carriers is not capped (the minima are milliwatts against a 25 W cap).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from jaxcsdac.config import check_fields, check_positive_int, check_range
from jaxcsdac.envs.ofdma import LOG2_E, NetworkParams, fbl_rate

LN2 = math.log(2.0)


@dataclasses.dataclass(frozen=True)
class AllocationConfig:
    margin: float = 1.01  # power over the minimum, for float32 rounding of the rate
    bisection_iterations: int = 60  # log-SNR bisection for the URLLC minimum
    max_exchanges: int = 32  # bound of the alternation (each exchange lowers the power)

    def __post_init__(self):
        check_fields(self)
        check_range("margin", self.margin, 1.0)
        check_positive_int("bisection_iterations", self.bisection_iterations)
        check_positive_int("max_exchanges", self.max_exchanges, minimum=0)


@struct.dataclass
class Allocation:
    """assign: int32 (J,) in [0, N] (N: unassigned); power: (J,) watts (0 where unassigned);
    the fields of an ``ICPSAction`` of the same names."""

    assign: jax.Array
    power: jax.Array


def urllc_min_snr(rate: float, params: NetworkParams, iterations: int = 60) -> jax.Array:
    """The least SNR at which one sub-carrier's finite-blocklength rate reaches ``rate``.

    Bracketed in closed form: fbl <= Shannon gives the lower end, and V <= 1 the upper
    (fbl >= w [log2(1 + snr) - Q^-1(eps) log2(e) / sqrt(C)]). Returns the upper end of the
    final bracket, a float32 scalar at which the rate holds.
    """
    w, c = params.bandwidth, params.blocklength
    lo = math.log(math.expm1(rate / w * LN2))
    hi = math.log(math.expm1((rate / w + params.q_inv * LOG2_E / math.sqrt(c)) * LN2))

    def halve(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        ok = fbl_rate(jnp.exp(mid), w, c, params.error_prob) >= rate
        return jnp.where(ok, lo, mid), jnp.where(ok, mid, hi)

    bracket = (jnp.float32(lo), jnp.float32(hi))
    _, hi = jax.lax.fori_loop(0, iterations, halve, bracket)
    return jnp.exp(hi)


def required_snr(params: NetworkParams, iterations: int = 60) -> jax.Array:
    """(N,) the least one-sub-carrier SNR meeting each user's rate (URLLC first)."""
    urllc = urllc_min_snr(params.urllc_rate_bps, params, iterations)
    embb = jnp.float32(math.expm1(params.embb_rate_bps / params.bandwidth * LN2))
    return jnp.where(jnp.arange(params.num_users) < params.num_urllc, urllc, embb)


def power_costs(gains: jax.Array, beta: jax.Array, params: NetworkParams,
                cfg: AllocationConfig = AllocationConfig()) -> jax.Array:
    """(N, J) watts user n needs on sub-carrier j (margin included); inf where the user needs
    no service (a URLLC user at beta = 0) or the power would exceed P_BS max. gains: (N, J)."""
    snr = required_snr(params, cfg.bisection_iterations)
    cost = cfg.margin * snr[:, None] * params.noise_w / gains
    is_urllc = jnp.arange(params.num_users) < params.num_urllc
    needs = ~is_urllc | (jnp.asarray(beta) > 0)
    return jnp.where(needs[:, None] & (cost <= params.max_power_w), cost, jnp.inf)


def greedy_assignment(cost: jax.Array, num_urllc: int) -> jax.Array:
    """Cheapest pair first, URLLC users first; one sub-carrier per user. cost: (N, J), inf
    where infeasible. Returns assign (J,) int32 in [0, N]."""
    n_users, n_sc = cost.shape
    is_urllc = (jnp.arange(n_users) < num_urllc)[:, None]

    def pick(carry, _):
        assign, user_free, sc_free = carry
        c = jnp.where(user_free[:, None] & sc_free[None, :], cost, jnp.inf)
        urllc_waiting = jnp.any(jnp.isfinite(c) & is_urllc)
        c = jnp.where(urllc_waiting & ~is_urllc, jnp.inf, c)
        n, j = jnp.divmod(jnp.argmin(c), n_sc)
        ok = jnp.isfinite(c[n, j])
        assign = jnp.where(ok, assign.at[j].set(n), assign)
        return (assign, user_free.at[n].set(user_free[n] & ~ok),
                sc_free.at[j].set(sc_free[j] & ~ok)), None

    init = (jnp.full((n_sc,), n_users, jnp.int32), jnp.ones((n_users,), bool),
            jnp.ones((n_sc,), bool))
    (assign, _, _), _ = jax.lax.scan(pick, init, None, length=n_sc)
    return assign


def assigned_power(cost: jax.Array, assign: jax.Array) -> jax.Array:
    """(J,) the power of each sub-carrier's user (0 where unassigned). cost: (N, J)."""
    n_users, n_sc = cost.shape
    ext = jnp.concatenate([cost, jnp.zeros((1, n_sc), cost.dtype)], 0)
    return ext[assign, jnp.arange(n_sc)]


def _exchange_deltas(cost: jax.Array, assign: jax.Array, num_urllc: int) -> jax.Array:
    """(N, J) change of the total power if user n moves to sub-carrier j and j's occupant
    moves to n's old place (n's sub-carrier, or out of service). inf where not allowed."""
    n_users, n_sc = cost.shape
    # Rows: users and "nobody" (N); columns: sub-carriers and "unserved" (J); both cost 0.
    ext = jnp.zeros((n_users + 1, n_sc + 1), cost.dtype).at[:n_users, :n_sc].set(cost)
    pos = jnp.full((n_users + 1,), n_sc, jnp.int32).at[assign].set(
        jnp.arange(n_sc, dtype=jnp.int32))[:n_users]  # (N,) n's sub-carrier or J
    occ = assign  # (J,) each sub-carrier's occupant or N
    users = jnp.arange(n_users)
    now_n = ext[users, pos][:, None]  # (N, 1)
    now_occ = ext[occ, jnp.arange(n_sc)][None, :]  # (1, J)
    after_occ = ext[occ[None, :], pos[:, None]]  # (N, J): j's occupant at n's place
    delta = cost + after_occ - now_n - now_occ
    # A URLLC user in service stays in service: it may not be traded for an unserved one.
    drops_urllc = (occ[None, :] < num_urllc) & (pos[:, None] == n_sc)
    noop = occ[None, :] == users[:, None]
    return jnp.where(drops_urllc | noop, jnp.inf, delta)


def exchange(cost: jax.Array, assign: jax.Array, num_urllc: int, max_exchanges: int
             ) -> jax.Array:
    """The alternation: apply the best power-lowering exchange, re-compute the powers,
    repeat until none lowers the total (or ``max_exchanges``). Returns assign (J,)."""
    n_sc = cost.shape[1]

    def cond(carry):
        _, improved, it = carry
        return improved & (it < max_exchanges)

    def body(carry):
        assign, _, it = carry
        delta = _exchange_deltas(cost, assign, num_urllc)
        n, j = jnp.divmod(jnp.argmin(delta), n_sc)
        total = assigned_power(cost, assign).sum()
        # A relative tolerance, so that float32 ties cannot cycle.
        improved = delta[n, j] < -1e-6 * total
        old = jnp.full((cost.shape[0] + 1,), n_sc, jnp.int32).at[assign].set(
            jnp.arange(n_sc, dtype=jnp.int32))[n]
        moved = assign.at[old].set(assign[j], mode="drop").at[j].set(n)
        return jnp.where(improved, moved, assign), improved, it + 1

    assign, _, _ = jax.lax.while_loop(cond, body, (assign, jnp.bool_(True), jnp.int32(0)))
    return assign


def allocate(gains: jax.Array, beta: jax.Array, params: NetworkParams,
             cfg: AllocationConfig = AllocationConfig()) -> Allocation:
    """Minimum-power assignment and powers meeting every rate that can be met.

    Args:
      gains: (N, J) channel power gains g_{n,j} (``ofdma.channel_gains``).
      beta: scalar; the URLLC users need a sub-carrier only when it is 1.
      params: the downlink.
    Returns:
      Allocation (assign (J,) int32 in [0, N], power (J,) W). Pure; jit- and vmap-able.
    """
    cost = power_costs(gains, beta, params, cfg)
    assign = greedy_assignment(cost, params.num_urllc)
    assign = exchange(cost, assign, params.num_urllc, cfg.max_exchanges)
    return Allocation(assign=assign, power=assigned_power(cost, assign))


@struct.dataclass
class PowerAudit:
    """One step's power decision beside the allocator's for the same channel and beta.

    reference_power: the allocator's radiated power sum a p (W, its margin included);
    reference_embb_qos: the share of eMBB users it serves; user_power (N,): the power
    radiated to each user (W); user_need (N,): the least power that meets each user's rate
    on the sub-carrier it holds (its cheapest if several; no margin), 0 where the user holds
    none or needs no service (a URLLC user at beta = 0)."""

    reference_power: jax.Array
    reference_embb_qos: jax.Array
    user_power: jax.Array
    user_need: jax.Array


def audit(gains: jax.Array, beta: jax.Array, assign: jax.Array, power: jax.Array,
          params: NetworkParams, cfg: AllocationConfig = AllocationConfig()) -> PowerAudit:
    """A policy's downlink decision (assign (J,), power (J,) W) against the minimum-power
    allocation for the same gains (N, J) and beta. Pure; jit- and vmap-able."""
    ref = allocate(gains, beta, params, cfg)
    n = params.num_users
    held = jax.nn.one_hot(assign, n + 1, dtype=jnp.float32)[:, :n]  # (J, N)
    ref_held = jax.nn.one_hot(ref.assign, n + 1, dtype=jnp.float32)[:, :n]
    need = required_snr(params, cfg.bisection_iterations)[:, None] * params.noise_w / gains
    is_urllc = jnp.arange(n) < params.num_urllc
    cheapest = jnp.where(held.T > 0, need, jnp.inf).min(-1)  # (N,)
    needs_service = ~is_urllc | (jnp.asarray(beta) > 0)
    user_need = jnp.where(jnp.isfinite(cheapest) & needs_service, cheapest, 0.0)
    num_embb = max(n - params.num_urllc, 1)
    return PowerAudit(
        reference_power=ref.power.sum(),
        reference_embb_qos=jnp.where(is_urllc, 0.0, ref_held.sum(0) > 0).sum() / num_embb,
        user_power=(held * power[:, None]).sum(0),
        user_need=user_need,
    )
