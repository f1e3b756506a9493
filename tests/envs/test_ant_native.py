"""The native-physics Ant (``physics=native``: MuJoCo's C engine through a host callback)
against MJX and against a plain ``mj_step`` loop.

Tolerances against MJX are test_ant.py's (MJX vs native MuJoCo, 10 control steps): the
native path is native MuJoCo, its state rounded to float32 between control steps (measured,
seeds 0-2, converged solver: qpos ~1e-5, qvel ~3e-4, the same as test_ant.py's float64
reference). Against a plain ``mj_step`` loop that rounds the same way it is exact.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxcsdac.config import ConfigError
from jaxcsdac.envs.ant import (
    Ant,
    AntConfig,
    NativeData,
    NativeEngine,
    ant_init_qpos,
    load_ant_model,
)

HORIZON = 10


def _random_batch(model, rng, b: int):
    """float32 qpos near the initial pose, small qvel, a zero warm start: (b, .) each."""
    qpos = ant_init_qpos(model) + rng.uniform(-0.1, 0.1, (b, model.nq))
    qvel = rng.normal(0.0, 0.1, (b, model.nv))
    return qpos.astype(np.float32), qvel.astype(np.float32), np.zeros((b, model.nv), np.float32)


def _controls(seed: int) -> jax.Array:
    return jax.random.uniform(jax.random.PRNGKey(1000 + seed), (HORIZON, 8), minval=-1,
                              maxval=1)


def _trajectory(ant: Ant, seed: int):
    reset, step = jax.jit(ant.reset), jax.jit(ant.step)
    data, obs = reset(jax.random.PRNGKey(seed))
    out = []
    for u in _controls(seed):
        ps = step(data, u)
        data = ps.state
        out.append((np.asarray(data.qpos), np.asarray(data.qvel), float(ps.reward),
                    float(ps.terminated), float(ps.constraint), np.asarray(ps.obs)))
    return obs, out


@pytest.mark.timeout(600)
@pytest.mark.parametrize(
    "iterations, ls_iterations, n_seeds, tol_q, tol_v, tol_r",
    [pytest.param(50, 50, 3, 5e-5, 2e-3, 5e-3, marks=pytest.mark.slow),
     (1, 4, 2, 0.5, 10.0, 20.0)],
    ids=["converged_solver", "brax_options"],
)
def test_native_matches_mjx(iterations, ls_iterations, n_seeds, tol_q, tol_v, tol_r):
    kw = dict(iterations=iterations, ls_iterations=ls_iterations)
    mjx_ant, native_ant = Ant(AntConfig(**kw)), Ant(AntConfig(physics="native", **kw))
    for seed in range(n_seeds):
        obs_m, traj_m = _trajectory(mjx_ant, seed)
        obs_n, traj_n = _trajectory(native_ant, seed)
        np.testing.assert_array_equal(obs_m, obs_n)  # the same reset, bit for bit
        for k, (m, n) in enumerate(zip(traj_m, traj_n, strict=True)):
            assert np.abs(m[0] - n[0]).max() < tol_q, (seed, k)
            assert np.abs(m[1] - n[1]).max() < tol_v, (seed, k)
            assert abs(m[2] - n[2]) < tol_r, (seed, k)
            if iterations > 1:
                assert m[3] == n[3]  # termination and constraint agree
                assert abs(m[4] - n[4]) < tol_r
            np.testing.assert_array_equal(n[5], np.concatenate([n[0][2:], n[1]]))


@pytest.mark.timeout(300)
def test_native_equals_mj_step_loop():
    """The callback is ``n_frames`` mj_step from the float32 state, warm start carried."""
    ant = Ant(AntConfig(physics="native", native_threads=1))
    model = ant.mj_model
    data, _ = jax.jit(ant.reset)(jax.random.PRNGKey(5))
    step = jax.jit(ant.step)
    d = mujoco.MjData(model)
    qpos, qvel = np.asarray(data.qpos), np.asarray(data.qvel)
    warm = np.zeros(model.nv, np.float32)
    x_before = np.asarray(data.xpos)
    for u in _controls(5):
        d.qpos[:], d.qvel[:], d.qacc_warmstart[:], d.ctrl[:] = qpos, qvel, warm, u
        for _ in range(ant.cfg.n_frames):
            mujoco.mj_step(model, d)
        qpos, qvel = d.qpos.astype(np.float32), d.qvel.astype(np.float32)
        warm, xpos = d.qacc_warmstart.astype(np.float32), d.xpos[1].astype(np.float32)
        ps = step(data, u)
        data = ps.state
        np.testing.assert_array_equal(data.qpos, qpos)
        np.testing.assert_array_equal(data.qvel, qvel)
        np.testing.assert_array_equal(data.qacc_warmstart, warm)
        np.testing.assert_array_equal(data.xpos, xpos)
        v = (xpos[0] - x_before[0]) / ant.dt
        expected = v + 1.0 - 0.5 * float(np.sum(np.square(np.asarray(u))))
        np.testing.assert_allclose(ps.reward, expected, rtol=1e-5, atol=1e-5)
        x_before = xpos


@pytest.mark.timeout(300)
def test_batched_rollout_equals_mj_step_per_env():
    """On 2 threads, over a batch and 60 control steps with contacts (random inputs), the
    engine's one ``mujoco.rollout`` call equals ``n_frames`` mj_step per env, the warm start
    and the torso's xpos read from MjData, all rounded to float32 between steps."""
    model = load_ant_model()
    engine = NativeEngine(model, n_frames=5, threads=2)
    rng = np.random.default_rng(3)
    b, f32 = 16, np.float32
    qpos, qvel, warm = _random_batch(model, rng, b)
    ref = [qpos.copy(), qvel.copy(), warm.copy()]
    d = mujoco.MjData(model)
    contacts = 0
    for _ in range(60):
        ctrl = rng.uniform(-1, 1, (b, model.nu)).astype(f32)
        qpos, qvel, warm, xpos = engine.step(qpos, qvel, warm, ctrl)
        ref_xpos = np.empty((b, 3), f32)
        for i in range(b):
            d.qpos[:], d.qvel[:], d.qacc_warmstart[:], d.ctrl[:] = (x[i] for x in (*ref, ctrl))
            mujoco.mj_step(model, d, 5)
            for x, y in zip(ref, (d.qpos, d.qvel, d.qacc_warmstart), strict=True):
                x[i] = y
            ref_xpos[i] = d.xpos[1]
            contacts += d.ncon
        for x, y in zip((qpos, qvel, warm, xpos), (*ref, ref_xpos), strict=True):
            np.testing.assert_array_equal(x, y)
    assert contacts > 0  # the feet touch the floor


