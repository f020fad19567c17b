"""The ``jaxcloth`` command.

    jaxcloth perceive DEPTH [--intrinsics K.json] [--depth-scale S] [--out DIR] [--json FILE]

A bad input (missing file, unknown extension, 3-channel PNG, no valid depth) prints a one-line
error and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _perceive(args) -> int:
    from jaxcloth.geometry import PerceptionParams, perceive
    from jaxcloth.io import features_to_json, load_frame, overlay_png, suggest_sigma

    frame, notes = load_frame(args.depth, intrinsics=args.intrinsics, depth_scale=args.depth_scale)
    sigma = args.sigma
    if sigma is None:
        sigma = round(suggest_sigma(frame), 4)
        notes.append(
            f"curvature smoothing sigma = {sigma * 1e3:.1f} mm, chosen for the depth noise (--sigma)"
        )
    params = PerceptionParams(sigma=sigma)
    features = perceive(frame, params)
    report = features_to_json(features, source=str(args.depth), notes=notes)
    out = Path(args.out)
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="jaxcloth", description="jaxcloth: garment perception and flattening"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("perceive", help="wrinkles, halting and grasp candidates of one depth map")
    p.add_argument("depth", help="depth map: 16-bit PNG (mm by default), .npy (metres) or .ply point cloud")
    p.add_argument("--intrinsics", help="JSON with fx, fy, cx, cy (pixels)")
    p.add_argument(
        "--depth-scale", type=float, default=None, help="metres per depth unit (PNG default 0.001)"
    )
    p.add_argument(
        "--sigma",
        type=float,
        default=None,
        help="curvature smoothing scale, metres (default: from the noise)",
    )
    p.add_argument("--out", default="results/perceive", help="output folder (overlay PNG, JSON)")
    p.add_argument("--json", default=None, help="JSON output file (default OUT/perception.json)")
    p.set_defaults(func=_perceive)
    args = parser.parse_args(argv)

    from jaxcloth.io import InputError

    try:
        return args.func(args)
    except InputError as e:
        print(f"jaxcloth {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
