"""One benchmark process: every measurement at one host device count.

``python -m benchmarks.worker OUT.json devices=N envs=[...] batches=[...] quick=BOOL ...``
is started by ``benchmarks/run.py`` once per device count (``XLA_FLAGS`` has to hold
``--xla_force_host_platform_device_count`` before JAX initializes, hence one process each).

Units: ``env_steps_per_s`` counts control steps of one env (Ant: ``n_frames`` = 5 physics
steps each); ``physics_steps_per_s`` counts MuJoCo steps of one env (Ant only). Each timed
program is compiled once (``lower().compile()``, the time recorded), called twice to warm
up, then the programs compared in a ratio are called in interleaved rounds (A, B, C, A, B,
C, ...) and each one's median call time is kept, so that load from other processes on the
machine hits the compared variants alike. CSDAC's training iteration is also timed between
Brax's PPO epochs (``brax_ppo``'s ``paired`` programs, ``paired_ratios``): the ratio to
Brax is then a paired one, each window against the two Brax epochs around it, instead of
two figures taken minutes apart.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import statistics
import sys
import time
import warnings
from typing import Any

import numpy as np

CONTROL_UNROLL = 32  # the Ant/cart-pole training defaults (jaxcsdac/train/conf/*.yaml)


def _strip(tree):
    import jax
    import jax.numpy as jnp

    return jax.tree.map(lambda x: jnp.asarray(x, x.dtype), tree)


def _memory(compiled) -> dict:
    try:
        m = compiled.memory_analysis()
        return {"temp_mb": m.temp_size_in_bytes / 2**20,
                "argument_mb": m.argument_size_in_bytes / 2**20,
                "output_mb": m.output_size_in_bytes / 2**20}
    except Exception:  # noqa: BLE001 - not every backend reports it
        return {}


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class Program:
    """A jitted function compiled once; ``call()`` runs it on fixed arguments."""

    def __init__(self, name: str, fn, args: tuple, steps: int, physics_per_step: int = 0,
                 pmap: bool = False):
        import jax

        self.name, self.steps, self.physics_per_step = name, steps, physics_per_step
        args = _strip(args)
        t0 = time.perf_counter()
        if pmap:
            self.compiled = jax.pmap(fn)
            jax.block_until_ready(self.compiled(*args))  # pmap: compile on first call
            self.memory = {}
        else:
            self.compiled = jax.jit(fn).lower(*args).compile()
            self.memory = _memory(self.compiled)
        self.compile_s = time.perf_counter() - t0
        self.args = args
        for _ in range(2):  # warm-up
            jax.block_until_ready(self.compiled(*self.args))
        self.times: list[float] = []

    def call(self) -> None:
        import jax

        t0 = time.perf_counter()
        jax.block_until_ready(self.compiled(*self.args))
        self.times.append(time.perf_counter() - t0)

    def window(self, seconds: float) -> float:
        """Calls the program for about ``seconds`` (at least once); its env steps/s over them.
        Not added to ``times``: a window is timed against a reference, not interleaved."""
        import jax

        calls, t0 = 0, time.perf_counter()
        while calls == 0 or time.perf_counter() - t0 < seconds:
            jax.block_until_ready(self.compiled(*self.args))
            calls += 1
        return calls * self.steps / (time.perf_counter() - t0)

    def result(self) -> dict:
        med = statistics.median(self.times)
        out = {"steps_per_call": self.steps, "calls": len(self.times),
               "median_call_s": med, "env_steps_per_s": self.steps / med,
               "compile_s": self.compile_s, **self.memory}
        if self.physics_per_step:
            out["physics_steps_per_s"] = self.steps * self.physics_per_step / med
        return out


def interleave(programs: list[Program], rounds: int, min_s: float) -> None:
    """Calls each program once per round, at least ``rounds`` rounds and ``min_s`` s."""
    t0 = time.perf_counter()
    r = 0
    while r < rounds or time.perf_counter() - t0 < min_s:
        for p in programs:
            p.call()
        r += 1
        if r >= 4 * rounds:
            break


def _shard(tree, devices: int):
    """(B, ...) -> (devices, B / devices, ...)."""
    import jax

    return jax.tree.map(  # no -1: mjx.Data holds empty (B, 0) leaves
        lambda x: x.reshape((devices, x.shape[0] // devices) + x.shape[1:]), tree)


def _keys(seed: int, devices: int):
    """One PRNG key, or one per device (stacked) when the program is pmapped."""
    import jax

    key = jax.random.PRNGKey(seed)
    return jax.random.split(key, devices) if devices > 1 else key


# --- the jaxcsdac programs ---

def env_program(env_name: str, batch: int, devices: int, steps: int, env_kw: dict,
                label: str) -> Program:
    """The bare fused env: a scan of ``steps`` vmapped ``env.step`` on fixed actions."""
    import jax

    from jaxcsdac.envs import make_env
    from jaxcsdac.train.run import resolve_config

    env = make_env(env_name, **env_kw)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    weights = resolve_config({"env": env_name}).weights  # the trainer's, as in training
    states = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, weights)
    actions = jax.jit(jax.vmap(env.random_action))(jax.random.split(jax.random.PRNGKey(1), batch))

    def run(s, a):
        def body(s, _):
            s = jax.vmap(env.step)(s, a)
            return s, None
        s, _ = jax.lax.scan(body, s, None, length=steps)
        return s  # the whole state, as training keeps it (else XLA drops unread fields)

    if devices > 1:
        states, actions = _shard(states, devices), _shard(actions, devices)
    nf = getattr(env.plant.cfg, "n_frames", 0)
    return Program(label, run, (states, actions), batch * steps, nf, pmap=devices > 1)


def config_for(env_name: str, batch: int, devices: int, env_kw: dict):
    """The env's trainer config at ``batch`` envs over ``devices``, with ``env_kw`` on top
    (validated: a bad key or value raises ConfigError before anything compiles)."""
    from jaxcsdac.train.run import resolve_config

    per_device = batch // devices
    flat = {"env": env_name, "num_envs": per_device, "unroll_length": CONTROL_UNROLL,
            "total_env_steps": per_device * CONTROL_UNROLL * 100, "progress": False, **env_kw}
    return resolve_config(flat)


def trainer_for(env_name: str, batch: int, devices: int, env_kw: dict):
    from jaxcsdac.train import make_train

    return make_train(config_for(env_name, batch, devices, env_kw))


def rollout_program(trainer, batch: int, devices: int, label: str) -> Program:
    """The rollout with the four policies (``Trainer._rollout``: act, step, per-step records)."""
    import jax

    init = jax.vmap(trainer.init) if devices > 1 else trainer.init
    ts = jax.jit(init)(_keys(0, devices))
    rkeys = _keys(1, devices)

    def run(ts, k):
        return trainer._rollout(ts, k)  # (final carry, per-step records)

    nf = getattr(trainer.env.plant.cfg, "n_frames", 0)
    return Program(label, run, (ts, rkeys), batch * trainer.cfg.unroll_length, nf,
                   pmap=devices > 1)


def train_program(trainer, batch: int, devices: int, label: str, iterations: int = 1) -> Program:
    """The full training iteration (``Trainer.run``: rollout, GAE, PPO epochs, Lyapunov, lambda)."""
    import jax

    init = jax.vmap(trainer.init) if devices > 1 else trainer.init
    ts = jax.jit(init)(_keys(0, devices))

    def run(ts):
        return trainer.run(ts, iterations)

    nf = getattr(trainer.env.plant.cfg, "n_frames", 0)
    return Program(label, run, (ts,), iterations * batch * trainer.cfg.unroll_length, nf,
                   pmap=devices > 1)


# --- the references ---

def mjx_program(batch: int, devices: int, steps: int, label: str) -> Program:
    """Raw vmapped ``mjx.step`` on the same model and solver options (Brax's)."""
    import jax
    from mujoco import mjx

    from jaxcsdac.envs.ant import Ant

    ant = Ant()
    m = ant.mjx_model

    def reset(key):
        d, _ = ant.reset(key)
        return mjx.forward(m, d)

    data = jax.jit(jax.vmap(reset))(jax.random.split(jax.random.PRNGKey(0), batch))
    ctrl = jax.random.uniform(jax.random.PRNGKey(1), (batch, ant.action_size), minval=-1,
                              maxval=1)
    data = data.replace(ctrl=ctrl)

    def run(d):
        def body(d, _):
            return jax.vmap(lambda x: mjx.step(m, x))(d), None
        d, _ = jax.lax.scan(body, d, None, length=steps)
        return d

    if devices > 1:
        data = _shard(data, devices)
    return Program(label, run, (data,), batch * steps, 1, pmap=devices > 1)


def native_mj_step(batch: int, steps: int, min_s: float) -> dict:
    """Native ``mj_step`` in a Python loop on one core: ``batch`` envs x ``steps`` steps."""
    import mujoco

    from jaxcsdac.envs.ant import ant_init_qpos, load_ant_model

    model = load_ant_model()
    d = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    q0 = ant_init_qpos(model) + rng.uniform(-0.1, 0.1, (batch, model.nq))
    ctrl = rng.uniform(-1, 1, (batch, model.nu))
    times = []
    t_start = time.perf_counter()
    while not times or time.perf_counter() - t_start < min_s:
        t0 = time.perf_counter()
        for i in range(batch):
            d.qpos[:], d.qvel[:], d.ctrl[:] = q0[i], 0.0, ctrl[i]
            d.qacc_warmstart[:] = 0.0
            mujoco.mj_step(model, d, steps)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {"physics_steps_per_s": batch * steps / med, "calls": len(times),
            "steps_per_call": batch * steps, "median_call_s": med}


def native_rollout(batch: int, steps: int, threads: int, min_s: float) -> dict | None:
    """``mujoco.rollout`` of ``batch`` open-loop trajectories of ``steps`` steps."""
    import mujoco

    try:
        from mujoco import rollout
    except ImportError:
        return None
    from jaxcsdac.envs.ant import ant_init_qpos, load_ant_model

    model = load_ant_model()
    nstate = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    rng = np.random.default_rng(0)
    state = np.zeros((batch, nstate))
    qpos = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME)  # mjtState order: time, qpos
    state[:, qpos:qpos + model.nq] = (ant_init_qpos(model)
                                      + rng.uniform(-0.1, 0.1, (batch, model.nq)))
    ctrl = rng.uniform(-1, 1, (batch, steps, model.nu))
    datas = [mujoco.MjData(model) for _ in range(threads)]
    out = np.empty((batch, steps, nstate))
    with rollout.Rollout(nthread=threads) as r:
        r.rollout(model, datas, state, ctrl, state=out)  # warm-up
        times = []
        t_start = time.perf_counter()
        while not times or time.perf_counter() - t_start < min_s:
            t0 = time.perf_counter()
            r.rollout(model, datas, state, ctrl, state=out)
            times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {"physics_steps_per_s": batch * steps / med, "threads": threads,
            "calls": len(times), "steps_per_call": batch * steps, "median_call_s": med}


