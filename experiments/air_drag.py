"""Air drag on the cloth: the scene's ``air_drag`` (vertex damping per unit mass, 1/s) measured on
single-wrinkle and crumpled episodes, and on a free-falling towel.

    python experiments/air_drag.py [--drags 0,4] [--episodes 12] [--seed 0] [--threads N] [--out DIR]

For each drag value, in this process (the registered towel scenes are rebuilt with that drag;
their starts are simulated, since a bank of starts holds one drag):

* **fall**: a flat towel dropped from 0.3 m above the table: the time to first touch the table
  against free fall's ``√(2h/g)`` (drag ``c`` on a vertex of mass ``m`` is the force ``−c·m·v``,
  so it slows a fall by the terminal speed ``g/c``; 4 s⁻¹ gives 2.5 m/s);
* **single wrinkle** (3 cm × 8 cm, dual arm, ideal depth) and **crumpled** towels (dual arm,
  ideal depth): RNI, ``rni_true`` (actions until the cloth is truly flat, envs.flatness), final coverage,
  final true max wrinkle height, unstable episodes, simulation steps, wall time.

Writes DIR/air_drag.txt and DIR/<drag>/<start>/episodes.jsonl (resumes).
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import dataclasses
import sys
import time

import numpy as np
from _common import fmt, parser, save_table

from envs import EpisodeConfig, registry, run_episodes, summarize
from envs.scene import build_scene


def fall_time(config, drop: float = 0.3) -> float:
    """Seconds until the lowest vertex of the flat garment of ``config`` (a
    :class:`~envs.scene.SceneConfig`), raised by ``drop`` m and let go at rest, first comes within
    1 mm of its resting height (MuJoCo stepped directly)."""
    import mujoco

    scene = build_scene(config)
    data = mujoco.MjData(scene.model)
    data.qpos[scene.vertex_qpos[:, 2]] += drop
    mujoco.mj_forward(scene.model, data)
    for k in range(1, 4000):
        mujoco.mj_step(scene.model, data)
        if data.xpos[scene.vertex_bodies, 2].min() <= scene.rest_z + 0.001:
            return k * scene.model.opt.timestep
    return float("nan")


def main(argv=None) -> int:
    p = parser(__doc__, episodes=12, out="results/air_drag")
    p.add_argument("--drags", default="0,4", help="comma-separated air_drag values, 1/s")
    args = p.parse_args(argv)
    from jaxcloth.policy import Planner

    planner = Planner()
    rows = []
    original = {k: registry.SCENES[k] for k in ("towel", "towel_crumpled")}
    try:
        for drag in [float(x) for x in args.drags.split(",")]:
            for name, fn in original.items():  # the towel scenes with this drag
                registry.SCENES[name] = lambda fn=fn, drag=drag: dataclasses.replace(fn(), air_drag=drag)
            t_fall = fall_time(registry.default_config("towel"))
            free = float(np.sqrt(2 * 0.3 / 9.81))
            rows.append([f"{drag:g}", "fall 0.3 m", "1", "—", "—", "—", "—", "0", "—",
                         f"{t_fall:.3f} s to the table (free fall {free:.3f} s)"])  # fmt: skip
            for start in ("single_wrinkle", "crumpled"):
                cfg = EpisodeConfig(
                    start=start, resolution=args.resolution, max_iterations=args.max_iterations
                )
                t0 = time.perf_counter()
                recs = list(
                    run_episodes(
                        cfg,
                        range(args.seed, args.seed + args.episodes),
                        batch=args.batch,
                        out_dir=args.out / f"drag_{drag:g}" / start,
                        planner=planner,
                        threads=args.threads,
                    )  # fmt: skip
                )
                wall = time.perf_counter() - t0
                s = summarize(recs)
                rows.append(
                    [
                        f"{drag:g}",
                        start,
                        str(s["episodes"]),
                        f"{fmt(s['rni_mean'])} ± {fmt(s['rni_std'])}",
                        f"{fmt(s['rni_true_mean'])} ({fmt(s['truly_flat'], '.0f', pct=True)})",
                        fmt(s["final_coverage"], ".3f"),
                        fmt(1000 * s["final_max_wrinkle_height"], ".1f"),
                        str(s["failed"]),
                        f"{np.mean([r['steps'] for r in recs]):.0f}",
                        f"{wall:.0f}",
                    ]
                )
    finally:
        registry.SCENES.update(original)
    save_table(
        args.out / "air_drag.txt",
        "Air drag (dual arm, ideal depth)",
        ["air_drag 1/s", "start", "episodes", "RNI", "rni_true (truly flat)", "final coverage",
         "final true max height mm", "failed", "steps/episode", "wall s (resumed: less)"],
        rows,
    )  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
