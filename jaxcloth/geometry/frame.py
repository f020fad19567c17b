"""Depth frames and table-relative height maps.

A :class:`DepthFrame` is what a depth sensor gives: depth along the optical axis in metres on the
image grid, a validity mask, the pinhole intrinsics ``K`` and the camera pose ``T_world_cam``
(camera → world, OpenCV camera axes: x right, y down, z forward). Pixel ``(row v, column u)`` has its
centre at image coordinates ``(u, v)``.

:func:`height_map` turns a frame into a :class:`HeightMap`: the signed distance to the table plane,
positive towards the camera, **resampled orthographically** onto a regular grid in the table
plane with metric spacing. The grid's columns follow the camera's x axis projected onto the table
and its rows the camera's y axis, and by default it has the image's shape with cell
``(cy, cx)`` under the principal point and spacing ``(Z/fy, Z/fx)`` (``Z`` the distance along the
principal ray to the table): for a camera looking straight down, cell ``(i, j)`` lies under pixel
``(i, j)``. Each cell's height is found by a fixed-point iteration along the plane normal
(project, sample the depth bilinearly, back-project), so tilted cameras and tall folds are handled
exactly; cells in occlusion shadows or outside the image are invalid. Invalid cells are filled
(normalised convolution) so filters can run, and ``valid`` marks them in every output.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth.compile_cache import persistent_jit
from jaxcloth.geometry import linalg
from jaxcloth.geometry.filters import fill_invalid, pair_table

__all__ = [
    "DepthFrame",
    "HeightMap",
    "height_map",
    "fit_table_plane",
    "intrinsics_matrix",
    "default_grid_spacing",
    "back_project",
]


def _concrete(x) -> bool:
    if isinstance(x, (np.ndarray, np.generic)):
        return True
    return isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Pinhole intrinsics ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (pixels) as float64 (3, 3)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DepthFrame:
    """One depth image with its camera (a frozen pytree; leading batch axes are allowed).

    Attributes:
      depth: ``(..., H, W)`` float depth along the optical axis, metres; any value where invalid.
      valid: ``(..., H, W)`` bool, True where the depth is a measurement.
      K: ``(..., 3, 3)`` pinhole intrinsics, pixels.
      T_world_cam: ``(..., 4, 4)`` camera-to-world rigid transform, metres.

    Constructed with concrete arrays, the frame is validated (ranks, shapes, dtypes, finite K with
    positive focal lengths, a rigid pose, at least one valid pixel) and raises ``ValueError`` or
    ``TypeError`` naming the problem. Under ``jit``/``vmap`` tracing no check runs. Prefer
    :meth:`from_depth`, which also builds the mask from missing depth (NaN, inf, 0).
    """

    depth: jnp.ndarray
    valid: jnp.ndarray
    K: jnp.ndarray
    T_world_cam: jnp.ndarray

    def __post_init__(self):
        leaves = (self.depth, self.valid, self.K, self.T_world_cam)
        if all(_concrete(x) for x in leaves):
            _validate_frame(*(np.asarray(x) for x in leaves))

    @property
    def shape(self) -> tuple[int, int]:
        """Image ``(H, W)``."""
        return tuple(self.depth.shape[-2:])

    @classmethod
    def from_depth(
        cls,
        depth,
        K,
        T_world_cam=None,
        *,
        depth_scale: float | None = None,
        valid=None,
    ) -> DepthFrame:
        """Validated frame from a depth image.

        Args:
          depth: ``(H, W)`` depth. Float: metres (or units of ``depth_scale``); integer (e.g. a
            16-bit PNG in millimetres): ``depth_scale`` is required.
          K: ``(3, 3)`` intrinsics in pixels.
          T_world_cam: ``(4, 4)`` camera-to-world pose; identity by default.
          depth_scale: metres per depth unit (0.001 for millimetres).
          valid: optional extra mask; NaN, inf and non-positive depth are always invalid.

        Returns:
          A :class:`DepthFrame` with float32 depth (0 where invalid) and its mask.
        """
        d = np.asarray(depth)
        if d.dtype == bool or not (np.issubdtype(d.dtype, np.floating) or np.issubdtype(d.dtype, np.integer)):
            raise TypeError(f"depth must be a numeric array, got dtype {d.dtype}")
        if np.issubdtype(d.dtype, np.integer) and depth_scale is None:
            raise TypeError(
                f"depth has integer dtype {d.dtype} (sensor units, e.g. millimetres): pass "
                "depth_scale (metres per unit, 0.001 for millimetres)"
            )
        if depth_scale is not None and not (np.isfinite(depth_scale) and depth_scale > 0):
            raise ValueError(f"depth_scale must be a positive number of metres per unit, got {depth_scale!r}")
        d = d.astype(np.float64) * (1.0 if depth_scale is None else float(depth_scale))
        if d.ndim != 2:
            raise ValueError(f"depth must be a 2-D (H, W) image, got shape {d.shape}")
        ok = np.isfinite(d) & (d > 0)
        if valid is not None:
            v = np.asarray(valid)
            if v.shape != d.shape:
                raise ValueError(f"valid has shape {v.shape}, depth has {d.shape}")
            ok &= v.astype(bool)
        if ok.any():
            # a units check: the median of every 4th row and column (the whole image if that
            # sample has no valid pixel) tells metres from millimetres
            sub = d[::4, ::4][ok[::4, ::4]]
            med = float(np.median(sub if sub.size else d[ok]))
            if med > 20.0:
                raise ValueError(
                    f"median depth is {med:.4g}: that is not metres (millimetres?); pass depth_scale"
                )
        T = np.eye(4) if T_world_cam is None else np.asarray(T_world_cam, np.float64)
        return cls(
            depth=np.where(ok, d, 0.0).astype(np.float32),
            valid=ok,
            K=np.asarray(K, np.float64).astype(np.float32),
            T_world_cam=T.astype(np.float32),
        )


def _validate_frame(depth, valid, K, T):
    if depth.ndim < 2:
        raise ValueError(f"depth must be (..., H, W), got shape {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise TypeError(
            f"depth must be float metres, got dtype {depth.dtype}; integer sensor units need "
            "DepthFrame.from_depth(..., depth_scale=...)"
        )
    if valid.shape != depth.shape:
        raise ValueError(f"valid has shape {valid.shape}, depth has {depth.shape}")
    if valid.dtype != bool:
        raise TypeError(f"valid must be bool, got dtype {valid.dtype}")
    batch = depth.shape[:-2]
    if K.shape[-2:] != (3, 3) or K.shape[:-2] not in ((), batch):
        raise ValueError(f"K must be (3, 3) (or {batch + (3, 3)}), got shape {K.shape}")
    if T.shape[-2:] != (4, 4) or T.shape[:-2] not in ((), batch):
        raise ValueError(f"T_world_cam must be (4, 4) (or {batch + (4, 4)}), got shape {T.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError("K has non-finite entries")
    if np.any(K[..., 0, 0] <= 0) or np.any(K[..., 1, 1] <= 0):
        raise ValueError(f"focal lengths must be positive pixels, got fx={K[..., 0, 0]}, fy={K[..., 1, 1]}")
    if not np.all(np.isfinite(T)):
        raise ValueError("T_world_cam has non-finite entries")
    R = T[..., :3, :3].astype(np.float64)
    if not np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-4) or np.any(np.linalg.det(R) < 0):
        raise ValueError("T_world_cam's rotation is not a proper rotation matrix")
    if not np.all(valid.reshape(batch + (-1,)).any(axis=-1)):
        raise ValueError("the frame has no valid depth pixel (all missing: NaN, inf or 0)")
    if np.any(valid & ~(np.isfinite(depth) & (depth > 0))):
        raise ValueError("depth is non-finite or non-positive at pixels marked valid")


def back_project(frame: DepthFrame) -> jnp.ndarray:
    """World points ``(H, W, 3)`` (metres) of every pixel of a single frame (junk where invalid)."""
    h, w = frame.shape
    v, u = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    rays = jnp.stack([u, v, jnp.ones_like(u)], -1) @ linalg.inv3(frame.K).T
    pc = rays * frame.depth[..., None]
    R, t = frame.T_world_cam[:3, :3], frame.T_world_cam[:3, 3]
    return pc @ R.T + t


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class HeightMap:
    """Table-relative height on a regular metric grid in the table plane.

    Attributes:
      height: ``(H, W)`` metres, positive towards the camera; filled (smoothly) where invalid.
      valid: ``(H, W)`` bool, True where the height was measured.
      plane: ``(4,)`` world plane ``(n, d)``: height of a world point ``p`` is ``n·p + d``.
      origin: ``(3,)`` world position of cell ``(0, 0)`` on the plane, metres.
      u_axis, v_axis: ``(3,)`` world unit vectors along columns and rows.
      spacing: ``(dy, dx)`` metres per cell (static).
    """

    height: jnp.ndarray
    valid: jnp.ndarray
    plane: jnp.ndarray
    origin: jnp.ndarray
    u_axis: jnp.ndarray
    v_axis: jnp.ndarray
    spacing: tuple[float, float] = dataclasses.field(metadata=dict(static=True), default=(1.0, 1.0))

    @property
    def normal(self) -> jnp.ndarray:
        """``(3,)`` unit table normal (towards the camera)."""
        return self.plane[..., :3]

    def to_world(self, rows, cols, heights=None) -> jnp.ndarray:
        """World points ``(..., 3)`` of grid coordinates (cells, fractional allowed) and heights (m)."""
        dy, dx = self.spacing
        rows = jnp.asarray(rows, jnp.float32)
        cols = jnp.asarray(cols, jnp.float32)
        hts = jnp.zeros_like(rows) if heights is None else jnp.asarray(heights, jnp.float32)
        return (
            self.origin
            + (cols * dx)[..., None] * self.u_axis
            + (rows * dy)[..., None] * self.v_axis
            + hts[..., None] * self.normal
        )

    def from_world(self, points) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
        """Grid ``(rows, cols, heights)`` of world points ``(..., 3)``."""
        dy, dx = self.spacing
        rel = jnp.asarray(points, jnp.float32) - self.origin
        return rel @ self.v_axis / dy, rel @ self.u_axis / dx, rel @ self.normal


def _orient_plane(plane: jnp.ndarray, cam_centre: jnp.ndarray) -> jnp.ndarray:
    n = plane[:3]
    scale = jnp.linalg.norm(n)
    plane = plane / jnp.where(scale > 0, scale, 1.0)
    side = plane[:3] @ cam_centre + plane[3]
    return jnp.where(side < 0, -plane, plane)


@persistent_jit(static_argnames=("n_hypotheses", "n_samples", "seed", "refine_iterations"))
def fit_table_plane(
    frame: DepthFrame,
    *,
    inlier_threshold: float = 0.01,
    n_hypotheses: int = 256,
    n_samples: int = 2048,
    seed: int = 0,
    refine_iterations: int = 3,
) -> jnp.ndarray:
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
    return _orient_plane(jnp.concatenate([n_best, d_w[None]]), frame.T_world_cam[:3, 3])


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
    if not all(_concrete(x) for x in (frame.depth, frame.K, frame.T_world_cam, plane)):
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
        plane = _orient_plane(plane, frame.T_world_cam[:3, 3])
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
