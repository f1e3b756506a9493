"""The SAC baseline: Brax's SAC on the ICPS env through its Brax adapter, tested with the
same protocol as CSDAC (cart-pole, a tiny budget: this checks the plumbing, not learning)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training

from jaxcsdac.baselines import SACConfig, evaluate_sac, sac_policy, train_sac
from jaxcsdac.baselines.sac import make_brax_env, run_record
from jaxcsdac.config import ConfigError
from jaxcsdac.envs import Weights, make_env
from jaxcsdac.evaluate import EVAL_METRICS

W = Weights.create(0.2, 100.0, 1.0)  # the reward weights of these tests

pytestmark = pytest.mark.timeout(300)

TINY = dict(num_timesteps=1024, num_envs=8, min_replay_size=256, batch_size=32,
            grad_updates_per_step=1, num_evals=1, num_eval_envs=4, hidden_layer_sizes=(16, 16),
            episode_length=50)  # Brax's own evaluation scans episode_length steps


@pytest.fixture(scope="module")
def env():
    return make_env("cartpole")


@pytest.fixture(scope="module")
def trained(env):
    return train_sac(env, W, SACConfig(**TINY))


@pytest.mark.parametrize("key,value", [
    ("num_timesteps", 0), ("num_envs", -1), ("batch_size", 1.5), ("learning_rate", 0.0),
    ("discounting", 1.5), ("reward_scaling", -1.0), ("tau", 0.0), ("seed", -1),
    ("episode_length", 0), ("min_replay_size", 10_000_000), ("max_replay_size", 8),
    ("first_module_weight", -0.1), ("normalize_observations", 1), ("periodic", 1),
    ("hidden_layer_sizes", ()), ("hidden_layer_sizes", (64, 0)),
])
def test_config_names_the_bad_key(key, value):
    with pytest.raises(ConfigError, match=f"^{key}:"):
        SACConfig(**{key: value})


def test_config_defaults_are_valid_and_lists_become_tuples():
    cfg = SACConfig(hidden_layer_sizes=[32, 32])
    assert cfg.hidden_layer_sizes == (32, 32)
    assert SACConfig().replay_size == SACConfig().num_timesteps


def test_adapter_leaves_truncation_to_brax(env):
    """At the time limit Brax's EpisodeWrapper must see done = 0 from the adapter, so that
    it marks the step a truncation (bootstrapped), not a termination."""
    short = make_env("cartpole", episode_length=5)
    benv = training.wrap(make_brax_env(short, W), episode_length=5)
    state = jax.jit(benv.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    step = jax.jit(benv.step)
    hold = jnp.zeros((2, benv.action_size)).at[:, 0].set(-1.0)  # beta = 0, u held at 0
    for _ in range(5):
        state = step(state, hold)
    np.testing.assert_array_equal(state.done, 1.0)
    np.testing.assert_array_equal(state.info["truncation"], 1.0)


def test_a_periodic_env_refuses_a_free_trigger_policy(env):
    benv = make_brax_env(env, W, SACConfig(periodic=True))
    assert benv.periodic
    with pytest.raises(ConfigError, match="^periodic=False, but the SAC env was built with "
                                          "periodic=True"):
        sac_policy(benv, make_policy=None, params=None, periodic=False)


def test_the_run_record_says_what_was_run():
    """train_metrics.json: SAC's config, the env's overrides, the weights and the test."""
    cfg = SACConfig(num_timesteps=50_000, periodic=True)
    rec = json.loads(json.dumps(run_record(cfg, "ant", {"physics": "native"}, W, 50, 7,
                                           {"sac/wall_s": 1.0})))
    assert rec["config"]["num_timesteps"] == 50_000 and rec["config"]["periodic"] is True
    assert rec["env"] == "ant" and rec["env_overrides"] == {"physics": "native"}
    assert rec["weights"] == pytest.approx({"mu1": 0.2, "mu2": 100.0, "mu3": 1.0})
    assert (rec["eval_episodes"], rec["eval_seed"]) == (50, 7)
    assert rec["metrics"] == {"sac/wall_s": 1.0}


@pytest.mark.slow
def test_tiny_train_returns_finite_metrics(trained):
    make_policy, params, metrics = trained
    for k in ("training/critic_loss", "training/actor_loss", "training/alpha",
              "eval/episode_reward", "training/sps", "sac/wall_s"):
        assert np.isfinite(metrics[k]), (k, metrics[k])
    assert metrics["sac/env_steps_per_s"] > 0
    assert all(bool(jnp.isfinite(x).all()) for x in jax.tree.leaves(params))


@pytest.mark.slow
def test_policy_gives_valid_icps_actions(env, trained):
    make_policy, params, _ = trained
    states = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(
        jax.random.split(jax.random.PRNGKey(3), 16), W)
    step = jax.jit(jax.vmap(env.step))
    for deterministic in (True, False):
        policy = sac_policy(env, make_policy, params, deterministic)
        act = jax.jit(jax.vmap(policy))(states, jax.random.split(jax.random.PRNGKey(4), 16))
        beta, u, assign, power = map(np.asarray, (act.beta, act.u, act.assign, act.power))
        n, p = env.num_users, env.params
        assert beta.shape == (16,) and set(np.unique(beta)) <= {0, 1}
        assert u.shape == (16, env.control_size) and np.all(np.abs(u) <= 1.0)
        # exclusive sub-carriers (C7, C8): one user index (or N, none) per sub-carrier
        assert assign.shape == (16, env.num_subcarriers) and assign.dtype == np.int32
        assert assign.min() >= 0 and assign.max() <= n
        assert np.all(power >= p.min_power_w * (1 - 1e-5))
        assert np.all(power <= p.max_power_w * (1 + 1e-5))
        assert np.all(np.isfinite(power))
        # one step of the env with them stays finite
        nxt = step(states, act)
        assert bool(jnp.isfinite(nxt.reward_base).all() & jnp.isfinite(nxt.reward_first).all())


@pytest.mark.slow
def test_evaluate_sac_gives_the_eval_json_structure(env, trained, tmp_path):
    make_policy, params, _ = trained
    summary = evaluate_sac(env, make_policy, params, W, episodes=3, run_dir=str(tmp_path))
    assert summary["episodes"] == 3 and summary["deterministic"] is True
    assert set(summary["mean"]) == set(EVAL_METRICS) == set(summary["std"])
    assert len(summary["per_episode"]) == 3
    for k in ("full_length_episodes", "delivery_ratio", "episodes_all_delivered",
              "min_episode_delivery_ratio"):
        assert k in summary
    lengths = [r["episode_length"] for r in summary["per_episode"]]
    assert all(1 <= x <= env.episode_length for x in lengths)
    assert (tmp_path / "eval.json").exists()
    with pytest.raises(ConfigError, match="^episodes:"):
        evaluate_sac(env, make_policy, params, W, episodes=0)
