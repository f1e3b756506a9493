"""Ant (the paper's Section IV-B): Brax's ``ant`` model and reward, stepped with MJX
(``mujoco.mjx``).

The model is Brax's ``envs/assets/ant.xml`` loaded the way Brax loads it (joint-less bodies
fused into their parents) with the solver options Brax sets for its ``mjx`` backend; the
reward is Brax's (forward velocity + healthy reward - control cost - contact cost, the last
being 0 as in Brax's default ``use_contact_forces=False``), ``n_frames`` physics steps per
control step, and the episode terminates as Brax's does, on an unhealthy torso height
(``terminate_when_unhealthy=false``: never, the healthy reward then paid only while healthy).

The safety constraint is on forward speed: C = max(|v| - speed_limit, 0), with v the torso's
x-velocity as the forward reward computes it (the torso's x displacement over one control
step divided by dt = n_frames * timestep).

MJX runs in float32 unless ``jax_enable_x64`` is set; every output of ``step`` is float32.

Two physics engines step the same model (``physics``): ``mjx`` (default), MJX inside the XLA
program; ``native``, MuJoCo's C engine (``mj_step`` through ``mujoco.rollout``) on
``native_threads`` host threads, called from the program as a host callback (``host_call``:
``jax.pure_callback``'s lowering without its per-call conversions; a vmapped batch is one
call over the whole batch). The native state is a ``NativeData``
(qpos, qvel, qacc_warmstart, the torso's xpos, ctrl) stored in float32 between control
steps; inside a control step MuJoCo runs in float64.
"""

from __future__ import annotations

import dataclasses
import os
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from etils import epath
from flax import struct
from mujoco import rollout

from jaxcsdac.config import ConfigError
from jaxcsdac.envs.ant_config import SOLVERS, AntConfig
from jaxcsdac.envs.host_call import host_call
from jaxcsdac.envs.mjx_import import quiet_mjx_import
from jaxcsdac.envs.plant import PlantStep

with quiet_mjx_import():
    from mujoco import mjx

_SOLVERS = {name: getattr(mujoco.mjtSolver, f"mjSOL_{name.upper()}") for name in SOLVERS}
_TORSO = 1  # body index of the torso (0 is the world)


def ant_xml_path() -> epath.Path:
    """The path of Brax's ``envs/assets/ant.xml``."""
    return epath.resource_path("brax") / "envs/assets/ant.xml"


def load_ant_model(cfg: AntConfig = AntConfig()) -> mujoco.MjModel:
    """Brax's Ant as a native ``mujoco.MjModel`` with Brax's ``mjx``-backend options.

    Loaded with ``brax.io.mjcf.load_mjmodel`` (which fuses joint-less bodies, as Brax does),
    then: solver from ``cfg.solver`` (Newton by default), ``disableflags = EULERDAMP`` (set,
    not or-ed, as Brax does), ``iterations`` and ``ls_iterations`` from ``cfg``. The MJX plant,
    the benchmarks and the native-MuJoCo reference all use this same model.
    """
    from brax.io import mjcf  # lazy: brax is only needed for its asset and its loader

    model = mjcf.load_mjmodel(ant_xml_path())
    model.opt.solver = _SOLVERS[cfg.solver]
    model.opt.disableflags = mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    model.opt.iterations = cfg.iterations
    model.opt.ls_iterations = cfg.ls_iterations
    return model


def ant_init_qpos(model: mujoco.MjModel) -> np.ndarray:
    """(nq,) Brax's initial qpos: the ``init_qpos`` custom numeric, else ``qpos0``."""
    try:
        return np.array(model.numeric("init_qpos").data, dtype=np.float64)
    except KeyError:
        return np.array(model.qpos0, dtype=np.float64)


@struct.dataclass
class NativeData:
    """The Ant's state under ``physics=native`` (float32, shapes of one env): qpos (nq,),
    qvel (nv,), qacc_warmstart (nv,) (the solver's warm start, carried as MuJoCo does),
    xpos (3,) the torso's body position as ``mjData.xpos`` holds it after ``mj_step`` (that
    of the state before the last physics step, as in MJX), ctrl (nu,)."""

    qpos: jax.Array
    qvel: jax.Array
    qacc_warmstart: jax.Array
    xpos: jax.Array
    ctrl: jax.Array


