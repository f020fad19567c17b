"""Matching costs of the stereo matcher: census (Hamming distance of census transforms,
aggregated over a box) and ZNCC (``weight · (1 − ZNCC)`` over a window), and the cost volume of
a level's candidates.

A cost model is a pytree (:class:`CensusCost`, :class:`ZNCCCost`) built once per pyramid level
by :func:`cost_model`; ``candidates(bx, by, n)`` gives the unaggregated costs ``(n, H, W)`` of the
disparities ``bx + k`` (a Python int: shifts of the image; an ``(H, W)`` array: one gather of
``n`` neighbouring pixels per pixel), ``aggregate`` their box mean. Images are ``(H, W)`` float32
in image units; disparities in pixels of the level.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxcloth.geometry.filters import box_sum

if TYPE_CHECKING:
    from jaxcloth.stereo.match_params import MatchParams

__all__ = [
    "census_transform",
    "gather_shifted",
    "gather_run",
    "CensusCost",
    "ZNCCCost",
    "cost_volume",
    "cost_model",
]


def census_transform(img, window):
    """Census transform: ``(n_words, H, W)`` uint32, bit set where a neighbour is darker than
    the centre (edge-replicated), ``window² − 1`` bits in 32-bit words."""
    H, W = img.shape
    r = window // 2
    xp = jnp.pad(img, r, mode="edge")
    words, code, bit = [], jnp.zeros((H, W), jnp.uint32), 0
    for i in range(window):
        for j in range(window):
            if i == r and j == r:
                continue
            code = code | ((xp[i : i + H, j : j + W] < img).astype(jnp.uint32) << bit)
            bit += 1
            if bit == 32:
                words.append(code)
                code, bit = jnp.zeros((H, W), jnp.uint32), 0
    if bit:
        words.append(code)
    return jnp.stack(words)


def gather_shifted(image, bx, by):
    """``image[..., y − by, x − bx]`` (clipped) and whether it lies inside ``(H, W)``; ``bx``, ``by``
    ``(H, W)`` int arrays, or Python ints (a shift: no gather)."""
    H, W = image.shape[-2:]
    if isinstance(bx, int) and isinstance(by, int):
        # edge-padded by the shift either side: pixel (y, x) of the cut holds image[y − by, x − bx]
        pad = jnp.pad(image, [(0, 0)] * (image.ndim - 2) + [(abs(by),) * 2, (abs(bx),) * 2], mode="edge")
        oy, ox = abs(by) - by, abs(bx) - bx
        cx, cy = np.arange(W)[None, :] - bx, np.arange(H)[:, None] - by
        inb = jnp.asarray((cx >= 0) & (cx < W) & (cy >= 0) & (cy < H))
        return pad[..., oy : oy + H, ox : ox + W], inb
    cx, cy = jnp.arange(W)[None, :] - bx, jnp.arange(H)[:, None] - by
    inb = (cx >= 0) & (cx < W) & (cy >= 0) & (cy < H)
    idx = (jnp.clip(cy, 0, H - 1) * W + jnp.clip(cx, 0, W - 1)).reshape(-1)
    flat = image.reshape(*image.shape[:-2], H * W)
    return flat[..., idx].reshape(image.shape), inb


def gather_run(image, bx, by, n):
    """``image[..., y − by, x − bx − k]`` for ``k < n`` (clipped, like :func:`gather_shifted`):
    ``(..., H, W, n)``, and whether each lies inside ``(H, W)``: ``(H, W, n)``. One gather of
    ``n`` neighbouring pixels per ``(y, x)`` from the image's runs ``runs[..., y, x', k] =
    image[..., y, x' − k]`` (``n`` edge-padded copies), instead of ``n`` gathers."""
    H, W = image.shape[-2:]
    lead = [(0, 0)] * (image.ndim - 1)
    runs = jnp.stack([jnp.pad(image, lead + [(k, n - 1 - k)], mode="edge") for k in range(n)], -1)
    Wp = W + n - 1
    cx, cy = jnp.arange(W)[None, :] - bx, jnp.arange(H)[:, None] - by
    idx = (jnp.clip(cy, 0, H - 1) * Wp + jnp.clip(cx, 0, Wp - 1)).reshape(-1)
    g = runs.reshape(*image.shape[:-2], H * Wp, n)[..., idx, :].reshape(*image.shape, n)
    k = np.arange(n)
    inb = (cx[..., None] - k >= 0) & (cx[..., None] - k < W) & ((cy >= 0) & (cy < H))[..., None]
    return g, inb


@jax.tree_util.register_pytree_node_class
class CensusCost:
    """Census costs: the Hamming distance of ``window`` × ``window`` census codes, averaged over
    an ``aggregate`` box. A pytree (the codes are its leaves): computed once per level."""

    def __init__(self, cl, cr, window, aggregate):
        self.cl, self.cr, self.window, self.agg = cl, cr, window, aggregate
        self.bad = float(window * window - 1)  # outside the right image: every bit differs

    @classmethod
    def of(cls, left, right, p: MatchParams):
        return cls(census_transform(left, p.window), census_transform(right, p.window), p.window, p.aggregate)

    def tree_flatten(self):
        return (self.cl, self.cr), (self.window, self.agg)

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        return cls(*leaves, *aux)

    def candidates(self, bx, by, n):
        """Unaggregated costs ``(n, H, W)`` of the disparities ``bx + k`` (right x − bx − k, y − by)."""
        if not (isinstance(bx, int) and isinstance(by, int)):
            g, inb = gather_run(self.cr, bx, by, n)  # (n_words, H, W, n)
            c = jnp.sum(lax.population_count(self.cl[..., None] ^ g), 0).astype(jnp.float32)
            return jnp.moveaxis(jnp.where(inb, c, self.bad), -1, 0)
        out = []
        for k in range(n):  # shifts
            g, inb = gather_shifted(self.cr, bx + k, by)
            c = jnp.sum(lax.population_count(self.cl ^ g), 0).astype(jnp.float32)
            out.append(jnp.where(inb, c, self.bad))
        return jnp.stack(out)

    def aggregate(self, costs):
        return box_sum(costs, self.agg) / float(self.agg**2) if self.agg > 1 else costs


@jax.tree_util.register_pytree_node_class
class ZNCCCost:
    """``zncc_weight · (1 − ZNCC)`` over a ``window`` box (box filters); a pytree like census."""

    def __init__(self, left, right, sl, vl, window, weight):
        self.left, self.right, self.sl, self.vl = left, right, sl, vl
        self.w, self.n, self.weight = window, float(window**2), weight

    @classmethod
    def of(cls, left, right, p: MatchParams):
        n = float(p.window**2)
        sl = box_sum(left, p.window)
        return cls(left, right, sl, box_sum(left * left, p.window) - sl * sl / n, p.window, p.zncc_weight)

    def tree_flatten(self):
        return (self.left, self.right, self.sl, self.vl), (self.w, self.weight)

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        return cls(*leaves, *aux)

    def candidates(self, bx, by, n):
        if isinstance(bx, int) and isinstance(by, int):  # shifts
            g, inb = zip(*(gather_shifted(self.right, bx + k, by) for k in range(n)))
            g, inb = jnp.stack(g), jnp.stack(inb)  # (n, H, W)
        else:
            g, inb = (jnp.moveaxis(a, -1, 0) for a in gather_run(self.right, bx, by, n))
        sr = box_sum(g, self.w)
        vr = box_sum(g * g, self.w) - sr * sr / self.n
        cov = box_sum(self.left * g, self.w) - self.sl * sr / self.n
        z = cov / jnp.sqrt(jnp.maximum(self.vl * vr, 1e-12))
        return jnp.where(inb, self.weight * (1.0 - z), 2.0 * self.weight)

    def aggregate(self, costs):
        return costs  # the ZNCC window is its aggregation


def cost_volume(cost, base_x, base_y, n, offsets_y):
    """Costs of the candidates ``base_x + k`` (``k < n``): ``(n, H, W)`` (each horizontal
    candidate at its best vertical offset ``base_y + offsets_y``) and the index of that offset."""
    vol = cost.aggregate(jnp.stack([cost.candidates(base_x, base_y + oy, n) for oy in offsets_y]))
    if len(offsets_y) == 1:
        return vol[0], jnp.zeros(vol.shape[1:], jnp.int32)
    return jnp.min(vol, 0), jnp.argmin(vol, 0)


def cost_model(left, right, p: MatchParams):
    """The cost of ``p.cost`` (:class:`CensusCost` or :class:`ZNCCCost`) of a level's pair."""
    return (CensusCost if p.cost == "census" else ZNCCCost).of(left, right, p)
