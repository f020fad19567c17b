"""Point Cloud Library ``.pcd`` files (v0.5–0.7), the format most robot stacks save.

:func:`read_pcd` reads ``DATA ascii`` and ``DATA binary`` files, organised (``HEIGHT > 1``: one
point per pixel of the sensor, row-major) or not, with any fields of the PCD types ``I``, ``U``,
``F`` (sizes 1, 2, 4, 8) and counts; ``x y z`` are returned (metres), with the grid shape of an
organised cloud. ``DATA binary_compressed`` (LZF) is refused with a message that says how to
convert. :func:`organised_to_frame` turns an organised cloud in its camera's frame back into a
depth image with the pinhole intrinsics fitted to its points.

Format reference: the PCL documentation, "The PCD (Point Cloud Data) file format".
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from jaxcloth.errors import InputError

__all__ = ["read_pcd", "organised_to_frame"]

_TYPES = {("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2"}
_TYPES.update({("U", 4): "u4", ("U", 8): "u8", ("F", 4): "f4", ("F", 8): "f8"})


def _error(msg):
    return InputError(msg)


def read_pcd(path: str | os.PathLike) -> tuple[np.ndarray, tuple[int, int] | None]:
    """The ``x y z`` points of a PCD file and, if it is organised, its grid shape.

    Returns:
      ``(points, shape)``: ``points`` ``(N, 3)`` float64, metres, non-finite points removed when
      unorganised and kept (NaN) when organised, so that ``points.reshape(*shape, 3)`` is the
      sensor's grid; ``shape`` ``(HEIGHT, WIDTH)`` or None.
    """
    path = Path(path)
    if not path.exists():
        raise _error(f"point-cloud file not found: {path}")
    raw = path.read_bytes()
    header, pos = {}, 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise _error(f"{path} is not a PCD file: no DATA line in its header")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    missing = [k for k in ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT") if k not in header]
    if missing:
        raise _error(f"{path} is not a PCD file: its header lacks {', '.join(missing)}")
    fields = header["FIELDS"]
    try:
        sizes = [int(v) for v in header["SIZE"]]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(fields))]
        width, height = int(header["WIDTH"][0]), int(header["HEIGHT"][0])
        n = int(header.get("POINTS", [width * height])[0])
    except (ValueError, IndexError):
        raise _error(f"{path}: malformed PCD header (SIZE, COUNT, WIDTH, HEIGHT, POINTS)") from None
    types = header["TYPE"]
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise _error(f"{path}: FIELDS, SIZE, TYPE and COUNT differ in length")
    if not {"x", "y", "z"} <= set(fields):
        raise _error(f"{path} has no x, y, z fields (fields: {' '.join(fields)})")
    if n != width * height or n <= 0:
        raise _error(f"{path}: POINTS {n} is not WIDTH × HEIGHT = {width * height}")
    data = header["DATA"][0].lower()
    try:
        dtype = np.dtype(
            [(f"{f}_{i}", "<" + _TYPES[(t.upper(), s)]) for f, s, t, c in zip(fields, sizes, types, counts)
             for i in range(c)]
        )  # fmt: skip
    except KeyError as e:
        raise _error(f"{path}: unsupported PCD field type/size {e}") from None
    if data == "ascii":
        text = raw[pos:].decode("ascii", errors="replace").split()
        m = sum(counts)
        if len(text) < n * m:
            raise _error(f"{path} is truncated: {n} points of {m} values need {n * m}, found {len(text)}")
        try:
            vals = np.asarray(text[: n * m], dtype=np.float64).reshape(n, m)
        except ValueError:
            raise _error(f"{path}: a value in its ASCII data is not a number") from None
        offsets = np.cumsum([0] + counts[:-1])
        cols = {f: vals[:, o] for f, o in zip(fields, offsets)}
    elif data == "binary":
        need = dtype.itemsize * n
        if len(raw) - pos < need:
            raise _error(f"{path} is truncated: {n} points need {need} bytes, found {len(raw) - pos}")
        rec = np.frombuffer(raw, dtype=dtype, count=n, offset=pos)
        cols = {f: rec[f"{f}_0"].astype(np.float64) for f in ("x", "y", "z")}
    elif data == "binary_compressed":
        raise _error(
            f"{path} is DATA binary_compressed (LZF), which is not read: convert it with PCL's "
            "`pcl_convert_pcd_ascii_binary IN OUT 1` (binary) or 0 (ascii)"
        )
    else:
        raise _error(f"{path}: unknown PCD DATA kind {data!r} (ascii, binary)")
    pts = np.stack([cols["x"], cols["y"], cols["z"]], -1)
    if height > 1:
        return pts, (height, width)
    return pts[np.all(np.isfinite(pts), axis=1)], None


def organised_to_frame(points: np.ndarray, shape: tuple[int, int], *, max_rms_px: float = 0.5):
    """A :class:`~jaxcloth.geometry.DepthFrame` from an organised cloud in its camera's frame.

    The pinhole intrinsics are fitted to the points (``u = fx x / z + cx`` over the columns,
    likewise the rows, least squares); the depth is ``z``. Returns ``(frame, rms_px)``, or
    ``(None, rms_px)`` when the points do not follow a pinhole camera to ``max_rms_px`` (a cloud
    in a world frame): then rasterise it instead.
    """
    from jaxcloth.geometry.frame import DepthFrame, intrinsics_matrix

    h, w = shape
    p = np.asarray(points, np.float64).reshape(h, w, 3)
    ok = np.all(np.isfinite(p), -1) & (p[..., 2] > 1e-6)
    if ok.sum() < 10:
        raise _error("the organised cloud has fewer than 10 valid points")
    v, u = np.nonzero(ok)
    q = p[ok]
    a, b = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
    (fx, cx), *_ = np.linalg.lstsq(np.stack([a, np.ones_like(a)], 1), u, rcond=None)
    (fy, cy), *_ = np.linalg.lstsq(np.stack([b, np.ones_like(b)], 1), v, rcond=None)
    rms = float(np.sqrt(np.mean((fx * a + cx - u) ** 2 + (fy * b + cy - v) ** 2)))
    if not (rms <= max_rms_px and fx > 0 and fy > 0):
        return None, rms
    depth = np.where(ok, p[..., 2], 0.0)
    return DepthFrame.from_depth(depth, intrinsics_matrix(fx, fy, cx, cy)), rms
