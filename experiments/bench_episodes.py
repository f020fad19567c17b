"""Benchmark the episode runner against raw ``mujoco.batch`` physics of the same steps, with and
without a bank of starts, on a local pool and on Ray, and the driver's cost per record.

    python experiments/bench_episodes.py [--episodes 32] [--batch 16] [--threads N] [--seed S]
        [--parts simulated,bank,profile,pool,ray,driver] [--workers 2] [--worker-batch 8]
        [--driver-records 10000] [--json FILE]

Crumpled 25 × 25 towel episodes (dual arm, ideal depth, cap 30), after a warm-up that compiles
perception (excluded: a process pays it once). Parts (``--parts``):

* ``simulated``: the episodes in this process, starts simulated. Every simulator step call is
  counted (world-steps, wall time inside MuJoCo) and every ``--sample-every``-th call keeps the
  states it steps; after the run those states are stepped again in a raw ``mujoco.batch.Batch``
  of the same model, ``--batch`` worlds per call with the same step counts (no Python loop, no
  checks, every world busy): the raw rate *on the run's own states* (a cloth being pulled costs
  up to 1.5× a resting one). ``physics bound`` = episodes / (world-steps / raw rate), and the
  run's ``fraction of the bound`` = its episodes per hour / the bound.
* ``bank``: the starts of the same seeds are built into a bank (timed apart), then the episodes
  run from it in this process: the same measurement, on the steps after the start. The records
  must equal the ``simulated`` run's.
* ``profile``: the same seeds from the bank in this process again, with every stage of the loop
  timed (exclusive wall time: render, sensor model, perception, decision, IK, collision, the
  planner's own loop, execution, settle, the MuJoCo steps, start restore, observing, the record
  and the results store; what is left is the loop and the driver): per episode, per action and
  per world-step, and the frames perceived (every running world is perceived each iteration,
  so a frame that halts costs perception but no action).
* ``pool``: the same seeds from the bank in a warm :class:`~envs.local_executors.LocalPool` of
  ``--workers`` processes (``--worker-batch`` worlds, ``threads // workers`` MuJoCo threads each);
  its start and compile are timed apart.
* ``ray``: the same in a warm :class:`~envs.ray_executor.RayExecutor` on a local Ray instance
  bound to 127.0.0.1 (``--workers`` actors × 1 CPU), against the pool: the ratio of their
  episodes per hour, and the driver's CPU seconds per record.
* ``driver``: ``--driver-records`` records through :func:`envs.run_episodes`' driver (results
  store, progress bar, resume set) from a stub executor that hands back copies of a real record
  at once: the driver's cost per record and its resident memory over the run (sampled every
  1,000 records), then reading them all back (:class:`~envs.results.Records`, streamed).

At the end, the scale figures (:func:`scale_figures`: computed from the parts that ran, not
measured beyond this machine): episodes per hour a core from a bank, the driver's records per
second, the coordinator's CPU per record, and where a 64-core node and a 16-node cluster of them
would saturate one driver core.

The raw rate is measured again after each executor run (the VM's speed drifts within a run);
each run's fraction of the bound uses the rate measured nearest it. Each part prints its line and
appends its JSON row to ``--json`` as soon as it ends (the rows of one run share ``time``), so a
part that fails loses none of the earlier parts' figures. The ``ray`` part starts a Ray instance
of its own (``address="local"``), also where a cluster is already running on the machine.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from _bench import StageProfile, append_row  # noqa: E402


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


class StubExecutor:
    """Hands back a copy of one record per job at once (the ``driver`` part): what remains is the
    driver's own work per record."""

    def __init__(self, record: dict):
        self.record = record

    def run(self, task, jobs, *, batch, planner_params, emit, starts=None):
        for index, seed, _ in jobs:
            emit(index, dict(self.record, seed=int(seed)))


