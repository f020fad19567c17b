"""Depth noise of a frame and the curvature smoothing scale it calls for: jitted kernels.

:func:`estimate_noise` measures the white-noise standard deviation of a frame's height map;
:func:`suggest_sigma` turns it into the ``sigma`` of :class:`~jaxcloth.geometry.PerceptionParams`
(:func:`auto_sigma` is the same rule on a height map, traceable: the perception's own choice
with ``PerceptionParams(sigma_auto=True)``).
Both compile once per frame shape and grid spacing (the table plane and the depth are traced),
so that a camera loop can choose sigma per frame in milliseconds; with ``sigma`` a traced leaf
of the perception, the new value does not recompile it either.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth.compile_cache import persistent_jit
from jaxcloth.geometry.filters import gaussian_derivatives
from jaxcloth.geometry.frame import DepthFrame
from jaxcloth.geometry.garment import height_noise
from jaxcloth.geometry.plane import table_plane
from jaxcloth.geometry.resample import grid_spacing, height_map

__all__ = [
    "estimate_noise",
    "suggest_sigma",
    "auto_sigma",
    "noise_kernel",
    "sigma_for_noise",
    "crease_kernel",
    "crease_sigma",
]

#: the crease rule (:func:`crease_kernel`): the curved region is where the 8 mm Laplacian
#: exceeds a quarter of its 95th percentile on the garment (cells 3 mm above the table); a cell
#: of it is planar where the pixel Laplacian is within 5 % of its 95th percentile there; a
#: surface whose curved region is at least a quarter planar is made of facets (a rendered
#: mesh) or terraces (quantised depth), and its crease spacing sets sigma (at most 16 mm)
CREASE_SCALE = 0.008
CREASE_MIN_HEIGHT = 0.003
CREASE_PLANAR_FRACTION = 0.25
CREASE_SIGMA_MAX = 0.016


def noise_kernel(frame: DepthFrame, plane: jnp.ndarray, spacing: tuple[float, float]) -> jnp.ndarray:
    """The height noise (m, a scalar) of one frame, traceable (``spacing`` static).

    :func:`~jaxcloth.geometry.garment.height_noise` of the frame's height map (the 5-point
    Laplacian residual without its largest 1 %). Quantised depth (Kinect: 1–4 mm steps) counts
    as noise. 0 where fewer than 100 cells qualify.
    """
    hm = height_map(frame, plane=plane, spacing=spacing)
    return height_noise(hm.height, hm.valid)


def _quantile(a, mask, q):
    """``q``-quantile of ``|a|`` over ``mask`` from a log-spaced histogram (1e-3 … 1e7, 2 %
    bins): sort-free, a few milliseconds on a frame."""
    lo, hi, nb = -3.0, 7.0, 1152
    logs = jnp.log10(jnp.maximum(jnp.abs(a), 10.0**lo))
    bins = jnp.clip(((logs - lo) / (hi - lo) * nb).astype(jnp.int32), 0, nb - 1)
    hist = jax.ops.segment_sum(mask.reshape(-1).astype(jnp.int32), bins.reshape(-1), num_segments=nb)
    k = jnp.argmax(jnp.cumsum(hist) >= jnp.ceil(q * jnp.sum(mask)))
    return 10.0 ** (lo + (k + 1) * (hi - lo) / nb)


def crease_kernel(frame: DepthFrame, plane: jnp.ndarray, spacing: tuple[float, float]):
    """How creased the garment's surface is: ``(planar_fraction, crease_spacing)`` (scalars;
    the fraction, and metres), traceable (``spacing`` static).

    A rendered triangle mesh is flat within each facet and bends only on its edges; quantised
    depth is flat on terraces and steps between them. Where the garment is curved at the
    8 mm scale (:data:`CREASE_SCALE`), the pixel Laplacian of such a surface is zero on most
    cells and large on thin lines; on a smooth surface, noisy or not, few curved cells are
    planar. ``crease_spacing`` is the curved region's length per crease crossing along rows and
    columns. Both are 0 without a curved region of 500 cells.
    """
    hm = height_map(frame, plane=plane, spacing=spacing)
    return _creases(hm.height, hm.valid, spacing)


def _creases(h, v, spacing):
    dy, dx = spacing
    d = min(dy, dx)
    lap = (
        jnp.zeros_like(h)
        .at[1:-1, 1:-1]
        .set(
            (h[:-2, 1:-1] + h[2:, 1:-1] - 2 * h[1:-1, 1:-1]) / dy**2
            + (h[1:-1, :-2] + h[1:-1, 2:] - 2 * h[1:-1, 1:-1]) / dx**2
        )
    )
    ok = v & (h > CREASE_MIN_HEIGHT)
    for axis in (0, 1):  # away from unmeasured cells and the border (3 cells)
        for shift in (-3, -2, -1, 1, 2, 3):
            ok = ok & jnp.roll(v, shift, axis)
    ok = ok.at[:3].set(False).at[-3:].set(False).at[:, :3].set(False).at[:, -3:].set(False)
    hc = h - jax.lax.stop_gradient(jnp.mean(h))
    fxx, fyy = gaussian_derivatives(hc, (CREASE_SCALE / dy, CREASE_SCALE / dx), orders=((2, 0), (0, 2)))
    coarse = fxx / dx**2 + fyy / dy**2
    region = ok & (jnp.abs(coarse) > 0.25 * _quantile(coarse, ok, 0.95))
    n = jnp.sum(region)
    planar = region & (jnp.abs(lap) <= 0.05 * _quantile(lap, region, 0.95))
    crease = region & ~planar
    crossings = jnp.sum(crease[:, 1:] & ~crease[:, :-1]) + jnp.sum(crease[1:] & ~crease[:-1])
    enough = n >= 500
    fraction = jnp.where(enough, jnp.sum(planar) / jnp.maximum(n, 1), 0.0)
    spacing_m = jnp.where(enough, 2.0 * n * d / jnp.maximum(crossings, 1), 0.0)
    return fraction, spacing_m


def crease_sigma(fraction, crease_spacing):
    """The smoothing scale (m) a creased surface needs: its crease spacing (at most
    :data:`CREASE_SIGMA_MAX`) when at least :data:`CREASE_PLANAR_FRACTION` of its curved region
    is planar, else 0. Spanning the creases, the curvatures follow the surface the facets or
    terraces approximate (the sim's rule, 0.6 × a mesh's 2 cm edge, is the same scale).
    NumPy in, NumPy out; JAX arrays (traced or not) in, JAX out."""
    xp = _xp(fraction, crease_spacing)
    return xp.where(fraction >= CREASE_PLANAR_FRACTION, xp.minimum(crease_spacing, CREASE_SIGMA_MAX), 0.0)


def _xp(*values):
    """``jnp`` if any value is a JAX array (or tracer), else ``np``: helpers on host numbers stay
    off the device (each eager JAX op on a new shape is a compile)."""
    return jnp if any(isinstance(v, jax.Array) for v in values) else np


@persistent_jit(static_argnames=("spacing",))
def _noise_jit(frame, plane, spacing):
    return noise_kernel(frame, plane, spacing)


def auto_sigma(
    height: jnp.ndarray,
    valid: jnp.ndarray,
    spacing: tuple[float, float],
    *,
    target=0.15,
    minimum=0.002,
    maximum=None,
    creases: bool = True,
    noise=None,
) -> jnp.ndarray:
    """The curvature smoothing scale (m, a scalar) for a height map, traceable: the rule of
    :func:`suggest_sigma` on an ``(H, W)`` table-relative ``height`` (m) with its ``valid``
    cells, on a grid of static ``spacing`` ``(dy, dx)`` (m).

    :func:`sigma_for_noise` of :func:`~jaxcloth.geometry.garment.height_noise` and, with
    ``creases``, at least :func:`crease_sigma` of the height map's creases, within
    ``[minimum, maximum]`` (``maximum`` None: no ceiling). ``target``, ``minimum`` and
    ``maximum`` may be traced; ``noise``: the height map's ``height_noise`` (m), if already
    measured. The perception runs it on its own height map when
    :attr:`~jaxcloth.geometry.PerceptionParams.sigma_auto` is set.
    """
    noise = height_noise(height, valid) if noise is None else noise
    sigma = sigma_for_noise(noise, spacing, target=target, minimum=minimum)
    sigma = jnp.asarray(sigma, jnp.float32)
    if creases:
        sigma = jnp.maximum(sigma, crease_sigma(*_creases(height, valid, spacing)))
    return sigma if maximum is None else jnp.minimum(sigma, maximum)


@persistent_jit(static_argnames=("spacing", "creases"))
def _sigma_jit(frame, plane, spacing, target, minimum, maximum, creases):
    hm = height_map(frame, plane=plane, spacing=spacing)
    return auto_sigma(
        hm.height, hm.valid, spacing, target=target, minimum=minimum, maximum=maximum, creases=creases
    )


def estimate_noise(frame: DepthFrame, *, plane=None, spacing=None) -> tuple[float, tuple[float, float]]:
    """Height noise (m) of a concrete frame and the grid spacing ``(dy, dx)`` (m) it was
    measured on: :func:`noise_kernel` on the plane and spacing :func:`perceive` uses (the
    fitted table plane and the ladder spacing unless given)."""

    if frame.depth.ndim != 2:
        raise ValueError(f"estimate_noise takes one frame (H, W), got depth {frame.depth.shape}")
    plane = table_plane(frame) if plane is None else jnp.asarray(plane, jnp.float32)
    if spacing is None:
        spacing = grid_spacing(frame, plane)
    spacing = (float(spacing), float(spacing)) if np.ndim(spacing) == 0 else tuple(map(float, spacing))
    return float(_noise_jit(frame, plane, spacing)), spacing


def sigma_for_noise(noise, spacing, *, target: float = 0.15, minimum: float = 0.002, maximum=None):
    """The curvature smoothing scale (m) for height noise ``noise`` (m) on a grid of ``spacing``.

    Gaussian second derivatives of white noise ``σ_n`` have a standard deviation of about
    ``0.244 σ_n / (σ_px³ dx²)``; the scale is chosen so that this is ``target`` (1/m, well below
    the default plane threshold of 0.5 m⁻¹), never below ``minimum`` and, if given, never above
    ``maximum`` (m). Works on numbers and traced arrays alike (NumPy in, NumPy out; JAX in, JAX
    out).
    """
    d = float(np.min(np.atleast_1d(spacing)))
    xp = _xp(noise)
    noise = xp.asarray(noise, xp.float32)
    sigma_px = xp.cbrt(0.244 * xp.maximum(noise, 0.0) / (target * d * d))
    sigma = xp.maximum(minimum, sigma_px * d)
    return sigma if maximum is None else xp.minimum(sigma, maximum)


def suggest_sigma(
    frame: DepthFrame,
    *,
    target: float = 0.15,
    minimum: float = 0.002,
    maximum: float | None = None,
    creases: bool = True,
    plane=None,
) -> float:
    """A curvature smoothing scale (m) for a concrete frame: :func:`sigma_for_noise` of
    :func:`estimate_noise` and, with ``creases``, at least :func:`crease_sigma` of
    :func:`crease_kernel` (a faceted render or terraced depth), within ``[minimum, maximum]``.
    ``plane``: the ``(4,)`` table plane (default: fitted, :func:`~jaxcloth.geometry.table_plane`;
    pass the one :func:`~jaxcloth.geometry.perceive` will use to fit it once). Noise and creases
    come from one jitted call on one height map (:func:`auto_sigma`)."""

    if frame.depth.ndim != 2:
        raise ValueError(f"suggest_sigma takes one frame (H, W), got depth {frame.depth.shape}")
    plane = table_plane(frame) if plane is None else jnp.asarray(plane, jnp.float32)
    spacing = grid_spacing(frame, plane)
    spacing = (float(spacing), float(spacing)) if np.ndim(spacing) == 0 else tuple(map(float, spacing))
    bound = np.float32(np.inf if maximum is None else maximum)
    sigma = _sigma_jit(frame, plane, spacing, np.float32(target), np.float32(minimum), bound, creases)
    return float(sigma)
