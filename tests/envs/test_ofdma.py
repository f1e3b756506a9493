"""The downlink against independent references (mpmath, scipy) and hand cases."""

import jax
import jax.numpy as jnp
import mpmath
import numpy as np
import pytest
from scipy.special import ndtri

from jaxcsdac.config import ConfigError
from jaxcsdac.envs import ofdma
from jaxcsdac.envs.ofdma import NetworkConfig, NetworkParams, fbl_rate, shannon_rate


def mp_shannon(snr, w):
    return float(w * mpmath.log(1 + mpmath.mpf(float(snr)), 2))


def mp_fbl(snr, w, c, eps):
    snr = mpmath.mpf(float(snr))
    v = 1 - (1 + snr) ** -2
    q_inv = -mpmath.sqrt(2) * mpmath.erfinv(2 * mpmath.mpf(eps) - 1)  # Q^-1 via erfinv
    r = w * (mpmath.log(1 + snr, 2) - mpmath.sqrt(v / c) * q_inv * mpmath.log(mpmath.e, 2))
    return float(max(r, 0))


def test_rates_match_mpmath_at_random_inputs():
    rng = np.random.default_rng(0)
    snr = 10 ** rng.uniform(-4, 4, 300)
    w = rng.uniform(1e4, 1e6, 300)
    c = rng.uniform(20, 2000, 300)
    eps = 10 ** rng.uniform(-9, -2, 300)
    got_s = np.asarray(shannon_rate(jnp.asarray(snr, jnp.float32), jnp.asarray(w, jnp.float32)))
    got_f = np.asarray(jax.vmap(fbl_rate)(*(jnp.asarray(a, jnp.float32) for a in (snr, w, c, eps))))
    want_s = np.array([mp_shannon(*a) for a in zip(snr, w, strict=False)])
    want_f = np.array([mp_fbl(*a) for a in zip(snr, w, c, eps, strict=False)])
    np.testing.assert_allclose(got_s, want_s, rtol=2e-5, atol=1e-2)
    # fbl subtracts two close terms near its zero: compare against the scale of the terms.
    np.testing.assert_allclose(got_f, want_f, rtol=1e-4, atol=1e-5 * w.max())
    assert (want_f == 0).any() and (want_f > 0).any()  # both branches of the clip exercised


def test_q_inverse_matches_scipy():
    for eps in (1e-3, 1e-5, 1e-7):
        p = NetworkParams.from_config(NetworkConfig(urllc_error_prob=eps))
        assert p.q_inv == pytest.approx(-ndtri(eps), rel=1e-9)


def test_table_ii_in_watts():
    p = NetworkParams.from_config(NetworkConfig())
    assert p.max_power_w == pytest.approx(25.1189, rel=1e-4)  # 44 dBm
    assert p.constant_power_w == pytest.approx(0.1)  # 20 dBm
    assert p.noise_w == pytest.approx(6.3096e-10, rel=1e-4)  # -62 dBm
    assert p.blocklength == pytest.approx(180.0)
    assert p.urllc_rate_bps == pytest.approx(70e3)


def test_spec_example_urllc_at_50m_needs_about_0p7_mW():
    """Table II: g/N0 ~ 1.1e3 per watt at 50 m; L_c/T_c needs SNR ~ 0.75 on one sub-carrier."""
    p = NetworkParams.from_config(NetworkConfig())
    g = 0.09 * 50.0**-3
    assert g / p.noise_w == pytest.approx(1.14e3, rel=0.01)
    snr = np.logspace(-2, 1, 4000)
    rate = np.asarray(fbl_rate(jnp.asarray(snr), p.bandwidth, p.blocklength, p.error_prob))
    snr_needed = snr[np.argmax(rate >= p.urllc_rate_bps)]
    assert 0.6 < snr_needed < 0.9
    assert 0.5e-3 < snr_needed * p.noise_w / g < 0.9e-3


def _setup(**kw):
    p = NetworkParams.from_config(NetworkConfig(**kw))
    ch = ofdma.channel_reset(jax.random.PRNGKey(0), p)
    return p, ofdma.channel_gains(ch, p)


def test_exclusivity_and_user_rates():
    p, g = _setup()
    n, j = p.num_users, p.num_subcarriers
    assign = jnp.array([0, 0, 3, n, 5, n, n, 8])
    power = jnp.full((j,), 1e-2)
    link = ofdma.downlink(assign, power, jnp.float32(1), g, p)
    a = np.asarray(link.assignment)
    assert a.shape == (j, n) and (a.sum(1) <= 1).all()  # each sub-carrier at most one user
    assert a[3].sum() == 0 and a[0, 0] == 1 and a[7, 8] == 1
    snr = 1e-2 * np.asarray(g, np.float64).T / p.noise_w  # (J, N)
    want_urllc = sum(mp_fbl(snr[k, 0], p.bandwidth, p.blocklength, p.error_prob) for k in (0, 1))
    np.testing.assert_allclose(link.user_rate[0], want_urllc, rtol=1e-4)
    np.testing.assert_allclose(link.user_rate[3], mp_shannon(snr[2, 3], p.bandwidth), rtol=1e-4)
    assert float(link.user_rate[1]) == 0.0  # user 1 holds no sub-carrier
    assert float(link.qos[1]) == 0.0 and float(link.qos[3]) == 1.0
    np.testing.assert_allclose(link.tx_power, 5e-2, rtol=1e-6)
    np.testing.assert_allclose(link.total_power, 0.1 + 5e-2 / 0.38, rtol=1e-6)