BRAX_WARMUP_EPOCHS = 2  # Brax's first epoch compiles, its second re-traces (pmap)


def check_brax_epochs(epochs) -> int:
    """``brax_epochs`` as given, or a ValueError naming it: at least one measured epoch."""
    if isinstance(epochs, bool) or not isinstance(epochs, int) or epochs <= BRAX_WARMUP_EPOCHS:
        raise ValueError(f"brax_epochs must be an integer >= {BRAX_WARMUP_EPOCHS + 1} "
                         f"(compile, re-trace, then the measured epochs); got {epochs!r}")
    return epochs


def paired_ratios(reference_sps: list[float], window_sps: list[float]) -> list[float]:
    """Window i ran after reference epoch i and before epoch i + 1: its rate over the mean
    of those two epochs' rates (so a drift of the machine during the pair cancels to first
    order). reference_sps: (W + 1,), window_sps: (W,) -> (W,)."""
    if len(reference_sps) != len(window_sps) + 1:
        raise ValueError(f"{len(window_sps)} windows need {len(window_sps) + 1} reference "
                         f"epochs around them, got {len(reference_sps)}")
    return [w / (0.5 * (a + b)) for w, a, b in
            zip(window_sps, reference_sps[:-1], reference_sps[1:], strict=True)]


def brax_ppo(batch: int, epochs_steps: int, epochs: int,
             paired: dict[str, Program] | None = None) -> dict:
    """Brax's own PPO trainer on Brax's MJX Ant, same batch and unroll length as CSDAC.

    One training step collects one unroll of ``CONTROL_UNROLL`` steps from ``batch`` envs
    (batch_size * num_minibatches = num_envs) and makes 4 epochs x 4 minibatches, as CSDAC's
    iteration does. ``epochs`` epochs of ``epochs_steps`` training steps each: the first
    includes the compile and the second a re-trace (Brax's pmapped epoch is traced again on
    its second call), so the median of the later epochs' ``training/sps`` (Brax's own
    measure) is reported: one short epoch alone is one sample of a machine whose rates move.

    ``paired`` ({label: CSDAC program}): after each measured epoch but the last, each program
    runs for one window as long as that epoch (``Program.window``), outside Brax's timed
    epochs; ``paired_ratios`` sets each window against the epochs before and after it.
    """
    import jax
    from brax import envs
    from brax.training.agents.ppo import train as ppo

    check_brax_epochs(epochs)
    env = envs.get_environment("ant", backend="mjx")
    minibatches = 4
    per_step = batch * CONTROL_UNROLL
    sps: list[float] = []
    walltimes: list[float] = []
    windows: dict[str, list[float]] = {label: [] for label in paired or {}}

    def progress(_, metrics):
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))
            walltimes.append(float(metrics["training/walltime"]))
            e = len(sps) - 1
            if paired and BRAX_WARMUP_EPOCHS <= e < epochs - 1:  # e >= 1: a previous epoch
                for label, prog in paired.items():
                    windows[label].append(prog.window(walltimes[-1] - walltimes[-2]))

    t0 = time.perf_counter()
    ppo.train(environment=env, num_timesteps=epochs * epochs_steps * per_step,
              num_evals=epochs + 1, run_evals=False, num_envs=batch, episode_length=300,
              unroll_length=CONTROL_UNROLL, batch_size=batch // minibatches,
              num_minibatches=minibatches, num_updates_per_batch=4,
              normalize_observations=True, seed=0, progress_fn=progress)
    total = time.perf_counter() - t0
    per_epoch = [b - a for a, b in zip([0.0, *walltimes[:-1]], walltimes, strict=True)]
    measured, measured_s = sps[BRAX_WARMUP_EPOCHS:], per_epoch[BRAX_WARMUP_EPOCHS:]
    pairs = {}
    for label, w in windows.items():
        if w:
            around = measured[:len(w) + 1]  # the epochs the windows sat between
            ratios = paired_ratios(around, w)
            pairs[label] = {"window_sps": w, "ratios": ratios,
                            "median_ratio": statistics.median(ratios),
                            "median_window_sps": statistics.median(w),
                            "median_reference_sps": statistics.median(around)}
    return {"env_steps_per_s": statistics.median(measured), "paired": pairs,
            "training_steps_per_epoch": epochs_steps, "measured_epochs": len(measured),
            "epoch_s": statistics.median(measured_s), "epochs_s": per_epoch, "epochs_sps": sps,
            "compile_s_estimate": per_epoch[0] - statistics.median(measured_s),
            "total_s": total, "devices": jax.device_count(),
            "networks": "Brax defaults (policy 4x32, value 5x256)"}


