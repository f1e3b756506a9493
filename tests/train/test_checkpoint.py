"""Checkpoints: exact round trip (MJX states included), fallback past a corrupt step."""

import functools
import os
import shutil

import jax
import numpy as np
import pytest

from jaxcsdac.train import make_train
from jaxcsdac.train.checkpoint import CheckpointError, Checkpoints

SMALL = {"num_envs": 4, "unroll_length": 4, "total_env_steps": 16, "num_minibatches": 1}


def assert_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_ant_state_round_trip_with_empty_mjx_fields(tmp_path):
    tr = make_train({"env": "ant", **SMALL})
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0))
    assert any(x.size == 0 for x in jax.tree.leaves(ts))  # mjx.Data.act is empty for Ant
    ck = Checkpoints(str(tmp_path))
    ck.save(1, ts, {"iteration": 1})
    step, back, meta = ck.restore_latest(jax.eval_shape(tr.init, jax.random.PRNGKey(0)))
    assert step == 1 and meta == {"iteration": 1}
    assert_equal(ts, back)


def test_corrupt_latest_falls_back_to_previous(tmp_path, capsys):
    tr = make_train({"env": "cartpole", **SMALL})
    s1 = jax.jit(tr.init)(jax.random.PRNGKey(1))
    s2 = jax.jit(tr.init)(jax.random.PRNGKey(2))
    ck = Checkpoints(str(tmp_path))
    ck.save(1, s1, {"iteration": 1})
    ck.save(2, s2, {"iteration": 2})
    for root, _, files in os.walk(tmp_path / "2"):  # corrupt every file of step 2
        for name in files:
            with open(os.path.join(root, name), "wb") as f:
                f.write(b"\x00garbage")
    step, back, _ = ck.restore_latest(jax.eval_shape(tr.init, jax.random.PRNGKey(0)))
    assert step == 1
    assert_equal(s1, back)
    assert "step 2" in capsys.readouterr().err
    for root, _, files in os.walk(tmp_path / "1"):
        for name in files:
            with open(os.path.join(root, name), "wb") as f:
                f.write(b"")
    with pytest.raises(CheckpointError, match="unreadable"):
        ck.restore_latest(jax.eval_shape(tr.init, jax.random.PRNGKey(0)))


@functools.cache
def fake_states(env="cartpole"):
    """(abstract TrainState, make(seed)): states of the real tree without compiling init."""
    tr = make_train({"env": env, **SMALL, "hidden": [8]})
    abstract = jax.eval_shape(tr.init, jax.random.PRNGKey(0))

    def make(seed):
        rng = np.random.default_rng(seed)
        return jax.tree.map(lambda s: (rng.integers(0, 100, s.shape) if s.dtype.kind in "iub"
                                       else rng.normal(size=s.shape)).astype(s.dtype), abstract)

    return abstract, make


def damage(step_dir, how):
    """What a kill (or a disk losing unsynced data) may leave of a step's folder."""
    if how == "truncated data":
        for root, _, files in os.walk(step_dir / "state"):
            for name in files:
                path = os.path.join(root, name)
                if os.path.basename(root) == "d":
                    with open(path, "r+b") as f:
                        f.truncate(os.path.getsize(path) // 2)
    elif how == "truncated manifest":
        for root, _, files in os.walk(step_dir / "state"):
            for name in files:
                if name == "manifest.ocdbt":
                    with open(os.path.join(root, name), "r+b") as f:
                        f.truncate(7)
    elif how == "no state":
        shutil.rmtree(step_dir / "state")
    elif how == "empty":
        shutil.rmtree(step_dir)
        step_dir.mkdir()


def test_leftover_orbax_tmp_folder_is_not_a_step(tmp_path):
    """A kill during a write leaves orbax's temporary folder, never a step."""
    abstract, make = fake_states()
    ck = Checkpoints(str(tmp_path))
    ck.save(1, make(1), {"iteration": 1})
    ck.save(2, make(2), {"iteration": 2})
    tmp = tmp_path / "3.orbax-checkpoint-tmp-1700000000"
    shutil.copytree(tmp_path / "2", tmp)
    damage(tmp, "truncated data")
    ck = Checkpoints(str(tmp_path))  # a new process after the kill
    assert ck.steps() == [1, 2]
    step, back, _ = ck.restore_latest(abstract)
    assert step == 2
    assert_equal(make(2), back)
    ck.save(3, make(3), {"iteration": 3})  # the resumed run writes step 3 again
    step, back, _ = ck.restore_latest(abstract)
    assert step == 3
    assert_equal(make(3), back)


@pytest.mark.parametrize("how", ["truncated data", "truncated manifest", "no state", "empty"])
def test_half_written_newest_step_falls_back_then_is_rewritten(tmp_path, capsys, how):
    """A newest step folder with missing or cut files: resume falls back to the previous
    good step with a one-line warning naming it, and the resumed run can write that step
    again (the bad folder is kept aside, not deleted)."""
    abstract, make = fake_states()
    ck = Checkpoints(str(tmp_path))
    for step in (1, 2, 3):
        ck.save(step, make(step), {"iteration": step})
    damage(tmp_path / "3", how)
    capsys.readouterr()
    ck = Checkpoints(str(tmp_path))
    step, back, meta = ck.restore_latest(abstract)
    assert step == 2 and meta == {"iteration": 2}
    assert_equal(make(2), back)
    warnings = [line for line in capsys.readouterr().err.splitlines()
                if line.startswith("warning: checkpoint step")]
    assert len(warnings) == 1, warnings
    assert "step 3" in warnings[0] and "unreadable" in warnings[0]
    assert "trying an older one" in warnings[0]
    ck.save(3, make(30), {"iteration": 3})
    assert "kept as 3.unreadable" in capsys.readouterr().err
    assert (tmp_path / "3.unreadable").is_dir()
    ck = Checkpoints(str(tmp_path))
    assert ck.steps() == [1, 2, 3]
    step, back, _ = ck.restore_latest(abstract)
    assert step == 3
    assert_equal(make(30), back)
