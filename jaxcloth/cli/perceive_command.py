"""``jaxcloth perceive``: wrinkles, halting and grasp candidates of depth maps (files, folders or
globs), with a JSON report and an overlay picture each."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from jaxcloth.cli.options import Command, Option, add_options
from jaxcloth.errors import InputError
from jaxcloth.geometry.params import AUTO_SIGMA_MAX, PerceptionParams

__all__ = ["PERCEIVE", "PERCEPTION_OPTIONS"]

#: the perception command's options
PERCEPTION_OPTIONS = {
    "depth": Option(("depth",), dict(
        nargs="+",
        help="depth maps: 16-bit PNG (mm by default), .npy (metres), .ply or .pcd point clouds; "
        "files, folders or globs (several: OUT/<stem>/ each and OUT/summary.csv)")),
    "intrinsics": Option(("--intrinsics",), dict(help="JSON with fx, fy, cx, cy (pixels)")),
    "depth_scale": Option(("--depth-scale",), dict(
        type=float, default=None, help="metres per depth unit (PNG default 0.001)")),
    "sigma": Option(("--sigma",), dict(
        type=float, default=None,
        help="curvature smoothing scale, metres (default: from the noise and creases, chosen "
        "inside the compiled perception, at most --sigma-max)")),
    "sigma_max": Option(("--sigma-max",), dict(
        type=float, default=None,
        help=f"the largest automatic sigma, metres: it sizes the compiled kernels (default "
        f"{AUTO_SIGMA_MAX:g}; a noisier sensor may need more)")),
    "params": Option(("--params",), dict(
        default=None, metavar="PARAMS.json",
        help="perception parameters from a file (jaxcloth calibrate writes them); a sigma in it is used "
        "as given (--sigma overrides it)")),
    "rgb": Option(("--rgb",), dict(
        nargs="+", default=None, metavar="COLOUR",
        help="colour images registered to the depth (the same pixels), matched by file stem; files, "
        "folders or globs: the garment mask comes from colour (table GMM and GrabCut)")),
    "out": Option(("--out",), dict(default="results/perceive", help="output folder (overlay PNG, JSON)")),
    "json": Option(("--json",), dict(default=None, help="JSON output file (default OUT/perception.json)")),
}  # fmt: skip


def _build(parser) -> None:
    add_options(parser, PERCEPTION_OPTIONS, PERCEPTION_OPTIONS)


def _check_sigma(name: str, value: float | None) -> None:
    """A ``--sigma``-like option in PerceptionParams' range of sigma, metres."""
    lo, hi = PerceptionParams.leaf_range("sigma")
    if value is not None and not lo <= value <= hi:
        raise InputError(f"--{name} {value!r} is outside [{lo}, {hi}] m (metres)")


def _run(args) -> int:
    from jaxcloth.overlay import overlay_png
    from jaxcloth.perceive_files import (
        COLOUR_SUFFIXES,
        DEPTH_SUFFIXES,
        expand_inputs,
        perceive_file,
        perceive_files,
    )

    if args.depth_scale is not None and not (math.isfinite(args.depth_scale) and args.depth_scale > 0):
        raise InputError(
            f"--depth-scale must be a positive number of metres per unit, got {args.depth_scale}"
        )
    _check_sigma("sigma", args.sigma)
    _check_sigma("sigma-max", args.sigma_max)
    paths = expand_inputs(args.depth)
    if not paths:
        raise InputError(f"no depth files in {' '.join(args.depth)} ({', '.join(DEPTH_SUFFIXES)})")
    out = Path(args.out)
    rgb = expand_inputs(args.rgb or [], COLOUR_SUFFIXES)
    params, sigma = None, args.sigma
    if args.params is not None:
        from jaxcloth.params_file import read_params_file

        values, _ = read_params_file(args.params)
        if sigma is None:
            sigma = values.get("sigma")
        values.pop("sigma", None)
        params = PerceptionParams(**values)
    if args.sigma_max is not None:
        params = (params or PerceptionParams()).replace(sigma_auto=True, sigma_max=args.sigma_max)
    if len(paths) > 1:
        if args.json:
            raise InputError("--json names one file: with several inputs the reports go to OUT/<stem>/")
        rows = perceive_files(
            paths, out, sigma=sigma, intrinsics=args.intrinsics, depth_scale=args.depth_scale, rgb=rgb,
            params=params,
        )  # fmt: skip
        bad = [r for r in rows if r["status"] != "ok"]
        for r in bad:
            print(f"jaxcloth perceive: error: {r['source']}: {r['error']}", file=sys.stderr)
        ok = [r for r in rows if r["status"] == "ok"]
        ms = sorted(float(r["ms"]) for r in ok)
        tail = f", median {ms[len(ms) // 2]:.0f} ms per frame" if ms else ""
        print(f"{len(ok)} of {len(rows)} frames perceived{tail} -> {out}/<stem>/, {out / 'summary.csv'}")
        return 0 if not bad else (3 if ok else 2)
    if len(rgb) > 1:
        raise InputError(f"one depth file takes one --rgb image, got {len(rgb)}")
    features, report, notes, _, _ = perceive_file(
        paths[0], params=params, sigma=sigma, intrinsics=args.intrinsics, depth_scale=args.depth_scale,
        rgb=rgb[0] if rgb else None,
    )  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    json_path = Path(args.json) if args.json else out / "perception.json"
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(report, indent=2))
    overlay = out / "overlay.png"
    overlay_png(features, overlay)
    for n in notes:
        print(f"note: {n}", file=sys.stderr)
    print(
        f"{len(report['wrinkles'])} wrinkles, halt={report['halt']}, "
        f"{len(report['grasp_candidates'])} grasp candidates -> {json_path}, {overlay}"
    )
    return 0


PERCEIVE = Command(
    "perceive",
    "wrinkles, halting and grasp candidates of one depth map",
    _build,
    _run,
    (
        "jaxcloth perceive ../shared/data/real/clopema_ctu/cloD00023.png --out results/cloD00023",
        "jaxcloth perceive cloud.ply --sigma 0.012 --json results/cloud.json",
        "jaxcloth perceive ../shared/data/real/clopema_ctu/cloD*.png --out results/clopema",
    ),
)
