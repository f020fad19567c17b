"""Benchmark the closed-loop episode runner against raw ``mujoco.batch`` physics of the same steps.

    python experiments/bench_episodes.py [--episodes 32] [--batch 16] [--threads N] [--json FILE]
        [--out DIR]

Runs ``--episodes`` crumpled 25 × 25 towel episodes (dual arm, ideal depth, cap 30) after a
warm-up batch that compiles perception (excluded: it is paid once per process), then steps a raw
``mujoco.batch.Batch`` of the same model (self-collision on) from the runner's final states for
a fixed number of steps, in the same process. ``raw_s`` = the runner's total world-steps / the
raw world-steps per second; ``overhead`` = runner wall / raw_s − 1 (sensing, perception,
planning, metrics and the lockstep waiting of worlds that finished early). Appends one JSON row.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from _bench import append_row  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--out", type=Path, default=None, help="keep the records here (default: a temp dir)")
    p.add_argument("--json", type=Path, default=Path("results/bench_episodes.jsonl"))
    args = p.parse_args(argv)

    import dataclasses

    import mujoco.batch as mjb

    from envs.episode import EpisodeConfig, run_episodes, setup
    from jaxcloth.policy import Planner

    config = EpisodeConfig()
    planner = Planner()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_episodes_"))
    # warm-up: compile perception and the planner's paths on one short batch
    run_episodes(
        dataclasses.replace(config, max_iterations=1),
        range(args.batch),
        batch=args.batch,
        threads=args.threads,
        progress=False,
        planner=planner,
    )
    t0 = time.perf_counter()
    recs = run_episodes(
        config,
        range(args.seed, args.seed + args.episodes),
        batch=args.batch,
        threads=args.threads,
        out_dir=out,
        planner=planner,
    )
    wall = time.perf_counter() - t0
    steps = int(sum(r["steps"] for r in recs))

    # raw physics: the same model and batch size, from crumpled states, for a fixed step count
    sim, _, _, _ = setup(config, args.batch, args.threads)
    from envs.wrinkles import highly_wrinkled

    highly_wrinkled(sim, seeds=range(args.batch))
    raw = mjb.Batch(sim.model, nsim=args.batch, nthread=args.threads)
    for f in sim._fields:
        raw.bind(f)[:] = sim._views[f]
    nstep = 200
    raw.step(nstep=10)
    t1 = time.perf_counter()
    for _ in range(nstep // 10):
        raw.step(nstep=10)
    raw_rate = args.batch * nstep / (time.perf_counter() - t1)
    raw_s = steps / raw_rate
    row = {
        "benchmark": "episodes",
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "machine": {"platform": platform.platform(), "cores": os.cpu_count(), "threads": args.threads},
        "episodes": len(recs),
        "batch": args.batch,
        "wall_s": wall,
        "episodes_per_hour": len(recs) * 3600.0 / wall,
        "steps_per_episode": steps / max(len(recs), 1),
        "rni_mean": float(np.mean([r["rni"] for r in recs])),
        "raw_world_steps_per_s": raw_rate,
        "raw_s": raw_s,
        "overhead": wall / raw_s - 1.0,
    }
    print(
        f"{row['episodes']} episodes in {wall:.0f} s -> {row['episodes_per_hour']:.0f} episodes/hour; "
        f"{row['steps_per_episode']:.0f} steps/episode (RNI {row['rni_mean']:.2f}); raw mujoco.batch "
        f"{raw_rate:.0f} world-steps/s -> {raw_s:.0f} s of physics; runner overhead "
        f"{100 * row['overhead']:.0f} %"
    )
    append_row(args.json, row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
