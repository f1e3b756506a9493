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


# --- the contraction form ---


def _future_cost_loop(cost, terminated, done, horizon):
    """The N-step window of one env, written as a plain loop (the reference)."""
    t_len = len(cost)
    out, valid = np.zeros(t_len), np.ones(t_len)
    for k in range(t_len):
        j, cur, ok = k, cost[k], True
        for _ in range(horizon):
            if done[j]:  # the episode ended at j: terminal cost repeated, or unobserved
                ok = ok and bool(terminated[j])
                break
            if j + 1 >= t_len:  # the rollout ends first
                ok = False
                break
            j += 1
            cur = cost[j]
        out[k], valid[k] = cur, float(ok)
    return out, valid


def test_future_cost_matches_a_python_loop():
    # one env: an episode that terminates at step 4, then one truncated at 9, then the
    # rollout's end cuts the windows of the last steps
    cost = np.array([0.0, 0.2, 0.4, 0.6, 0.8, 0.0, 0.1, 0.3, 0.2, 0.1, 0.5, 0.4, 0.3])
    term = np.zeros(13)
    done = np.zeros(13)
    term[4] = done[4] = 1.0
    done[9] = 1.0  # truncation
    for horizon in (1, 2, 3, 5):
        got, ok = lyapunov.future_cost(jnp.asarray(cost)[:, None], jnp.asarray(term)[:, None],
                                       jnp.asarray(done)[:, None], horizon)
        want, want_ok = _future_cost_loop(cost, term, done, horizon)
        np.testing.assert_array_equal(np.asarray(ok)[:, 0], want_ok, err_msg=str(horizon))
        np.testing.assert_allclose(np.asarray(got)[:, 0] * want_ok, want * want_ok,
                                   err_msg=str(horizon))
    got, ok = lyapunov.future_cost(jnp.asarray(cost)[:, None], jnp.asarray(term)[:, None],
                                   jnp.asarray(done)[:, None], 3)
    assert float(got[2, 0]) == pytest.approx(0.8) and float(ok[2, 0]) == 1.0  # terminal, kept
    assert float(ok[6, 0]) == 1.0  # its window ends on the truncated step 9 itself
    assert float(ok[7, 0]) == 0.0  # its window crosses the truncation at 9
    assert float(ok[11, 0]) == 0.0  # cut by the rollout's end


def _e(cost, horizon=3, alpha3=0.1, rho=1e-3):
    cost = jnp.asarray(cost, jnp.float32)[:, None]
    z = jnp.zeros_like(cost)
    fut, ok = lyapunov.future_cost(cost, z, z, horizon)
    return lyapunov.contraction_estimate(cost, fut, ok, rho, alpha3)


def test_quick_return_gives_negative_e_and_drift_positive():
    back = [0.0, 0.5, 0.3, 0.1] + [0.0] * 12  # an excursion that ends within N steps
    drift = [0.0] + [0.1 * k for k in range(1, 16)]  # the cart keeps leaving
    e_back, n_back = _e(back)
    e_drift, n_drift = _e(drift)
    assert float(e_back) < 0.0 and float(n_back) == 3
    assert float(e_drift) > 0.0
    # a stationary violation: C_{k+N} = C_k, e = alpha3 exactly
    e_flat, _ = _e([0.4] * 16)
    assert float(e_flat) == pytest.approx(0.1, rel=1e-5)


def test_e_is_zero_with_nothing_in_lambda():
    e, count = _e([0.0] * 16)
    assert float(e) == 0.0 and float(count) == 0.0


@pytest.mark.parametrize("e, direction", [(0.5, 1), (-0.5, -1)])
def test_pi_step_signs(e, direction):
    m = lyapunov.Multiplier.create(2.0)
    new = lyapunov.pi_step(m, jnp.float32(e), jnp.float32(100), 0.2, 0.5, 0.1, 100.0, 32)
    assert np.sign(float(new.value - m.value)) == direction
    assert np.sign(float(new.integral - m.integral)) == direction
    assert float(new.e_avg) == pytest.approx(0.1 * e)


