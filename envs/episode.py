"""Closed-loop flattening episodes, B worlds at once, with resumable results.

One iteration for every world still running:

    sense (render depth) → perceive (jitted, one call for the batch) → plan_flattening →
    planner (IK, collisions, Algorithm 2, single-arm fallback) → execute the action (grasp,
    pull, put down, release, settle) → coverage, normalized improvement

until perception halts (``flat``), the iteration cap is reached (``cap``), or the episode fails
(``failed``, with ``fail_reason``): the simulation went unstable, or no arm can act on any of
the largest wrinkles (the largest from either side, then up to ``alternatives`` next ones; with
nothing planable the state, and so the next iteration, would repeat). RNI, the paper's "required number of
iterations", is the number of flattening actions executed (until the halt).

The B world slots are refilled as episodes end (once at least half are free), so a long
episode does not keep the other slots idle. Records are written as JSON lines (and CSV rows) the
moment an episode ends; a run started again with the same output path skips the seeds that are
already there, so an interrupted run resumes with nothing lost or duplicated. Every random
choice is a function of the episode's seed (its crumpling, its sensor noise), and each world
moves on its own schedule (its pull takes its own time, and settles at its own rest), so the
same seed gives the same record at any thread count (bit-identical physics), and at any batch
size, batch composition and slot up to one caveat: the planner's IK. pytorch-kinematics stops a
batched solve when every problem in it has a converged restart, so which restarts of a pose
have converged when it stops, and so the one nearest home that is kept, depends on the other
poses solved with it (the first 40 of 300 poses solved alone differ by up to 0.03 rad; with
``early_stopping_any_converged=False`` they are bit-identical, at 1.6–1.8× the IK time). A
planability decision near its threshold can then differ. Measured: 1 of 1,000 crumpled-towel
records (seed 143) differs between one process of 16 worlds and two workers of 8 (the same
summary to the printed digits); the tests' small cases agree exactly. Before 2026-12-15 a
batch's pulls all took as long as its longest, so a record depended on its batch mates (36 of
40 seeds of a sweep differed from the same seeds in another run, with the same statistics).

**Worker processes** (``workers``). One process keeps the 2 cores of these machines busy only
1.7 of the time on average: the IK (one torch thread), the rendering and the Python between the
batched calls run on one core while the other waits. ``workers = 2`` runs two processes, each
with its own batch, MuJoCo threads (``threads // workers``) and compiled perception, on
disjoint seeds (handed out as their slots free); their cores interleave. Measured on these
machines (32 crumpled towel episodes, the same seeds, after each process's compile): 124 s in
one process (16 worlds, 2 threads), 108 s in two (8 worlds and one thread each), with the same
CPU time (210 s). Each worker pays its own start (imports, scene, perception compile: 30–50 s,
in parallel), so workers pay off on runs of more than a few dozen episodes. The records are the
same as in one process (up to the IK caveat above); the parent process writes them as they
arrive, so resuming works as before. An :class:`EpisodePool` keeps the workers up across calls
(``run_episodes(pool=...)``): they start and compile once for a sweep of several parameters or
an experiment of several conditions, and with ``keep_starts`` they keep each seed's start for
all of them. 1,000 crumpled towels (25 × 25, dual arm, ideal depth, seeds 0–999) took 2,625 s
in two workers of 8 worlds and one thread each, start and compile included: 1,371 episodes/hour
(``jaxcloth flatten --episodes 1000 --batch 8 --threads 2 --workers 2``, 2026-12-18).
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import json
import math
import multiprocessing
import os
import queue
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import numpy as np

from envs.executor import Schedule, execute
from envs.metrics import CoverageGrid, coverage, iou_with_flat, max_wrinkle_height, normalized_improvement
from envs.registry import default_config, perception_params
from envs.scene import TABLE_CONTACTS, build_scene
from envs.sensors import IDEAL, DepthSensor, XtionConfig
from envs.wrinkles import flat, highly_wrinkled, single_wrinkle

__all__ = [
    "EpisodeConfig",
    "EpisodePool",
    "StartCache",
    "run_episodes",
    "setup",
    "read_records",
    "summarize",
    "RECORD_FIELDS",
]

RECORD_FIELDS = (
    "seed",
    "garment",
    "sensor",
    "arms",
    "start",
    "table_contact",
    "rni",
    "halt_reason",
    "iterations",
    "dual_arm_iterations",
    "dual_arm_success_rate",
    "initial_coverage",
    "final_coverage",
    "coverage",
    "normalized_improvement",
    "final_iou",
    "final_max_wrinkle_height",
    "actions_to_092",
    "steps",
    "wall_time_s",
    "fail_reason",
    "sweep_param",
    "sweep_value",
)


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """What an episode is (SI units).

    Attributes:
      garment: registered garment.
      sensor: ``"ideal"``, ``"xtion"`` or ``"stereo"``.
      arms: ``"dual"`` (Algorithm 2, single-arm fallback) or ``"single"``.
      start: ``"crumpled"`` (lift-and-drop and pinch-and-push), ``"single_wrinkle"``, ``"flat"``,
        or a callable ``start(sim, seeds (n,), ids (n,))`` that sets the initial states (recorded
        under its ``__name__``).
      wrinkle: ``(angle, height, width)`` of a single-wrinkle start (rad, m, m).
      wrinkle_jitter: repeats (seeds) of a single-wrinkle start differ as placements by hand do
        (crest ±2 cm, height and width ×0.85–1.15, angle ±2°); off: every seed is the same.
      max_iterations: iteration cap (30).
      resolution: garment resolution (25: 25 × 25 vertices).
      pull_speed: m/s of the pulling move.
      settle_steps: most settling steps after each action.
      settle_speed: at-rest vertex speed, m/s.
      perception: overrides of the sim's :class:`~jaxcloth.geometry.PerceptionParams`.
      planner_error: Algorithm 2's error ("offset" or "paper").
      crop: perceive a square of this many metres around the table centre (None: the whole image).
      alternatives: where no arm can act on the largest wrinkle (from either side), try up to this
        many next-largest ones in the same iteration; if none is planable the episode ends
        ``failed`` (its state would never change again).
      table_contact: how the cloth touches the table (:class:`envs.scene.SceneConfig`:
        ``"vertex"`` spheres, the default, or MuJoCo's flex ``"element"`` contact); records
        carry it, so a resumed run never mixes the two.
      sweep: name of a :class:`~jaxcloth.geometry.PerceptionParams` array leaf swept by
        :func:`run_episodes`'s ``values`` (worlds with different values share one batch and one
        compiled perception call).
    """

    garment: str = "towel"
    sensor: str = "ideal"
    arms: str = "dual"
    start: str | Callable = "crumpled"
    wrinkle: tuple[float, float, float] = (0.0, 0.03, 0.08)
    wrinkle_jitter: bool = True
    max_iterations: int = 30
    resolution: int = 25
    pull_speed: float = 0.5
    settle_steps: int = 150
    settle_speed: float = 0.05
    perception: tuple = ()
    planner_error: str = "offset"
    crop: float | None = 0.8
    alternatives: int = 2
    table_contact: str = "vertex"
    sweep: str | None = None

    def __post_init__(self):
        from envs.garments import GARMENTS

        if self.garment not in GARMENTS:
            raise ValueError(f"unknown garment {self.garment!r}; registered: {sorted(GARMENTS)}")
        if self.sensor not in ("ideal", "xtion", "stereo"):
            raise ValueError(f"sensor must be 'ideal', 'xtion' or 'stereo', got {self.sensor!r}")
        if self.arms not in ("dual", "single"):
            raise ValueError(f"arms must be 'dual' or 'single', got {self.arms!r}")
        if not callable(self.start) and self.start not in ("crumpled", "single_wrinkle", "flat"):
            raise ValueError(
                f"start must be 'crumpled', 'single_wrinkle', 'flat' or a callable, got {self.start!r}"
            )
        if self.sweep is not None:
            from jaxcloth.geometry import PerceptionParams

            if self.sweep not in PerceptionParams.sweep_names():
                raise ValueError(
                    f"cannot sweep {self.sweep!r}: not an array leaf of PerceptionParams "
                    f"({', '.join(PerceptionParams.sweep_names())})"
                )
        if self.table_contact not in TABLE_CONTACTS:
            raise ValueError(f"table_contact must be one of {TABLE_CONTACTS}, got {self.table_contact!r}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")

    def start_key(self) -> tuple:
        """What a start state depends on: the garment, its resolution and the start (with its
        wrinkle draws); with the seed, the key of :class:`StartCache`."""
        k = (self.garment, self.resolution, self.start, self.table_contact)
        if self.start == "single_wrinkle":
            k += (tuple(round(float(x), 9) for x in self.wrinkle), self.wrinkle_jitter)
        return k

    @property
    def start_name(self) -> str:
        return self.start if isinstance(self.start, str) else getattr(self.start, "__name__", "custom")

    def key(self) -> dict:
        k = {
            "garment": self.garment,
            "sensor": self.sensor,
            "arms": self.arms,
            "start": self.start_name,
            "table_contact": self.table_contact,
        }
        if self.start == "single_wrinkle":
            k["wrinkle"] = [round(float(x), 6) for x in self.wrinkle]
        if self.perception:  # overridden perception parameters: a run with others is another run
            # as JSON gives them back (tuples as lists, NumPy values as Python ones), so that a
            # resumed run recognises its own records
            k["perception"] = json.loads(
                json.dumps({str(n): v for n, v in self.perception}, default=lambda o: o.tolist())
            )
        if self.sweep:
            k["sweep_param"] = self.sweep
        return k


def read_records(path: str | os.PathLike) -> list[dict]:
    """The records of a JSONL results file (empty if it does not exist); a torn last line (an
    interrupted write) is ignored."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