@pytest.mark.timeout(120)
def test_callers_on_several_threads_get_their_own_results():
    """Two devices' callbacks may call the engine at once (pmap): each gets its batch's
    result, as if called alone."""
    from concurrent.futures import ThreadPoolExecutor

    model = load_ant_model()
    engine = NativeEngine(model, n_frames=5, threads=2)
    rng = np.random.default_rng(4)
    batches = [(*_random_batch(model, rng, 32),
                rng.uniform(-1, 1, (32, model.nu)).astype(np.float32)) for _ in range(4)]
    alone = [engine.step(*b) for b in batches]
    with ThreadPoolExecutor(4) as pool:
        for _ in range(5):
            together = list(pool.map(lambda b: engine.step(*b), batches))
            for x, y in zip(alone, together, strict=True):
                for a, b in zip(x, y, strict=True):
                    np.testing.assert_array_equal(a, b)


@pytest.mark.timeout(60)
def test_native_engine_refuses_a_model_it_cannot_read():
    model = load_ant_model()
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    with pytest.raises(ValueError, match="warm start"):
        NativeEngine(model, n_frames=5)


@pytest.mark.timeout(300)
def test_vmapped_batch_is_one_callback():
    ant = Ant(AntConfig(physics="native", native_threads=2))
    calls = []
    inner = ant.native.step

    def counting(*args):
        calls.append(args[0].shape)
        return inner(*args)

    ant.native.step = counting
    b = 6
    data, _ = jax.jit(jax.vmap(ant.reset))(jax.random.split(jax.random.PRNGKey(0), b))
    u = jax.random.uniform(jax.random.PRNGKey(1), (b, 8), minval=-1, maxval=1)
    batched = jax.jit(jax.vmap(ant.step))(data, u)
    assert calls == [(b, ant.mj_model.nq)]  # one callback for the whole batch
    assert isinstance(batched.state, NativeData)
    single = jax.jit(ant.step)
    for i in range(b):
        one = single(jax.tree.map(lambda x, i=i: x[i], data), u[i])
        np.testing.assert_array_equal(one.state.qpos, batched.state.qpos[i])
        np.testing.assert_array_equal(one.reward, batched.reward[i])


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_native_physics_trains_from_the_config_key():
    from jaxcsdac.train import make_train
    from jaxcsdac.train.config import TrainConfig

    cfg = TrainConfig.from_flat(dict(env="ant", physics="native", num_envs=4, unroll_length=8,
                                     total_env_steps=64, update_epochs=1, num_minibatches=2,
                                     hidden=[8]))
    assert cfg.env_kwargs["physics"] == "native"
    trainer = make_train(cfg)
    assert trainer.env.plant.native is not None
    state, metrics = jax.jit(trainer.train)(jax.random.PRNGKey(0))
    assert isinstance(state.env_state.plant, NativeData)
    assert state.env_state.plant.qpos.shape == (4, 15)
    assert bool(jnp.all(jnp.isfinite(metrics["loss_v0"])))
    assert float(metrics["state_finite"][-1]) == 1.0


@pytest.mark.timeout(60)
@pytest.mark.parametrize("kwargs, key", [({"physics": "bullet"}, "physics"),
                                         ({"native_threads": -1}, "native_threads")])
def test_bad_physics_config(kwargs, key):
    with pytest.raises(ConfigError, match=rf"^{key}:"):
        AntConfig(**kwargs)
