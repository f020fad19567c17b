"""Depth noise of a frame and the curvature smoothing scale it calls for: jitted kernels.

:func:`estimate_noise` measures the white-noise standard deviation of a frame's height map;
:func:`suggest_sigma` turns it into the ``sigma`` of :class:`~jaxcloth.geometry.PerceptionParams`.
Both compile once per frame shape and grid spacing (the table plane and the depth are traced),
so that a camera loop can choose sigma per frame in milliseconds; with ``sigma`` a traced leaf
of the perception, the new value does not recompile it either.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth.geometry.frame import DepthFrame, height_map
from jaxcloth.geometry.garment import height_noise

__all__ = ["estimate_noise", "suggest_sigma", "noise_kernel", "sigma_for_noise"]


def noise_kernel(frame: DepthFrame, plane: jnp.ndarray, spacing: tuple[float, float]) -> jnp.ndarray:
    """The height noise (m, a scalar) of one frame, traceable (``spacing`` static).

    :func:`~jaxcloth.geometry.garment.height_noise` of the frame's height map (the 5-point
    Laplacian residual without its largest 1 %). Quantised depth (Kinect: 1–4 mm steps) counts
    as noise. 0 where fewer than 100 cells qualify.
    """
    hm = height_map(frame, plane=plane, spacing=spacing)
    return height_noise(hm.height, hm.valid)


@functools.partial(jax.jit, static_argnames=("spacing",))
def _noise_jit(frame, plane, spacing):
    return noise_kernel(frame, plane, spacing)


def estimate_noise(frame: DepthFrame, *, plane=None, spacing=None) -> tuple[float, tuple[float, float]]:
    """Height noise (m) of a concrete frame and the grid spacing ``(dy, dx)`` (m) it was
    measured on: :func:`noise_kernel` on the plane and spacing :func:`perceive` uses (the
    fitted table plane and the ladder spacing unless given)."""
    from jaxcloth.geometry.pipeline import grid_spacing, table_plane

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
    ``maximum`` (m). Works on numbers and traced arrays alike.
    """
    d = float(np.min(np.atleast_1d(spacing)))
    noise = jnp.asarray(noise, jnp.float32)
    sigma_px = jnp.cbrt(0.244 * jnp.maximum(noise, 0.0) / (target * d * d))
    sigma = jnp.maximum(minimum, sigma_px * d)
    return sigma if maximum is None else jnp.minimum(sigma, maximum)


def suggest_sigma(
    frame: DepthFrame, *, target: float = 0.15, minimum: float = 0.002, maximum: float | None = None
) -> float:
    """A curvature smoothing scale (m) for a concrete frame's noise level: :func:`sigma_for_noise`
    of :func:`estimate_noise`."""
    noise, spacing = estimate_noise(frame)
    return float(sigma_for_noise(noise, spacing, target=target, minimum=minimum, maximum=maximum))
