"""The ``jaxcloth`` command.

    jaxcloth perceive DEPTH... [--rgb COLOUR...] [--intrinsics K.json] [--depth-scale S] [--sigma M]
        [--out DIR] [--json FILE]
    jaxcloth flatten --episodes N --garment G --arms dual|single --sensor ideal|xtion|stereo
                     --seed S --out DIR [--starts BANK] [--workers W | --ray ADDRESS]
                     [--set NAME=VALUE ...] [--render N]
    jaxcloth sweep --param NAME --values 0.9,1.1,1.3 --episodes N --out DIR
                   [--starts BANK] [--workers W | --ray ADDRESS]
    jaxcloth tune --params A,B --ranges LO:HI,LO:HI --budget EPISODES [--objective rni] [--seed S]
                  [--starts BANK] [--workers W | --ray ADDRESS] --out DIR
    jaxcloth starts build --garment G --start crumpled --count N --seed S --out BANK
    jaxcloth match LEFT RIGHT [--calib FILE] [--out DIR] [--max-disparity D] [--max-vertical V]
    jaxcloth check [--golden FILE] [--data DIR] [--cases A,B] [--write FILE]

A bad input (missing file, unknown extension, 3-channel PNG, no valid depth, an unknown garment
or parameter, a bank of starts built for another scene or MuJoCo) prints a one-line error and
exits with status 2; an output folder another run is writing to, with status 1. ``perceive`` on
several frames reports each bad file and goes on: status 3 when some frames failed, 2 when all
did. ``flatten``,
``sweep``, ``tune`` and ``starts build`` write as they go; the same command again resumes.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from pathlib import Path


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (the usage is in ``--help``), exit status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


#: the largest count an argument takes (episodes, starts, a budget): far beyond any run, well
#: below what a list of jobs can hold
MOST = 10_000_000


def _int_at_least(low: int, most: int = MOST):
    """An argparse type: an int in ``[low, most]``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if not low <= value <= most:
            raise argparse.ArgumentTypeError(f"must be in [{low}, {most:,}], got {value}")
        return value

    parse.__name__ = f"int in [{low}, {most}]"
    return parse


_COUNT = _int_at_least(1)
#: seeds: NumPy's generators take any int >= 0; banks and records keep them as int64
_SEED = _int_at_least(0, 2**62)


def _perceive(args) -> int:
    from jaxcloth.errors import InputError
    from jaxcloth.frames import COLOUR_SUFFIXES, expand_inputs, perceive_file, perceive_files
    from jaxcloth.overlay import overlay_png

    if args.depth_scale is not None and not (math.isfinite(args.depth_scale) and args.depth_scale > 0):
        raise InputError(
            f"--depth-scale must be a positive number of metres per unit, got {args.depth_scale}"
        )
    if args.sigma is not None:
        from jaxcloth.geometry import PerceptionParams

        lo, hi = PerceptionParams.leaf_range("sigma")
        if not lo <= args.sigma <= hi:
            raise InputError(f"--sigma {args.sigma!r} is outside [{lo}, {hi}] m (metres)")
    paths = expand_inputs(args.depth)
    if not paths:
        raise InputError(
            f"no depth files in {' '.join(args.depth)} ({', '.join(('.png', '.npy', '.ply', '.pcd'))})"
        )
    out = Path(args.out)
    rgb = expand_inputs(args.rgb or [], COLOUR_SUFFIXES)
    params = None
    if args.sigma_max is not None:
        from jaxcloth.geometry import PerceptionParams

        lo, hi = PerceptionParams.leaf_range("sigma")
        if not lo <= args.sigma_max <= hi:
            raise InputError(f"--sigma-max {args.sigma_max!r} is outside [{lo}, {hi}] m (metres)")
        params = PerceptionParams(sigma_auto=True, sigma_max=args.sigma_max)
    if len(paths) > 1:
        if args.json:
            raise InputError("--json names one file: with several inputs the reports go to OUT/<stem>/")
        rows = perceive_files(
            paths,
            out,
            sigma=args.sigma,
            intrinsics=args.intrinsics,
            depth_scale=args.depth_scale,
            rgb=rgb,
            params=params,
        )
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
        paths[0],
        params=params,
        sigma=args.sigma,
        intrinsics=args.intrinsics,
        depth_scale=args.depth_scale,
        rgb=rgb[0] if rgb else None,
    )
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


