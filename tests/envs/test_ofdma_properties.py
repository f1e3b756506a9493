"""Property tests (hypothesis) of the downlink model."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxcsdac.envs import ofdma
from jaxcsdac.envs.ofdma import NetworkConfig, NetworkParams, fbl_rate, shannon_rate

PARAMS = NetworkParams.from_config(NetworkConfig())
N, J = PARAMS.num_users, PARAMS.num_subcarriers
_downlink = jax.jit(lambda a, p, b, g: ofdma.downlink(a, p, b, g, PARAMS))
_reward = jax.jit(lambda link: ofdma.network_reward(link, 100.0, 1.0, PARAMS))

snrs = st.floats(1e-6, 1e4, allow_nan=False)
blocks = st.floats(10.0, 5000.0)
eps = st.floats(1e-9, 1e-2)


@settings(max_examples=200, deadline=None)
@given(snrs, st.floats(1.01, 10.0), blocks, eps)
def test_rates_rise_with_power(snr, factor, c, e):
    lo = jnp.float32(snr)
    hi = jnp.float32(snr * factor)
    assert float(shannon_rate(hi, 180e3)) > float(shannon_rate(lo, 180e3))
    assert float(fbl_rate(hi, 180e3, c, e)) >= float(fbl_rate(lo, 180e3, c, e))


@settings(max_examples=200, deadline=None)
@given(snrs, blocks, eps)
def test_fbl_never_exceeds_shannon(snr, c, e):
    s = jnp.float32(snr)
    assert float(fbl_rate(s, 180e3, c, e)) <= float(shannon_rate(s, 180e3)) * (1 + 1e-6)
    assert float(fbl_rate(s, 180e3, c, e)) >= 0.0


actions = st.tuples(
    st.lists(st.integers(0, N), min_size=J, max_size=J),
    st.lists(st.floats(0.0, 10.0), min_size=J, max_size=J),
    st.integers(0, 1),
    st.lists(st.floats(10.0, 50.0), min_size=N, max_size=N),
)


@settings(max_examples=100, deadline=None)
@given(actions)
def test_any_action_exclusive_power_and_cap(action):
    assign, power, beta, dist = action
    ch = ofdma.ChannelState(distance=jnp.asarray(dist, jnp.float32),
                            fading=jnp.ones((N, J), jnp.float32))
    link = _downlink(jnp.asarray(assign, jnp.int32), jnp.asarray(power, jnp.float32),
                     jnp.float32(beta), ofdma.channel_gains(ch, PARAMS))
    a = np.asarray(link.assignment)
    assert (a.sum(1) <= 1).all()  # C7/C8: a sub-carrier holds at most one user
    assert float(link.total_power) >= PARAMS.constant_power_w
    tx = float(np.sum(np.where(np.asarray(assign) < N, power, 0.0)))
    np.testing.assert_allclose(float(link.tx_power), tx, rtol=1e-5, atol=1e-7)
    crossed = float(link.tx_power) >= PARAMS.max_power_w
    assert (float(link.cap_exceeded) == 1.0) == crossed
    assert (float(_reward(link)) == -100.0) == crossed
