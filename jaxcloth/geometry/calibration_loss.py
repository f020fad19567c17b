"""A differentiable loss of the perception against the truth, over a batch of frames.

``calibration_loss(params, batch, spacing)`` scores :class:`~jaxcloth.geometry.PerceptionParams`
on frames whose truth is known (a simulator's mesh, :mod:`envs.frame_truth`). The frames' height
maps are fixed inputs (:class:`CalibrationBatch`); every term is a smooth function of the
parameters through the stages the gradient reaches:

* ``height``: the smoothed height (the curvatures' surface at ``sigma``) against the true
  height, squared error summed over the measured cells of the true garment over the true
  height's own (above the garment's lowest cell);
* ``curvature``: ``k_max`` at ``sigma`` against the true surface's ``k_max`` at the same
  ``sigma`` (or at the fixed reference scale a batch was built with), relative mean square over
  the true garment: what the sensor's noise does to the curvature at the perception's scale;
  the scale itself is left to the detection terms (a larger sigma quiets the noise, until the
  crests it must find fade);
* ``ridge``: the shape types softened: a cell's soft ridge membership is
  ``σ((S − 3/8)/T_S) σ((5/8 − S)/T_S) σ((C − plane_eps)/T_C) σ((k_max − min_k_max)/T_K)``
  (shape index ``S``, curvedness ``C``; the hard ridge type is ``S`` in ``[3/8, 5/8)`` with
  ``C ≥ plane_eps`` and the ridge threshold ``k_max ≥ min_k_max``); the term is the mean
  ``−log`` of the largest membership across each placed crest sample (taken in logs, so that a
  threshold far from the crest still has a gradient; soft detection of the
  placed wrinkles) plus the mean membership over truly flat garment cells (false ridges);
* ``triplet_height``: the triplets' heights on the smoothed surface (the ridge point less the
  mean of its two contour points, at the hard pipeline's positions) against the same on the true
  height map, mean squared relative error (over at least 1 mm);
* ``pull``: the pull ``coeff_spring (G − E)`` of each detected wrinkle (``G − E`` from the hard
  pipeline) against the true excess length across it, mean ``log²`` of their ratio;
* ``halt``: the soft halt ``σ((halt_distance − max_pull)/T_H)`` against whether the cloth is
  truly flat, binary cross-entropy;
* ``mask``: one minus the soft IoU of the garment threshold's soft mask
  ``σ((tested − threshold)/T_M)`` (:func:`~jaxcloth.geometry.garment_threshold`) with the true
  garment mask.

What the gradient does not reach is held fixed by the batch and refreshed by the caller between
rounds: which points are ridge points, which triplets and contour points the hard pipeline
found, which detected wrinkle matches which truth (discrete choices, zero gradient), and the
triplets' widths and ``G − E`` (measured on the raw height between those contour points).

Temperatures (:data:`TEMPERATURES`, stated in each threshold's unit) are fixed; a caller checks
the soft terms against the hard pipeline's results at the end.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxcloth.geometry.curvature import curvatures_from_derivatives
from jaxcloth.geometry.filters import gaussian_derivatives_banded, kernel_radius
from jaxcloth.geometry.params import PerceptionParams
from jaxcloth.geometry.triplets import bilinear

__all__ = [
    "TEMPERATURES",
    "TERMS",
    "WEIGHTS",
    "CalibrationBatch",
    "calibration_loss",
    "log_soft_ridge",
    "soft_ridge",
    "smoothed_surface",
]

#: the soft thresholds' temperatures: shape index (dimensionless), curvedness and ``k_max``
#: (1/m), the garment mask's height and the halting distance (m)
TEMPERATURES = dict(shape_index=0.05, curvedness=0.25, k_max=0.5, mask=0.00025, halt=0.0005)

#: the loss's terms, in the order of :func:`calibration_loss`'s ``terms``
TERMS = ("height", "curvature", "ridge", "triplet_height", "pull", "halt", "mask")

_RIDGE_S = (0.375, 0.625)  # the ridge type's shape-index interval
_TINY = 1e-6  # 1/m
_MIN_TRIPLET_HEIGHT = 0.001  # m: relative triplet-height errors are taken over at least this
#: the terms' default weights: the smoothed surface's own errors (height, triplet heights) are
#: measured on a surface the hard pipeline uses for its curvatures only, so they weigh less
WEIGHTS = dict(height=0.1, curvature=1.0, ridge=1.0, triplet_height=0.1, pull=1.0, halt=1.0, mask=1.0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CalibrationBatch:
    """Fixed inputs of :func:`calibration_loss` for ``B`` frames (leading axis B on every leaf).

    Attributes:
      height, valid: ``(B, H, W)`` the perception's height map (m, filled) and measured cells.
      tested, level, spread: the garment threshold's inputs: ``(B, H, W)`` the height it tests
        (m), and ``(B,)`` the table level and its spread (m).
      true_height: ``(B, H, W)`` the true height above the table, m (0 off the cloth).
      true_mask: ``(B, H, W)`` bool, the true garment.
      true_k_max: ``(B, H, W)`` the true surface's ``k_max`` at a fixed reference scale, 1/m,
        or None: the loss smooths ``true_height`` at the parameters' own sigma.
      flat_cells: ``(B, H, W)`` bool, true garment cells far from any wrinkle (false ridges).
      crest_rc: ``(B, C, 2)`` grid ``(row, col)`` on placed crest lines; ``crest_step``
        ``(B, 2)`` one cell across them ``(row, col)``; ``crest_w`` ``(B, C)`` weights (0: none).
      trip_rc: ``(B, T, 3, 2)`` the hard triplets (ridge, left, right) ``(row, col)``;
        ``trip_w`` ``(B, T)`` weights (0: none).
      wrinkle_ge: ``(B, K)`` detected wrinkles' ``G − E`` (m); ``wrinkle_excess`` ``(B, K)``
        the true excess across each (m); ``wrinkle_w`` ``(B, K)`` weights.
      max_ge: ``(B,)`` the largest detected ``G − E`` (m, 0 with none).
      truly_flat: ``(B,)`` float 1/0; ``halt_w`` ``(B,)`` weights.
    """

    height: jnp.ndarray
    valid: jnp.ndarray
    tested: jnp.ndarray
    level: jnp.ndarray
    spread: jnp.ndarray
    true_height: jnp.ndarray
    true_mask: jnp.ndarray
    true_k_max: jnp.ndarray | None
    flat_cells: jnp.ndarray
    crest_rc: jnp.ndarray
    crest_step: jnp.ndarray
    crest_w: jnp.ndarray
    trip_rc: jnp.ndarray
    trip_w: jnp.ndarray
    wrinkle_ge: jnp.ndarray
    wrinkle_excess: jnp.ndarray
    wrinkle_w: jnp.ndarray
    max_ge: jnp.ndarray
    truly_flat: jnp.ndarray
    halt_w: jnp.ndarray


def soft_ridge(k_max, k_min, params: PerceptionParams, temperatures=None):
    """Soft ridge membership in ``[0, 1]`` of cells with principal curvatures ``k_max``, ``k_min``
    (1/m; module docstring), under ``params``' ``plane_eps`` and ``min_k_max``."""
    return jnp.exp(log_soft_ridge(k_max, k_min, params, temperatures))