def _match(args) -> int:
    import cv2
    import numpy as np

    from jaxcloth.errors import InputError
    from jaxcloth.stereo import MatchParams, StereoCalibration, match, rectify, to_gray

    images = []
    for path in (Path(args.left), Path(args.right)):
        if not path.exists():
            raise InputError(f"image not found: {path}")
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"cannot read {path} as an image")
        if img.ndim == 3:
            img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
        images.append(to_gray(img))
    left, right = images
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
        max_disparity=args.max_disparity,
        min_disparity=args.min_disparity,
        max_vertical=args.max_vertical,
        levels=args.levels,
    )
    disp = match(left, right, params)
    field = np.asarray(disp.field, np.float32)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "disparity.npy", field)
    d = field[..., 0]
    ok = np.isfinite(d)
    lo, hi = np.percentile(d[ok], [1, 99]) if ok.any() else (0.0, 1.0)
    u8 = np.clip((np.nan_to_num(d, nan=lo) - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    colour = cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)
    colour[~ok] = 0
    cv2.imwrite(str(out / "disparity.png"), colour)
    written = ["disparity.npy", "disparity.png"]
    if calib is not None:
        from jaxcloth.stereo import depth_from_disparity, triangulate

        if rect is not None:
            depth = depth_from_disparity(d, rect["P1"][0, 0], calib.baseline)
        else:
            depth = triangulate(d, field[..., 1], calib.K1, calib.D1, calib.K2, calib.D2, calib.R, calib.T)[
                ..., 2
            ]
        np.save(out / "depth.npy", depth.astype(np.float32))
        written.append("depth.npy")
    print(
        f"{100 * ok.mean():.1f} % valid, median d {np.nanmedian(d) if ok.any() else float('nan'):.2f} px, "
        f"median |d_y| {np.nanmedian(np.abs(field[..., 1])) if ok.any() else float('nan'):.2f} px -> "
        + ", ".join(str(out / w) for w in written)
    )
    return 0


def _check(args) -> int:
    """Reproduce the golden records here; 0 when every record agrees, 1 when one differs."""
    from envs import golden
    from jaxcloth.reproducibility import fingerprint

    cases = [c.strip() for c in args.cases.split(",") if c.strip()] if args.cases else list(golden.CASES)
    unknown = sorted(set(cases) - set(golden.CASES))
    if unknown:
        raise ValueError(f"--cases: unknown {unknown}; the cases are {', '.join(golden.CASES)}")
    data = Path(args.data) if args.data else None
    if data is not None and not data.is_dir():
        raise FileNotFoundError(f"--data {data}: no such folder (the shared real data, shared/data/real)")
    args.golden = args.golden or str(golden.GOLDEN_PATH)
    want = None if args.write else golden.load(args.golden)
    if want is not None:
        cases = [c for c in cases if c in want["records"]]
    fp = fingerprint()
    print(f"jaxcloth check: {fp['cpu']} ({', '.join(fp['cpu_flags'])}); XLA {fp['xla_isa']}, "
          f"NumPy {fp['numpy_dispatch']}, torch {fp['torch_capability']}, "
          f"OpenBLAS {fp['openblas_core']}")  # fmt: skip
    late = [f"{k} ({how})" for k, (_, how) in fp["pins"].items() if how.startswith("not pinned")]
    if late:
        print(f"note: {'; '.join(late)}: import jaxcloth first")
    have = golden.make_golden(cases, data=data, workers=args.workers)
    if args.write:
        golden.write(have, args.write)
        print(f"golden records of {', '.join(have['records'])} -> {args.write}")
        return 0
    if "real_frames" in want["records"] and "real_frames" not in have["records"]:
        print("note: real_frames not checked (give --data shared/data/real)")
    lines = golden.compare(want, have)
    n = sum(len(v) for k, v in want["records"].items() if k in have["records"])
    if lines:
        for line in lines:
            print(f"DIFFERS {line}")
        fp_diff = golden.fingerprint_differences(want, have)
        print(f"jaxcloth check: {len(lines)} of {n} records differ from {args.golden}"
              + (f" (this process differs in: {'; '.join(fp_diff)})" if fp_diff else ""))  # fmt: skip
        return 1
    print(f"jaxcloth check: all {n} records of {', '.join(have['records'])} agree with {args.golden}")
    return 0


def parse_settings(items) -> tuple:
    """``("NAME=VALUE", ...)`` → ``((name, value), ...)`` of
    :class:`~jaxcloth.geometry.PerceptionParams` array leaves, each checked against its
    :meth:`~jaxcloth.geometry.PerceptionParams.leaf_range` (``ValueError`` names the problem)."""
    from jaxcloth.geometry import PerceptionParams

    out = {}
    for item in items or ():
        name, eq, text = item.partition("=")
        name = name.strip()
        if not eq:
            raise ValueError(f"--set wants NAME=VALUE, got {item!r}")
        lo, hi = PerceptionParams.leaf_range(name)
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"--set {name}: {text!r} is not a number") from None
        if not (lo <= value <= hi) or value != value:
            raise ValueError(f"--set {name}={text} is out of range [{lo:g}, {hi:g}]")
        out[name] = value
    return tuple(out.items())


