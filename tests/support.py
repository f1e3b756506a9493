"""What several test modules share: the tiny training config (one trainer program,
compiled once per session: tests/conftest.py keeps XLA's cache; 4 iterations of 16 envs x
16 steps), the test tiers' XLA flags, a kill in the middle of a run, and a subprocess's
environment without an XLA flag."""

import os

# XLA flags of both test tiers, for compile time (tests/conftest.py); the CLI tests that time
# thousands of iterations run without them (tests/train/test_run.py's cli_env).
TEST_TIER_FLAGS = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
TEST_TIER_FLAG_NAMES = tuple(flag.split("=")[0] for flag in TEST_TIER_FLAGS)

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


def environ_without_xla_flag(*names: str) -> dict:
    """This session's environment with every ``XLA_FLAGS`` entry containing one of ``names``
    removed (for a subprocess that sets that flag itself, or must run without it)."""
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                     if not any(name in f for name in names))
    return {**os.environ, "XLA_FLAGS": flags}
