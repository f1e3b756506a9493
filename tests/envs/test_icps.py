"""The fused ICPS env: zero-order hold, packet drop, truncation, auto-reset, config errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcsdac.agents.csdac import cascade_first_obs
from jaxcsdac.config import ConfigError
from jaxcsdac.envs import ICPSAction, Weights, make_env

W = Weights.create(0.2, 100.0, 1.0)  # the reward weights of these tests


def action(env, beta, u, urllc_power=1.0):
    """beta/u for the plant; sub-carrier 0 to the URLLC user at ``urllc_power`` W."""
    j, n = env.num_subcarriers, env.num_users
    assign = jnp.full((j,), n, jnp.int32).at[0].set(0)
    power = jnp.zeros((j,)).at[0].set(urllc_power)
    return ICPSAction(beta=jnp.int32(beta), u=jnp.atleast_1d(jnp.float32(u)), assign=assign,
                      power=power)


@pytest.fixture(scope="module")
def env():
    return make_env("cartpole")


@pytest.fixture(scope="module")
def step(env):
    return jax.jit(env.step)


def test_zero_order_hold(env, step):
    s = env.reset(jax.random.PRNGKey(0), W)
    s = step(s, action(env, 1, 0.7))
    assert float(s.info.delivered) == 1.0
    np.testing.assert_allclose(s.info.u_applied, [0.7])
    s = step(s, action(env, 0, -0.9))  # no update: the actuator keeps 0.7
    assert float(s.info.delivered) == 0.0
    np.testing.assert_allclose(s.info.u_applied, [0.7])
    np.testing.assert_allclose(s.obs.base[-1], 0.7)  # the held input is observed
    assert float(s.obs.base[-2]) == 0.0  # beta[k-1]


def test_held_input_other_than_the_sent_one(env, step):
    """u_hold: the send step applies u, the steps after it hold u_hold (and observe it); a
    lost update keeps the older hold."""
    s = env.reset(jax.random.PRNGKey(0), W)
    s = step(s, action(env, 1, 0.7).replace(u_hold=jnp.array([0.2])))
    np.testing.assert_allclose(s.info.u_applied, [0.7])
    np.testing.assert_allclose(s.obs.base[-1], 0.2)  # what beta = 0 would apply next
    s = step(s, action(env, 0, -0.9).replace(u_hold=jnp.array([-0.4])))
    np.testing.assert_allclose(s.info.u_applied, [0.2])
    np.testing.assert_allclose(s.obs.base[-1], 0.2)
    s = step(s, action(env, 1, 0.9, urllc_power=1e-9).replace(u_hold=jnp.array([0.6])))
    assert float(s.info.delivered) == 0.0
    np.testing.assert_allclose(s.info.u_applied, [0.2])
    np.testing.assert_allclose(s.obs.base[-1], 0.2)


def test_packet_drop_on_outage(env, step):
    s = env.reset(jax.random.PRNGKey(0), W)
    s = step(s, action(env, 1, 0.5))
    s = step(s, action(env, 1, -0.5, urllc_power=1e-9))  # far too little power
    assert float(s.info.beta) == 1.0 and float(s.info.delivered) == 0.0
    assert float(s.info.qos[0]) == 0.0
    np.testing.assert_allclose(s.info.u_applied, [0.5])  # lost update: old input held
    assert float(s.reward_base) == pytest.approx(1.0 - float(W.mu1))  # the update still costs


def test_no_drop_when_disabled():
    env = make_env("cartpole", drop_on_outage=False)
    s = env.reset(jax.random.PRNGKey(0), W)
    s = env.step(s, action(env, 1, -0.5, urllc_power=1e-9))
    assert float(s.info.delivered) == 1.0
    np.testing.assert_allclose(s.info.u_applied, [-0.5])


def test_plant_matches_applied_input(env, step):
    from jaxcsdac.envs.cartpole import cartpole_dynamics

    s0 = env.reset(jax.random.PRNGKey(4), W)
    s1 = step(s0, action(env, 1, 0.3))
    np.testing.assert_allclose(s1.plant, cartpole_dynamics(s0.plant, jnp.float32(3.0)),
                               rtol=1e-6)


def test_episodes_truncate_at_300_and_auto_reset():
    env = make_env("cartpole", theta_threshold=1e6, x_threshold=1e6, constraint_x=1e5)

    def body(s, k):
        s = env.step(s, env.random_action(k))
        return s, (s.done, s.info.truncated, s.info.terminated, s.info.episode_step, s.t)

    s = env.reset(jax.random.PRNGKey(0), W)
    _, (done, trunc, term, ep_step, t) = jax.lax.scan(
        jax.jit(body), s, jax.random.split(jax.random.PRNGKey(1), 650)
    )
    ends = np.flatnonzero(np.asarray(done))
    np.testing.assert_array_equal(ends, [299, 599])
    assert np.asarray(trunc)[ends].all() and not np.asarray(term).any()
    assert int(ep_step[299]) == 300 and int(t[299]) == 0 and int(t[300]) == 1


def test_termination_resets_the_plant(env, step):
    s = env.reset(jax.random.PRNGKey(0), W)
    s = s.replace(plant=jnp.array([0.0, 0.0, 0.26, 5.0]))
    s = step(s, action(env, 1, 0.0))
    assert float(s.info.terminated) == 1.0 and float(s.done) == 1.0
    assert float(s.info.truncated) == 0.0
    assert float(jnp.abs(s.plant).max()) <= 0.05  # a fresh episode
    assert abs(float(s.info.final_base_obs[2])) > 0.261  # the obs that ended the episode


def test_reward_first_and_info(env, step):
    s = env.reset(jax.random.PRNGKey(0), W)
    s = step(s, action(env, 1, 0.0, urllc_power=0.5))
    q = s.info.qos
    expected = -(0.1 + 0.5 / 0.38) + float(W.mu3) * float(10.0 * q[0] + q[1:].sum())
    assert float(s.reward_first) == pytest.approx(expected, rel=1e-5)
    assert float(s.info.tx_power) == pytest.approx(0.5)


def test_speed_steadiness_shapes_only_the_base_reward(env, step):
    """R^0 pays w (v[k] - v[k-1])^2 from an episode's second step on; the control reward,
    C and R^1 are those of the unshaped env, step for step."""
    w = 3.0
    shaped = make_env("cartpole", speed_steadiness=w)
    step_shaped = jax.jit(shaped.step)
    s = env.reset(jax.random.PRNGKey(0), W)
    t = shaped.reset(jax.random.PRNGKey(0), W)
    speeds = [0.0]
    for k, u in enumerate([1.0, 1.0, -1.0, 0.5]):
        s, t = step(s, action(env, 1, u)), step_shaped(t, action(shaped, 1, u))
        v = float(t.info.speed)
        dv = v - speeds[-1] if k > 0 else 0.0  # no v[k-1] on the first step
        speeds.append(v)
        assert float(t.info.control_reward) == float(s.info.control_reward)
        assert float(t.info.constraint) == float(s.info.constraint)
        assert float(t.reward_first) == float(s.reward_first)
        assert float(t.reward_base) == pytest.approx(
            float(s.reward_base) - w * dv * dv, rel=1e-6, abs=1e-7)
    assert abs(speeds[2] - speeds[1]) > 1e-3  # the penalty was not trivially zero


def test_observation_sizes(env):
    s = env.reset(jax.random.PRNGKey(0), W)
    assert s.obs.base.shape == (env.base_obs_size,) == (6,)
    n, j = env.num_users, env.num_subcarriers
    assert s.obs.first.shape == (env.first_obs_size,) == (n + j * (n + 1) + n,)
    assert cascade_first_obs(s.obs.first, jnp.int32(1)).shape == (env.first_obs_size + 1,)
    paper = make_env("cartpole", paper_obs=True)
    assert paper.first_obs_size == n + j * (n + 1)


def test_weights_are_traced_and_vmappable(env):
    w = Weights.create(jnp.array([0.0, 0.5, 1.0]), jnp.zeros(3) + 100.0, jnp.ones(3))
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    s = jax.vmap(env.reset)(keys, w)
    a = jax.vmap(lambda _: action(env, 1, 0.0))(jnp.arange(3))
    s = jax.jit(jax.vmap(env.step))(s, a)
    np.testing.assert_allclose(s.reward_base, [1.0, 0.5, 0.0])


def test_random_action_is_valid(env):
    keys = jax.random.split(jax.random.PRNGKey(0), 2000)
    a = jax.vmap(env.random_action)(keys)
    assert set(np.unique(a.beta)) == {0, 1}
    assert a.assign.min() == 0 and a.assign.max() == env.num_users
    assert float(jnp.abs(a.u).max()) <= 1.0
    assert float(a.power.min()) >= env.params.min_power_w * 0.999
    assert float(a.power.max()) <= env.params.max_power_w * 1.001


def test_vmapped_rollout_under_scan(env):
    def rollout(key):
        def body(s, k):
            s = env.step(s, env.random_action(k))
            return s, s.reward_base
        s = env.reset(key, W)
        return jax.lax.scan(body, s, jax.random.split(key, 50))[1]

    r = jax.jit(jax.vmap(rollout))(jax.random.split(jax.random.PRNGKey(0), 256))
    assert r.shape == (256, 50) and bool(jnp.isfinite(r).all())


@pytest.mark.parametrize(
    "name, kwargs, key",
    [("pendulum", {}, "unknown env"), ("cartpole", {"mu1": -1.0}, "mu1"),
     ("cartpole", {"num_envs": 4}, "num_envs"), ("cartpole", {"episode_length": 0},
                                                 "episode_length"),
     ("cartpole", {"min_distance_m": 60.0}, "min_distance_m"),
     ("cartpole", {"num_urllc_users": 9}, "num_urllc_users"),
     ("cartpole", {"drop_on_outage": "yes"}, "drop_on_outage"),
     ("cartpole", {"num_subcarriers": -2}, "num_subcarriers")],
)

def test_bad_config_is_one_clear_error(name, kwargs, key):
    with pytest.raises(ConfigError, match=key) as e:
        make_env(name, **kwargs)
    assert "\n" not in str(e.value)
