"""The CSDAC agent: cascade decisions, masks, and the stability term's reach."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcsdac.agents.csdac import AgentConfig, Batch, CSDACAgent
from jaxcsdac.agents.networks import NetworkSizes
from jaxcsdac.envs.ofdma import assignment_matrix

SIZES = NetworkSizes(base_obs=6, control=1, first_obs=22, num_users=3, num_subcarriers=4,
                     channel_features=3)


@pytest.fixture(scope="module")
def agent():
    return CSDACAgent(SIZES, AgentConfig(hidden=(16, 16)))


def decisions(agent, params, n=512, seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 3)
    o0 = jax.random.normal(k[0], (n, 6))
    o1 = jax.random.normal(k[1], (n, 22))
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


def test_critics_once_over_a_trajectory_equal_each_steps_own(agent):
    """``decide`` then one ``with_values`` over (T, B) (the rollout's way) gives what ``act``
    gives per env and step: the same decision, each critic evaluated at its own state."""
    params = agent.init(jax.random.PRNGKey(0))
    o0, o1, dec = decisions(agent, params, n=24)
    decide = jax.vmap(agent.decide, in_axes=(None, 0, 0, 0))
    keys = jax.random.split(jax.random.split(jax.random.PRNGKey(0), 3)[2], 24)
    bare = decide(params, o0, o1, keys)
    assert float(jnp.abs(bare.v0).max()) == 0.0 and float(jnp.abs(bare.v_l1).max()) == 0.0
    shape = lambda x: x.reshape((4, 6) + x.shape[1:])  # noqa: E731 - (T, B) of 24 samples
    full = agent.with_values(params, jax.tree.map(shape, bare), shape(o0), shape(o1))
    for name in ("beta", "assign", "power_level", "logp_l1", "v0", "v1", "vc", "v_l1"):
        np.testing.assert_allclose(np.asarray(getattr(full, name)),
                                   np.asarray(shape(getattr(dec, name))), rtol=1e-5,
                                   atol=1e-6, err_msg=name)
    assert float(jnp.abs(full.v_l1).max()) > 0.0  # the per-sub-carrier critic is on


def test_send_floor_draws_from_the_mixture_and_records_its_probability():
    """send_floor f: P(beta = 1) = f + (1 - f) pi_H0(1) by hand, the recorded log-prob is
    that behaviour probability's (the PPO ratio's denominator), and the test policy
    (deterministic) is pi_H0's own argmax; f = 0 is the plain draw, bit for bit."""
    plain = CSDACAgent(SIZES, AgentConfig(hidden=(16, 16)))
    floored = CSDACAgent(SIZES, AgentConfig(hidden=(16, 16), send_floor=0.3))
    logits = jnp.array([[2.0, -1.0], [0.0, 0.0]])
    p1 = np.exp(-1.0) / (np.exp(2.0) + np.exp(-1.0))
    q = np.exp(np.asarray(jax.nn.log_softmax(floored.behaviour_trigger_logits(logits))))
    np.testing.assert_allclose(q[:, 1], [0.3 + 0.7 * p1, 0.3 + 0.7 * 0.5], rtol=1e-6)
    np.testing.assert_allclose(q.sum(-1), 1.0, rtol=1e-6)
    assert plain.behaviour_trigger_logits(logits) is logits

    params = plain.init(jax.random.PRNGKey(0))
    o0, o1, dec = decisions(plain, params, n=4096)
    _, _, dec_f = decisions(floored, params, n=4096)
    p_send = np.exp(np.asarray(plain.trigger_logits(params, o0)))
    p_send = p_send[:, 1] / p_send.sum(-1)
    want = 0.3 + 0.7 * p_send
    assert abs(float(dec_f.beta.mean()) - want.mean()) < 4 * np.sqrt(0.25 / 4096)
    recorded = np.where(np.asarray(dec_f.beta) == 1, want, 1.0 - want)
    np.testing.assert_allclose(np.exp(np.asarray(dec_f.logp_h0)), recorded, rtol=1e-5)
    np.testing.assert_allclose(np.exp(np.asarray(dec.logp_h0)),
                               np.where(np.asarray(dec.beta) == 1, p_send, 1 - p_send),
                               rtol=1e-5)
    greedy = jax.vmap(lambda a, b, k: floored.act(params, a, b, k, deterministic=True))(
        o0[:64], o1[:64], jax.random.split(jax.random.PRNGKey(1), 64))
    np.testing.assert_array_equal(np.asarray(greedy.beta), (p_send[:64] > 0.5).astype(int))


