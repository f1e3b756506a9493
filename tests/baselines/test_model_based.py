"""The model-based disjoint baseline: LQR, Luo's event trigger, and the three parts (the
minimum-power allocator's own tests are in tests/envs/test_allocation.py) run together on
the cart-pole ICPS env."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jaxcsdac.baselines import (
    AllocationConfig,
    ETCConfig,
    ETCEnv,
    LQRConfig,
    etc_trigger,
    linearize,
    lqr_gain,
    model_based_gain,
    run_model_based_episodes,
)
from jaxcsdac.baselines.lqr import solve_dare, spectral_radius
from jaxcsdac.config import ConfigError
from jaxcsdac.envs import ICPSAction, Weights, make_env
from jaxcsdac.envs.cartpole import CartPoleConfig, cartpole_dynamics
from jaxcsdac.evaluate import run_episodes

W = Weights.create(0.2, 100.0, 1.0)  # the reward weights of these tests

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def env():
    return make_env("cartpole")


# --- LQR -------------------------------------------------------------------------------


def closed_form_model(cfg: CartPoleConfig):
    """Gym's equations differentiated by hand at theta = theta_dot = 0, F = 0 (float64)."""
    m, big_m, half, g, tau = (cfg.masspole, cfg.masspole + cfg.masscart, cfg.length,
                              cfg.gravity, cfg.tau)
    den = half * (4.0 / 3.0 - m / big_m)
    th_th, th_f = g / den, -1.0 / (big_m * den)  # d thetaacc / d theta, d thetaacc / d F
    x_th, x_f = -m * half * th_th / big_m, 1.0 / big_m - m * half * th_f / big_m
    ac = np.array([[0, 1, 0, 0], [0, 0, x_th, 0], [0, 0, 0, 1], [0, 0, th_th, 0]], float)
    bc = np.array([[0], [x_f], [0], [th_f]], float)
    return np.eye(4) + tau * ac, tau * bc  # Euler: the old velocities move the positions


