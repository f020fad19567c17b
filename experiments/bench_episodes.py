"""Benchmark the closed-loop episode runner against raw ``mujoco.batch`` physics of the same steps.

    python experiments/bench_episodes.py [--episodes 32] [--batch 16] [--threads N] [--json FILE]
        [--out DIR] [--sample-every 10] [--workers W [--worker-batch B]]

Runs ``--episodes`` crumpled 25 × 25 towel episodes (dual arm, ideal depth, cap 30) after a
warm-up batch that compiles perception (excluded: it is paid once per process), in the same
process as its physics reference:

* every simulator step call of the run is counted (world-steps, and the wall time spent inside
  MuJoCo), and every ``--sample-every``-th call saves the states of the worlds it steps;
* after the run, the saved states are stepped again in a raw ``mujoco.batch.Batch`` of the same
  model, ``--batch`` worlds per call with the same step counts (no Python loop, no checks, every
  world busy): the raw world-steps per second *on the runner's own states* (a cloth being pushed
  or pulled costs up to 1.5× a resting one, so settled states alone would flatter the runner).

``raw_s`` = the run's world-steps / that rate; ``overhead`` = runner wall / ``raw_s`` − 1: sensing,
perception, planning, metrics, the Python stepping loop and the lockstep waits (worlds at rest
while others settle, slots waiting for a refill). Appends one JSON row.

With ``--workers W`` (> 1) the same seeds run once more in an :class:`~envs.episode.EpisodePool`
of ``W`` worker processes (``--worker-batch`` worlds and ``threads // W`` MuJoCo threads each).
Like the one-process run, the pool is warmed up first on a short batch in every worker (its
start and compile, ``start_s``, are reported apart: a sweep or an experiment pays them once),
then timed from the call to the last record. Its overhead is taken against the same raw
physics, and against the raw rate replayed again right after it (the VM's speed drifts by up
to ~25 % within a run). The records are compared with the one-process run's (they may differ by the IK
caveat of ``envs/episode.py``; the differing seeds are listed).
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


class StepRecorder:
    """Counts a simulator's step calls and keeps the pre-step states of every ``every``-th."""

    def __init__(self, every: int):
        self.every = every
        self.calls = 0
        self.world_steps = 0
        self.step_s = 0.0
        self.step_cpu_s = 0.0
        self.samples: list[tuple[np.ndarray, int]] = []  # (states (k, S), nstep)

    def wrap(self, step):
        def recorded(sim, nstep=1, ids=None):
            ids = np.arange(sim.nworld) if ids is None else np.atleast_1d(np.asarray(ids, int))
            live = ids[~sim.failed[ids]]
            if live.size and nstep > 0:
                if self.calls % self.every == 0:
                    self.samples.append((sim.get_state(live), int(nstep)))
                self.calls += 1
                self.world_steps += live.size * nstep
            t0, c0 = time.perf_counter(), time.process_time()
            step(sim, nstep, ids)
            self.step_s += time.perf_counter() - t0
            self.step_cpu_s += time.process_time() - c0

        return recorded