def test_send_floor_warm_start_falls_linearly_to_send_floor():
    """send_floor_start 0.8 over the first 25% of the run, then send_floor 0.1: the floor
    at a few progress points by hand, and the mixture drawn from the floor passed in."""
    agent = CSDACAgent(SIZES, AgentConfig(hidden=(16, 16), send_floor=0.1,
                                          send_floor_start=0.8, send_floor_decay=0.25))
    at = [float(agent.send_floor_at(jnp.float32(p))) for p in (0.0, 0.125, 0.25, 0.6)]
    np.testing.assert_allclose(at, [0.8, 0.45, 0.1, 0.1], rtol=1e-6)
    logits = jnp.array([[3.0, -3.0]])
    p1 = 1.0 / (1.0 + np.exp(6.0))
    q = np.exp(np.asarray(jax.nn.log_softmax(
        agent.behaviour_trigger_logits(logits, jnp.float32(0.45)))))
    np.testing.assert_allclose(q[0, 1], 0.45 + 0.55 * p1, rtol=1e-6)
    # a warm start that ends at send_floor = 0 is the plain draw once it is over
    warm = CSDACAgent(SIZES, AgentConfig(hidden=(16, 16), send_floor_start=0.5,
                                         send_floor_decay=0.5))
    assert warm.floored and float(warm.send_floor_at(jnp.float32(0.7))) == 0.0
    q0 = jax.nn.log_softmax(warm.behaviour_trigger_logits(logits, jnp.float32(0.0)))
    np.testing.assert_allclose(np.asarray(q0), np.asarray(jax.nn.log_softmax(logits)),
                               rtol=1e-6)
    assert not CSDACAgent(SIZES, AgentConfig(hidden=(16,))).floored


def test_hold_floor_forces_holds_beside_the_send_floor():
    """hold_floor h with send floor f: P(beta = 1) = f + (1 - f - h) pi_H0(1) by hand, the
    draws follow it and record its log-prob; the greedy test trigger is pi_H0's argmax."""
    agent = CSDACAgent(SIZES, AgentConfig(hidden=(16, 16), send_floor=0.2, hold_floor=0.3))
    assert agent.floored
    logits = jnp.array([[2.0, -1.0], [0.0, 0.0], [-4.0, 4.0]])
    p1 = np.asarray(jax.nn.softmax(logits))[:, 1]
    q = np.exp(np.asarray(jax.nn.log_softmax(agent.behaviour_trigger_logits(logits))))
    np.testing.assert_allclose(q[:, 1], 0.2 + 0.5 * p1, rtol=1e-6)
    np.testing.assert_allclose(q[:, 0], 0.3 + 0.5 * (1 - p1), rtol=1e-6)
    # the floor passed in (the warm start's) replaces send_floor; holds alone with f = 0
    q0 = np.exp(np.asarray(jax.nn.log_softmax(
        agent.behaviour_trigger_logits(logits, jnp.float32(0.0)))))
    np.testing.assert_allclose(q0[:, 1], 0.7 * p1, rtol=1e-5)

    params = agent.init(jax.random.PRNGKey(0))
    o0, o1, dec = decisions(agent, params, n=4096)
    p_send = np.asarray(jax.nn.softmax(agent.trigger_logits(params, o0)))[:, 1]
    want = 0.2 + 0.5 * p_send
    assert abs(float(dec.beta.mean()) - want.mean()) < 4 * np.sqrt(0.25 / 4096)
    recorded = np.where(np.asarray(dec.beta) == 1, want, 1.0 - want)
    np.testing.assert_allclose(np.exp(np.asarray(dec.logp_h0)), recorded, rtol=1e-5)
    greedy = jax.vmap(lambda a, b, k: agent.act(params, a, b, k, deterministic=True))(
        o0[:64], o1[:64], jax.random.split(jax.random.PRNGKey(1), 64))
    np.testing.assert_array_equal(np.asarray(greedy.beta), (p_send[:64] > 0.5).astype(int))


