"""The mu-grid's training half: the points, one vmapped program equal to the single runs it
replaces, and the grid keys' one-line errors (the grid run folder: tests/test_sweep.py)."""

import jax
import numpy as np
import pytest
from support import TINY

from jaxcsdac.cli import run_cli
from jaxcsdac.config import ConfigError
from jaxcsdac.envs import Weights
from jaxcsdac.evaluate import EVAL_SEED, agent_policy, episode_rollouts
from jaxcsdac.sweep import evaluation_program
from jaxcsdac.train.__main__ import main as train_main
from jaxcsdac.train.grid import (
    GridConfig,
    GridPrograms,
    batch_layout,
    grid_batches,
    grid_mesh,
    grid_points,
    resumed_batch_layout,
    split_grid_overrides,
    train_grid_batch,
)
from jaxcsdac.train.loop import make_train
from jaxcsdac.train.run import resolve_config

GRID = dict(mu1=[0.1, 1.0], mu3=[1.0, 3.0], seeds=2)  # 2 x 1 x 2 weights x 2 seeds


def test_grid_points_order_and_defaults():
    cfg = resolve_config({**TINY, "seed": 7, "mu2": 50.0})
    pts = grid_points(cfg, GridConfig.from_flat(GRID))
    assert len(pts) == 8
    assert [(p.mu1, p.mu2, p.mu3, p.seed) for p in pts[:3]] == [
        (0.1, 50.0, 1.0, 7), (0.1, 50.0, 1.0, 8), (0.1, 50.0, 3.0, 7)]


def test_grid_batches_cover_every_point_once_in_equal_slots():
    # 5 points on 2 devices in batches of 2: the last batch repeats its one point
    batch = batch_layout(5, GridConfig.from_flat({"batch_size": 2}), 2)
    assert grid_batches(5, batch) == [(0, [0, 1], [0, 1]), (1, [2, 3], [2, 3]),
                                      (2, [4], [4, 4])]
    batch = batch_layout(5, GridConfig.from_flat({}), 2)  # all at once: 6 slots
    assert grid_batches(5, batch) == [(0, [0, 1, 2, 3, 4], [0, 1, 2, 3, 4, 4])]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_grid_batch_equals_single_runs():
    cfg = resolve_config(TINY)
    trainer = make_train(cfg)
    points = grid_points(cfg, GridConfig.from_flat(GRID))
    mesh = grid_mesh(1)
    final, metrics, weights = train_grid_batch(GridPrograms(trainer, mesh), points, chunk=2)
    per = evaluation_program(trainer, mesh, cfg.eval_episodes)(final, weights)
    train = jax.jit(trainer.train)
    # one single-run test program for every point (its state and weights as arguments)
    test = jax.jit(lambda ts, w: episode_rollouts(trainer.env, agent_policy(trainer, ts),
                                                  jax.random.PRNGKey(EVAL_SEED),
                                                  cfg.eval_episodes, w)[0])
    for g, p in enumerate(points):
        w = Weights.create(p.mu1, p.mu2, p.mu3)
        ts, m = train(jax.random.PRNGKey(p.seed), w)
        for k in ("return", "updates_per_episode", "power_w", "lambda", "loss_v0"):
            np.testing.assert_allclose(np.asarray(metrics[k][g]), np.asarray(m[k]),
                                       rtol=1e-4, atol=1e-5, err_msg=f"point {g} {k}")
        single = test(ts, w)
        for k in ("episode_length", "updates", "mean_power_w", "network_return"):
            np.testing.assert_allclose(np.asarray(per[k][g]), np.asarray(single[k]),
                                       rtol=1e-4, atol=1e-6, err_msg=f"point {g} {k}")
    # the weights reach the training: mu1 0.1 vs 1 (same seed) -> different trigger policy
    a, b = np.asarray(jax.tree.leaves(final.params["pi_h0"])[0])[[0, 4]]
    assert not np.allclose(a, b)