def rss_mb() -> float:
    """This process's resident memory now, MB (Linux ``/proc/self/statm``)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def strip(records, drop=("wall_time_s", "start_from")):
    return [{k: v for k, v in r.items() if k not in drop} for r in records]


def timed_run(config, seeds, recorder=None, **kw):
    """``(records, wall s, driver CPU s)`` of one :func:`run_episodes` call (its steps counted by
    ``recorder`` when it runs in this process)."""
    import envs.batch
    from envs import run_episodes

    plain = envs.batch.NativeBatch.step
    if recorder is not None:
        envs.batch.NativeBatch.step = recorder.wrap(plain)
    try:
        c0, t0 = time.process_time(), time.perf_counter()
        recs = list(run_episodes(config, seeds, progress=False, **kw))
        return recs, time.perf_counter() - t0, time.process_time() - c0
    finally:
        envs.batch.NativeBatch.step = plain


def stage_profile(config, seeds, bank, local: dict, out_dir: Path) -> tuple[list[str], dict]:
    """The runner's time by stage on ``seeds`` from ``bank`` in this process, writing its records
    to ``out_dir`` as a real run does: per episode, per action, per world-step."""
    import envs.actuation
    import envs.batch
    import envs.results
    import envs.sensors
    import envs.tasks
    import jaxcloth.geometry
    from envs import run_episodes
    from jaxcloth.policy import ArmIK, CollisionChecker, Planner

    counter = StepRecorder(every=1 << 60)  # counts world-steps (keeps the first call's states only)
    plain = envs.batch.NativeBatch.step
    envs.batch.NativeBatch.step = counter.wrap(plain)
    prof = StageProfile()
    for owner, name, stage in (
        (envs.batch.NativeBatch, "step", "physics (MuJoCo steps)"),
        (envs.batch.NativeBatch, "settle", "settle (its loop)"),
        (envs.batch.NativeBatch, "set_state", "start restore"),
        (envs.tasks.FlattenTask, "simulate_starts", "start simulation"),
        (envs.sensors.DepthSensor, "render_depth", "render"),
        (envs.sensors.DepthSensor, "render_silhouette", "render"),
        (envs.sensors.DepthSensor, "frames", "sensor model"),
        (envs.tasks.FlattenTask, "decide", "decision"),
        (Planner, "plan", "planning (its loop)"),
        (ArmIK, "solve", "IK"),
        (CollisionChecker, "path_free", "collision"),
        (envs.actuation, "execute", "execution (its loop)"),
        (envs.tasks.FlattenTask, "observe", "observe (metrics)"),
        (envs.tasks.FlattenTask, "record", "record"),
        (envs.results.ResultStore, "write", "results store"),
    ):
        prof.wrap(owner, name, stage)
    prof.wrap(jaxcloth.geometry, "perceive_batch", "perception", block=True)
    perceived = [0]  # frames of running worlds perceived
    timed_perceive = jaxcloth.geometry.perceive_batch

    def counted(frames, params, *a, active=None, **kw):
        perceived[0] += int(np.sum(active)) if active is not None else int(np.shape(frames.depth)[0])
        return timed_perceive(frames, params, *a, active=active, **kw)

    jaxcloth.geometry.perceive_batch = counted
    try:
        t0 = time.perf_counter()
        recs = list(run_episodes(config, seeds, progress=False, starts=bank, out_dir=out_dir, **local))
        wall = time.perf_counter() - t0
    finally:
        jaxcloth.geometry.perceive_batch = timed_perceive
        prof.restore()
        envs.batch.NativeBatch.step = plain
    actions = sum(int(r["iterations"]) for r in recs)
    lines, table = prof.table(wall, len(recs), actions, counter.world_steps)
    per_frame = 1e3 * prof.seconds["perception"] / max(perceived[0], 1)
    head = (f"  {len(recs)} episodes, {actions} actions, {perceived[0]} frames perceived, "
            f"{counter.world_steps} world-steps in {wall:.0f} s ({1e3 * wall / max(actions, 1):.0f} ms an "
            f"action; perception {per_frame:.1f} ms a frame)")  # fmt: skip
    return [head, *lines], {"wall_s": wall, "episodes": len(recs), "actions": actions, "frames": perceived[0],
                            "perception_ms_per_frame": per_frame, "world_steps": counter.world_steps,
                            "stages": table}  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--parts", default="simulated,bank,profile,pool,ray,driver")
    p.add_argument("--sample-every", type=int, default=10, help="save the states of every N-th step call")
    p.add_argument("--workers", type=int, default=2, help="local worker processes, and Ray actors")
    p.add_argument("--worker-batch", type=int, default=8, help="worlds per worker process or actor")
    p.add_argument("--driver-records", type=int, default=10_000)
    p.add_argument("--json", type=Path, default=Path("results/bench_episodes.jsonl"))
    args = p.parse_args(argv)
    parts = set(args.parts.split(","))
    unknown = parts - {"simulated", "bank", "profile", "pool", "ray", "driver"}
    if unknown:
        p.error(f"unknown parts {sorted(unknown)}")

    import dataclasses

    from envs import EpisodeConfig, LocalPool, build_bank, run_episodes, setup
    from jaxcloth.policy import Planner

    config = EpisodeConfig()
    seeds = list(range(args.seed, args.seed + args.episodes))
    planner = Planner()
    tmp = Path(tempfile.mkdtemp(prefix="bench_episodes_"))
    n = len(seeds)
    row = {
        "benchmark": "episodes",
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "machine": {"platform": platform.platform(), "cores": os.cpu_count(), "threads": args.threads},
        "episodes": n,
        "batch": args.batch,
    }
    sim = setup(config, args.batch, args.threads).sim  # the raw replay's batch
    local = dict(batch=args.batch, threads=args.threads, planner=planner)
    lines = []

    def say(line: str) -> None:
        lines.append(line)
        print(line, flush=True)

    def done(part: str) -> None:
        """The part's row, appended as soon as it ends (with the run's head)."""
        head = {
            k: row[k] for k in ("benchmark", "time", "machine", "episodes", "batch", "warmup_s") if k in row
        }
        append_row(args.json, {**head, "part": part, part: row[part]})

    t0 = time.perf_counter()
    run_episodes(dataclasses.replace(config, max_iterations=1), range(args.batch), progress=False, **local)
    row["warmup_s"] = time.perf_counter() - t0

    def in_process(name, **kw):
        rec = StepRecorder(args.sample_every)
        recs, wall, cpu = timed_run(config, seeds, rec, **local, **kw)
        rate, replayed, busy = replay_rate(sim, rec.samples, args.batch)
        bound = n * 3600.0 / (rec.world_steps / rate)
        out = {
            "wall_s": wall,
            "episodes_per_hour": n * 3600.0 / wall,
            "world_steps_per_episode": rec.world_steps / n,
            "in_runner_step_s": rec.step_s,
            "busy_cores": cpu / wall,
            "raw_world_steps_per_s": rate,
            "raw_busy_cores": busy,
            "physics_bound_episodes_per_hour": bound,
            "fraction_of_bound": n * 3600.0 / wall / bound,
            "rni_mean": float(np.mean([r["rni"] for r in recs])),
            "failed": int(sum(r["halt_reason"] == "failed" for r in recs)),
        }
        row[name] = out
        say(
            f"{name:>9}: {n} episodes in {wall:.0f} s -> {out['episodes_per_hour']:.0f} episodes/hour; "
            f"{out['world_steps_per_episode']:.0f} world-steps/episode; raw {rate:.0f} world-steps/s -> "
            f"physics bound {bound:.0f}/h; {100 * out['fraction_of_bound']:.0f} % of the bound"
        )
        return recs, rate

    base = None
    if "simulated" in parts:
        base, _ = in_process("simulated")
        done("simulated")
    bank = None
    if parts & {"bank", "profile", "pool", "ray"}:
        t0 = time.perf_counter()
        bank = build_bank(config, seeds, tmp / "bank", batch=args.batch, threads=args.threads, progress=False)
        built = row["bank_build"] = {
            "seconds": time.perf_counter() - t0,
            "mb": sum(f.stat().st_size for f in bank.path.iterdir()) / 2**20,
        }
        say(f"bank of {n} starts built in {built['seconds']:.0f} s ({built['mb']:.1f} MB)")
        done("bank_build")
    banked, rate = None, None
    if "bank" in parts:
        banked, rate = in_process("bank", starts=bank)
        if base is not None:
            row["bank"]["same_records_as_simulated"] = strip(banked) == strip(base)
        done("bank")
    ref = banked or base

    def executor_run(name, make):
        t0 = time.perf_counter()
        with make() as ex:
            run_episodes(
                dataclasses.replace(config, max_iterations=1),
                range(args.workers * args.worker_batch),
                batch=args.worker_batch,
                executor=ex,
                progress=False,
            )
            start_s = time.perf_counter() - t0
            recs, wall, cpu = timed_run(config, seeds, batch=args.worker_batch, executor=ex, starts=bank)
        after, _, _ = replay_rate(sim, row_samples[0], args.batch) if row_samples else (None, 0, 0)
        out = {
            "start_s": start_s,
            "wall_s": wall,
            "episodes_per_hour": n * 3600.0 / wall,
            "driver_cpu_s_per_record": cpu / n,
            "raw_world_steps_per_s_after": after,
        }
        if ref is not None:
            out["same_records"] = strip(recs) == strip(ref)
            out["differing_seeds"] = [a["seed"] for a, b in zip(strip(recs), strip(ref)) if a != b]
        if after and "bank" in row:
            steps = row["bank"]["world_steps_per_episode"] * n
            out["fraction_of_bound"] = out["episodes_per_hour"] / (n * 3600.0 / (steps / after))
        row[name] = out
        say(
            f"{name:>9}: {args.workers} x {args.worker_batch} worlds (started in {start_s:.0f} s): "
            f"{n} episodes "
            f"in {wall:.0f} s -> {out['episodes_per_hour']:.0f} episodes/hour"
            + (
                f", {100 * out['fraction_of_bound']:.0f} % of the bound (raw {after:.0f}/s after)"
                if "fraction_of_bound" in out
                else ""
            )
            + f"; driver {1e3 * cpu / n:.1f} ms CPU per record; records "
            + ("identical" if out.get("same_records") else f"DIFFERENT {out.get('differing_seeds')}")
        )

    if "profile" in parts:
        say("  profile: the same episodes from the bank, in this process, every stage timed:")
        prof_lines, row["profile"] = stage_profile(config, seeds, bank, local, tmp / "profile")
        for line in prof_lines:
            say(line)
        done("profile")

    row_samples = []
    if "bank" in parts:  # the replay after each executor run uses the bank run's states
        rec = StepRecorder(args.sample_every)
        timed_run(
            dataclasses.replace(config, max_iterations=2), seeds[: args.batch], rec, **local, starts=bank
        )
        row_samples.append(rec.samples)
    if "pool" in parts:
        executor_run("pool", lambda: LocalPool(args.workers, threads=args.threads))
        done("pool")
    if "ray" in parts:
        import logging

        import ray

        from envs.ray_executor import RayExecutor

        ray.init(
            address="local",  # an instance of its own, even beside a running cluster
            num_cpus=args.workers,
            include_dashboard=False,
            logging_level=logging.WARNING,
            log_to_driver=False,
            _node_ip_address="127.0.0.1",
        )
        try:
            executor_run("ray", lambda: RayExecutor(actors=args.workers, cpus_per_actor=1))
        finally:
            ray.shutdown()
        if "pool" in row:
            row["ray"]["against_pool"] = row["ray"]["episodes_per_hour"] / row["pool"]["episodes_per_hour"]
            say(f"      ray / pool episodes per hour: {row['ray']['against_pool']:.2f}")
        done("ray")
    if "driver" in parts:
        one = (ref or base or [None])[0]
        if one is None:
            one, _, _ = timed_run(dataclasses.replace(config, max_iterations=1), seeds[:1], **local)
            one = one[0]
        m = args.driver_records
        mem = []

        class Sampled(StubExecutor):
            def run(self, task, jobs, **kw):
                emit = kw.pop("emit")

                def sample(index, rec):
                    emit(index, rec)
                    if index % 1000 == 0:
                        mem.append(rss_mb())

                super().run(task, jobs, emit=sample, **kw)

        rss0 = rss_mb()
        c0, t0 = time.process_time(), time.perf_counter()
        got = run_episodes(config, range(m), out_dir=tmp / "driver", executor=Sampled(one), progress=True)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        t1 = time.perf_counter()
        count = sum(1 for _ in got)
        read_s = time.perf_counter() - t1
        row["driver"] = {
            "records": m,
            "wall_s_per_record": wall / m,
            "cpu_s_per_record": cpu / m,
            "rss_mb_start": rss0,
            "rss_mb_samples": mem,
            "read_back_s": read_s,
            "read_back": count,
            "jsonl_mb": (tmp / "driver" / "episodes.jsonl").stat().st_size / 2**20,
        }
        say(
            f"   driver: {m} records: {1e3 * wall / m:.2f} ms per record ({1e3 * cpu / m:.2f} ms CPU); "
            f"resident memory {rss0:.0f} MB at the start, {min(mem):.0f}-{max(mem):.0f} MB over the run; "
            f"read back in {read_s:.1f} s"
        )
        done("driver")
    scale = scale_figures(row, args.workers, args.threads)
    if scale:
        row["scale"] = scale
        for line in scale_lines(scale):
            say(line)
        done("scale")
    print("\nsummary\n" + "\n".join(lines))
    return 0


#: the machines the scale figures are computed for: (name, cores per node, nodes)
SCALES = (("a 64-core node", 64, 1), ("a 16-node cluster of 64 cores", 64, 16))


def scale_figures(row: dict, workers: int, threads: int) -> dict:
    """Scale figures from the parts that ran: episodes per hour per core from a bank
    (the pool's, else the in-process run's), the driver's limit in records per second (the
    ``driver`` part), the coordinator's CPU per record (the pool's and Ray's driver), and for
    each of :data:`SCALES` the episodes per hour its cores would give at this machine's rate
    a core, against what one driver core can take in (its CPU per record): where it saturates.
    Computed, not measured, beyond this machine."""
    out = {}
    if "pool" in row:
        out["episodes_per_hour_per_core"] = row["pool"]["episodes_per_hour"] / min(workers, threads)
    elif "bank" in row:
        out["episodes_per_hour_per_core"] = row["bank"]["episodes_per_hour"] / threads
    if "driver" in row:
        out["driver_records_per_s"] = 1.0 / row["driver"]["wall_s_per_record"]
    for name in ("pool", "ray"):
        if name in row:
            out[f"{name}_driver_cpu_ms_per_record"] = 1e3 * row[name]["driver_cpu_s_per_record"]
    per_core = out.get("episodes_per_hour_per_core")
    if per_core is None:
        return out
    machines = []
    for name, cores, nodes in SCALES:
        coordinator = "ray" if nodes > 1 else "pool"
        cpu_ms = out.get(f"{coordinator}_driver_cpu_ms_per_record")
        m = {"machine": name, "cores": cores * nodes, "episodes_per_hour": per_core * cores * nodes,
             "coordinator": coordinator}  # fmt: skip
        if cpu_ms:
            limit = 3.6e6 / cpu_ms  # records an hour one driver core takes in
            m["coordinator_limit_per_hour"] = limit
            m["saturates_at_cores"] = limit / per_core
        machines.append(m)
    out["machines"] = machines
    return out


def scale_lines(scale: dict) -> list[str]:
    lines = ["    scale (computed from the parts above: this machine's rate a core, one driver core):"]
    if "episodes_per_hour_per_core" in scale:
        lines.append(f"      {scale['episodes_per_hour_per_core']:.0f} episodes/hour a core from a bank")
    if "driver_records_per_s" in scale:
        lines.append(f"      driver alone: {scale['driver_records_per_s']:.0f} records/s")
    for name in ("pool", "ray"):
        if f"{name}_driver_cpu_ms_per_record" in scale:
            cpu_ms = scale[f"{name}_driver_cpu_ms_per_record"]
            lines.append(f"      {name}: the driver spends {cpu_ms:.1f} ms CPU a record")
    for m in scale.get("machines", []):
        line = f"      {m['machine']}: {m['episodes_per_hour']:,.0f} episodes/hour"
        if "saturates_at_cores" in m:
            sat = m["saturates_at_cores"]
            verdict = "saturated" if sat < m["cores"] else "below its limit"
            line += (f"; the {m['coordinator']} driver takes in {m['coordinator_limit_per_hour']:,.0f}/hour, "
                     f"i.e. {sat:,.0f} cores' worth ({verdict})")  # fmt: skip
        lines.append(line)
    return lines


if __name__ == "__main__":
    sys.exit(main())