def test_held_input_is_the_sample_or_pi_l0s_mean():
    """held_input=sample: the ZOH keeps the sent u itself (the paper's); =mean: pi_L0's mean
    for the beta drawn, while u_raw (what is sent and its log-prob) stays the noisy draw."""
    sample = CSDACAgent(SIZES, AgentConfig(hidden=(16,)))
    mean = CSDACAgent(SIZES, AgentConfig(hidden=(16,), held_input="mean"))
    params = sample.init(jax.random.PRNGKey(0))
    o0, o1, a = decisions(sample, params)
    _, _, b = decisions(mean, params)
    np.testing.assert_array_equal(np.asarray(a.u_hold), np.asarray(a.u_raw))
    np.testing.assert_array_equal(np.asarray(b.u_raw), np.asarray(a.u_raw))
    # Two configs are two programs: XLA may fuse the log-prob's sum differently (an ulp).
    np.testing.assert_allclose(np.asarray(b.logp_l0), np.asarray(a.logp_l0), rtol=1e-6,
                               atol=1e-6)
    mu, _ = mean.nets.control_policy.apply(params["pi_l0"], mean._control_input(o0, b.beta))
    # The same mean in another program (the vmapped act vs one apply): float32 rounding
    # differs between CPUs' kernels by an ulp of the net's O(1) activations.
    np.testing.assert_allclose(np.asarray(b.u_hold), np.asarray(mu), rtol=1e-5, atol=1e-6)
    assert float(np.abs(np.asarray(b.u_hold - b.u_raw)).max()) > 0.1  # noise not held


def test_lambda_delay_holds_lambda_then_steps_it():
    """lambda_delay 0.3: before 30% of the run no PI step (lambda stays lambda_init); after
    it one step, integral + ki e and the proportional term on e_avg, by hand."""
    from jaxcsdac.agents.lyapunov import Multiplier

    agent = CSDACAgent(SIZES, AgentConfig(hidden=(16,), lambda_delay=0.3, lambda_ki=0.05,
                                          lambda_kp=0.1, lambda_ema=0.1))
    m = Multiplier.create(1.0)
    e, count = jnp.float32(0.4), jnp.float32(500)
    held = agent.step_multiplier(m, e, count, jnp.float32(0.29))
    assert float(held.value) == 1.0 and float(held.e_avg) == 0.0
    stepped = agent.step_multiplier(m, e, count, jnp.float32(0.3))
    np.testing.assert_allclose(float(stepped.value), 1.0 + 0.05 * 0.4 + 0.1 * 0.04, rtol=1e-6)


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
        adv_l1=jax.random.normal(jax.random.PRNGKey(8), (64, SIZES.num_subcarriers)),
        target_l1=jnp.zeros((64, SIZES.num_subcarriers)),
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


