"""A pure host call from inside an XLA program, without ``jax.pure_callback``'s per-call
conversions: the native Ant engine's step, once per control step.

``jax.pure_callback`` hands its function ``jax.Array``s: on every call it ``device_put``s
each operand to the CPU device, and the engine then reads them back as numpy. For the
engine's four small arrays that cost about 0.25 ms a call, as much as 40 physics steps of
the batch (benchmarks/NOTES.md, change 10). ``host_call`` lowers to the same XLA host
callback (``emit_python_callback``, the lowering ``pure_callback`` uses) but hands the
function the numpy arrays XLA gives it. Like ``pure_callback(..., vmap_method=
"broadcast_all")``, a vmapped call is one call with every operand's batch axis in front
(unbatched operands broadcast), so the function must accept any leading dims.

The function must be pure (XLA may drop or repeat it, as ``pure_callback``'s) and return
numpy arrays of exactly the declared shapes and dtypes. ``emit_python_callback`` is JAX's
private API: this module is checked against ``pure_callback`` on the pinned version
(tests/envs/test_host_call.py).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax._src.callback import emit_python_callback
from jax.extend.core import Primitive
from jax.interpreters import batching, mlir

host_call_p = Primitive("host_call")
host_call_p.multiple_results = True


def host_call(fn: Callable[..., Sequence[np.ndarray]],
              results: Sequence[jax.ShapeDtypeStruct], *args: jax.Array) -> list[jax.Array]:
    """``fn(*numpy args)`` on the host, its results as arrays of ``results``' shapes and
    dtypes. ``fn`` must be hashable (a function or a bound method)."""
    spec = tuple((tuple(r.shape), np.dtype(r.dtype)) for r in results)
    return host_call_p.bind(*map(jnp.asarray, args), fn=fn, results=spec)


def _abstract_eval(*avals, fn, results):
    del avals, fn
    return [jax.core.ShapedArray(shape, dtype) for shape, dtype in results]


@functools.partial(jax.jit, static_argnames=("fn", "results"))
def _impl(*args, fn, results):
    """Outside a compiled program (eager): compiled as one (once per fn and shapes), so the
    lowering's check of the results' shapes and dtypes holds here too."""
    return host_call_p.bind(*args, fn=fn, results=results)


def _lowering(ctx, *args, fn, results):
    del results
    outs, _, _ = emit_python_callback(
        ctx, lambda *arrays: tuple(fn(*arrays)), None, list(args), ctx.avals_in,
        ctx.avals_out, has_side_effect=False, returns_token=False)
    return outs


def _batch(args, dims, *, fn, results):
    """vmap: one call over the batch, every operand's batch axis moved (or broadcast) to
    the front; the results gain that axis in front."""
    size = next(a.shape[d] for a, d in zip(args, dims, strict=True) if d is not batching.not_mapped)
    args = [batching.bdim_at_front(a, d, size) for a, d in zip(args, dims, strict=True)]
    spec = tuple(((size, *shape), dtype) for shape, dtype in results)
    return host_call_p.bind(*args, fn=fn, results=spec), [0] * len(results)


host_call_p.def_abstract_eval(_abstract_eval)
host_call_p.def_impl(_impl)
# not cacheable: the lowering registers the host callback with the module being compiled
mlir.register_lowering(host_call_p, _lowering, cacheable=False)
batching.primitive_batchers[host_call_p] = _batch

__all__ = ["host_call"]