def _episode_config(args, **extra):
    from envs.config import EpisodeConfig

    settings = parse_settings(getattr(args, "set", None))
    if settings:
        extra["perception"] = settings
    return EpisodeConfig(
        garment=args.garment,
        sensor=args.sensor,
        arms=args.arms,
        start=args.start,
        max_iterations=args.max_iterations,
        resolution=args.resolution,
        table_contact=args.table_contact,
        **extra,
    )


def _executor_args(args) -> dict:
    """``run_episodes``' executor arguments from ``--workers`` / ``--ray`` (one of them)."""
    if args.ray is not None and args.workers != 1:
        raise ValueError("give --workers or --ray, not both")
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    return {"workers": args.workers, "ray": args.ray}


def _flatten(args) -> int:
    from envs.episode import run_episodes, summarize

    config = _episode_config(args)
    seeds = range(args.seed, args.seed + args.episodes)
    recs = run_episodes(
        config,
        seeds,
        batch=args.batch,
        threads=args.threads,
        out_dir=args.out,
        starts=args.starts,
        render=args.render,
        **_executor_args(args),
    )
    s = summarize(recs)
    print(
        f"{s['episodes']} episodes ({args.garment}, {args.arms} arm, {args.sensor}): "
        f"RNI {s['rni_mean']:.2f} ± {s['rni_std']:.2f}, halted flat {100 * s['halted_flat']:.0f} %, "
        f"coverage {s['initial_coverage']:.3f} -> {s['final_coverage']:.3f}, "
        f"dual-arm success {100 * s['dual_arm_success_rate']:.1f} %, failed {s['failed']}"
        f" -> {Path(args.out) / 'episodes.jsonl'}"
    )
    if args.render:
        print(f"renders (contact sheet and video per episode) -> {Path(args.out) / 'renders'}")
    return 0


def _sweep(args) -> int:
    from envs.sweep import parse_values, plot_sweep, run_sweep

    values = parse_values(args.values)
    if not values:
        raise ValueError("--values is empty")
    config = _episode_config(args)
    seeds = range(args.seed, args.seed + args.episodes)
    t = run_sweep(
        config,
        args.param,
        values,
        seeds,
        args.out,
        batch=args.batch,
        threads=args.threads,
        starts=args.starts,
        **_executor_args(args),
    )
    plot_sweep([t], Path(args.out) / f"sweep_{args.param}.png")
    print(f"{'value':>10} {'episodes':>8} {'RNI':>12} {'coverage':>16} {'flat':>6}")
    for r in t["rows"]:
        print(
            f"{r['value']:10.4g} {r['episodes']:8d} {r['rni_mean']:6.2f} ± {r['rni_se']:.2f} "
            f"{r['final_coverage']:8.3f} ± {r['coverage_se']:.3f} {100 * r['halted_flat']:5.0f}%"
        )
    print(f"best {args.param} = {t['best']}")
    return 0


