"""The runner on a Ray cluster, from a laptop up to many nodes (optional extra: ``jaxcloth[ray]``).

:class:`RayExecutor` has the interface of :mod:`envs.local_executors`. It starts one worker actor per
``cpus_per_actor`` CPUs of the cluster and a coordinator actor (no CPU):

* each **worker actor** holds a simulator, a sensor, compiled perception and a planner (kept
  across runs, like a local pool's workers) and runs :func:`envs.loop.run_stream`, pulling whole
  seeds from the coordinator as its world slots free, and sending each record to it as its
  episode ends;
* the **coordinator** keeps the jobs not yet handed out, the jobs each actor holds and the records
  not yet collected; the driver (the calling process) collects the records every quarter second
  and hands them to ``emit`` (which writes them), so neither keeps records;
* **a worker actor that dies** (its process killed, its node lost) has the jobs it held and had not
  recorded put back; another actor runs them (a replacement actor is started, up to
  ``replacements`` in a run). A record that arrives for a job already recorded is dropped, so
  every job is recorded exactly once, and the records are those of an undisturbed run (a record
  depends only on its seed and config);
* **starts** from a bank travel through Ray's object store (one object per shard, shared by the
  actors of a node), so nodes need no shared filesystem;
* **fingerprints**: every worker actor compares the numerical fingerprint of its process
  (:func:`jaxcloth.reproducibility.continuation`: package versions and the code paths in force)
  with the driver's before it takes a job, and refuses to run on a mismatch: a run on mixed
  machines either gives the records any node would give, or stops with a
  :class:`~jaxcloth.reproducibility.FingerprintMismatch` naming the node and the items; the
  actors get the driver's pins (:data:`RAY_PINS`) in their environment, since Ray's worker
  imports NumPy before jaxcloth can pin it;
* **threads**: Ray does not pin an actor's threads, so each actor runs MuJoCo on
  ``cpus_per_actor`` threads (``OMP_NUM_THREADS`` and ``MKL_NUM_THREADS`` likewise); the IK's
  torch runs on one thread everywhere (its batches are small, and a thread count changes float
  reductions: the records would depend on the executor).

``address``: ``"local"`` starts a Ray instance in this process (all its CPUs, on 127.0.0.1), ``"host:port"``
connects to a running cluster's head (``ray start --head``); if this process is already connected
that connection is used. The actors import :mod:`envs` and :mod:`jaxcloth` on their nodes: every
node needs this package installed in the Python its Ray runs.
"""

from __future__ import annotations

import os
import time
import traceback

from envs.local_executors import PlannerCache, PoolExecutor, SetupCache, check_positive_int, hand_out
from envs.loop import Jobs, run_stream
from envs.starts import StartCache
from jaxcloth.reproducibility import FingerprintMismatch, continuation, differences

__all__ = ["RayExecutor", "require_ray"]

#: the environment of jaxcloth's pins given to every actor (``OPENCV_CPU_DISABLE`` names the
#: driver's own AVX-512 targets, so each node sets its own)
RAY_PINS = (
    "JAXCLOTH_NATIVE_ISA",
    "XLA_FLAGS",
    "NPY_DISABLE_CPU_FEATURES",
    "ATEN_CPU_CAPABILITY",
    "MKL_CBWR",
    "OPENCV_IPP",
    "LP_NATIVE_VECTOR_WIDTH",
)


def require_ray():
    """Import Ray or raise an ``ImportError`` that says how to install it."""
    try:
        import ray
    except ImportError as e:
        raise ImportError(
            "running on Ray needs the ray extra: pip install 'jaxcloth[ray]' (or pip install 'ray>=2.60')"
        ) from e
    return ray


class _Board:
    """The coordinator actor's state (see the module docstring). Jobs are ``(index, seed, value,
    start)``; ``start`` None or ``(shard ref, row)``."""

    def __init__(self):
        self.call = 0
        self.groups: dict = {}
        self.home: dict = {}
        self.held: dict = {}  # rank -> {index: job}
        self.done: set = set()
        self.out: list = []
        self.total = 0
        self.workers = 1

    def start(self, call, jobs, workers):
        self.call, self.workers, self.total = call, workers, len(jobs)
        self.groups, self.held, self.done, self.out = {}, {}, set(), []
        for job in jobs:
            self.groups.setdefault(job[1], []).append(job)

    def take(self, call, rank, n):
        if call != self.call:
            return []
        jobs = hand_out(self.groups, self.home, rank, n, self.workers)
        held = self.held.setdefault(rank, {})
        for job in jobs:
            held[job[0]] = job
        return jobs

    def record(self, call, rank, index, rec):
        held = self.held.get(rank, {})
        if call != self.call or index not in held or index in self.done:
            return  # a dead actor's late record, or a second record of a job
        del held[index]
        self.done.add(index)
        self.out.append((index, rec))

    def collect(self):
        out, self.out = self.out, []
        return out, self.total - len(self.done)

    def requeue(self, rank):
        """Put the jobs actor ``rank`` held and had not recorded back; returns how many."""
        jobs = list(self.held.pop(rank, {}).values())
        for job in jobs:
            self.groups.setdefault(job[1], []).append(job)
            self.home.pop(job[1], None)
        return len(jobs)

    def queued(self):
        return sum(len(g) for g in self.groups.values())

    def holding(self):
        return {rank: len(held) for rank, held in self.held.items()}