def test_trigger_entropy_coefficient_reaches_the_trigger_alone():
    """trigger_entropy_coef weighs pi_H0's entropy bonus, entropy_coef pi_H1's: changing
    one moves its own policy's gradient by exactly that coefficient times the gradient of
    the entropy, and leaves every other network's gradient unchanged."""
    base = AgentConfig(hidden=(16, 16))
    params = CSDACAgent(SIZES, base).init(jax.random.PRNGKey(0))
    mb = make_batch(CSDACAgent(SIZES, base), params)
    key = jax.random.PRNGKey(1)

    def grads(**kw):
        agent = CSDACAgent(SIZES, AgentConfig(hidden=(16, 16), **kw))
        return jax.jit(jax.grad(lambda p: agent.loss(p, jnp.float32(1.0), mb, key)[0]))(params)

    def ent_h0(p):  # the trigger's mean entropy on the minibatch, by hand
        logits = CSDACAgent(SIZES, base).trigger_logits(p, mb.obs0)
        logp = jax.nn.log_softmax(logits)
        return -(jnp.exp(logp) * logp).sum(-1).mean()

    g0 = grads(trigger_entropy_coef=0.0, entropy_coef=0.0)
    g1 = grads(trigger_entropy_coef=0.5, entropy_coef=0.0)
    g_ent = jax.grad(ent_h0)(params)["pi_h0"]
    for a, b, e in zip(jax.tree.leaves(g1["pi_h0"]), jax.tree.leaves(g0["pi_h0"]),
                       jax.tree.leaves(g_ent), strict=True):
        np.testing.assert_allclose(np.asarray(a - b), -0.5 * np.asarray(e), atol=1e-6)
    assert max(float(jnp.abs(x).max()) for x in jax.tree.leaves(g_ent)) > 1e-4
    for name in params:
        if name != "pi_h0":
            for a, b in zip(jax.tree.leaves(g1[name]), jax.tree.leaves(g0[name]), strict=True):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
    g2 = grads(trigger_entropy_coef=0.0, entropy_coef=0.5)  # pi_H1's coefficient
    for a, b in zip(jax.tree.leaves(g2["pi_h0"]), jax.tree.leaves(g0["pi_h0"]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert any(float(jnp.abs(a - b).max()) > 0 for a, b in
               zip(jax.tree.leaves(g2["pi_h1"]), jax.tree.leaves(g0["pi_h1"]), strict=True))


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
    o1 = jnp.zeros(22)
    keys = jax.random.split(jax.random.PRNGKey(3), 256)
    dec = jax.jit(jax.vmap(agent.act, in_axes=(None, None, None, 0)))(params, o0, o1, keys)
    assert dec.logp_l1.shape == (256, SIZES.num_subcarriers)  # one per sub-carrier
    none = dec.assign == SIZES.num_users
    assert bool(jnp.all(jnp.where(none, dec.logp_l1 == 0.0, True)))
    assert bool(jnp.any(dec.logp_l1 != 0.0))


@pytest.mark.parametrize("power_policy", ["subcarrier", "joint"])
def test_power_std_floor_bounds_pi_l1s_spread_and_leaves_its_mean(power_policy):
    """Below the floor pi_L1's std is the floor (its log-std starts at -3, exp(-3) = 0.05);
    above it, and for the mean, nothing changes."""
    o1 = jax.random.normal(jax.random.PRNGKey(1), (64, 23))
    assign = jax.random.randint(jax.random.PRNGKey(2), (64, 4), 0, SIZES.num_users + 1)
    plain = CSDACAgent(SIZES, AgentConfig(hidden=(16,), power_policy=power_policy))
    params = plain.init(jax.random.PRNGKey(0))
    mean, log_std = plain.power_distribution(params, o1, assign)
    for floor, want in ((0.2, np.log(0.2)), (0.01, -3.0)):
        agent = CSDACAgent(SIZES, AgentConfig(hidden=(16,), power_policy=power_policy,
                                              power_std_floor=floor))
        m, ls = agent.power_distribution(params, o1, assign)
        np.testing.assert_allclose(np.asarray(ls), want, rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(m), np.asarray(mean))
    np.testing.assert_allclose(np.asarray(log_std), -3.0)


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


def test_subcarrier_features_take_each_subcarriers_own_user():
    """x_j: onehot of A_j, the gain feature of A_j (per user, or per (user, sub-carrier)
    pair under fading), beta; zero gain where unassigned or unobserved."""
    n, j = SIZES.num_users, SIZES.num_subcarriers
    head = np.zeros(n + j * (n + 1))
    assign = jnp.array([2, 0, 3, 2], jnp.int32)  # sub-carrier 2 unassigned (N = 3)
    per_user = CSDACAgent(SIZES, AgentConfig(hidden=(8,)))
    obs = jnp.asarray(np.concatenate([head, [0.1, 0.2, 0.3], [1.0]]), jnp.float32)
    x = np.asarray(per_user.subcarrier_features(obs, assign))
    assert x.shape == (j, n + 3)
    np.testing.assert_array_equal(x[:, : n + 1].argmax(-1), [2, 0, 3, 2])
    np.testing.assert_allclose(x[:, n + 1], [0.3, 0.1, 0.0, 0.3])
    np.testing.assert_array_equal(x[:, n + 2], 1.0)
    fading = NetworkSizes(base_obs=6, control=1, first_obs=n + j * (n + 1) + n * j,
                          num_users=n, num_subcarriers=j, channel_features=n * j)
    gains = np.arange(n * j, dtype=float).reshape(n, j) / 100  # user-major (N, J)
    obs = jnp.asarray(np.concatenate([head, gains.ravel(), [0.0]]), jnp.float32)
    x = np.asarray(CSDACAgent(fading, AgentConfig(hidden=(8,))).subcarrier_features(obs, assign))
    np.testing.assert_allclose(x[:, n + 1], [gains[2, 0], gains[0, 1], 0.0, gains[2, 3]],
                               rtol=1e-6)
    np.testing.assert_array_equal(x[:, n + 2], 0.0)
    blind = NetworkSizes(base_obs=6, control=1, first_obs=n + j * (n + 1), num_users=n,
                         num_subcarriers=j)
    obs = jnp.asarray(np.concatenate([head, [1.0]]), jnp.float32)
    x = np.asarray(CSDACAgent(blind, AgentConfig(hidden=(8,))).subcarrier_features(obs, assign))
    np.testing.assert_array_equal(x[:, n + 1], 0.0)


def test_network_sizes_check_the_first_obs_layout():
    with pytest.raises(ValueError, match="channel_features"):
        NetworkSizes(base_obs=6, control=1, first_obs=24, num_users=3, num_subcarriers=4,
                     channel_features=5)
    with pytest.raises(ValueError, match="first_obs"):
        NetworkSizes(base_obs=6, control=1, first_obs=21, num_users=3, num_subcarriers=4,
                     channel_features=3)


@pytest.mark.parametrize("credit", ["subcarrier", "shared"])
def test_power_policy_learns_from_its_own_advantage_only(credit):
    """Per-sub-carrier credit: pi_L1's gradient comes from adv_l1, not from R^1's adv1;
    shared (the paper's): the reverse. V^L1 exists only with per-sub-carrier credit."""
    for policy in ("subcarrier", "joint"):
        agent = CSDACAgent(SIZES, AgentConfig(hidden=(16,), power_policy=policy,
                                              power_advantage=credit))
        params = agent.init(jax.random.PRNGKey(0))
        assert ("v_l1" in params) == (credit == "subcarrier")
        assert set(params) == set(agent.network_names)
        mb = make_batch(agent, params)
        grad = jax.jit(jax.grad(lambda p, b, a=agent: a.loss(p, jnp.float32(0.0), b,
                                                             jax.random.PRNGKey(1))[0]))
        base = grad(params, mb)["pi_l1"]
        moved_adv1 = grad(params, mb.replace(adv1=-mb.adv1))["pi_l1"]
        moved_adv_l1 = grad(params, mb.replace(adv_l1=-mb.adv_l1))["pi_l1"]
        same = lambda a, b: all(np.array_equal(np.asarray(x), np.asarray(y))  # noqa: E731
                                for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b),
                                                strict=True))
        own, other = ((moved_adv_l1, moved_adv1) if credit == "subcarrier"
                      else (moved_adv1, moved_adv_l1))
        assert same(base, other), (policy, credit)
        assert not same(base, own), (policy, credit)


