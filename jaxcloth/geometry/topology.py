"""Surface topology: ridges and wrinkle contours (paper §IV-C2).

* **Ridges** are positive extrema of ``k_max`` along the max-curvature direction (Ohtake-style,
  from the depth map's differential geometry): a non-maximum suppression that compares each pixel
  with ``k_max`` linearly interpolated between the two neighbours the direction passes between
  (Canny's scheme, no ``map_coordinates``), above a ``k_max`` threshold, inside the ridge region
  (shape type ridge by default: "a wrinkle comprises a continuous ridge line localised within a
  region where the surface shape type is ridge", paper §IV-D).
* **Wrinkle contours** are the zero crossings of the second derivative, the boundary between the
  convex and concave parts of the surface. The Laplacian comes from corrected Gaussian second
  derivative kernels spanning a ``window``-pixel template (σ = window / 8, radius 4σ); the paper
  uses a 16 × 16 Laplace template.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth.geometry.curvature import SurfaceCurvatures, as_spacing
from jaxcloth.geometry.filters import fill_invalid, gaussian_derivatives, kernel_radius
from jaxcloth.geometry.shape_index import RIDGE, shape_types

__all__ = ["ridges", "wrinkle_contours", "zero_crossings", "laplacian", "shift"]

RIDGE_TYPES = (RIDGE,)
_PLATEAU = 1e-5  # relative drop of k_max across a ridge pixel below which it is a plateau


def shift(a: jnp.ndarray, dy: int, dx: int) -> jnp.ndarray:
    """``out[..., i, j] = a[..., i + dy, j + dx]`` with edge replication (static offsets)."""
    h, w = a.shape[-2:]
    pad = [(0, 0)] * (a.ndim - 2) + [(max(-dy, 0), max(dy, 0)), (max(-dx, 0), max(dx, 0))]
    ap = jnp.pad(a, pad, mode="edge")
    y0, x0 = max(dy, 0), max(dx, 0)
    return ap[..., y0 : y0 + h, x0 : x0 + w]


def _interp_along(k: jnp.ndarray, px: jnp.ndarray, py: jnp.ndarray) -> jnp.ndarray:
    """``k`` linearly interpolated one pixel step along the pixel-space unit direction (px, py)."""
    ax, ay = jnp.abs(px), jnp.abs(py)
    sxp, syp = px >= 0, py >= 0
    k_x = jnp.where(sxp, shift(k, 0, 1), shift(k, 0, -1))
    k_y = jnp.where(syp, shift(k, 1, 0), shift(k, -1, 0))
    k_d = jnp.where(
        sxp,
        jnp.where(syp, shift(k, 1, 1), shift(k, -1, 1)),
        jnp.where(syp, shift(k, 1, -1), shift(k, -1, -1)),
    )
    mostly_x = ax >= ay
    t = jnp.where(mostly_x, ay / jnp.maximum(ax, 1e-12), ax / jnp.maximum(ay, 1e-12))
    return jnp.where(mostly_x, k_x, k_y) * (1.0 - t) + k_d * t


@functools.partial(jax.jit, static_argnames=("ridge_types", "majority_window"))
def ridges(
    curv: SurfaceCurvatures,
    *,
    min_k_max: float = 1.0,
    max_along_ratio: float = 0.1,
    types: jnp.ndarray | None = None,
    ridge_types: tuple[int, ...] = RIDGE_TYPES,
    plane_eps: float = 0.5,
    majority_window: int = 5,
) -> jnp.ndarray:
    """Ridge pixels: positive extrema of ``k_max`` across the ridge, above a threshold.

    Args:
      curv: what :func:`surface_curvatures` returned for one ``(H, W)`` height map.
      min_k_max: threshold on ``k_max`` in 1/m (a float or a traced scalar). The default 1 m⁻¹
        keeps the crest of a 0.5 cm high, 10 cm wide wrinkle (about 2.5 m⁻¹).
      max_along_ratio: rejects maxima where ``k_max`` changes fast *along* the ridge compared with
        how sharply it peaks across: ``|∂k/∂t| < ratio · π · sqrt(k · |∂²k/∂d²|)``
        (dimensionless; ``t`` ⟂ ``d``). Straight-line non-maximum suppression fires on every
        point of a curved curvature line, e.g. the annulus around a rounded wrinkle end or a
        bump, where the ratio is 1/π whatever the size; a crest tapering over its own width
        over twice its width about 0.05. ``inf`` disables the test.
      types: optional ``(H, W)`` shape types; computed from ``curv`` with ``plane_eps`` and
        ``majority_window`` when not given.
      ridge_types: static tuple of the shape types that form the ridge region.
      plane_eps, majority_window: passed to :func:`shape_types` when ``types`` is None.

    Returns:
      ``(H, W)`` bool ridge mask (False on the one-pixel border and on invalid pixels).
    """
    if types is None:
        types = shape_types(
            curv.k_max,
            curv.k_min,
            plane_eps=plane_eps,
            majority_window=majority_window,
            valid=curv.valid,
        )
    dy, dx = curv.spacing
    k = curv.k_max
    px = curv.dir_x / dx
    py = curv.dir_y / dy
    norm = jnp.sqrt(px**2 + py**2)
    ok = norm > 0
    px = jnp.where(ok, px / jnp.where(ok, norm, 1.0), 1.0)
    py = jnp.where(ok, py / jnp.where(ok, norm, 1.0), 0.0)
    forward = _interp_along(k, px, py)
    backward = _interp_along(k, -px, -py)
    # along the ridge (t ⟂ d): one pixel-space step each way
    ahead = _interp_along(k, -py, px)
    behind = _interp_along(k, py, -px)
    step = jnp.sqrt((px * dx) ** 2 + (py * dy) ** 2)  # metres of a unit pixel step along d
    step_t = jnp.sqrt((py * dx) ** 2 + (px * dy) ** 2)
    k_dd = (forward + backward - 2.0 * k) / step**2
    k_t = (ahead - behind) / (2.0 * step_t)
    sharp = jnp.abs(k_t) < max_along_ratio * np.pi * jnp.sqrt(jnp.maximum(k, 0.0) * jnp.abs(k_dd))
    # a strict maximum: not lower than either side, and above their mean (not on a plateau,
    # e.g. the circle of constant k_max around a rotationally symmetric bump)
    is_max = (k >= forward) & (k > backward) & (k - 0.5 * (forward + backward) > _PLATEAU * jnp.abs(k))
    region = jnp.zeros(types.shape, bool)
    for t in ridge_types:
        region = region | (types == t)
    mask = is_max & sharp & region & (k > min_k_max) & (k > 0) & curv.valid
    return mask & _interior(mask.shape)


def _interior(shape) -> jnp.ndarray:
    h, w = shape[-2:]
    rows = jnp.arange(h)[:, None]
    cols = jnp.arange(w)[None, :]
    return (rows > 0) & (rows < h - 1) & (cols > 0) & (cols < w - 1)


def laplacian(
    height: jnp.ndarray,
    spacing: float | tuple[float, float],
    *,
    window: int = 16,
    valid: jnp.ndarray | None = None,
    mode: str = "reflect",
    scale=None,
    scale_max: float | None = None,
) -> jnp.ndarray:
    """Laplacian ``h_xx + h_yy`` (1/m) from a ``window``-pixel Gaussian template (σ = window/8 px).

    ``scale`` (m) given: the template's σ is at least that many metres (a traced scalar is
    allowed; ``scale_max``, m, static, bounds it and sets the kernels' radius). The perception
    passes half its smoothing sigma, so that the contours see the surface at the scale its
    curvatures do (a finer template puts noise and mesh-facet zero crossings beside a crest).
    ``valid`` given: invalid pixels are filled first; None: ``height`` must be finite.
    """
    dy, dx = as_spacing(spacing)
    if window < 3:
        raise ValueError(f"window must be >= 3 pixels, got {window}")
    height = jnp.asarray(height)
    if valid is not None:
        height = fill_invalid(height, valid)
    height = height - jax.lax.stop_gradient(jnp.mean(height))  # float32: derivatives ignore offsets
    orders = ((2, 0), (0, 2))
    if scale is None:
        fxx, fyy = gaussian_derivatives(height, window / 8.0, truncate=4.0, mode=mode, orders=orders)
    else:
        if scale_max is None:
            scale_max = float(scale)
        sig = jnp.stack([jnp.maximum(window / 8.0, jnp.asarray(scale, jnp.float32) / d) for d in (dy, dx)])
        radius = tuple(kernel_radius(max(window / 8.0, scale_max / d)) for d in (dy, dx))
        fxx, fyy = gaussian_derivatives(height, sig, mode=mode, orders=orders, radius=radius)
    return fxx / dx**2 + fyy / dy**2


def wrinkle_contours(
    height: jnp.ndarray,
    spacing: float | tuple[float, float],
    *,
    window: int = 16,
    min_slope: float = 5.0,
    valid: jnp.ndarray | None = None,
    mode: str = "reflect",
    filled: bool = False,
) -> jnp.ndarray:
    """Wrinkle contour pixels: zero crossings of the Laplacian of the height.

    Of the two pixels on either side of a sign change the one nearer to zero is marked, so
    contours are one pixel thick.

    Args:
      height: ``(H, W)`` float heights in metres (non-finite values are treated as missing).
      spacing: metres per pixel, a float or ``(dy, dx)`` (static).
      window: static Laplace template size in pixels (paper: 16).
      min_slope: minimum change of the Laplacian across the crossing, per metre (1/m²), so
        that float noise on a plane makes no contour; the flank of a 0.5 cm high, 10 cm wide
        wrinkle has about 80 m⁻².
      valid: optional ``(H, W)`` bool mask of measured pixels (default: finite pixels).
      mode: border mode of the filter.
      filled: ``height`` is already finite and filled at invalid pixels: skip the fill.

    Returns:
      ``(H, W)`` bool contour mask, False on invalid pixels.
    """
    height = jnp.asarray(height)
    if height.ndim != 2:
        raise ValueError(f"height must be a 2-D (H, W) array, got shape {height.shape}")
    if not jnp.issubdtype(height.dtype, jnp.floating):
        raise TypeError(f"height must be float metres, got dtype {height.dtype}")
    if window < 3:
        raise ValueError(f"window must be >= 3 pixels, got {window}")
    valid = None if valid is None else jnp.asarray(valid, bool)
    return _contours(
        height, valid, min_slope, spacing=as_spacing(spacing), window=window, mode=mode, filled=filled
    )


@functools.partial(jax.jit, static_argnames=("spacing", "window", "mode", "filled"))
def _contours(height, valid, min_slope, *, spacing, window, mode, filled):
    """The compiled part of :func:`wrinkle_contours` (its arguments checked there)."""
    finite = jnp.isfinite(height)
    valid = finite if valid is None else (valid & finite)
    lap = laplacian(height, spacing, window=window, valid=None if filled else valid, mode=mode)
    return zero_crossings(lap, valid, min_slope, spacing)


def zero_crossings(lap: jnp.ndarray, valid: jnp.ndarray, min_slope, spacing) -> jnp.ndarray:
    """``(H, W)`` bool: the zero crossings of ``lap`` (1/m), one pixel thick.

    Of the two valid pixels on either side of a sign change the one nearer to zero is marked
    (ties: the upper/left one), if the change across them is at least ``min_slope`` per metre
    (1/m², may be traced). False on invalid pixels and the image's border.
    """
    dy, dx = as_spacing(spacing)
    out = jnp.zeros(lap.shape, bool)
    a = jnp.abs(lap)
    for (oy, ox), d, nearer in (
        ((0, 1), dx, jnp.less_equal),
        ((1, 0), dy, jnp.less_equal),
        ((0, -1), dx, jnp.less),
        ((-1, 0), dy, jnp.less),
    ):
        q = shift(lap, oy, ox)
        crossing = (lap * q < 0) & nearer(a, jnp.abs(q)) & (jnp.abs(lap - q) >= min_slope * d)
        out = out | (crossing & shift(valid, oy, ox))
    return out & valid & _interior(out.shape)
