"""Run episodes of a task and keep their records: the runner's front end.

    recs = run_episodes(EpisodeConfig(garment="towel"), range(64), out_dir="results/towel")
    recs = run_episodes(GraspConfig(garment="jeans"), range(10), out_dir="results/grasping")
    recs = run_episodes(cfg, seeds, starts="banks/towel", workers=2, out_dir=...)  # from a bank
    recs = run_episodes(cfg, seeds, ray="127.0.0.1:6379", out_dir=...)           # on a cluster

:func:`run_episodes` turns a config into its :class:`~envs.tasks.Task`, its seeds (times the swept
values) into jobs, skips the jobs whose records the output folder already has (a run resumes),
runs the rest on an executor (:mod:`envs.local_executors`: this process, local worker processes, or Ray
actors) and writes every record to the :class:`~envs.results.ResultStore` the moment it arrives.
It returns the records of all its jobs (:class:`~envs.results.Records`, in job order; read from
the folder when asked for, so a run of any size keeps none in memory).
"""

from __future__ import annotations

import copy
import os
from pathlib import Path

from envs.config import EpisodeConfig, GraspConfig
from envs.grasp_trials import GraspTask
from envs.local_executors import InProcess, LocalPool, check_positive_int
from envs.results import Records, ResultStore
from envs.starts import BankMismatch, StartBank, StartCache
from envs.tasks import FlattenTask, Task

__all__ = ["run_episodes", "summarize", "open_bank"]


def task_for(config) -> Task:
    """The task of a config: :class:`FlattenTask` or :class:`GraspTask` (a Task passes through)."""
    if isinstance(config, Task):
        return config
    if isinstance(config, EpisodeConfig):
        return FlattenTask(config)
    if isinstance(config, GraspConfig):
        return GraspTask(config)
    raise TypeError(f"no task runs a {type(config).__name__}: give an EpisodeConfig or a GraspConfig")


def summarize(records) -> dict:
    """The summary of flattening records (:meth:`FlattenTask.summarize`) or of grasp trials
    (:meth:`GraspTask.summarize`), by the records' ``task``."""
    records = list(records)
    kinds = {r.get("task", "flatten") for r in records}
    if len(kinds) > 1:
        raise ValueError(f"records of several tasks ({sorted(kinds)}): summarize each task's apart")
    task = GraspTask if kinds == {"grasp"} else FlattenTask
    return task.summarize(records)


def open_bank(starts, config) -> StartBank:
    """The :class:`~envs.starts.StartBank` at ``starts`` (a path or a bank), checked against
    ``config``: :class:`~envs.starts.BankMismatch` names the first difference (garment,
    resolution, table contact, start, other physics, MuJoCo, state layout)."""
    from envs.batch import make_simulator
    from envs.scene import build_scene

    bank = starts if isinstance(starts, StartBank) else StartBank(starts)
    if callable(config.start):
        raise BankMismatch(f"a bank of starts cannot serve a callable start ({config.start_name})")
    sim = make_simulator(build_scene(config.scene_config()), 1, nthread=1)
    bank.check(config, sim)
    return bank


