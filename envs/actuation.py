"""Running gripper waypoint schedules with grasp and release events across a batch of worlds.

A :class:`~jaxcloth.policy.Schedule` (made by the policy) gives, for every world and both
grippers, a list of Cartesian waypoints (metres, world frame) with a duration per segment and the
waypoint at which each gripper grasps and releases; :func:`execute` runs it. Each world keeps its
own segment durations: the worlds go through the segments
together, and a world whose segment is over waits, unstepped, for the others' (so a world's
motion does not depend on the other worlds of its batch). Between waypoints the grippers follow
a minimum-jerk profile, so moves start and stop smoothly. A gripper
whose waypoints are NaN stays where it is. Grasping takes the garment vertex nearest to the
gripper (within ``grasp_radius``; none near: the grasp fails and is reported). The mesh is
coarser than a gripper's pinch (a 25 × 25 towel's vertices are 2 cm apart), so the vertex lies up
to ~1.5 cm from the grasp point: the gripper moves onto it, and that gripper's later waypoints
are shifted by the same offset, so the grasped cloth moves exactly as planned relative to where
it was taken (a pull of ``d`` moves it by ``d``). Without the shift the gripper would first drag
the vertex back to the planned grasp point and the pull would lose that offset.

``pull_and_release`` runs the basic flattening move (its schedule is the policy's
:func:`~jaxcloth.policy.schedule.pull_schedule`): grasp, lift, pull along the
table, lower, release, settle.
"""

from __future__ import annotations

import numpy as np

from jaxcloth.policy.schedule import Schedule, pull_schedule

__all__ = ["execute", "pull_and_release", "min_jerk", "nearest_vertex"]


def min_jerk(tau: np.ndarray) -> np.ndarray:
    """Minimum-jerk position profile ``10τ³ − 15τ⁴ + 6τ⁵`` on ``τ ∈ [0, 1]``."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau * tau)


def nearest_vertex(vertices: np.ndarray, points: np.ndarray, radius: float):
    """Index of the vertex nearest to each point and whether it lies within ``radius``.

    Args:
      vertices: ``(n, V, 3)``; points: ``(n, 3)``.
    """
    d = np.linalg.norm(vertices - points[:, None, :], axis=-1)
    idx = np.argmin(d, axis=1)
    return idx, d[np.arange(len(points)), idx] <= radius


def execute(
    sim,
    schedule: Schedule,
    ids=None,
    *,
    grasp_radius: float = 0.03,
    settle_steps: int = 0,
    settle_speed: float = 0.05,
    on_waypoint=None,
) -> dict:
    """Run ``schedule`` in worlds ``ids`` of ``sim``: its waypoints (with their grasps and
    releases), its hold, then up to ``settle_steps`` until the cloth is at rest.

    ``on_waypoint(worlds)``, if given, is called after every waypoint (its grasps and releases
    done) with the worlds that moved to it (a segment of zero duration is a jump, not a move),
    and after the hold and after the settle with all of ``ids``; it must not change the state
    (the renders' video frames).

    Returns:
      ``{"steps": (n,) steps stepped, "grasped": (n, 2) bool, "grasp_vertex": (n, 2) int}``.
    """
    ids = np.arange(sim.nworld) if ids is None else np.asarray(ids, int)
    n = len(ids)
    wp = schedule.waypoints
    if wp.shape[0] != n:
        raise ValueError(f"schedule has {wp.shape[0]} worlds, ids has {n}")
    dt = sim.model.opt.timestep
    wp = np.array(wp)  # shifted where a grasp takes a vertex away from the grasp point
    grasped = np.zeros((n, 2), bool)
    gvert = -np.ones((n, 2), int)
    steps = np.zeros(n, np.int64)
    start = sim.grippers(ids)
    nsteps = np.ceil(schedule.durations / dt).astype(np.int64)  # (n, K); 0: teleport
    for k in range(wp.shape[2]):
        target = np.where(np.isnan(wp[:, :, k]), start, wp[:, :, k])
        nstep = nsteps[:, k]
        jump = nstep == 0
        if jump.any():
            sim.set_grippers(target[jump], ids[jump])
        for i in range(int(nstep.max(initial=0))):
            on = nstep > i  # the worlds still in this segment; the others wait unstepped
            s = min_jerk((i + 1) / nstep[on])[:, None, None]
            sim.set_grippers(start[on] + (target[on] - start[on]) * s, ids[on])
            sim.step(1, ids[on])
        steps += nstep
        start = target
        for g in range(2):
            rel = np.nonzero(schedule.release_at[:, g] == k)[0]
            if rel.size:
                sim.release(g, ids[rel])
            gr = np.nonzero(schedule.grasp_at[:, g] == k)[0]
            if gr.size:
                verts = sim.vertices(ids[gr])
                v, ok = nearest_vertex(verts, target[gr, g], grasp_radius)
                if ok.any():
                    sim.grasp(g, v[ok], ids[gr[ok]])  # the gripper moves onto the vertex
                    took = gr[ok]
                    offset = verts[ok, v[ok]] - target[took, g]  # (m, 3)
                    wp[took, g, k + 1 :] += offset[:, None, :]
                    start[took, g] = verts[ok, v[ok]]
                grasped[gr[ok], g] = True
                gvert[gr[ok], g] = v[ok]
        if on_waypoint is not None and (nstep > 0).any():
            on_waypoint(ids[nstep > 0])  # the worlds that moved to this waypoint
    if schedule.hold_steps:
        sim.step(schedule.hold_steps, ids)
        steps += schedule.hold_steps
        if on_waypoint is not None:
            on_waypoint(ids)
    if settle_steps:
        steps += sim.settle(settle_steps, ids, speed=settle_speed)[ids]
        if on_waypoint is not None:
            on_waypoint(ids)
    return {"steps": steps, "grasped": grasped, "grasp_vertex": gvert}


def pull_and_release(
    sim,
    grasp_points: np.ndarray,
    pulls: np.ndarray,
    ids=None,
    *,
    lift: float = 0.03, speed: float = 0.5, lift_time: float = 0.1,
    grasp_radius: float = 0.03, settle_steps: int = 200, settle_speed: float = 0.05,
) -> dict:  # fmt: skip
    """Grasp, lift, pull along the table, lower, release and settle: :func:`execute` of
    :func:`~jaxcloth.policy.schedule.pull_schedule`.

    Args:
      sim: a simulator.
      grasp_points: ``(n, 2, 3)`` grasp point per gripper, m; NaN rows: that gripper idles.
      pulls: ``(n, 2, 3)`` pull vector per gripper (its xy is used), m.
      ids: worlds.
      lift: height above the grasp point during the pull, m.
      speed: pull speed, m/s (see :func:`~jaxcloth.policy.schedule.pull_schedule`).
      lift_time: seconds to lift and to lower.
      grasp_radius, settle_steps, settle_speed: see :func:`execute` and ``sim.settle``.
    """
    return execute(
        sim,
        pull_schedule(grasp_points, pulls, lift=lift, speed=speed, lift_time=lift_time),
        ids,
        grasp_radius=grasp_radius,
        settle_steps=settle_steps,
        settle_speed=settle_speed,
    )
