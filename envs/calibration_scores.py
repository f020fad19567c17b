"""The hard pipeline's and the soft loss's scores of parameters on calibration frames.

:func:`hard_scores`: placed wrinkles found (recall, precision, the pull against the true excess,
:mod:`envs.perception_scores`), the garment mask's IoU with the true mask, and the halting
decision against the cloth's true flatness (premature halts: halting on cloth not truly flat;
missed: not halting on cloth that is). :func:`soft_scores`: the same quantities from the loss's
soft stages (:mod:`jaxcloth.geometry.calibration_loss`), to check the one against the other.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.calibration_truth import MIN_EXCESS, FrameTruths, loss_batch, wrinkle_excesses
from envs.frame_truth import cross_excess
from envs.perception_scores import found_wrinkles, summarise
from jaxcloth.geometry import perceive_batch
from jaxcloth.geometry.calibration_loss import (
    TEMPERATURES,
    TERMS,
    calibration_loss,
    smoothed_surface,
    soft_ridge,
)
from jaxcloth.geometry.params import PerceptionParams

__all__ = ["placed_truth", "hard_scores", "soft_scores"]


def placed_truth(data, truth: FrameTruths, i: int, *, width=None, excess=None) -> dict:
    """The truth of placed frame ``i`` for :func:`envs.perception_scores.summarise`: the crest
    segment (±0.2 m along the placed line), direction, half the crest's settled height, the
    width (default: the true profile's half width at the crest's centre), ``excess`` (default
    half the true excess) and ``pull_excess``: the true excess across the crest (from the mesh:
    :func:`~envs.frame_truth.cross_excess`, the median over the crest's central samples)."""
    rc, across, _ = truth.crest[i]
    d = np.array([np.cos(data.angle[i]), np.sin(data.angle[i])])
    mid = rc[len(rc) // 2 - 4 : len(rc) // 2 + 4]
    ex = np.array([cross_excess(truth.height[i], truth.spacing, p, across, rest=data.rest) for p in mid])
    crest_h = float(truth.height[i].max() - data.rest)
    e = float(np.median(ex[:, 0]))
    return dict(
        ends=np.stack([data.centre[i] - 0.2 * d, data.centre[i] + 0.2 * d]),
        direction=float(data.angle[i]),
        height=crest_h / 2,
        width=float(np.median(ex[:, 1])) / 2 if width is None else width,
        excess=e / 2 if excess is None else excess,
        pull_excess=e,
    )


def hard_scores(data, params: PerceptionParams, truth: FrameTruths, feats=None, excess=None) -> dict:
    """The hard pipeline's scores of ``params`` on ``data`` (module docstring); ``feats`` its
    features there and ``excess`` their :func:`~envs.calibration_truth.wrinkle_excesses`, if
    already computed."""
    feats = perceive_batch(data.frames, params) if feats is None else feats
    excess = wrinkle_excesses(data, feats, truth) if excess is None else excess
    cases, ious, halts, pull_err = [], [], [], []
    cs = float(params.coeff_spring)
    for i in range(len(data)):
        fi = jax.tree.map(lambda x, i=i: x[i], feats)
        g, t = np.asarray(fi.garment), truth.mask[i]
        ious.append((g & t).sum() / max((g | t).sum(), 1))
        halts.append(bool(fi.halt))
        k_valid, ex = excess[i]
        pulls = np.asarray(fi.wrinkles.pull_distance)[k_valid]
        ok = np.isfinite(ex) & (ex >= MIN_EXCESS)
        pull_err += list(np.abs(pulls[ok] - ex[ok]) / ex[ok])
        if data.placed[i]:
            cases.append(([placed_truth(data, truth, i)], found_wrinkles(fi, cs)))
    halts = np.asarray(halts)
    flat = np.asarray(data.truly_flat, bool)
    out = dict(
        mask_iou=float(np.mean(ious)),
        halts=float(halts.mean()),
        premature_halts=float((halts & ~flat).sum() / max((~flat).sum(), 1)),
        missed_halts=float((~halts & flat).sum() / max(flat.sum(), 1)),
        truly_flat_frames=int(flat.sum()),
        pull_vs_excess_median=float(np.median(pull_err)) if pull_err else None,
    )
    if cases:
        s = summarise(cases)
        out.update(
            placed_recall=s["recall"],
            placed_precision=s["precision"],
            placed_pull_rel_median=s["pull_rel_median"],
            placed_direction_deg_median=s["direction_deg_median"],
        )
    return out


def soft_scores(data, params: PerceptionParams, truth: FrameTruths, feats=None, excess=None) -> dict:
    """The loss's soft stages at ``params`` on ``data``: the soft mask's IoU, the soft halt's mean
    and the crest samples' soft ridge membership (mean of the largest across each), to compare
    with :func:`hard_scores` (``feats``, ``excess``: as there)."""
    feats = perceive_batch(data.frames, params) if feats is None else feats
    batch = loss_batch(data, feats, params, truth, excess)
    loss, terms = jax.jit(calibration_loss, static_argnums=2)(params, batch, truth.loss_spacing)
    hard_halt = np.asarray(feats.halt, float)
    ge = np.asarray(batch.max_ge)
    p_halt = jax.nn.sigmoid(
        (float(params.halt_distance) - float(params.coeff_spring) * ge) / TEMPERATURES["halt"]
    )
    return dict(
        loss=float(loss),
        terms={k: float(terms[k]) for k in TERMS},
        soft_mask_iou=1.0 - float(terms["mask"]),
        soft_halts=float(np.mean(p_halt)),
        hard_halts=float(hard_halt.mean()),
    ) | _soft_crest(batch, params, truth.loss_spacing)


def _soft_crest(batch, params, spacing) -> dict:
    from jaxcloth.geometry.triplets import bilinear

    w = np.asarray(batch.crest_w)
    if w.sum() == 0:
        return {}

    @jax.jit
    def membership(h, valid, rc, step, params):
        _, k_max, k_min = smoothed_surface(h, valid, spacing, params.sigma, params.sigma_max)
        r = soft_ridge(k_max, k_min, params)
        offs = jnp.arange(-3, 4, dtype=jnp.float32)
        pts = rc[:, None] + offs[None, :, None] * step[None, None]
        return bilinear(r, pts[..., 0], pts[..., 1]).max(-1)

    vals = []
    for i in np.flatnonzero(w.sum(1) > 0):
        args = (batch.height[i], batch.valid[i], batch.crest_rc[i], batch.crest_step[i])
        m = np.asarray(membership(*args, params))
        vals.append(float((m * w[i]).sum() / w[i].sum()))
    return dict(soft_crest_membership=float(np.mean(vals)))