def test_per_subcarrier_surrogate_by_hand():
    """With per-sub-carrier credit, pi_L1's loss is PPO's clipped objective with one ratio
    per held sub-carrier, averaged over the held ones, on the normalized adv_l1."""
    agent = CSDACAgent(SIZES, AgentConfig(hidden=(16,)))
    params = agent.init(jax.random.PRNGKey(2))
    mb = make_batch(agent, params)
    # the behaviour log-probs of another policy, so that ratios differ from 1 and some clip
    mb = mb.replace(logp_l1=mb.logp_l1 + 0.3 * jax.random.normal(jax.random.PRNGKey(9),
                                                                   mb.logp_l1.shape))
    _, diag = agent.loss(params, jnp.float32(0.0), mb, jax.random.PRNGKey(1))
    from jaxcsdac.agents.csdac import cascade_first_obs
    mean, log_std = agent.power_distribution(params, cascade_first_obs(mb.obs1, mb.beta),
                                             mb.assign)
    mean, log_std, level = (np.asarray(a, np.float64) for a in (mean, log_std,
                                                                 mb.power_level))
    held = np.asarray(mb.assign) < SIZES.num_users
    logp = -0.5 * ((level - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    ratio = np.exp(logp - np.asarray(mb.logp_l1, np.float64))
    adv = np.asarray(mb.adv_l1, np.float64)
    adv = (adv - adv[held].mean()) / (adv[held].std() + 1e-8)
    obj = np.minimum(ratio * adv, np.clip(ratio, 0.8, 1.2) * adv)
    assert (np.abs(ratio[held] - 1) > 0.2).any()
    assert float(diag["loss_pi_l1"]) == pytest.approx(-obj[held].mean(), rel=1e-4)


def test_no_subcarrier_for_an_idle_gateway():
    """mask_idle_urllc: at beta = 0 pi_H1 never gives the URLLC user (index 0) a
    sub-carrier; at beta = 1 it may, and without the mask it may at either."""
    for masked in (True, False):
        agent = CSDACAgent(SIZES, AgentConfig(hidden=(16,), mask_idle_urllc=masked))
        _, _, dec = decisions(agent, agent.init(jax.random.PRNGKey(0)), n=2048)
        beta, to_gateway = np.asarray(dec.beta), (np.asarray(dec.assign) == 0).any(-1)
        assert to_gateway[beta == 1].any()
        assert to_gateway[beta == 0].any() != masked
        assert np.isfinite(np.asarray(dec.logp_h1)).all()


@pytest.mark.parametrize("inversion", [True, False])
def test_channel_inversion_gives_every_distance_the_same_snr(inversion):
    """With power_inversion and pi_L1's MLP output held constant, the mean powers given to
    users at 10, 25 and 50 m meet them at one SNR (computed here from the path loss, in
    float64); without it they get one power, so their SNRs span the gains' 21 dB."""
    from jaxcsdac.envs import ofdma
    from jaxcsdac.train.loop import make_train
    tr = make_train({"env": "cartpole", "power_inversion": inversion})
    env, agent = tr.env, tr.agent
    params = agent.init(jax.random.PRNGKey(0))
    last = max(k for k in params["pi_l1"]["params"]["MLP_0"] if k.startswith("Dense"))
    params["pi_l1"]["params"]["MLP_0"][last]["kernel"] *= 0.0  # raw = the init bias
    n, j = env.num_users, env.num_subcarriers
    dist = np.full(n, 30.0)
    dist[:3] = [10.0, 25.0, 50.0]
    channel = ofdma.ChannelState(distance=jnp.asarray(dist, jnp.float32),
                                 fading=jnp.ones((n, j), jnp.float32))
    head = np.zeros(n + j * (n + 1))
    obs = jnp.asarray(np.concatenate([head, env._channel_features(channel), [1.0]]),
                      jnp.float32)
    assign = jnp.asarray(list(range(3)) + [n] * (j - 3), jnp.int32)
    mean, _ = agent.power_distribution(params, obs, assign)
    level = np.asarray(mean, np.float64)[:3]
    p = env.params
    lo, hi = np.log10(p.min_power_w), np.log10(p.max_power_w)
    power_w = 10.0 ** (lo + level * (hi - lo))
    snr_db = 10 * np.log10(power_w * p.loss_factor * dist[:3] ** -p.path_loss_exponent
                           / p.noise_w)
    if inversion:
        np.testing.assert_allclose(snr_db, snr_db[0], atol=1e-3)
        np.testing.assert_allclose(level[0] - level[2],
                                   -env.inversion_slope * 30 * np.log10(5.0) / 20, rtol=1e-4)
    else:
        np.testing.assert_allclose(level, level[0], atol=1e-6)
        np.testing.assert_allclose(snr_db[0] - snr_db[2], 30 * np.log10(5.0), rtol=1e-4)


def test_the_trigger_sees_the_candidate_input_but_sends_no_gradient_into_it():
    """trigger_candidate: pi_H0's logits move with pi_L0's mean at beta = 1 (what would be
    sent), and pi_H0's loss leaves pi_L0's parameters alone through that input."""
    agent = CSDACAgent(SIZES, AgentConfig(hidden=(16, 16), trigger_candidate=True))
    params = agent.init(jax.random.PRNGKey(0))
    assert params["pi_h0"]["params"]["Dense_0"]["kernel"].shape[0] == 6 + 1
    o0 = jax.random.normal(jax.random.PRNGKey(1), (8, 6))
    base = agent.trigger_logits(params, o0)
    moved = jax.tree.map(lambda x: x + 0.5, params["pi_l0"])
    other = agent.trigger_logits({**params, "pi_l0": moved}, o0)
    assert float(jnp.abs(other - base).max()) > 0.0
    grads = jax.grad(lambda p: agent.trigger_logits(p, o0).sum())(params)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads["pi_l0"]))
    assert any(float(jnp.abs(g).max()) > 0.0 for g in jax.tree.leaves(grads["pi_h0"]))
    _, _, dec = decisions(agent, params)  # the cascade acts with it
    assert set(np.unique(dec.beta)) == {0, 1}


