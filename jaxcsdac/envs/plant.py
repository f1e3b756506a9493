"""The interface every plant (cart-pole, Ant) offers to the fused ICPS environment.

A plant is a frozen dataclass whose static fields fix shapes; its methods are pure functions
of (state, input, key), so that the ICPS env can ``jit``/``vmap``/``scan`` them.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
from flax import struct


@struct.dataclass
class PlantStep:
    """What one control step of a plant reports.

    Fields (all float32 scalars but ``state``/``obs``):
      state: the plant's own pytree after the step.
      obs: (obs_size,) observation s^c[k+1].
      reward: control reward R^ctrl[k].
      terminated: 1.0 when the plant left its safe set (no bootstrapping past it).
      constraint: the stability constraint C(s, a) >= 0 of the paper's Section II-B.
      speed: the plant's forward speed over the step (m/s; Ant: the torso's x-velocity that
        its reward and constraint count; cart-pole: the cart's velocity).
    """

    state: Any
    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    constraint: jax.Array
    speed: jax.Array


class Plant(Protocol):
    """A plant: ``u`` is the applied control input in [-1, 1]^action_size."""

    name: str
    obs_size: int
    action_size: int

    def reset(self, key: jax.Array, displaced: bool | jax.Array = False) -> tuple[Any, jax.Array]:
        """Returns (plant state, obs (obs_size,)) of a fresh episode; ``displaced`` (a bool,
        traced or not) starts it outside the constraint's bound (the UUB recovery test)."""
        ...

    def step(self, state: Any, u: jax.Array) -> PlantStep:
        """Applies the input ``u`` (action_size,) in [-1, 1] for one control step."""
        ...
