"""The one host loop, shared by single runs and grid batches: compiled chunks of iterations,
each followed by its record (metrics log, divergence guard) and a checkpoint.

A chunk is one scan of the same iteration, so chunking never changes the numbers
(tests/train/test_host_loop.py); it exists only to report, checkpoint and stop.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from typing import Any

import jax
import numpy as np

from jaxcsdac.config import RunError
from jaxcsdac.train.checkpoint import Checkpoints

# Quantities whose non-finite value stops a run.
GUARDED = ("loss_pi_h0", "loss_pi_l0", "loss_v0", "loss_gamma_c", "loss_pi_h1",
           "loss_pi_l1", "loss_v1", "delta", "lambda", "return", "power_w")


class TrainingDiverged(RunError):
    """A loss, multiplier or return became NaN or infinite."""


def divergence(rows: list[dict]) -> str | None:
    """The first non-finite guarded quantity (or physics state) in metrics rows, as one
    line; None if every row is finite."""
    for row in rows:
        if row.get("state_finite", 1.0) != 1.0:
            return (f"training diverged: the physics state is not finite at iteration "
                    f"{row['iteration']}; the last good checkpoint is kept")
        for k in GUARDED:
            v = row.get(k, 0.0)
            if v is None or (isinstance(v, float) and not math.isfinite(v)):
                return (f"training diverged: {k} is not finite at iteration "
                        f"{row['iteration']}; the last good checkpoint is kept")
    return None


def check_finite(rows: list[dict]) -> None:
    """Raises ``TrainingDiverged`` at the first non-finite row."""
    msg = divergence(rows)
    if msg is not None:
        raise TrainingDiverged(msg)


def fixed_chunks(program: Callable[[Any, Any], tuple[Any, Any]], length: int,
                 active: Callable[[int], Any] = np.int32,
                 to_host: Callable[[Any], Any] = lambda m: jax.tree.map(np.asarray, m),
                 axis: int = 0) -> Callable[[int], Callable]:
    """``run(n)`` for ``run_chunks`` from one compiled chunk: ``program(state, active(n))``
    runs ``length`` iterations of which the first n count (``Trainer.run``'s ``active``),
    so a shorter last chunk reuses the program. Its metrics come back through ``to_host``
    with the first n entries kept along ``axis`` (the iteration axis)."""
    def run(n: int):
        if not 0 < n <= length:
            raise ValueError(f"a chunk of {n} iterations in a program of {length}")

        def chunk(ts):
            ts, metrics = program(ts, active(n))
            keep = (slice(None),) * axis + (slice(0, n),)
            return ts, jax.tree.map(lambda x: x[keep], to_host(metrics))
        return chunk
    return run


def run_chunks(run: Callable[[int], Callable], ts: Any, done: int, total: int,
               chunk: int) -> Iterator[tuple[Any, Any, int, float]]:
    """Advances ``ts`` from iteration ``done`` to ``total`` in chunks of at most ``chunk``
    iterations; ``run(n)`` is the compiled chunk of n iterations (state -> (state, metrics)).
    Yields (state, metrics, n, seconds) after each chunk, its metrics ready.
    ``fixed_chunks`` makes every chunk, the last included, one compiled program."""
    while done < total:
        n = min(chunk, total - done)
        t0 = time.perf_counter()
        ts, metrics = run(n)(ts)
        jax.block_until_ready(metrics)
        done += n
        yield ts, metrics, n, time.perf_counter() - t0


def host_loop(run: Callable[[int], Callable], ts: Any, done: int, total: int, chunk: int,
              checkpoints: Checkpoints, checkpoint_every: int,
              record: Callable[[Any, int, float], Any]) -> Iterator[tuple[Any, Any, int]]:
    """``run_chunks`` with the bookkeeping every run does after a chunk, in this order:
    ``record(metrics, n, seconds)`` (writes the log, may raise ``TrainingDiverged``), then a
    checkpoint every ``checkpoint_every`` chunks and after the last. Yields (state, what
    ``record`` returned, n) after that, so that a caller's progress report, or a kill, comes
    after the chunk is safe on disk."""
    chunks = 0
    for state, metrics, n, dt in run_chunks(run, ts, done, total, chunk):
        recorded = record(metrics, n, dt)
        done += n
        chunks += 1
        if chunks % checkpoint_every == 0 or done == total:
            checkpoints.save(done, state, {"iteration": done})
        yield state, recorded, n
