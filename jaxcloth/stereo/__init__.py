"""Stereo vision of the robot head: a JAX coarse-to-fine matcher with horizontal and vertical
disparity (the paper's C3D), triangulation, OpenCV calibration (camera, stereo, Tsai hand-eye)
and garment/table segmentation."""

from jaxcloth.stereo.calibration import (
    StereoCalibration,
    calibrate_camera,
    calibrate_stereo,
    chessboard_points,
    find_chessboard,
    hand_eye,
    rectify,
)
from jaxcloth.stereo.match_params import MatchParams
from jaxcloth.stereo.matcher import Disparity, match, to_gray
from jaxcloth.stereo.segmentation import TableModel, segment
from jaxcloth.stereo.triangulate import (
    depth_from_disparity,
    depth_of_match,
    points_from_disparity,
    triangulate,
)

__all__ = [
    "Disparity",
    "MatchParams",
    "StereoCalibration",
    "TableModel",
    "calibrate_camera",
    "calibrate_stereo",
    "chessboard_points",
    "depth_from_disparity",
    "depth_of_match",
    "find_chessboard",
    "hand_eye",
    "match",
    "points_from_disparity",
    "rectify",
    "segment",
    "to_gray",
    "triangulate",
]
