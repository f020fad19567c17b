"""Orthographic resampling of a depth frame onto a metric grid in the table plane: the
:class:`~jaxcloth.geometry.frame.HeightMap` (see :mod:`jaxcloth.geometry.frame` for the grid's
conventions).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth.geometry import linalg
from jaxcloth.geometry.filters import fill_invalid, pair_table
from jaxcloth.geometry.frame import DepthFrame, HeightMap, is_concrete
from jaxcloth.geometry.params import spacing_ladder
from jaxcloth.geometry.plane import fit_table_plane, orient_plane

__all__ = ["height_map", "default_grid_spacing", "grid_spacing"]


def _grid_frame(frame: DepthFrame, plane: jnp.ndarray, xp=jnp):
    """Principal-ray hit point, distance along the ray, and the plane axes (u, v) (``xp=np``: on
    the host, for concrete values)."""
    T = xp.asarray(frame.T_world_cam)
    R, t = T[:3, :3], T[:3, 3]
    n, d = plane[:3], plane[3]
    ez = R[:, 2]
    denom = n @ ez
    s = -(n @ t + d) / xp.where(xp.abs(denom) > 1e-9, denom, -1e-9)
    centre = t + s * ez
    ex = R[:, 0] - (n @ R[:, 0]) * n
    ex = ex / xp.linalg.norm(ex)
    ey = R[:, 1] - (n @ R[:, 1]) * n - (ex @ R[:, 1]) * ex
    ey = ey / xp.linalg.norm(ey)
    return centre, s, ex, ey, denom


def default_grid_spacing(frame: DepthFrame, plane) -> tuple[float, float]:
    """Grid spacing ``(Z/fy, Z/fx)`` metres of a concrete frame, ``Z`` along the principal ray."""
    if not all(is_concrete(x) for x in (frame.depth, frame.K, frame.T_world_cam, plane)):
        raise ValueError(
            "height_map needs a static grid spacing under jit/vmap: pass spacing=(dy, dx) in metres"
        )
    _, s, _, _, denom = _grid_frame(frame, np.asarray(plane, np.float32), xp=np)
    s, denom = float(s), float(denom)
    if not (denom < 0 and s > 0):
        raise ValueError("the camera does not look at the table plane (its principal ray misses it)")
    K = np.asarray(frame.K)
    return (s / float(K[1, 1]), s / float(K[0, 0]))


def _corner_table(depth, valid):
    """The :func:`~jaxcloth.geometry.filters.pair_table` of the depth (0 where invalid) padded
    with one zero row and column, for :func:`_bilinear`."""
    return pair_table(jnp.pad(jnp.where(valid, depth, 0.0), ((0, 1), (0, 1))))


def _bilinear(table, shape, u, v):
    """Valid-weighted bilinear depth at image coordinates (u, v) from :func:`_corner_table`.

    Two flat gathers of corner pairs and (H, W)-plane arithmetic (trailing axes of 4 are slow on
    XLA:CPU, and so are many single-float gathers).
    """
    h, w = shape
    wp = w + 1
    u0 = jnp.floor(u)
    v0 = jnp.floor(v)
    fu, fv = u - u0, v - v0
    inside = (u0 >= -1) & (u0 < w) & (v0 >= -1) & (v0 < h)
    ui = jnp.clip(u0, 0, w - 1).astype(jnp.int32)
    vi = jnp.clip(v0, 0, h - 1).astype(jnp.int32)
    i00 = vi * wp + ui
    top, bottom = jnp.take(table, i00), jnp.take(table, i00 + wp)
    q00, q01, q10, q11 = top.real, top.imag, bottom.real, bottom.imag
    # corners left of / above the image are outside: zero weight
    wu0 = jnp.where(u0 >= 0, 1 - fu, 0.0)
    wv0 = jnp.where(v0 >= 0, 1 - fv, 0.0)
    w00 = jnp.where(q00 > 0, wu0 * wv0, 0.0)
    w01 = jnp.where(q01 > 0, fu * wv0, 0.0)
    w10 = jnp.where(q10 > 0, wu0 * fv, 0.0)
    w11 = jnp.where(q11 > 0, fu * fv, 0.0)
    den = (w00 + w01 + w10 + w11) * inside
    num = (w00 * q00 + w01 * q01 + w10 * q10 + w11 * q11) * inside
    good = den >= 0.5
    return jnp.where(good, num / jnp.where(good, den, 1.0), 0.0), good


def height_map(
    frame: DepthFrame,
    *,
    plane=None,
    spacing: float | tuple[float, float] | None = None,
    shape: tuple[int, int] | None = None,
    iterations: int = 3,
    tolerance: float = 0.002,
    plane_fit: dict | None = None,
) -> HeightMap:
    """Table-relative height of a single frame on a regular metric grid in the table plane.

    Args:
      frame: a single :class:`DepthFrame` (vmap over a batch; then pass ``spacing``).
      plane: ``(4,)`` world plane ``(n, d)`` of the table (normalised and oriented towards the
        camera here); fitted robustly with :func:`fit_table_plane` when None.
      spacing: static grid spacing, metres, float or ``(dy, dx)``; default
        :func:`default_grid_spacing` (needs a concrete frame).
      shape: static grid shape ``(H, W)``; default the image's.
      iterations: static fixed-point iterations of the orthographic resampling.
      tolerance: metres; a cell whose height still moves by more after the last iteration (an
        occlusion shadow, a vertical wall) is marked invalid.
      plane_fit: keyword arguments for :func:`fit_table_plane`.

    Returns:
      A :class:`HeightMap`.
    """
    if frame.depth.ndim != 2:
        raise ValueError(f"height_map takes one frame (H, W); got depth {frame.depth.shape}: vmap it")
    if plane is None:
        plane = fit_table_plane(frame, **(plane_fit or {}))
    else:
        plane = jnp.asarray(plane, jnp.float32)
        if plane.shape != (4,):
            raise ValueError(f"plane must be (4,) (nx, ny, nz, d), got shape {plane.shape}")
        plane = orient_plane(plane, frame.T_world_cam[:3, 3])
    if spacing is None:
        spacing = default_grid_spacing(frame, plane)
    from jaxcloth.geometry.curvature import as_spacing

    grid = frame.shape if shape is None else (int(shape[0]), int(shape[1]))
    return _height_map(
        frame, plane, tolerance, spacing=as_spacing(spacing), grid=grid, centred=shape is not None,
        iterations=int(iterations),
    )  # fmt: skip


@functools.partial(jax.jit, static_argnames=("spacing", "grid", "centred", "iterations"))
def _height_map(frame, plane, tolerance, *, spacing, grid, centred, iterations) -> HeightMap:
    """The compiled part of :func:`height_map` (its arguments checked there): the grid of
    ``grid`` cells of ``spacing`` (m), centred on the principal ray if ``centred``."""
    dy, dx = spacing
    gh, gw = grid
    K = frame.K
    R, t = frame.T_world_cam[:3, :3], frame.T_world_cam[:3, 3]
    n, d = plane[:3], plane[3]
    centre, _, ex, ey, _ = _grid_frame(frame, plane)
    cx, cy = K[0, 2], K[1, 2]
    if centred:  # centre the grid on the principal ray
        cx = jnp.asarray((gw - 1) / 2.0, jnp.float32)
        cy = jnp.asarray((gh - 1) / 2.0, jnp.float32)
    origin = centre - cx * dx * ex - cy * dy * ey
    # Component-wise (H, W) planes throughout: XLA:CPU handles trailing axes of 3 poorly.
    rows = jnp.arange(gh, dtype=jnp.float32)[:, None]
    cols = jnp.arange(gw, dtype=jnp.float32)[None, :]
    # camera-frame position of a grid point at height h: (R^T (origin - t)) + col·a + row·b + h·c
    o_c = R.T @ (origin - t)
    a_c, b_c, c_c = R.T @ (dx * ex), R.T @ (dy * ey), R.T @ n
    # its pixel: homogeneous K p_c, linear in (col, row, h)
    ko, ka, kb, kc = K @ o_c, K @ a_c, K @ b_c, K @ c_c
    base = [ko[i] + cols * ka[i] + rows * kb[i] for i in range(3)]
    k_inv = linalg.inv3(K)
    # world height of the back-projected sample: n·(R (depth · K⁻¹ [u, v, 1]) + t) + d
    m = n @ R @ k_inv  # (3,)
    h0 = n @ t + d
    table = _corner_table(frame.depth, frame.valid)
    hgt = jnp.zeros((gh, gw), jnp.float32)
    ok = jnp.zeros((gh, gw), bool)
    delta = jnp.zeros((gh, gw), jnp.float32)
    for _ in range(iterations):
        uw, vw, ww = (base[i] + hgt * kc[i] for i in range(3))
        in_front = ww > 1e-6
        wz = jnp.where(in_front, ww, 1.0)
        u, v = uw / wz, vw / wz
        dep, ok = _bilinear(table, frame.shape, u, v)
        ok = ok & in_front
        new = jnp.where(ok, dep * (m[0] * u + m[1] * v + m[2]) + h0, hgt)
        delta = jnp.abs(new - hgt)
        hgt = new
    ok = ok & (delta <= tolerance)
    filled = jax.lax.cond(jnp.all(ok), lambda: hgt, lambda: fill_invalid(hgt, ok))
    return HeightMap(
        height=filled,
        valid=ok,
        plane=plane,
        origin=origin,
        u_axis=ex,
        v_axis=ey,
        spacing=(dy, dx),
    )


def grid_spacing(frame: DepthFrame, plane) -> tuple[float, float]:
    """The static grid spacing ``(dy, dx)`` (m) :func:`~jaxcloth.geometry.perceive` uses for a
    concrete frame and its table plane: :func:`default_grid_spacing` moved up to
    :func:`~jaxcloth.geometry.params.spacing_ladder`."""
    return tuple(spacing_ladder(s) for s in default_grid_spacing(frame, plane))
