"""The stability machinery: Gamma_C >= 0, Delta, lambda's direction, the D^Lambda mask."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcsdac.agents import lyapunov
from jaxcsdac.agents.networks import LyapunovCritic


def test_lyapunov_critic_is_nonnegative():
    critic = LyapunovCritic((32, 32))
    obs = jax.random.normal(jax.random.PRNGKey(0), (4096, 6)) * 10.0
    beta = jax.random.bernoulli(jax.random.PRNGKey(1), shape=(4096,))
    u = jax.random.uniform(jax.random.PRNGKey(2), (4096, 1), minval=-1, maxval=1)
    for seed in range(5):
        params = critic.init(jax.random.PRNGKey(seed), obs[0], beta[0], u[0])
        out = critic.apply(params, obs, beta, u)
        assert out.shape == (4096,) and float(out.min()) >= 0.0
        assert float(out.max()) > 0.0


def test_stability_delta_hand_case():
    g_next = jnp.array([1.0, 2.0, 3.0])
    g_now = jnp.array([2.0, 2.0, 1.0])
    c = jnp.array([1.0, 0.0, 2.0])
    in_next = jnp.array([1.0, 1.0, 0.0])
    in_now = jnp.array([1.0, 0.0, 1.0])
    mask = jnp.array([1.0, 1.0, 0.0])
    # sample 0: 1 - (2 - 0.1); sample 1: 2 - 0; sample 2 masked out
    want = ((1.0 - 1.9) + 2.0) / 2
    got = lyapunov.stability_delta(g_next, g_now, c, in_next, in_now, 0.1, mask)
    assert float(got) == pytest.approx(want)


@pytest.mark.parametrize("delta, direction", [(0.5, 1), (-0.5, -1), (0.0, 0)])
def test_lambda_rises_when_violated_and_falls_when_held(delta, direction):
    log_lam = jnp.log(jnp.float32(2.0))
    new = lyapunov.lambda_step(log_lam, jnp.float32(delta), 0.1, 100.0)
    assert np.sign(float(new - log_lam)) == direction
    assert float(jnp.exp(new)) > 0.0


def test_lambda_is_capped():
    log_lam = jnp.log(jnp.float32(99.0))
    new = lyapunov.lambda_step(log_lam, jnp.float32(100.0), 1.0, 100.0)
    assert float(jnp.exp(new)) == pytest.approx(100.0, rel=1e-5)


def test_lyapunov_loss_over_lambda_only():
    g = jnp.array([1.0, 5.0, 3.0])
    c = jnp.array([0.0, 5.0, 0.0])
    mask = jnp.array([1.0, 0.0, 1.0])
    assert float(lyapunov.lyapunov_loss(g, c, mask)) == pytest.approx((0.5 + 4.5) / 2)


def test_replay_mask_keeps_samples_up_to_last_lambda_step():
    # one env, two episodes: steps 0-4 (end at 4) and 5-9
    in_lambda = jnp.array([0, 1, 0, 1, 0, 0, 0, 1, 0, 0], jnp.float32)[:, None]
    ends = jnp.array([0, 0, 0, 0, 1, 0, 0, 0, 0, 0], jnp.float32)[:, None]
    got = np.asarray(lyapunov.replay_mask(in_lambda, ends))[:, 0]
    np.testing.assert_array_equal(got, [1, 1, 1, 1, 0, 1, 1, 1, 0, 0])
