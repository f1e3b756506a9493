"""Tests of the MJX Ant plant (jaxcsdac/envs/ant.py).

MJX vs native MuJoCo: both step the same ``load_ant_model`` model from the same initial
qpos/qvel (one ``Ant.reset``) with the same random controls in [-1, 1], each held for
n_frames = 5 physics steps, over 10 control steps = 50 physics steps. MJX runs in float32,
native MuJoCo in float64. Measured max abs errors over the horizon (CPU, jax/jaxlib 0.9.2,
mujoco 4.0.1, mujoco.mjx, seeds 0-9 of ``_max_errors``):

* Converged solver (Newton, iterations=50, ls_iterations=50): qpos 1.3e-5, qvel 3.4e-4 at
  worst (seeds 0-4: qpos 6.7e-6, qvel 3.4e-4; most seeds ~1e-6 / ~1e-5). This is float32
  round-off, amplified where a foot contact switches on a step earlier or later. It is the
  test that the model, the controls and the stepping are the same. Tolerance (seeds 0-4):
  qpos 5e-5, qvel 2e-3.
* Brax's mjx options (Newton, iterations=1, ls_iterations=4, the default): seeds 0-2 give
  qpos 1.2e-1, qvel 2.3 at worst (seed 1; seeds 0 and 2: ~4e-6 / ~1e-4). One Newton
  iteration does not converge when a contact switches on: from the same state and warm start
  both engines' qacc are ~180 away from the converged one and ~35 away from each other
  (converged, they agree to 1e-4), so the trajectories part at once. Native MuJoCo is not a
  step-by-step reference for these options; that case is a coarse check against blow-ups
  (tolerance qpos 0.5, qvel 10), and ``test_matches_brax_ant`` is the exact check of the
  default configuration (against Brax's own MJX Ant).
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from jaxcsdac.config import ConfigError
from jaxcsdac.envs.ant import Ant, AntConfig, load_ant_model

HORIZON = 10  # control steps (x n_frames = 50 physics steps)


@pytest.fixture(scope="module")
def ant():
    return Ant()


@pytest.fixture(scope="module")
def jitted(ant):
    return jax.jit(ant.reset), jax.jit(ant.step)


def _max_errors(ant: Ant, reset, step, seed: int) -> tuple[float, float]:
    """Max abs (qpos, qvel) gap between MJX and native MuJoCo over HORIZON control steps.

    ``reset``/``step``: ``ant.reset``/``ant.step`` jitted once by the caller.
    """
    data, _ = reset(jax.random.PRNGKey(seed))
    controls = np.asarray(
        jax.random.uniform(jax.random.PRNGKey(1000 + seed), (HORIZON, 8), minval=-1, maxval=1)
    )
    model = ant.mj_model
    native = mujoco.MjData(model)
    native.qpos[:] = np.asarray(data.qpos, np.float64)
    native.qvel[:] = np.asarray(data.qvel, np.float64)
    mujoco.mj_forward(model, native)
    err_q = err_v = 0.0
    for k in range(HORIZON):
        data = step(data, jnp.asarray(controls[k])).state
        native.ctrl[:] = controls[k]
        for _ in range(ant.cfg.n_frames):
            mujoco.mj_step(model, native)
        err_q = max(err_q, float(np.abs(np.asarray(data.qpos) - native.qpos).max()))
        err_v = max(err_v, float(np.abs(np.asarray(data.qvel) - native.qvel).max()))
    return err_q, err_v


@pytest.mark.timeout(300)
@pytest.mark.parametrize(
    "iterations, ls_iterations, n_seeds, tol_q, tol_v",
    [
        # measured max over seeds 0-4: qpos 6.7e-6, qvel 3.4e-4
        pytest.param(50, 50, 5, 5e-5, 2e-3, marks=pytest.mark.slow),
        # Brax's options, coarse (see the module docstring); measured 1.2e-1 / 2.3 (seed 1)
        pytest.param(1, 4, 3, 0.5, 10.0, marks=pytest.mark.slow),
    ],
    ids=["converged_solver", "brax_options"],
)
def test_mjx_matches_native_mujoco(iterations, ls_iterations, n_seeds, tol_q, tol_v):
    ant = Ant(AntConfig(iterations=iterations, ls_iterations=ls_iterations))
    assert ant.mj_model.opt.iterations == iterations
    assert ant.mj_model.opt.ls_iterations == ls_iterations
    assert ant.mj_model.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert ant.mj_model.opt.disableflags == mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    reset, step = jax.jit(ant.reset), jax.jit(ant.step)
    for seed in range(n_seeds):
        err_q, err_v = _max_errors(ant, reset, step, seed)
        assert err_q < tol_q, f"seed {seed}: qpos error {err_q:.3g}"
        assert err_v < tol_v, f"seed {seed}: qvel error {err_v:.3g}"


@pytest.mark.timeout(300)
def test_reward_termination_constraint(ant, jitted):
    reset, step = jitted
    forward = jax.jit(lambda d: mjx.forward(ant.mjx_model, d))
    dt = ant.cfg.n_frames * ant.mj_model.opt.timestep
    data, obs = reset(jax.random.PRNGKey(0))
    assert obs.shape == (27,) and obs.dtype == jnp.float32
    np.testing.assert_array_equal(obs, jnp.concatenate([data.qpos[2:], data.qvel]))

    u = jnp.array([1.5, -2.0, 0.3, -0.7, 0.0, 0.9, -1.0, 0.2])  # two entries out of range
    out = step(data, u)
    uc = jnp.clip(u, -1.0, 1.0)
    np.testing.assert_array_equal(out.state.ctrl, uc)
    v = (out.state.xpos[1, 0] - data.xpos[1, 0]) / dt
    expected = v + ant.cfg.healthy_reward - ant.cfg.ctrl_cost_weight * jnp.sum(uc**2)
    for x in (out.reward, out.terminated, out.constraint, out.speed):
        assert x.shape == () and x.dtype == jnp.float32
    np.testing.assert_allclose(out.reward, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(out.speed, v, rtol=1e-5, atol=1e-6)  # Brax's forward velocity
    np.testing.assert_array_equal(out.obs, jnp.concatenate([out.state.qpos[2:], out.state.qvel]))
    assert abs(float(v)) <= ant.cfg.speed_limit
    assert float(out.constraint) == 0.0
    assert float(out.terminated) == 0.0

    # A large initial forward speed, both ways: C = |v| - 2.3 > 0.
    # The torso is lifted to z = 0.9 (still healthy) so that no foot touches the floor and
    # friction does not slow it during the step.
    for vx in (6.0, -6.0):
        fast = forward(data.replace(
            qpos=data.qpos.at[2].set(0.9), qvel=jnp.zeros_like(data.qvel).at[0].set(vx)
        ))
        out = step(fast, jnp.zeros(8))
        v = (out.state.xpos[1, 0] - fast.xpos[1, 0]) / dt
        assert abs(float(v)) > ant.cfg.speed_limit + 1.0 and float(v) * vx > 0
        assert float(out.terminated) == 0.0
        np.testing.assert_allclose(out.constraint, abs(float(v)) - ant.cfg.speed_limit, rtol=1e-5)

    # The torso dropped below healthy_z_min, or lifted above healthy_z_max: terminated. Low,
    # the ant is flipped onto its back (quat (0, 1, 0, 0)) so that its feet, the only geoms
    # that collide, point up instead of deep into the floor (which would launch it back up).
    upright = data.qpos[3:7]
    for z, quat in ((0.1, jnp.array([0.0, 1.0, 0.0, 0.0])), (1.5, upright)):
        qpos = data.qpos.at[2].set(z).at[3:7].set(quat)
        moved = forward(data.replace(qpos=qpos, qvel=jnp.zeros_like(data.qvel)))
        out = step(moved, jnp.zeros(8))
        torso_z = float(out.state.xpos[1, 2])
        assert not ant.cfg.healthy_z_min <= torso_z <= ant.cfg.healthy_z_max, torso_z
        assert float(out.terminated) == 1.0


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_without_termination_the_healthy_reward_is_paid_only_while_healthy():
    """Brax's terminate_when_unhealthy=False (brax/envs/ant.py): never done, and the reward
    is forward + healthy_reward * is_healthy - ctrl cost."""
    ant = Ant(AntConfig(terminate_when_unhealthy=False))
    reset, step = jax.jit(ant.reset), jax.jit(ant.step)
    forward = jax.jit(lambda d: mjx.forward(ant.mjx_model, d))
    dt = ant.cfg.n_frames * ant.mj_model.opt.timestep
    data, _ = reset(jax.random.PRNGKey(0))
    flipped = data.qpos.at[2].set(0.1).at[3:7].set(jnp.array([0.0, 1.0, 0.0, 0.0]))
    for qpos, healthy in ((data.qpos, True), (flipped, False)):
        start = forward(data.replace(qpos=qpos, qvel=jnp.zeros_like(data.qvel)))
        u = jnp.full(8, 0.5)
        out = step(start, u)
        z = float(out.state.xpos[1, 2])
        assert (ant.cfg.healthy_z_min <= z <= ant.cfg.healthy_z_max) == healthy, z
        v = (out.state.xpos[1, 0] - start.xpos[1, 0]) / dt
        expected = v + ant.cfg.healthy_reward * healthy - ant.cfg.ctrl_cost_weight * 8 * 0.25
        np.testing.assert_allclose(out.reward, expected, rtol=1e-5, atol=1e-5)
        assert float(out.terminated) == 0.0


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_fused_env_vmapped_step_large_batches():
    """jit(vmap(step)) of the ICPS Ant env (plant + trigger + downlink + auto-reset) at the
    advertised batch sizes. A jaxlib 0.10 deadlock appeared at batch >= 334 in the CPU
    Cholesky of vmapped mjx.step; the timeout guards it (we pin jaxlib 0.9.2)."""
    from jaxcsdac.envs import Weights, make_env

    env = make_env("ant")
    states = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(
        jax.random.split(jax.random.PRNGKey(0), 2048), Weights.create(0.2, 100.0, 1.0))
    step = jax.jit(jax.vmap(env.step))
    for batch in (512, 2048):
        s = jax.tree_util.tree_map(lambda x, b=batch: x[:b], states)
        actions = jax.vmap(env.random_action)(jax.random.split(jax.random.PRNGKey(batch), batch))
        t0 = time.perf_counter()
        compiled = step.lower(s, actions).compile()
        t1 = time.perf_counter()
        out = jax.block_until_ready(compiled(s, actions))
        t2 = time.perf_counter()
        print(f"batch {batch}: compile {t1 - t0:.1f} s, step {t2 - t1:.2f} s")
        assert out.obs.base.shape == (batch, env.base_obs_size)
        assert out.obs.first.shape == (batch, env.first_obs_size)
        for x in (out.reward_base, out.reward_first, out.done, out.info.constraint):
            assert x.shape == (batch,) and x.dtype == jnp.float32
            assert bool(jnp.all(jnp.isfinite(x)))
        assert bool(jnp.all(jnp.isfinite(out.plant.qpos)))
        assert float(jnp.std(out.reward_base)) > 0.0  # the members did differ


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.filterwarnings("ignore:Brax System:UserWarning")  # "... not actively maintained"
@pytest.mark.filterwarnings("ignore:Accessing:DeprecationWarning")  # brax's mjx pipeline
def test_matches_brax_ant(ant, jitted):
    """Same reset (the same key split and init qpos) and step as Brax's Ant(backend='mjx')."""
    brax_ant = pytest.importorskip("brax.envs.ant")
    env = brax_ant.Ant(backend="mjx")
    reset, step = jitted
    key = jax.random.PRNGKey(3)
    bs = jax.jit(env.reset)(key)
    data, obs = reset(key)
    np.testing.assert_array_equal(data.qpos, bs.pipeline_state.q)
    np.testing.assert_array_equal(data.qvel, bs.pipeline_state.qd)
    np.testing.assert_array_equal(obs, bs.obs)
    u = jax.random.uniform(jax.random.PRNGKey(9), (8,), minval=-1.0, maxval=1.0)
    bs = jax.jit(env.step)(bs, u)
    out = step(data, u)
    np.testing.assert_allclose(out.state.qpos, bs.pipeline_state.q, atol=1e-6)
    np.testing.assert_allclose(out.obs, bs.obs, atol=1e-6)
    np.testing.assert_allclose(out.reward, bs.reward, rtol=1e-5, atol=1e-5)  # dt in f32 vs f64
    assert float(out.terminated) == float(bs.done)


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    "kwargs, key",
    [
        ({"solver": "pgs"}, "solver"),
        ({"n_frames": 0}, "n_frames"),
        ({"n_frames": -3}, "n_frames"),
        ({"n_frames": 2.5}, "n_frames"),
        ({"iterations": 0}, "iterations"),
        ({"ls_iterations": 0}, "ls_iterations"),
        ({"healthy_z_min": 1.0, "healthy_z_max": 1.0}, "healthy_z_min"),
        ({"healthy_z_min": 1.2}, "healthy_z_min"),
        ({"speed_limit": 0.0}, "speed_limit"),
        ({"ctrl_cost_weight": -0.1}, "ctrl_cost_weight"),
        ({"reset_noise_scale": "0.1"}, "reset_noise_scale"),
    ],
)
def test_bad_config_names_the_key(kwargs, key):
    with pytest.raises(ConfigError, match=rf"^{key}:"):
        AntConfig(**kwargs)


@pytest.mark.timeout(60)
def test_load_ant_model_options():
    model = load_ant_model(AntConfig(solver="cg", iterations=3, ls_iterations=7))
    assert model.opt.solver == mujoco.mjtSolver.mjSOL_CG
    assert (model.opt.iterations, model.opt.ls_iterations) == (3, 7)
    assert (model.nq, model.nv, model.nu) == (15, 14, 8)
    assert model.body(1).name == "torso"
