"""Where the runner's loop runs: in this process, or in local worker processes.

An executor runs a task's jobs and hands each record to ``emit(index, record)`` in the calling
process as its episode ends; :func:`envs.episode.run_episodes` writes them. Every executor
gives the same records for the same jobs (a record depends only on its seed and config; see
:mod:`envs.loop` for the IK caveat). All have the same interface:

    executor.run(task, jobs, batch=..., planner_params=..., emit=..., starts=None)
    executor.close()        # or use it as a context manager

``jobs`` are ``(index, seed, value)`` triples; ``starts`` a :class:`~envs.starts.StartBank` whose
starts are restored instead of simulated (a seed it lacks is simulated, and its record says so).

* :class:`InProcess`: the loop in this process. It keeps its planners, setups (simulator, sensor,
  compiled perception) and, with ``keep_starts``, the starts it made, for later calls.
* :class:`LocalPool`: worker processes on this machine, each with its own batch, MuJoCo threads
  (``threads // workers``) and compiled perception. One process keeps a 2-core machine busy only
  part of the time (the IK on one torch thread, the rendering and the Python between the
  batched calls leave a core idle); two interleave. Jobs are handed out as the workers' slots
  free, a seed's jobs together, each worker first getting the seeds it ran before (whose starts
  it may keep), at most an even share of what is left per request. A worker's error or death
  stops the call with a ``RuntimeError`` and closes the pool; the finished episodes are written,
  so a rerun resumes. Each worker pays its start (imports, scene, perception compile), so the
  pool pays off on runs of more than a few dozen episodes, or kept for several calls.
* :class:`envs.ray_executor.RayExecutor`: actors on a Ray cluster (optional extra ``ray``).
"""

from __future__ import annotations

import collections
import multiprocessing
import os
import queue
import time
import traceback

from envs.loop import Jobs, run_stream, setup
from envs.starts import StartCache

__all__ = ["InProcess", "LocalPool", "PoolExecutor", "SetupCache", "PlannerCache", "check_positive_int",
           "hand_out"]  # fmt: skip

_KEPT_SETUPS = 4  # setups (scene and batch shapes) an executor or worker keeps


def check_positive_int(name: str, value, alternatives: str = "") -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int{alternatives}, got {value!r}")


class SetupCache:
    """The setups of one process, by ``config.setup_key()`` and thread count (least recently used
    first). A kept setup serves a call that needs no more worlds than it has and asks for no
    fewer (a short call runs in the worlds of a longer one: no new compile); at most
    ``_KEPT_SETUPS`` are kept (the sensors of dropped ones closed)."""

    def __init__(self):
        self._by = collections.OrderedDict()

    def get(self, config, need: int, batch: int, threads: int | None):
        key = (config.setup_key(), threads)
        if key not in self._by or not need <= self._by[key].sim.nworld <= batch:
            if key in self._by:
                self._by.pop(key).close()
            self._by[key] = setup(config, need, threads)
            while len(self._by) > _KEPT_SETUPS:
                self._by.popitem(last=False)[1].close()
        self._by.move_to_end(key)
        return self._by[key]

    def close(self):
        while self._by:
            self._by.popitem()[1].close()


class PlannerCache:
    """One :class:`~jaxcloth.policy.Planner` per planner parameters (a planner holds its robot
    models and IK solver: built once per process)."""

    def __init__(self):
        self._by = {}

    def get(self, planner_params):
        from jaxcloth.policy import Planner

        if planner_params not in self._by:
            self._by[planner_params] = Planner(params=planner_params)
        return self._by[planner_params]


def _with_start(job, bank):
    """``(index, seed, value, start)``: the job with its start from ``bank`` (None if missing)."""
    index, seed, value = job[:3]
    return (index, seed, value, bank.start(seed) if bank is not None else None)


class PoolExecutor:
    """What the executors with workers share (:class:`LocalPool`, :class:`~envs.ray_executor.
    RayExecutor`): a closed one refuses calls, and each call that has jobs is numbered."""

    _calls = 0
    _closed = False

    def _begin_call(self, jobs) -> list:
        """The call's jobs as a list (empty: nothing to do); a non-empty call is counted."""
        if self._closed:
            raise RuntimeError(f"this {type(self).__name__} is closed")
        jobs = list(jobs)
        if jobs:
            self._calls += 1
        return jobs

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class InProcess:
    """The loop in this process (module docstring).

    Args:
      threads: MuJoCo threads (default: all CPUs).
      planner: a :class:`~jaxcloth.policy.Planner` to use (else one per planner parameters).
      starts: a :class:`~envs.starts.StartCache` shared with other calls or executors.
      keep_starts: keep the starts this executor makes (a cache of its own) for later calls.
    """

    def __init__(
        self,
        *,
        threads: int | None = None,
        planner=None,
        starts: StartCache | None = None,
        keep_starts: bool = False,
    ):
        if threads is not None:
            check_positive_int("threads", threads, " or None")
        self.threads = threads
        self._planner = planner
        self._planners = PlannerCache()
        self._setups = SetupCache()
        self.cache = starts if starts is not None else (StartCache() if keep_starts else None)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        self._setups.close()

    def run(self, task, jobs, *, batch: int, planner_params, emit, starts=None) -> None:
        jobs = list(jobs)
        if not jobs:
            return
        planner = self._planner or self._planners.get(planner_params)
        world = self._setups.get(task.config, min(batch, len(jobs)), batch, self.threads)
        stream = Jobs(_with_start(j, starts) for j in jobs)
        run_stream(task, stream, world, planner, emit, self.cache)