def test_one_control_evaluation_with_the_candidate_changes_nothing_that_counts(monkeypatch):
    """trigger_candidate evaluates pi_L0 once, at beta = 1, for the candidate and for u. Against
    pi_L0 evaluated at each step's own beta: the same beta, the same u and log-prob where
    beta = 1, and the same loss and gradients (pi_L0's loss is masked at beta = 0)."""
    agent = CSDACAgent(SIZES, AgentConfig(hidden=(16, 16), trigger_candidate=True))
    params = agent.init(jax.random.PRNGKey(0))
    mb = make_batch(agent, params)
    key = jax.random.PRNGKey(1)
    o0, o1, once = decisions(agent, params)
    loss = jax.value_and_grad(lambda p: agent.loss(p, jnp.float32(1.0), mb, key)[0])(params)

    own_beta = CSDACAgent._control_distribution
    monkeypatch.setattr(CSDACAgent, "_control_distribution",
                        lambda self, p, obs0, beta, at_send=None: own_beta(self, p, obs0, beta))
    _, _, twice = decisions(agent, params)
    ref = jax.value_and_grad(lambda p: agent.loss(p, jnp.float32(1.0), mb, key)[0])(params)

    np.testing.assert_array_equal(np.asarray(once.beta), np.asarray(twice.beta))
    sent = np.asarray(once.beta) == 1
    assert 0 < sent.sum() < sent.size
    np.testing.assert_allclose(np.asarray(once.u_raw)[sent], np.asarray(twice.u_raw)[sent],
                               rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(once.logp_l0)[sent],
                               np.asarray(twice.logp_l0)[sent], rtol=1e-5)
    assert not np.allclose(np.asarray(once.u_raw)[~sent], np.asarray(twice.u_raw)[~sent])
    np.testing.assert_allclose(float(loss[0]), float(ref[0]), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(loss[1]), jax.tree.leaves(ref[1]), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
