"""The truth behind a simulated frame, on the perception's grid, from the simulator's mesh.

For a world of the simulator and the :class:`~jaxcloth.geometry.HeightMap` grid the perception
puts a frame on, this gives what the perception should have found:

* :func:`surface_heights`: the true height map, ``(H, W)`` metres above the table plane: the
  top of the cloth (the mesh's triangles, linearly interpolated, plus the flex radius the
  renderer draws around them) at each cell's centre; cells that no triangle covers are table
  (height 0) and outside the true garment mask;
* :func:`cross_excess`: the true excess length across a wrinkle, what a pull across it must
  remove: along a line across the wrinkle through a crest point, the profile of the true
  height map is followed downhill on both sides to where it reaches the table
  (within :data:`envs.flatness.CONTACT_HEIGHT` of cloth lying on it) or the bottom of the
  valley before the next wrinkle
  (it rises again by :data:`VALLEY_RISE`); the excess is the profile's arc length between the
  two ends less the straight distance between them, both in 3-D;
* the placed wrinkles' crest lines come from their placement
  (:func:`envs.initial_states.single_wrinkle`'s angle and centre) and are put on the grid by
  :func:`crest_samples`.

All positions on the grid are ``(row, col)`` cells of the height map; world quantities are
metres; the table plane is the scene's (``z = table_z``).
"""

from __future__ import annotations

import numpy as np

from envs.flatness import CONTACT_HEIGHT

__all__ = ["VALLEY_RISE", "grid_points", "surface_heights", "cross_excess", "crest_samples"]

#: a profile that rises again by this much (m) above its lowest point has passed a valley
VALLEY_RISE = 0.001


def grid_points(hm, points: np.ndarray) -> np.ndarray:
    """``(..., 2)`` grid ``(row, col)`` of world points ``(..., 3)`` on the height map ``hm``'s
    grid (its plane's projection)."""
    dy, dx = hm.spacing
    rel = np.asarray(points, float) - np.asarray(hm.origin, float)
    return np.stack([rel @ np.asarray(hm.v_axis, float) / dy, rel @ np.asarray(hm.u_axis, float) / dx], -1)


