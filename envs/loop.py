"""The runner's loop: a task's episodes in the world slots of one batched simulation.

:func:`run_stream` runs jobs ``(index, seed, value, start)`` of one :class:`~envs.tasks.Task` in
the ``nworld`` slots of a :class:`Setup` (the simulator, sensor, coverage grid and perception
parameters that :func:`setup` builds from the task's config), refilling slots as episodes end:

1. slots whose episodes ended are refilled with the next jobs once at least half of them are
   free (or none is running); their starts are made together: restored from the job's start (a
   bank's), from the start cache, or simulated (:meth:`~envs.tasks.Task.simulate_starts`), while
   the other worlds wait unstepped;
2. every running world is sensed and all are perceived in one batched call (a fixed batch of
   ``nworld`` frames with the idle slots masked out: one compile for the whole run; with swept
   values, one parameter row per world);
3. the task decides (:meth:`~envs.tasks.Task.decide`), the schedule is executed
   (:func:`envs.actuation.execute`) with its settle, the task observes the result and any
   :class:`~envs.tasks.Aftercare` is done;
4. the episodes that ended are recorded: ``emit(index, record)`` gets each record at once.

A task's ``watch`` (an :class:`envs.render.EpisodeRenders`) is shown the episodes it wants: their
starts, every perception with its decision, every waypoint of their actions and their ends. It
only reads the state, and its time is kept out of the records' ``wall_time_s``.

Each world's trajectory depends on its own episode alone (MuJoCo's batch is bit-identical per
world, every world follows its own schedule, and every random draw of the starts and sensors
comes from the episode's seed), so a record does not depend on the batch size, the slot, the
other episodes or the thread count (the planner's IK gives each pose the answer it gets alone,
:mod:`jaxcloth.policy.ik`).
"""

from __future__ import annotations

import collections
import dataclasses
import time

import numpy as np

from envs.tasks import Episode

__all__ = ["Setup", "Jobs", "setup", "run_stream", "sensor_for"]


@dataclasses.dataclass
class Setup:
    """What the loop runs in: ``sim`` (a batched simulator), ``sensor``, ``grid`` (coverage raster),
    ``params`` (the perception parameters)."""

    sim: object
    sensor: object
    grid: object
    params: object

    def close(self) -> None:
        if hasattr(self.sensor, "close"):
            self.sensor.close()


def sensor_for(scene, kind: str):
    """The simulated sensor ``kind`` (``"ideal"``, ``"xtion"``, ``"stereo"``) of a scene."""
    from envs.sensors import IDEAL, DepthSensor, XtionConfig

    if kind == "ideal":
        return DepthSensor(scene, IDEAL)
    if kind == "xtion":
        return DepthSensor(scene, XtionConfig())
    if kind == "stereo":
        from envs.stereo_sensor import StereoHeadSensor

        return StereoHeadSensor(scene)
    raise ValueError(f"sensor must be 'ideal', 'xtion' or 'stereo', got {kind!r}")


def setup(config, nworld: int, threads: int | None = None, *, scene_config=None) -> Setup:
    """The simulator (``nworld`` worlds, ``threads`` MuJoCo threads), sensor, coverage grid and
    perception parameters of a task config (its scene: ``scene_config``, default
    ``config.scene_config()``).

    Perception gets the sim's facet-spanning smoothing and sensor noise, the known table plane,
    a fixed metric grid (the ideal frame's spacing) and, with ``config.crop``, a square crop of
    the table (one static shape: one compile for every frame; JAX's persistent compilation cache
    is switched on, :mod:`jaxcloth.compile_cache`, so a new process reuses it). What this reads of
    ``config`` is :meth:`~envs.config.EpisodeConfig.setup_key`.
    """
    import jax

    from envs.batch import make_simulator
    from envs.metrics import CoverageGrid
    from envs.registry import perception_params
    from envs.scene import build_scene
    from jaxcloth.compile_cache import enable_compilation_cache
    from jaxcloth.geometry import default_grid_spacing

    enable_compilation_cache()  # every worker and actor reuses earlier compiles

    scene = build_scene(config.scene_config() if scene_config is None else scene_config)
    sim = make_simulator(scene, nworld, nthread=threads)
    sensor = sensor_for(scene, config.sensor)
    grid = CoverageGrid(scene)
    probe = jax.tree.map(lambda x: x[0], sensor.frames(sim, [0]))
    plane = (0.0, 0.0, 1.0, -scene.table_z)
    spacing = tuple(round(s, 7) for s in default_grid_spacing(probe, np.asarray(plane, np.float32)))
    shape = None
    if config.crop:
        side = int(round(config.crop / spacing[1]))
        shape = (side, side)
    params = perception_params(scene, config.sensor, spacing=spacing, shape=shape, **dict(config.perception))
    return Setup(sim, sensor, grid, params)


class Jobs:
    """The jobs of one stream, ``(index, seed, value, start)`` tuples: a fixed list, and/or pulled
    with ``request(n)``, which returns whole seeds (every job of a seed at once) and ``[]`` when
    none are left. ``uses`` counts the jobs of each seed that are here or were taken (a seed that
    runs again, once per swept value, keeps its start until its last job)."""

    def __init__(self, jobs=(), request=None):
        self._buf = collections.deque(jobs)
        self._request = request
        self.uses = collections.Counter(job[1] for job in self._buf)

    def more(self) -> bool:
        return bool(self._buf) or self._request is not None

    def take(self, n: int) -> list:
        if len(self._buf) < n and self._request is not None:
            got = self._request(n - len(self._buf))
            if not got:
                self._request = None
            self._buf.extend(got)
            self.uses.update(job[1] for job in got)
        return [self._buf.popleft() for _ in range(min(n, len(self._buf)))]