def _tune(args) -> int:
    from envs.tune import tune_episodes

    names = [n.strip() for n in args.params.split(",") if n.strip()]
    parts = [r.split(":") for r in args.ranges.split(",")]
    if any(len(p) != 2 for p in parts) or len(parts) != len(names):
        raise ValueError(
            f"--ranges needs LOW:HIGH for each of the {len(names)} parameters, got {args.ranges!r}"
        )
    from jaxcloth.geometry import PerceptionParams

    ranges = []
    for n, (a, b) in zip(names, parts):
        lo, hi = float(a), float(b)
        dlo, dhi = PerceptionParams.leaf_range(n)
        if not (dlo <= lo < hi <= dhi):
            raise ValueError(f"--ranges {n}: {a}:{b} must have low < high inside [{dlo:g}, {dhi:g}]")
        ranges.append((lo, hi))
    if args.budget < 1:
        raise ValueError(f"--budget must be >= 1, got {args.budget}")
    config = _episode_config(args)
    baseline = None
    if args.baseline == "sim":
        from envs.loop import setup

        params = setup(config, 1, 1).params
        baseline = [float(getattr(params, n)) for n in names]
    result = tune_episodes(
        config, names, ranges, args.budget, args.out, objective=args.objective, candidates=args.candidates,
        eta=args.eta, seed=args.seed, first_seed=args.seed, baseline=baseline, method=args.method,
        proposals=args.proposals, batch=args.batch, threads=args.threads, starts=args.starts,
        **_executor_args(args),
    )  # fmt: skip
    best = result["best"]
    lo, hi = best["paired_difference_ci95"]
    setting = ", ".join(f"{k}={v:.4g}" for k, v in best["values"].items())
    print(
        f"best {setting}: {args.objective} {best['score']:.3f} against the baseline's "
        f"{best['baseline_score']:.3f} (paired difference {best['paired_difference']:+.3f}, "
        f"95 % CI [{lo:+.3f}, {hi:+.3f}], {best['seeds']} seeds); "
        f"final coverage {best['final_coverage']:.3f} vs {best['baseline_coverage']:.3f}; "
        f"{result['episodes']} episodes -> {Path(args.out) / 'tune.json'}"
    )
    print(
        "check it on fresh seeds: jaxcloth flatten "
        + " ".join(f"--set {k}={v:.6g}" for k, v in best["values"].items())
    )
    return 0


def _starts_build(args) -> int:
    from envs.config import EpisodeConfig
    from envs.starts import build_bank

    if args.count < 1:
        raise ValueError(f"--count must be >= 1, got {args.count}")
    config = EpisodeConfig(
        garment=args.garment, start=args.start, resolution=args.resolution, table_contact=args.table_contact
    )
    bank = build_bank(
        config, range(args.seed, args.seed + args.count), args.out, batch=args.batch, threads=args.threads
    )
    man = bank.manifest
    print(
        f"{len(bank)} {args.start} {args.garment} starts (seeds {min(bank.seeds)}-{max(bank.seeds)}, "
        f"{len(bank.manifests)} shards, MuJoCo {man['mujoco']}) -> {args.out}"
    )
    return 0


