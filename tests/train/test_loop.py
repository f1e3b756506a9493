"""make_train: purity, determinism, chunking (a shorter last chunk in the same program), vmap
over seeds and weights, no recompiles."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from support import TINY

from jaxcsdac.train import make_train
from jaxcsdac.train.grid import GridPoint, GridPrograms, grid_mesh, point_inputs
from jaxcsdac.train.host_loop import fixed_chunks
from jaxcsdac.train.run import resolve_config


@pytest.fixture(scope="module")
def trainer():
    return make_train(resolve_config(TINY))


@pytest.fixture(scope="module")
def run(trainer):
    """A plain scan of n iterations (``Trainer.run`` without ``active``): the reference."""
    return jax.jit(trainer.run, static_argnums=1)


@pytest.fixture(scope="module")
def chunk(trainer):
    """The 2-iteration chunk program ``train_run`` compiles for TINY (``active`` counts)."""
    return jax.jit(trainer.run, static_argnums=1)


@pytest.fixture(scope="module")
def program(chunk):
    return fixed_chunks(lambda s, active: chunk(s, 2, active), 2)


def assert_trees_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def concat(*metrics):
    return jax.tree.map(lambda *m: np.concatenate(m), *metrics)


@pytest.mark.timeout(600)
def test_same_seed_identical_and_chunking_does_not_change_numbers(trainer, run, program):
    """The same seed twice gives the same numbers; 4 iterations as two chunks of the run's
    program equal one plain 4-iteration scan, state and metrics; another seed differs."""
    s0 = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    end_a, full_a = run(s0, 4)
    end_b, full_b = run(s0, 4)
    assert_trees_equal(full_a, full_b)
    s, m1 = program(2)(s0)
    s, m2 = program(2)(s)
    assert_trees_equal(full_a, concat(m1, m2))
    assert_trees_equal(end_a, s)
    assert int(s.iteration) == 4 and int(full_a["env_steps"][-1]) == 4 * 256
    _, other = run(jax.jit(trainer.init)(jax.random.PRNGKey(1)), 4)
    assert not np.array_equal(np.asarray(other["loss_v0"]), np.asarray(full_a["loss_v0"]))


@pytest.mark.timeout(600)
def test_second_chunk_call_does_not_recompile(trainer, chunk, program):
    s0 = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    s, _ = program(2)(s0)
    before = chunk._cache_size()
    s, _ = program(2)(s)
    s, _ = program(1)(s)
    assert chunk._cache_size() == before == 1  # carry types (weak types, shapes) are stable


@pytest.mark.timeout(600)
def test_a_shorter_last_chunk_runs_in_the_same_program(trainer, run, chunk, program):
    """``Trainer.run``'s ``active``: 2, 1 and 1 iterations of one 2-iteration program (the
    one ``train_run`` compiles for TINY) equal 4 plain iterations; the skipped ones leave
    the state alone and give zero metrics; the program is compiled once (a run of 5
    iterations logged every 3 used to compile two)."""
    s0 = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    end, full = run(s0, 4)
    s, m1 = program(2)(s0)
    s, m2 = program(1)(s)
    s, m3 = program(1)(s)
    assert chunk._cache_size() == 1
    assert int(s.iteration) == 4 and m1["loss_v0"].shape == (2,) and m2["loss_v0"].shape == (1,)
    assert_trees_equal(full, concat(m1, m2, m3))
    assert_trees_equal(end, s)
    _, raw = chunk(s0, 2, np.int32(1))  # the host keeps the first n rows; the rest are 0
    assert float(np.abs(np.asarray(raw["loss_v0"][1:])).max()) == 0.0
    with pytest.raises(ValueError, match="a chunk of 3 iterations in a program of 2"):
        program(3)


@pytest.mark.timeout(600)
def test_vmap_over_seeds_and_weights(trainer):
    """Two (seed, mu1) points as one vmapped program: the grid's (on one device)."""
    points = [GridPoint(0.0, 100.0, 1.0, 0), GridPoint(1.0, 100.0, 1.0, 1)]
    programs = GridPrograms(trainer, grid_mesh(1))
    _, m = programs.runner(2)(2)(programs.init(*point_inputs(points, programs.mesh)))
    assert m["loss_v0"].shape == (2, 2)
    assert bool(jnp.isfinite(m["loss_v0"]).all())
    assert not np.array_equal(np.asarray(m["base_return"][0]), np.asarray(m["base_return"][1]))


