"""The CSDAC agent: cascade decisions, masks, and the stability term's reach."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcsdac.agents.csdac import AgentConfig, Batch, CSDACAgent
from jaxcsdac.agents.networks import NetworkSizes
from jaxcsdac.envs.ofdma import assignment_matrix

SIZES = NetworkSizes(base_obs=6, control=1, first_obs=20, num_users=3, num_subcarriers=4)


@pytest.fixture(scope="module")
def agent():
    return CSDACAgent(SIZES, AgentConfig(hidden=(16, 16)))


def decisions(agent, params, n=512, seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 3)
    o0 = jax.random.normal(k[0], (n, 6))
    o1 = jax.random.normal(k[1], (n, 20))
    act = jax.jit(jax.vmap(agent.act, in_axes=(None, 0, 0, 0)))
    return o0, o1, act(params, o0, o1, jax.random.split(k[2], n))


def test_subcarriers_never_assigned_twice(agent):
    params = agent.init(jax.random.PRNGKey(0))
    _, _, dec = decisions(agent, params)
    assert dec.assign.shape == (512, 4)
    assert int(dec.assign.min()) >= 0 and int(dec.assign.max()) <= SIZES.num_users
    a = jax.vmap(lambda x: assignment_matrix(x, SIZES.num_users))(dec.assign)
    assert float(a.sum(-1).max()) <= 1.0  # each sub-carrier: at most one user
    assert set(np.unique(dec.beta)) == {0, 1}


def test_periodic_always_updates():
    agent = CSDACAgent(SIZES, AgentConfig(hidden=(16,), periodic=True))
    _, _, dec = decisions(agent, agent.init(jax.random.PRNGKey(0)))
    assert int(dec.beta.min()) == 1


def make_batch(agent, params, beta_value=None):
    o0, o1, dec = decisions(agent, params, n=64)
    beta = dec.beta if beta_value is None else jnp.full_like(dec.beta, beta_value)
    z = jnp.zeros(64)
    return Batch(
        obs0=o0, obs1=o1, next_obs0=o0 + 0.1, beta=beta, u_raw=dec.u_raw,
        u_applied=jnp.clip(dec.u_raw, -1, 1), assign=dec.assign,
        power_level=dec.power_level, logp_h0=dec.logp_h0, logp_l0=dec.logp_l0,
        logp_h1=dec.logp_h1, logp_l1=dec.logp_l1,
        adv0=jax.random.normal(jax.random.PRNGKey(5), (64,)), target0=z,
        adv1=jax.random.normal(jax.random.PRNGKey(6), (64,)), target1=z, target_c=z,
        constraint=jnp.abs(jax.random.normal(jax.random.PRNGKey(7), (64,))),
        terminated=z, replay=jnp.ones(64),
    )


def test_control_policy_gets_no_ppo_gradient_without_updates():
    """pi_L0's surrogate is masked at beta = 0; with lambda = 0 nothing else reaches it."""
    agent = CSDACAgent(SIZES, AgentConfig(hidden=(16,), lyapunov=False))
    params = agent.init(jax.random.PRNGKey(0))
    grad = jax.jit(jax.grad(lambda p, mb: agent.loss(p, jnp.float32(0.0), mb,
                                                     jax.random.PRNGKey(1))[0]))
    g = grad(params, make_batch(agent, params, beta_value=0))
    flat = jax.tree.leaves(g["pi_l0"])
    assert all(float(jnp.abs(x).max()) == 0.0 for x in flat)
    g1 = grad(params, make_batch(agent, params, beta_value=1))
    assert any(float(jnp.abs(x).max()) > 0.0 for x in jax.tree.leaves(g1["pi_l0"]))


def test_stability_term_reaches_both_base_actors_not_gamma():
    """The paper form's lambda * Delta (and the contraction form's reparam gradient)."""
    for cfg in (AgentConfig(hidden=(16, 16), lyapunov_form="paper"),
                AgentConfig(hidden=(16, 16), lyapunov_gradient="reparam")):
        _check_stability_term_reach(CSDACAgent(SIZES, cfg))


def _check_stability_term_reach(agent):
    params = agent.init(jax.random.PRNGKey(0))
    # Make Gamma_C non-trivial so that its input gradients are non-zero.
    params = jax.tree.map(lambda x: x * 3.0, params)
    mb = make_batch(agent, params)
    key = jax.random.PRNGKey(1)

    @jax.jit
    def stab_only(p):
        _, diag = agent.loss(p, jnp.float32(1.0), mb, key)
        return diag["delta"]

    def total(p, lam):
        return agent.loss(p, lam, mb, key)[0]

    grad = jax.jit(jax.grad(total))
    g_big = grad(params, jnp.float32(10.0))
    g_small = grad(params, jnp.float32(1e-3))
    for name in ("pi_h0", "pi_l0"):
        diff = jax.tree.map(lambda a, b: jnp.abs(a - b).max(), g_big[name], g_small[name])
        assert max(float(x) for x in jax.tree.leaves(diff)) > 0.0, name
    for name in ("gamma_c", "pi_h1", "pi_l1", "v0", "v1"):  # lambda does not reach them
        diff = jax.tree.map(lambda a, b: jnp.abs(a - b).max(), g_big[name], g_small[name])
        assert max(float(x) for x in jax.tree.leaves(diff)) < 1e-6, name
    assert np.isfinite(float(stab_only(params)))


def test_unassigned_subcarriers_do_not_count_in_power_log_prob(agent):
    params = agent.init(jax.random.PRNGKey(0))
    o0 = jnp.zeros(6)
    o1 = jnp.zeros(20)
    keys = jax.random.split(jax.random.PRNGKey(3), 256)
    dec = jax.jit(jax.vmap(agent.act, in_axes=(None, None, None, 0)))(params, o0, o1, keys)
    none = (dec.assign == SIZES.num_users).all(-1)
    assert bool(jnp.all(jnp.where(none, dec.logp_l1 == 0.0, True)))


def test_cost_critic_form_has_no_delta_term_and_fits_its_target(agent):
    """Contraction form (the default): lambda acts through the batch's advantage only, so the
    loss's gradient does not depend on lambda; Gamma_C(s) >= 0 regresses on target_c."""
    assert agent.cost_critic
    params = agent.init(jax.random.PRNGKey(0))
    mb = make_batch(agent, params).replace(target_c=jnp.full(64, 0.7))
    key = jax.random.PRNGKey(1)
    grad = jax.jit(jax.grad(lambda p, lam: agent.loss(p, lam, mb, key)[0]))
    g_big = grad(params, jnp.float32(10.0))
    g_small = grad(params, jnp.float32(0.0))
    for a, b in zip(jax.tree.leaves(g_big), jax.tree.leaves(g_small), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    vc = agent.cost_value(params, mb.obs0)
    assert vc.shape == (64,) and float(vc.min()) >= 0.0
    _, diag = jax.jit(agent.loss)(params, jnp.float32(1.0), mb, key)
    want = 0.5 * float(((vc - 0.7) ** 2).mean())
    assert float(diag["loss_gamma_c"]) == pytest.approx(want, rel=1e-5)
    assert float(diag["delta"]) == 0.0
    assert any(float(jnp.abs(x).max()) > 0 for x in jax.tree.leaves(g_big["gamma_c"]))
