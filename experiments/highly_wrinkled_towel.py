"""The paper's highly wrinkled towel experiment: dual vs single arm × sensor, RNI and dual-arm
planning success. Paper (Table: RNI in highly wrinkled experiments, 10 towels per group):
stereo head dual 4.7 (65.9 % dual-arm success) / single 8.6; Xtion dual 9.5 (46.3 %) / single 13.1.

    python experiments/highly_wrinkled_towel.py [--episodes 10] [--seed 0] [--threads N] [--out DIR]
        [--sensors stereo,xtion,ideal] [--arms dual,single] [--params PARAMS.json,...]

The conditions are the paper's two sensors (the simulated stereo head, matched by
:mod:`jaxcloth.stereo`, and the Xtion model) and ideal depth, on the paper's spread, randomly
wrinkled towel (the default ``wrinkled`` start). The table gives RNI beside the truth
(:mod:`envs.flatness`): actions until truly flat, premature halts, final deficits and what the
actions did. Writes DIR/episodes.jsonl
(resumes), DIR/highly_wrinkled_towel.txt, DIR/highly_wrinkled.png.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import json
import sys

from _common import SUMMARY_HEADER, parser, plot_conditions, run, save_table, summary_row

from envs.episode import EpisodeConfig, summarize

PAPER = {  # (sensor, arms): (RNI, dual-arm success)
    ("stereo", "dual"): (4.7, 0.659),
    ("stereo", "single"): (8.6, None),
    ("xtion", "dual"): (9.5, 0.463),
    ("xtion", "single"): (13.1, None),
}


def main(argv=None) -> int:
    p = parser(__doc__, episodes=10, out="results/highly_wrinkled")
    p.add_argument("--sensors", default="stereo,xtion,ideal", help="comma-separated: stereo, xtion, ideal")
    p.add_argument("--arms", default="dual,single", help="comma-separated: dual, single")
    args = p.parse_args(argv)
    from jaxcloth.policy import Planner

    planner = Planner()
    groups, rows = {}, []
    for sensor in args.sensors.split(","):
        for arms in args.arms.split(","):
            cfg = EpisodeConfig(
                garment="towel",
                sensor=sensor,
                arms=arms,
                start=args.start,
                resolution=args.resolution,
                max_iterations=args.max_iterations,
            )
            recs = run(cfg, args, planner)
            groups[f"{arms}/{sensor}"] = recs
            rni, dual = PAPER.get((sensor, arms), (None, None))
            rows.append(
                summary_row(
                    f"{arms} arm, {sensor}", recs, paper_rni=rni, paper_dual=dual if arms == "dual" else None
                )
            )
    save_table(
        args.out / "highly_wrinkled_towel.txt", "Highly wrinkled towel (paper: stereo head / Xtion)",
        SUMMARY_HEADER, rows,
    )  # fmt: skip
    if args.render:
        from envs.render import sensor_sheet

        base = EpisodeConfig(garment="towel", start=args.start, resolution=args.resolution)
        sheet = sensor_sheet(base, args.seed, args.out / "renders" / f"sensors_{args.seed}.png")
        print(f"the three sensors on seed {args.seed}'s start: {sheet}")
    (args.out / "highly_wrinkled_towel.json").write_text(
        json.dumps(
            {k: summarize(v) for k, v in groups.items()}
            | {"paper": {f"{a}/{s}": v for (s, a), v in PAPER.items()}},
            indent=2,
        )
    )
    plot_conditions(groups, args.out / "highly_wrinkled.png", "highly wrinkled towel")
    return 0


if __name__ == "__main__":
    sys.exit(main())
