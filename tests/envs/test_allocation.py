"""The minimum-power allocator (the model-based design's downlink, and the reference every
power policy is measured against): its SNR minima against brentq in float64, its
assignment against scipy's linear_sum_assignment."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq, linear_sum_assignment

from jaxcsdac.envs import allocation as al
from jaxcsdac.envs import make_env, ofdma
from jaxcsdac.envs.allocation import AllocationConfig, allocate

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def env():
    return make_env("cartpole")


def min_snr_float64(p):
    """(N,) least SNRs by brentq on the float64 formulas of the paper's Section II-A."""
    w, c, q = p.bandwidth, p.blocklength, p.q_inv

    def fbl(s):
        return w * (math.log2(1 + s) - math.sqrt((1 - (1 + s) ** -2) / c) * q * math.log2(math.e))

    urllc = brentq(lambda s: fbl(s) - p.urllc_rate_bps, 1e-3, 1e3, xtol=1e-14, rtol=1e-13)
    embb = 2.0 ** (p.embb_rate_bps / w) - 1.0
    return np.where(np.arange(p.num_users) < p.num_urllc, urllc, embb)


def sample_gains(params, count, seed=0):
    keys = jax.random.split(jax.random.PRNGKey(seed), count)
    return jax.vmap(lambda k: ofdma.channel_gains(ofdma.channel_reset(k, params), params))(keys)


def test_required_snr_is_the_float64_minimum(env):
    p = env.params
    got = np.asarray(al.required_snr(p))
    want = min_snr_float64(p)
    np.testing.assert_allclose(got, want, rtol=1e-5)
    # and float32 rate at it holds, while 0.1% less SNR misses it
    urllc = float(got[0])
    rate = lambda s: float(ofdma.fbl_rate(jnp.float32(s), p.bandwidth, p.blocklength,  # noqa
                                          p.error_prob))
    assert rate(urllc) >= p.urllc_rate_bps > rate(urllc * 0.999)


@pytest.mark.parametrize("fading", [False, True])
def test_allocator_meets_every_rate_it_can_and_is_exclusive(fading):
    p = make_env("cartpole", rayleigh_fading=fading).params
    n, j, nc = p.num_users, p.num_subcarriers, p.num_urllc
    gains = sample_gains(p, 64, seed=int(fading))
    for beta in (0, 1):
        alloc = jax.jit(jax.vmap(lambda g, b=beta: allocate(g, jnp.int32(b), p)))(gains)
        links = jax.vmap(lambda a, pw, g, b=beta: ofdma.downlink(a, pw, jnp.float32(b), g, p))(
            alloc.assign, alloc.power, gains)
        assign, power = np.asarray(alloc.assign), np.asarray(alloc.power)
        rate = np.asarray(links.user_rate)
        assert assign.dtype == np.int32 and assign.min() >= 0 and assign.max() <= n
        for row in assign:  # exclusivity: at most one sub-carrier per user
            held = row[row < n]
            assert len(set(held.tolist())) == len(held)
        assert np.all(power[assign == n] == 0) and np.all(power[assign < n] > 0)
        if beta:
            assert np.all(rate[:, :nc] >= p.urllc_rate_bps)
        else:
            assert np.all(assign >= nc)  # no packet: the gateway gets no sub-carrier
        embb_ok = (rate[:, nc:] >= p.embb_rate_bps).sum(1)
        np.testing.assert_array_equal(embb_ok, min(n - nc, j - nc * beta))
        if not fading and beta:  # the one left out is the farthest eMBB user
            g = np.asarray(gains)[:, nc:, 0]
            left = nc + np.argmin(np.where(rate[:, nc:] >= p.embb_rate_bps, np.inf, 1.0), 1)
            np.testing.assert_array_equal(left, nc + np.argmin(g, 1))


def equal_power_total(assign, gains, p):
    """The least single power on every assigned sub-carrier meeting all assigned users' rates
    with the same assignment (float64), times the number of assigned sub-carriers."""
    snr = min_snr_float64(p)
    need = [snr[u] * p.noise_w / gains[u, s] for s, u in enumerate(assign) if u < p.num_users]
    return max(need) * len(need), max(need)


