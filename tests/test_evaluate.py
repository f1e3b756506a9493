"""Test episodes: the per-episode last violation step against the trace it summarizes; the
UUB recovery test's recovery steps, block, pooling and CLI key."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcsdac.envs import Weights, make_env
from jaxcsdac.envs.allocation import AllocationConfig
from jaxcsdac.evaluate import (
    EVAL_METRICS,
    evaluate_run,
    format_table,
    pool_recovery,
    recovery_steps,
    recovery_summary,
    run_episodes,
    run_recovery,
    summarize,
)

W = Weights.create(0.2, 100.0, 1.0)  # the reward weights of these tests


def test_last_violation_step_matches_the_trace():
    env = make_env("cartpole", constraint_x=0.05)  # C > 0 within reach of a random policy
    per, trace = run_episodes(env, lambda s, k: env.random_action(k), jax.random.PRNGKey(3), 6, W)
    c, alive = np.asarray(trace["constraint"]), np.asarray(trace["alive"])
    last = np.asarray(per["last_violation_step"])
    for e in range(6):
        steps = np.nonzero((c[e] > 0) & (alive[e] > 0))[0]
        assert last[e] == (steps.max() if len(steps) else -1), e
    assert (last >= 0).any(), "a random policy should leave |x| <= 0.05 at least once"
    summary = summarize(per, env.episode_length)
    assert summary["last_violation_step"] == int(last.max())

    calm = {**per, "last_violation_step": np.full(6, -1)}
    assert summarize(calm, env.episode_length)["last_violation_step"] is None


def test_the_traced_speed_averages_to_the_episodes_mean_speed():
    """The per-step speed of the trace (its spread within a gait's cycle is what a per-step
    speed limit constrains) is the one ``mean_speed`` averages over the alive steps."""
    env = make_env("cartpole")
    per, trace = run_episodes(env, lambda s, k: env.random_action(k), jax.random.PRNGKey(4), 5, W)
    v, alive = np.asarray(trace["speed"], np.float64), np.asarray(trace["alive"])
    assert v.shape == alive.shape and np.abs(v).max() > 0
    np.testing.assert_allclose((v * alive).sum(1) / alive.sum(1), per["mean_speed"], rtol=1e-5)


# --- the UUB recovery test (the paper's Definition 3) ---
T = 300  # cart-pole's episode length


def test_recovery_steps_on_constructed_episodes():
    # never left the bound; last C > 0 at step 41; failed at 120 steps; outside on the
    # last step (299); back inside at the last step (298 was the last outside)
    length = np.array([T, T, 120, T, T], np.float32)
    last = np.array([-1, 41, 30, 299, 298], np.int32)
    np.testing.assert_array_equal(recovery_steps(length, last, T), [0, 42, -1, -1, 299])
    # the same function inside a jitted program
    np.testing.assert_array_equal(jax.jit(lambda a, b: recovery_steps(a, b, T))(length, last),
                                  [0, 42, -1, -1, 299])

    per = {k: np.ones(5) for k in EVAL_METRICS}
    per.update(episode_length=length, last_violation_step=last, updates=np.arange(5.0))
    block = recovery_summary(per, T)
    assert (block["episodes"], block["recovered"], block["failed"]) == (5, 3, 1)
    assert block["max_recovery_steps"] == 299
    assert block["mean_recovery_steps"] == pytest.approx((0 + 42 + 299) / 3)
    assert block["mean"]["updates"] == 2.0  # summarize's mean, over every episode
    assert [r["recovery_steps"] for r in block["per_episode"]] == [0, 42, -1, -1, 299]
    assert "per_episode" not in recovery_summary(per, T, rows=False)
    none = recovery_summary({**per, "episode_length": np.full(5, 10.0)}, T)
    assert none["recovered"] == 0 and none["max_recovery_steps"] is None
    assert none["mean_recovery_steps"] is None and none["failed"] == 5


def test_pool_recovery_sums_over_seeds():
    per = {k: np.ones(2) for k in EVAL_METRICS}
    a = recovery_summary({**per, "episode_length": np.full(2, T),
                          "last_violation_step": np.array([9, 19])}, T)
    b = recovery_summary({**per, "episode_length": np.array([T, 5.0]),
                          "last_violation_step": np.array([59, 3])}, T)
    pooled = pool_recovery([a, b])
    assert (pooled["episodes"], pooled["recovered"], pooled["failed"]) == (4, 3, 1)
    assert pooled["max_recovery_steps"] == 60
    assert pooled["mean_recovery_steps"] == pytest.approx((10 + 20 + 60) / 3)
    assert pooled["mean"]["episode_length"] == pytest.approx((3 * T + 5) / 4)
    assert pool_recovery([a, None]) is None and pool_recovery([]) is None


def _hold_zero(env):
    """Never sends an update: the actuator holds u = 0, the pole falls."""
    def policy(state, key):
        return env.random_action(key).replace(beta=jnp.int32(0))
    return policy


def _check_against_trace(per, trace, steps):
    """recovery_steps r >= 0: C > 0 on step r - 1 and never after; -1: failed or outside
    on the last step."""
    c = np.asarray(trace["constraint"])
    for e, r in enumerate(np.asarray(per["recovery_steps"])):
        if r >= 0:
            assert (c[e, r:] <= 0).all() and (r == 0 or c[e, r - 1] > 0), e
        else:
            assert per["episode_length"][e] < steps or c[e, -1] > 0, e


def test_lqr_recovers_and_holding_zero_fails():
    from jaxcsdac.baselines import run_model_based_episodes

    env = make_env("cartpole")
    # LQR (the model-based baseline) pulls the cart back toward x = 0
    per, trace = run_model_based_episodes(env, jax.random.PRNGKey(1), 4, 0.2, W, displaced=True)
    x1 = np.abs(np.asarray(trace["plant_obs"])[:, 0, 0])  # x after the first step
    assert ((x1 > 1.25) & (x1 < 1.95)).all(), x1  # started at |x0| in [1.3, 1.9]
    rec = np.asarray(per["recovery_steps"])
    assert (rec > 0).all() and (rec < 150).all(), rec
    _check_against_trace(per, trace, T)
    block = recovery_summary(jax.tree.map(np.asarray, per), T)
    assert block["recovered"] == 4 and block["failed"] == 0
    assert block["max_recovery_steps"] == rec.max()

    block, trace = run_recovery(env, _hold_zero(env), 4, W)
    assert block["recovered"] == 0 and block["failed"] == 4
    assert all(r["recovery_steps"] == -1 for r in block["per_episode"])

    # alive to the end but still outside at step 19: not recovered, not failed
    short = make_env("cartpole", episode_length=20)
    per, trace = run_model_based_episodes(short, jax.random.PRNGKey(1), 3, 0.2, W,
                                          displaced=True)
    np.testing.assert_array_equal(per["recovery_steps"], [-1, -1, -1])
    np.testing.assert_array_equal(per["episode_length"], [20, 20, 20])
    _check_against_trace(per, trace, 20)


def test_standard_episodes_ignore_a_training_displaced_fraction():
    env = make_env("cartpole")
    trained_wide = make_env("cartpole", displaced_fraction=1.0)
    policy = _hold_zero(env)
    key = jax.random.PRNGKey(7)
    ref, ref_trace = run_episodes(env, policy, key, 4, W)
    same, trace = run_episodes(trained_wide, policy, key, 4, W, displaced=False)
    assert set(same) == set(ref) and "recovery_steps" not in same
    for k in ref:
        np.testing.assert_array_equal(same[k], ref[k], err_msg=k)
    alive = np.asarray(ref_trace["alive"]) > 0  # past the end, auto-resets differ
    np.testing.assert_array_equal(np.asarray(trace["plant_obs"])[alive],
                                  np.asarray(ref_trace["plant_obs"])[alive])
    displaced, _ = run_episodes(env, policy, key, 4, W, displaced=True)
    assert not np.array_equal(displaced["violations"], ref["violations"])


def test_evaluate_run_writes_the_recovery_block(tmp_path):
    from jaxcsdac.train.loop import make_train
    from jaxcsdac.train.run import resolve_config

    trainer = make_train(resolve_config({"env": "cartpole", "num_envs": 4, "hidden": [8]}))
    ts = trainer.init(jax.random.PRNGKey(0))
    summary = evaluate_run(trainer, ts, str(tmp_path), 2, recovery_episodes=3)
    with open(tmp_path / "eval.json") as f:
        saved = json.load(f)
    rec = saved["recovery"]
    assert rec == summary["recovery"] and saved["episodes"] == 2
    assert rec["episodes"] == 3 and len(rec["per_episode"]) == 3
    assert rec["recovered"] + rec["failed"] <= 3 and set(rec["mean"]) == set(EVAL_METRICS)
    assert (tmp_path / "figures" / "recovery.png").stat().st_size > 0
    assert "UUB recovery from displaced starts: " in format_table(summary)
    off = evaluate_run(trainer, ts, None, 2, recovery_episodes=0)
    assert "recovery" not in off and off["mean"] == summary["mean"]
    assert "UUB recovery" not in format_table(off)


@pytest.mark.parametrize("value", ["-1", "1.5", "true", "abc"])
def test_cli_validates_recovery_episodes(value, tmp_path, capsys):
    from jaxcsdac.cli import run_cli
    from jaxcsdac.evaluate import main

    code = run_cli(main, [f"run_dir={tmp_path}", f"recovery_episodes={value}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "recovery_episodes" in err[0], err


def test_cli_lists_recovery_episodes_among_its_keys(tmp_path, capsys):
    from jaxcsdac.cli import run_cli
    from jaxcsdac.evaluate import main

    assert run_cli(main, [f"run_dir={tmp_path}", "recovery=3"]) == 2
    assert "recovery_episodes" in capsys.readouterr().err


def test_the_allocator_audits_at_its_margin_and_the_users_rows_add_up(tmp_path):
    """The model-based baseline's downlink is the allocator: its radiated power is the
    reference, every served user sits at the allocator's margin (1.01, +0.043 dB), and the
    eMBB QoS is the reference's. A policy at twice the power audits at 2x."""
    from jaxcsdac import plots
    from jaxcsdac.baselines import run_model_based_episodes
    from jaxcsdac.evaluate import user_power_rows

    env = make_env("cartpole")
    per, trace = run_model_based_episodes(env, jax.random.PRNGKey(2), 3, 0.2, W)
    s = summarize(jax.tree.map(np.asarray, per), env.episode_length)
    assert s["power_ratio"] == pytest.approx(1.0, rel=1e-5)
    np.testing.assert_allclose(s["mean"]["embb_qos_ratio"], s["mean"]["reference_embb_qos_ratio"])
    np.testing.assert_allclose(s["mean"]["urllc_power_w"] + s["mean"]["embb_power_w"],
                               s["mean"]["mean_power_w"], rtol=1e-5)
    rows = user_power_rows(jax.tree.map(np.asarray, trace), env.params.num_urllc)
    assert [r["kind"] for r in rows] == ["urllc"] + ["embb"] * 8
    updates = int(np.asarray(per["updates"]).sum())
    assert rows[0]["steps"] == updates  # the gateway needs service only at beta = 1
    for r in rows:
        assert r["min_margin_db"] == pytest.approx(10 * np.log10(1.01), abs=2e-3)
        assert r["max_margin_db"] == pytest.approx(10 * np.log10(1.01), abs=2e-3)
    plots.power_against_need(jax.tree.map(np.asarray, trace), 1, str(tmp_path / "p.png"))
    assert (tmp_path / "p.png").stat().st_size > 0
    # the same design with twice the allocator's margin: twice the power, same QoS
    per2, _ = run_model_based_episodes(env, jax.random.PRNGKey(2), 3, 0.2, W,
                                       allocation=AllocationConfig(margin=2.02))
    s2 = summarize(jax.tree.map(np.asarray, per2), env.episode_length)
    assert s2["power_ratio"] == pytest.approx(2.0, rel=1e-4)
    assert s2["mean"]["embb_qos_ratio"] == s["mean"]["embb_qos_ratio"]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_lambda_zero_trains_one_policy_at_any_bound_and_is_tested_at_another(tmp_path):
    """lyapunov=false: the bound enters C alone, so two runs at two bounds learn the same
    parameters; ``evaluate constraint_x=... out_dir=...`` tests that policy at another bound
    into a new folder (same episodes, more violations at a tighter bound)."""
    from support import TINY

    from jaxcsdac.evaluate import main
    from jaxcsdac.train.run import load_config, resolve_config, train_run

    base = {**TINY, "lyapunov": False, "displaced_fraction": 0.0}
    runs = {}
    for x in (1.1, 0.3):
        cfg = resolve_config({**base, "constraint_x": x, "run_dir": str(tmp_path / f"x{x}")})
        runs[x] = train_run(cfg)["state"].params
    for name in runs[1.1]:  # bit for bit, but Gamma_C: it learns C, which the bound moves
        same = [np.array_equal(a, b) for a, b in zip(jax.tree.leaves(runs[1.1][name]),
                                                      jax.tree.leaves(runs[0.3][name]),
                                                      strict=True)]
        assert all(same) == (name != "gamma_c"), name
    out = tmp_path / "at0.05"
    assert main([f"run_dir={tmp_path / 'x1.1'}", "constraint_x=0.05", f"out_dir={out}",
                 "episodes=4", "recovery_episodes=0"]) == 0
    cfg = load_config(str(out))  # a test folder: the config and metrics, no checkpoint
    assert cfg.env_kwargs["constraint_x"] == 0.05 and not cfg.agent.lyapunov
    near = json.loads((out / "eval.json").read_text())
    assert main([f"run_dir={tmp_path / 'x1.1'}", "episodes=4", "recovery_episodes=0"]) == 0
    far = json.loads((tmp_path / "x1.1" / "eval.json").read_text())
    assert near["mean"]["episode_length"] == far["mean"]["episode_length"]
    assert near["mean"]["violations"] >= far["mean"]["violations"]
    assert (out / "metrics.jsonl").read_text() == (tmp_path / "x1.1" / "metrics.jsonl").read_text()


