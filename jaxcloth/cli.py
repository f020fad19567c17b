"""The ``jaxcloth`` command.

    jaxcloth perceive DEPTH [--intrinsics K.json] [--depth-scale S] [--out DIR] [--json FILE]
    jaxcloth flatten --episodes N --garment G --arms dual|single --sensor ideal|xtion|stereo
                     --seed S --out DIR
    jaxcloth sweep --param NAME --values 0.9,1.1,1.3 --episodes N --out DIR

A bad input (missing file, unknown extension, 3-channel PNG, no valid depth, an unknown garment
or parameter) prints a one-line error and exits with status 2. ``flatten`` and ``sweep`` append
to ``DIR/episodes.jsonl`` as episodes finish; run the same command again to resume.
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


def _episode_config(args, **extra):
    from envs.episode import EpisodeConfig

    return EpisodeConfig(
        garment=args.garment,
        sensor=args.sensor,
        arms=args.arms,
        start=args.start,
        max_iterations=args.max_iterations,
        resolution=args.resolution,
        **extra,
    )


def _flatten(args) -> int:
    from envs.episode import read_records, run_episodes, summarize

    config = _episode_config(args)
    seeds = range(args.seed, args.seed + args.episodes)
    run_episodes(config, seeds, batch=args.batch, threads=args.threads, out_dir=args.out)
    key = config.key()
    recs = [
        r
        for r in read_records(Path(args.out) / "episodes.jsonl")
        if all(r.get(k) == v for k, v in key.items()) and r["seed"] in set(seeds)
    ]
    s = summarize(recs)
    print(
        f"{s['episodes']} episodes ({args.garment}, {args.arms} arm, {args.sensor}): "
        f"RNI {s['rni_mean']:.2f} ± {s['rni_std']:.2f}, halted flat {100 * s['halted_flat']:.0f} %, "
        f"coverage {s['initial_coverage']:.3f} -> {s['final_coverage']:.3f}, "
        f"dual-arm success {100 * s['dual_arm_success_rate']:.1f} %, failed {s['failed']}"
        f" -> {Path(args.out) / 'episodes.jsonl'}"
    )
    return 0


def _sweep(args) -> int:
    from envs.sweep import parse_values, plot_sweep, run_sweep

    values = parse_values(args.values)
    if not values:
        raise ValueError("--values is empty")
    config = _episode_config(args)
    seeds = range(args.seed, args.seed + args.episodes)
    t = run_sweep(config, args.param, values, seeds, args.out, batch=args.batch, threads=args.threads)
    plot_sweep([t], Path(args.out) / f"sweep_{args.param}.png")
    print(f"{'value':>10} {'episodes':>8} {'RNI':>12} {'coverage':>16} {'flat':>6}")
    for r in t["rows"]:
        print(
            f"{r['value']:10.4g} {r['episodes']:8d} {r['rni_mean']:6.2f} ± {r['rni_se']:.2f} "
            f"{r['final_coverage']:8.3f} ± {r['coverage_se']:.3f} {100 * r['halted_flat']:5.0f}%"
        )
    print(f"best {args.param} = {t['best']}")
    return 0


def _episode_args(p, episodes: int):
    p.add_argument("--episodes", type=int, default=episodes, help="episodes (per value for sweep)")
    p.add_argument("--garment", default="towel", help="towel, tshirt, shorts, ...")
    p.add_argument("--arms", default="dual", choices=("dual", "single"))
    p.add_argument("--sensor", default="ideal", choices=("ideal", "xtion", "stereo"))
    p.add_argument("--start", default="crumpled", choices=("crumpled", "single_wrinkle", "flat"))
    p.add_argument("--seed", type=int, default=0, help="first episode seed (seeds S, S+1, ...)")
    p.add_argument("--max-iterations", type=int, default=30, help="iteration cap")
    p.add_argument("--resolution", type=int, default=25, help="garment vertices per side")
    p.add_argument("--batch", type=int, default=16, help="worlds simulated together")
    p.add_argument("--threads", type=int, default=None, help="MuJoCo threads (default: all CPUs)")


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
    p = sub.add_parser("flatten", help="closed-loop flattening episodes in simulation")
    _episode_args(p, 16)
    p.add_argument("--out", default="results/flatten", help="output folder (episodes.jsonl, .csv)")
    p.set_defaults(func=_flatten)
    p = sub.add_parser("sweep", help="sweep one perception parameter over flattening episodes")
    _episode_args(p, 8)
    p.add_argument("--param", required=True, help="PerceptionParams leaf, e.g. coeff_spring")
    p.add_argument("--values", required=True, help="'0.9,1.1,1.3' or start:stop:count")
    p.add_argument("--out", default="results/sweep", help="output folder")
    p.set_defaults(func=_sweep)
    args = parser.parse_args(argv)

    from jaxcloth.io import InputError

    try:
        return args.func(args)
    except (InputError, ValueError) as e:
        print(f"jaxcloth {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