def test_metrics_have_the_documented_keys(trainer):
    shapes = jax.eval_shape(lambda k: trainer.run(trainer.init(k), 1)[1], jax.random.PRNGKey(0))
    for key in ("env_steps", "return", "updates_per_episode", "power_w", "violations",
                "lambda", "delivery_ratio", "qos_ratio", "delta", "loss_gamma_c"):
        assert key in shapes


@pytest.mark.timeout(600)
def test_the_trigger_warm_start_sends_in_collection_and_falls_away():
    """send_floor_start = 0.99 over half the run: the first iteration's rollout sends at
    least 99% of the time and logs that floor; past the warm start the floor is 0."""
    warm = make_train(resolve_config({**TINY, "send_floor_start": 0.99,
                                      "send_floor_decay": 0.5}))
    _, m = jax.jit(warm.run, static_argnums=1)(warm.init(jax.random.PRNGKey(3)),
                                               warm.num_iterations)
    assert float(m["update_rate"][0]) >= 0.98
    np.testing.assert_allclose(float(m["send_floor"][0]), 0.99, rtol=1e-6)
    assert float(m["send_floor"][-1]) == 0.0


@pytest.mark.timeout(600)
def test_lambda_on_the_violation_rate_prices_the_indicator_of_lambda():
    """lambda_signal=violation_rate: the cost critic's target is built on 1[C >= rho] (not C),
    and lambda steps on the rollout's share of samples in Lambda less the budget."""
    from jaxcsdac.agents import lyapunov

    over = {**TINY, "lambda_signal": "violation_rate", "violation_budget": 0.5,
            "lambda_kp": 0.0, "rho": 1e-3}
    t = make_train(resolve_config(over))
    ts = t.init(jax.random.PRNGKey(5))
    (env_state, *_), traj = t._rollout(ts, jax.random.PRNGKey(6))
    batch = t._make_batch(ts, env_state, traj, jax.random.PRNGKey(7), ts.multiplier.value)
    dec, cfg = traj["dec"], t.cfg
    indicator = (traj["constraint"] >= 1e-3).astype(jnp.float32) * cfg.reward_scale_base
    _, target = lyapunov.cost_advantage(indicator, dec.vc, traj["vc_next"],
                                        traj["terminated"], traj["done"],
                                        cfg.agent.lyapunov_discount, cfg.gae_lambda)
    np.testing.assert_allclose(np.asarray(batch.target_c), np.asarray(target).reshape(-1),
                               rtol=1e-5, atol=1e-6)
    m, *_, rate = t._multiplier_step(ts, traj)
    share = float((traj["constraint"] >= 1e-3).mean())
    assert share > 0.0  # displaced resets start outside the bound
    assert float(rate) == pytest.approx(share)
    # the integral moves by ki x (share / budget - 1)
    start = float(ts.multiplier.value)
    expected = max(start + cfg.agent.lambda_ki * (share / 0.5 - 1.0), 0.0)
    assert float(m.value) == pytest.approx(expected, rel=1e-5)


@pytest.mark.timeout(600)
def test_the_mu1_curriculum_refunds_the_update_price_before_its_ramp():
    """mu1_ramp_start/end: before the ramp R^0's advantage is built on R^ctrl alone (the
    update price refunded), during it on R^ctrl - share x mu1 beta, after it on R^0."""
    from jaxcsdac.agents import ppo

    t = make_train(resolve_config({**TINY, "mu1": 2.0, "mu1_ramp_start": 0.25,
                                   "mu1_ramp_end": 0.75}))
    ts = t.init(jax.random.PRNGKey(5))
    (env_state, *_), traj = t._rollout(ts, jax.random.PRNGKey(6))
    cfg, dec = t.cfg, traj["dec"]
    assert t.num_iterations == 4  # progress 0, 0.25, 0.5, 0.75
    for iteration, share in ((0, 0.0), (1, 0.0), (2, 0.5), (3, 1.0)):
        at = ts.replace(iteration=jnp.int32(iteration))
        assert float(t.update_price(at)) == pytest.approx(share)
        batch = t._make_batch(at, env_state, traj, jax.random.PRNGKey(7), at.multiplier.value)
        r0 = (traj["r0"] + (1.0 - share) * 2.0 * traj["beta"]) * cfg.reward_scale_base
        adv, _ = ppo.gae(r0, dec.v0, traj["v0_next"], traj["terminated"], traj["done"],
                         cfg.gamma, cfg.gae_lambda)
        adv_c, _ = lyapunov_cost_adv(t, traj)
        lam = at.multiplier.value
        expected = (adv - lam * adv_c) / (1.0 + lam)
        np.testing.assert_allclose(np.asarray(batch.adv0), np.asarray(expected).reshape(-1),
                                   rtol=1e-4, atol=1e-5)


