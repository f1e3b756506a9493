"""host_call against jax.pure_callback(vmap_method="broadcast_all"), the call it stands in
for: the same results under jit, vmap (batch axes anywhere, unbatched operands), nested
vmap, scan and a pmap over 2 host devices; the function sees numpy arrays; a wrong result
is refused."""

import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcsdac.envs.host_call import host_call

ROOT = pathlib.Path(__file__).resolve().parents[2]
SEEN = []


def affine(x, w):
    """(..., 3), (..., 3) -> (x * w + 1 (..., 3), the sum over the last axis (...,)),
    float32; records the types it was handed."""
    SEEN.append((type(x), type(w)))
    x, w = np.asarray(x), np.asarray(w)
    return (x * w + np.float32(1)).astype(np.float32), (x * w).sum(-1).astype(np.float32)


def both(fn_call, x, w):
    shapes = (jax.ShapeDtypeStruct(x.shape, jnp.float32),
              jax.ShapeDtypeStruct(x.shape[:-1], jnp.float32))
    return fn_call(shapes, x, w)


def with_host_call(x, w):
    return both(lambda s, *a: host_call(affine, s, *a), x, w)


def with_pure_callback(x, w):
    return both(lambda s, *a: jax.pure_callback(affine, s, *a, vmap_method="broadcast_all"),
                x, w)


def assert_same(a, b):
    for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


@pytest.fixture
def data():
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    return jax.random.normal(k1, (4, 5, 3)), jax.random.normal(k2, (3,))


def test_eager_and_jit_equal_pure_callback(data):
    x, w = data[0][0, 0], data[1]
    assert_same(with_host_call(x, w), affine(np.asarray(x), np.asarray(w)))
    assert_same(jax.jit(with_host_call)(x, w), jax.jit(with_pure_callback)(x, w))


def test_vmap_is_one_call_over_the_batch(data):
    x, w = data
    SEEN.clear()
    got = jax.jit(jax.vmap(with_host_call, in_axes=(0, None)))(x[:, 0], w)
    assert len(SEEN) == 1  # the batch of 4 in one call, w broadcast to it
    assert_same(got, jax.jit(jax.vmap(with_pure_callback, in_axes=(0, None)))(x[:, 0], w))
    # the function is handed numpy arrays, not jax.Arrays (what pure_callback converts to)
    assert all(t is np.ndarray for t in SEEN[0])


def test_nested_vmap_and_batch_axes_not_in_front(data):
    x, w = data
    ws = jnp.stack([w, 2 * w, -w, w + 1, 0 * w])  # (5, 3), batched along axis 0

    def nested(fn, outer_axis):  # over the 5 inside, over the 4 outside
        return jax.jit(jax.vmap(jax.vmap(fn, in_axes=(0, 0)), in_axes=(outer_axis, None)))

    want = nested(with_pure_callback, 0)(x, ws)
    assert_same(nested(with_host_call, 0)(x, ws), want)
    # (5, 4, 3): the outer batch on axis 1, moved to the front by the batching rule
    assert_same(nested(with_host_call, 1)(jnp.swapaxes(x, 0, 1), ws), want)


def test_inside_a_scan(data):
    x, w = data

    def run(fn, x0):
        def body(c, _):
            out, s = jax.vmap(fn, in_axes=(0, None))(c, w)
            return out * 0.5, s
        return jax.lax.scan(body, x0, None, length=6)

    assert_same(jax.jit(lambda a: run(with_host_call, a))(x[:, 0]),
                jax.jit(lambda a: run(with_pure_callback, a))(x[:, 0]))


def test_a_result_of_the_wrong_shape_is_refused(data):
    x, w = data[0][0, 0], data[1]
    wrong = (jax.ShapeDtypeStruct((4,), jnp.float32), jax.ShapeDtypeStruct((), jnp.float32))
    with pytest.raises(Exception, match="shape"):
        jax.block_until_ready(jax.jit(lambda a, b: host_call(affine, wrong, a, b))(x, w))
    with pytest.raises(Exception, match="shape"):  # eager: the same check
        jax.block_until_ready(host_call(affine, wrong, x, w))


PMAP_CHECK = """
import jax, jax.numpy as jnp, numpy as np
from tests.envs.test_host_call import with_host_call
assert jax.device_count() == 2
x = jax.random.normal(jax.random.PRNGKey(0), (2, 4, 3))
w = jnp.arange(3.0)
per_device = jax.pmap(jax.vmap(with_host_call, in_axes=(0, None)), in_axes=(0, None))(x, w)
one = jax.jit(jax.vmap(with_host_call, in_axes=(0, None)))(x.reshape(8, 3), w)
for a, b in zip(per_device, one):
    np.testing.assert_array_equal(np.asarray(a).reshape(np.asarray(b).shape), np.asarray(b))
print("ok")
"""


def test_under_pmap_on_two_host_devices_each_device_calls_for_its_own_batch():
    """The grid's form on 2 host devices (a pmap of vmapped envs): each device's call
    returns that device's results, equal to the same rows on one device."""
    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "")
                                       + " --xla_force_host_platform_device_count=2").strip()}
    out = subprocess.run([sys.executable, "-c", PMAP_CHECK], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("ok")