def test_linearization_is_the_plant_at_its_own_tau():
    for cfg in (CartPoleConfig(), CartPoleConfig(masspole=0.3, length=0.8, tau=0.01)):
        a, b = linearize(cfg)
        a_ref, b_ref = closed_form_model(cfg)
        np.testing.assert_allclose(a, a_ref, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(b, b_ref, rtol=1e-6, atol=1e-8)


def test_dare_matches_scipy():
    a, b = linearize()
    for cfg in (LQRConfig(), LQRConfig(q_x=10.0, q_theta=100.0, r=1.0)):
        x = solve_dare(a, b, cfg.q, cfg.r_matrix)
        want = scipy.linalg.solve_discrete_are(a, b, cfg.q, cfg.r_matrix)
        np.testing.assert_allclose(x, want, rtol=1e-9, atol=1e-9 * np.abs(want).max())


def test_lqr_gain_stabilizes_the_linear_model():
    a, b = linearize()
    k = lqr_gain()
    assert k.shape == (1, 4)
    rho = spectral_radius(a - b @ k)
    print(f"LQR spectral radius of A - BK: {rho:.4f}")
    assert rho < 1.0


def test_lqr_keeps_the_nonlinear_cartpole_upright_for_300_steps():
    cfg = CartPoleConfig()
    k = jnp.asarray(lqr_gain(cfg), jnp.float32)

    def run(x0):
        def step(x, _):
            u = jnp.clip(-(k @ x) / cfg.force_mag, -1.0, 1.0)  # applied every step
            x = cartpole_dynamics(x, cfg.force_mag * u[0], cfg)
            return x, x

        return jax.lax.scan(step, x0, None, length=300)[1]

    corners = np.array(np.meshgrid(*[[-0.05, 0.05]] * 4)).reshape(4, -1).T  # the init box
    traj = np.asarray(jax.jit(jax.vmap(run))(jnp.asarray(corners, jnp.float32)))
    assert np.abs(traj[..., 2]).max() < cfg.theta_threshold
    assert np.abs(traj[..., 0]).max() < cfg.constraint_x  # not even the constraint is hit
    assert np.abs(traj[:, -1]).max() < 1e-2  # and it converges to the equilibrium


def test_configs_name_the_bad_key():
    with pytest.raises(ConfigError, match="^r:"):
        LQRConfig(r=0.0)
    with pytest.raises(ConfigError, match="^q_theta:"):
        LQRConfig(q_theta=-1.0)
    with pytest.raises(ConfigError, match="^sigma:"):
        ETCConfig(sigma=1.0)
    with pytest.raises(ConfigError, match="^margin:"):
        AllocationConfig(margin=0.9)
    with pytest.raises(ConfigError, match="^bisection_iterations:"):
        AllocationConfig(bisection_iterations=0)


# --- the event trigger -----------------------------------------------------------------


def test_trigger_rule_by_hand():
    x = jnp.array([0.0, 0.0, 0.1, 0.0])
    assert int(etc_trigger(x, jnp.zeros(4), 0.5)) == 1  # nothing sent yet: always fires
    assert int(etc_trigger(x, x, 0.0)) == 0  # the state did not move
    assert int(etc_trigger(x, jnp.array([0.0, 0.0, 0.08, 0.0]), 0.1)) == 1  # 0.02 > 0.01
    assert int(etc_trigger(x, jnp.array([0.0, 0.0, 0.08, 0.0]), 0.3)) == 0  # 0.02 < 0.03


def test_last_sent_state_is_the_last_delivered_one(env):
    wrapped = ETCEnv(env)
    step = jax.jit(wrapped.step)
    j, n = env.num_subcarriers, env.num_users

    def act(power):
        assign = jnp.full((j,), n, jnp.int32).at[0].set(0)
        return ICPSAction(beta=jnp.int32(1), u=jnp.zeros((1,)), assign=assign,
                          power=jnp.zeros((j,)).at[0].set(power))

    s0 = wrapped.reset(jax.random.PRNGKey(0), W)
    np.testing.assert_array_equal(s0.x_sent, np.zeros(4))
    s1 = step(s0, act(1.0))  # delivered
    assert float(s1.info.delivered) == 1.0
    np.testing.assert_array_equal(s1.x_sent, s0.env.plant_obs)
    s2 = step(s1, act(0.0))  # sent but lost: the actuator still runs on s0's state
    assert float(s2.info.beta) == 1.0 and float(s2.info.delivered) == 0.0
    np.testing.assert_array_equal(s2.x_sent, s0.env.plant_obs)


@pytest.mark.slow
def test_fewer_updates_as_sigma_grows(env):
    updates = {}
    for sigma in (0.05, 0.2, 0.5):
        per, _ = run_model_based_episodes(env, jax.random.PRNGKey(0), 8, sigma, W)
        assert np.all(np.asarray(per["episode_length"]) == env.episode_length)
        updates[sigma] = float(np.mean(per["updates"]))
    print("updates per episode by sigma:", updates)
    u = list(updates.values())
    assert all(a > b for a, b in zip(u, u[1:], strict=False)), updates


# --- the whole baseline ----------------------------------------------------------------


def test_full_baseline_keeps_the_pole_up_and_delivers(env):
    k = model_based_gain(env)
    per, trace = run_model_based_episodes(env, jax.random.PRNGKey(42), 6, 0.2, W, k)
    per = jax.tree.map(np.asarray, per)
    assert np.all(per["episode_length"] == env.episode_length)  # never terminated
    assert np.all(per["violations"] == 0)
    assert np.all(per["updates"] > 0) and np.all(per["updates"] < env.episode_length / 2)
    np.testing.assert_array_equal(per["delivered_updates"], per["updates"])
    # every eMBB user but one while the gateway is served, all of them otherwise
    n = env.num_users
    rate = per["updates"] / env.episode_length
    np.testing.assert_allclose(per["qos_ratio"], rate * (n - 1) / n + (1 - rate), rtol=1e-5)
    assert np.all(per["mean_power_w"] > 0)
    print(f"model-based, sigma=0.2, {len(rate)} episodes: updates/episode "
          f"{per['updates'].mean():.2f}, delivery ratio "
          f"{per['delivered_updates'].sum() / per['updates'].sum():.3f}, mean tx power "
          f"{per['mean_power_w'].mean():.3e} W, mean BS power "
          f"{per['mean_bs_power_w'].mean():.4f} W")

    # exactly evaluate.run_episodes' outputs: same metrics and trace, same shapes
    def hold(state, key):
        j = env.num_subcarriers
        return ICPSAction(beta=jnp.int32(0), u=jnp.zeros((1,)),
                          assign=jnp.full((j,), env.num_users, jnp.int32), power=jnp.zeros((j,)))

    ref_per, ref_trace = run_episodes(env, hold, jax.random.PRNGKey(0), 6, W)
    assert set(per) == set(ref_per)
    assert {k: v.shape for k, v in trace.items()} == {k: v.shape for k, v in ref_trace.items()}
