"""Reading real depth data: depth images, point clouds and intrinsics into a
:class:`~jaxcloth.geometry.DepthFrame`.

* depth images: 16-bit PNG (sensor units, millimetres by default), ``.npy`` (metres), ``.ply``
  point clouds (ASCII or binary, ``x y z`` vertex properties, metres) and PCL ``.pcd`` clouds
  (ASCII or binary, organised or not: :mod:`jaxcloth.pcd`);
* intrinsics: JSON with ``fx``, ``fy``, ``cx``, ``cy`` in pixels (optionally ``width``, ``height``);

The JSON report of a frame is :mod:`jaxcloth.report`, its picture :mod:`jaxcloth.overlay`.

Bad input raises :class:`InputError` with a one-line message that names the problem.
"""

from __future__ import annotations

import json
import math
import os
import struct
from pathlib import Path

import numpy as np

from jaxcloth.errors import InputError
from jaxcloth.geometry.frame import DepthFrame, intrinsics_matrix
from jaxcloth.pcd import organised_to_frame, read_pcd

__all__ = [
    "InputError",
    "read_intrinsics",
    "read_depth_image",
    "read_ply",
    "points_to_frame",
    "load_frame",
    "read_gray_image",
    "NOMINAL_KINECT",
]

#: nominal Kinect-v1-class intrinsics for a 640×480 depth stream (used when none are given)
NOMINAL_KINECT = {"fx": 575.8, "fy": 575.8}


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


def read_gray_image(path: str | os.PathLike) -> np.ndarray:
    """``(H, W)`` float32 luminance of an image file (PNG, JPEG, ...; grey or colour, any depth):
    the image a stereo matcher takes. Raises :class:`InputError` naming a missing or unreadable
    file."""
    import cv2

    from jaxcloth.stereo import to_gray

    path = Path(path)
    if not path.exists():
        raise InputError(f"image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot read {path} as an image")
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
    return to_gray(img)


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