@dataclasses.dataclass
class _RolloutBuffers:
    """The arrays of one batch size's ``mujoco.rollout`` call (float64): the model list, the
    state in (b, nstate), the warm start in (b, nv), the held control (b, n, nu), the
    states out (b, n, nstate) and the sensor data out (b, n, nsensordata)."""

    models: list
    state0: np.ndarray
    warm: np.ndarray
    control: np.ndarray
    states: np.ndarray
    sensordata: np.ndarray


class NativeEngine:
    """MuJoCo's C engine on a batch: ``step(qpos, qvel, warm, ctrl)`` runs ``n_frames``
    ``mj_step`` per env (float64 inside) as one ``mujoco.rollout`` call over the batch, on
    its C++ thread pool (``threads`` threads; 1: the calling thread). Called from the
    program through ``host_call``.

    The rollout returns each physics step's qpos and qvel but not the solver's warm start
    or the torso's xpos, which ``mj_step`` leaves in ``MjData``; both follow from the last
    two states. The forward Euler step without implicit damping is ``qacc_warmstart =
    qacc``, ``qvel' = qvel + h qacc`` (``mj_advance``), so the warm start is (qvel' - qvel) /
    h; and the torso's xpos after ``mj_step`` is that of the state before the last physics
    step, whose free joint puts it at qpos[:3] (``mj_kinematics``). Equal, after the float32
    rounding of the carried state, to a loop of ``mj_step`` (tests/envs/test_ant_native.py).
    """

    def __init__(self, model: mujoco.MjModel, n_frames: int, threads: int = 0):
        torso_joint = model.body_jntadr[_TORSO]
        if (model.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER
                or not (model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
                        or not model.dof_damping.any())):
            raise ValueError("NativeEngine: the warm start is recovered from qvel only under "
                             "Euler integration without implicit damping")
        if (model.jnt_type[torso_joint] != mujoco.mjtJoint.mjJNT_FREE
                or model.jnt_qposadr[torso_joint] != 0):
            raise ValueError("NativeEngine: the torso's xpos is read from a free joint at qpos[:3]")
        self.model, self.n_frames = model, n_frames
        self.threads = max(1, threads or os.cpu_count() or 1)
        self._pool = None  # made on the first step: a thread pool does not survive a fork
        # one rollout at a time: its pool spans the threads, and its MjData and the
        # buffers below are shared (two devices' callbacks may call at once)
        self._lock = threading.Lock()
        self._buffers: dict[int, _RolloutBuffers] = {}  # by batch size
        state = mujoco.mjtState
        self._nstate = mujoco.mj_stateSize(model, state.mjSTATE_FULLPHYSICS.value)
        # offsets in the rollout's state vector (mjtState order: time, qpos, qvel, ...)
        self._qpos = mujoco.mj_stateSize(model, state.mjSTATE_TIME.value)
        self._qvel = self._qpos + model.nq

    def _rollout(self):
        if self._pool is None:
            nthread = self.threads if self.threads > 1 else 0  # 0: on the calling thread
            self._pool = (rollout.Rollout(nthread=nthread),
                          [mujoco.MjData(self.model) for _ in range(self.threads)])
        return self._pool

    def _buffers_for(self, b: int) -> _RolloutBuffers:
        """The rollout's arrays for a batch of ``b``, made once: the call is then made
        with ``skip_checks`` (no shape inference, tiling or output allocation per call)."""
        if b not in self._buffers:
            m, n = self.model, self.n_frames
            self._buffers[b] = _RolloutBuffers(
                models=[m] * b, state0=np.zeros((b, self._nstate)),
                warm=np.zeros((b, m.nv)), control=np.zeros((b, n, m.nu)),
                states=np.zeros((b, n, self._nstate)), sensordata=np.zeros((b, n, m.nsensordata)))
        return self._buffers[b]

    def step(self, qpos, qvel, warm, ctrl):
        """(..., nq), (..., nv), (..., nv), (..., nu) float32 -> qpos, qvel, warm, the
        torso's xpos (..., 3), float32."""
        lead = qpos.shape[:-1]
        m, n = self.model, self.n_frames
        nq, nv = m.nq, m.nv
        qpos, qvel, warm, ctrl = (np.asarray(x).reshape(-1, x.shape[-1])
                                  for x in (qpos, qvel, warm, ctrl))
        b = qpos.shape[0]
        f32 = np.float32
        with self._lock:
            pool, datas = self._rollout()
            buf = self._buffers_for(b)
            # the state in: time 0, qpos, qvel (the rest of the full physics state is 0)
            buf.state0[:, self._qpos:self._qpos + nq] = qpos
            buf.state0[:, self._qvel:self._qvel + nv] = qvel
            buf.warm[:] = warm
            buf.control[:] = ctrl[:, None]  # held for the n physics steps
            pool.rollout(buf.models, datas, buf.state0, buf.control, skip_checks=True,
                         nstep=n, initial_warmstart=buf.warm, state=buf.states,
                         sensordata=buf.sensordata)
            # (b, n, nstate): the state after each physics step; before the last one, the
            # state in (n = 1) or the second to last out. Read before the lock is released
            # (the buffers are the next call's).
            last, before = buf.states[:, -1], (buf.states[:, -2] if n > 1 else buf.state0)
            q1 = last[:, self._qpos:self._qpos + nq]
            v0, v1 = (x[:, self._qvel:self._qvel + nv] for x in (before, last))
            warm1 = (v1 - v0) / m.opt.timestep
            xpos = before[:, self._qpos:self._qpos + 3]
            return (q1.astype(f32).reshape(lead + (nq,)),
                    v1.astype(f32).reshape(lead + (nv,)),
                    warm1.astype(f32).reshape(lead + (nv,)),
                    xpos.astype(f32).reshape(lead + (3,)))