class _Worker:
    """A worker actor's state (see the module docstring)."""

    def __init__(self, threads: int, keep_starts: bool):
        os.environ.setdefault("MUJOCO_GL", "egl")
        self.threads = threads
        self.planners, self.setups = PlannerCache(), SetupCache()
        self.cache = StartCache() if keep_starts else None
        self.shards: dict = {}

    def pid(self):
        return os.getpid()

    def node(self):
        import ray

        return ray.get_runtime_context().get_node_id()

    def _start(self, ray, spec):
        if spec is None:
            return None
        ref, row = spec
        key = ref.hex()
        if key not in self.shards:
            self.shards = {key: ray.get(ref)}  # one shard at a time: a job's seeds are in order
        arrays = self.shards[key]
        return arrays["states"][row], int(arrays["steps"][row])

    def run(self, call, board, rank, task, total, batch, planner_params, want=None):
        import ray

        if want is not None:
            diff = differences(want, continuation())
            if diff:
                import socket

                where = f"{socket.gethostname()} ({ray.get_runtime_context().get_node_id()[:8]})"
                raise FingerprintMismatch(
                    f"Ray node {where}, actor {rank}, would not give the driver's records: "
                    f"{'; '.join(diff[:4])} (driver -> node); run on machines of one fingerprint "
                    "(jaxcloth check shows a machine's)"
                )
        planner = self.planners.get(planner_params)
        world = self.setups.get(task.config, min(batch, total), batch, self.threads)

        def request(n):
            jobs = ray.get(board.take.remote(call, rank, n))
            return [(i, s, v, self._start(ray, st)) for i, s, v, st in jobs]

        def emit(index, rec):
            board.record.remote(call, rank, index, rec)

        try:
            run_stream(task, Jobs(request=request), world, planner, emit, self.cache)
        except Exception as e:  # noqa: BLE001 - sent to the driver whole
            raise RuntimeError(f"episode actor {rank} failed:\n{traceback.format_exc()}") from e
        return rank


