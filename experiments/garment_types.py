"""The paper's garment-type experiment: dual-arm flattening of towels, t-shirts and shorts from
wrinkled starts (the default; ``--start crumpled`` keeps the pushes that fold the cloth). Paper
(Table: RNI for different types of garments, stereo head): towel 4.7, t-shirt 8.9, shorts 6.3.

    python experiments/garment_types.py [--episodes 10] [--seed 0] [--threads N] [--out DIR]
        [--sensor ideal]

Writes DIR/episodes.jsonl (resumes), DIR/garment_types.txt, DIR/garment_types.png.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import json
import sys

from _common import SUMMARY_HEADER, parser, plot_conditions, run, save_table, summary_row

from envs.episode import EpisodeConfig, summarize

PAPER = {"towel": 4.7, "tshirt": 8.9, "shorts": 6.3}


def main(argv=None) -> int:
    p = parser(__doc__, episodes=10, out="results/garment_types")
    p.add_argument("--sensor", default="ideal", choices=("ideal", "xtion", "stereo"))
    args = p.parse_args(argv)
    from jaxcloth.policy import Planner

    planner = Planner()
    groups, rows = {}, []
    for g, paper in PAPER.items():
        cfg = EpisodeConfig(
            garment=g,
            sensor=args.sensor,
            arms="dual",
            start=args.start,
            resolution=args.resolution,
            max_iterations=args.max_iterations,
        )
        recs = run(cfg, args, planner)
        groups[g] = recs
        rows.append(summary_row(g, recs, paper_rni=paper))
    save_table(
        args.out / "garment_types.txt",
        f"Garment types (dual arm, {args.sensor} depth; paper: stereo head)",
        SUMMARY_HEADER,
        rows,
    )
    (args.out / "garment_types.json").write_text(
        json.dumps({k: summarize(v) for k, v in groups.items()} | {"paper": PAPER}, indent=2)
    )
    plot_conditions(groups, args.out / "garment_types.png", "garment types")
    return 0


if __name__ == "__main__":
    sys.exit(main())
