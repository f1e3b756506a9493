"""The mu-grid: one vmapped program equals the single runs it replaces, sharded over two
host devices equals one device, resume skips finished work, and the Pareto extraction."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from jaxcsdac.cli import run_cli
from jaxcsdac.config import ConfigError
from jaxcsdac.envs import Weights
from jaxcsdac.evaluate import EVAL_SEED, agent_policy, run_episodes
from jaxcsdac.train.__main__ import main as train_main
from jaxcsdac.train.grid import (
    GridConfig,
    GridPrograms,
    grid_mesh,
    grid_points,
    grid_run,
    pareto_mask,
    pareto_rows,
    split_grid_overrides,
    train_grid_batch,
)
from jaxcsdac.train.loop import make_train
from jaxcsdac.train.run import resolve_config

TINY = dict(env="cartpole", num_envs=16, unroll_length=16, total_env_steps=16 * 16 * 4,
            update_epochs=2, num_minibatches=2, hidden=[16, 16], log_every=2,
            eval_episodes=3, progress=False)
GRID = dict(mu1=[0.1, 1.0], mu3=[1.0, 3.0], seeds=2)  # 2 x 1 x 2 weights x 2 seeds


def test_grid_points_order_and_defaults():
    cfg = resolve_config({**TINY, "seed": 7, "mu2": 50.0})
    pts = grid_points(cfg, GridConfig.from_flat(GRID))
    assert len(pts) == 8
    assert [(p.mu1, p.mu2, p.mu3, p.seed) for p in pts[:3]] == [
        (0.1, 50.0, 1.0, 7), (0.1, 50.0, 1.0, 8), (0.1, 50.0, 3.0, 7)]


@pytest.mark.timeout(900)
def test_grid_batch_equals_single_runs():
    cfg = resolve_config(TINY)
    trainer = make_train(cfg)
    points = grid_points(cfg, GridConfig.from_flat(GRID))
    programs = GridPrograms(trainer, grid_mesh(1), cfg.eval_episodes)
    final, metrics, per = train_grid_batch(programs, points, chunk=2)  # chunked, vmapped
    train = jax.jit(trainer.train)
    for g, p in enumerate(points):
        ts, m = train(jax.random.PRNGKey(p.seed), Weights.create(p.mu1, p.mu2, p.mu3))
        for k in ("return", "updates_per_episode", "power_w", "lambda", "loss_v0"):
            np.testing.assert_allclose(np.asarray(metrics[k][g]), np.asarray(m[k]),
                                       rtol=1e-4, atol=1e-5, err_msg=f"point {g} {k}")
        single, _ = run_episodes(trainer.env, agent_policy(trainer, ts),
                                 jax.random.PRNGKey(EVAL_SEED), cfg.eval_episodes,
                                 Weights.create(p.mu1, p.mu2, p.mu3))
        for k in ("episode_length", "updates", "mean_power_w", "network_return"):
            np.testing.assert_allclose(np.asarray(per[k][g]), np.asarray(single[k]),
                                       rtol=1e-4, atol=1e-6, err_msg=f"point {g} {k}")
    # the weights reach the training: mu1 0.1 vs 1 (same seed) -> different trigger policy
    a, b = np.asarray(jax.tree.leaves(final.params["pi_h0"])[0])[[0, 4]]
    assert not np.allclose(a, b)


def point_rows(run_dir):
    with open(os.path.join(run_dir, "grid_points.jsonl")) as f:
        return [json.loads(line) for line in f]


@pytest.mark.timeout(900)
def test_grid_run_files_resume_and_two_devices(tmp_path):
    cfg = dict(TINY, run_dir=str(tmp_path / "one"))
    grid = GridConfig.from_flat({**GRID, "batch_size": 4})
    out = grid_run(resolve_config(cfg), grid)
    one = point_rows(out["run_dir"])
    assert [r["point"] for r in one] == list(range(8))
    for name in ("grid.csv", "pareto.csv", "grid.yaml", "config.yaml", "timing.json",
                 "figures/pareto_front.png"):
        assert os.path.exists(os.path.join(out["run_dir"], name)), name
    assert len(out["grid"]) == 4 and all(r["seeds"] == 2 for r in out["grid"])

    # interrupted after 3 chunks (the first batch done, the second half-way), resumed
    part = dict(TINY, run_dir=str(tmp_path / "part"))
    assert grid_run(resolve_config(part), grid, stop_after=3) is None
    assert len(point_rows(part["run_dir"])) == 4
    with pytest.raises(ConfigError, match="resume=true"):
        grid_run(resolve_config(part), grid)
    grid_run(resolve_config({**part, "resume": True}), grid)
    assert point_rows(part["run_dir"]) == one

    # the same grid sharded over two host devices, in a fresh process
    two = str(tmp_path / "two")
    args = [f"{k}={json.dumps(v) if isinstance(v, list) else v}" for k, v in TINY.items()]
    args += [f"run_dir={two}", "grid.mu1=[0.1,1.0]", "grid.mu3=[1.0,3.0]", "grid.seeds=2",
             "grid.batch_size=4", "grid.devices=2"]
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    res = subprocess.run([sys.executable, "-m", "jaxcsdac.train", *args], env=env,
                         capture_output=True, text=True, timeout=800)
    assert res.returncode == 0, res.stderr[-2000:]
    with open(os.path.join(two, "timing.json")) as f:
        assert json.load(f)["devices"] == 2
    for a, b in zip(one, point_rows(two), strict=True):
        assert (a["mu1"], a["mu3"], a["seed"]) == (b["mu1"], b["mu3"], b["seed"])
        for k in ("updates", "mean_power_w", "control_return", "episode_length"):
            np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-6, err_msg=k)


def test_pareto_hand_cases():
    # dominated, ties, a single point
    assert pareto_mask(np.array([[1.0, 1.0]])).tolist() == [True]
    c = np.array([[1, 5], [2, 2], [5, 1], [3, 3], [2, 2], [1, 6]], float)
    assert pareto_mask(c).tolist() == [True, True, True, False, True, False]
    assert pareto_mask(np.array([[2, 2], [2, 3], [3, 2]], float)).tolist() == [
        True, False, False]

    def row(mu1, upd, pw, failed=0, div=0):
        return {"mu1": mu1, "mu2": 1.0, "mu3": 1.0, "updates_mean": upd,
                "mean_power_w_mean": pw, "failed_episodes": failed, "diverged_seeds": div}

    rows = [row(0.1, 10, 5), row(1, 5, 10), row(10, 1, 1, failed=2), row(3, 12, 12),
            row(5, 2, 2, div=1)]
    front = pareto_rows(rows)  # failed and diverged points are not candidates
    assert [r["mu1"] for r in front] == [1, 0.1]
    assert pareto_rows([row(1, 1, 1, failed=1)]) == []


@pytest.mark.parametrize("argv, needle", [
    (["grid.mu1=[-1,2]"], "grid.mu1"),
    (["grid.mu1=[1,1]"], "grid.mu1: repeated"),
    (["grid.seeds=0"], "grid.seeds"),
    (["grid.batch_size=x"], "grid.batch_size"),
    (["grid.sedes=2"], "did you mean grid.seeds"),
    (["grid.mu1=logspace(0,100,3)"], "positive"),
    (["grid.mu1=[1,2]", "grid.devices=64"], "grid.devices"),
    (["grid.mu1=[1,2]", "num_envs=0"], "num_envs"),
])
def test_bad_grid_input_is_one_line(argv, needle, capsys, tmp_path, monkeypatch):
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
