"""PPO pieces on hand-computed cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from jaxcsdac.agents import ppo


def test_clipped_surrogate_inactive_and_active():
    logp_old = jnp.log(jnp.array([0.5, 0.5, 0.5, 0.5]))
    # ratios 1.1 (inside), 1.5 (clipped for A>0), 0.5 (clipped for A<0), 1.5 (A<0: unclipped)
    logp = jnp.log(jnp.array([0.55, 0.75, 0.25, 0.75]))
    adv = jnp.array([1.0, 1.0, -1.0, -2.0])
    loss, frac = ppo.clipped_surrogate(logp, logp_old, adv, 0.2)
    # min(r A, clip(r) A): 1.1, 1.2, -0.8 (min(-0.5, -0.8)), -3.0 (min(-3.0, -2.4))
    assert float(loss) == pytest.approx(-(1.1 + 1.2 - 0.8 - 3.0) / 4, rel=1e-5)
    assert float(frac) == pytest.approx(0.75)
    # Clipped samples carry no gradient; unclipped ones do.
    g = jax.grad(lambda lp: ppo.clipped_surrogate(lp, logp_old, adv, 0.2)[0])(logp)
    np.testing.assert_allclose(np.asarray(g)[[1]], 0.0)
    assert float(g[0]) != 0.0 and float(g[3]) != 0.0


def test_mask_removes_samples():
    logp_old = jnp.zeros(4)
    logp = jnp.array([0.1, 0.1, 5.0, -5.0])
    adv = jnp.array([1.0, 2.0, 100.0, 100.0])
    mask = jnp.array([1.0, 1.0, 0.0, 0.0])
    loss, _ = ppo.clipped_surrogate(logp, logp_old, adv, 0.2, mask=mask)
    want = -np.mean(np.exp(0.1) * np.array([1.0, 2.0]))
    assert float(loss) == pytest.approx(want, rel=1e-6)
    g = jax.grad(lambda lp: ppo.clipped_surrogate(lp, logp_old, adv, 0.2, mask)[0])(logp)
    np.testing.assert_array_equal(np.asarray(g)[2:], 0.0)


def test_gae_matches_python_loop():
    rng = np.random.default_rng(0)
    t, b, gamma, lam = 17, 3, 0.97, 0.9
    r, v, nv = (rng.normal(size=(t, b)) for _ in range(3))
    term = (rng.random((t, b)) < 0.1).astype(float)
    trunc = (rng.random((t, b)) < 0.1).astype(float) * (1 - term)
    end = np.maximum(term, trunc)
    adv, ret = ppo.gae(*(jnp.asarray(x, jnp.float32) for x in (r, v, nv, term, end)),
                       gamma, lam)
    want = np.zeros((t, b))
    for j in range(b):
        acc = 0.0
        for i in reversed(range(t)):
            delta = r[i, j] + gamma * (1 - term[i, j]) * nv[i, j] - v[i, j]
            acc = delta + gamma * lam * (1 - end[i, j]) * acc
            want[i, j] = acc
    np.testing.assert_allclose(adv, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, want + v, rtol=1e-5, atol=1e-5)


def test_td_target_and_value_losses():
    r, nv, term = jnp.array([1.0, 2.0]), jnp.array([10.0, 10.0]), jnp.array([0.0, 1.0])
    np.testing.assert_allclose(ppo.td_targets(r, nv, term, 0.9), [10.0, 2.0])
    pred, target = jnp.array([1.0, 3.0]), jnp.array([2.0, 1.0])
    assert float(ppo.value_loss(pred, target, "abs")) == pytest.approx(1.5)
    assert float(ppo.value_loss(pred, target, "squared")) == pytest.approx(0.5 * 2.5)


def test_log_probs_match_scipy():
    x, m, s = np.array([0.3, -1.2]), np.array([0.0, 0.5]), np.array([0.7, 2.0])
    got = ppo.gaussian_log_prob(jnp.asarray(x), jnp.asarray(m), jnp.log(jnp.asarray(s)))
    np.testing.assert_allclose(got, norm.logpdf(x, m, s), rtol=1e-5)
    np.testing.assert_allclose(ppo.gaussian_entropy(jnp.log(jnp.asarray(s))),
                               norm.entropy(m, s), rtol=1e-5)
    logits = jnp.array([[1.0, 2.0, 0.5]])
    p = np.exp([1.0, 2.0, 0.5]) / np.exp([1.0, 2.0, 0.5]).sum()
    assert float(ppo.categorical_log_prob(logits, jnp.array([1]))[0]) == pytest.approx(
        np.log(p[1]), rel=1e-6)
    assert float(ppo.categorical_entropy(logits)[0]) == pytest.approx(-(p * np.log(p)).sum(),
                                                                      rel=1e-6)
