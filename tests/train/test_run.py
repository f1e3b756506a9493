"""Run management: resume equals uninterrupted, the CLI's error contract, the divergence
guard, and a tiny training that must learn (well above a random policy)."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from support import TEST_TIER_FLAG_NAMES, TINY, Killed, environ_without_xla_flag, kill_after

import jaxcsdac.train.host_loop
from jaxcsdac.cli import run_cli
from jaxcsdac.config import ConfigError
from jaxcsdac.envs import make_env
from jaxcsdac.evaluate import main as evaluate_main
from jaxcsdac.evaluate import run_episodes
from jaxcsdac.train.__main__ import main as train_main
from jaxcsdac.train.checkpoint import Checkpoints
from jaxcsdac.train.loop import make_train
from jaxcsdac.train.run import placed_as_fresh, resolve_config, train_run
from jaxcsdac.train.run_folder import RunFolder


def rows(run_dir):
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        out = [json.loads(line) for line in f]
    for r in out:
        r.pop("sps"), r.pop("wall_s")
    return out


@pytest.mark.timeout(900)
def test_interrupted_and_resumed_equals_uninterrupted(tmp_path):
    full = train_run(resolve_config({**TINY, "run_dir": str(tmp_path / "full")}))
    part = str(tmp_path / "part")
    with pytest.raises(Killed):  # killed after its first chunk was logged and saved
        train_run(resolve_config({**TINY, "run_dir": part}), progress_fn=kill_after(1))
    assert len(rows(part)) == 2
    with pytest.raises(ConfigError, match="resume=true"):
        train_run(resolve_config({**TINY, "run_dir": part}))
    resumed = train_run(resolve_config({**TINY, "run_dir": part, "resume": True}))
    assert rows(part) == rows(full["run_dir"])
    for a, b in zip(jax.tree.leaves(full["state"]), jax.tree.leaves(resumed["state"]),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert os.path.exists(os.path.join(part, "config.yaml"))
    assert any(n.startswith("events") for n in os.listdir(os.path.join(part, "tensorboard")))


def test_a_resumed_state_lowers_the_fresh_runs_program(tmp_path):
    """orbax restores committed arrays; placed as a fresh ``init``'s output (uncommitted),
    a resumed run lowers (and compiles) the fresh run's chunk program, not a second one.
    The arguments' shardings are what differed, so any program over the state shows it; a
    cheap one stands in for the chunk's here. The values are the checkpoint's."""
    trainer = make_train(resolve_config(TINY))
    fresh = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    ckpt = Checkpoints(str(tmp_path / "checkpoints"), keep=1)
    ckpt.save(0, fresh, {"iteration": 0})
    _, restored, _ = ckpt.restore_latest(fresh)
    ckpt.close()
    placed = placed_as_fresh(restored)
    program = jax.jit(lambda ts: jax.tree.map(lambda x: x + 1, ts))
    assert program.lower(restored).as_text() != program.lower(fresh).as_text()
    assert program.lower(placed).as_text() == program.lower(fresh).as_text()
    for a, b in zip(jax.tree.leaves(placed), jax.tree.leaves(fresh), strict=True):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_resume_with_changed_config_is_refused(tmp_path):
    folder = RunFolder(str(tmp_path / "r"))
    os.makedirs(folder.path)
    folder.save_config(resolve_config({**TINY, "run_dir": folder.path}))
    with pytest.raises(ConfigError, match="mu1"):
        folder.prepare(resolve_config({**TINY, "run_dir": folder.path, "resume": True,
                                       "mu1": 0.7}))


def cli_env(optimized: bool = False) -> dict:
    """The CLI's environment: this session's, or (``optimized``) without the test tiers'
    compile-time flags (tests/conftest.py), for the tests whose time goes into running
    thousands of iterations rather than compiling them."""
    env = environ_without_xla_flag(*TEST_TIER_FLAG_NAMES) if optimized else os.environ
    return {**env, "JAX_PLATFORMS": "cpu"}


def test_the_tiers_flags_are_set_and_the_optimized_cli_runs_without_them():
    """tests/conftest.py sets the compile-time flags for this session (and its subprocesses);
    the CLI tests that time training drop them, and keep every other flag."""
    session = os.environ["XLA_FLAGS"].split()
    assert set(TEST_TIER_FLAG_NAMES) <= {f.split("=")[0] for f in session}
    optimized = cli_env(optimized=True)["XLA_FLAGS"].split()
    assert optimized == [f for f in session if f.split("=")[0] not in TEST_TIER_FLAG_NAMES]


def cli(*args, module="jaxcsdac.train", timeout=120, optimized=False):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True,
                          text=True, timeout=timeout, env=cli_env(optimized))


def in_process(main, argv, capsys):
    """A CLI run in this process (its errors come before anything compiles): (code, stderr)."""
    code = run_cli(main, argv)
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    "args, needle",
    [(["env=pendulum"], "env"), (["foo=1"], "foo"), (["mu1=-0.1"], "mu1"),
     (["num_envs=0"], "num_envs"), (["num_envs=10", "unroll_length=10", "num_minibatches=3"],
                                    "num_minibatches"),
     (["mu2=abc"], "mu2"), (["num_envs"], "key=value"), (["mu1=[1,2"], "mu1")],
)
def test_cli_bad_override_is_one_line(args, needle, capsys):
    code, err = in_process(train_main, args, capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and needle in lines[0], err


def test_cli_unwritable_run_dir(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, err = in_process(train_main, ["env=cartpole", f"run_dir={blocker}/sub"], capsys)
    assert code == 2 and "run_dir" in err and len(err.strip().splitlines()) == 1


def test_evaluate_cli_errors(tmp_path, capsys):
    code, err = in_process(evaluate_main, [f"run_dir={tmp_path}"], capsys)
    assert code == 2 and "config.yaml" in err and len(err.strip().splitlines()) == 1
    for bad, key in (("episodes=0", "episodes"), ("seed=abc", "seed"),
                     ("deterministic=3", "deterministic")):
        code, err = in_process(evaluate_main, [f"run_dir={tmp_path}", bad], capsys)
        assert code == 2 and key in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_tiny_budget_learns_via_cli(tmp_path):
    """The CLI trains a small budget; the policy, as it acts in training (sampled), must beat
    a random one by far. Not its argmax: at this budget the trigger still sends about every
    other step, and the argmax of a send probability near 0.5 is a coin flip between
    sending always and never (measured on this seed: 2 updates and 51 steps per episode,
    where the sampled policy kept all 20 episodes to 300 steps)."""
    run_dir = tmp_path / "learn"
    out = cli("env=cartpole", "total_env_steps=400000", "num_envs=64", "log_every=25",
              "eval_episodes=20", "progress=false", f"run_dir={run_dir}", timeout=800,
              optimized=True)
    assert out.returncode == 0, out.stderr[-2000:]
    with open(run_dir / "eval.json") as f:
        assert json.load(f)["deterministic"] is True  # the train CLI's own test: the argmax
    ev = cli(f"run_dir={run_dir}", "episodes=20", "recovery_episodes=0", "deterministic=false",
             module="jaxcsdac.evaluate", timeout=300, optimized=True)
    assert ev.returncode == 0 and "episode_length" in ev.stdout
    with open(run_dir / "eval.json") as f:
        trained = json.load(f)
    assert trained["deterministic"] is False
    env = make_env("cartpole")
    random_per, _ = run_episodes(env, lambda s, k: env.random_action(k),
                                 jax.random.PRNGKey(0), 20, resolve_config({}).weights)
    random_len = float(np.mean(random_per["episode_length"]))
    assert trained["mean"]["episode_length"] > 3 * random_len, (trained["mean"], random_len)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_sigkill_mid_run_then_resume_equals_uninterrupted(tmp_path):
    import signal
    import time

    args = ["env=cartpole", "num_envs=16", "unroll_length=16", "total_env_steps=51200",
            "update_epochs=2", "num_minibatches=2", "hidden=[16,16]", "log_every=5",
            "eval_episodes=2", "progress=false"]
    # all three processes under the same flags (their rows are compared exactly)
    full = cli(*args, f"run_dir={tmp_path / 'full'}", timeout=600, optimized=True)
    assert full.returncode == 0, full.stderr[-2000:]
    part = tmp_path / "part"
    proc = subprocess.Popen([sys.executable, "-m", "jaxcsdac.train", *args, f"run_dir={part}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=cli_env(optimized=True))
    deadline = time.time() + 600
    while time.time() < deadline:
        ck = part / "checkpoints"
        if ck.is_dir() and len([n for n in os.listdir(ck) if n.isdigit()]) >= 2:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (part / "eval.json").exists()  # it really died mid-run
    resumed = cli(*args, f"run_dir={part}", "resume=true", timeout=600, optimized=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert rows(part) == rows(tmp_path / "full")


def poison_after_first_chunk(run, ts, done, total, chunk):
    """``host_loop.run_chunks`` whose state turns NaN after the first chunk (test-only fault
    injection): the compiled program is the run's own, the NaN reaches it as data."""
    first = True
    while done < total:
        n = min(chunk, total - done)
        ts, metrics = run(n)(ts)
        jax.block_until_ready(metrics)
        done += n
        yield ts, metrics, n, 1.0
        if first:
            ts = ts.replace(params=jax.tree.map(lambda x: x * jnp.nan, ts.params))
            first = False