class _Writer:
    def __init__(self, out_dir: Path | None):
        self.out_dir = out_dir
        if out_dir is None:
            return
        out_dir.mkdir(parents=True, exist_ok=True)
        # one writer per folder: a second run started on it while the first still runs would
        # redo the first one's unfinished episodes (the lock goes with the process)
        import fcntl

        self._lock = (out_dir / ".lock").open("w")
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise RuntimeError(
                f"another run is writing to {out_dir}; wait for it or use another --out"
            ) from None
        self.jsonl = out_dir / "episodes.jsonl"
        self.csv = out_dir / "episodes.csv"
        # drop a torn trailing line left by an interrupted run
        if self.jsonl.exists():
            good = [json.dumps(r) for r in read_records(self.jsonl)]
            self.jsonl.write_text("".join(g + "\n" for g in good))

    def close(self):
        if self.out_dir is not None and not self._lock.closed:
            self._lock.close()

    def write(self, rec: dict):
        if self.out_dir is None:
            return
        with self.jsonl.open("a") as f:
            f.write(json.dumps(rec) + "\n")
            f.flush()
            os.fsync(f.fileno())
        new = not self.csv.exists()
        with self.csv.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=RECORD_FIELDS, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: (json.dumps(v) if isinstance(v, list) else v) for k, v in rec.items()})


