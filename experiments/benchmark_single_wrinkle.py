"""The paper's benchmark (Table: RNI of eight single-wrinkle tasks): one salient wrinkle at eight
angles in −45..45° (from the robot's view: 0° runs left–right across the table), dual arm,
repeated with seeded placements. Paper: RNI 1 in every task, dual-arm planning success 85 %.

    python experiments/benchmark_single_wrinkle.py [--episodes 5] [--seed 0] [--threads N] [--out DIR]

``--episodes`` is the repeats per angle; ``--sensor`` is ideal (default), xtion or stereo.
Writes DIR/episodes.jsonl (resumes), DIR/benchmark_single_wrinkle.txt and DIR/single_wrinkle.png.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import dataclasses
import json
import math
import sys

import numpy as np
from _common import SUMMARY_HEADER, parser, plot_conditions, print_table, run, summary_row

from envs.episode import EpisodeConfig, summarize

ANGLES_DEG = np.linspace(-45.0, 45.0, 8)
HEIGHT, WIDTH = 0.03, 0.08  # m: a salient wrinkle on a 0.5 m towel


def main(argv=None) -> int:
    p = parser(__doc__, episodes=5, out="results/single_wrinkle")
    p.add_argument("--sensor", default="ideal", choices=("ideal", "xtion", "stereo"))
    args = p.parse_args(argv)
    base = EpisodeConfig(
        start="single_wrinkle",
        sensor=args.sensor,
        resolution=args.resolution,
        max_iterations=args.max_iterations,
    )
    groups, rows = {}, []
    from jaxcloth.policy import Planner

    planner = Planner()
    for i, a in enumerate(ANGLES_DEG):
        cfg = dataclasses.replace(base, wrinkle=(math.radians(a), HEIGHT, WIDTH))
        recs = run(cfg, args, planner)  # records carry the wrinkle (angle, height, width)
        groups[f"{a:+.0f}°"] = recs
        rows.append(summary_row(f"task {i + 1} ({a:+.1f}°)", recs, paper_rni=1.0))
    allrecs = [r for g in groups.values() for r in g]
    rows.append(summary_row("all", allrecs, paper_rni=1.0, paper_dual=0.85))
    depth = {"ideal": "ideal depth", "xtion": "Xtion", "stereo": "stereo head"}[args.sensor]
    text = print_table(f"Single-wrinkle benchmark (dual arm, {depth})", SUMMARY_HEADER, rows)
    rni1 = float(np.mean([r["rni"] == 1 for r in allrecs]))
    line = f"episodes with RNI = 1: {100 * rni1:.0f} % (paper: 100 %)"
    print(line)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "benchmark_single_wrinkle.txt").write_text(text + "\n" + line + "\n")
    (args.out / "benchmark_single_wrinkle.json").write_text(
        json.dumps(
            {
                "per_angle": {k: summarize(v) for k, v in groups.items()},
                "all": summarize(allrecs),
                "rni_1_fraction": rni1,
                "paper": {"rni": 1.0, "dual_arm_success_rate": 0.85},
            },
            indent=2,
        )
    )
    plot_conditions(groups, args.out / "single_wrinkle.png", "single-wrinkle benchmark")
    return 0


if __name__ == "__main__":
    sys.exit(main())
