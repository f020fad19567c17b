"""Surface curvatures of a height map (paper §IV-B, sign conventions of REFERENCE §2.2).

The surface is the Monge patch ``(x, y, h(x, y))`` with ``h`` the table-relative height in metres,
positive towards the camera, on a grid of metric spacing ``(dy, dx)``. Curvatures are
*convex-positive*: a wrinkle crest or a sphere cap seen from above has ``k_max > 0``.

    C_m = −[(1 + h_y²) h_xx − 2 h_x h_y h_xy + (1 + h_x²) h_yy] / (2 (1 + h_x² + h_y²)^{3/2})
    C_g = (h_xx h_yy − h_xy²) / (1 + h_x² + h_y²)²
    k_max, k_min = C_m ± sqrt(max(C_m² − C_g, 0))

The direction field is the principal direction of ``k_max`` (the eigenvector of the shape operator
``I⁻¹ II``), projected onto the image plane and normalised, with components in ``(x = column,
y = row)`` order and sign fixed so that ``x >= 0`` (``y > 0`` when ``x == 0``). It is the direction
*across* a ridge: the paper's θ along which triplets search for the wrinkle contours.

All square roots and divisions are guarded, so gradients stay finite, also at umbilics and on planes.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth.geometry.filters import fill_invalid, gaussian_derivatives, kernel_radius
from jaxcloth.geometry.smoothing import bspline_surface
from jaxcloth.xla_fusion import compute_once

__all__ = ["SurfaceCurvatures", "surface_curvatures", "curvatures_from_derivatives", "as_spacing"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SurfaceCurvatures:
    """Curvatures and the smoothed surface of one height map; every field is ``(H, W)``.

    Attributes:
      k_max, k_min: principal curvatures, 1/m, ``k_max >= k_min``.
      mean: mean curvature ``(k_max + k_min) / 2``, 1/m.
      gaussian: Gaussian curvature ``k_max * k_min``, 1/m².
      dir_x, dir_y: components of the unit principal direction of ``k_max`` (see ``direction``).
      height: the smoothed height, m.
      h_x, h_y: first derivatives (dimensionless); h_xx, h_xy, h_yy: second derivatives (1/m).
      valid: bool mask; every other field is 0 where it is False.
      spacing: ``(dy, dx)`` metres per pixel (static).
    """

    k_max: jnp.ndarray
    k_min: jnp.ndarray
    mean: jnp.ndarray
    gaussian: jnp.ndarray
    dir_x: jnp.ndarray
    dir_y: jnp.ndarray
    height: jnp.ndarray
    h_x: jnp.ndarray
    h_y: jnp.ndarray
    h_xx: jnp.ndarray
    h_xy: jnp.ndarray
    h_yy: jnp.ndarray
    valid: jnp.ndarray
    spacing: tuple[float, float] = dataclasses.field(metadata=dict(static=True), default=(1.0, 1.0))

    @property
    def direction(self) -> jnp.ndarray:
        """``(..., H, W, 2)`` unit principal direction of ``k_max``, ``(x = column, y = row)``."""
        return jnp.stack([self.dir_x, self.dir_y], axis=-1)


def as_spacing(spacing) -> tuple[float, float]:
    """Normalise a spacing (float or ``(dy, dx)``, metres per pixel) to a positive float pair."""
    try:
        dy, dx = (float(spacing), float(spacing)) if np.ndim(spacing) == 0 else map(float, spacing)
    except (TypeError, ValueError) as e:
        raise TypeError(
            f"spacing must be a static float or (dy, dx) pair in metres per pixel, got {spacing!r}"
        ) from e
    if not (np.isfinite(dy) and np.isfinite(dx) and dy > 0 and dx > 0):
        raise ValueError(f"spacing must be positive and finite (metres per pixel), got {spacing!r}")
    if dy > 1.0 or dx > 1.0:
        raise ValueError(
            f"spacing {spacing!r} is over 1 m per pixel: pass metres per pixel (e.g. 0.002), "
            "not millimetres or pixels"
        )
    return dy, dx


def _safe_sqrt(x, eps):
    ok = x > eps
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def curvatures_from_derivatives(hx, hy, hxx, hxy, hyy):
    """Principal curvatures and direction from metric derivatives (all ``(..., H, W)``).

    Args:
      hx, hy: first derivatives (dimensionless).
      hxx, hxy, hyy: second derivatives, 1/m.

    Returns:
      ``(k_max, k_min, mean, gaussian, dir_x, dir_y)``, each ``(..., H, W)``.
    """
    p, q, r, s, t = hx, hy, hxx, hxy, hyy
    g = 1.0 + p * p + q * q
    w = jax.lax.rsqrt(g)
    w3 = w * w * w
    pq = p * q
    # Shape operator S = I⁻¹ II = −g^{-3/2} [[a, b], [c, d]] (convex-positive).
    a = (1.0 + q * q) * r - pq * s
    b = (1.0 + q * q) * s - pq * t
    c = (1.0 + p * p) * s - pq * r
    d = (1.0 + p * p) * t - pq * s
    mean = -0.5 * w3 * (a + d)
    gauss = (r * t - s * s) * (w3 * w)
    disc = mean * mean - gauss
    tiny = np.finfo(np.dtype(hx.dtype)).tiny
    ok = disc > tiny
    root = jnp.where(ok, jnp.sqrt(jnp.where(ok, disc, 1.0)), 0.0)
    k_max = mean + root
    k_min = mean - root
    # The k_max eigenvector spans the columns of S − k_min I (Cayley–Hamilton).
    c1x, c1y = -w3 * a - k_min, -w3 * c
    c2x, c2y = -w3 * b, -w3 * d - k_min
    n1 = c1x * c1x + c1y * c1y
    n2 = c2x * c2x + c2y * c2y
    first = n1 >= n2
    vx = jnp.where(first, c1x, c2x)
    vy = jnp.where(first, c1y, c2y)
    nv = jnp.maximum(n1, n2)
    okv = nv > tiny * 1e6
    inv = jax.lax.rsqrt(jnp.where(okv, nv, 1.0))
    inv = jnp.where((vx < 0) | ((vx == 0) & (vy < 0)), -inv, inv)
    vx = jnp.where(okv, vx * inv, 1.0)
    vy = jnp.where(okv, vy * inv, 0.0)
    return k_max, k_min, mean, gauss, vx, vy


def surface_curvatures(
    height: jnp.ndarray,
    spacing: float | tuple[float, float],
    *,
    sigma: float = 0.002,
    method: str = "gaussian",
    knot_spacing: float | None = None,
    penalty: float = 0.0,
    valid: jnp.ndarray | None = None,
    mode: str = "reflect",
    truncate: float = 3.5,
    filled: bool = False,
    sigma_max: float | None = None,
) -> SurfaceCurvatures:
    """Principal, mean and Gaussian curvature and the max-curvature direction of a height map.

    Args:
      height: ``(H, W)`` float heights in metres, positive towards the camera. Non-finite values
        are treated as missing.
      spacing: metres per pixel, a float or ``(dy, dx)`` (static).
      sigma: smoothing scale in metres. ``method="gaussian"``: the standard deviation of the
        derivative-of-Gaussian kernels; with ``sigma_max`` it may be traced (a JAX scalar: no
        recompile when it changes, and differentiable). ``method="bspline"``: sets the default
        knot spacing, ``2 * sigma`` (static). The default 2 mm resolves wrinkles 1–10 cm wide on
        1–3 mm pixels.
      method: ``"gaussian"`` (corrected Gaussian derivative kernels, REFERENCE §2.3) or
        ``"bspline"`` (exact derivatives of a least-squares cubic B-spline, paper §IV-A).
      knot_spacing: B-spline interior knot spacing in pixels (static); default
        ``max(2, 2 * sigma / spacing)``.
      penalty: B-spline P-spline penalty λ (dimensionless, static).
      valid: optional ``(H, W)`` bool mask of measured pixels; default: the finite pixels.
        Missing pixels are filled for filtering; every output is 0 there and ``valid`` False.
      mode: border mode of the Gaussian filters (``reflect``, ``nearest``, ``mirror``, ``wrap``).
      truncate: Gaussian kernel radius in standard deviations (3.5 drops 0.05 % of the
        kernel's mass; the corrected kernels stay exact on quadratics).
      filled: the caller promises ``height`` is already finite and filled where ``valid`` is
        False (as :attr:`HeightMap.height` is), so the fill is skipped.
      sigma_max: static bound on ``sigma`` (m) that sizes the Gaussian kernels (radius
        ``ceil(truncate * sigma_max / spacing)``); ``sigma`` is clipped to it. None: the
        kernels fit ``sigma`` itself, which must then be a concrete number.

    Returns:
      A :class:`SurfaceCurvatures` with ``(H, W)`` fields in SI units.
    """
    height = jnp.asarray(height)
    if height.ndim != 2:
        raise ValueError(f"height must be a 2-D (H, W) array, got shape {height.shape}; vmap for batches")
    if not jnp.issubdtype(height.dtype, jnp.floating):
        raise TypeError(
            f"height must be float metres, got dtype {height.dtype} (integer depth needs a scale: "
            "use DepthFrame.from_depth(..., depth_scale=0.001) for millimetres)"
        )
    dy, dx = as_spacing(spacing)
    traced = isinstance(sigma, jax.core.Tracer)
    if sigma_max is not None and not (np.isscalar(sigma_max) and np.isfinite(sigma_max) and sigma_max > 0):
        raise ValueError(f"sigma_max must be a positive static float in metres, got {sigma_max!r}")
    if traced and method == "gaussian" and sigma_max is None:
        raise ValueError("a traced sigma needs a static sigma_max (metres) that sizes the Gaussian kernels")
    if traced and method == "bspline" and knot_spacing is None:
        raise ValueError("method='bspline' with a traced sigma needs a static knot_spacing (pixels)")
    if not traced:
        if np.ndim(sigma) != 0 or not (float(sigma) > 0):
            raise ValueError(f"sigma must be a positive scalar in metres, got {sigma!r}")
        if sigma_max is not None and float(sigma) > sigma_max * (1 + 1e-6):
            raise ValueError(f"sigma {float(sigma)!r} m exceeds sigma_max {sigma_max!r} m")
        if sigma_max is None:
            sigma = float(sigma)
    if valid is not None:
        valid = jnp.asarray(valid, bool)
        if valid.shape != height.shape:
            raise ValueError(f"valid has shape {valid.shape}, height has {height.shape}")
    if method not in ("gaussian", "bspline"):
        raise ValueError(f"method must be 'gaussian' or 'bspline', got {method!r}")
    if method == "bspline":
        knot_spacing = float(
            knot_spacing if knot_spacing is not None else max(2.0, 2.0 * float(sigma) / min(dx, dy))
        )
    static_sigma = sigma if (method == "gaussian" and sigma_max is None) else None
    return _curvatures(
        height, valid, None if static_sigma is not None or method == "bspline" else sigma,
        spacing=(dy, dx), sigma=static_sigma, method=method, knot_spacing=knot_spacing,
        penalty=float(penalty), mode=mode, truncate=float(truncate), filled=bool(filled), sigma_max=sigma_max,
    )  # fmt: skip


@functools.partial(
    jax.jit,
    static_argnames=(
        "spacing",
        "sigma",
        "method",
        "knot_spacing",
        "penalty",
        "mode",
        "truncate",
        "filled",
        "sigma_max",
    ),
)
def _curvatures(height, valid, traced_sigma, *, spacing, sigma, method, knot_spacing, penalty, mode, truncate,
                filled, sigma_max) -> SurfaceCurvatures:  # fmt: skip
    """The compiled part of :func:`surface_curvatures` (its arguments checked there): one
    program per shape and static setting, instead of one per operation when called eagerly.
    ``sigma`` is the static smoothing scale of fixed Gaussian kernels, else ``traced_sigma``
    the traced one (kernels sized by ``sigma_max``)."""
    dy, dx = spacing
    finite = jnp.isfinite(height)
    valid = finite if valid is None else (valid & finite)
    z = height if filled else fill_invalid(height, valid)
    # remove the mean height: derivatives ignore it, float32 rounding does not
    n_valid = jnp.maximum(jnp.sum(valid), 1)
    offset = jax.lax.stop_gradient(jnp.sum(jnp.where(valid, z, 0.0)) / n_valid)
    z = z - offset

    if method == "gaussian" and sigma is not None:
        f, fx, fy, fxx, fxy, fyy = gaussian_derivatives(
            z, (sigma / dy, sigma / dx), truncate=truncate, mode=mode
        )
        hx, hy = fx / dx, fy / dy
        hxx, hxy, hyy = fxx / dx**2, fxy / (dx * dy), fyy / dy**2
    elif method == "gaussian":
        s = jnp.clip(jnp.asarray(traced_sigma, z.dtype), 1e-9, sigma_max)
        radius = (kernel_radius(sigma_max / dy, truncate), kernel_radius(sigma_max / dx, truncate))
        f, fx, fy, fxx, fxy, fyy = gaussian_derivatives(
            z, jnp.stack([s / dy, s / dx]), mode=mode, radius=radius
        )
        hx, hy = fx / dx, fy / dy
        hxx, hxy, hyy = fxx / dx**2, fxy / (dx * dy), fyy / dy**2
    else:
        f, hx, hy, hxx, hxy, hyy = bspline_surface(
            z, (dy, dx), knot_spacing=knot_spacing, penalty=penalty, valid=valid
        )

    f = f + offset
    k_max, k_min, mean, gauss, vx, vy = compute_once(curvatures_from_derivatives)(hx, hy, hxx, hxy, hyy)

    def mask(a):
        return jnp.where(valid, a, 0.0)

    return SurfaceCurvatures(
        k_max=mask(k_max),
        k_min=mask(k_min),
        mean=mask(mean),
        gaussian=mask(gauss),
        dir_x=jnp.where(valid, vx, 0.0),
        dir_y=jnp.where(valid, vy, 0.0),
        height=mask(f),
        h_x=mask(hx),
        h_y=mask(hy),
        h_xx=mask(hxx),
        h_xy=mask(hxy),
        h_yy=mask(hyy),
        valid=valid,
        spacing=(dy, dx),
    )
