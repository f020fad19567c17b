"""``jaxcloth calibrate``: a sensor's perception parameters fitted by gradient to the simulator's truth."""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path

from jaxcloth.cli.options import COUNT, Command, int_at_least
from jaxcloth.errors import InputError

__all__ = ["CALIBRATE", "HELD_OUT_ANGLES", "start_settings"]

#: the held-out placed wrinkles: 3 cm crests, 10 cm footprints at every 15° (the towel cases of
#: experiments/bench_perception_accuracy.py)
HELD_OUT_ANGLES = tuple(15.0 * k for k in range(12))


def _build(p) -> None:
    from envs.commands.episode_options import add_episode_options

    add_episode_options(
        p,
        ("sensor", "starts", "seed", "threads", "set", "params"),
        sensor=dict(required=True, default=None, help="the sensor to calibrate: stereo, xtion or ideal"),
        set=dict(
            help="start from this value of a perception parameter instead of the sensor's default "
            "(NAME=VALUE, repeatable; a --keep parameter is held there), e.g. a setting tuned on the "
            "episodes' truth"
        ),
        params=dict(
            help="start from a parameter file's values (--set overrides single values; a file made "
            "for another sensor is refused)"
        ),
        starts=dict(
            required=True,
            help="a bank of wrinkled starts (jaxcloth starts build): its first seeds "
            "train, the next are held out",
        ),
        seed=dict(help="the placed wrinkles' seed"),
    )
    p.add_argument(
        "--out",
        required=True,
        type=Path,
        metavar="PARAMS.json",
        help="the parameter file (also PARAMS.png: the loss curve)",
    )
    p.add_argument("--placed", type=COUNT, default=12, help="placed wrinkles to train on (12)")
    p.add_argument(
        "--states", type=COUNT, default=5, help="bank starts to train on, each drawn in 5 ways (5)"
    )
    p.add_argument(
        "--held-out", type=COUNT, default=4, help="bank starts held out, after the training ones (4)"
    )
    p.add_argument(
        "--keep",
        default="",
        metavar="NAME[,NAME...]",
        help="parameters held at their starting values (the sensor's defaults, or --set's; of sigma, "
        "min_k_max, plane_eps, garment_height, garment_noise_factor, coeff_spring, halt_distance; e.g. "
        "coeff_spring, the pull's gain)",
    )
    p.add_argument(
        "--reference-sigma",
        type=_metres,
        default=None,
        metavar="M",
        help="compare the curvature with the truth's at this fixed scale, m (default: at the "
        "perception's own sigma)",
    )
    p.add_argument("--rounds", type=int_at_least(1, 20), default=3, help="hard-pipeline rounds (3)")
    p.add_argument(
        "--maxiter", type=int_at_least(1, 1000), default=12, help="L-BFGS-B iterations a round (12)"
    )


