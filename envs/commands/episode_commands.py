"""``jaxcloth flatten``, ``sweep`` and ``tune``: closed-loop flattening episodes, a sweep of one
perception parameter over them, and the successive-halving tuner."""

from __future__ import annotations

import argparse
from pathlib import Path

from envs.commands.episode_options import RUN, add_episode_options, episode_config, executor_args
from envs.commands.summaries import truth_text
from envs.episode import run_episodes, summarize
from envs.halving import objective_values
from envs.loop import setup
from envs.sweep import parse_values, plot_sweep, run_sweep
from envs.tune import tune_episodes
from jaxcloth.cli.options import COUNT, Command, int_at_least
from jaxcloth.geometry import PerceptionParams

__all__ = ["FLATTEN", "SWEEP", "TUNE"]


def _run_flatten(args) -> int:
    config = episode_config(args)
    seeds = range(args.seed, args.seed + args.episodes)
    recs = run_episodes(
        config, seeds, batch=args.batch, threads=args.threads, out_dir=args.out, starts=args.starts,
        render=args.render, **executor_args(args),
    )  # fmt: skip
    s = summarize(recs)
    print(
        f"{s['episodes']} episodes ({args.garment}, {args.arms} arm, {args.sensor}): "
        f"RNI {s['rni_mean']:.2f} ± {s['rni_std']:.2f}, halted flat {100 * s['halted_flat']:.0f} %, "
        f"coverage {s['initial_coverage']:.3f} -> {s['final_coverage']:.3f}, "
        f"dual-arm success {100 * s['dual_arm_success_rate']:.1f} %, failed {s['failed']}"
        f" -> {Path(args.out) / 'episodes.jsonl'}"
    )
    print(f"by the cloth: {truth_text(s)}")
    if args.render:
        print(f"renders (contact sheet and video per episode) -> {Path(args.out) / 'renders'}")
    return 0


def _run_sweep(args) -> int:
    values = parse_values(args.values)
    if not values:
        raise ValueError("--values is empty")
    config = episode_config(args)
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
        **executor_args(args),
    )
    plot_sweep([t], Path(args.out) / f"sweep_{args.param}.png")
    print(
        f"{'value':>10} {'episodes':>8} {'RNI':>12} {'coverage':>16} {'flat':>6} {'truly flat':>10} "
        f"{'largest wrinkle':>15}"
    )
    for r in t["rows"]:
        print(
            f"{r['value']:10.4g} {r['episodes']:8d} {r['rni_mean']:6.2f} ± {r['rni_se']:.2f} "
            f"{r['final_coverage']:8.3f} ± {r['coverage_se']:.3f} {100 * r['halted_flat']:5.0f}% "
            f"{100 * r['final_truly_flat']:9.0f}% {1e3 * r['final_max_excess_length']:12.1f} mm"
        )
    print(f"best {args.param} = {t['best']}")
    return 0


def _run_tune(args) -> int:
    objective_values(args.objective)  # an unknown objective is refused before any work
    names = [n.strip() for n in args.params.split(",") if n.strip()]
    parts = [r.split(":") for r in args.ranges.split(",")]
    if any(len(p) != 2 for p in parts) or len(parts) != len(names):
        raise ValueError(
            f"--ranges needs LOW:HIGH for each of the {len(names)} parameters, got {args.ranges!r}"
        )
    ranges = []
    for n, (a, b) in zip(names, parts):
        lo, hi = float(a), float(b)
        dlo, dhi = PerceptionParams.leaf_range(n)
        if not (dlo <= lo < hi <= dhi):
            raise ValueError(f"--ranges {n}: {a}:{b} must have low < high inside [{dlo:g}, {dhi:g}]")
        ranges.append((lo, hi))
    config = episode_config(args)
    baseline = None
    if args.baseline == "sim":
        params = setup(config, 1, 1).params
        baseline = [float(getattr(params, n)) for n in names]
    result = tune_episodes(
        config, names, ranges, args.budget, args.out, objective=args.objective, candidates=args.candidates,
        eta=args.eta, seed=args.seed, first_seed=args.seed, baseline=baseline, method=args.method,
        proposals=args.proposals, batch=args.batch, threads=args.threads, starts=args.starts,
        **executor_args(args),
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


def _build_flatten(p) -> None:
    add_episode_options(p, (*RUN, "set", "params", "render", "out"))


def _build_sweep(p) -> None:
    add_episode_options(p, (*RUN, "params", "out"), episodes=dict(default=8, help="episodes per value"),
                        out=dict(default="results/sweep", help="output folder"))  # fmt: skip
    p.add_argument("--param", required=True, help="PerceptionParams leaf, e.g. coeff_spring")
    p.add_argument("--values", required=True, help="'0.9,1.1,1.3' or start:stop:count")


def _build_tune(p) -> None:
    add_episode_options(
        p, tuple(n for n in (*RUN, "out") if n != "episodes"),
        out=dict(default="results/tune", help="output folder (records, tune.json, tune.png)"),
    )  # fmt: skip
    p.add_argument("--params", required=True, help="comma-separated PerceptionParams leaves")
    p.add_argument("--ranges", required=True, help="LOW:HIGH per parameter, comma-separated")
    p.add_argument("--budget", type=COUNT, required=True, help="episodes in all (the baseline's included)")
    p.add_argument("--objective", default="rni", help="rni (at the baseline's coverage), rni_any, coverage, "
                   "true_flat_actions (actions until truly flat, the cap if never) or true_deficit@K "
                   "(wrinkle + fold deficit after K actions)")  # fmt: skip
    p.add_argument("--candidates", type=int_at_least(1, 10_000), default=8,
                   help="points drawn (scrambled Sobol)")  # fmt: skip
    p.add_argument("--eta", type=int_at_least(2, 100), default=2,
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


FLATTEN = Command(
    "flatten",
    "closed-loop flattening episodes in simulation",
    _build_flatten,
    _run_flatten,
    (
        "jaxcloth flatten --episodes 64 --garment towel --seed 0 --render 2 --out results/towel",
        "jaxcloth flatten --episodes 1000 --starts banks/towel --workers 2 --out results/towel1000",
        "jaxcloth flatten --episodes 200 --starts banks/towel --ray 127.0.0.1:6379 --out results/ray",
    ),
)
SWEEP = Command(
    "sweep",
    "sweep one perception parameter over flattening episodes",
    _build_sweep,
    _run_sweep,
    (
        "jaxcloth sweep --param coeff_spring --values 1.1,2.2,2.75 --episodes 16 --out results/sweep",
        "jaxcloth sweep --param halt_distance --values 0.003:0.015:5 --starts banks/towel --workers 2 "
        "--out results/sweep",
    ),
)
TUNE = Command(
    "tune",
    "tune perception parameters by successive halving over paired seeds",
    _build_tune,
    _run_tune,
    (
        "jaxcloth tune --params coeff_spring --ranges 0.9:4.0 --budget 192 --out results/tune",
        "jaxcloth tune --params coeff_spring,halt_distance,min_k_max --ranges 0.9:4.0,0.003:0.015,0.5:3 "
        "--budget 1200 --starts banks/towel --workers 2 --out results/tune3",
    ),
)