def lyapunov_cost_adv(t, traj):
    from jaxcsdac.agents import lyapunov

    dec, cfg = traj["dec"], t.cfg
    c = t.agent.stability_cost(traj["constraint"]) * cfg.reward_scale_base
    return lyapunov.cost_advantage(c, dec.vc, traj["vc_next"], traj["terminated"],
                                   traj["done"], cfg.agent.lyapunov_discount, cfg.gae_lambda,
                                   cfg.agent.terminal_cost)


def test_the_unconstrained_ablation_trains_on_the_reward_advantage_alone():
    """lyapunov=false: lambda is 0 from the start, so the base actors' advantage is R^0's
    GAE advantage, not the Lagrangian's (A_r - lambda A^C) / (1 + lambda) at lambda_init
    (which it was, lambda held at 1, while the metric said 0)."""
    from jaxcsdac.agents import ppo

    free = make_train(resolve_config({**TINY, "lyapunov": False}))
    ts = free.init(jax.random.PRNGKey(5))
    assert float(ts.multiplier.value) == 0.0
    (env_state, *_), traj = free._rollout(ts, jax.random.PRNGKey(6))
    batch = free._make_batch(ts, env_state, traj, jax.random.PRNGKey(7), ts.multiplier.value)
    dec, cfg = traj["dec"], free.cfg
    adv, _ = ppo.gae(traj["r0"] * cfg.reward_scale_base, dec.v0, traj["v0_next"],
                     traj["terminated"], traj["done"], cfg.gamma, cfg.gae_lambda)
    np.testing.assert_allclose(np.asarray(batch.adv0), np.asarray(adv).reshape(-1),
                               rtol=1e-5, atol=1e-6)
    _, m = jax.jit(free.run, static_argnums=1)(ts, 2)
    assert float(np.abs(np.asarray(m["lambda"])).max()) == 0.0


def test_power_credit_is_the_subcarrier_reward_of_each_step(trainer):
    """pi_L1's per-sub-carrier target: ofdma.subcarrier_reward of each (step, env) of the
    rollout on the first module's reward scale, recomputed here in a plain loop."""
    from jaxcsdac.envs.ofdma import power_from_unit, subcarrier_reward

    ts = trainer.init(jax.random.PRNGKey(3))
    _, traj = jax.jit(trainer._rollout)(ts, jax.random.PRNGKey(4))
    adv, target = jax.jit(trainer._power_credit)(traj, ts.env_state.weights)
    dec, p, w = traj["dec"], trainer.env.params, trainer.cfg.weights
    t_len, n_envs = dec.assign.shape[:2]
    for t in (0, t_len - 1):
        for b in range(0, n_envs, 5):
            r = subcarrier_reward(traj["user_qos"][t, b], traj["cap"][t, b], dec.assign[t, b],
                                  power_from_unit(dec.power_level[t, b], p), w.mu2, w.mu3,
                                  trainer.agent.cfg.power_db_cost, p)
            want = np.asarray(r) * trainer.cfg.reward_scale_first
            np.testing.assert_allclose(np.asarray(target[t, b]), want, rtol=1e-5, atol=1e-7)
            np.testing.assert_allclose(np.asarray(adv[t, b]),
                                       want - np.asarray(dec.v_l1[t, b]), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("scale", [1.0, 10.0])
def test_power_log_std_steps_at_its_own_rate(scale):
    """Adam's first step moves every parameter by about its learning rate: pi_L1's
    log-std by power_std_lr_scale times the common rate, the rest of pi_L1 by the rate."""
    cfg = resolve_config({**TINY, "power_std_lr_scale": scale, "anneal_lr": False})
    tr = make_train(cfg)
    params = tr.agent.init(jax.random.PRNGKey(0))
    grads = jax.tree.map(jnp.ones_like, params)
    opt = tr._optimizer()
    updates, _ = opt.update(grads, opt.init(params), params)
    lr = cfg.learning_rate
    step = np.abs(np.asarray(updates["pi_l1"]["params"]["log_std"]))
    np.testing.assert_allclose(step, scale * lr, rtol=1e-3)
    dense = jax.tree.leaves({k: v for k, v in updates["pi_l1"]["params"].items()
                             if k != "log_std"})
    assert all(np.allclose(np.abs(np.asarray(x)), lr, rtol=1e-3) for x in dense)
