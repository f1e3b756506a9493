"""Bad configuration: one clear line naming the key."""

import pytest

from jaxcsdac.config import ConfigError
from jaxcsdac.train.config import TrainConfig
from jaxcsdac.train.run import resolve_config


@pytest.mark.parametrize(
    "flat, key",
    [({"foo": 1}, "foo"), ({"num_env": 3}, "num_envs"), ({"mu1": -1.0}, "mu1"),
     ({"mu3": "high"}, "mu3"), ({"num_envs": 0}, "num_envs"),
     ({"num_envs": 10, "unroll_length": 10, "num_minibatches": 3}, "num_minibatches"),
     ({"env": "pendulum"}, "env"), ({"gamma": 1.5}, "gamma"),
     ({"value_loss": "huber"}, "value_loss"), ({"hidden": 64}, "hidden"),
     ({"hidden": [64, 0]}, "hidden"), ({"lambda_init": 0.0}, "lambda_init"),
     ({"total_env_steps": 10}, "total_env_steps"), ({"seed": -1}, "seed"),
     ({"resume": "yes"}, "resume"), ({"num_subcarriers": 0}, "num_subcarriers"),
     ({"learning_rate": 0}, "learning_rate"), ({"normalize_obs": 1}, "normalize_obs")],
)
def test_bad_value_names_the_key(flat, key):
    with pytest.raises(ConfigError, match=key) as e:
        resolve_config(flat)
    assert "\n" not in str(e.value)


def test_env_defaults_and_round_trip():
    cfg = resolve_config({"env": "cartpole", "mu1": 0.5, "num_embb_users": 4})
    assert cfg.num_envs == 256 and cfg.mu1 == 0.5 and cfg.env_kwargs == {"num_embb_users": 4}
    again = TrainConfig.from_flat(cfg.to_flat())
    assert again == cfg
