"""Checkpoints: exact round trip (MJX states included), fallback past a corrupt step."""

import os

import jax
import numpy as np
import pytest

from jaxcsdac.train import make_train
from jaxcsdac.train.checkpoint import CheckpointError, Checkpoints

SMALL = {"num_envs": 4, "unroll_length": 4, "total_env_steps": 16, "num_minibatches": 1}


def assert_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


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
