"""``jaxcloth match``: the 2-D disparity of a stereo pair (and its depth, with a calibration)."""

from __future__ import annotations

from pathlib import Path

from jaxcloth.cli.options import Command, Option, add_options, int_at_least
from jaxcloth.errors import InputError
from jaxcloth.stereo.match_params import MatchParams

__all__ = ["MATCH", "MATCH_OPTIONS"]

_DEFAULT = MatchParams()
#: the stereo command's options; the matcher's from :class:`~jaxcloth.stereo.MatchParams`
MATCH_OPTIONS = {
    "left": Option(("left",), dict(help="left image (PNG, JPEG, ...)")),
    "right": Option(("right",), dict(help="right image, same size")),
    "calib": Option(("--calib",), dict(
        default=None, help="stereo calibration (OpenCV YAML or JSON): writes depth")),
    "rectify": Option(("--rectify",), dict(action="store_true", help="rectify with --calib before matching")),
    "max_disparity": Option(("--max-disparity",), dict(
        type=int_at_least(1, 4096), default=_DEFAULT.max_disparity, help="px")),
    "min_disparity": Option(("--min-disparity",), dict(
        type=int_at_least(0, 4096), default=_DEFAULT.min_disparity, help="px")),
    "max_vertical": Option(("--max-vertical",), dict(
        type=int_at_least(0, 256), default=2, help="vertical disparity searched either way, px "
        "(the matcher's default is 0, for rectified pairs; 2 takes pairs that are nearly so)")),
    "levels": Option(("--levels",), dict(
        type=int_at_least(1, 12), default=3, help="pyramid levels")),
    "out": Option(("--out",), dict(default="results/match", help="output folder")),
}  # fmt: skip


def _build(parser) -> None:
    add_options(parser, MATCH_OPTIONS, MATCH_OPTIONS)


def _run(args) -> int:
    import cv2
    import numpy as np

    from jaxcloth.io import read_gray_image
    from jaxcloth.overlay import disparity_png
    from jaxcloth.stereo import StereoCalibration, depth_of_match, match, rectify

    left, right = read_gray_image(args.left), read_gray_image(args.right)
    if left.shape != right.shape:
        raise InputError(f"left and right images differ in size: {left.shape} vs {right.shape}")
    calib = None
    if args.calib:
        try:
            calib = StereoCalibration.load(args.calib)
        except (FileNotFoundError, ValueError) as e:
            raise InputError(str(e)) from e
        if tuple(calib.image_size) != (left.shape[1], left.shape[0]):
            raise InputError(f"calibration is for {calib.image_size} (W, H), images are {left.shape[::-1]}")
    rect = None
    if calib is not None and args.rectify:
        rect = rectify(calib)
        left = cv2.remap(left, *rect["maps_left"], cv2.INTER_LINEAR)
        right = cv2.remap(right, *rect["maps_right"], cv2.INTER_LINEAR)
    params = MatchParams(
        max_disparity=args.max_disparity, min_disparity=args.min_disparity, max_vertical=args.max_vertical,
        levels=args.levels,
    )  # fmt: skip
    field = np.asarray(match(left, right, params).field, np.float32)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "disparity.npy", field)
    disparity_png(field[..., 0], out / "disparity.png")
    written = ["disparity.npy", "disparity.png"]
    if calib is not None:
        np.save(out / "depth.npy", depth_of_match(field, calib, rect).astype(np.float32))
        written.append("depth.npy")
    d = field[..., 0]
    ok = np.isfinite(d)
    print(
        f"{100 * ok.mean():.1f} % valid, median d {np.nanmedian(d) if ok.any() else float('nan'):.2f} px, "
        f"median |d_y| {np.nanmedian(np.abs(field[..., 1])) if ok.any() else float('nan'):.2f} px -> "
        + ", ".join(str(out / w) for w in written)
    )
    return 0


MATCH = Command(
    "match",
    "2-D disparity of a stereo pair (coarse-to-fine, JAX)",
    _build,
    _run,
    (
        "jaxcloth match left.png right.png --max-disparity 128 --out results/match",
        "jaxcloth match left.png right.png --calib stereo.yaml --rectify --out results/match",
    ),
)