def _sensor(scene, kind: str):
    if kind == "ideal":
        return DepthSensor(scene, IDEAL)
    if kind == "xtion":
        return DepthSensor(scene, XtionConfig())
    if kind == "stereo":
        from envs.stereo_sensor import StereoHeadSensor

        return StereoHeadSensor(scene)
    raise ValueError(f"sensor must be 'ideal', 'xtion' or 'stereo', got {kind!r}")


def _schedule(poses, used, lift_time: float, speed: float) -> Schedule:
    """The simulated part of the seven poses: grasp at 'grasping', pull, put down, release.

    Args: ``poses`` (n, 2, 7, 4, 4) of both arms, ``used`` (n, 2) which arms act.
    """
    wp = poses[..., 2:6, :3, 3]  # grasping, pulling, put_on_table, free_garment: (n, 2, 4, 3)
    wp = np.where(used[:, :, None, None], wp, np.nan)
    pull_len = np.nan_to_num(np.linalg.norm(wp[:, :, 1] - wp[:, :, 0], axis=-1)).max(axis=1)  # (n,)
    # per world: a world's pull does not wait for (or slow down to) another world's
    durations = np.zeros((len(wp), 4))
    durations[:, 1] = np.maximum(0.1, pull_len / speed)
    durations[:, 2] = lift_time
    grasp_at = np.where(used, 0, -1)
    release_at = np.where(used, 2, -1)
    return Schedule(wp, durations, grasp_at, release_at)


def run_episodes(
    config: EpisodeConfig,
    seeds,
    *,
    batch: int = 16,
    threads: int | None = None,
    out_dir: str | os.PathLike | None = None,
    progress: bool = True,
    planner=None,
    values=None,
    starts: StartCache | None = None,
    workers: int = 1,
    pool: EpisodePool | None = None,
) -> list[dict]:
    """Run one episode per seed (per seed and swept value), ``batch`` worlds at a time; returns
    the new records.

    Args:
      config: the :class:`EpisodeConfig`.
      seeds: episode seeds.
      batch: worlds simulated together (in each worker process).
      threads: MuJoCo threads in all (default: all CPUs), ``threads // workers`` (at least 1)
        per worker.
      out_dir: write ``episodes.jsonl`` / ``episodes.csv`` there, and skip seeds already there.
      progress: show a tqdm progress bar.
      planner: a :class:`~jaxcloth.policy.Planner` to reuse (built if None).
      values: with ``config.sweep``, the parameter values: every seed runs once per value and the
        record carries ``sweep_param`` and ``sweep_value``.
      starts: a :class:`StartCache` kept across calls (a sweep of several parameters over the
        same seeds): starts found there are restored instead of simulated, and every start made
        is added. Without one, a seed that runs more than once in this call (once per value)
        still has its start simulated once.
      workers: processes that run the episodes (see the module docstring), handed seeds as
        their slots free (:meth:`EpisodePool.run`), every job of a seed to one worker, so a
        seed's start is still simulated once.
        A ``planner`` is rebuilt in each from its ``params``; ``starts`` needs ``workers = 1``
        (a cache lives in one process).
      pool: an :class:`EpisodePool` to run in (instead of ``workers``): its workers, threads and
        start states serve every call that is given it.
    """
    from tqdm.auto import tqdm

    from jaxcloth.policy import Planner, PlannerParams

    _check_positive_int("workers", workers)
    if workers > 1 and starts is not None:
        raise ValueError("a StartCache lives in one process: give starts or workers > 1, not both")
    if pool is not None:
        if not isinstance(pool, EpisodePool):
            raise TypeError(f"pool must be an EpisodePool, got {type(pool).__name__}")
        if workers != 1 or threads is not None or starts is not None:
            raise ValueError("a pool has its own workers, threads and start states: give pool alone")
    if (values is None) != (config.sweep is None):
        raise ValueError("give config.sweep (a PerceptionParams leaf) and values together")
    out_dir = Path(out_dir) if out_dir is not None else None
    writer = _Writer(out_dir)
    jobs = (
        [(int(s), None) for s in seeds]
        if values is None
        else [(int(s), round(float(v), 9)) for v in values for s in seeds]
    )
    done = set()
    if out_dir is not None:
        key = config.key()
        for r in read_records(writer.jsonl):
            if all(r.get(k) == v for k, v in key.items()):
                done.add((int(r["seed"]), r.get("sweep_value")))
    todo = [j for j in jobs if j not in done]
    if not todo:
        writer.close()
        return []
    planner_params = planner.params if planner is not None else PlannerParams(error=config.planner_error)
    records = {}
    bar = tqdm(total=len(todo), desc=f"{config.garment}/{config.arms}/{config.sensor}", disable=not progress)

    def emit(index, rec):
        writer.write(rec)
        records[index] = rec
        bar.update(1)

    try:
        n = min(workers, len({s for s, _ in todo}))
        if pool is not None:
            pool.run(config, list(enumerate(todo)), batch, planner_params, emit)
        elif n > 1:
            with EpisodePool(n, threads=threads) as own:
                own.run(config, list(enumerate(todo)), batch, planner_params, emit)
        else:
            _run_local(config, todo, batch, threads, planner or Planner(params=planner_params), emit, starts)
    finally:
        bar.close()
        writer.close()
    return [records[i] for i in sorted(records)]