def test_a_test_at_another_bound_refuses_a_run_trained_with_lambda(tmp_path, capsys):
    """Refused in one line before any checkpoint is read: a run trained with lambda (its
    policy depends on the bound), half a request, the other env's bound, out_dir = run_dir."""
    from support import TINY

    from jaxcsdac.cli import run_cli
    from jaxcsdac.evaluate import main, retest_config
    from jaxcsdac.train.run import load_config, resolve_config
    from jaxcsdac.train.run_folder import RunFolder

    folders = {}
    for name, lyapunov in (("lam", True), ("free", False)):
        folders[name] = tmp_path / name
        folders[name].mkdir()
        RunFolder(str(folders[name])).save_config(resolve_config(
            {**TINY, "lyapunov": lyapunov, "run_dir": str(folders[name])}))
    lam, free = folders["lam"], folders["free"]
    for args, key in (([f"run_dir={lam}", "constraint_x=0.5", f"out_dir={tmp_path / 'o'}"],
                       "lyapunov=true"),
                      ([f"run_dir={free}", "constraint_x=0.5"], "out_dir"),
                      ([f"run_dir={free}", "speed_limit=1.0", f"out_dir={tmp_path / 'o'}"],
                       "speed_limit"),
                      ([f"run_dir={free}", "constraint_x=0.5", f"out_dir={free}"], "out_dir")):
        assert run_cli(main, args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and key in err[0], err
    # a grid's retest runs its training's protocol: a test key or recovery count is refused
    grid = RunFolder(str(free)).grid_config
    open(grid, "w").write("seeds: 2\n")
    for extra in ("seed=5", "recovery_episodes=0"):
        assert run_cli(main, [f"run_dir={free}", extra, f"out_dir={tmp_path / 'o'}"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and extra.split("=")[0] in err[0], err
    os.remove(grid)
    assert not (tmp_path / "o").exists()
    # out_dir alone (a new test of the same policy, e.g. the sampled one) takes any run
    new = retest_config(str(lam), str(tmp_path / "o"))
    assert new.run_dir == str(tmp_path / "o") and new.agent.lyapunov
    assert {k: v for k, v in new.to_flat().items() if k != "run_dir"} == {
        k: v for k, v in load_config(str(lam)).to_flat().items() if k != "run_dir"}


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_lambda_zero_grid_is_tested_at_another_bound_point_by_point(tmp_path):
    """``evaluate constraint_x=... out_dir=...`` on a grid folder: every point's policy tested
    again, into a grid folder that ``report table`` reads. At the grid's own bound the rows
    are the grid's own; at a tighter one the same episodes (same policy, same test key)
    violate at least as often."""
    from support import TINY

    from jaxcsdac.evaluate import evaluate_run, main
    from jaxcsdac.report import run_row
    from jaxcsdac.sweep import grid_run
    from jaxcsdac.train.grid import GridConfig, load_grid_point
    from jaxcsdac.train.run import load_config, resolve_config
    from jaxcsdac.train.run_folder import RunFolder

    src = str(tmp_path / "grid")
    x = 0.3
    cfg = resolve_config({**TINY, "lyapunov": False, "constraint_x": x, "run_dir": src})
    grid_run(cfg, GridConfig.from_flat({"seeds": 2, "batch_size": 1, "devices": 1}))
    own = RunFolder(src).read_point_rows()
    for bound, out in ((x, tmp_path / "same"), (0.05, tmp_path / "tight")):
        assert main([f"run_dir={src}", f"constraint_x={bound}", f"out_dir={out}",
                     f"episodes={cfg.eval_episodes}"]) == 0
        assert load_config(str(out)).env_kwargs["constraint_x"] == bound
        rows = RunFolder(str(out)).read_point_rows()
        assert [r["seed"] for r in rows] == [r["seed"] for r in own] == [cfg.seed, cfg.seed + 1]
        for new, old in zip(rows, own, strict=True):
            assert new["episode_length"] == old["episode_length"]
            assert new["final_lambda"] == old["final_lambda"] == 0.0
            if bound == x:
                assert new["violations"] == old["violations"]
                assert new["recovery"] == old["recovery"]
            else:
                assert new["violations"] >= old["violations"]
    tight, same = run_row(str(tmp_path / "tight")), run_row(str(tmp_path / "same"))
    assert tight["violations"][0] >= same["violations"][0]
    assert tight["violations"][0] > 0  # 5 cm: a cart that never leaves it is not this test

    # out_dir alone, deterministic=false: the sampled policy of every point, as the
    # single-run test of that point's state with the same flag computes it
    sampled = tmp_path / "sampled"
    assert main([f"run_dir={src}", "deterministic=false", f"out_dir={sampled}",
                 f"episodes={cfg.eval_episodes}"]) == 0
    rows = RunFolder(str(sampled)).read_point_rows()
    for i, (new, old) in enumerate(zip(rows, own, strict=True)):
        assert new["control_return"] != old["control_return"]  # the input noise is in it
        trainer, ts, _ = load_grid_point(src, i)
        alone = evaluate_run(trainer, ts, None, cfg.eval_episodes, deterministic=False,
                             recovery_episodes=0)["mean"]
        for k in ("episode_length", "updates", "violations", "control_return"):
            assert new[k] == pytest.approx(alone[k], rel=1e-4, abs=1e-6), k