def test_violation_excess_is_the_share_in_lambda_relative_to_the_budget():
    cost = jnp.array([[0.0, 0.5], [2e-3, 1e-4], [0.0, 0.0], [0.3, 0.0]])  # 3 of 8 >= rho
    excess, n, share = lyapunov.violation_excess(cost, 1e-3, 0.125)
    assert float(share) == pytest.approx(3 / 8) and float(n) == 8.0
    assert float(excess) == pytest.approx(3 / 8 / 0.125 - 1.0)
    # under the budget lambda's PI step falls, over it it rises
    m = lyapunov.Multiplier.create(1.0)
    for budget, direction in ((0.5, -1), (0.1, 1)):
        e, n, _ = lyapunov.violation_excess(cost, 1e-3, budget)
        new = lyapunov.pi_step(m, e, n, 0.2, 0.5, 0.1, 10.0, 1)
        assert np.sign(float(new.value - m.value)) == direction


def test_pi_step_stays_in_bounds_and_skips_small_lambda_sets():
    m = lyapunov.Multiplier.create(1.0)
    low = lyapunov.pi_step(m, jnp.float32(-100.0), jnp.float32(100), 0.2, 0.5, 0.1, 5.0, 32)
    assert float(low.value) == 0.0 and float(low.integral) == 0.0
    high = lyapunov.pi_step(m, jnp.float32(100.0), jnp.float32(100), 0.2, 0.5, 0.1, 5.0, 32)
    assert float(high.value) == 5.0 and float(high.integral) == 5.0
    # fewer samples in Lambda than the minimum (an empty Lambda included): no step at all
    for count in (0.0, 31.0):
        same = lyapunov.pi_step(m, jnp.float32(3.0), jnp.float32(count), 0.2, 0.5, 0.1, 5.0,
                                32)
        assert jax.tree.map(float, same) == jax.tree.map(float, m)


def test_cost_advantage_against_a_plain_loop():
    """A^C by GAE on the cost, and the Lagrangian advantage (A_r - lambda A^C)/(1+lambda)."""
    from jaxcsdac.agents import ppo

    rng = np.random.default_rng(0)
    t_len, gamma, lam_gae = 12, 0.99, 0.95
    c = np.abs(rng.normal(size=t_len))
    v = np.abs(rng.normal(size=t_len))
    v_next = np.abs(rng.normal(size=t_len))
    term = np.zeros(t_len)
    term[5] = 1.0
    done = term.copy()
    args = [jnp.asarray(x, jnp.float32)[:, None] for x in (c, v, v_next, term, done)]
    adv_c, _ = lyapunov.cost_advantage(*args, gamma, lam_gae, terminal_cost="zero")
    # the zero form is the reward's GAE on the cost
    np.testing.assert_array_equal(np.asarray(adv_c), np.asarray(ppo.gae(*args, gamma,
                                                                          lam_gae)[0]))
    want, acc = np.zeros(t_len), 0.0
    for t in reversed(range(t_len)):
        delta = c[t] + gamma * (1 - term[t]) * v_next[t] - v[t]
        acc = delta + gamma * lam_gae * (1 - done[t]) * acc
        want[t] = acc
    np.testing.assert_allclose(np.asarray(adv_c)[:, 0], want, rtol=1e-5, atol=1e-6)
    adv_r = rng.normal(size=t_len)
    got = lyapunov.lagrangian_advantage(jnp.asarray(adv_r), adv_c[:, 0], jnp.float32(3.0))
    np.testing.assert_allclose(np.asarray(got), (adv_r - 3.0 * want) / 4.0, rtol=1e-5,
                               atol=1e-6)