def log_soft_ridge(k_max, k_min, params: PerceptionParams, temperatures=None):
    """The log of :func:`soft_ridge`, computed as a sum of log-sigmoids: finite, with a gradient,
    however far a threshold lies from the curvatures (the membership itself underflows)."""
    t = TEMPERATURES if temperatures is None else temperatures
    # the shape index and curvedness with their gradients kept finite where both curvatures are 0
    s = (2 / jnp.pi) * jnp.arctan2(k_max + k_min, k_max - k_min + _TINY)
    c = jnp.sqrt((k_max**2 + k_min**2) / 2 + _TINY**2)
    lo, hi = _RIDGE_S
    ls = jax.nn.log_sigmoid
    return (
        ls((s - lo) / t["shape_index"])
        + ls((hi - s) / t["shape_index"])
        + ls((c - params.plane_eps) / t["curvedness"])
        + ls((k_max - params.min_k_max) / t["k_max"])
    )


def smoothed_surface(height, valid, spacing, sigma, sigma_max: float, truncate: float = 3.5):
    """``(height, k_max, k_min)``, each ``(H, W)``: what :func:`~jaxcloth.geometry.surface_curvatures`
    gives a filled height map (m) at a traced ``sigma`` (m, clipped to the static ``sigma_max``,
    kernels of ``truncate sigma_max``), by :func:`~jaxcloth.geometry.filters.gaussian_derivatives_banded`
    (the same kernels as matrices: cheap to differentiate). Invalid cells are 0, as there."""
    dy, dx = spacing
    offset = jax.lax.stop_gradient(jnp.sum(jnp.where(valid, height, 0.0)) / jnp.maximum(jnp.sum(valid), 1))
    s = jnp.clip(sigma, 1e-9, sigma_max)
    radius = (kernel_radius(sigma_max / dy, truncate), kernel_radius(sigma_max / dx, truncate))
    f, fx, fy, fxx, fxy, fyy = gaussian_derivatives_banded(
        height - offset, jnp.stack([s / dy, s / dx]), radius
    )
    k_max, k_min, *_ = curvatures_from_derivatives(
        fx / dx, fy / dy, fxx / dx**2, fxy / (dx * dy), fyy / dy**2
    )
    return (jnp.where(valid, f + offset, 0.0), jnp.where(valid, k_max, 0.0), jnp.where(valid, k_min, 0.0))


def _wmean(x, w):
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1e-9)