@pytest.mark.parametrize("argv, needle", [
    (["grid.mu1=[-1,2]"], "grid.mu1"),
    (["grid.mu1=[1,1]"], "grid.mu1: repeated"),
    (["grid.seeds=0"], "grid.seeds"),
    (["grid.batch_size=x"], "grid.batch_size"),
    (["grid.sedes=2"], "did you mean grid.seeds"),
    (["grid.mu1=logspace(0,100,3)"], "positive"),
    (["grid.mu1=[1,2]", "grid.devices=64"], "grid.devices"),
    (["grid.mu1=[1,2]", "num_envs=0"], "num_envs"),
    (["grid.processes=-1"], "grid.processes"),
    (["grid.processes=two"], "grid.processes"),
    (["grid.processes=2", "grid.process_id=2", "grid.coordinator=h:1"], "0..1"),
    (["grid.processes=2", "grid.process_id=1"], "grid.coordinator"),
    (["grid.processes=2", "grid.coordinator=h:1"], "grid.process_id: needed"),
    (["grid.processes=2", "grid.process_id=0", "grid.coordinator=nohost"], "HOST:PORT"),
    (["grid.processes=2", "grid.process_id=0", "grid.coordinator=h:70000"], "HOST:PORT"),
    (["grid.process_id=0"], "grid.processes > 1"),
    (["grid.processes=2", "grid.join_timeout_s=0"], "grid.join_timeout_s"),
    (["grid.processes=2", "grid.process_id=-2", "grid.coordinator=h:1"], "grid.process_id"),
    (["grid.processes=2", "num_envs=0"], "num_envs"),  # the launcher checks before starting
])
def test_bad_grid_input_is_one_line(argv, needle, capsys, tmp_path, monkeypatch):
    # JAX's backend is up first, as after any earlier test: grid.devices=64 cannot start 64
    # host devices then (run alone, this module would otherwise train a 64-device grid)
    jax.devices()
    monkeypatch.setenv("XLA_FLAGS", "")  # grid.devices edits it; restored afterwards
    code = run_cli(train_main, ["env=cartpole", f"run_dir={tmp_path / 'r'}", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and needle in err[0], err


def test_split_grid_overrides():
    rest, grid = split_grid_overrides({"env": "ant", "grid.seeds": 3})
    assert rest == {"env": "ant"} and grid == {"seeds": 3}
    assert split_grid_overrides({"env": "ant"}) == ({"env": "ant"}, None)
    with pytest.raises(ConfigError):
        split_grid_overrides({"grid": 3})


def test_a_resumed_grid_keeps_the_layout_its_batches_were_trained_with(tmp_path):
    """Trained in batches of 6 (5 points padded for 2 host devices), resumed on 1 device:
    the batches of 6 again (their checkpoints hold 6 slots); on 4 devices, refused in one
    line; an interrupted grid's layout read from its first batch's slots; no grid: as asked."""
    import json
    import os

    run_dir = str(tmp_path / "grid")
    assert resumed_batch_layout(run_dir, 5, 1) == 5
    first = os.path.join(run_dir, "batches", "0000")
    os.makedirs(first)
    with open(os.path.join(first, "metrics.jsonl"), "w") as f:
        f.writelines(json.dumps({"iteration": 1, "slot": s}) + "\n" for s in range(6))
    assert resumed_batch_layout(run_dir, 5, 1) == 6
    with open(os.path.join(run_dir, "timing.json"), "w") as f:
        json.dump({"batch_size": 6}, f)
    assert resumed_batch_layout(run_dir, 5, 1) == 6
    assert resumed_batch_layout(run_dir, 6, 2) == 6
    with pytest.raises(ConfigError, match="batches of 6 points, which 4 devices") as e:
        resumed_batch_layout(run_dir, 8, 4)
    assert "\n" not in str(e.value)