def _metres(text: str) -> float:
    """An argparse type: a length in (0, 0.1] m."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of metres") from None
    if not (math.isfinite(value) and 0 < value <= 0.1):
        raise argparse.ArgumentTypeError(f"must be in (0, 0.1] m (metres, not millimetres?), got {text}")
    return value


def start_settings(args) -> tuple:
    """The perception overrides the calibration starts from (``--params``, then ``--set``), as
    ``((name, value), ...)``; ``InputError`` names a bad one."""
    from envs.commands.episode_options import perception_settings

    try:
        return perception_settings(args)
    except InputError:
        raise
    except ValueError as e:
        raise InputError(str(e)) from None


def _frames(sensor, bank_path, args, start=()):
    import numpy as np

    from envs.calibration_data import concat, placed_at, placed_frames, state_frames
    from envs.config import EpisodeConfig
    from envs.loop import setup
    from envs.starts import StartBank

    bank = StartBank(bank_path)
    need = args.states + args.held_out
    seeds = bank.seeds[:need]
    if len(seeds) < need:
        raise InputError(
            f"--starts {bank_path}: the bank has {len(bank)} starts, --states + --held-out need {need}"
        )
    sc = bank.manifest["scene"]
    try:
        cfg_s = EpisodeConfig(
            sensor=sensor,
            garment=sc["garment"],
            start=sc["start"],
            resolution=sc["resolution"],
            table_contact=sc["table_contact"],
            perception=start,
        )
    except (KeyError, ValueError) as e:
        raise InputError(f"--starts {bank_path}: not a bank this version reads ({e})") from None
    cfg_p = dataclasses.replace(cfg_s, start="flat")
    n = max(args.placed, len(HELD_OUT_ANGLES))
    wp = setup(cfg_p, n, args.threads)
    try:
        train_p = placed_frames(wp, args.placed, args.seed)
        test_p = placed_at(wp, np.deg2rad(HELD_OUT_ANGLES), 0.03, 0.10, key_base=10_000)
    finally:
        wp.close()
    ws = setup(cfg_s, max(args.states, args.held_out), args.threads)
    try:
        try:
            bank.check(cfg_s, ws.sim)
        except ValueError as e:
            raise InputError(f"--starts {bank_path}: {e}") from None
        train_s = state_frames(ws, bank, seeds[: args.states])
        test_s = state_frames(ws, bank, seeds[args.states :], key_base=20_000)
        params = ws.params
        scene = ws.sim.scene
    finally:
        ws.close()
    return concat([train_p, train_s]), concat([test_p, test_s]), params, scene


def _run(args) -> int:
    from envs.calibrate import CALIBRATED, calibrate, fitted_names
    from envs.calibration_scores import hard_scores, soft_scores
    from envs.calibration_truth import FrameTruths, wrinkle_excesses
    from jaxcloth.geometry import perceive_batch
    from jaxcloth.params_file import write_params_file

    keep = tuple(n.strip() for n in args.keep.split(",") if n.strip())
    try:
        fitted_names(keep)
    except ValueError as e:
        raise InputError(f"--keep {e}") from None
    if args.out.suffix != ".json":
        raise InputError(f"--out {args.out}: the parameter file is .json")
    if not Path(args.starts).is_dir():
        raise InputError(f"--starts {args.starts}: no bank of starts there")
    start = start_settings(args)
    t0 = time.perf_counter()
    train, test, params0, scene = _frames(args.sensor, args.starts, args, start)
    print(
        f"{len(train)} training and {len(test)} held-out {args.sensor} frames rendered "
        f"({time.perf_counter() - t0:.0f} s)",
        flush=True,
    )
    reference = args.reference_sigma
    from tqdm import tqdm

    bar = tqdm(desc="calibrate", unit=" loss", leave=False)

    def progress(r, e, loss):
        bar.set_postfix(round=r, loss=f"{loss:.4f}")
        bar.update(1)

    res = calibrate(
        train,
        params0,
        scene,
        rounds=args.rounds,
        maxiter=args.maxiter,
        reference_sigma=reference,
        keep=keep,
        progress=progress,
    )
    bar.close()
    fitted = res["params"]
    feats0 = perceive_batch(test.frames, params0)
    truth = FrameTruths(test, feats0.height_map, scene, reference)  # the grids: the same for any leaves
    before = hard_scores(test, params0, truth, feats0)
    feats1 = perceive_batch(test.frames, fitted)
    excess1 = wrinkle_excesses(test, feats1, truth)  # the true excess of each wrinkle, once for both
    after = hard_scores(test, fitted, truth, feats1, excess1)
    soft = soft_scores(test, fitted, truth, feats1, excess1)
    # the start's other settings travel with the fitted ones: the file reproduces the whole setting
    values = {**dict(start), **{n: float(getattr(fitted, n)) for n in CALIBRATED}}
    png = args.out.with_suffix(".png")
    _plot_curve(res["curve"], png, args.sensor)
    calibration = dict(
        sensor=args.sensor,
        bank=str(args.starts),
        seed=args.seed,
        kept=list(keep),
        start=dict(start),
        train_frames=train.names,
        held_out_frames=test.names,
        start_values={n: float(getattr(params0, n)) for n in CALIBRATED},  # the defaults under `start`
        rounds=res["rounds"],
        loss_curve=res["curve"],
        held_out=dict(before=before, after=after, soft_after=soft),
        seconds=round(time.perf_counter() - t0, 1),
    )
    write_params_file(args.out, values, sensor=args.sensor, calibration=calibration)
    print(_table(params0, fitted, before, after, soft))
    print(f"{args.sensor} calibrated in {time.perf_counter() - t0:.0f} s -> {args.out}, {png}")
    return 0


def _table(p0, p1, before, after, soft) -> str:
    from envs.calibrate import CALIBRATED

    lines = [f"{'parameter':22s} {'start':>10s} {'calibrated':>10s}"]
    lines += [f"{n:22s} {float(getattr(p0, n)):10.4g} {float(getattr(p1, n)):10.4g}" for n in CALIBRATED]
    lines.append(f"\n{'held out':28s} {'before':>8s} {'after':>8s}")
    for k in (
        "placed_recall",
        "placed_precision",
        "placed_pull_rel_median",
        "pull_vs_excess_median",
        "mask_iou",
        "halts",
        "premature_halts",
        "missed_halts",
    ):
        b, a = before.get(k), after.get(k)
        fmt = lambda v: f"{v:8.3f}" if v is not None else f"{'-':>8s}"  # noqa: E731
        lines.append(f"{k:28s} {fmt(b)} {fmt(a)}")
    lines.append(
        f"soft (after): mask IoU {soft['soft_mask_iou']:.3f}, halts {soft['soft_halts']:.3f} "
        f"(hard {soft['hard_halts']:.3f}), crest membership {soft.get('soft_crest_membership', 0):.3f}"
    )
    return "\n".join(lines)


def _plot_curve(curve, path: Path, sensor: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    rounds = sorted({c["round"] for c in curve})
    x = 0
    for r in rounds:
        ys = [c["loss"] for c in curve if c["round"] == r]
        ax.plot(range(x, x + len(ys)), ys, marker=".", label=f"round {r}")
        x += len(ys)
    ax.set_xlabel("loss evaluation")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.set_title(f"jaxcloth calibrate: {sensor}")
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


CALIBRATE = Command(
    "calibrate",
    "fit a sensor's perception parameters by gradient to the simulator's truth",
    _build,
    _run,
    (
        "jaxcloth calibrate --sensor stereo --starts banks/towel_wrinkled --out results/stereo_params.json",
        "jaxcloth flatten --sensor stereo --params results/stereo_params.json --starts banks/towel_wrinkled",
    ),
)