def test_allocator_power_beats_equal_power_on_the_same_assignment(env):
    p = env.params
    margin = AllocationConfig().margin
    gains = sample_gains(p, 32, seed=3)
    alloc = jax.jit(jax.vmap(lambda g: allocate(g, jnp.int32(1), p)))(gains)
    assign, totals = np.asarray(alloc.assign), np.asarray(alloc.power.sum(-1))
    equal, level = zip(*(equal_power_total(a, np.asarray(g, np.float64), p)
                         for a, g in zip(assign, gains, strict=True)), strict=True)
    # The comparison meets the same rates, with the same float32 margin.
    eq_power = np.where(assign < p.num_users, margin * np.asarray(level)[:, None], 0.0)
    links = jax.vmap(lambda a, pw, g: ofdma.downlink(a, pw, jnp.float32(1), g, p))(
        alloc.assign, jnp.asarray(eq_power, jnp.float32), gains)
    served = (assign[:, :, None] == np.arange(p.num_users)).any(1)  # (B, N)
    assert np.all(np.asarray(links.qos)[served] == 1)
    equal = margin * np.asarray(equal)
    assert np.all(totals <= equal)
    ratios = totals / equal
    print(f"allocator / equal power, beta=1, {len(ratios)} channels: mean "
          f"{ratios.mean():.4f}, max {ratios.max():.4f}; sample: {totals[0]:.3e} W vs "
          f"{equal[0]:.3e} W")


def optimum(cost, beta):
    """Least total power serving as many users as possible, the URLLC user first (float64)."""
    c = np.where(np.isfinite(cost), cost, 1e9)
    c[0] -= 1e3 * beta  # a bonus larger than any power: the gateway is served first
    r, s = linear_sum_assignment(c)
    picked = cost[r, s]
    return picked[np.isfinite(picked)].sum()


@pytest.mark.parametrize("fading", [False, True])
def test_allocator_against_the_optimal_assignment(fading):
    p = make_env("cartpole", rayleigh_fading=fading).params
    gains = sample_gains(p, 64, seed=7)
    for beta in (0, 1):
        def run(g, b=beta):
            cost = al.power_costs(g, jnp.int32(b), p)
            greedy = al.assigned_power(cost, al.greedy_assignment(cost, p.num_urllc)).sum()
            return cost, greedy, allocate(g, jnp.int32(b), p).power.sum()

        cost, greedy, total = jax.tree.map(np.asarray, jax.jit(jax.vmap(run))(gains))
        best = np.array([optimum(c.astype(np.float64), beta) for c in cost])
        ratio = total / best
        assert np.all(total <= greedy * (1 + 1e-6))  # the exchanges never make it worse
        assert np.all(ratio > 1 - 1e-5)
        if fading:
            print(f"fading, beta={beta}: greedy/opt mean {np.mean(greedy / best):.3f}, "
                  f"allocator/opt mean {ratio.mean():.4f} max {ratio.max():.4f}")
            assert ratio.mean() < 1.1
        else:  # every sub-carrier costs a user the same: greedy is optimal
            np.testing.assert_allclose(ratio, 1.0, rtol=1e-5)


def test_audit_of_the_allocator_itself_and_of_a_doubled_power(env):
    """The allocator audited against itself: its power is the reference and each served
    user's power is the margin times its need; doubling every power doubles both ratios."""
    p = env.params
    gains = sample_gains(p, 16, seed=11)
    for beta in (0, 1):
        def check(g, scale, b=beta):
            ref = allocate(g, jnp.int32(b), p)
            return al.audit(g, jnp.int32(b), ref.assign, scale * ref.power, p), ref

        for scale in (1.0, 2.0):
            got, ref = jax.tree.map(np.asarray, jax.vmap(lambda g, s=scale: check(g, s))(gains))
            np.testing.assert_allclose(got.reference_power, ref.power.sum(-1), rtol=1e-6)
            np.testing.assert_allclose(got.user_power.sum(-1), scale * ref.power.sum(-1),
                                       rtol=1e-6)
            served = got.user_need > 0
            margin = AllocationConfig().margin
            np.testing.assert_allclose(got.user_power[served] / got.user_need[served],
                                       scale * margin, rtol=1e-4)
            assert not served[:, 0].any() if beta == 0 else served[:, 0].all()
            n_embb = p.num_users - p.num_urllc
            want_qos = min(n_embb, p.num_subcarriers - p.num_urllc * beta) / n_embb
            np.testing.assert_allclose(got.reference_embb_qos, want_qos, rtol=1e-6)


def test_audit_need_is_the_float64_minimum_on_the_held_subcarrier(env):
    """user_need: snr_min N0 / g on the user's own sub-carrier (brentq's minimum), 0 for a
    user holding none."""
    p = env.params
    g = sample_gains(p, 1, seed=5)[0]
    assign = jnp.array([0, 2, 4, 6, 8, 9, 9, 9], jnp.int32)  # users 1, 3, 5, 7 hold none
    power = jnp.full((p.num_subcarriers,), 1e-3)
    got = jax.tree.map(np.asarray, al.audit(g, jnp.int32(1), assign, power, p))
    snr = min_snr_float64(p)
    gn = np.asarray(g, np.float64)
    for n in range(p.num_users):
        want = snr[n] * p.noise_w / gn[n, 0] if n in (0, 2, 4, 6, 8) else 0.0
        assert got.user_need[n] == pytest.approx(want, rel=1e-5), n
        assert got.user_power[n] == pytest.approx(1e-3 if want else 0.0, rel=1e-6), n
