"""Cart-pole against gymnasium's own CartPoleEnv.step, driven with the same force."""

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcsdac.config import ConfigError
from jaxcsdac.envs.cartpole import (
    CartPole,
    CartPoleConfig,
    cartpole_constraint,
    cartpole_dynamics,
    cartpole_terminated,
)


def gym_step(env, state, force):
    """Gymnasium's step with a bang-bang action whose magnitude is our force."""
    env.unwrapped.state = np.asarray(state, np.float64)
    env.unwrapped.force_mag = abs(float(force))
    env.unwrapped.steps_beyond_terminated = None
    obs, reward, terminated, _, _ = env.step(1 if force > 0 else 0)
    return obs, reward, terminated


def test_dynamics_match_gymnasium_step_for_step():
    env = gymnasium.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    env.theta_threshold_radians = 0.261
    rng = np.random.default_rng(0)
    step = jax.jit(cartpole_dynamics)
    for _ in range(200):
        state = rng.uniform([-2.3, -3, -0.25, -3], [2.3, 3, 0.25, 3]).astype(np.float32)
        force = np.float32(rng.uniform(-10, 10))
        want, reward, terminated = gym_step(env, state, force)
        got = np.asarray(step(jnp.asarray(state), jnp.asarray(force)))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
        assert bool(cartpole_terminated(jnp.asarray(want))) == terminated
        assert reward == 1.0


def test_trajectory_matches_gymnasium():
    """A 100-step closed trajectory stays within float32 drift of gymnasium's."""
    env = gymnasium.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    plant = CartPole()
    state, _ = plant.reset(jax.random.PRNGKey(3))
    gym_state = np.asarray(state, np.float64)
    rng = np.random.default_rng(1)
    step = jax.jit(plant.step)
    for _ in range(100):
        u = np.float32(rng.uniform(-1, 1))
        gym_state, _, _ = gym_step(env, gym_state, 10.0 * u)
        state = step(state, jnp.asarray([u])).state
    np.testing.assert_allclose(np.asarray(state), gym_state, rtol=1e-3, atol=1e-4)


def test_force_is_clipped_and_scaled():
    plant = CartPole()
    s = jnp.zeros(4)
    a = plant.step(s, jnp.array([5.0])).state
    b = cartpole_dynamics(s, jnp.float32(10.0))
    np.testing.assert_allclose(a, b)
    assert float(plant.step(s, jnp.array([5.0])).speed) == pytest.approx(float(b[1]))  # x_dot


def test_termination_thresholds_and_constraint():
    assert float(cartpole_terminated(jnp.array([0.0, 0, 0.26, 0]))) == 0.0
    assert float(cartpole_terminated(jnp.array([0.0, 0, -0.262, 0]))) == 1.0
    assert float(cartpole_terminated(jnp.array([2.41, 0, 0, 0]))) == 1.0
    assert float(cartpole_constraint(jnp.array([1.0, 0, 0, 0]))) == 0.0
    assert float(cartpole_constraint(jnp.array([-1.5, 0, 0, 0]))) == pytest.approx(0.4)


def test_reset_is_uniform_in_small_box():
    keys = jax.random.split(jax.random.PRNGKey(0), 1000)
    states, obs = jax.vmap(CartPole().reset)(keys)
    assert states.shape == (1000, 4)
    assert float(jnp.abs(states).max()) <= 0.05
    assert float(jnp.abs(states).max()) > 0.045
    np.testing.assert_array_equal(states, obs)


@pytest.mark.parametrize(
    "kwargs, key",
    [({"masspole": -0.1}, "masspole"), ({"tau": 0}, "tau"), ({"gravity": "g"}, "gravity"),
     ({"constraint_x": 3.0}, "constraint_x")],
)
def test_bad_config(kwargs, key):
    with pytest.raises(ConfigError, match=key):
        CartPoleConfig(**kwargs)
