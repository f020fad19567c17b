"""Benchmark the tuner (successive halving over paired seeds) against a grid, and check its result.

    python experiments/bench_tune.py [--parts grid,beyond] [--out results/bench_tune] [--workers 2]
        [--grid-values 9] [--grid-seeds 64] [--tune-budget 192] [--beyond-budget 1000]
        [--validate 200] [--json FILE]

Crumpled 25 × 25 towels, dual arm, ideal depth, from banks of starts built here (so every
condition shares its starts), records in ``--out`` (a rerun resumes):

* ``grid``: Coeff_spring alone over [0.9, 4.0]. A grid of ``--grid-values`` values × ``--grid-seeds``
  paired seeds, against the tuner with ``--tune-budget`` episodes (a third of the grid's by
  default) on the same seeds. The tuner's winner is then run on the grid's seeds (not counted
  in its budget) so that its RNI compares with the grid's best on the same episodes. Target:
  within 5 % of the grid's best RNI with at most 1/3 of the grid's episodes.
* ``beyond``: Coeff_spring, the halting distance and ``min_k_max`` tuned together with
  ``--beyond-budget`` episodes; the winner is validated against the paper's defaults on
  ``--validate`` fresh seeds (none used in tuning): the paired difference in RNI with its
  bootstrap interval, and both final coverages. Target: ≥ 20 % fewer iterations at equal final
  coverage.

One JSON row is appended to ``--json``.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from _bench import append_row  # noqa: E402

PAPER = {"coeff_spring": 1.10, "halt_distance": 0.005, "min_k_max": 1.0}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--parts", default="grid,beyond")
    p.add_argument("--out", type=Path, default=Path("results/bench_tune"))
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--batch", type=int, default=8, help="worlds per worker")
    p.add_argument("--grid-values", type=int, default=9)
    p.add_argument("--grid-seeds", type=int, default=64)
    p.add_argument("--tune-budget", type=int, default=192)
    p.add_argument("--beyond-budget", type=int, default=1000)
    p.add_argument("--validate", type=int, default=200)
    p.add_argument("--max-iterations", type=int, default=30)
    p.add_argument(
        "--proposals",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the tuner's response-surface candidates (default on; --no-proposals: records in *_noprop)",
    )
    p.add_argument("--json", type=Path, default=Path("results/bench_tune.jsonl"))
    args = p.parse_args(argv)
    parts = set(args.parts.split(","))
    suffix = "" if args.proposals else "_noprop"  # the tuner's records and tune.json

    import dataclasses

    from envs import EpisodeConfig, LocalPool, build_bank, run_episodes
    from envs.halving import bootstrap_ci
    from envs.tune import tune_episodes

    config = EpisodeConfig(max_iterations=args.max_iterations)
    row = {"benchmark": "tune", "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "cores": os.cpu_count()}
    lines = []
    with LocalPool(args.workers, keep_starts=False) as pool:
        run = dict(batch=args.batch, executor=pool)

        def rni_cov(recs):
            return float(np.mean([r["rni"] for r in recs])), float(
                np.mean([r["final_coverage"] for r in recs])
            )

        if "grid" in parts:
            seeds = list(range(0, args.grid_seeds))
            bank = build_bank(config, seeds, args.out / "bank_grid", batch=16)
            values = [round(float(v), 4) for v in np.linspace(0.9, 4.0, args.grid_values)]
            t0 = time.perf_counter()
            grid = list(
                run_episodes(
                    dataclasses.replace(config, sweep="coeff_spring"),
                    seeds,
                    values=values,
                    out_dir=args.out / "grid",
                    starts=bank,
                    **run,
                )  # fmt: skip
            )
            grid_s = time.perf_counter() - t0
            table = {v: rni_cov([r for r in grid if r["sweep_value"] == v]) for v in values}
            best_v = min(table, key=lambda v: table[v][0])
            t0 = time.perf_counter()
            res = tune_episodes(
                config, ["coeff_spring"], [(0.9, 4.0)], args.tune_budget, args.out / ("tune_grid" + suffix),
                candidates=8, eta=2, seed=0, first_seed=0, starts=bank, proposals=args.proposals, **run,
            )  # fmt: skip
            tune_s = time.perf_counter() - t0
            won = res["best"]["values"]["coeff_spring"]
            check = list(
                run_episodes(
                    dataclasses.replace(config, perception=(("coeff_spring", won),)),
                    seeds,
                    out_dir=args.out / "tune_grid_check",
                    starts=bank,
                    **run,
                )  # fmt: skip
            )
            won_rni, won_cov = rni_cov(check)
            row["grid"] = {
                "values": values, "rni": {str(v): table[v][0] for v in values},
                "coverage": {str(v): table[v][1] for v in values}, "best_value": best_v,
                "best_rni": table[best_v][0], "episodes": len(grid), "wall_s": grid_s,
                "tuner_best": won, "tuner_episodes": res["episodes"], "tuner_wall_s": tune_s,
                "tuner_best_rni_on_grid_seeds": won_rni, "tuner_best_coverage_on_grid_seeds": won_cov,
                "ratio": won_rni / table[best_v][0], "episode_fraction": res["episodes"] / len(grid),
            }  # fmt: skip
            g = row["grid"]
            lines.append(
                f"grid: {len(values)} values x {len(seeds)} seeds = {len(grid)} episodes ({grid_s:.0f} s): "
                f"best coeff_spring {best_v} with RNI {g['best_rni']:.2f}; tuner: {res['episodes']} episodes "
                f"({100 * g['episode_fraction']:.0f} % of the grid's; target <= 33 %), "
                f"coeff_spring {won:.3f}, "
                f"RNI {won_rni:.2f} on the grid's seeds ({100 * (g['ratio'] - 1):+.1f} % against the grid's "
                f"best; target within 5 %)"
            )
        if "beyond" in parts:
            names = ["coeff_spring", "halt_distance", "min_k_max"]
            ranges = [(0.9, 4.0), (0.003, 0.015), (0.5, 3.0)]
            first = 100_000
            from envs.halving import halving_plan

            _, per_round = halving_plan(8, 2, args.beyond_budget, proposals=args.proposals)
            tuning = range(first, first + sum(per_round))  # more only if a proposal is skipped
            # validation seeds: beyond any the tuner can reach (it runs >= 2 settings per seed)
            fresh = list(range(first + args.beyond_budget, first + args.beyond_budget + args.validate))
            bank = build_bank(config, [*tuning, *fresh], args.out / "bank_beyond", batch=16)
            t0 = time.perf_counter()
            res = tune_episodes(
                config, names, ranges, args.beyond_budget, args.out / ("tune_beyond" + suffix), candidates=8,
                eta=2, seed=1, first_seed=first, starts=bank, proposals=args.proposals, **run,
            )  # fmt: skip
            tune_s = time.perf_counter() - t0
            won = res["best"]["values"]
            tuned = list(
                run_episodes(
                    dataclasses.replace(config, perception=tuple(won.items())),
                    fresh,
                    out_dir=args.out / "validate",
                    starts=bank,
                    **run,
                )  # fmt: skip
            )
            paper = list(
                run_episodes(
                    dataclasses.replace(config, perception=tuple(PAPER.items())),
                    fresh,
                    out_dir=args.out / "validate",
                    starts=bank,
                    **run,
                )  # fmt: skip
            )
            d = np.array([a["rni"] - b["rni"] for a, b in zip(tuned, paper)], float)
            lo, hi = bootstrap_ci(d, 0)
            t_rni, t_cov = rni_cov(tuned)
            p_rni, p_cov = rni_cov(paper)
            row["beyond"] = {
                "names": names, "ranges": ranges, "tuner_episodes": res["episodes"], "tuner_wall_s": tune_s,
                "best": won, "validation_seeds": len(fresh), "rni_tuned": t_rni, "rni_paper": p_rni,
                "coverage_tuned": t_cov, "coverage_paper": p_cov, "paired_difference": float(d.mean()),
                "paired_difference_ci95": [lo, hi], "fewer_iterations": 1 - t_rni / p_rni,
            }  # fmt: skip
            lines.append(
                f"beyond: {res['episodes']} tuning episodes ({tune_s:.0f} s) -> "
                + ", ".join(f"{k}={v:.4g}" for k, v in won.items())
                + f"; on {len(fresh)} fresh seeds RNI {t_rni:.2f} against the paper's defaults' {p_rni:.2f} "
                f"({100 * (1 - t_rni / p_rni):.0f} % fewer; target >= 20 %), paired difference "
                f"{d.mean():+.2f} (95 % CI [{lo:+.2f}, {hi:+.2f}]), final coverage {t_cov:.3f} vs {p_cov:.3f}"
            )
    print("\n".join(lines))
    append_row(args.json, row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
