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
     ({"learning_rate": 0}, "learning_rate"), ({"normalize_obs": 1}, "normalize_obs"),
     ({"terminal_cost": "free"}, "terminal_cost"),
     ({"lyapunov_discount": 1.0, "terminal_cost": "repeat"}, "terminal_cost"),
     ({"send_floor_start": 1.0}, "send_floor_start"),
     ({"send_floor_start": 0.5, "send_floor_decay": 0.0}, "send_floor_decay"),
     ({"send_floor_decay": 1.5}, "send_floor_decay"),
     ({"hold_floor": 1.0}, "hold_floor"),
     ({"env": "ant", "hold_floor": 0.3}, "hold_floor"),  # beside Ant's warm start of 0.99
     ({"held_input": "noisy"}, "held_input"),
     ({"mu1_ramp_start": 0.5, "mu1_ramp_end": 0.3}, "mu1_ramp_end"),
     ({"lambda_signal": "violations"}, "lambda_signal"),
     ({"lambda_signal": "violation_rate", "lyapunov_form": "paper"}, "lambda_signal"),
     ({"violation_budget": 1.0}, "violation_budget"),
     ({"violation_budget": 0.0}, "violation_budget"),
     ({"power_inversion": True, "power_policy": "joint"}, "power_inversion"),
     ({"power_std_floor": -0.01}, "power_std_floor"),
     ({"power_std_floor": 1.0}, "power_std_floor")],
)
def test_bad_value_names_the_key(flat, key):
    with pytest.raises(ConfigError, match=key) as e:
        resolve_config(flat)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("env, key, owner", [("cartpole", "speed_limit", "ant"),
                                             ("ant", "tau", "cartpole")])
def test_a_key_of_the_other_env_says_whose_it_is(env, key, owner):
    with pytest.raises(ConfigError, match=f"'{key}' is a key of env={owner}, not of env={env}"):
        resolve_config({"env": env, key: 1.0})


def test_env_defaults_and_round_trip():
    cfg = resolve_config({"env": "cartpole", "mu1": 0.5, "num_embb_users": 4})
    assert cfg.num_envs == 256 and cfg.mu1 == 0.5
    assert cfg.env_kwargs == {"num_embb_users": 4, "displaced_fraction": 0.35}  # conf + CLI
    again = TrainConfig.from_flat(cfg.to_flat())
    assert again == cfg


def _specced_fields():
    import dataclasses

    from jaxcsdac.agents.csdac import AgentConfig
    from jaxcsdac.config import field_specs
    from jaxcsdac.envs import plant_config_class
    from jaxcsdac.envs.icps import ICPSConfig
    from jaxcsdac.envs.ofdma import NetworkConfig

    out = []
    for env, classes in (("cartpole", (TrainConfig, AgentConfig, ICPSConfig, NetworkConfig,
                                       plant_config_class("cartpole"))),
                         ("ant", (plant_config_class("ant"),))):
        for cls in classes:
            specs = field_specs(cls)
            for f in dataclasses.fields(cls):
                if cls is ICPSConfig and f.name.startswith("mu"):
                    continue  # the trainer's keys on the command line
                out.append(pytest.param(env, f, specs[f.name], id=f"{env}-{f.name}"))
    return out


@pytest.mark.parametrize("env, field, spec", _specced_fields())
def test_allowed_edges_pass_as_the_table_says(env, field, spec):
    """Closed bounds are accepted, values just inside open bounds too, and every choice: the
    README's ``allowed`` column (Spec.describe) and the check (Spec.check) agree."""
    import math

    from jaxcsdac.config import describe_field

    text = describe_field(field, spec)
    inside = []
    if spec.ge is not None:
        assert f">= {spec.ge:g}" in text or f"[{spec.ge:g}," in text, text
        inside.append(spec.ge)
    if spec.le is not None:
        assert f"{spec.le:g}]" in text, text
        inside.append(spec.le)
    if spec.gt is not None:
        assert f"> {spec.gt:g}" in text or f"({spec.gt:g}," in text, text
        inside.append(math.nextafter(spec.gt, math.inf))
    if spec.lt is not None:
        assert f"{spec.lt:g})" in text, text
        inside.append(math.nextafter(spec.lt, -math.inf))
    if spec.choices is not None:
        inside += list(spec.choices)
    for value in inside:
        if "int" in str(field.type) and not isinstance(value, str):
            value = int(value)
        value = [value] if str(field.type).startswith("tuple") else value
        try:
            resolve_config({"env": env, field.name: value})
        except ConfigError as e:  # only a relation between keys may refuse it
            own = str(e).startswith(f"{field.name}:")
            assert not own or (spec.relation and spec.relation[1] in str(e)), (value, str(e))
