"""jaxcloth.compile_cache.persistent_jit: exported programs on disk, reused without tracing."""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcloth import compile_cache
from jaxcloth.compile_cache import PersistentJit, persistent_jit

TRACES = []


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Pair:
    a: jnp.ndarray
    b: jnp.ndarray
    scale: float = dataclasses.field(default=2.0, metadata=dict(static=True))


def kernel(x, pair, power, offset=0.5):
    TRACES.append(power)  # runs only while JAX traces
    return Pair(a=pair.scale * x**power + pair.a, b=jnp.sum(pair.b) + offset, scale=pair.scale)


def reference(x, pair, power, offset=0.5):
    return Pair(a=pair.scale * np.asarray(x) ** power + pair.a, b=np.sum(pair.b) + offset, scale=pair.scale)


@pytest.fixture
def export_dir(tmp_path, monkeypatch):
    monkeypatch.setattr(compile_cache, "_export_dir", lambda: tmp_path)
    TRACES.clear()
    return tmp_path


def args():
    x = jnp.linspace(0.0, 1.0, 5)
    return x, Pair(a=jnp.ones(5), b=jnp.arange(3.0), scale=3.0)


def check(out, power=2, offset=0.5):
    want = reference(*args(), power, offset)
    np.testing.assert_allclose(out.a, want.a, rtol=1e-6)
    np.testing.assert_allclose(out.b, want.b, rtol=1e-6)
    assert out.scale == 3.0


def test_exported_once_then_loaded_without_tracing(export_dir):
    f = persistent_jit(kernel, static_argnames=("power",))
    check(f(*args(), power=2))
    check(f(*args(), 2))  # positional static: the same program
    assert TRACES == [2] and len(list(export_dir.glob("kernel-*.export"))) == 1
    g = PersistentJit(kernel, ("power",))  # as in a new process: only the file is shared
    check(g(*args(), power=2))
    assert TRACES == [2]
    check(g(*args(), power=3), power=3)  # a new static value: a new program
    check(g(*args(), power=2, offset=1.5), offset=1.5)  # a new traced value: no retrace
    assert TRACES == [2, 3] and g.cache_size() == 2
    assert len(list(export_dir.glob("kernel-*.export"))) == 2


def test_new_shape_and_dtype_are_new_programs(export_dir):
    f = persistent_jit(kernel, static_argnames=("power",))
    x, pair = args()
    f(x, pair, power=2)
    out = f(jnp.linspace(0.0, 1.0, 7), Pair(a=jnp.ones(7), b=pair.b, scale=3.0), power=2)
    assert out.a.shape == (7,)
    f(x.astype(jnp.float16), pair, power=2)
    assert len(TRACES) == 3


def test_traced_arguments_use_the_plain_jit(export_dir):
    f = persistent_jit(kernel, static_argnames=("power",))
    x, pair = args()
    grad = jax.grad(lambda x: f(x, pair, power=2).a.sum())(x)
    np.testing.assert_allclose(grad, 2 * 3.0 * np.asarray(x), rtol=1e-6)
    batched = jax.vmap(lambda x: f(x, pair, power=2).a)(jnp.stack([x, 2 * x]))
    np.testing.assert_allclose(batched[1], 3.0 * (2 * np.asarray(x)) ** 2 + 1.0, rtol=1e-6)
    with jax.disable_jit():
        check(f(x, pair, power=2))
    assert not list(export_dir.glob("*.export"))


def test_cache_off_is_the_plain_jit(monkeypatch):
    monkeypatch.setattr(compile_cache, "_export_dir", lambda: None)
    f = persistent_jit(kernel, static_argnames=("power",))
    check(f(*args(), power=2))
    assert f.cache_size() == 1


def test_damaged_file_is_replaced(export_dir):
    persistent_jit(kernel, static_argnames=("power",))(*args(), power=2)
    (path,) = export_dir.glob("kernel-*.export")
    path.write_bytes(b"not an exported program")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check(PersistentJit(kernel, ("power",))(*args(), power=2))
    assert any("ignoring exported program" in str(w.message) for w in caught)
    check(PersistentJit(kernel, ("power",))(*args(), power=2))  # the rewritten file loads
    assert TRACES == [2, 2]