def surface_heights(hm, vertices: np.ndarray, triangles: np.ndarray, radius: float = 0.0) -> np.ndarray:
    """The cloth's top surface on ``hm``'s grid.

    Args:
      hm: a single :class:`~jaxcloth.geometry.HeightMap` (its grid, plane and shape are used).
      vertices: ``(V, 3)`` mesh vertices, world metres.
      triangles: ``(T, 3)`` vertex indices.
      radius: the flex radius (m) the renderer draws around the mesh: the top is that far above it.

    Returns:
      ``(H, W)`` float64 metres above the table plane at the cells' centres; NaN where no
      triangle covers the cell. Where layers overlap the highest is taken.
    """
    v = np.asarray(vertices, float)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3) metres, got shape {v.shape}")
    shape = np.shape(hm.height)[-2:]
    plane = np.asarray(hm.plane, float)
    rc = grid_points(hm, v)
    z = v @ plane[:3] + plane[3] + radius
    t = rc[triangles]  # (T, 3, 2)
    zt = z[triangles]
    lo = np.floor(t.min(1)).astype(int)
    hi = np.ceil(t.max(1)).astype(int)
    span = int(max(1, (hi - lo).max() + 1))
    off = np.stack(np.meshgrid(np.arange(span), np.arange(span), indexing="ij"), -1).reshape(-1, 2)
    cells = lo[:, None, :] + off[None]  # (T, span², 2)
    a, b, c = t[:, 0, None], t[:, 1, None], t[:, 2, None]
    det = (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (c[..., 0] - a[..., 0]) * (
        b[..., 1] - a[..., 1]
    )
    det = np.where(np.abs(det) > 1e-12, det, np.nan)
    p = cells.astype(float)
    w1 = (
        (p[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (c[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1])
    ) / det
    w2 = (
        (b[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1]) - (p[..., 0] - a[..., 0]) * (b[..., 1] - a[..., 1])
    ) / det
    w0 = 1.0 - w1 - w2
    eps = 1e-9
    inside = (w0 >= -eps) & (w1 >= -eps) & (w2 >= -eps)
    inside &= (
        (cells[..., 0] >= 0) & (cells[..., 0] < shape[0]) & (cells[..., 1] >= 0) & (cells[..., 1] < shape[1])
    )
    height = w0 * zt[:, 0, None] + w1 * zt[:, 1, None] + w2 * zt[:, 2, None]
    out = np.full(shape, -np.inf)
    np.maximum.at(out, (cells[..., 0][inside], cells[..., 1][inside]), height[inside])
    out[~np.isfinite(out)] = np.nan
    return out


def _profile(height: np.ndarray, rc: np.ndarray, step_rc: np.ndarray, n: int) -> np.ndarray:
    """Bilinear samples of ``height`` (NaN → 0, table) at ``rc + k step_rc``, k = 0 … n − 1."""
    from scipy.ndimage import map_coordinates

    k = np.arange(n)[:, None]
    pts = rc[None] + k * step_rc[None]
    h = np.nan_to_num(height, nan=0.0)
    return map_coordinates(h, pts.T, order=1, mode="constant", cval=0.0)


def _walk_down(z: np.ndarray, rest: float) -> int:
    """Index where a profile ``z`` (from the crest outwards) reaches the table (``rest`` + the
    contact height) or a valley."""
    low = 0
    for k in range(1, len(z)):
        if z[k] <= rest + CONTACT_HEIGHT:
            return k
        if z[k] < z[low]:
            low = k
        elif z[k] > z[low] + VALLEY_RISE:
            return low
    return len(z) - 1


def cross_excess(
    height: np.ndarray,
    spacing,
    rc,
    direction_xy,
    *,
    rest: float = 0.0,
    max_half_width: float = 0.1,
    step_px: float = 0.5,
) -> tuple[float, float]:
    """The true excess length (m) across a wrinkle, and its true width (m, end to end).

    Args:
      height: ``(H, W)`` true height map (m; NaN or 0 off the cloth), :func:`surface_heights`.
      spacing: the grid's ``(dy, dx)`` m per cell.
      rc: ``(2,)`` a point on or near the crest, grid ``(row, col)``: the walk starts from the
        profile's local maximum reached by climbing from it.
      direction_xy: ``(2,)`` the direction across the wrinkle in the grid's ``(x = col, y = row)``.
      rest: the true height of cloth lying on the table (m): twice the flex radius for
        :func:`surface_heights` of a simulated cloth.
      max_half_width: the longest walk per side, m.
      step_px: sample step, cells.

    Returns:
      ``(excess, width)``: arc length of the profile between its two ends (module docstring)
      less their 3-D distance, and the ends' distance in the plane.
    """
    dy, dx = (float(s) for s in np.broadcast_to(np.asarray(spacing, float), (2,)))
    d = np.asarray(direction_xy, float)
    d = d / max(np.linalg.norm(d), 1e-12)
    step = np.array([d[1], d[0]]) * step_px  # (row, col)
    metric = np.array([dy, dx])
    ds = float(np.linalg.norm(step * metric))
    n = int(np.ceil(max_half_width / ds)) + 1
    rc = np.asarray(rc, float)
    # the whole line, −max … +max; climb from rc to the crest of its profile, then walk down
    line = _profile(height, rc - (n - 1) * step, step, 2 * n - 1)
    top = n - 1
    while 0 < top < len(line) - 1 and max(line[top - 1], line[top + 1]) > line[top]:
        top += 1 if line[top + 1] > line[top - 1] else -1
    k1 = _walk_down(line[top:], rest)
    k2 = _walk_down(line[top::-1], rest)
    z = line[top - k2 : top + k1 + 1]
    arc = float(np.sum(np.hypot(ds, np.diff(z))))
    flat = (k1 + k2) * ds
    chord = float(np.hypot(flat, z[-1] - z[0]))
    return max(arc - chord, 0.0), flat


def crest_samples(
    hm, centre_xy, angle: float, half_length: float, n: int = 32
) -> tuple[np.ndarray, np.ndarray]:
    """``(n, 2)`` grid ``(row, col)`` points along a placed crest line and ``(2,)`` the direction
    across it in the grid's ``(x = col, y = row)`` (unit).

    Args:
      hm: the height map whose grid is used.
      centre_xy: ``(2,)`` world ``(x, y)`` of the crest's centre, m.
      angle: crest direction, rad from world +x.
      half_length: the crest's half-length to sample, m.
      n: samples.
    """
    plane = np.asarray(hm.plane, float)
    along = np.array([np.cos(angle), np.sin(angle), 0.0])
    s = np.linspace(-half_length, half_length, n)
    c = np.array([centre_xy[0], centre_xy[1], -plane[3]])
    pts = c[None] + s[:, None] * along[None]
    rc = grid_points(hm, pts)
    a = grid_points(hm, c + along) - grid_points(hm, c)
    dy, dx = hm.spacing
    t = np.array([a[1] * dx, a[0] * dy])  # along, in (x, y) metres of the grid
    across = np.array([-t[1], t[0]]) / np.linalg.norm(t)
    return rc, across
