"""The paper's grasping experiments: single-shot success rate and shots per successful grasp on
crumpled t-shirts, shirts, sweaters, jeans and jackets. Paper (§VI-A, real garments): single-shot
success 84.7 % on average (t-shirt 90 %, sweater 93.3 %, jeans 78.3 %, shirt 76.7 %), 1.17 shots
per successful grasp (t-shirt 1.1, sweater 1.1, jeans 1.27, shirt 1.23).

    python experiments/grasp_success.py [--episodes 10] [--seed 0] [--threads N] [--out DIR] [--shots 5]
        [--garments tshirt,shirt,sweater,jeans,jacket] [--workers W | --ray ADDRESS]

Each trial is a :class:`~envs.config.GraspConfig` episode run by the runner
(:func:`envs.run_episodes`; the protocol and the success criterion are in the config's
docstring): the garment crumpled (seeded), then up to ``--shots`` attempts with the paper's
alternating strategies. Writes DIR/episodes.jsonl and DIR/grasping.csv as trials end (resumes),
DIR/grasping.txt, DIR/grasping.json and DIR/grasping.png.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import json
import sys

import numpy as np
from _common import executor, fmt, parser, print_table

from envs import GraspConfig, GraspTask, run_episodes

GARMENTS = ("tshirt", "shirt", "sweater", "jeans", "jacket")
PAPER = {  # single-shot success, shots per successful grasp (paper Tables: grasping 1 and 2)
    "tshirt": (0.90, 1.10),
    "shirt": (0.767, 1.23),
    "sweater": (0.933, 1.10),
    "jeans": (0.783, 1.27),
    "jacket": (None, None),  # not broken out in the text; the averages include it
    "all": (0.847, 1.17),
}


def main(argv=None) -> int:
    p = parser(__doc__, episodes=10, out="results/grasping")
    p.add_argument("--shots", type=int, default=5, help="most grasp attempts per trial")
    p.add_argument("--grip-radius", type=float, default=0.015, help="m (see the success criterion)")
    p.add_argument("--garments", default=",".join(GARMENTS))
    args = p.parse_args(argv)
    from jaxcloth.policy import Planner

    planner = Planner()
    seeds = list(range(args.seed, args.seed + args.episodes))
    groups = {}
    for g in args.garments.split(","):
        cfg = GraspConfig(
            garment=g, resolution=args.resolution, shots=args.shots, grip_radius=args.grip_radius
        )
        groups[g] = list(
            run_episodes(
                cfg,
                seeds,
                batch=args.batch,
                out_dir=args.out,
                planner=planner,
                render=args.render,
                render_dir=args.out / "renders" / f"grasp_{g}",
                **executor(args),
            )
        )
    rows, summary = [], {}
    for g, recs in list(groups.items()) + [("all", [r for v in groups.values() for r in v])]:
        s = GraspTask.summarize(recs)
        single, shots, ever = (
            s.get(k, float("nan"))
            for k in ("single_shot_success", "shots_per_success", "success_within_shots")
        )
        ps, pn = PAPER.get(g, (None, None))
        summary[g] = {
            "trials": len(recs),
            "single_shot_success": single,
            "shots_per_success": shots,
            "success_within_shots": ever,
            "paper": {"single_shot_success": ps, "shots_per_success": pn},
        }
        rows.append(
            [
                g,
                str(len(recs)),
                fmt(single, ".1f", pct=True),
                fmt(ps, ".1f", pct=True) if ps else "—",
                fmt(shots),
                fmt(pn) if pn else "—",
                fmt(ever, ".0f", pct=True),
            ]
        )
    text = print_table(
        "Grasping (ideal depth, crumpled garments)",
        [
            "garment",
            "trials",
            "single-shot",
            "(paper)",
            "shots/success",
            "(paper)",
            f"success ≤ {args.shots} shots",
        ],
        rows,
    )
    (args.out / "grasping.txt").write_text(text + "\n")
    (args.out / "grasping.json").write_text(json.dumps(summary, indent=2))
    _plot(summary, args.out / "grasping.png")
    return 0


def _plot(summary, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(summary)
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5))
    x = np.arange(len(names))
    for ax, key, label in (
        (a, "single_shot_success", "single-shot success"),
        (b, "shots_per_success", "shots per success"),
    ):
        ax.bar(x - 0.2, [summary[n][key] for n in names], 0.4, label="ours (sim)")
        ax.bar(x + 0.2, [summary[n]["paper"][key] or np.nan for n in names], 0.4, label="paper")
        ax.set_xticks(x, names, rotation=20)
        ax.set_ylabel(label)
    a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
