"""The paper's grasping experiments: single-shot success rate and shots per successful grasp on
crumpled t-shirts, shirts, sweaters, jeans and jackets. Paper (§VI-A, real garments): single-shot
success 84.7 % on average (t-shirt 90 %, sweater 93.3 %, jeans 78.3 %, shirt 76.7 %), 1.17 shots
per successful grasp (t-shirt 1.1, sweater 1.1, jeans 1.27, shirt 1.23).

    python experiments/grasping.py [--episodes 10] [--seed 0] [--threads N] [--out DIR] [--shots 5]

One trial: crumple the garment (seeded), sense (ideal depth), perceive, pick a candidate with the
attempt's strategy (flatness priority first, then height priority, alternating; paper §V-A)
that one arm can reach, bring the gripper down along the candidate's normal from its
before-grasp pose, close, and lift by 0.3 m.

**Success** (documented criterion): the fingers close on cloth — a garment vertex lies within
``--grip-radius`` (1.5 cm, about the 25 × 25 mesh's half-diagonal spacing) of the grasping TCP —
and after the lift the grasped point hangs at least 0.25 m above the table, the garment lifted
clear of the table by it, with the simulation stable. A failed shot releases, re-senses and tries
the next candidate (failed candidates are not tried again), up to ``--shots``. The simulator
holds a closed grasp rigidly (an equality constraint), so slipping, the failure mode stiff real
fabric adds, is not modelled: the rates measure perception and planning, and are upper bounds.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
from _common import fmt, parser, print_table

from envs.episode import EpisodeConfig, _Writer, read_records, setup
from envs.executor import Schedule, execute
from envs.wrinkles import highly_wrinkled

GARMENTS = ("tshirt", "shirt", "sweater", "jeans", "jacket")
PAPER = {  # single-shot success, shots per successful grasp (paper Tables: grasping 1 and 2)
    "tshirt": (0.90, 1.10),
    "shirt": (0.767, 1.23),
    "sweater": (0.933, 1.10),
    "jeans": (0.783, 1.27),
    "jacket": (None, None),  # not broken out in the text; the averages include it
    "all": (0.847, 1.17),
}
LIFT = 0.30


def run_trials(garment, seeds, args, planner, writer):
    import jax

    from jaxcloth.geometry import perceive_batch
    from jaxcloth.policy import plan_grasp

    cfg = EpisodeConfig(garment=garment, start="crumpled", resolution=args.resolution)
    sim, sensor, _, params = setup(cfg, min(args.batch, len(seeds)), args.threads)
    table_z = sim.scene.table_z
    out = []
    for c in range(0, len(seeds), sim.nworld):
        chunk = list(seeds[c : c + sim.nworld])
        n = len(chunk)
        ids = np.arange(n)
        t0 = time.perf_counter()
        sim.reset(ids)
        highly_wrinkled(sim, seeds=chunk, ids=ids)
        shots = np.zeros(n, int)
        success = np.zeros(n, bool)
        tried = [[] for _ in range(n)]
        strategies = [[] for _ in range(n)]
        for attempt in range(args.shots):
            live = np.nonzero(~success & ~sim.failed[ids])[0]
            if not len(live):
                break
            frames = sensor.frames(sim, ids, keys=np.asarray(chunk), frame_index=attempt)
            feats = jax.tree.map(np.asarray, perceive_batch(frames, params))
            wp = np.full((n, 2, 3, 3), np.nan)
            grasp_at = -np.ones((n, 2), int)
            planned = np.zeros(n, bool)
            for i in live:
                cand = jax.tree.map(lambda x, i=i: x[i], feats.grasp)
                g = plan_grasp(planner, cand, attempt, exclude=tried[i])
                shots[i] += 1
                strategies[i].append(g.strategy)
                if not g.ok:
                    continue
                tried[i].append(g.candidate)
                before, at = g.poses[0, :3, 3], g.poses[1, :3, 3]
                wp[i, g.arm] = [before, at, at + np.array([0.0, 0.0, LIFT])]
                grasp_at[i, g.arm] = 1
                planned[i] = True
            rows = np.nonzero(planned)[0]
            if len(rows):
                sched = Schedule(
                    wp[rows], np.array([0.0, 0.3, 0.6]), grasp_at[rows], -np.ones((len(rows), 2))
                )
                res = execute(sim, sched, ids[rows], grasp_radius=args.grip_radius)
                sim.step(40, ids[rows])  # hang
                v = sim.vertices(ids[rows])
                for r, i in enumerate(rows):
                    arm = int(np.nonzero(grasp_at[i] >= 0)[0][0])
                    held = res["grasped"][r, arm]
                    lifted = held and v[r, res["grasp_vertex"][r, arm], 2] >= table_z + LIFT - 0.05
                    if held and lifted and not sim.failed[i]:
                        success[i] = True
                    else:
                        for a in range(2):
                            sim.release(a, [int(i)])
                # put back the ones that failed: release, move the grippers away, settle
                back = rows[~success[rows]]
                if len(back):
                    sim.settle(100, ids[back])
        wall = (time.perf_counter() - t0) / n
        for i, s in enumerate(chunk):
            rec = {
                "seed": int(s),
                "garment": garment,
                "experiment": "grasping",
                "success": bool(success[i]),
                "single_shot": bool(success[i] and shots[i] == 1),
                "shots": int(shots[i]),
                "strategies": strategies[i],
                "failed": bool(sim.failed[i]),
                "fail_reason": sim.fail_reason[i],
                "wall_time_s": round(wall, 3),
            }
            writer.write(rec)
            out.append(rec)
    if hasattr(sensor, "close"):
        sensor.close()
    return out


def main(argv=None) -> int:
    p = parser(__doc__, episodes=10, out="results/grasping")
    p.add_argument("--shots", type=int, default=5, help="most grasp attempts per trial")
    p.add_argument("--grip-radius", type=float, default=0.015, help="m (see the success criterion)")
    p.add_argument("--garments", default=",".join(GARMENTS))
    args = p.parse_args(argv)
    if args.workers != 1:
        raise SystemExit("error: grasping.py runs its trials in one process; --workers is not supported")
    from jaxcloth.policy import Planner

    planner = Planner()
    writer = _Writer(args.out)
    seeds = list(range(args.seed, args.seed + args.episodes))
    groups = {}
    for g in args.garments.split(","):
        done = {r["seed"] for r in read_records(args.out / "episodes.jsonl") if r.get("garment") == g}
        todo = [s for s in seeds if s not in done]
        if todo:
            run_trials(g, todo, args, planner, writer)
        groups[g] = [
            r
            for r in read_records(args.out / "episodes.jsonl")
            if r.get("garment") == g and r["seed"] in seeds
        ]
    rows, summary = [], {}

    def stats(recs):
        single = float(np.mean([r["single_shot"] for r in recs])) if recs else float("nan")
        succ = [r["shots"] for r in recs if r["success"]]
        return (
            single,
            (float(np.mean(succ)) if succ else float("nan")),
            float(np.mean([r["success"] for r in recs])),
        )

    for g, recs in list(groups.items()) + [("all", [r for v in groups.values() for r in v])]:
        single, shots, ever = stats(recs)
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