def _episode_args(p, episodes: int):
    p.add_argument("--episodes", type=_int_at_least(1 if episodes else 0), default=episodes,
                   help="episodes (per value for sweep)")  # fmt: skip
    _scene_args(p)
    p.add_argument("--arms", default="dual", choices=("dual", "single"))
    p.add_argument("--sensor", default="ideal", choices=("ideal", "xtion", "stereo"))
    p.add_argument("--seed", type=_SEED, default=0, help="first episode seed (seeds S, S+1, ...)")
    p.add_argument("--max-iterations", type=_int_at_least(0, 10_000), default=30, help="iteration cap")
    p.add_argument("--batch", type=_int_at_least(1, 4096), default=16,
                   help="worlds simulated together (per worker or actor)")  # fmt: skip
    p.add_argument("--threads", type=_int_at_least(1, 4096), default=None,
                   help="MuJoCo threads in all (default: all CPUs)")  # fmt: skip
    p.add_argument(
        "--starts",
        default=None,
        metavar="BANK",
        help="a bank of starts (jaxcloth starts build): its seeds start from it, bit-exactly, instead "
        "of being simulated (the same records); a bank of another scene or MuJoCo is refused",
    )
    p.add_argument(
        "--workers",
        type=_int_at_least(1, 4096),
        default=1,
        help="local worker processes, each with its own batch and threads/workers MuJoCo threads (2 keeps "
        "both cores of a 2-core machine busy; each pays a 30-60 s start); the same records",
    )
    p.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS",
        help="run on a Ray cluster (host:port of its head, or 'local' to start one here): one actor per "
        "CPU; needs the ray extra (pip install 'jaxcloth[ray]'); the same records",
    )


def _scene_args(p):
    p.add_argument("--garment", default="towel", help="towel, tshirt, shorts, ...")
    p.add_argument("--start", default="crumpled", choices=("crumpled", "single_wrinkle", "flat"))
    p.add_argument("--resolution", type=_int_at_least(3, 200), default=25, help="garment vertices per side")
    p.add_argument(
        "--table-contact",
        default="vertex",
        choices=("vertex", "element"),
        help="cloth-table contact: vertex spheres (default) or MuJoCo's flex elements (3.5x slower)",
    )


def _examples(*lines: str) -> str:
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)


