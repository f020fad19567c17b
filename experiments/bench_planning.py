"""Benchmark dual-arm planning: Algorithm 2 over 13 × 13 direction pairs with 20 IK restarts.

    python experiments/bench_planning.py [--worlds 32] [--iterations 8,10,12,15,30] [--json FILE]

Each world is a random dual-arm flattening action on the CloPeMa front table (two grasp points
6–30 cm apart, grasping directions and pulls towards and away from the robot). Per world: the
grasping pose of each of 13 directions per arm is solved by IK (20 restarts, pytorch-kinematics,
one torch thread) and every pair with two solutions is checked for collisions along the joint
paths from home (12 points, MuJoCo). Prints seconds per world, the IK success rate and the
dual-arm success rate; appends a JSON row with ``seconds_per_world`` and ``ik_success_rate``.

With ``--iterations`` it runs once per IK iteration count (every restart runs them all, so a
pose's answer is its own, :mod:`jaxcloth.policy.ik`) and once with pytorch-kinematics' early
stops at 30 iterations (the reference: the solver stops a batch when every pose has a converged
restart), and prints for each how many of 48 sampled poses get the same answer alone as in
their batch.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from _bench import append_row

from jaxcloth.policy import CELL, Planner, PlannerParams


def random_actions(n, seed=0):
    rng = np.random.default_rng(seed)
    cx, cy = CELL.table_centre
    centre = np.stack([cx + rng.uniform(-0.2, 0.2, n), cy + rng.uniform(-0.25, 0.25, n)], 1)
    sep = rng.uniform(0.06, 0.30, n)
    ang = rng.uniform(-0.5, 0.5, n)
    along = np.stack([np.cos(ang), np.sin(ang)], 1)
    pts = np.zeros((n, 2, 3))
    pts[:, 0, :2] = centre - along * sep[:, None] / 2
    pts[:, 1, :2] = centre + along * sep[:, None] / 2
    pts[..., 2] = CELL.table_top + 0.005
    away = rng.random(n) < 0.5  # pull towards the robot (+y) or away from it
    pull = np.zeros((n, 3))
    pull[:, 1] = np.where(away, -1.0, 1.0)
    dirs = np.repeat(-pull[:, None], 2, 1)
    return pts, dirs, pull, rng.uniform(0.01, 0.08, n)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, default=32)
    parser.add_argument("--restarts", type=int, default=20)
    parser.add_argument(
        "--iterations", default=str(PlannerParams().iterations), help="comma-separated IK iteration counts"
    )
    parser.add_argument("--json", type=Path, default=Path("results/bench_planning.jsonl"))
    args = parser.parse_args(argv)
    pts, dirs, pull, dist = random_actions(args.worlds)
    runs = [(int(i), False) for i in args.iterations.split(",")] + [(30, True)]
    for iterations, early in runs:
        planner = Planner(params=PlannerParams(restarts=args.restarts, n_explore=6, iterations=iterations))
        if early:  # the reference: pytorch-kinematics' own early stops
            for solver in (planner.ik["r1"].ik, planner.ik["r1"].ik_damped):
                solver.early_stopping_any_converged, solver.early_stopping_no_improvement = True, "any"
        bench(planner, args, pts, dirs, pull, dist, iterations, early)
    return 0


def bench(planner, args, pts, dirs, pull, dist, iterations, early):
    planner.plan_dual(pts[:2], dirs[:2], pull[:2], dist[:2])  # warm-up
    t0 = time.perf_counter()
    ok, k, q, P, g = planner.plan_dual(pts, dirs, pull, dist)
    wall = time.perf_counter() - t0
    # IK success over all 13 directions of both arms (the problems Algorithm 2 solves)
    ks = planner.offsets()
    rates = []
    for a, arm in enumerate(("r1", "r2")):
        Pa, _ = planner.poses(pts[:, a], dirs[:, a], pull, dist, ks * planner.params.d_interval)
        rates.append(planner.reach([(arm, Pa[:, :, 2])])[0][1].mean())
    ik_rate = float(np.mean(rates))
    # a pose's answer alone against in its batch (all 13 directions of the right arm's poses)
    ik = planner.ik["r1"]
    Pa = planner.poses(pts[:, 0], dirs[:, 0], pull, dist, ks * planner.params.d_interval)[0][:, :, 2]
    Pa = Pa.reshape(-1, 4, 4)
    batch = ik.solve(Pa)[0]
    pick = np.random.default_rng(1).choice(len(Pa), min(48, len(Pa)), replace=False)
    alone = np.concatenate([ik.solve(Pa[i : i + 1])[0] for i in pick])
    same = np.all((alone == batch[pick]) | (np.isnan(alone) & np.isnan(batch[pick])), 1)
    stop = "pytorch-kinematics' early stops (reference)" if early else "every restart runs them all"
    print(
        f"Algorithm 2, {len(ks)}x{len(ks)} direction pairs, {args.restarts} IK restarts, "
        f"{iterations} iterations ({stop}), {args.worlds} worlds"
    )
    print(
        f"  {wall / args.worlds:.4f} s per world ({wall:.2f} s total); IK success {ik_rate:.3f}; "
        f"dual-arm success {ok.mean():.3f}; ideal pair taken in {np.mean(np.all(k == 0, 1) & ok):.3f}; "
        f"answer alone = in batch for {same.sum()} of {len(same)} poses"
    )
    record = {
        "benchmark": "planning",
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "machine": {"platform": platform.platform(), "cores": os.cpu_count()},
        "worlds": args.worlds,
        "directions_per_arm": int(len(ks)),
        "restarts": args.restarts,
        "iterations": iterations,
        "early_stop": early,
        "same_alone_as_in_batch": float(same.mean()),
        "seconds_per_world": wall / args.worlds,
        "ik_success_rate": ik_rate,
        "dual_arm_success_rate": float(ok.mean()),
    }
    append_row(args.json, record)


if __name__ == "__main__":
    sys.exit(main())
