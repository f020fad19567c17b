"""Shape index and the nine Koenderink shape types plus a plane label (paper §IV-C1).

With convex-positive curvatures (REFERENCE §2.2) the shape index is

    S = (2/π) · atan2(k_max + k_min, k_max − k_min)   in [-1, 1],

which equals ``skimage.feature.shape_index`` of the height away from umbilics and is well defined
at them (a sphere cap is +1, a cup −1). A wrinkle crest has S ≈ +0.5 (ridge).

Types: ``clip(floor(4 S + 4.5), 0, 8)`` gives 0 cup, 1 trough, 2 rut, 3 saddle rut, 4 saddle,
5 saddle ridge, 6 ridge, 7 dome, 8 cap; pixels whose curvedness ``sqrt((k_max² + k_min²)/2)`` is
below ``plane_eps`` are 9 plane. A majority (mode) filter then removes isolated labels.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth.geometry.filters import box_sum

__all__ = [
    "SHAPE_TYPES",
    "CUP",
    "TROUGH",
    "RUT",
    "SADDLE_RUT",
    "SADDLE",
    "SADDLE_RIDGE",
    "RIDGE",
    "DOME",
    "CAP",
    "PLANE",
    "shape_index",
    "curvedness",
    "shape_types",
    "majority_filter",
]

SHAPE_TYPES = (
    "cup",
    "trough",
    "rut",
    "saddle rut",
    "saddle",
    "saddle ridge",
    "ridge",
    "dome",
    "cap",
    "plane",
)
CUP, TROUGH, RUT, SADDLE_RUT, SADDLE, SADDLE_RIDGE, RIDGE, DOME, CAP, PLANE = range(10)


def shape_index(k_max: jnp.ndarray, k_min: jnp.ndarray) -> jnp.ndarray:
    """Koenderink shape index, atan2 form, of ``(..., H, W)`` principal curvatures.

    Args:
      k_max, k_min: principal curvatures in 1/m, convex-positive, ``k_max >= k_min``.

    Returns:
      ``(..., H, W)`` shape index in [-1, 1]; 0 where both curvatures vanish (gradient 0 there).
    """
    k_max = jnp.asarray(k_max)
    k_min = jnp.asarray(k_min)
    if k_max.shape != k_min.shape:
        raise ValueError(f"k_max {k_max.shape} and k_min {k_min.shape} differ in shape")
    num = k_max + k_min
    den = k_max - k_min
    ok = (num**2 + den**2) > 0
    return jnp.where(ok, (2.0 / np.pi) * jnp.arctan2(jnp.where(ok, num, 0.0), jnp.where(ok, den, 1.0)), 0.0)


def _index_bins(k_max, k_min):
    """``clip(floor(4·S + 4.5), 0, 8)`` of the shape index ``S`` without evaluating ``atan2``.

    ``S ≥ c`` ⟺ ``atan2(num, den) ≥ cπ/2`` ⟺ ``num·cos(cπ/2) − den·sin(cπ/2) ≥ 0`` for
    ``den = k_max − k_min ≥ 0``, so the type is the number of the eight bin edges
    ``c = −7/8 … 7/8`` below ``S`` (one multiply-add each instead of an ``atan2``, which is the
    costliest op of this stage on a CPU). Both curvatures zero: ``S = 0``, type 4 (saddle).
    """
    num = k_max + k_min
    den = jnp.maximum(k_max - k_min, 0.0)
    t = jnp.zeros(num.shape, jnp.int8)
    for j in range(8):
        phi = (j - 3.5) / 4.0 * (np.pi / 2)
        t = t + (num * np.cos(phi) - den * np.sin(phi) >= 0).astype(jnp.int8)
    return jnp.where((num == 0) & (den == 0), jnp.int8(4), t)


def curvedness(k_max: jnp.ndarray, k_min: jnp.ndarray) -> jnp.ndarray:
    """Koenderink curvedness ``sqrt((k_max² + k_min²) / 2)`` in 1/m."""
    return jnp.sqrt((jnp.square(k_max) + jnp.square(k_min)) / 2.0)


@functools.partial(jax.jit, static_argnames=("window", "n_labels"))
def majority_filter(labels: jnp.ndarray, window: int, n_labels: int = 10) -> jnp.ndarray:
    """Most frequent label in a ``window × window`` neighbourhood (a rank/mode filter).

    Matches ``skimage.filters.rank.majority`` with a square footprint: neighbours outside the
    image are not counted and ties go to the smallest label. The per-label counts are packed
    into the bit fields of a few uint32 words (a window count never overflows its field), so one
    box sum per word counts several labels at once.

    Args:
      labels: ``(..., H, W)`` integer labels in ``[0, n_labels)``.
      window: static window size in pixels (1 returns the input).
      n_labels: static number of labels.

    Returns:
      ``(..., H, W)`` int8 labels.
    """
    if window <= 1:
        return labels.astype(jnp.int8)
    bits = int(window * window).bit_length()
    per_word = 32 // bits
    field = jnp.uint32((1 << bits) - 1)
    lab = labels.astype(jnp.uint32)
    best_count = jnp.zeros(labels.shape, jnp.uint32)
    best = jnp.zeros(labels.shape, jnp.int8)
    for first in range(0, n_labels, per_word):
        group = range(first, min(first + per_word, n_labels))
        code = jnp.zeros(labels.shape, jnp.uint32)
        for slot, value in enumerate(group):
            code = code | jnp.where(lab == value, jnp.uint32(1 << (bits * slot)), jnp.uint32(0))
        counts = box_sum(code, window)
        for slot, value in enumerate(group):
            count = (counts >> jnp.uint32(bits * slot)) & field
            better = count > best_count
            best = jnp.where(better, jnp.int8(value), best)
            best_count = jnp.where(better, count, best_count)
    return best


@functools.partial(jax.jit, static_argnames=("majority_window",))
def shape_types(
    k_max: jnp.ndarray,
    k_min: jnp.ndarray,
    *,
    plane_eps: float = 0.5,
    majority_window: int = 5,
    valid: jnp.ndarray | None = None,
) -> jnp.ndarray:
    """Shape types (0 cup … 8 cap, 9 plane) of ``(..., H, W)`` principal curvatures.

    Args:
      k_max, k_min: principal curvatures, 1/m, convex-positive.
      plane_eps: curvedness (1/m) below which a pixel is ``plane``; 0.5 m⁻¹ is a radius of
        curvature of 2 m, flat for cloth (a 0.5 cm × 10 cm wrinkle crest has ~2.5 m⁻¹). A float
        or a traced scalar.
      majority_window: static size of the majority filter window in pixels; 1 disables it.
      valid: optional bool mask; invalid pixels are labelled ``plane``.

    Returns:
      ``(..., H, W)`` int8 labels.
    """
    t = _index_bins(jnp.asarray(k_max), jnp.asarray(k_min))
    flat = curvedness(k_max, k_min) < plane_eps
    if valid is not None:
        flat = flat | ~jnp.asarray(valid, bool)
    t = majority_filter(jnp.where(flat, jnp.int8(PLANE), t), majority_window)
    if valid is not None:
        t = jnp.where(valid, t, jnp.int8(PLANE))
    return t