def main(argv: list[str] | None = None) -> int:
    raw = argparse.RawDescriptionHelpFormatter
    parser = _Parser(
        prog="jaxcloth",
        description="jaxcloth: garment perception and flattening",
        formatter_class=raw,
        epilog=_examples(
            "jaxcloth perceive depth.png --out results/perceive",
            "jaxcloth flatten --episodes 64 --garment towel --out results/towel",
            "jaxcloth starts build --garment towel --count 1000 --out banks/towel",
        ),
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    p = sub.add_parser(
        "perceive",
        help="wrinkles, halting and grasp candidates of one depth map",
        formatter_class=raw,
        epilog=_examples(
            "jaxcloth perceive ../shared/data/real/clopema_ctu/cloD00023.png --out results/cloD00023",
            "jaxcloth perceive cloud.ply --sigma 0.012 --json results/cloud.json",
            "jaxcloth perceive ../shared/data/real/clopema_ctu/cloD*.png --out results/clopema",
        ),
    )
    p.add_argument(
        "depth",
        nargs="+",
        help="depth maps: 16-bit PNG (mm by default), .npy (metres), .ply or .pcd point clouds; "
        "files, folders or globs (several: OUT/<stem>/ each and OUT/summary.csv)",
    )
    p.add_argument("--intrinsics", help="JSON with fx, fy, cx, cy (pixels)")
    p.add_argument(
        "--depth-scale", type=float, default=None, help="metres per depth unit (PNG default 0.001)"
    )
    p.add_argument(
        "--sigma",
        type=float,
        default=None,
        help="curvature smoothing scale, metres (default: from the noise and creases, chosen "
        "inside the compiled perception, at most --sigma-max)",
    )
    p.add_argument(
        "--sigma-max",
        type=float,
        default=None,
        help="the largest automatic sigma, metres: it sizes the compiled kernels (default 0.016; "
        "a noisier sensor may need more)",
    )
    p.add_argument(
        "--rgb",
        nargs="+",
        default=None,
        metavar="COLOUR",
        help="colour images registered to the depth (the same pixels), matched by file stem; files, "
        "folders or globs: the garment mask comes from colour (table GMM and GrabCut)",
    )
    p.add_argument("--out", default="results/perceive", help="output folder (overlay PNG, JSON)")
    p.add_argument("--json", default=None, help="JSON output file (default OUT/perception.json)")
    p.set_defaults(func=_perceive)
    p = sub.add_parser(
        "flatten",
        help="closed-loop flattening episodes in simulation",
        formatter_class=raw,
        epilog=_examples(
            "jaxcloth flatten --episodes 64 --garment towel --seed 0 --render 2 --out results/towel",
            "jaxcloth flatten --episodes 1000 --starts banks/towel --workers 2 --out results/towel1000",
            "jaxcloth flatten --episodes 200 --starts banks/towel --ray 127.0.0.1:6379 --out results/ray",
        ),
    )
    _episode_args(p, 16)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a perception parameter (a PerceptionParams array leaf, e.g. coeff_spring=2.5; "
        "repeatable): check a tuned setting on fresh seeds",
    )
    p.add_argument(
        "--render",
        type=_int_at_least(0),
        default=0,
        metavar="N",
        help="render the first N episodes run: OUT/renders/<seed>/sheet.png (one row per iteration: "
        "the cell camera, the height map with the chosen wrinkle and grasp points, the planned pull) "
        "and episode.mp4; the records are the same",
    )
    p.add_argument("--out", default="results/flatten", help="output folder (episodes.jsonl, .csv)")
    p.set_defaults(func=_flatten)
    p = sub.add_parser(
        "sweep",
        help="sweep one perception parameter over flattening episodes",
        formatter_class=raw,
        epilog=_examples(
            "jaxcloth sweep --param coeff_spring --values 1.1,2.2,2.75 --episodes 16 --out results/sweep",
            "jaxcloth sweep --param halt_distance --values 0.003:0.015:5 --starts banks/towel --workers 2 "
            "--out results/sweep",
        ),
    )
    _episode_args(p, 8)
    p.add_argument("--param", required=True, help="PerceptionParams leaf, e.g. coeff_spring")
    p.add_argument("--values", required=True, help="'0.9,1.1,1.3' or start:stop:count")
    p.add_argument("--out", default="results/sweep", help="output folder")
    p.set_defaults(func=_sweep)
    p = sub.add_parser(
        "tune",
        help="tune perception parameters by successive halving over paired seeds",
        formatter_class=raw,
        epilog=_examples(
            "jaxcloth tune --params coeff_spring --ranges 0.9:4.0 --budget 192 --out results/tune",
            "jaxcloth tune --params coeff_spring,halt_distance,min_k_max --ranges 0.9:4.0,0.003:0.015,0.5:3 "
            "--budget 1200 --starts banks/towel --workers 2 --out results/tune3",
        ),
    )
    _episode_args(p, 0)
    p.add_argument("--params", required=True, help="comma-separated PerceptionParams leaves")
    p.add_argument("--ranges", required=True, help="LOW:HIGH per parameter, comma-separated")
    p.add_argument("--budget", type=_COUNT, required=True, help="episodes in all (the baseline's included)")
    p.add_argument("--objective", default="rni", help="rni (at the baseline's coverage), rni_any or coverage")
    p.add_argument("--candidates", type=_int_at_least(1, 10_000), default=8,
                   help="points drawn (scrambled Sobol)")  # fmt: skip
    p.add_argument("--eta", type=_int_at_least(2, 100), default=2,
                   help="keep 1/eta of the candidates per round")  # fmt: skip
    p.add_argument("--method", default="sobol", choices=("sobol", "lhs"))
    p.add_argument(
        "--proposals", action=argparse.BooleanOptionalAction, default=True,
        help="add a response-surface candidate per round from the second on (envs.tune; default on)",
    )  # fmt: skip
    p.add_argument(
        "--baseline", default="paper", choices=("paper", "sim"),
        help="the reference: the paper's PerceptionParams defaults or the sim's perception_params",
    )  # fmt: skip
    p.add_argument("--out", default="results/tune", help="output folder (records, tune.json, tune.png)")
    p.set_defaults(func=_tune)
    p = sub.add_parser(
        "starts",
        help="banks of episode starts, simulated once and shared",
        formatter_class=raw,
        epilog=_examples(
            "jaxcloth starts build --garment towel --count 1000 --seed 0 --out banks/towel",
            "jaxcloth starts build --garment shorts --start crumpled --count 64 --out banks/shorts",
        ),
    )
    starts = p.add_subparsers(dest="action", required=True, parser_class=_Parser)
    b = starts.add_parser(
        "build",
        help="simulate starts and write them to a bank (resumes)",
        formatter_class=raw,
        epilog=_examples(
            "jaxcloth starts build --garment towel --count 8 --seed 4242 --out banks/towel",
            "jaxcloth starts build --garment tshirt --count 500 --batch 16 --out banks/tshirt",
        ),
    )
    _scene_args(b)
    b.add_argument("--count", type=_COUNT, required=True, help="starts (seeds S .. S + count - 1)")
    b.add_argument("--seed", type=_SEED, default=0, help="first seed")
    b.add_argument("--batch", type=_int_at_least(1, 4096), default=16,
                   help="worlds simulated together; one shard each")  # fmt: skip
    b.add_argument("--threads", type=_int_at_least(1, 4096), default=None,
                   help="MuJoCo threads (default: all CPUs)")  # fmt: skip
    b.add_argument("--out", required=True, metavar="BANK", help="the bank's folder")
    b.set_defaults(func=_starts_build)
    p = sub.add_parser(
        "match",
        help="2-D disparity of a stereo pair (coarse-to-fine, JAX)",
        formatter_class=raw,
        epilog=_examples(
            "jaxcloth match left.png right.png --max-disparity 128 --out results/match",
            "jaxcloth match left.png right.png --calib stereo.yaml --rectify --out results/match",
        ),
    )
    p.add_argument("left", help="left image (PNG, JPEG, ...)")
    p.add_argument("right", help="right image, same size")
    p.add_argument("--calib", default=None, help="stereo calibration (OpenCV YAML or JSON): writes depth")
    p.add_argument("--rectify", action="store_true", help="rectify with --calib before matching")
    p.add_argument("--max-disparity", type=_int_at_least(1, 4096), default=64, help="px")
    p.add_argument("--min-disparity", type=_int_at_least(0, 4096), default=0, help="px")
    p.add_argument("--max-vertical", type=_int_at_least(0, 256), default=2,
                   help="vertical disparity searched either way, px")  # fmt: skip
    p.add_argument("--levels", type=_int_at_least(1, 12), default=3, help="pyramid levels")
    p.add_argument("--out", default="results/match", help="output folder")
    p.set_defaults(func=_match)
    p = sub.add_parser(
        "check",
        help="reproduce the golden records on this machine (under two minutes)",
        formatter_class=raw,
        epilog=_examples(
            "jaxcloth check",
            "jaxcloth check --data ../shared/data/real",
            "jaxcloth check --cases flatten_ideal,grasp",
        ),
    )
    p.add_argument("--golden", default=None,
                   help="the golden records (default: the package's, envs/golden_records.json)")  # fmt: skip
    p.add_argument("--data", default=None, help="the shared real data folder: checks real_frames too")
    p.add_argument("--cases", default=None, help="comma-separated subset of the cases")
    p.add_argument("--write", default=None, metavar="FILE",
                   help="write this machine's records as golden to FILE")  # fmt: skip
    p.add_argument("--workers", type=_int_at_least(1, 64), default=2,
                   help="processes running the cases at once (default 2: both cores of 2)")  # fmt: skip
    p.set_defaults(func=_check)
    args = parser.parse_args(argv)

    from envs.results import FolderBusy
    from jaxcloth.compile_cache import enable_compilation_cache
    from jaxcloth.errors import InputError

    enable_compilation_cache()

    def one_line(message, category, filename, lineno, file=None, line=None):
        print(f"jaxcloth {args.command}: warning: {message}", file=sys.stderr)

    warnings.showwarning = one_line
    try:
        return args.func(args)
    except (InputError, ValueError, OSError) as e:  # OSError: a path that is not what it must be
        print(f"jaxcloth {args.command}: error: {e}", file=sys.stderr)
        return 2
    except FolderBusy as e:
        print(f"jaxcloth {args.command}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
