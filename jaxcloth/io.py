"""Reading real depth data and writing perception results.

* depth images: 16-bit PNG (sensor units, millimetres by default), ``.npy`` (metres), ``.ply``
  point clouds (ASCII or binary, ``x y z`` vertex properties, metres) and PCL ``.pcd`` clouds
  (ASCII or binary, organised or not: :mod:`jaxcloth.pcd`);
* intrinsics: JSON with ``fx``, ``fy``, ``cx``, ``cy`` in pixels (optionally ``width``, ``height``);
* :func:`features_to_json`: the JSON report of :func:`jaxcloth.geometry.perceive`;
* :func:`overlay_png`: a picture of shape types, ridges, contours, wrinkles and grasp candidates.

Bad input raises :class:`InputError` with a one-line message that names the problem.
"""

from __future__ import annotations

import json
import math
import os
import struct
from pathlib import Path

import numpy as np

from jaxcloth.geometry.frame import DepthFrame, intrinsics_matrix
from jaxcloth.geometry.noise import estimate_noise, suggest_sigma  # re-exported: the CLI's names

__all__ = [
    "InputError",
    "read_intrinsics",
    "read_depth_image",
    "read_ply",
    "points_to_frame",
    "load_frame",
    "estimate_noise",
    "suggest_sigma",
    "features_to_json",
    "overlay_png",
    "wrinkle_curve",
    "SHAPE_TYPE_COLOURS",
    "NOMINAL_KINECT",
]

#: nominal Kinect-v1-class intrinsics for a 640×480 depth stream (used when none are given)
NOMINAL_KINECT = {"fx": 575.8, "fy": 575.8}


class InputError(ValueError):
    """A user-facing input problem (missing file, bad format, unusable content)."""


def read_intrinsics(path: str | os.PathLike) -> dict:
    """``{"fx", "fy", "cx", "cy"}`` (pixels) from a JSON file."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"intrinsics file not found: {path}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"intrinsics file {path} is not valid JSON: {e.msg}") from None
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in data]
    if missing:
        raise InputError(f"intrinsics file {path} lacks {', '.join(missing)} (pixels)")
    out = {k: float(data[k]) for k in ("fx", "fy", "cx", "cy")}
    if not (out["fx"] > 0 and out["fy"] > 0):
        raise InputError(f"intrinsics file {path}: focal lengths must be positive pixels")
    return out


def read_depth_image(path: str | os.PathLike) -> np.ndarray:
    """The raw depth array of a ``.png`` (single-channel, 16-bit) or ``.npy`` file."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"depth file not found: {path}")
    suffix = path.suffix.lower()
    if suffix == ".png":
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"cannot read {path} as a PNG image")
        if img.ndim != 2:
            raise InputError(
                f"{path} has {img.shape[2]} channels: a depth PNG must be single-channel (16-bit)"
            )
        if img.dtype != np.uint16:
            raise InputError(f"{path} is {img.dtype}: a depth PNG must be 16-bit (uint16)")
        return img
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise InputError(f"cannot read {path} as a NumPy array: {e}") from None
        if arr.ndim != 2:
            raise InputError(f"{path} holds shape {arr.shape}: a depth map must be 2-D (H, W)")
        return arr
    raise InputError(f"unknown depth file type {path.suffix!r} (use .png, .npy, .ply or .pcd)")


_PLY_TYPES = {
    "char": "b",
    "int8": "b",
    "uchar": "B",
    "uint8": "B",
    "short": "h",
    "int16": "h",
    "ushort": "H",
    "uint16": "H",
    "int": "i",
    "int32": "i",
    "uint": "I",
    "uint32": "I",
    "float": "f",
    "float32": "f",
    "double": "d",
    "float64": "d",
}


