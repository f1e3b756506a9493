"""Running observation normalization (mean/variance by the parallel Welford update)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RunningStats:
    """mean, var: (d,); count: float32 scalar."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, size: int) -> RunningStats:
        return cls(jnp.zeros((size,)), jnp.ones((size,)), jnp.float32(1e-4))

    def update(self, x: jax.Array) -> RunningStats:
        """Folds in a batch ``x`` of shape (..., d)."""
        x = x.reshape(-1, x.shape[-1])
        n = jnp.float32(x.shape[0])
        b_mean, b_var = x.mean(0), x.var(0)
        total = self.count + n
        delta = b_mean - self.mean
        mean = self.mean + delta * n / total
        m2 = self.var * self.count + b_var * n + delta**2 * self.count * n / total
        return RunningStats(mean, m2 / total, total)

    def normalize(self, x: jax.Array, enabled: bool = True) -> jax.Array:
        if not enabled:
            return x
        return jnp.clip((x - self.mean) / jnp.sqrt(self.var + 1e-8), -10.0, 10.0)
