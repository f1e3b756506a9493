"""What several test modules share: the tiny training config (one trainer program,
compiled once per session: tests/conftest.py keeps XLA's cache; 4 iterations of 16 envs x
16 steps), a kill in the middle of a run, and a subprocess's environment without an XLA flag."""

import os

TINY = dict(env="cartpole", num_envs=16, unroll_length=16, total_env_steps=16 * 16 * 4,
            update_epochs=2, num_minibatches=2, hidden=[16, 16], log_every=2,
            eval_episodes=3, progress=False)


class Killed(Exception):
    """Raised by ``kill_after``'s progress function, as a kill would stop a run."""


def kill_after(chunks: int):
    """A ``progress_fn`` that stops the run after ``chunks`` chunks (each is logged and
    checkpointed before progress is reported)."""
    calls = []

    def progress(_):
        calls.append(1)
        if len(calls) >= chunks:
            raise Killed

    return progress


def environ_without_xla_flag(name: str) -> dict:
    """This session's environment with every ``XLA_FLAGS`` entry containing ``name`` removed
    (for a subprocess that sets that flag itself, or must run without it)."""
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if name not in f)
    return {**os.environ, "XLA_FLAGS": flags}
