"""Calibration of a sensor's perception parameters by their own gradients against the truth.

``calibrate(data, params)`` fits the array leaves :data:`CALIBRATED` of
:class:`~jaxcloth.geometry.PerceptionParams` to frames with known truth
(:mod:`envs.calibration_data`) by minimising :func:`jaxcloth.geometry.calibration_loss`:
``scipy.optimize.minimize`` (L-BFGS-B, bounds :data:`BOUNDS`, each within
:meth:`PerceptionParams.leaf_range`) on ``jax.value_and_grad`` of the loss, with every parameter
scaled to ``[0, 1]`` over its bounds. The loss holds fixed what the gradient does not reach (the
hard pipeline's points, triplets, matches and ``G − E``); so the fit runs in **rounds**: each
perceives the frames with the hard pipeline at the current parameters, builds the loss's batch
(:func:`envs.calibration_truth.loss_batch`), and runs L-BFGS-B from there. ``sigma`` is
bounded by one static kernel bound, :data:`SIGMA_MAX`, so that no round recompiles. The
frames' truth and the loss's fixed inputs are :mod:`envs.calibration_truth`; the hard and soft
scores of a result, :mod:`envs.calibration_scores`.
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.calibration_truth import FrameTruths, loss_batch
from jaxcloth.geometry import perceive_batch
from jaxcloth.geometry.calibration_loss import calibration_loss
from jaxcloth.geometry.params import PerceptionParams, sigma_ladder

__all__ = ["CALIBRATED", "BOUNDS", "SIGMA_MAX", "fitted_names", "unit_params", "unit_vector", "calibrate"]

#: the leaves calibrated, each with its bounds (units: sigma, heights, distances m; curvatures 1/m)
BOUNDS = dict(
    sigma=(0.002, 0.016),
    min_k_max=(0.1, 20.0),
    plane_eps=(0.05, 5.0),
    garment_height=(0.0005, 0.01),
    garment_noise_factor=(1.0, 8.0),
    coeff_spring=(0.1, 6.0),
    halt_distance=(0.002, 0.01),
)
CALIBRATED = tuple(BOUNDS)
#: the kernels' static bound for every round (a step of :func:`sigma_ladder`; the episodes' own
#: bound for every sensor, so that the rounds' hard perception reuses their compiled program)
SIGMA_MAX = sigma_ladder(BOUNDS["sigma"][1])


def _check_bounds():
    for name, (lo, hi) in BOUNDS.items():
        a, b = PerceptionParams.leaf_range(name)
        assert a <= lo < hi <= b, name


_check_bounds()


def fitted_names(keep=()) -> tuple[str, ...]:
    """The names of :data:`CALIBRATED` that a fit keeping ``keep`` changes; raises
    ``ValueError`` ("NAME: not a calibrated parameter (…)") for a name that is not one."""
    unknown = sorted(set(keep) - set(CALIBRATED))
    if unknown:
        raise ValueError(f"{unknown[0]}: not a calibrated parameter ({', '.join(CALIBRATED)})")
    return tuple(n for n in CALIBRATED if n not in keep)


def unit_params(base: PerceptionParams, x, names=CALIBRATED) -> PerceptionParams:
    """``base`` with ``names`` set from ``x`` in ``[0, 1]`` each (0: the low bound of
    :data:`BOUNDS`, 1: the high; traced ``x`` stays traced)."""
    lo = np.array([BOUNDS[n][0] for n in names])
    hi = np.array([BOUNDS[n][1] for n in names])
    vals = lo + jnp.clip(x, 0.0, 1.0) * (hi - lo)
    return base.replace(**{n: vals[j] for j, n in enumerate(names)}, sigma_max=base.sigma_max)


def unit_vector(params: PerceptionParams, names=CALIBRATED) -> np.ndarray:
    """``params``' ``names`` as a point of ``[0, 1]`` each over :data:`BOUNDS` (clipped)."""
    out = []
    for n in names:
        lo, hi = BOUNDS[n]
        out.append(np.clip((float(getattr(params, n)) - lo) / (hi - lo), 0.0, 1.0))
    return np.array(out)