@dataclasses.dataclass(frozen=True, eq=False)
class Ant:
    """The Ant plant; its state is an ``mjx.Data`` (``physics=mjx``) or a ``NativeData``.

    ``eq=False``: the dataclass holds an ``mjx.Model`` (not hashable), so instances compare
    and hash by identity. The models are built in ``__post_init__`` from ``cfg``.
    """

    cfg: AntConfig = AntConfig()
    name: str = "ant"
    obs_size: int = 27
    action_size: int = 8
    mj_model: mujoco.MjModel = dataclasses.field(init=False, repr=False)
    mjx_model: mjx.Model = dataclasses.field(init=False, repr=False)
    init_qpos: jax.Array = dataclasses.field(init=False, repr=False)
    native: NativeEngine | None = dataclasses.field(init=False, repr=False)

    def __post_init__(self):
        if not isinstance(self.cfg, AntConfig):
            raise ConfigError(f"cfg: expected AntConfig, got {type(self.cfg).__name__}")
        mj_model = load_ant_model(self.cfg)
        if self.obs_size != mj_model.nq - 2 + mj_model.nv:
            raise ConfigError(f"obs_size: the model gives {mj_model.nq - 2 + mj_model.nv}")
        if self.action_size != mj_model.nu:
            raise ConfigError(f"action_size: the model gives {mj_model.nu}")
        object.__setattr__(self, "mj_model", mj_model)
        object.__setattr__(self, "mjx_model", mjx.put_model(mj_model, impl="jax"))
        object.__setattr__(self, "init_qpos", jnp.asarray(ant_init_qpos(mj_model)))
        native = None
        if self.cfg.physics == "native":
            native = NativeEngine(mj_model, self.cfg.n_frames, self.cfg.native_threads)
        object.__setattr__(self, "native", native)

    @property
    def dt(self) -> float:
        """Seconds per control step: n_frames * the model's timestep."""
        return self.cfg.n_frames * float(self.mj_model.opt.timestep)

    def obs(self, data: mjx.Data) -> jax.Array:
        """(27,) float32 concat(qpos[2:] (13,), qvel (14,)), as Brax's ``_get_obs``."""
        return jnp.concatenate([data.qpos[2:], data.qvel]).astype(jnp.float32)

    def reset(self, key: jax.Array, displaced: bool | jax.Array = False
              ) -> tuple[mjx.Data | NativeData, jax.Array]:
        """Brax's reset: qpos = init_qpos + U(-noise, noise), qvel = noise * N(0, 1).
        ``displaced`` (a bool, traced or not) starts the torso moving forward at
        U[displaced_low, displaced_high] x speed_limit, outside the bound |v| <= limit.

        Only the positions are computed (``mjx.kinematics``: the free joint's quaternion is
        normalized in qpos and xpos set, bit for bit as ``mjx.forward`` does), not the full
        ``mjx.forward``: ``mjx.step`` recomputes every derived quantity at its start from
        qpos, qvel, ctrl and qacc_warmstart (0 here, as after ``mjx.forward``), and the obs
        and reward read only qpos, qvel and the torso's xpos. So the obs and every later
        step are those of a forwarded reset (velocity- and force-derived fields such as
        ``cvel`` or ``efc_*`` stay 0 in the returned data until its first step).

        Args:
          key: a PRNG key.
        Returns:
          (mjx.Data, or NativeData under ``physics=native``; obs (27,)).
        """
        _, key_q, key_v = jax.random.split(key, 3)  # the same split as Brax's Ant.reset
        m = self.mjx_model
        noise = self.cfg.reset_noise_scale
        qpos = self.init_qpos.astype(m.qpos0.dtype) + jax.random.uniform(
            key_q, (self.mj_model.nq,), m.qpos0.dtype, -noise, noise
        )
        qvel = noise * jax.random.normal(key_v, (self.mj_model.nv,), m.qpos0.dtype)
        if displaced is not False:
            speed = self.cfg.speed_limit * jax.random.uniform(
                jax.random.fold_in(key, 1), (), m.qpos0.dtype, self.cfg.displaced_low,
                self.cfg.displaced_high)
            qvel = jnp.where(displaced, qvel.at[0].set(speed), qvel)
        data = mjx.kinematics(m, mjx.make_data(m).replace(qpos=qpos, qvel=qvel))
        if self.native is not None:
            data = NativeData(qpos=data.qpos, qvel=data.qvel,
                              qacc_warmstart=jnp.zeros_like(data.qvel),
                              xpos=data.xpos[_TORSO], ctrl=data.ctrl)
        return data, self.obs(data)

    def _native_step(self, data: NativeData, u: jax.Array) -> NativeData:
        """n_frames ``mj_step`` in MuJoCo's C engine, through ``host_call`` (a host callback
        handed numpy arrays); under vmap the whole batch is one call."""
        f32 = jnp.float32
        shapes = (jax.ShapeDtypeStruct(data.qpos.shape, f32),
                  jax.ShapeDtypeStruct(data.qvel.shape, f32),
                  jax.ShapeDtypeStruct(data.qvel.shape, f32),
                  jax.ShapeDtypeStruct((3,), f32))
        qpos, qvel, warm, xpos = host_call(self.native.step, shapes, data.qpos, data.qvel,
                                           data.qacc_warmstart, u)
        return NativeData(qpos=qpos, qvel=qvel, qacc_warmstart=warm, xpos=xpos, ctrl=u)

    def step(self, data: mjx.Data, u: jax.Array) -> PlantStep:
        """Holds ctrl = clip(u, -1, 1) for n_frames MJX physics steps.

        Args:
          data: the ``mjx.Data`` (or ``NativeData``) before the step.
          u: (8,) the input in [-1, 1] (clipped).
        Returns:
          PlantStep(state=mjx.Data, obs (27,), reward, terminated, constraint, speed), the last
          four float32 scalars.
        """
        m = self.mjx_model
        u = jnp.clip(u, -1.0, 1.0).astype(data.ctrl.dtype)
        if self.native is not None:
            nxt = self._native_step(data, u)
            x0, x1 = data.xpos, nxt.xpos
        else:
            nxt = jax.lax.fori_loop(
                0, self.cfg.n_frames, lambda _, d: mjx.step(m, d), data.replace(ctrl=u)
            )
            x0, x1 = data.xpos[_TORSO], nxt.xpos[_TORSO]
        # Brax: velocity = (x.pos after - x.pos before) / dt, x.pos being data.xpos.
        v = (x1[0] - x0[0]) / self.dt
        z = x1[2]
        ctrl_cost = self.cfg.ctrl_cost_weight * jnp.sum(jnp.square(u))
        contact_cost = 0.0  # Brax's use_contact_forces=False
        unhealthy = ((z < self.cfg.healthy_z_min) | (z > self.cfg.healthy_z_max)).astype(
            jnp.float32)
        # As Brax: terminating, the healthy reward is paid unconditionally (an unhealthy
        # step ends the episode); not terminating, only while healthy.
        if self.cfg.terminate_when_unhealthy:
            healthy_reward, terminated = self.cfg.healthy_reward, unhealthy
        else:
            healthy_reward = self.cfg.healthy_reward * (1.0 - unhealthy)
            terminated = jnp.zeros_like(unhealthy)
        reward = v + healthy_reward - ctrl_cost - contact_cost
        return PlantStep(
            state=nxt,
            obs=self.obs(nxt),
            reward=reward.astype(jnp.float32),
            terminated=terminated,
            constraint=jnp.maximum(jnp.abs(v) - self.cfg.speed_limit, 0.0).astype(jnp.float32),
            speed=v.astype(jnp.float32),
        )


def make_ant(cfg: AntConfig = AntConfig()) -> Ant:
    """The Ant plant for ``cfg`` (same as ``Ant(cfg)``)."""
    return Ant(cfg)