class RayExecutor(PoolExecutor):
    """Runs the loop on Ray actors (module docstring).

    Args:
      address: ``"local"`` or ``"host:port"``.
      actors: worker actors (default: the cluster's CPUs // ``cpus_per_actor``).
      cpus_per_actor: CPUs Ray reserves for each, and its MuJoCo threads.
      threads: accepted for the executors' common interface: with it, ``cpus_per_actor`` is
        ``threads // actors`` (at least 1) when ``actors`` is given.
      keep_starts: each actor keeps the starts it made for later runs.
      replacements: worker actors started in a run to replace dead ones.
    """

    def __init__(
        self,
        address: str = "local",
        *,
        actors: int | None = None,
        cpus_per_actor: int = 1,
        threads: int | None = None,
        keep_starts: bool = False,
        replacements: int | None = None,
    ):
        ray = require_ray()
        check_positive_int("cpus_per_actor", cpus_per_actor)
        if actors is not None:
            check_positive_int("actors", actors)
            if threads is not None:
                cpus_per_actor = max(1, threads // actors)
        self._ray = ray
        self._own = False
        if not ray.is_initialized():
            import logging

            kw = dict(logging_level=logging.WARNING, log_to_driver=False)
            if address == "local":
                ray.init(address="local", include_dashboard=False, _node_ip_address="127.0.0.1", **kw)
            else:
                ray.init(address=address, **kw)
            self._own = True
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.cpus_per_actor = cpus_per_actor
        self.n_actors = actors or max(1, cpus // cpus_per_actor)
        self.keep_starts = keep_starts
        self.replacements = self.n_actors if replacements is None else replacements
        env = {
            "env_vars": {
                "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
                "OMP_NUM_THREADS": str(cpus_per_actor),
                "MKL_NUM_THREADS": str(cpus_per_actor),
                "PYTHONUNBUFFERED": "1",
                # the driver's pins: NumPy's is read when NumPy loads, which in a Ray worker is
                # before jaxcloth (see above); the others so that every node runs the same paths
                **{k: os.environ[k] for k in RAY_PINS if k in os.environ},
            }
        }
        self._worker_cls = ray.remote(_Worker).options(num_cpus=cpus_per_actor, runtime_env=env)
        self._board = ray.remote(_Board).options(num_cpus=0).remote()
        self.actors = {r: self._new_actor() for r in range(self.n_actors)}
        self._pids: dict[int, int] = {}
        self._next_rank = self.n_actors
        self.restarted = 0  # replacement actors started over this executor's life
        self.requeued = 0  # jobs of dead actors handed out again

    def _new_actor(self):
        return self._worker_cls.remote(self.cpus_per_actor, self.keep_starts)

    def held(self) -> dict[int, int]:
        """Unfinished jobs each worker actor holds in the current run (rank → count)."""
        return dict(self._ray.get(self._board.holding.remote()))

    def pids(self) -> dict[int, int]:
        """Process id of each live worker actor (rank → pid). Known at once for the actors that
        were there when the current run began (an actor answers one call at a time, so asking a
        replacement that is running episodes waits for them)."""
        self._learn_pids()
        return {r: self._pids[r] for r in self.actors}

    def _learn_pids(self):
        new = [r for r in self.actors if r not in self._pids]
        if new:
            self._pids.update(zip(new, self._ray.get([self.actors[r].pid.remote() for r in new])))

    def close(self) -> None:
        """End the actors (and the Ray instance, if this executor started or connected it)."""
        if self._closed:
            return
        self._closed = True
        ray = self._ray
        for a in list(self.actors.values()) + [self._board]:
            try:
                ray.kill(a)
            except Exception:  # noqa: BLE001 - already gone
                pass
        if self._own:
            ray.shutdown()

    def _put_starts(self, jobs, starts):
        """Jobs with their bank starts as ``(shard object, row)``: each shard put once."""
        if starts is None:
            return [(i, s, v, None) for i, s, v in jobs]
        refs, out = {}, []
        for i, s, v in jobs:
            loc = starts.locate(s)
            if loc is None:
                out.append((i, s, v, None))
                continue
            name, row = loc
            if name not in refs:
                refs[name] = self._ray.put(starts.shard(name))
            out.append((i, s, v, (refs[name], row)))
        return out

    def run(self, task, jobs, *, batch: int, planner_params, emit, starts=None) -> None:
        ray = self._ray
        jobs = self._begin_call(jobs)
        if not jobs:
            return
        call = self._calls
        board = self._board
        ray.get(board.start.remote(call, self._put_starts(jobs, starts), len(self.actors)))
        total = len(jobs)
        spare = self.replacements
        want = continuation()

        def launch(rank):
            return self.actors[rank].run.remote(call, board, rank, task, total, batch, planner_params, want)

        self._learn_pids()
        running = {launch(r): r for r in self.actors}
        try:
            while True:
                out, left = ray.get(board.collect.remote())
                for index, rec in out:
                    emit(index, rec)
                if left == 0:
                    break
                if running:
                    ready, _ = ray.wait(list(running), num_returns=1, timeout=0.25)
                else:  # every actor has ended its run: the last records are on their way
                    ready = []
                    time.sleep(0.05)
                for ref in ready:
                    rank = running.pop(ref)
                    try:
                        ray.get(ref)
                    except ray.exceptions.RayActorError:
                        # the actor died: its jobs go back, and a replacement joins
                        self.requeued += ray.get(board.requeue.remote(rank))
                        del self.actors[rank]
                        if spare > 0:
                            spare -= 1
                            self.restarted += 1
                            self.actors[self._next_rank] = self._new_actor()
                            self._next_rank += 1
                    except ray.exceptions.RayTaskError as e:
                        if isinstance(e.cause, FingerprintMismatch):
                            raise FingerprintMismatch(str(e.cause)) from None
                        raise RuntimeError(str(e.cause if e.cause is not None else e)) from None
                if not self.actors:
                    raise RuntimeError(
                        "every episode actor died; the finished episodes are written, run again to resume"
                    )
                idle = [r for r in self.actors if r not in running.values()]
                if idle and ray.get(board.queued.remote()):
                    running.update({launch(r): r for r in idle})  # a dead actor's jobs, new actors
        except BaseException:
            self.close()
            raise