def run_stream(task, jobs: Jobs, world: Setup, planner, emit, cache=None) -> None:
    """Run ``jobs`` of ``task`` in the world slots of ``world`` (module docstring); ``emit(index,
    record)`` gets each record when its episode ends.

    Args:
      task: a :class:`~envs.tasks.Task`.
      jobs: a :class:`Jobs`.
      world: a :class:`Setup` of the task's config.
      planner: a :class:`~jaxcloth.policy.Planner`.
      emit: callback.
      cache: a :class:`~envs.starts.StartCache` kept across calls: starts found there are
        restored, and every start made is added. Without one, a seed that runs more than once in
        this call (once per swept value) still has its start simulated once.
    """
    import jax

    from envs.actuation import execute
    from envs.starts import StartCache
    from jaxcloth.geometry import perceive_batch

    sim, sensor, grid, params = world.sim, world.sensor, world.grid, world.params
    config = task.config
    nw = sim.nworld
    slot: list[Episode | None] = [None] * nw
    own = cache is None
    cache = StartCache() if own else cache
    uses = jobs.uses

    watch = getattr(task, "watch", None)  # an envs.render.EpisodeRenders, or None
    rendering = [0.0]  # seconds spent on renders in the current step (kept out of wall time)

    def render(fn, *args):
        t = time.perf_counter()
        fn(*args)
        rendering[0] += time.perf_counter() - t

    def finish(w):
        if watch is not None:
            render(watch.end, sim, slot[w], w)
        emit(slot[w].index, task.record(slot[w], sim, w, grid))
        slot[w] = None

    while True:
        free = np.array([w for w in range(nw) if slot[w] is None], int)
        busy = nw - len(free)
        new = jobs.take(len(free)) if jobs.more() and len(free) and (2 * len(free) >= nw or busy == 0) else []
        if new:
            t0 = time.perf_counter()
            take = free[: len(new)]
            sim.reset(take)  # clears the slot's failure flag and step count
            seeds = [job[1] for job in new]
            given = [job[3] if job[3] is not None else cache.get(config, s) for job, s in zip(new, seeds)]
            kept = np.array([g is not None for g in given], bool)
            fresh = take[~kept]
            if len(fresh):
                task.simulate_starts(sim, fresh, [s for s, k in zip(seeds, kept) if not k])
            if kept.any():
                states, steps = zip(*(g for g in given if g is not None))
                sim.set_state(np.stack(states), take[kept])
                sim.set_steps(steps, take[kept])
            for k, (w, s) in enumerate(zip(take, seeds)):
                uses[s] -= 1
                if not kept[k] and (uses[s] > 0 or not own) and not sim.failed[w]:
                    cache.put(config, s, sim.get_state([w])[0], int(sim.steps[w]))
                elif uses[s] == 0 and own:
                    cache.drop(config, s)
            eps = []
            for w, job in zip(take, new):
                ep = Episode(job[0], job[1], job[2], "bank" if job[3] is not None else "simulated")
                slot[w] = ep
                eps.append(ep)
            task.begin(eps, sim, take, grid)
            rendering[0] = 0.0
            if watch is not None:
                for w, ep in zip(take, eps):
                    if watch.wants(ep.seed):
                        render(watch.begin, sim, w)
            share = (time.perf_counter() - t0 - rendering[0]) / len(take)
            for ep in eps:
                ep.wall += share
            for w in take:
                if sim.failed[w]:
                    slot[w].reason = "failed"
                    finish(w)
            continue
        run = np.array([w for w in range(nw) if slot[w] is not None], int)
        if not len(run):
            break
        t0 = time.perf_counter()
        eps = {int(w): slot[w] for w in run}
        frames = sensor.frames(
            sim,
            run,
            keys=np.array([e.seed for e in eps.values()]),
            frame_index=np.array([e.it for e in eps.values()]),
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
            names = config.sweep_names
            first = next(iter(eps.values())).value
            vals = np.array([slot[w].value if slot[w] is not None else first for w in range(nw)], float)
            vals = vals.reshape(nw, len(names))  # one column per swept parameter
            p = type(params).sweep(params, **{n: vals[:, i] for i, n in enumerate(names)})
        feats = perceive_batch(frames, p, per_frame=bool(config.sweep), active=active)
        decision = task.decide(feats, eps, planner)
        rendering[0] = 0.0
        watched = watch is not None and watch.watching(eps)
        if watched:
            render(watch.perceived, sim, eps, feats, decision)
        ended = []
        for w, (reason, note) in decision.ended.items():
            eps[w].reason, eps[w].note = reason, note
            ended.append(w)
        result = None
        if len(decision.worlds):
            result = execute(
                sim,
                decision.schedule,
                decision.worlds,
                grasp_radius=decision.grasp_radius,
                settle_steps=decision.settle_steps,
                settle_speed=decision.settle_speed,
                on_waypoint=(lambda ids: render(watch.frames, sim, ids)) if watched else None,
            )
        more, care = task.observe(sim, eps, decision, result, grid)
        ended += more
        if care is not None:
            for g in range(2):
                if len(care.release):
                    sim.release(g, care.release)
            if len(care.settle) and care.settle_steps:
                sim.settle(care.settle_steps, care.settle)
                if watched:
                    render(watch.frames, sim, care.settle)
        for w in eps:  # unstable during the settle or the aftercare: nothing more can happen
            if sim.failed[w] and w not in ended:
                eps[w].reason = "failed"
                ended.append(w)
        share = (time.perf_counter() - t0 - rendering[0]) / len(run)
        for ep in eps.values():
            ep.wall += share
        for w in sorted(set(ended)):
            finish(w)
