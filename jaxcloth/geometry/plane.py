"""The table plane of a depth frame: a robust fit (RANSAC, least squares, the lowest dense layer),
and the plane :func:`~jaxcloth.geometry.perceive` uses.

A plane is ``(4,)`` ``(n, d)`` in world coordinates, ``|n| = 1``, ``n·x + d`` the signed distance
of a world point ``x`` (metres), positive on the camera's side.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth.compile_cache import persistent_jit
from jaxcloth.geometry import linalg
from jaxcloth.geometry.frame import DepthFrame
from jaxcloth.geometry.params import PerceptionParams

__all__ = ["fit_table_plane", "orient_plane", "table_plane"]


def orient_plane(plane: jnp.ndarray, cam_centre: jnp.ndarray) -> jnp.ndarray:
    """``plane`` ``(4,)`` normalised and signed so that the world point ``cam_centre`` ``(3,)`` (m)
    lies on its positive side."""
    n = plane[:3]
    scale = jnp.linalg.norm(n)
    plane = plane / jnp.where(scale > 0, scale, 1.0)
    side = plane[:3] @ cam_centre + plane[3]
    return jnp.where(side < 0, -plane, plane)


@persistent_jit(static_argnames=("n_hypotheses", "n_samples", "seed", "refine_iterations"))
def fit_table_plane(
    frame: DepthFrame, *, inlier_threshold: float = 0.01, n_hypotheses: int = 256, n_samples: int = 2048,
    seed: int = 0, refine_iterations: int = 3,
) -> jnp.ndarray:  # fmt: skip
    """Fit the table plane to a single frame robustly (RANSAC, then least squares on inliers).

    Args:
      frame: a single (unbatched) :class:`DepthFrame`.
      inlier_threshold: metres; a point is a RANSAC inlier within this distance of the plane
        (refinements use up to 4× less, one-sided above the plane). 1 cm tolerates Kinect-class
        noise and quantisation; on clean depth use less than the garment's thickness, or flat
        cloth joins the table.
      n_hypotheses: static number of random three-point hypotheses.
      n_samples: static number of pixels used (a regular sub-grid).
      seed: the PRNG seed of the hypotheses (same seed, same plane).
      refine_iterations: static least-squares refinements on the inliers.

    Returns:
      ``(4,)`` world plane ``(n, d)``, ``|n| = 1``, oriented so that the camera has positive height.
    """
    h, w = frame.shape
    stride = max(1, int(math.ceil(math.sqrt(h * w / n_samples))))
    v, u = jnp.meshgrid(
        jnp.arange(0, h, stride, dtype=jnp.float32),
        jnp.arange(0, w, stride, dtype=jnp.float32),
        indexing="ij",
    )
    dep = frame.depth[::stride, ::stride]
    rays = jnp.stack([u.reshape(-1), v.reshape(-1), jnp.ones(u.size)], -1) @ linalg.inv3(frame.K).T
    pc = rays * dep.reshape(-1, 1)
    pts = pc @ frame.T_world_cam[:3, :3].T + frame.T_world_cam[:3, 3]
    ok = frame.valid[::stride, ::stride].reshape(-1)
    # centre for conditioning
    weight = ok.astype(jnp.float32)
    centre = jnp.sum(pts * weight[:, None], 0) / jnp.maximum(weight.sum(), 1.0)
    p = jnp.where(ok[:, None], pts - centre, 0.0)
    key = jax.random.PRNGKey(seed)
    prob = weight / jnp.maximum(weight.sum(), 1.0)
    idx = jax.random.choice(key, p.shape[0], (n_hypotheses, 3), replace=True, p=prob)
    a, b, c = p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]]
    n = jnp.cross(b - a, c - a)
    nn = jnp.linalg.norm(n, axis=-1, keepdims=True)
    good = nn[:, 0] > 1e-9
    n = n / jnp.where(nn > 1e-9, nn, 1.0)
    d = -jnp.sum(n * a, -1)
    # orient every hypothesis towards the camera, then score: inliers minus twice the points
    # lying just below it (up to 10 cm). The table is the lowest large plane: flat cloth on it
    # has more inliers but the table lies just below it; a floor 70 cm down does not count.
    cam = frame.T_world_cam[:3, 3] - centre
    flip = (n @ cam + d) < 0
    n = jnp.where(flip[:, None], -n, n)
    d = jnp.where(flip, -d, d)
    # (N, n_hyp) signed distances, positive towards the camera (component-wise: XLA:CPU is
    # slow at matmuls that contract an axis of 3)
    signed = p[:, 0:1] * n[:, 0] + p[:, 1:2] * n[:, 1] + p[:, 2:3] * n[:, 2] + d
    inliers = jnp.sum((jnp.abs(signed) < inlier_threshold) & ok[:, None], axis=0)
    below = jnp.sum((signed <= -inlier_threshold) & (signed > -0.1) & ok[:, None], axis=0)
    score = jnp.where(good, inliers - 2 * below, jnp.iinfo(jnp.int32).min)
    best = jnp.argmax(score)
    n_best, d_best = n[best], d[best]
    # shrink the band while refining (down to a quarter, >= 1 mm) and make it one-sided above
    # the plane: cloth lying close to the table would bias a symmetric band upwards
    for i in range(refine_iterations):
        thr = jnp.maximum(inlier_threshold / 2 ** min(i, 2), jnp.minimum(inlier_threshold, 0.001))
        r = p @ n_best + d_best
        inl = ok & (r > -thr) & (r < (thr if i == 0 else thr / 2))
        wi = inl.astype(jnp.float32)
        cw = jnp.sum(p * wi[:, None], 0) / jnp.maximum(wi.sum(), 1.0)
        q = (p - cw) * wi[:, None]
        cov = q.T @ q
        n_new = linalg.min_eigenvector3(cov)
        n_new = jnp.where(n_new @ n_best < 0, -n_new, n_new)
        enough = wi.sum() >= 3
        n_best = jnp.where(enough, n_new, n_best)
        d_best = jnp.where(enough, -n_new @ cw, d_best)
    # The lowest dense layer is the table: cloth lying flat on it forms a second layer a few
    # millimetres up that a band as wide as the sensor noise cannot tell apart. Histogram the
    # residuals, take the lowest local maximum holding at least 30 % of the highest, and move
    # the plane onto it (a single noise mode is its own lowest peak: no bias).
    nb = 48
    r = p @ n_best + d_best
    in_band = ok & (jnp.abs(r) < inlier_threshold)
    bw = 2 * inlier_threshold / nb
    bins = jnp.clip(((r + inlier_threshold) / bw).astype(jnp.int32), 0, nb - 1)
    hist = jax.ops.segment_sum(in_band.astype(jnp.float32), bins, num_segments=nb)
    hs = jnp.convolve(jnp.pad(hist, 1), jnp.array([1.0, 2.0, 1.0]), mode="valid") / 4
    peak = (hs >= jnp.roll(hs, 1).at[0].set(-1.0)) & (hs >= jnp.roll(hs, -1).at[-1].set(-1.0))
    peak = peak & (hs >= 0.3 * jnp.max(hs)) & (hs > 0)
    low = jnp.argmax(peak)
    mode = -inlier_threshold + (low + 0.5) * bw
    near = in_band & (jnp.abs(r - mode) <= 1.5 * bw)
    shift = jnp.sum(jnp.where(near, r, 0.0)) / jnp.maximum(jnp.sum(near), 1)
    d_best = jnp.where(jnp.any(peak) & (jnp.sum(near) >= 3), d_best - shift, d_best)
    # back_project gives world points: undo the centring only
    d_w = d_best - n_best @ centre
    return orient_plane(jnp.concatenate([n_best, d_w[None]]), frame.T_world_cam[:3, 3])


def table_plane(frame: DepthFrame, params: PerceptionParams | None = None) -> jnp.ndarray:
    """The ``(4,)`` world table plane :func:`~jaxcloth.geometry.perceive` uses for a single concrete
    frame: ``params.plane`` if given, else :func:`fit_table_plane` (jit-compiled once per frame
    shape)."""
    params = PerceptionParams() if params is None else params
    if params.plane is not None:
        return jnp.asarray(params.plane, jnp.float32)
    return fit_table_plane(frame, inlier_threshold=np.float32(params.plane_threshold))