@functools.partial(jax.jit, static_argnames=("names", "spacing", "weights"))
def _value_grad(x, batch, base, names, spacing, weights):
    """The loss, its terms and its gradient in the unit box ``x`` of ``names``: one compiled
    program for every round (the batch is an argument of fixed shapes, not a constant)."""

    def f(x):
        w = None if weights is None else dict(weights)
        return calibration_loss(unit_params(base, x, names), batch, spacing, weights=w)

    (loss, terms), g = jax.value_and_grad(f, has_aux=True)(x)
    return loss, terms, g


def calibrate(
    data,
    params: PerceptionParams,
    scene,
    *,
    rounds: int = 3,
    maxiter: int = 15,
    reference_sigma: float | None = None,
    weights=None,
    keep=(),
    progress=None,
):
    """Fit :data:`CALIBRATED` of ``params`` to ``data`` (module docstring).

    Args:
      data: :class:`envs.calibration_data.CalibrationData` of one sensor.
      params: the starting parameters (with the grid's static ``spacing`` and ``shape``).
      scene: the scene whose mesh ``data.vertices`` are.
      rounds: hard-pipeline rounds; maxiter: L-BFGS-B iterations per round.
      reference_sigma: a fixed scale (m) for the truth's curvature; None (the default): the
        truth at the parameters' own sigma.
      weights: terms' weights replacing :data:`jaxcloth.geometry.calibration_loss.WEIGHTS`.
      keep: names of :data:`CALIBRATED` held at ``params``' values (e.g. ``coeff_spring``, a
        policy gain as much as a measurement's scale).
      progress: optional callable ``(round, evaluation, loss)`` called after each evaluation.

    Returns:
      dict with ``params`` (the calibrated :class:`PerceptionParams`), ``curve`` (one row per
      loss evaluation: round, loss, terms, seconds), ``rounds`` (per round: the start and end loss
      and the parameters), ``truth`` (for :func:`hard_scores` and :func:`soft_scores`).
    """
    from scipy.optimize import minimize

    names = fitted_names(keep)
    params = params.replace(sigma_max=SIGMA_MAX)
    t0 = time.perf_counter()
    feats = perceive_batch(data.frames, params)
    truth = FrameTruths(data, feats.height_map, scene, reference_sigma)
    spacing = truth.loss_spacing
    curve, summary = [], []
    x = unit_vector(params, names)
    w_items = None if weights is None else tuple(sorted(weights.items()))
    for r in range(rounds):
        if r:
            feats = perceive_batch(data.frames, params)
        batch = loss_batch(data, feats, params, truth)

        def fun(x, r=r, batch=batch, base=params):
            loss, terms, g = _value_grad(jnp.asarray(x, jnp.float32), batch, base, names, spacing, w_items)
            row = dict(
                round=r,
                loss=float(loss),
                terms={k: float(v) for k, v in terms.items()},
                seconds=round(time.perf_counter() - t0, 2),
            )
            curve.append(row)
            if progress is not None:
                progress(r, len(curve), row["loss"])
            return float(loss), np.asarray(g, np.float64)

        start_loss = fun(x)[0]
        res = minimize(
            fun, x, jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * len(x), options=dict(maxiter=maxiter)
        )
        x = np.asarray(res.x)
        params = unit_params(params, jnp.asarray(x, jnp.float32), names)
        params = params.replace(**{n: float(getattr(params, n)) for n in CALIBRATED}, sigma_max=SIGMA_MAX)
        summary.append(
            dict(
                round=r,
                start_loss=start_loss,
                end_loss=float(res.fun),
                iterations=int(res.nit),
                params={n: float(getattr(params, n)) for n in CALIBRATED},
            )
        )
    return dict(params=params, curve=curve, rounds=summary, truth=truth, seconds=time.perf_counter() - t0)