# --- the whole worker ---

def env_steps_for(env_name: str, batch: int, quick: bool) -> int:
    """Scan length of a bare-env call: about 4k (Ant) / 64k (cart-pole) env steps."""
    target = (512 if quick else 4096) if env_name == "ant" else (8192 if quick else 65536)
    return max(2, target // batch)


def run_worker(opts: dict) -> dict:
    import jax

    devices = jax.device_count()
    quick = bool(opts.get("quick", False))
    rounds = int(opts.get("rounds", 1 if quick else 5))
    min_s = float(opts.get("min_s", 0.0 if quick else 3.0))
    envs = list(opts["envs"])
    batches = [int(b) for b in opts["batches"]]
    physics = list(opts.get("physics", ["mjx", "native"]))
    brax_batches = [int(b) for b in opts.get("brax_batches", batches)]
    # Ant's rollout/train programs compile in minutes: only at these batches
    ant_train_batches = [int(b) for b in opts.get("ant_train_batches", batches)]
    brax_on = "ant" in envs and bool(opts.get("brax", True))
    results: dict[str, Any] = {"devices": devices, "rows": [], "references": []}
    paired: dict[int, dict[str, Program]] = {}  # batch -> {physics: train program}
    log = lambda msg: print(f"[devices={devices}] {msg}", file=sys.stderr, flush=True)  # noqa: E731

    for env_name in envs:
        for batch in batches:
            if batch % devices:
                continue
            variants = [("mjx", {})]
            if env_name == "ant" and "native" in physics:
                variants.append(("native", {"physics": "native"}))
            if env_name == "ant" and "mjx" not in physics:
                variants = variants[1:]
            for phys, env_kw in variants:
                log(f"{env_name} batch {batch} physics {phys}: compiling")
                t = env_steps_for(env_name, batch, quick)
                progs = [env_program(env_name, batch, devices, t, env_kw, "env")]
                trainer = None
                if env_name != "ant" or batch in ant_train_batches:
                    trainer = trainer_for(env_name, batch, devices, env_kw)
                    progs.append(rollout_program(trainer, batch, devices, "rollout"))
                    progs.append(train_program(trainer, batch, devices, "train"))
                raw = None
                if env_name == "ant" and phys == "mjx":
                    raw = mjx_program(batch, devices, t * progs[0].physics_per_step, "raw_mjx")
                    progs.append(raw)
                log(f"{env_name} batch {batch} physics {phys}: timing")
                interleave(progs, rounds, min_s)
                for p in progs:
                    if p is raw:
                        results["references"].append(
                            {"kind": "raw_mjx_step", "env": "ant", "batch": batch,
                             "devices": devices, **p.result()})
                        continue
                    results["rows"].append(
                        {"env": env_name, "physics": phys if env_name == "ant" else "jax",
                         "level": p.name, "batch": batch, "devices": devices, **p.result()})
                results["peak_rss_mb"] = _rss_mb()
                log(", ".join(f"{p.name} {p.result()['env_steps_per_s']:.0f}/s" for p in progs))
                if env_name == "ant" and brax_on and batch in brax_batches and trainer:
                    paired.setdefault(batch, {})[phys] = next(  # timed beside Brax's
                        p for p in progs if p.name == "train")
                del progs, trainer, raw

    if brax_on:
        for batch in brax_batches:
            if batch % devices:
                continue
            log(f"brax ppo batch {batch}")
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    r = brax_ppo(batch, 1 if quick else int(opts.get("brax_steps", 3)),
                                 4 if quick else int(opts.get("brax_epochs", 12)),
                                 paired.pop(batch, None))
                results["references"].append({"kind": "brax_ppo", "env": "ant", "batch": batch,
                                              **r})
            except Exception as e:  # noqa: BLE001 - a missing/broken Brax must not sink the run
                results["references"].append({"kind": "brax_ppo", "env": "ant", "batch": batch,
                                              "devices": devices, "error": repr(e)})
            log(f"brax ppo batch {batch}: {results['references'][-1].get('env_steps_per_s')}")

    if "ant" in envs and devices == 1 and opts.get("native_refs", True):
        n_steps = 20 if quick else 100
        for batch in batches:
            results["references"].append(
                {"kind": "native_mj_step", "env": "ant", "batch": batch, "devices": 1,
                 "threads": 1, **native_mj_step(batch, n_steps, 0.0 if quick else 1.0)})
            r = native_rollout(batch, n_steps, int(opts.get("threads", os.cpu_count() or 1)),
                               0.0 if quick else 1.0)
            if r is not None:
                results["references"].append({"kind": "mujoco_rollout", "env": "ant",
                                              "batch": batch, "devices": 1, **r})
    results["peak_rss_mb"] = _rss_mb()
    results["platform"] = {"python": platform.python_version(), "machine": platform.machine(),
                           "backend": jax.default_backend(), "cpu_count": os.cpu_count()}
    return results


def main(argv: list[str]) -> int:
    from jaxcsdac.cli import parse_overrides

    out_path, opts = argv[0], parse_overrides(argv[1:])
    devices = int(opts.pop("devices", 1))
    flags = os.environ.get("XLA_FLAGS", "")
    if devices > 1 and "device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={devices}"
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    if jax.device_count() != devices:
        raise SystemExit(f"error: asked for {devices} devices, JAX sees {jax.device_count()}")
    res = run_worker(opts)
    with open(out_path, "w") as f:
        json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