def hand_out(groups: dict, home: dict, rank: int, n: int, workers: int) -> list:
    """The jobs for worker ``rank``, which has ``n`` free slots: whole seeds taken from
    ``groups`` (seed → its jobs, in order; taken ones are removed), first the seeds ``home``
    (seed → worker that last ran it; updated) gives to ``rank``, then seeds of no worker, then
    other workers' seeds, until ``min(n, ⌈jobs left / workers⌉)`` jobs are reached (a seed is
    never split, so it may be more). ``[]`` when none are left."""
    left = sum(len(g) for g in groups.values())
    share = min(n, -(-left // workers))
    order = sorted(groups, key=lambda s: (home.get(s, -1) != rank, s in home))  # stable
    jobs = []
    for seed in order:
        if len(jobs) >= share:
            break
        jobs += groups.pop(seed)
        home[seed] = rank
    return jobs


def _pool_worker(rank, tasks, out, threads, keep_starts):
    """Worker ``rank`` of a :class:`LocalPool`.

    A message ``("task", call, task, total, batch, planner_params)`` runs jobs that the worker
    asks the parent for as its world slots free: it puts ``("want", rank, call, n, None)`` on
    ``out`` and gets ``("jobs", call, jobs)`` back (whole seeds, each job with its start; ``[]``:
    none left). It puts ``("record", rank, call, index, record)`` as episodes end, then
    ``("done", rank, call, None, kept)`` (``kept``: the starts it keeps) or ``("error", rank,
    call, None, traceback)``. ``None`` (or the parent's death) ends the worker."""
    planners, setups = PlannerCache(), SetupCache()
    cache = StartCache() if keep_starts else None
    parent = os.getppid()

    def get():
        while True:
            try:
                return tasks.get(timeout=2.0)
            except queue.Empty:
                if os.getppid() != parent:  # the parent died without closing the pool
                    return None

    try:
        while (msg := get()) is not None:
            _, call, task, total, batch, planner_params = msg
            try:
                planner = planners.get(planner_params)
                world = setups.get(task.config, min(batch, total), batch, threads)

                def request(n, call=call):
                    out.put(("want", rank, call, n, None))
                    reply = get()
                    if reply is None or reply[0] != "jobs" or reply[1] != call:
                        raise RuntimeError(f"episode worker {rank}: no jobs came from the parent")
                    return reply[2]

                def emit(index, rec, call=call):
                    out.put(("record", rank, call, index, rec))

                run_stream(task, Jobs(request=request), world, planner, emit, cache)
                out.put(("done", rank, call, None, len(cache) if cache is not None else 0))
            except BaseException:
                out.put(("error", rank, call, None, traceback.format_exc()))
    finally:
        setups.close()


class LocalPool(PoolExecutor):
    """Worker processes on this machine that stay up for several runs (module docstring).

    Args:
      workers: processes (>= 1).
      threads: MuJoCo threads in all (default: all CPUs), ``threads // workers`` (at least 1)
        per worker.
      keep_starts: each worker keeps the start of every seed it ran (a start cache per worker;
        a worker is handed the seeds it ran before first), so a seed's start is simulated once
        for all the calls, unless another worker that ran out of its own seeds takes it.
    """

    def __init__(self, workers: int = 2, *, threads: int | None = None, keep_starts: bool = False):
        check_positive_int("workers", workers)
        if threads is not None:
            check_positive_int("threads", threads, " or None")
        self.workers = workers
        self.threads = max(1, (threads or os.cpu_count() or 1) // workers)
        self.keep_starts = bool(keep_starts)
        # spawned: JAX's and MuJoCo's thread pools do not survive a fork
        ctx = multiprocessing.get_context("spawn")
        self._out = ctx.Queue()
        self._tasks = [ctx.Queue() for _ in range(workers)]
        self._procs = [
            ctx.Process(
                target=_pool_worker,
                args=(r, self._tasks[r], self._out, self.threads, self.keep_starts),
                daemon=True,
            )
            for r in range(workers)
        ]
        for proc in self._procs:
            proc.start()
        self.starts_kept = [0] * workers  # starts each worker keeps (after its last call)
        self._home: dict[int, int] = {}  # the worker that last ran each seed

    def close(self, timeout: float = 10.0) -> None:
        """End the workers (those that do not end within ``timeout`` s are terminated)."""
        if self._closed:
            return
        self._closed = True
        for proc, tasks in zip(self._procs, self._tasks):
            if proc.is_alive():
                tasks.put(None)
        deadline = time.monotonic() + timeout
        for proc in self._procs:
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.terminate()
                proc.join()

    def run(self, task, jobs, *, batch: int, planner_params, emit, starts=None) -> None:
        jobs = self._begin_call(jobs)
        if not jobs:
            return
        call = self._calls
        groups: dict[int, list] = {}
        for job in jobs:
            groups.setdefault(job[1], []).append(job)
        for tasks in self._tasks:
            tasks.put(("task", call, task, len(jobs), batch, planner_params))
        busy = set(range(self.workers))
        try:
            while busy:
                try:
                    kind, rank, got, index, payload = self._out.get(timeout=1.0)
                except queue.Empty:
                    dead = [p.exitcode for r, p in enumerate(self._procs) if r in busy and not p.is_alive()]
                    if dead:
                        raise RuntimeError(
                            f"an episode worker process died (exit code {dead[0]}); the finished "
                            "episodes are written, run again to resume"
                        ) from None
                    continue
                if got != call:
                    continue
                if kind == "want":
                    given = [
                        _with_start(j, starts)
                        for j in hand_out(groups, self._home, rank, index, self.workers)
                    ]
                    self._tasks[rank].put(("jobs", call, given))
                elif kind == "record":
                    emit(index, payload)
                elif kind == "done":
                    busy.discard(rank)
                    self.starts_kept[rank] = payload
                else:
                    raise RuntimeError(f"an episode worker process failed:\n{payload}")
        except BaseException:
            self.close(timeout=0.0)
            raise
