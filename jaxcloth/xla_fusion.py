"""XLA:CPU helpers.

``compute_once(fn)(*args)`` evaluates ``fn`` as its own XLA computation (the branch of a
conditional whose predicate XLA cannot fold), so its outputs are materialised once. Without it,
XLA:CPU fuses stencil producers (sums of shifted slices) into every consumer and recomputes them
there (the README gives what that cost the perception). The wrapper is transparent
to ``vmap`` (a custom batching rule keeps the predicate unbatched, so the conditional stays a
conditional) and to autodiff (derivatives are taken through ``fn`` itself).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["compute_once"]


def _predicate(args):
    """A scalar that is always True but that XLA cannot constant-fold (``x == x or x != x`` of a
    float element; an integer element is bit-cast to float first)."""
    leaves = [x for x in jax.tree.leaves(args) if x.size]
    for leaf in sorted(leaves, key=lambda x: not jnp.issubdtype(x.dtype, jnp.floating)):
        e = leaf.reshape(-1)[0]
        if not jnp.issubdtype(e.dtype, jnp.floating):
            if e.dtype.itemsize != 4:
                continue
            e = lax.bitcast_convert_type(e, jnp.float32)
        return (e == e) | (e != e)
    return None


def _cond_call(fn, args):
    @jax.custom_batching.custom_vmap
    def call(*a):
        pred = _predicate(a)
        if pred is None:
            return fn(*a)
        # Both branches are fn: the result never depends on the predicate.
        return lax.cond(pred, fn, fn, *a)

    @call.def_vmap
    def rule(axis_size, in_batched, *a):
        del axis_size
        in_axes = tuple(jax.tree.map(lambda b: 0 if b else None, ib) for ib in in_batched)
        out = _cond_call(jax.vmap(fn, in_axes=in_axes), a)
        return out, jax.tree.map(lambda _: True, out)

    return call(*args)


def compute_once(fn):
    """Wrap ``fn`` so that XLA materialises its outputs once (a fusion barrier)."""

    @jax.custom_jvp
    @functools.wraps(fn)
    def wrapped(*args):
        return _cond_call(fn, args)

    @wrapped.defjvp
    def _jvp(primals, tangents):
        return jax.jvp(fn, primals, tangents)

    return wrapped
