"""The ICPS env through Brax's Env interface and Brax's own training wrappers."""

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.wrappers import training

from jaxcsdac.envs import Weights, make_env
from jaxcsdac.envs.brax_adapter import BraxICPSEnv

W = Weights.create(0.2, 100.0, 1.0)  # the reward weights of these tests


def test_decode_round_trip():
    env = BraxICPSEnv(make_env("cartpole"), W)
    j, n = env.icps.num_subcarriers, env.icps.num_users
    logits = (-jnp.ones((j, n + 1))).at[jnp.arange(j), jnp.arange(j) % (n + 1)].set(1.0)
    a = jnp.concatenate([jnp.array([0.5, -0.3]), logits.reshape(-1), jnp.ones(j)])
    assert a.shape == (env.action_size,)
    act = env.decode(a)
    assert int(act.beta) == 1 and float(act.u[0]) == np.float32(-0.3)
    np.testing.assert_array_equal(act.assign, np.arange(j) % (n + 1))
    np.testing.assert_allclose(act.power, env.icps.params.max_power_w, rtol=1e-5)


def test_periodic_decode_sends_at_every_step_and_keeps_the_rest():
    """``periodic``: beta = 1 whatever a[0] says; u, A and P decode as without it."""
    free, periodic = (BraxICPSEnv(make_env("cartpole"), W, periodic=p) for p in (False, True))
    a = jax.random.uniform(jax.random.PRNGKey(0), (32, free.action_size), minval=-1, maxval=1)
    a = a.at[:16, 0].set(-0.5).at[16:, 0].set(0.5)
    got, want = jax.vmap(periodic.decode)(a), jax.vmap(free.decode)(a)
    np.testing.assert_array_equal(got.beta, np.ones(32, np.int32))
    np.testing.assert_array_equal(want.beta, np.repeat([0, 1], 16))
    for name in ("u", "assign", "power"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    assert got.beta.dtype == want.beta.dtype


def test_brax_training_wrappers_run_and_reset():
    env = training.wrap(BraxICPSEnv(make_env("cartpole"), W), episode_length=300)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 8))
    assert state.obs.shape == (8, env.observation_size)
    step = jax.jit(env.step)

    def body(s, k):
        a = jax.random.uniform(k, (8, env.action_size), minval=-1, maxval=1)
        s = step(s, a)
        return s, s.done

    dones = []
    for k in jax.random.split(jax.random.PRNGKey(1), 120):
        state, d = body(state, k)
        dones.append(np.asarray(d))
    dones = np.stack(dones)
    assert dones.any()  # random actions drop the pole; Brax's AutoResetWrapper resets it
    assert bool(jnp.isfinite(state.reward).all())
    assert float(jnp.abs(state.pipeline_state.plant).max()) < 10.0