def _run_local(config, jobs, batch, threads, planner, emit, starts=None):
    """Run ``jobs`` in this process: the sim, sensor and perception of ``config`` for
    ``min(batch, len(jobs))`` worlds, then :func:`_run_stream`; the sensor is closed after."""
    sim, sensor, grid, params = setup(config, min(batch, len(jobs)), threads)
    try:
        _run_stream(config, _Jobs(enumerate(jobs)), sim, sensor, grid, planner, params, emit, starts)
    finally:
        _close_sensor(sensor)


def _pool_worker(rank, tasks, out, threads, keep_starts):
    """Worker ``rank`` of an :class:`EpisodePool`.

    A task ``("task", call, config, total, batch, planner_params)`` runs jobs that the worker asks
    the parent for as its world slots free: it puts ``("want", rank, call, n, None)`` on ``out``
    and gets ``("jobs", call, pairs)`` back (whole seeds; ``[]``: none left). It puts
    ``("record", rank, call, index, record)`` as episodes end, then ``("done", rank, call, None,
    kept)`` (``kept``: the start states it keeps) or ``("error", rank, call, None, traceback)``.
    ``None`` (or the parent's death) ends the worker. Planners, setups (sim, sensor, compiled
    perception) and, with ``keep_starts``, the start states are kept for the next tasks."""
    from jaxcloth.policy import Planner

    planners = {}
    setups: collections.OrderedDict = collections.OrderedDict()
    starts = StartCache() if keep_starts else None
    parent = os.getppid()

    def get():
        while True:
            try:
                return tasks.get(timeout=2.0)
            except queue.Empty:
                if os.getppid() != parent:  # the parent died without closing the pool
                    return None

    try:
        while (task := get()) is not None:
            _, call, config, total, batch, planner_params = task
            try:
                if planner_params not in planners:
                    planners[planner_params] = Planner(params=planner_params)
                sim, sensor, grid, params = _kept_setup(setups, config, min(batch, total), batch, threads)

                def request(n, call=call):
                    out.put(("want", rank, call, n, None))
                    reply = get()
                    if reply is None or reply[0] != "jobs" or reply[1] != call:
                        raise RuntimeError(f"episode worker {rank}: no jobs came from the parent")
                    return reply[2]

                def emit(index, rec, call=call):
                    out.put(("record", rank, call, index, rec))

                jobs = _Jobs(request=request)
                _run_stream(config, jobs, sim, sensor, grid, planners[planner_params], params, emit, starts)
                out.put(("done", rank, call, None, len(starts) if starts is not None else 0))
            except BaseException:
                out.put(("error", rank, call, None, traceback.format_exc()))
    finally:
        for _, sensor, _, _ in setups.values():
            _close_sensor(sensor)


_POOL_SETUPS = 4  # setups (scene and batch shapes) a pool worker keeps


def _kept_setup(setups: collections.OrderedDict, config, need: int, batch: int, threads: int):
    """:func:`setup` of ``config`` from a worker's ``setups`` (``_setup_key`` → setup, least
    recently used first), made and kept if missing. A kept setup serves a call that needs no
    more worlds than it has and asks for no fewer (a short call runs in the worlds of a longer
    one: no new compile); at most ``_POOL_SETUPS`` are kept (the sensors of dropped ones closed)."""
    key = _setup_key(config, threads)
    if key not in setups or not need <= setups[key][0].nworld <= batch:
        if key in setups:
            _close_sensor(setups.pop(key)[1])
        setups[key] = setup(config, need, threads)
        while len(setups) > _POOL_SETUPS:
            _close_sensor(setups.popitem(last=False)[1][1])
    setups.move_to_end(key)
    return setups[key]