def test_urllc_qos_trivial_without_update():
    p, g = _setup()
    none = jnp.full((p.num_subcarriers,), p.num_users)
    power = jnp.zeros((p.num_subcarriers,))
    assert float(ofdma.downlink(none, power, jnp.float32(0), g, p).qos[0]) == 1.0
    assert float(ofdma.downlink(none, power, jnp.float32(1), g, p).qos[0]) == 0.0


def test_power_cap_penalty():
    p, g = _setup()
    j = p.num_subcarriers
    assign = jnp.arange(j)
    mu2, mu3 = jnp.float32(100.0), jnp.float32(1.0)
    below = ofdma.downlink(assign, jnp.full((j,), 0.99 * p.max_power_w / j), 1.0, g, p)
    above = ofdma.downlink(assign, jnp.full((j,), 1.01 * p.max_power_w / j), 1.0, g, p)
    assert float(below.cap_exceeded) == 0.0 and float(above.cap_exceeded) == 1.0
    assert float(ofdma.network_reward(above, mu2, mu3, p)) == -100.0
    q = np.asarray(below.qos)
    want = -float(below.total_power) + 10.0 * q[0] + q[1:].sum()
    assert float(ofdma.network_reward(below, mu2, mu3, p)) == pytest.approx(want, rel=1e-6)
    paper = NetworkParams.from_config(NetworkConfig(urllc_qos_weight=1.0))
    want = -float(below.total_power) + q.sum()
    assert float(ofdma.network_reward(below, mu2, mu3, paper)) == pytest.approx(want, rel=1e-6)


def test_mobility_stays_in_bounds_and_urllc_fixed():
    p = NetworkParams.from_config(NetworkConfig(mobility_step_m=15.0))
    ch = ofdma.channel_reset(jax.random.PRNGKey(0), p)
    d0 = ch.distance
    step = jax.jit(lambda c, k: ofdma.channel_step(c, k, p))
    for k in jax.random.split(jax.random.PRNGKey(1), 200):
        ch = step(ch, k)
        assert float(ch.distance.min()) >= 10.0 and float(ch.distance.max()) <= 50.0
    assert float(ch.distance[0]) == float(d0[0])
    assert not np.allclose(ch.distance[1:], d0[1:])


def test_rayleigh_fading_has_unit_mean():
    p = NetworkParams.from_config(NetworkConfig(rayleigh_fading=True, num_embb_users=50))
    ch = ofdma.channel_reset(jax.random.PRNGKey(0), p)
    assert ch.fading.shape == (51, 8)
    assert abs(float(ch.fading.mean()) - 1.0) < 0.1


@pytest.mark.parametrize(
    "kwargs, key",
    [({"num_subcarriers": 0}, "num_subcarriers"), ({"num_urllc_users": 9}, "num_urllc_users"),
     ({"min_distance_m": 60.0}, "min_distance_m"), ({"num_embb_users": 2.5}, "num_embb_users"),
     ({"urllc_error_prob": 0.0}, "urllc_error_prob"), ({"noise_power_dbm": "x"}, "noise")],
)
def test_bad_config(kwargs, key):
    with pytest.raises(ConfigError, match=key):
        NetworkConfig(**kwargs)


def test_subcarrier_reward_by_hand():
    """Each held sub-carrier: mu3 w_n s_n of its user less db_cost per dB above the floor;
    past the cap the held ones share -mu2; an unassigned one earns 0."""
    p = NetworkParams.from_config(NetworkConfig(num_embb_users=2, num_subcarriers=4,
                                                min_power_dbm=-60.0))
    qos = jnp.array([1.0, 0.0, 1.0])  # URLLC served, eMBB 1 not, eMBB 2 served
    assign = jnp.array([0, 1, 3, 2], jnp.int32)  # sub-carrier 2 unassigned (N = 3)
    power = jnp.array([1e-3, 1e-9, 5.0, 1e-7])  # 0 dBm, the floor, unused, -40 dBm
    r = ofdma.subcarrier_reward(qos, jnp.float32(0), assign, power, jnp.float32(100.0),
                                jnp.float32(2.0), 0.01, p)
    want = [2.0 * 10.0 - 0.01 * 60.0, 0.0 - 0.0, 0.0, 2.0 * 1.0 - 0.01 * 20.0]
    np.testing.assert_allclose(np.asarray(r), want, rtol=1e-5, atol=1e-6)
    below_floor = ofdma.subcarrier_reward(qos, jnp.float32(0), assign, power * 1e-3,
                                          jnp.float32(100.0), jnp.float32(2.0), 0.01, p)
    assert float(below_floor[1]) == 0.0  # no negative dB: the floor costs nothing
    cap = ofdma.subcarrier_reward(qos, jnp.float32(1), assign, power, jnp.float32(100.0),
                                  jnp.float32(2.0), 0.01, p)
    np.testing.assert_allclose(np.asarray(cap), [-100 / 3, -100 / 3, 0.0, -100 / 3], rtol=1e-6)