def replay_rate(sim, samples, batch: int) -> tuple[float, int, float]:
    """Raw world-steps/s, world-steps replayed and cores busy (process CPU s per wall s) of the
    sampled states: rows with the same step count are stepped together, ``batch`` worlds per
    ``mujoco.batch`` call (a short last group is padded with repeats, whose steps are counted)."""
    by_n: dict[int, list[np.ndarray]] = {}
    for states, n in samples:
        by_n.setdefault(n, []).extend(states)
    total_t, total_cpu, total_ws = 0.0, 0.0, 0
    for n, rows in sorted(by_n.items()):
        rows = np.asarray(rows)
        for s in range(0, len(rows), batch):
            part = rows[s : s + batch]
            if len(part) < batch:
                part = part[np.arange(batch) % len(part)]
            sim.set_state(part)
            t0, c0 = time.perf_counter(), time.process_time()
            sim.batch.step(None, nstep=n)
            total_t += time.perf_counter() - t0
            total_cpu += time.process_time() - c0
            total_ws += batch * n
    return total_ws / total_t, total_ws, total_cpu / total_t


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--sample-every", type=int, default=10, help="save the states of every N-th step call")
    p.add_argument("--out", type=Path, default=None, help="keep the records here (default: a temp dir)")
    p.add_argument("--json", type=Path, default=Path("results/bench_episodes.jsonl"))
    p.add_argument("--workers", type=int, default=1, help="also run the seeds in this many processes")
    p.add_argument("--worker-batch", type=int, default=8, help="worlds per worker process")
    args = p.parse_args(argv)

    import dataclasses

    import envs.batch
    from envs.episode import EpisodeConfig, EpisodePool, run_episodes, setup
    from jaxcloth.policy import Planner

    config = EpisodeConfig()
    seeds = range(args.seed, args.seed + args.episodes)
    planner = Planner()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_episodes_"))
    # warm-up: compile perception and the planner's paths on one short batch
    t_warm = time.perf_counter()
    run_episodes(
        dataclasses.replace(config, max_iterations=1),
        range(args.batch),
        batch=args.batch,
        threads=args.threads,
        progress=False,
        planner=planner,
    )
    warmup_s = time.perf_counter() - t_warm
    rec = StepRecorder(args.sample_every)
    plain_step = envs.batch.NativeBatch.step
    envs.batch.NativeBatch.step = rec.wrap(plain_step)
    try:
        cpu0 = time.process_time()
        t0 = time.perf_counter()
        recs = run_episodes(
            config, seeds, batch=args.batch, threads=args.threads, out_dir=out, planner=planner
        )
        wall = time.perf_counter() - t0
        cpu = time.process_time() - cpu0
    finally:
        envs.batch.NativeBatch.step = plain_step
    steps = int(sum(r["steps"] for r in recs))
    assert steps == rec.world_steps, (steps, rec.world_steps)

    sim, _, _, _ = setup(config, args.batch, args.threads)
    raw_rate, replayed, raw_busy = replay_rate(sim, rec.samples, args.batch)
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
        "failed": int(sum(r["halt_reason"] == "failed" for r in recs)),
        "in_runner_step_s": rec.step_s,
        "in_runner_step_busy_cores": rec.step_cpu_s / max(rec.step_s, 1e-9),
        "cpu_s": cpu,
        "busy_cores": cpu / wall,
        "raw_world_steps_per_s": raw_rate,
        "replayed_world_steps": replayed,
        "raw_busy_cores": raw_busy,
        "raw_s": raw_s,
        "physics_bound_episodes_per_hour": len(recs) * 3600.0 / raw_s,
        "overhead": wall / raw_s - 1.0,
        "warmup_s": warmup_s,
    }
    if args.workers > 1:
        # a warm pool, like the one-process run: its start and compile (a short batch in every
        # worker) are timed apart; a sweep or an experiment pays them once
        t0 = time.perf_counter()
        with EpisodePool(args.workers, threads=args.threads) as pool:
            run_episodes(
                dataclasses.replace(config, max_iterations=1),
                range(args.workers * args.worker_batch),
                batch=args.worker_batch,
                pool=pool,
                progress=False,
            )
            start_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            wrecs = run_episodes(config, seeds, batch=args.worker_batch, pool=pool, progress=False)
            wwall = time.perf_counter() - t0

        def strip(records):
            return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in records]

        same = strip(recs) == strip(wrecs)
        differ = [a["seed"] for a, b in zip(strip(recs), strip(wrecs)) if a != b]
        # the VM's speed drifts: the raw rate again, right after the pool's run
        raw_after, _, _ = replay_rate(sim, rec.samples, args.batch)
        raw_s_after = steps / raw_after
        row["workers"] = {
            "workers": args.workers,
            "batch_per_worker": args.worker_batch,
            "start_s": start_s,
            "wall_s": wwall,
            "episodes_per_hour": len(wrecs) * 3600.0 / wwall,
            "overhead": wwall / raw_s - 1.0,
            "raw_world_steps_per_s_after": raw_after,
            "overhead_against_raw_after": wwall / raw_s_after - 1.0,
            "same_records": same,
            "differing_seeds": differ,
        }
    print(
        f"{row['episodes']} episodes in {wall:.0f} s -> {row['episodes_per_hour']:.0f} episodes/hour; "
        f"{row['steps_per_episode']:.0f} world-steps/episode (RNI {row['rni_mean']:.2f}); "
        f"{rec.step_s:.0f} s inside MuJoCo's step calls "
        f"({rec.step_cpu_s / max(rec.step_s, 1e-9):.2f} cores busy); {cpu / wall:.2f} cores busy on average\n"
        f"raw mujoco.batch on {replayed} replayed world-steps of the run's own states: "
        f"{raw_rate:.0f} world-steps/s ({raw_busy:.2f} cores busy) -> {raw_s:.0f} s of physics "
        f"(physics bound {row['physics_bound_episodes_per_hour']:.0f} episodes/hour); "
        f"runner overhead {100 * row['overhead']:.0f} %"
    )
    if args.workers > 1:
        w = row["workers"]
        print(
            f"{args.workers} worker processes ({args.worker_batch} worlds each, started and compiled in "
            f"{w['start_s']:.0f} s; the one-process warm-up took {warmup_s:.0f} s): {w['wall_s']:.0f} s "
            f"-> {w['episodes_per_hour']:.0f} episodes/hour; overhead {100 * w['overhead']:.0f} % over the "
            f"same raw physics ({100 * w['overhead_against_raw_after']:.0f} % against the raw rate measured "
            f"again after it, {w['raw_world_steps_per_s_after']:.0f} world-steps/s); records "
            f"{'identical' if w['same_records'] else 'DIFFERENT'}"
        )
        if w["differing_seeds"]:
            print(f"differing seeds {w['differing_seeds']}: the IK caveat of envs/episode.py")
    append_row(args.json, row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
