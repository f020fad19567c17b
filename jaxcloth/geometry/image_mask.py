"""Masks between a depth frame's pixels and its height-map grid.

A garment mask from colour (:func:`jaxcloth.stereo.segment` on an RGB image registered to the
depth frame: the same pixel grid) lives in image pixels; the perception works on the metric
height-map grid. :func:`image_mask_on_grid` reads an image mask at each grid cell's projection
into the camera, :func:`grid_mask_in_image` reads a grid mask at each pixel's table-plane
position. Both are nearest-neighbour lookups, traceable, with ``(H, W)`` shapes of their own.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxcloth.geometry.frame import DepthFrame, HeightMap, back_project

__all__ = ["image_mask_on_grid", "grid_mask_in_image"]


def image_mask_on_grid(mask: jnp.ndarray, frame: DepthFrame, hm: HeightMap) -> jnp.ndarray:
    """``(Hg, Wg)`` bool: the image mask ``(H, W)`` (pixels of ``frame``) at every grid cell of
    ``hm``, the cell's surface point (its height above the plane) projected through the
    camera; False where the point projects outside the image or behind the camera."""
    mask = jnp.asarray(mask, bool)
    gh, gw = hm.height.shape
    rows, cols = jnp.meshgrid(
        jnp.arange(gh, dtype=jnp.float32), jnp.arange(gw, dtype=jnp.float32), indexing="ij"
    )
    pts = hm.to_world(rows, cols, hm.height)  # (Hg, Wg, 3)
    R, t = frame.T_world_cam[:3, :3], frame.T_world_cam[:3, 3]
    pc = (pts - t) @ R  # camera coordinates
    uvw = pc @ frame.K.T
    z = uvw[..., 2]
    u = jnp.round(uvw[..., 0] / jnp.where(z > 0, z, 1.0)).astype(jnp.int32)
    v = jnp.round(uvw[..., 1] / jnp.where(z > 0, z, 1.0)).astype(jnp.int32)
    h, w = mask.shape
    inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    return inside & mask[jnp.clip(v, 0, h - 1), jnp.clip(u, 0, w - 1)]


def grid_mask_in_image(mask: jnp.ndarray, frame: DepthFrame, hm: HeightMap) -> jnp.ndarray:
    """``(H, W)`` bool: the grid mask ``(Hg, Wg)`` of ``hm`` at every pixel of ``frame`` whose
    depth is valid, read at the pixel's point on the grid (False without depth or off the grid)."""
    mask = jnp.asarray(mask, bool)
    pts = back_project(frame)
    rows, cols, _ = hm.from_world(pts)
    r = jnp.round(rows).astype(jnp.int32)
    c = jnp.round(cols).astype(jnp.int32)
    gh, gw = mask.shape
    inside = frame.valid & (r >= 0) & (r < gh) & (c >= 0) & (c < gw)
    return inside & mask[jnp.clip(r, 0, gh - 1), jnp.clip(c, 0, gw - 1)]