def run_episodes(
    config,
    seeds,
    *,
    batch: int = 16,
    threads: int | None = None,
    out_dir: str | os.PathLike | None = None,
    progress: bool = True,
    planner=None,
    values=None,
    cache: StartCache | None = None,
    starts=None,
    workers: int = 1,
    ray: str | None = None,
    executor=None,
    render: int = 0,
    render_dir: str | os.PathLike | None = None,
) -> Records:
    """Run one episode per seed (per seed and swept value), ``batch`` worlds at a time.

    Args:
      config: an :class:`~envs.config.EpisodeConfig` (flattening), a
        :class:`~envs.config.GraspConfig` (grasp trials) or a :class:`~envs.tasks.Task`.
      seeds: episode seeds.
      batch: worlds simulated together (in each worker or actor).
      threads: MuJoCo threads in all (default: all CPUs), split between local workers.
      out_dir: write the records there (``episodes.jsonl`` and the task's CSV) as episodes end,
        and skip the jobs already there.
      progress: show a tqdm progress bar.
      planner: a :class:`~jaxcloth.policy.Planner` to reuse in this process (others build one
        from its params).
      values: with ``config.sweep``, the parameter values: every seed runs once per value (its
        start made once) and the record carries ``sweep_param`` and ``sweep_value``.
      cache: a :class:`~envs.starts.StartCache` kept across calls in this process (a sweep of
        several parameters over the same seeds).
      starts: a bank of starts (:class:`~envs.starts.StartBank` or its folder): the seeds it
        holds start from it, bit-exactly, instead of being simulated (the records are the same);
        one it lacks is simulated and its record says so (``start_from``). A bank of another
        scene or MuJoCo is refused before any work (:class:`~envs.starts.BankMismatch`).
      workers: local worker processes for this call (:class:`~envs.local_executors.LocalPool`).
      ray: the address of a Ray cluster (``"host:port"``, or ``"local"`` to start one here) to
        run on (:class:`~envs.ray_executor.RayExecutor`, one actor per CPU).
      executor: an executor kept across calls (an :class:`~envs.local_executors.InProcess`,
        :class:`~envs.local_executors.LocalPool` or :class:`~envs.ray_executor.RayExecutor`), given
        alone (no ``workers``, ``ray``, ``threads``, ``cache``).
      render: render the first ``render`` seeds' episodes (those this call runs) to
        ``out_dir/renders/<seed>/``: a contact sheet and a video each (:mod:`envs.render`;
        the records are the same). Needs ``out_dir``.
      render_dir: the renders' folder instead of ``out_dir/renders`` (several conditions
        written to one ``out_dir``).

    Returns:
      :class:`~envs.results.Records`: every job's record, in job order (``.ran``: how many ran
      in this call).
    """
    from tqdm.auto import tqdm

    from jaxcloth.policy import PlannerParams

    task = task_for(config)
    config = task.config
    check_positive_int("workers", workers)
    check_positive_int("batch", batch)
    given = [
        n
        for n, v in (("workers", workers != 1), ("ray", ray is not None), ("executor", executor is not None))
        if v
    ]
    if len(given) > 1:
        raise ValueError(f"give one of workers, ray and executor, got {' and '.join(given)}")
    if executor is not None and (threads is not None or cache is not None):
        raise ValueError("an executor has its own threads and start cache: give executor alone")
    if cache is not None and (workers > 1 or ray is not None):
        raise ValueError("a StartCache lives in one process: give cache or workers > 1 / ray, not both")
    if cache is not None and not isinstance(cache, StartCache):
        raise TypeError(f"cache must be a StartCache, got {type(cache).__name__}")
    if (values is None) != (config.sweep is None):
        raise ValueError("give config.sweep (a PerceptionParams leaf) and values together")
    if isinstance(render, bool) or not isinstance(render, int) or render < 0:
        raise ValueError(f"render must be an int >= 0, got {render!r}")
    if render and out_dir is None:
        raise ValueError("render needs out_dir (the renders go to out_dir/renders)")
    bank = open_bank(starts, config) if starts is not None else None
    seeds = [int(s) for s in seeds]
    if render:
        from envs.render import EpisodeRenders

        task = copy.copy(task)
        where = Path(render_dir) if render_dir is not None else Path(out_dir) / "renders"
        task.watch = EpisodeRenders(where, list(dict.fromkeys(seeds))[:render])
    if values is None:
        jobs = [(s, None) for s in seeds]
    else:
        jobs = [(s, _value(v, len(config.sweep_names))) for v in values for s in seeds]
    store = ResultStore(out_dir) if out_dir is not None else None
    try:
        done = store.done(task.key()) if store is not None else set()
        todo = [(i, s, v) for i, (s, v) in enumerate(jobs) if (s, v) not in done]
        made = {} if store is None else None
        bar = tqdm(total=len(todo), desc=_label(config), disable=not progress or not todo)

        def emit(index, rec):
            if store is not None:
                store.write(rec, task.schema, task.csv_name)
            else:
                made[jobs[index]] = rec
            bar.update(1)

        try:
            if todo:
                params = (
                    planner.params
                    if planner is not None
                    else PlannerParams(error=getattr(config, "planner_error", "offset"))
                )
                run = dict(batch=batch, planner_params=params, emit=emit, starts=bank)
                if executor is not None:
                    executor.run(task, todo, **run)
                elif ray is not None:
                    from envs.ray_executor import RayExecutor

                    with RayExecutor(ray, threads=threads) as own:
                        own.run(task, todo, **run)
                elif workers > 1 and len({s for _, s, _ in todo}) > 1:
                    with LocalPool(min(workers, len({s for _, s, _ in todo})), threads=threads) as own:
                        own.run(task, todo, **run)
                else:
                    with InProcess(threads=threads, planner=planner, starts=cache) as own:
                        own.run(task, todo, **run)
        finally:
            bar.close()
    finally:
        if store is not None:
            store.close()
    return Records(
        jobs, key=task.key(), path=Path(out_dir) if out_dir is not None else None, made=made, ran=len(todo)
    )


def _value(v, n: int):
    """A swept value as jobs and records key it: a float (one parameter) or a tuple of ``n``."""
    if n == 1:
        v = v[0] if isinstance(v, (tuple, list)) and len(v) == 1 else v
        return round(float(v), 9)
    v = tuple(round(float(x), 9) for x in v)
    if len(v) != n:
        raise ValueError(f"a value of a {n}-parameter sweep must have {n} numbers, got {v}")
    return v


def _label(config) -> str:
    if isinstance(config, EpisodeConfig):
        return f"{config.garment}/{config.arms}/{config.sensor}"
    return f"grasp {config.garment}/{config.sensor}"
