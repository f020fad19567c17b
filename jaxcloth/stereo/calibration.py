"""Camera, stereo and hand-eye calibration with OpenCV, and their files.

* :func:`chessboard_points`: the board's inner corners in its own frame (m).
* :func:`find_chessboard`: detect and refine (sub-pixel) the inner corners in an image.
* :func:`calibrate_camera`, :func:`calibrate_stereo`, :func:`rectify`: OpenCV's calibrations.
* :func:`hand_eye`: ``cv2.calibrateHandEye`` (Tsai's method by default): the camera's pose in
  the gripper frame (eye-in-hand) from robot poses and the board's pose seen by the camera.
* :class:`StereoCalibration` with :meth:`~StereoCalibration.save` / :meth:`~StereoCalibration.load`
  as OpenCV YAML (``cv2.FileStorage``: ``K1 D1 K2 D2 R T image_size``) or JSON.

Units: metres for translations (give the square size in metres), pixels for intrinsics.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "chessboard_points",
    "find_chessboard",
    "calibrate_camera",
    "calibrate_stereo",
    "rectify",
    "hand_eye",
    "StereoCalibration",
]

HAND_EYE_METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}


def chessboard_points(pattern: tuple[int, int], square: float) -> np.ndarray:
    """``(cols · rows, 3)`` inner-corner positions (m) on the board (z = 0), OpenCV's order.

    Args:
      pattern: inner corners ``(columns, rows)``; square: side of a square, m.
    """
    cols, rows = pattern
    if cols < 2 or rows < 2 or not square > 0:
        raise ValueError(f"pattern needs >= 2 x 2 inner corners and square > 0 m, got {pattern}, {square}")
    g = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    return np.hstack([g, np.zeros((len(g), 1))]).astype(np.float32)


def find_chessboard(image, pattern: tuple[int, int]) -> np.ndarray | None:
    """``(N, 2)`` sub-pixel inner corners of a chessboard in ``image`` (grey or BGR uint8), or None."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {img.dtype}")
    ok, corners = cv2.findChessboardCorners(img, tuple(pattern), cv2.CALIB_CB_ADAPTIVE_THRESH)
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    corners = cv2.cornerSubPix(img, corners, (5, 5), (-1, -1), crit)
    return corners.reshape(-1, 2)


def _check_views(object_points, image_points):
    if len(object_points) != len(image_points) or len(object_points) < 3:
        raise ValueError(
            f"need >= 3 views with object and image points each, "
            f"got {len(object_points)} and {len(image_points)}"
        )
    obj = [np.asarray(o, np.float32).reshape(-1, 3) for o in object_points]
    img = [np.asarray(i, np.float32).reshape(-1, 1, 2) for i in image_points]
    for o, i in zip(obj, img):
        if len(o) != len(i):
            raise ValueError(f"a view has {len(o)} object points and {len(i)} image points")
    return obj, img


def calibrate_camera(object_points, image_points, image_size: tuple[int, int], flags: int = 0):
    """``(K (3, 3), dist (5,), rms px, rvecs, tvecs)`` from ≥ 3 views (``image_size`` = (W, H))."""
    obj, img = _check_views(object_points, image_points)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, tuple(image_size), None, None, flags=flags)
    return K, dist.ravel(), float(rms), rvecs, tvecs