def _frame_terms(params: PerceptionParams, b: CalibrationBatch, spacing, sigma_max, temperatures):
    t = TEMPERATURES if temperatures is None else temperatures
    sigma = jnp.minimum(params.sigma, sigma_max)
    smooth, k_max, k_min = smoothed_surface(b.height, b.valid, spacing, sigma, sigma_max)
    garment = (b.true_mask & b.valid).astype(jnp.float32)
    n_g = jnp.maximum(garment.sum(), 1.0)
    raised = b.true_height - jnp.min(jnp.where(b.true_mask, b.true_height, jnp.inf))
    h_scale = jnp.maximum(jnp.sum(raised**2 * garment), 1e-12)
    height = jnp.sum((smooth - b.true_height) ** 2 * garment) / h_scale
    if b.true_k_max is None:
        _, true_k, _ = smoothed_surface(b.true_height, jnp.ones_like(b.valid), spacing, sigma, sigma_max)
    else:
        true_k = b.true_k_max
    k_scale = jnp.maximum(jnp.sum(true_k**2 * garment) / n_g, 1e-6)
    curvature = jnp.sum((k_max - true_k) ** 2 * garment) / n_g / k_scale

    log_ridge = log_soft_ridge(k_max, k_min, params, t)
    ridge = jnp.exp(log_ridge)
    # the largest membership across each crest sample, over ±3 cells, in logs (a threshold far
    # above the crest still has a gradient)
    offs = jnp.arange(-3, 4, dtype=jnp.float32)
    pts = b.crest_rc[:, None, :] + offs[None, :, None] * b.crest_step[None, None, :]
    on_crest = bilinear(log_ridge, pts[..., 0], pts[..., 1]).max(-1)
    detect = _wmean(-on_crest, b.crest_w)
    flat = b.flat_cells.astype(jnp.float32)
    false = jnp.sum(ridge * flat) / jnp.maximum(flat.sum(), 1.0)
    ridge_term = jnp.where(b.crest_w.sum() > 0, detect, 0.0) + false

    def tri_height(z):
        r, left, right = (b.trip_rc[:, i] for i in range(3))
        s = lambda p: bilinear(z, p[:, 0], p[:, 1])  # noqa: E731
        return s(r) - 0.5 * (s(left) + s(right))

    true_trip = tri_height(b.true_height)
    d_trip = (tri_height(smooth) - true_trip) / jnp.maximum(jnp.abs(true_trip), _MIN_TRIPLET_HEIGHT)
    triplet_height = _wmean(d_trip**2, b.trip_w)

    pull = params.coeff_spring * b.wrinkle_ge
    ratio = jnp.log(jnp.maximum(pull, 1e-5) / jnp.maximum(b.wrinkle_excess, 1e-3))
    pull_term = _wmean(ratio**2, b.wrinkle_w)

    p_halt = jax.nn.sigmoid((params.halt_distance - params.coeff_spring * b.max_ge) / t["halt"])
    p_halt = jnp.clip(p_halt, 1e-6, 1 - 1e-6)
    halt = -(b.truly_flat * jnp.log(p_halt) + (1 - b.truly_flat) * jnp.log1p(-p_halt))

    thr = b.level + jnp.maximum(params.garment_height, params.garment_noise_factor * b.spread)
    soft = jax.nn.sigmoid((b.tested - thr) / t["mask"]) * b.valid
    truth = b.true_mask.astype(jnp.float32)
    inter = jnp.sum(soft * truth)
    mask = 1.0 - inter / jnp.maximum(jnp.sum(soft + truth - soft * truth), 1.0)
    return dict(
        height=height,
        curvature=curvature,
        ridge=ridge_term,
        triplet_height=triplet_height,
        pull=pull_term,
        halt=halt,
        mask=mask,
    ), dict(
        trip=b.trip_w.sum() > 0,
        pull=b.wrinkle_w.sum() > 0,
        halt=b.halt_w,
    )


def calibration_loss(
    params: PerceptionParams, batch: CalibrationBatch, spacing, *, weights=None, temperatures=None
):
    """The loss of ``params`` on ``batch`` (module docstring), and its terms.

    Args:
      params: :class:`PerceptionParams`; its array leaves may be traced (``jax.grad``). Its
        static ``sigma_max`` bounds ``sigma`` (``sigma`` is clipped to it).
      batch: :class:`CalibrationBatch` of ``B`` frames.
      spacing: the grid's ``(dy, dx)`` m per cell (static).
      weights: optional dict of terms' weights replacing those of :data:`WEIGHTS`.
      temperatures: optional replacement of :data:`TEMPERATURES`.

    Returns:
      ``(loss, terms)``: the weighted sum of the terms' batch means (a scalar) and a dict of
      each term's batch mean. Terms without data in the batch (no crests, no triplets, no
      wrinkles) average over the frames that have them.
    """
    if params.sigma_max is None:
        raise ValueError("calibration_loss needs params.sigma_max (the largest sigma, m)")
    spacing = tuple(float(s) for s in spacing)
    # one frame at a time (lax.map): a batch's intermediates at once would be B times larger
    terms, has = jax.lax.map(
        lambda b: _frame_terms(params, b, spacing, params.sigma_max, temperatures), batch
    )
    frames = jnp.ones(batch.height.shape[0])
    use = dict(triplet_height=has["trip"], pull=has["pull"], halt=has["halt"])
    means = {k: _wmean(v, use.get(k, frames).astype(jnp.float32)) for k, v in terms.items()}
    w = WEIGHTS | (weights or {})
    total = sum(w[k] * means[k] for k in TERMS)
    return total, means