@pytest.mark.timeout(600)
def test_nan_stops_the_run_naming_iteration_and_quantity(tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "nan"
    args = [f"{k}={v}" for k, v in TINY.items() if k != "hidden"] + ["hidden=[16,16]"]
    monkeypatch.setattr(jaxcsdac.train.host_loop, "run_chunks", poison_after_first_chunk)
    assert run_cli(train_main, [*args, f"run_dir={run_dir}"]) == 1
    err = [line for line in capsys.readouterr().err.strip().splitlines()
           if line.startswith("error")]
    assert len(err) == 1 and err[0].startswith("error: training diverged: "), err
    assert "not finite at iteration 3; the last good checkpoint is kept" in err[0]
    steps = sorted(int(n) for n in os.listdir(run_dir / "checkpoints") if n.isdigit())
    assert steps == [2]  # the last good checkpoint; the diverged chunk was not saved
    assert len(rows(run_dir)) == 2
    # resuming without the fault continues from the good checkpoint to the end, evaluates
    monkeypatch.undo()
    assert run_cli(train_main, [*args, f"run_dir={run_dir}", "resume=true"]) == 0
    assert len(rows(run_dir)) == 4
    for name in ("eval.json", "figures/learning_curves.png", "figures/state_response.png",
                 "figures/input_and_updates.png", "figures/downlink_power.png",
                 "figures/recovery.png"):
        assert os.path.exists(run_dir / name), name
    with open(run_dir / "eval.json") as f:
        ev = json.load(f)
    assert ev["episodes"] == 3 and len(ev["per_episode"]) == 3
    with open(run_dir / "timing.json") as f:  # the command's time: training, then evaluation
        assert set(json.load(f)) >= {"train_run_wall_s", "eval_wall_s", "resumed", "cpu"}
    assert set(ev["mean"]) >= {"episode_length", "updates", "delivered_updates", "violations",
                               "mean_power_w", "control_return", "network_return",
                               "qos_ratio"}


def test_a_run_folder_from_before_the_fault_key_was_retired_still_loads(tmp_path):
    """Older config.yaml files hold ``inject_nan_at: -1`` (off): read and resumed as before;
    any other value names the key."""
    folder = RunFolder(str(tmp_path / "old"))
    os.makedirs(folder.path)
    cfg = resolve_config({**TINY, "run_dir": folder.path})
    folder.write_yaml(folder.config, {**cfg.to_flat(), "inject_nan_at": -1})
    assert folder.load_config() == cfg
    folder.prepare(resolve_config({**TINY, "run_dir": folder.path, "resume": True}))
    folder.write_yaml(folder.config, {**cfg.to_flat(), "inject_nan_at": 3})
    with pytest.raises(ConfigError, match="inject_nan_at"):
        folder.load_config()