@dataclasses.dataclass
class StereoCalibration:
    """A calibrated pair: ``X_right = R · X_left + T`` (T in m); ``image_size`` = (W, H)."""

    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray
    T: np.ndarray
    image_size: tuple[int, int]
    rms: float = float("nan")

    @property
    def baseline(self) -> float:
        return float(np.linalg.norm(self.T))

    def save(self, path) -> None:
        """OpenCV YAML (``.yml``/``.yaml``/``.xml``) or JSON (``.json``)."""
        path = Path(path)
        if path.suffix == ".json":
            d = {k: np.asarray(v).tolist() for k, v in dataclasses.asdict(self).items()}
            path.write_text(json.dumps(d, indent=2))
            return
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        for k in ("K1", "K2", "R"):
            fs.write(k, np.asarray(getattr(self, k), np.float64).reshape(3, 3))
        for k in ("D1", "D2", "T"):
            fs.write(k, np.asarray(getattr(self, k), np.float64).reshape(-1, 1))
        fs.write("image_size", np.asarray(self.image_size, np.float64))
        fs.write("rms", float(self.rms))
        fs.release()

    @classmethod
    def load(cls, path) -> StereoCalibration:
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"calibration file not found: {path}")
        if path.suffix == ".json":
            try:
                d = json.loads(path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise ValueError(f"{path}: not a JSON calibration ({e})") from None
            if not isinstance(d, dict):
                raise ValueError(f"{path}: a JSON calibration is an object of K1, D1, K2, D2, R, T, image_size")  # noqa: E501
        else:
            try:
                fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
            except (cv2.error, SystemError) as e:
                why = str(e).strip()[:120]
                raise ValueError(f"{path}: not an OpenCV YAML/XML calibration ({why})") from None
            d = {}
            for k in ("K1", "D1", "K2", "D2", "R", "T", "image_size"):
                node = fs.getNode(k)
                if node.empty():
                    raise ValueError(f"{path}: missing {k}")
                d[k] = node.mat()
            rms = fs.getNode("rms")
            d["rms"] = rms.real() if not rms.empty() else float("nan")
            fs.release()
        missing = {"K1", "D1", "K2", "D2", "R", "T", "image_size"} - set(d)
        if missing:
            raise ValueError(f"{path}: missing {sorted(missing)}")
        try:
            return cls._from_fields(d)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{path}: a field has the wrong size or type ({e})") from None

    @classmethod
    def _from_fields(cls, d: dict) -> StereoCalibration:
        return cls(
            K1=np.asarray(d["K1"], float).reshape(3, 3),
            D1=np.asarray(d["D1"], float).ravel(),
            K2=np.asarray(d["K2"], float).reshape(3, 3),
            D2=np.asarray(d["D2"], float).ravel(),
            R=np.asarray(d["R"], float).reshape(3, 3),
            T=np.asarray(d["T"], float).reshape(3),
            image_size=tuple(int(v) for v in np.asarray(d["image_size"]).ravel()),
            rms=float(d.get("rms", float("nan"))),
        )


def calibrate_stereo(
    object_points, left_points, right_points, image_size, K1=None, D1=None, K2=None, D2=None
):
    """Stereo calibration; with given intrinsics they are kept fixed (``CALIB_FIX_INTRINSIC``)."""
    obj, l_img = _check_views(object_points, left_points)
    _, r_img = _check_views(object_points, right_points)
    if K1 is None or K2 is None:
        K1, D1, _, _, _ = calibrate_camera(object_points, left_points, image_size)
        K2, D2, _, _, _ = calibrate_camera(object_points, right_points, image_size)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-7)
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(
        obj, l_img, r_img, np.asarray(K1, float), np.asarray(D1, float), np.asarray(K2, float),
        np.asarray(D2, float), tuple(image_size), criteria=crit, flags=cv2.CALIB_FIX_INTRINSIC,
    )  # fmt: skip
    return StereoCalibration(K1, D1.ravel(), K2, D2.ravel(), R, T.ravel(), tuple(image_size), float(rms))


def rectify(calib: StereoCalibration, alpha: float = 0.0) -> dict:
    """Rectification (``cv2.stereoRectify``) and the remap tables.

    Returns ``{"R1", "R2", "P1", "P2", "Q", "maps_left", "maps_right"}``; ``maps_*`` feed
    ``cv2.remap(image, *maps, cv2.INTER_LINEAR)``.
    """
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
        calib.K1, calib.D1, calib.K2, calib.D2, tuple(calib.image_size), calib.R,
        np.asarray(calib.T, np.float64).reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha,
    )  # fmt: skip
    ml = cv2.initUndistortRectifyMap(calib.K1, calib.D1, R1, P1, tuple(calib.image_size), cv2.CV_32FC1)
    mr = cv2.initUndistortRectifyMap(calib.K2, calib.D2, R2, P2, tuple(calib.image_size), cv2.CV_32FC1)
    return {"R1": R1, "R2": R2, "P1": P1, "P2": P2, "Q": Q, "maps_left": ml, "maps_right": mr}


def hand_eye(T_base_gripper, T_cam_target, method: str = "tsai") -> np.ndarray:
    """``(4, 4)`` camera pose in the gripper frame (eye-in-hand), by ``cv2.calibrateHandEye``.

    Args:
      T_base_gripper: ``(N, 4, 4)`` gripper poses in the robot base frame (from the robot).
      T_cam_target: ``(N, 4, 4)`` board poses in the camera frame (e.g. ``cv2.solvePnP``).
      method: ``"tsai"`` (default, Tsai–Lenz), ``"park"``, ``"horaud"``, ``"andreff"``,
        ``"daniilidis"``.

    For a camera fixed in the cell watching a board held by the gripper (eye-to-hand, like the
    CloPeMa head), pass the inverted robot poses: the result is then the camera in the base frame.
    """
    A = np.asarray(T_base_gripper, float)
    B = np.asarray(T_cam_target, float)
    if A.shape != B.shape or A.ndim != 3 or A.shape[1:] != (4, 4) or len(A) < 3:
        raise ValueError(f"need >= 3 matching (N, 4, 4) pose stacks, got {A.shape} and {B.shape}")
    if method not in HAND_EYE_METHODS:
        raise ValueError(f"method must be one of {sorted(HAND_EYE_METHODS)}, got {method!r}")
    R, t = cv2.calibrateHandEye(
        list(A[:, :3, :3]), list(A[:, :3, 3]), list(B[:, :3, :3]), list(B[:, :3, 3]),
        method=HAND_EYE_METHODS[method],
    )  # fmt: skip
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, t.ravel()
    return X