def test_cost_advantage_repeats_the_terminal_cost():
    """terminal_cost="repeat": a termination bootstraps from the absorbing state's value
    C_term / (1 - gamma), by hand; the advantage still stops at the episode's end."""
    rng = np.random.default_rng(1)
    t_len, gamma, lam_gae = 10, 0.9, 0.95
    c, v, v_next = (np.abs(rng.normal(size=t_len)) for _ in range(3))
    term = np.zeros(t_len)
    term[3] = 1.0
    done = term.copy()
    done[7] = 1.0  # a truncation: bootstrap from V^C as usual
    args = [jnp.asarray(x, jnp.float32)[:, None] for x in (c, v, v_next, term, done)]
    adv_c, target = lyapunov.cost_advantage(*args, gamma, lam_gae, terminal_cost="repeat")
    want, acc = np.zeros(t_len), 0.0
    for t in reversed(range(t_len)):
        nxt = c[t] / (1 - gamma) if term[t] else v_next[t]
        delta = c[t] + gamma * nxt - v[t]
        acc = delta + gamma * lam_gae * (1 - done[t]) * acc
        want[t] = acc
    np.testing.assert_allclose(np.asarray(adv_c)[:, 0], want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(target)[:, 0], want + v, rtol=1e-5, atol=1e-5)
    # the terminal step's target is the absorbing value itself
    assert float(target[3, 0]) == pytest.approx(c[3] / (1 - gamma), rel=1e-5)


def test_falling_outside_the_bound_is_dearer_than_returning_under_repeat():
    """The two forms on a fall outside the bound: under "zero" a plant at C = 0.5 that
    falls at once has a lower discounted cost than one that returns inside the bound over
    20 steps; with the terminal cost repeated it has a higher one (exact values: V^C = 0
    everywhere and GAE lambda 1, so the advantage is the episode's discounted cost)."""
    gamma, t_len = 0.99, 30
    fall_c = np.zeros(t_len)
    fall_c[0] = 0.5
    fall_term = np.zeros(t_len)
    fall_term[0] = 1.0
    back_c = np.concatenate([np.linspace(0.5, 0.0, 20), np.zeros(t_len - 20)])
    zeros = np.zeros(t_len)

    def cost_to_go(c, term, form):
        a = [jnp.asarray(x, jnp.float32)[:, None] for x in (c, zeros, zeros, term, term)]
        # lam = 1 with zero values: the advantage is the discounted cost of the episode
        return float(lyapunov.cost_advantage(*a, gamma, 1.0, terminal_cost=form)[0][0, 0])

    back = cost_to_go(back_c, zeros, "zero")
    assert back == pytest.approx(sum(gamma ** k * x for k, x in enumerate(back_c)), rel=1e-5)
    assert cost_to_go(fall_c, fall_term, "zero") < back  # the fall looks cheap
    assert cost_to_go(fall_c, fall_term, "repeat") == pytest.approx(0.5 / (1 - gamma),
                                                                       rel=1e-5)
    assert cost_to_go(fall_c, fall_term, "repeat") > back


def test_paper_direct_target_has_no_gradient_in_u_on_cartpole():
    """Why the paper form's lambda * Delta cannot move u on cart-pole: its direct target
    C(s[k+1]) does not depend on u[k] (Euler: x[k+1] = x[k] + tau x_dot[k])."""
    from jaxcsdac.envs.cartpole import cartpole_constraint, cartpole_dynamics

    for x0 in (1.3, -1.6, 2.0):
        s = jnp.array([x0, 0.4, 0.05, -0.1], jnp.float32)
        g = jax.grad(lambda f, s=s: cartpole_constraint(cartpole_dynamics(s, f)))(5.0)
        assert float(g) == 0.0
        # two steps later it does: the cost critic's long horizon is what can see u
        g2 = jax.grad(lambda f, s=s: cartpole_constraint(
            cartpole_dynamics(cartpole_dynamics(s, f), 0.0)))(5.0)
        assert float(g2) != 0.0
