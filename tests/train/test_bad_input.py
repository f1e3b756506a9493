"""Bad input to the training CLI, for every key that ``report keys`` lists: a wrong type and,
where the key has one, a value outside its allowed range. Each must end with exit code 2 and
exactly one stderr line ``error: KEY: ...``, no traceback, and nothing traced or compiled.

Everything runs in-process through ``run_cli`` (one subprocess check at the end)."""

import dataclasses
import os
import subprocess
import sys

import jax
import pytest

import jaxcsdac.train.__main__ as train_main
import jaxcsdac.train.loop
import jaxcsdac.train.run
from jaxcsdac.agents.csdac import AgentConfig
from jaxcsdac.cli import run_cli
from jaxcsdac.config import INT32_MAX, field_kind, field_specs
from jaxcsdac.envs import plant_config_class
from jaxcsdac.envs.icps import ICPSConfig
from jaxcsdac.envs.ofdma import NetworkConfig
from jaxcsdac.report import config_keys_markdown
from jaxcsdac.train.config import TrainConfig
from jaxcsdac.train.run import env_defaults

GROUPS = {"trainer": TrainConfig, "agent": AgentConfig, "env": ICPSConfig,
          "downlink": NetworkConfig, "cartpole": plant_config_class("cartpole"),
          "ant": plant_config_class("ant")}


def listed_keys() -> list[tuple[str, str]]:
    """(key, group) of every row of the README's generated table."""
    rows = [line for line in config_keys_markdown().splitlines() if line.startswith("| `")]
    return [(r.split("`")[1], r.split("|")[2].strip()) for r in rows]


def defaults(env: str) -> dict:
    """Every key's value when only env= is given (dataclass defaults, then conf/ENV.yaml)."""
    out = {}
    for cls in GROUPS.values():
        for f in dataclasses.fields(cls):
            if f.default is not dataclasses.MISSING:
                out.setdefault(f.name, f.default)
    return {**out, **env_defaults(env)}


def hydra_text(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(hydra_text(v) for v in value) + "]"
    return repr(value) if isinstance(value, float) else str(value)


def bad_values(key: str, cls: type, env: str) -> list[tuple[str, str]]:
    """(why, value text) pairs that must all be refused for ``key``."""
    f = next(f for f in dataclasses.fields(cls) if f.name == key)
    spec = field_specs(cls)[key]
    kind, _, is_tuple = field_kind(f)
    out = []
    if is_tuple:  # hidden
        out += [("not a list", "abc"), ("a scalar", "64"), ("empty", "[]"),
                ("float item", "[1.5]"), ("bool item", "[true]"), ("below", "[64,0]"),
                ("int32", f"[{INT32_MAX + 1}]")]
        return out
    if kind is int:
        out += [("string", "abc"), ("float", "1.5"), ("bool", "true"),
                ("int32", str(INT32_MAX + 1))]
    elif kind is float:
        out += [("string", "abc"), ("bool", "false"), ("list", "[1.0]"), ("nan", "nan")]
    elif kind is bool:
        out += [("int", "1"), ("string", "maybe")]
    elif kind is str:
        out += [("list", "[a,b]")]
        if spec.choices is not None:
            out += [("int", "5"), ("not a choice", "nonsense")]
    else:
        raise AssertionError(f"{key}: no bad values for its type {f.type}")
    step = 1 if kind is int else 0.5
    if spec.ge is not None:
        out.append(("below ge", hydra_text(spec.ge - step)))
    if spec.gt is not None:
        out.append(("at gt", hydra_text(spec.gt)))
    if spec.le is not None:
        out.append(("above le", hydra_text(spec.le + step)))
    if spec.lt is not None:
        out.append(("at lt", hydra_text(spec.lt)))
    if spec.relation is not None:
        op, ref = spec.relation
        vals = defaults(env)
        other = 1
        for name in ref.split("*"):
            other *= vals[name.strip()]
        if op == "<":
            out.append(("relation", hydra_text(type(vals[key])(other))))
        elif op == "<=":
            out.append(("relation", hydra_text(type(vals[key])(other + 1))))
        elif op == ">=":
            out.append(("relation", hydra_text(other - 1)))
        elif op == "divides":
            out.append(("relation", str(next(m for m in range(2, 100) if other % m))))
    return out


def cases():
    out = []
    for key, group in listed_keys():
        cls = GROUPS[group]
        if key in ("mu1", "mu2", "mu3") and cls is not TrainConfig:
            continue
        envs = {"cartpole": ["cartpole"], "ant": ["ant"]}.get(group)
        if envs is None:
            envs = ["cartpole", "ant"] if group in ("env", "downlink") else ["cartpole"]
        for env in envs:
            out.append(pytest.param(env, key, bad_values(key, cls, env), id=f"{env}-{key}"))
    return out


CASES = cases()


class Compiled(Exception):
    """Raised where a bad input got as far as building the trainer."""


@pytest.fixture
def cli(monkeypatch, tmp_path, capsys):
    """Runs the training CLI in-process; fails if anything is traced or compiled."""
    monkeypatch.chdir(tmp_path)  # a bad value that slipped through writes runs/ here

    def refuse(*_, **__):
        raise Compiled("make_train was reached")

    monkeypatch.setattr(jaxcsdac.train.run, "make_train", refuse)
    monkeypatch.setattr(jaxcsdac.train.loop, "make_train", refuse)
    events = []

    def listener(name, *_, **__):
        events.append(name)

    jax.monitoring.register_event_duration_secs_listener(listener)

    def run(*argv):
        capsys.readouterr()
        code = run_cli(train_main.main, list(argv))
        err = capsys.readouterr().err
        compiled = [e for e in events if "/compile/" in e]
        assert not compiled, f"{argv}: something was traced or compiled: {compiled}"
        return code, err

    yield run
    jax.monitoring.unregister_event_duration_listener(listener)


def assert_one_error_line(code, err, key):
    lines = err.strip().splitlines()
    assert code == 2, (code, err)
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), err
    assert key in lines[0], err
    assert "Traceback" not in err