def _hand_out(groups: dict, home: dict, rank: int, n: int, workers: int) -> list:
    """The jobs for worker ``rank``, which has ``n`` free slots: whole seeds taken from
    ``groups`` (seed → its (index, job) pairs, in order; taken ones are removed), first the
    seeds ``home`` (seed → worker that last ran it; updated) gives to ``rank``, then seeds of no
    worker, then other workers' seeds, until ``min(n, ⌈jobs left / workers⌉)`` jobs are reached
    (a seed is never split, so it may be more). ``[]`` when none are left."""
    left = sum(len(g) for g in groups.values())
    share = min(n, -(-left // workers))
    order = sorted(groups, key=lambda s: (home.get(s, -1) != rank, s in home))  # stable
    pairs = []
    for seed in order:
        if len(pairs) >= share:
            break
        pairs += groups.pop(seed)
        home[seed] = rank
    return pairs


def _check_positive_int(name: str, value, alternatives: str = "") -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int{alternatives}, got {value!r}")


def _close_sensor(sensor):
    if hasattr(sensor, "close"):
        sensor.close()


class EpisodePool:
    """Worker processes that stay up for several :func:`run_episodes` calls (``pool=``).

    ``run_episodes(workers=N)`` starts N processes per call, and each pays its start (imports,
    scene, perception compile: 30–50 s). A pool pays it once: its workers keep their planners
    and, per scene and batch shape, their simulator, sensor and compiled perception, so a sweep
    of several parameters, or an experiment of several conditions, starts them once. With
    ``keep_starts`` each worker also keeps the start state of every seed it ran (a
    :class:`StartCache` per worker; a worker is handed the seeds it ran before first), so a
    seed's start is simulated once for all the calls, unless another worker that ran out of
    its own seeds takes it.

    Args:
      workers: processes (>= 1).
      threads: MuJoCo threads in all (default: all CPUs), ``threads // workers`` (at least 1)
        per worker.
      keep_starts: keep the start states across calls (memory: one ``mj_stateSize`` state,
        tens of kB, per seed).

    Use it as a context manager, or call :meth:`close`. A worker's error or death in a call
    stops that call with a ``RuntimeError`` and closes the pool (the finished episodes are
    written: a rerun with a new pool resumes).
    """

    def __init__(self, workers: int = 2, *, threads: int | None = None, keep_starts: bool = False):
        _check_positive_int("workers", workers)
        if threads is not None:
            _check_positive_int("threads", threads, " or None")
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
        self._calls = 0
        self._closed = False
        self.starts_kept = [0] * workers  # start states each worker keeps (after its last call)
        self._home: dict[int, int] = {}  # the worker that last ran each seed

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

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

    def run(self, config: EpisodeConfig, jobs, batch: int, planner_params, emit) -> None:
        """Run ``jobs`` ((index, (seed, value)) pairs) in the workers; ``emit(index, record)`` gets
        the records in this process as they arrive.

        The jobs are handed out as the workers' slots free (load balancing: a worker that drew
        short episodes takes more), a seed's jobs together (its start is simulated once), each
        worker first getting the seeds it ran in earlier calls (whose starts it may keep), and
        at most an even share of what is left per request (so the last jobs spread over the
        workers)."""
        if self._closed:
            raise RuntimeError("this EpisodePool is closed")
        self._calls += 1
        call = self._calls
        groups: dict[int, list] = {}
        for index, job in jobs:
            groups.setdefault(job[0], []).append((index, job))

        for tasks in self._tasks:
            tasks.put(("task", call, config, len(jobs), batch, planner_params))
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
                    pairs = _hand_out(groups, self._home, rank, index, self.workers)
                    self._tasks[rank].put(("jobs", call, pairs))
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


def setup(config: EpisodeConfig, nworld: int, threads: int | None = None):
    """The simulator, sensor, coverage grid and perception parameters of ``config``.

    Perception gets the sim's facet-spanning smoothing and sensor noise, the known table plane,
    a fixed metric grid (the ideal frame's spacing) and, with ``config.crop``, a square crop of
    the table (one static shape: one compile for every frame).

    Returns ``(sim, sensor, grid, params)``. (:func:`_setup_key` lists the fields of ``config``
    read here: keep the two in step.)
    """
    import jax

    from envs.batch import make_simulator
    from jaxcloth.geometry import default_grid_spacing

    scene_name = f"{config.garment}_crumpled" if config.start == "crumpled" else config.garment
    scene = build_scene(
        dataclasses.replace(
            default_config(scene_name), resolution=config.resolution, table_contact=config.table_contact
        )
    )
    sim = make_simulator(scene, nworld, nthread=threads)
    sensor = _sensor(scene, config.sensor)
    grid = CoverageGrid(scene)
    probe = jax.tree.map(lambda x: x[0], sensor.frames(sim, [0]))
    plane = (0.0, 0.0, 1.0, -scene.table_z)
    spacing = tuple(round(s, 7) for s in default_grid_spacing(probe, np.asarray(plane, np.float32)))
    shape = None
    if config.crop:
        side = int(round(config.crop / spacing[1]))
        shape = (side, side)
    params = perception_params(scene, config.sensor, spacing=spacing, shape=shape, **dict(config.perception))
    return sim, sensor, grid, params


def _setup_key(config: EpisodeConfig, threads: int) -> tuple:
    """What :func:`setup` builds depends on, but for the number of worlds (a pool worker keeps
    one setup per key): the fields of ``config`` that :func:`setup` reads."""
    return (
        config.garment,
        config.start == "crumpled",
        config.resolution,
        config.table_contact,
        config.sensor,
        config.crop,
        repr(config.perception),
        threads,
    )


def _wrinkle_draws(config, seeds, scene):
    """Per-seed repeats of the single-wrinkle start: the nominal wrinkle with its crest moved up
    to ±2 cm, its height and width scaled by 0.85–1.15 and its angle turned by up to ±2°, as
    repeated placements by hand would differ (seed 0 of the jitter stream is not special)."""
    a0, h0, w0 = config.wrinkle
    centre = scene.flat_positions[:, :2].mean(0)
    out = []
    for s in seeds:
        rng = np.random.default_rng([int(s), 7])
        if config.wrinkle_jitter:
            out.append(
                (
                    a0 + math.radians(rng.uniform(-2, 2)),
                    h0 * rng.uniform(0.85, 1.15),
                    w0 * rng.uniform(0.85, 1.15),
                    centre + rng.uniform(-0.02, 0.02, 2),
                )
            )
        else:
            out.append((a0, h0, w0, centre))
    a, h, w, c = zip(*out)
    return np.array(a), np.array(h), np.array(w), np.array(c)


def _start(config, sim, slots, seeds):
    """Set the initial state of the worlds ``slots`` (n,) for the episodes ``seeds`` (n,)."""
    if callable(config.start):
        config.start(sim, np.asarray(seeds), slots)
    elif config.start == "crumpled":
        highly_wrinkled(sim, seeds=seeds, ids=slots)
    elif config.start == "single_wrinkle":
        a, h, w, c = _wrinkle_draws(config, seeds, sim.scene)
        single_wrinkle(sim, a, h, w, ids=slots, center=c)
    elif config.start == "flat":
        flat(sim, slots)
    else:
        raise ValueError(f"start must be 'crumpled', 'single_wrinkle' or 'flat', got {config.start!r}")


class StartCache:
    """Episode start states kept for reuse: ``(config.start_key(), seed)`` → (the world's full
    physics state after the start, its step count). Restoring one with ``set_state`` continues
    bit-identically to simulating the start again. A sweep passes one cache to the
    :func:`run_episodes` call of every parameter, so each seed's crumpled start is simulated
    once for the whole sweep. A state is ``mujoco.mj_stateSize`` float64 numbers (tens of kB
    for a 25 × 25 towel)."""

    def __init__(self):
        self._states: dict[tuple, tuple[np.ndarray, int]] = {}

    def __len__(self) -> int:
        return len(self._states)

    def get(self, config: EpisodeConfig, seed: int) -> tuple[np.ndarray, int] | None:
        return self._states.get((config.start_key(), int(seed)))

    def put(self, config: EpisodeConfig, seed: int, state: np.ndarray, steps: int) -> None:
        self._states[(config.start_key(), int(seed))] = (np.array(state, copy=True), int(steps))

    def drop(self, config: EpisodeConfig, seed: int) -> None:
        self._states.pop((config.start_key(), int(seed)), None)


class _Episode:
    """Bookkeeping of one running episode (one world slot)."""

    def __init__(self, job, c0):
        self.seed, self.value = job
        self.c0 = float(c0)
        self.it = 0
        self.reason = ""
        self.fail_note = ""
        self.cov, self.ni, self.dual = [], [], []
        self.wall = 0.0  # this episode's share of the run's wall time, s


class _Jobs:
    """The jobs of one stream, ``(index, (seed, value))`` pairs: a fixed list, and/or pulled with
    ``request(n)``, which returns whole seeds (every job of a seed at once) and ``[]`` when none
    are left. ``uses`` counts the jobs of each seed that are here or were taken."""

    def __init__(self, pairs=(), request=None):
        self._buf = collections.deque(pairs)
        self._request = request
        self.uses = collections.Counter(job[0] for _, job in self._buf)

    def more(self) -> bool:
        return bool(self._buf) or self._request is not None

    def take(self, n: int) -> list:
        if len(self._buf) < n and self._request is not None:
            got = self._request(n - len(self._buf))
            if not got:
                self._request = None
            self._buf.extend(got)
            self.uses.update(job[0] for _, job in got)
        return [self._buf.popleft() for _ in range(min(n, len(self._buf)))]


def _run_stream(config, jobs, sim, sensor, grid, planner, params, emit, cache=None):
    """Run ``jobs`` (a :class:`_Jobs`) in the ``sim.nworld`` world slots, refilling slots as
    episodes end; ``emit(index, record)`` gets each record when its episode ends.

    One loop iteration senses and perceives every running world in one batched call (a fixed
    batch of ``sim.nworld`` frames, one compile), plans and executes the actions of those that
    act, and updates the metrics. Slots whose episodes ended are refilled with the next jobs
    once at least half of them are free (or none is running): the start states of the new
    episodes are made together, so the crumpling runs in parallel too, while the other worlds
    wait unstepped. Each world's trajectory depends on its own episode alone (MuJoCo's batch is
    bit-identical per world), so a record does not depend on the batch size, the slot it ran in
    or the thread count (up to the IK caveat in the module docstring: the IK's batch).
    """
    import jax

    from jaxcloth.geometry import perceive_batch
    from jaxcloth.policy import plan_flattening

    nw = sim.nworld
    slot_ep: list[_Episode | None] = [None] * nw
    slot_job = -np.ones(nw, int)
    # A seed that runs again (a sweep: once per value) keeps its start: the world state after
    # the start and its step count. Restoring it continues bit-identically (``set_state``), and
    # the crumpled start is half an episode's physics. A caller's cache keeps every start;
    # this call's own drops a seed's start after its last use.
    own = cache is None
    cache = StartCache() if own else cache
    uses = jobs.uses

    def finish(w):
        ep = slot_ep[w]
        emit(int(slot_job[w]), _record(config, ep, sim, grid, w))
        slot_ep[w] = None
        slot_job[w] = -1

    while True:
        free = np.array([w for w in range(nw) if slot_ep[w] is None], int)
        busy = nw - len(free)
        new = jobs.take(len(free)) if jobs.more() and len(free) and (2 * len(free) >= nw or busy == 0) else []
        if new:
            take = free[: len(new)]
            t0 = time.perf_counter()
            sim.reset(take)  # clears the slot's failure flag and step count
            seeds_new = [job[0] for _, job in new]
            cached = [cache.get(config, s) for s in seeds_new]
            kept = np.array([c is not None for c in cached], bool)
            fresh = take[~kept]
            if len(fresh):
                _start(config, sim, fresh, [s for s, k in zip(seeds_new, kept) if not k])
            if kept.any():
                states, steps = zip(*(c for c in cached if c is not None))
                sim.set_state(np.stack(states), take[kept])
                sim.set_steps(steps, take[kept])
            c0 = coverage(grid, sim.vertices(take))
            for k, (w, s) in enumerate(zip(take, seeds_new)):
                uses[s] -= 1
                if not kept[k] and (uses[s] > 0 or not own) and not sim.failed[w]:
                    cache.put(config, s, sim.get_state([w])[0], int(sim.steps[w]))
                elif uses[s] == 0 and own:
                    cache.drop(config, s)
            share = (time.perf_counter() - t0) / len(take)
            for k, w in enumerate(take):
                slot_ep[w] = _Episode(new[k][1], c0[k])
                slot_ep[w].wall += share
                slot_job[w] = new[k][0]
            for w in take:
                if sim.failed[w]:
                    slot_ep[w].reason = "failed"
                    finish(w)
            continue
        run = np.array([w for w in range(nw) if slot_ep[w] is not None], int)
        if not len(run):
            break
        t0 = time.perf_counter()
        eps = [slot_ep[w] for w in run]
        frames = sensor.frames(
            sim, run, keys=np.array([e.seed for e in eps]), frame_index=np.array([e.it for e in eps])
        )
        # one fixed batch of nw frames (one compile); the idle slots repeat a running world's
        # frame and are masked out, so they cost nothing
        row = np.zeros(nw, int)
        row[run] = np.arange(len(run))
        frames = jax.tree.map(lambda x, r=row: x[r], frames)
        active = np.zeros(nw, bool)
        active[run] = True
        p = params
        if config.sweep:
            vals = [slot_ep[w].value if slot_ep[w] is not None else eps[0].value for w in range(nw)]
            p = type(params).sweep(params, **{config.sweep: vals})
        feats = perceive_batch(frames, p, per_frame=bool(config.sweep), active=active)
        halt = np.asarray(feats.halt)
        ended = []
        for w in run:
            ep = slot_ep[w]
            if halt[w]:
                ep.reason = "flat"
            elif ep.it >= config.max_iterations:
                ep.reason = "cap"
            if ep.reason:
                ended.append(w)
        pending = np.array([w for w in run if not slot_ep[w].reason], int)
        rows, poses, arms, dual_ok = [], [], [], []
        # the largest wrinkle from its nearer side first; where no arm can act on that, from its
        # other side, then the next largest wrinkles (config.alternatives more), all within
        # this iteration
        for rank, flip in ((r, f) for r in range(config.alternatives + 1) for f in (False, True)):
            if not len(pending):
                break
            plans_np = jax.tree.map(np.asarray, plan_flattening(feats, rank=rank, flip=flip))
            sub = jax.tree.map(lambda x, a=pending: x[a], plans_np)
            act = planner.plan(sub, arms=config.arms)
            doing = act.mode > 0
            rows.append(pending[doing])
            poses.append(act.poses[doing])
            arms.append(act.arms[doing])
            dual_ok.append(act.dual_success[doing])
            pending = pending[~doing]
        for w in pending:  # nothing planable: the state would never change again
            slot_ep[w].reason = "failed"
            slot_ep[w].fail_note = "no planable flattening action (grasp points out of reach)"
            ended.append(w)
        if rows:
            rows = np.concatenate(rows)
            order = np.argsort(rows, kind="stable")  # mujoco.batch steps sorted world ids
            rows = rows[order]
            poses, arms, dual_ok = (np.concatenate(x)[order] for x in (poses, arms, dual_ok))
        if len(rows):
            sched = _schedule(poses, arms, 0.1, config.pull_speed)
            execute(sim, sched, rows, settle_steps=config.settle_steps, settle_speed=config.settle_speed)
            cov = coverage(grid, sim.vertices(rows))
            for w, d, c in zip(rows, dual_ok, cov):
                ep = slot_ep[w]
                ep.it += 1
                if d:
                    ep.dual.append(ep.it)
                ep.cov.append(round(float(c), 5))
                ep.ni.append(round(float(normalized_improvement(c, ep.c0)), 5))
                if sim.failed[w]:
                    ep.reason = "failed"
                    ended.append(w)
        share = (time.perf_counter() - t0) / len(run)
        for w in run:
            slot_ep[w].wall += share
        for w in sorted(ended):
            finish(w)


def _record(config, ep: _Episode, sim, grid, w) -> dict:
    """The record of the episode ``ep`` that ran in world ``w`` (its final state)."""
    scene = sim.scene
    v = sim.vertices([w])
    cov = float(coverage(grid, v)[0])
    iou = float(iou_with_flat(grid, v)[0])
    mh = float(max_wrinkle_height(scene, v)[0])
    hist = ep.cov
    to92 = next((k + 1 for k, c in enumerate(hist) if c >= 0.92), 0 if ep.c0 >= 0.92 else None)
    failed = ep.reason == "failed"
    key = config.key()
    rec = {
        "seed": int(ep.seed),
        "garment": config.garment,
        "sensor": config.sensor,
        "arms": config.arms,
        "start": config.start_name,
        "table_contact": config.table_contact,
        **({"wrinkle": key["wrinkle"]} if config.start == "single_wrinkle" else {}),
        **({"perception": key["perception"]} if config.perception else {}),
        "rni": ep.it,
        "halt_reason": ep.reason or "cap",
        "iterations": ep.it,
        "dual_arm_iterations": ep.dual,
        "dual_arm_success_rate": (len(ep.dual) / ep.it) if (ep.it and config.arms == "dual") else None,
        "initial_coverage": round(ep.c0, 5),
        "final_coverage": round(cov, 5),
        "coverage": hist,
        "normalized_improvement": ep.ni,
        "final_iou": round(iou, 5),
        "final_max_wrinkle_height": round(mh, 5),
        "actions_to_092": to92,
        "steps": int(sim.steps[w]),
        "wall_time_s": round(ep.wall, 3),
        "fail_reason": (sim.fail_reason[w] or ep.fail_note) if failed else "",
    }
    if config.sweep:
        rec["sweep_param"] = config.sweep
        rec["sweep_value"] = ep.value
    return rec


def summarize(records: list[dict]) -> dict:
    """Means over records: RNI (flat episodes, and all), coverage, dual-arm success, failures."""
    if not records:
        return {}
    rni = np.array([r["rni"] for r in records], float)
    flat_ = np.array([r["halt_reason"] == "flat" for r in records])
    dual = [r["dual_arm_success_rate"] for r in records if r["dual_arm_success_rate"] is not None]
    return {
        "episodes": len(records),
        "rni_mean": float(rni.mean()),
        "rni_std": float(rni.std()),
        "rni_mean_flat": float(rni[flat_].mean()) if flat_.any() else math.nan,
        "halted_flat": float(flat_.mean()),
        "final_coverage": float(np.mean([r["final_coverage"] for r in records])),
        "initial_coverage": float(np.mean([r["initial_coverage"] for r in records])),
        "dual_arm_success_rate": float(np.mean(dual)) if dual else math.nan,
        "failed": int(sum(r["halt_reason"] == "failed" for r in records)),
        "failed_no_action": int(sum(r.get("fail_reason", "").startswith("no planable") for r in records)),
    }
