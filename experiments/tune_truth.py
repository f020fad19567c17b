"""The three-parameter tuning on a truth objective, in a box past the corner the RNI tuning hit,
validated against the paper's defaults on fresh seeds.

    python experiments/tune_truth.py [--objective true_deficit@8] [--budget 160] [--validate 200]
        [--max-iterations 8] [--out results/tune_truth] [--workers 2] [--first-seed 200000]

Wrinkled 25 × 25 towels (the default start), dual arm, ideal depth, every episode capped at
``--max-iterations`` actions. The tuner (:func:`envs.tune.tune_episodes`, successive halving over
paired seeds) tunes Coeff_spring over [0.9, 8.0], the halting distance over [1, 30] mm and
``min_k_max`` over [0.1, 6.0] m⁻¹ (the RNI tuning's box was [0.9, 4.0] × [3, 15] mm × [0.5, 3.0]
and its best sat at the corner 4.0, 15 mm, 3.0) on ``--objective`` (:mod:`envs.halving`; the
default is the wrinkle + fold deficit after the cap's actions, which halting early cannot lower).
The winner and the paper's defaults then run on ``--validate`` fresh seeds from one bank of
starts: the paired difference in the objective with its 95 % bootstrap interval, and beside it
RNI, the share truly flat, premature halts and the final deficits.

Writes OUT/tune/ (the tuner's records, tune.json, tune.png), OUT/validate/ (records; resumes),
OUT/bank/ and OUT/tune_truth.json, OUT/tune_truth.txt.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from _common import fmt, print_table  # noqa: E402

NAMES = ["coeff_spring", "halt_distance", "min_k_max"]
RANGES = [(0.9, 8.0), (0.001, 0.03), (0.1, 6.0)]
PAPER = {"coeff_spring": 1.10, "halt_distance": 0.005, "min_k_max": 1.0}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objective", default="true_deficit@8")
    p.add_argument("--budget", type=int, default=160, help="tuning episodes (the baseline's included)")
    p.add_argument("--validate", type=int, default=200, help="fresh seeds for the validation")
    p.add_argument("--max-iterations", type=int, default=8)
    p.add_argument("--first-seed", type=int, default=200_000)
    p.add_argument("--out", type=Path, default=Path("results/tune_truth"))
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--batch", type=int, default=8, help="worlds per worker")
    args = p.parse_args(argv)
    from envs import EpisodeConfig, LocalPool, build_bank, run_episodes, summarize
    from envs.halving import bootstrap_ci, objective_values
    from envs.tune import truth_metrics, tune_episodes

    try:
        values_of, _ = objective_values(args.objective)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    config = EpisodeConfig(max_iterations=args.max_iterations)
    # validation seeds: past any the tuner reaches (it spends its budget on at least two settings per seed)
    fresh = list(range(args.first_seed + args.budget, args.first_seed + args.budget + args.validate))
    with LocalPool(args.workers, keep_starts=False) as pool:
        run = dict(batch=args.batch, executor=pool)
        res = tune_episodes(
            config, NAMES, RANGES, args.budget, args.out / "tune", objective=args.objective, candidates=8,
            eta=2, seed=2, first_seed=args.first_seed, **run,
        )  # fmt: skip
        won = res["best"]["values"]
        bank = build_bank(config, fresh, args.out / "bank", batch=16)
        groups = {}
        for name, setting in (("tuned", won), ("paper defaults", PAPER)):
            recs = run_episodes(
                dataclasses.replace(config, perception=tuple(setting.items())), fresh,
                out_dir=args.out / "validate", starts=bank, **run,
            )  # fmt: skip
            groups[name] = sorted(recs, key=lambda r: r["seed"])
    score = {k: values_of(truth_metrics(v)) for k, v in groups.items()}
    d = score["tuned"] - score["paper defaults"]
    lo, hi = bootstrap_ci(d, 0)
    rows = []
    for name, recs in groups.items():
        s = summarize(recs)
        rows.append([
            name, f"{score[name].mean():.4f}", f"{s['rni_mean']:.2f}", fmt(s["truly_flat"], ".0f", pct=True),
            fmt(s["final_truly_flat"], ".0f", pct=True), fmt(s["premature_halt_rate"], ".0f", pct=True),
            f"{s['final_wrinkle_deficit']:.4f}", f"{1e3 * s['final_max_excess_length']:.1f}",
            f"{s['final_coverage']:.3f}",
        ])  # fmt: skip
    text = print_table(
        f"Tuned on {args.objective} ({res['episodes']} tuning episodes) against the paper's defaults, "
        f"{len(fresh)} fresh seeds, cap {args.max_iterations} actions",
        ["setting", args.objective, "RNI", "truly flat", "at the end", "premature halts",
         "final wrinkle deficit", "largest excess mm", "final coverage"],
        rows,
    )  # fmt: skip
    best = ", ".join(f"{k}={v:.4g}" for k, v in won.items())
    line = (
        f"\nbest {best}; paired difference (tuned - defaults) {d.mean():+.4f}, 95 % bootstrap CI "
        f"[{lo:+.4f}, {hi:+.4f}] ({'excludes' if hi < 0 or lo > 0 else 'includes'} 0)"
    )
    print(line)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "tune_truth.txt").write_text(text + line + "\n")
    (args.out / "tune_truth.json").write_text(json.dumps({
        "objective": args.objective, "names": NAMES, "ranges": RANGES, "tuning_episodes": res["episodes"],
        "best": won, "validation_seeds": len(fresh), "paired_difference": float(d.mean()),
        "paired_difference_ci95": [lo, hi], "summaries": {k: summarize(v) for k, v in groups.items()},
    }, indent=1))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
