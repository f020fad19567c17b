"""Sweep the flattening system's thresholds over crumpled-towel episodes: Coeff_spring, the
halting threshold, the Mahalanobis threshold and the curvature thresholds (ridge k_max, plane).

    python experiments/sweep.py [--episodes 40] [--seed 0] [--threads N] [--out DIR]
        [--params coeff_spring,halt_distance,mahalanobis_threshold,min_k_max,plane_eps]

``--episodes`` is per value: 5 parameters × 5 values × 40 seeds = 1,000 episodes. The
Mahalanobis threshold (paper §V-A) filters grasp candidates for picking a garment up; the
flattening heuristic grasps at contour points instead, so its records do not change with it
(the same records at every value: a check that nothing else reads it). Every seed
runs once per value (the same crumpled starts for every value: paired comparisons). Each seed's
start is simulated once for the whole sweep and restored bit-exactly for its other values and
parameters (a crumpled start is about half of an episode's physics); with ``--workers`` or
``--ray`` the workers start once and keep the starts of their seeds for every parameter; with
``--starts`` they come from a bank. Worlds
with different values share a batch and one compiled perception call (``perceive_batch`` with
one parameter row per world). Writes DIR/episodes.jsonl as episodes finish (resumes),
DIR/sweep_<param>.json, DIR/sweep.png and prints the table per parameter with the best value.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import contextlib
import json
import sys

from _common import bank_for, fmt, parser, print_table

from envs import EpisodeConfig, InProcess, LocalPool, StartCache
from envs.sweep import plot_sweep, run_sweep

# values per parameter (the paper's default first in each comment)
GRID = {
    "coeff_spring": [1.1, 1.65, 2.2, 2.75, 3.3],  # paper 1.10; the sim's default 2.2 (envs.registry)
    "halt_distance": [0.003, 0.005, 0.0075, 0.01, 0.015],  # m; paper 0.5 cm
    # paper 0.5; it selects grasp candidates (jaxcloth.policy.grasp_strategy), which the
    # flattening heuristic does not use: its rows measure that flattening ignores it
    "mahalanobis_threshold": [0.25, 0.5, 1.0, 2.0, 4.0],
    "min_k_max": [0.5, 1.0, 2.0, 4.0, 8.0],  # 1/m; ridge threshold on k_max (ours 1.0)
    "plane_eps": [0.25, 0.5, 1.0, 2.0, 4.0],  # 1/m; curvedness below which a pixel is plane (ours 0.5)
}


def main(argv=None) -> int:
    p = parser(__doc__, episodes=40, out="results/sweep")
    p.add_argument("--params", default=",".join(GRID), help="comma-separated PerceptionParams leaves")
    p.add_argument("--sensor", default="ideal", choices=("ideal", "xtion", "stereo"))
    args = p.parse_args(argv)
    from jaxcloth.policy import Planner

    planner = Planner()
    seeds = range(args.seed, args.seed + args.episodes)
    base = EpisodeConfig(sensor=args.sensor, resolution=args.resolution, max_iterations=args.max_iterations)
    tables = []
    bank = bank_for(base, args.starts)
    with contextlib.ExitStack() as stack:
        # each seed's start, simulated once for every parameter (or read from the bank): the
        # executor's start cache in one process, each worker's own in a pool, whose workers,
        # compiled once, serve every parameter
        if args.ray is not None:
            from envs.ray_executor import RayExecutor

            ex = stack.enter_context(RayExecutor(args.ray, threads=args.threads, keep_starts=True))
        elif args.workers > 1:
            ex = stack.enter_context(LocalPool(args.workers, threads=args.threads, keep_starts=True))
        else:
            ex = stack.enter_context(InProcess(threads=args.threads, planner=planner, starts=StartCache()))
        for name in args.params.split(","):
            if name not in GRID:
                raise SystemExit(f"error: no value grid for {name!r}; known: {', '.join(GRID)}")
            t = run_sweep(
                base,
                name,
                GRID[name],
                seeds,
                args.out,
                batch=args.batch,
                starts=bank,
                executor=ex,
                render=args.render,
            )
            tables.append(t)
            _print(name, t)
    (args.out / "sweep.json").write_text(json.dumps(tables, indent=2))
    plot_sweep(tables, args.out / "sweep.png")
    return 0


def _print(name: str, t: dict) -> None:
    rows = [
        [
            f"{r['value']:g}",
            str(r["episodes"]),
            f"{fmt(r['rni_mean'])} ± {fmt(r['rni_se'])}",
            f"{fmt(r['final_coverage'], '.3f')} ± {fmt(r['coverage_se'], '.3f')}",
            fmt(r["halted_flat"], ".0f", pct=True),
            str(r["failed"]),
        ]
        for r in t["rows"]
    ]
    print_table(
        f"sweep {name} (best: {t['best']:g})",
        ["value", "episodes", "RNI ± s.e.", "final coverage ± s.e.", "halted flat", "failed"],
        rows,
    )


if __name__ == "__main__":
    sys.exit(main())
