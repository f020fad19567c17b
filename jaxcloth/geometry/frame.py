"""Depth frames and table-relative height maps.

A :class:`DepthFrame` is what a depth sensor gives: depth along the optical axis in metres on the
image grid, a validity mask, the pinhole intrinsics ``K`` and the camera pose ``T_world_cam``
(camera → world, OpenCV camera axes: x right, y down, z forward). Pixel ``(row v, column u)`` has its
centre at image coordinates ``(u, v)``.

:func:`~jaxcloth.geometry.resample.height_map` turns a frame into a :class:`HeightMap`: the signed
distance to the table plane, positive towards the camera, **resampled orthographically** onto a
regular grid in the table plane with metric spacing. The grid's columns follow the camera's x axis
projected onto the table and its rows the camera's y axis, and by default it has the image's shape
with cell
``(cy, cx)`` under the principal point and spacing ``(Z/fy, Z/fx)`` (``Z`` the distance along the
principal ray to the table): for a camera looking straight down, cell ``(i, j)`` lies under pixel
``(i, j)``. Each cell's height is found by a fixed-point iteration along the plane normal
(project, sample the depth bilinearly, back-project), so tilted cameras and tall folds are handled
exactly; cells in occlusion shadows or outside the image are invalid. Invalid cells are filled
(normalised convolution) so filters can run, and ``valid`` marks them in every output.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth.geometry import linalg

__all__ = ["DepthFrame", "HeightMap", "intrinsics_matrix", "back_project", "is_concrete"]


def is_concrete(x) -> bool:
    """True for a NumPy or JAX array with a value (not a tracer under jit/vmap)."""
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
        if all(is_concrete(x) for x in leaves):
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