def test_every_listed_key_has_cases():
    keys = {k for k, _ in listed_keys()}
    covered = {c.values[1] for c in CASES if c.values[2]}
    assert keys == covered
    assert len(keys) > 80  # the table really was read


@pytest.mark.parametrize("env, key, bad", CASES)
def test_bad_value_is_one_error_line_naming_the_key(cli, env, key, bad):
    """Each (why, value): a wrong type, out of range, or breaking a relation."""
    for _why, text in bad:
        argv = [f"{key}={text}"] if key == "env" else [f"env={env}", f"{key}={text}"]
        code, err = cli(*argv)
        assert_one_error_line(code, err, key)
        assert err.startswith(f"error: {key}:"), (argv, err)


@pytest.mark.parametrize(
    "argv, key",
    [(["foo=1"], "foo"), (["num_env=3"], "num_env"), (["env=cartpole", "n_frames=3"], "n_frames"),
     (["env=ant", "masspole=0.2"], "masspole"), (["env=pendulum"], "env"), (["env=3"], "env"),
     (["env=[cartpole]"], "env"),
     (["num_envs=10", "unroll_length=10", "num_minibatches=3"], "num_minibatches"),
     (["env=ant", "num_envs=7", "unroll_length=3", "num_minibatches=2"], "num_minibatches"),
     (["num_envs=4096", "unroll_length=4096", "total_env_steps=1000"], "total_env_steps"),
     (["lambda_init=5.0", "lambda_max=2.0"], "lambda_init"),
     (["num_subcarriers=2", "num_urllc_users=3"], "num_urllc_users"),
     (["min_distance_m=60.0"], "min_distance_m"),
     (["max_power_dbm=1e300"], "max_power_dbm"),
     (["min_power_dbm=50.0"], "min_power_dbm"),
     (["env=ant", "healthy_z_min=2.0"], "healthy_z_min"),
     (["constraint_x=3.0"], "constraint_x"),
     (["seed=99999999999999999999"], "seed"),
     (["mu1"], "key=value"), (["mu1=[1,2"], "mu1"), (["mu1=1", "mu1=2"], "mu1"),
     (["mu1=0.1,0.2"], "mu1"), (["grid=3"], "grid"), (["=3"], "=3")],
)
def test_bad_command_line_is_one_error_line(cli, argv, key):
    code, err = cli(*argv)
    assert_one_error_line(code, err, key)


def assert_ends_with_one_error_line(code, err, key):
    """The run folder is checked after the config (a ``training ...`` line may come first)."""
    errors = [line for line in err.splitlines() if line.startswith("error")]
    assert code == 2 and len(errors) == 1 and key in errors[0], (code, err)
    assert err.strip().splitlines()[-1] == errors[0] and "Traceback" not in err


def test_resume_without_a_run_is_one_error_line(cli, tmp_path):
    code, err = cli("env=cartpole", f"run_dir={tmp_path / 'empty'}", "resume=true")
    assert_ends_with_one_error_line(code, err, "resume")


def test_unwritable_run_dir_is_one_error_line(cli, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, err = cli("env=cartpole", f"run_dir={blocker}/sub")
    assert_ends_with_one_error_line(code, err, "run_dir")


def test_subprocess_bad_value_exits_2_with_one_line():
    """The same contract through the real entry point (one subprocess)."""
    out = subprocess.run([sys.executable, "-m", "jaxcsdac.train", "env=ant", "solver=pgs"],
                         capture_output=True, text=True, timeout=120,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    errors = [line for line in out.stderr.splitlines() if line.startswith("error")]
    assert out.returncode == 2 and len(errors) == 1 and "solver" in errors[0], out.stderr
    assert "Traceback" not in out.stderr
