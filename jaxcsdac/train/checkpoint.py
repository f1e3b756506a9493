"""Orbax checkpoints of the whole TrainState (params, optimizer, lambda, normalizers, env
states, keys), so that a resumed run continues bit for bit.

Orbax writes each step into a temporary folder and renames it when complete, so a kill
during a write never leaves a half-written step among ``all_steps`` (a leftover
``N.orbax-checkpoint-tmp-*`` folder is ignored). A step that fails to restore (truncated or
corrupted files, say from a disk that lost unsynced data) is reported and the previous one is
tried; when the resumed run reaches that step again, the unreadable folder is kept aside as
``N.unreadable`` and the step is written anew (tests/train/test_checkpoint.py).
Nothing here unpickles: arrays go through tensorstore, metadata through JSON.

A grid's stacked state over several processes is saved by all of them, each writing its own
devices' shards (orbax meets the others at a barrier), and restored onto the live state's
sharding, so any process count, or one process, can read it back.
"""

from __future__ import annotations

import os
import sys
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

from jaxcsdac.config import RunError


class CheckpointError(RunError):
    """No checkpoint in a run folder could be restored."""


def _flat(tree: Any) -> dict[str, Any]:
    """{path: leaf} of the non-empty leaves (orbax refuses zero-size arrays, which MJX's
    ``Data`` has, e.g. ``act`` for a model without actuator activations)."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(p): x for p, x in leaves if x.size > 0}


def _unflat(flat: dict[str, Any], like: Any) -> Any:
    paths, treedef = jax.tree_util.tree_flatten_with_path(like)
    leaves = [flat[jax.tree_util.keystr(p)] if x.size > 0
              else x if isinstance(x, jax.Array) else jnp.zeros(x.shape, x.dtype)
              for p, x in paths]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _restore_target(x: Any) -> jax.ShapeDtypeStruct:
    """Where a leaf is restored: the sharding of ``x`` (a live array, e.g. the grid's
    stacked state over several processes), or this process's first device for an abstract
    leaf without one (orbax would take the saved topology, which another process count
    does not have)."""
    s = ocp.utils.to_shape_dtype_struct(x)
    if getattr(s, "sharding", None) is None:
        s = jax.ShapeDtypeStruct(s.shape, s.dtype,
                                 sharding=jax.sharding.SingleDeviceSharding(
                                     jax.local_devices()[0]))
    return s


class Checkpoints:
    def __init__(self, directory: str, keep: int = 3):
        self.directory = os.path.abspath(directory)
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                                 enable_async_checkpointing=False),
        )

    def steps(self) -> list[int]:
        self.manager.reload()
        return sorted(self.manager.all_steps())

    def save(self, step: int, state: Any, meta: dict) -> None:
        if step in self.steps():
            # Only an unreadable step that a resume fell back past can be in the way (orbax
            # refuses to overwrite it, even with force): keep it aside, then write anew.
            aside = self._set_aside(step)
            print(f"warning: checkpoint step {step} in {self.directory} is replaced; the old "
                  f"one is kept as {os.path.basename(aside)}", file=sys.stderr)
        self.manager.save(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardSave(_flat(state)),
                                    meta=ocp.args.JsonSave(meta)),
            force=True,
        )
        self.manager.wait_until_finished()

    def _set_aside(self, step: int) -> str:
        base = os.path.join(self.directory, f"{step}.unreadable")
        aside, n = base, 1
        while os.path.exists(aside):
            aside, n = f"{base}.{n}", n + 1
        os.rename(os.path.join(self.directory, str(step)), aside)
        self.manager.reload()
        return aside

    def restore_latest(self, abstract_state: Any) -> tuple[int, Any, dict]:
        """Restores the newest step that loads; falls back past corrupt ones."""
        steps = self.steps()
        if not steps:
            raise CheckpointError(f"resume: no checkpoint in {self.directory}")
        target = _flat(jax.tree.map(_restore_target, abstract_state))
        for step in reversed(steps):
            try:
                out = self.manager.restore(
                    step,
                    args=ocp.args.Composite(state=ocp.args.StandardRestore(target),
                                            meta=ocp.args.JsonRestore()),
                )
                return step, _unflat(out["state"], abstract_state), dict(out["meta"])
            except Exception as e:  # noqa: BLE001 - any failure means this step is unusable
                first = str(e).strip().splitlines()[0][:200] if str(e).strip() else repr(e)
                print(f"warning: checkpoint step {step} in {self.directory} is unreadable "
                      f"({type(e).__name__}: {first}); trying an older one", file=sys.stderr)
        raise CheckpointError(f"resume: every checkpoint in {self.directory} is unreadable")

    def close(self) -> None:
        self.manager.close()