def read_ply(path: str | os.PathLike) -> np.ndarray:
    """``(N, 3)`` float64 vertex positions of a PLY file (ASCII or binary)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"point-cloud file not found: {path}")
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise InputError(f"{path} is not a PLY file (no 'ply' header)")
    header = raw[:end].decode("ascii", errors="replace").splitlines()
    body = raw[raw.index(b"\n", end) + 1 :]
    fmt, n_vertex, props, in_vertex = None, 0, [], False
    for line in header:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            in_vertex = tok[1] == "vertex"
            if in_vertex:
                n_vertex = int(tok[2])
        elif tok[0] == "property" and in_vertex:
            if tok[1] == "list":
                raise InputError(f"{path}: list properties on vertices are not supported")
            props.append((tok[2], tok[1]))
    names = [p[0] for p in props]
    if not {"x", "y", "z"} <= set(names) or n_vertex == 0:
        raise InputError(f"{path} has no vertices with x, y, z properties")
    if fmt == "ascii":
        rows = body.decode("ascii").split("\n")[:n_vertex]
        data = np.array([[float(v) for v in r.split()[: len(props)]] for r in rows])
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        try:
            code = order + "".join(_PLY_TYPES[t] for _, t in props)
        except KeyError as e:
            raise InputError(f"{path}: unsupported PLY property type {e}") from None
        size = struct.calcsize(code)
        if len(body) < size * n_vertex:
            raise InputError(f"{path} is truncated: {n_vertex} vertices need {size * n_vertex} bytes")
        dtype = np.dtype([(n, order + _PLY_TYPES[t]) for n, t in props])
        data = np.frombuffer(body[: size * n_vertex], dtype=dtype)
        data = np.stack([data[n].astype(np.float64) for n in names], -1)
    else:
        raise InputError(f"{path}: unknown PLY format {fmt!r}")
    idx = [names.index(c) for c in "xyz"]
    pts = data[:, idx]
    return pts[np.all(np.isfinite(pts), axis=1)]


def points_to_frame(
    points: np.ndarray,
    *,
    K: np.ndarray | None = None,
    shape: tuple[int, int] | None = None,
    camera_distance: float = 1.0,
) -> DepthFrame:
    """Rasterise a point cloud into a :class:`DepthFrame` (nearest point per pixel).

    With ``K`` the points are taken as camera-frame coordinates (z forward) and ``shape``
    defaults to ``(2 cy + 1, 2 cx + 1)``. Without it a virtual camera looks straight down at the
    cloud's best-fit plane (normal oriented to +z of the cloud's frame) from ``camera_distance``,
    with a focal length that makes one pixel about the cloud's mean point spacing.
    """
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 10:
        raise InputError(f"need an (N >= 10, 3) point cloud, got shape {pts.shape}")
    if K is not None:
        K = np.asarray(K, np.float64)
        T = np.eye(4)
        cam = pts
        if shape is None:
            shape = (int(round(2 * K[1, 2] + 1)), int(round(2 * K[0, 2] + 1)))
    else:
        centre = pts.mean(0)
        _, _, vt = np.linalg.svd(pts - centre, full_matrices=False)
        n = vt[2] if vt[2, 2] >= 0 else -vt[2]
        ex = vt[0] - (vt[0] @ n) * n
        ex /= np.linalg.norm(ex)
        ey = np.cross(-n, ex)  # camera y so that (x, y, z=-n) is right-handed
        R = np.stack([ex, ey, -n], 1)  # camera axes in world
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = centre + camera_distance * n
        cam = (pts - T[:3, 3]) @ R
        span = cam[:, :2].max(0) - cam[:, :2].min(0)
        pitch = math.sqrt(max(span[0] * span[1], 1e-12) / len(pts)) * 1.2
        f = camera_distance / pitch
        w = int(np.clip(math.ceil(span[0] / pitch) + 8, 16, 2048))
        h = int(np.clip(math.ceil(span[1] / pitch) + 8, 16, 2048))
        mid = (cam[:, :2].max(0) + cam[:, :2].min(0)) / 2 * f / camera_distance
        K = intrinsics_matrix(f, f, (w - 1) / 2 - mid[0], (h - 1) / 2 - mid[1])
        shape = (h, w)
    z = cam[:, 2]
    front = z > 1e-6
    u = np.round(K[0, 0] * cam[front, 0] / z[front] + K[0, 2]).astype(int)
    v = np.round(K[1, 1] * cam[front, 1] / z[front] + K[1, 2]).astype(int)
    zf = z[front]
    h, w = shape
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    depth = np.full(h * w, np.inf)
    np.minimum.at(depth, v[ok] * w + u[ok], zf[ok])
    depth = np.where(np.isfinite(depth), depth, 0.0).reshape(h, w)
    if not np.any(depth > 0):
        raise InputError("no point of the cloud falls into the image")
    return DepthFrame.from_depth(depth, K, T)


def load_frame(
    path: str | os.PathLike,
    *,
    intrinsics: str | os.PathLike | None = None,
    depth_scale: float | None = None,
) -> tuple[DepthFrame, list[str]]:
    """A :class:`DepthFrame` from a depth file, and notes on what was assumed.

    PNG depth is in sensor units (``depth_scale`` metres per unit, default 0.001: millimetres);
    ``.npy`` is metres unless ``depth_scale`` is given; ``.ply`` is metres. Without intrinsics a
    depth image gets nominal Kinect-v1 focal lengths (575.8 px at 640 px width, scaled with the
    width) and its centre as principal point.
    """
    path = Path(path)
    notes = []
    k_dict = read_intrinsics(intrinsics) if intrinsics is not None else None
    if path.suffix.lower() in (".ply", ".pcd"):
        shape = None
        if path.suffix.lower() == ".pcd":
            from jaxcloth.pcd import organised_to_frame, read_pcd

            pts, shape = read_pcd(path)
        else:
            pts = read_ply(path)
        pts = pts * (1.0 if depth_scale is None else depth_scale)
        K = intrinsics_matrix(**k_dict) if k_dict else None
        if shape is not None and K is None:
            frame, rms = organised_to_frame(pts, shape)
            if frame is not None:
                notes.append(
                    f"organised cloud: its camera's intrinsics fitted to the points ({rms:.2f} px RMS)"
                )
                return frame, notes
            notes.append(f"organised cloud that no pinhole camera explains ({rms:.1f} px RMS): rasterised")
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if K is None:
            notes.append("point cloud rasterised by a virtual camera looking down at its best-fit plane")
        return points_to_frame(pts, K=K), notes
    raw = read_depth_image(path)
    if path.suffix.lower() == ".png" and depth_scale is None:
        depth_scale = 0.001
        notes.append("PNG depth read as millimetres (--depth-scale 0.001)")
    if np.issubdtype(raw.dtype, np.floating):
        ok = np.isfinite(raw) & (raw > 0)
    else:
        ok = raw > 0
    if not ok.any():
        raise InputError(f"{path} has no valid depth (all zero, NaN or inf)")
    h, w = raw.shape
    if k_dict is None:
        f = NOMINAL_KINECT["fx"] * w / 640.0
        k_dict = {"fx": f, "fy": f, "cx": (w - 1) / 2, "cy": (h - 1) / 2}
        notes.append(f"no intrinsics given: assumed fx = fy = {f:.1f} px, principal point at the centre")
    try:
        frame = DepthFrame.from_depth(raw, intrinsics_matrix(**k_dict), depth_scale=depth_scale)
    except (TypeError, ValueError) as e:
        raise InputError(f"{path}: {e}") from None
    return frame, notes


def _f(x, nd=6):
    return round(float(x), nd)


def features_to_json(
    features, *, source: str = "", notes: list[str] | None = None, mask_method: str = "depth"
) -> dict:
    """The JSON-ready report of one frame's :class:`~jaxcloth.geometry.Features`.

    ``wrinkles`` are sorted by volume (largest first); directions are the principal axis in the
    image (x = column right, y = row down) in degrees in [−90, 90); pixel coordinates are
    ``[x, y]`` on the height-map grid; ``grasp_candidates`` are ranked by flatness priority and
    ``grasp_by_height`` lists the same candidates' indices by height priority; ``garment`` gives
    the garment mask's method (``mask_method``), area (m²), bounding box (grid rows and columns,
    inclusive, −1 if empty), height threshold and noise (m).
    """
    import jax

    f = jax.tree.map(np.asarray, features)  # one transfer per array, not one per element
    hm = f.height_map
    dy, dx = hm.spacing
    px = 0.5 * (dx + dy)
    w = f.wrinkles
    valid = np.asarray(w.valid)
    wrinkles = []
    for i in np.nonzero(valid)[0]:
        ends = np.asarray(w.endpoints[i])
        cen = np.asarray(w.centroid[i])
        wrinkles.append(
            {
                "direction_deg": _f(math.degrees(float(w.direction[i])), 3),
                "length_m": _f(w.length[i]),
                "width_m": _f(w.width[i]),
                "height_m": _f(w.height[i]),
                "volume_m3": _f(w.volume[i], 9),
                "pull_distance_m": _f(w.pull_distance[i]),
                "endpoints_px": [[_f(e[1], 2), _f(e[0], 2)] for e in ends],
                "polynomial": {
                    "coefficients_px": [_f(c / px, 6) for c in np.asarray(w.polynomial[i])],
                    "centroid_px": [_f(cen[0] / dx, 3), _f(cen[1] / dy, 3)],
                    "axis": [_f(a, 6) for a in np.asarray(w.axis[i])],
                    "u_scale_px": _f(w.u_scale[i] / px, 3),
                    "form": "p = centroid + (u·u_scale)·axis + v(u)·axis⊥, v(u) = Σ c_k u^k, u ∈ [-1, 1]",
                    "fit_rmse_px": _f(w.rmse_px[i], 4),
                },
                "n_triplets": int(w.n_triplets[i]),
                "n_ridge_points": int(w.n_points[i]),
            }
        )
    g = f.grasp
    n = int(g.n_valid)
    order = np.asarray(g.by_flatness)[:n]
    rank_h = {int(j): r for r, j in enumerate(np.asarray(g.by_height)[:n])}
    cands = []
    for j in order:
        cands.append(
            {
                "point_m": [_f(v) for v in np.asarray(g.point[j])],
                "normal": [_f(v) for v in np.asarray(g.normal[j])],
                "rotation_deg": _f(math.degrees(float(g.rotation[j])), 3),
                "height_m": _f(g.height[j]),
                "flatness": _f(g.flatness[j]),
                "height_rank": rank_h[int(j)],
            }
        )
    by_height = sorted(range(len(cands)), key=lambda i: cands[i]["height_rank"])
    return {
        "source": source,
        "notes": notes or [],
        "grid": {
            "shape": list(np.asarray(hm.height).shape),
            "spacing_m": [_f(dy, 7), _f(dx, 7)],
            "table_plane": [_f(v) for v in np.asarray(hm.plane)],
            "valid_fraction": _f(np.mean(np.asarray(hm.valid)), 4),
        },
        "garment": {
            "method": mask_method,
            "area_m2": _f(f.segmentation.area),
            "bbox_rows_cols": [int(v) for v in f.segmentation.bbox],
            "threshold_m": _f(f.segmentation.threshold),
            "noise_m": _f(f.segmentation.noise),
        },
        "halt": bool(f.halt),
        "max_pull_distance_m": _f(f.max_pull),
        "wrinkles": wrinkles,
        "grasp_candidates": cands,
        "grasp_by_height": by_height,
        "n_triplets": int(np.sum(np.asarray(f.triplets.valid))),
        "n_ridge_pixels": int(np.sum(np.asarray(f.ridges))),
    }


# one colour per shape type (cup … cap, then plane), in SHAPE_TYPES order
SHAPE_TYPE_COLOURS = (
    "#08306b",
    "#2171b5",
    "#d62728",
    "#ff9896",
    "#bbbbbb",
    "#ffdd71",
    "#ffbf00",
    "#8c564b",
    "#e377c2",
    "#f7f7f7",
)


def wrinkle_curve(wrinkles, i: int, spacing, n: int = 40) -> np.ndarray:
    """``(n, 2)`` grid ``(col, row)`` (fractional cells) of wrinkle ``i``'s fitted polynomial,
    from one frame's :class:`~jaxcloth.geometry.Wrinkles` and the height map's ``(dy, dx)``."""
    dy, dx = spacing
    u = np.linspace(-1, 1, n)
    c = np.asarray(wrinkles.polynomial[i])
    v = sum(c[k] * u**k for k in range(c.size))
    a = np.asarray(wrinkles.axis[i])
    perp = np.array([-a[1], a[0]])
    pts = np.asarray(wrinkles.centroid[i]) + (u * float(wrinkles.u_scale[i]))[:, None] * a + v[:, None] * perp
    return np.stack([pts[:, 0] / dx, pts[:, 1] / dy], -1)


def overlay_png(features, path: str | os.PathLike, *, top_candidates: int = 10) -> None:
    """Write a PNG of the shape types with ridges, contours, numbered wrinkles and grasp picks."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    from jaxcloth.geometry import SHAPE_TYPES

    f = features
    types = np.asarray(f.types)
    colours = list(SHAPE_TYPE_COLOURS)
    h, w = types.shape
    fig, ax = plt.subplots(figsize=(min(14, 4 + w / 60), min(10, 1 + h / 60)), constrained_layout=True)
    ax.imshow(types, cmap=ListedColormap(colours), vmin=-0.5, vmax=9.5, interpolation="nearest")
    # the table (outside the garment mask) greyed out: nothing there is perceived
    table = ~np.asarray(f.garment)
    ax.imshow(
        np.where(table, 1.0, np.nan), cmap=ListedColormap(["#9a9a9a"]), alpha=0.85, interpolation="nearest"
    )
    ys, xs = np.nonzero(np.asarray(f.contours))
    ax.scatter(xs, ys, s=0.2, c="#1f77b4")
    ys, xs = np.nonzero(np.asarray(f.ridges))
    ax.scatter(xs, ys, s=0.4, c="k")
    wr = f.wrinkles
    for i in np.nonzero(np.asarray(wr.valid))[0]:
        cells = wrinkle_curve(wr, i, f.height_map.spacing)
        ax.plot(cells[:, 0], cells[:, 1], "-", color="#2ca02c" if i else "#e41a1c", lw=2)
        mid = cells[len(cells) // 2]
        ax.text(
            mid[0],
            mid[1],
            str(i + 1),
            color="white",
            fontsize=9,
            weight="bold",
            bbox=dict(boxstyle="round,pad=0.15", fc="#e41a1c" if i == 0 else "#2ca02c", ec="none"),
        )
    g = f.grasp
    n = min(int(g.n_valid), top_candidates)
    tr = np.asarray(f.triplets.ridge)
    for r, j in enumerate(np.asarray(g.by_flatness)[:n]):
        ax.plot(tr[j, 1], tr[j, 0], marker="*", ms=12 if r == 0 else 7, color="#ff00ff", mec="k", mew=0.5)
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in colours]
    ax.legend(handles, SHAPE_TYPES, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=7)
    ax.set_title(
        f"{int(np.sum(np.asarray(wr.valid)))} wrinkles (1 = largest volume), halt={bool(f.halt)}; "
        "ridges black, contours blue, grasp candidates magenta"
    )
    ax.set_xticks([])
    ax.set_yticks([])
    fig.savefig(path, dpi=110)
    plt.close(fig)
