"""Seeded initial states of the garment: flat, one placed wrinkle, or highly wrinkled.

* :func:`flat`: the garment lying flat where the scene put it.
* :func:`single_wrinkle`: a raised-cosine ridge of given direction, height and width placed
  exactly (the cloth follows the profile without stretching: arc length across the ridge is
  preserved, so the garment's edges draw in), then settled. Height is the crest above the table
  top, width the ridge's footprint; the crest runs through ``center`` along ``angle`` (radians,
  counter-clockwise from world +x, in the table plane).
* :func:`highly_wrinkled`: random pinch-and-push moves (grasp a vertex, push it 4–10 cm along
  the table towards the middle, in a random direction): wrinkles in many directions, as in the
  paper's randomly wrinkled towels (coverage about 0.7); lift-and-drop moves (grasp, lift, carry,
  drop) can be added but fold the cloth over itself, which no flattening pull undoes. Pushes
  fold it too, now and then (the README gives the share); with
  ``max_fold`` a push that folds it is undone and drawn again, so the garment stays spread and
  randomly wrinkled (the ``"wrinkled"`` start). Use a scene with self-collision
  (``selfcollide="auto"``). Every random choice comes from the given seeds.
"""

from __future__ import annotations

import numpy as np

from envs.actuation import execute
from jaxcloth.policy.schedule import carry_schedule

__all__ = ["flat", "single_wrinkle", "highly_wrinkled", "ridge_profile"]


def flat(sim, ids=None, *, settle_steps: int = 20):
    """Reset worlds to the flat garment and let it come to rest."""
    ids = np.arange(sim.nworld) if ids is None else np.asarray(ids, int)
    sim.reset(ids)
    sim.settle(settle_steps, ids, min_steps=settle_steps)


def ridge_profile(height: float, width: float, n: int = 2001):
    """Tables ``(s', z, arc)`` of the profile ``z = h/2 (1 + cos(2π s'/w))`` on |s'| ≤ w/2, with the
    arc length ``arc(s')`` from the crest."""
    s = np.linspace(0.0, width / 2, n)
    z = height / 2 * (1 + np.cos(2 * np.pi * s / width))
    dz = np.gradient(z, s)
    arc = np.concatenate(
        [[0.0], np.cumsum(0.5 * (np.sqrt(1 + dz[1:] ** 2) + np.sqrt(1 + dz[:-1] ** 2)) * np.diff(s))]
    )
    return s, z, arc


def single_wrinkle(sim, angle, height, width, ids=None, *, center=None, settle_steps: int = 110):
    """Place one wrinkle exactly, then settle (DESIGN §3: 50–110 steps).

    Args:
      sim: a simulator.
      angle: crest direction, rad (world xy, from +x); a float or ``(n,)``, one per world.
      height: crest height above the table top, m; a float or ``(n,)``.
      width: footprint width, m; a float or ``(n,)``.
      ids: ``(n,)`` worlds.
      center: ``(x, y)`` of a point on the crest, or ``(n, 2)`` (default the garment's centre).
      settle_steps: maximum settling steps.
    """
    ids = np.arange(sim.nworld) if ids is None else np.asarray(ids, int)
    n = len(ids)
    angle, height, width = (np.broadcast_to(np.asarray(x, float), (n,)) for x in (angle, height, width))
    if not (np.all(height > 0) and np.all(width > 0)):
        raise ValueError(f"height and width must be positive metres, got {height}, {width}")
    sc = sim.scene
    p = sc.flat_positions
    c = np.broadcast_to(p[:, :2].mean(0) if center is None else np.asarray(center, float), (n, 2))
    sim.reset(ids)
    q = np.empty((n,) + p.shape)
    for i in range(n):
        across = np.array([-np.sin(angle[i]), np.cos(angle[i])])
        sm = (p[:, :2] - c[i]) @ across  # material coordinate across the crest
        s_tab, z_tab, arc_tab = ridge_profile(height[i], width[i])
        a_half = arc_tab[-1]
        mag = np.abs(sm)
        inside = mag <= a_half
        s_new = np.where(inside, np.interp(mag, arc_tab, s_tab), width[i] / 2 + (mag - a_half))
        z_new = np.where(inside, np.interp(s_new, s_tab, z_tab), 0.0)
        s_new = np.sign(sm) * s_new
        q[i] = p
        q[i, :, :2] += (s_new - sm)[:, None] * across
        q[i, :, 2] = sc.rest_z + z_new + 0.0005
    sim.set_vertices(q, ids)
    sim.settle(settle_steps, ids)


def highly_wrinkled(
    sim,
    seeds,
    ids=None,
    *,
    drops: int = 0,
    pushes: int = 5,
    settle_steps: int = 200,
    settle_speed: float = 0.05,
    max_fold: float | None = None,
    redraws: int = 8,
):
    """Crumple the garment by random lift-and-drop and pinch-and-push moves.

    Args:
      sim: a simulator (use a scene with ``selfcollide="auto"``).
      seeds: one seed per world of ``ids`` (an int gives consecutive seeds).
      ids: worlds.
      drops, pushes: numbers of moves of each kind.
      settle_steps: the most settling steps after each move (DESIGN §3: 150–330 per drop;
        the next move starts from a cloth that is nearly at rest).
      settle_speed: at-rest vertex speed, m/s.
      max_fold: if given, a push that leaves the cloth with a fold deficit
        (:func:`envs.flatness.flatness_measures`) above this is undone and drawn again from the
        world's own generator, up to ``redraws`` times; a push still folding then is undone and
        left out. The garment stays spread, its wrinkles random: the paper's "randomly wrinkled"
        start.
      redraws: the most redraws of one push.

    Returns:
      ``(n,)`` steps taken per world (undone pushes included).
    """
    ids = np.arange(sim.nworld) if ids is None else np.asarray(ids, int)
    n = len(ids)
    seeds = np.arange(n) + seeds if np.isscalar(seeds) else np.asarray(seeds)
    rngs = [np.random.default_rng(int(s)) for s in seeds]
    sim.reset(ids)
    steps = np.zeros(n, np.int64)
    grid = None
    if max_fold is not None:
        from envs.flatness import flatness_measures
        from envs.metrics import CoverageGrid

        grid = CoverageGrid(sim.scene)
    for move in range(drops + pushes):
        drop = move < drops
        rows = np.arange(n)  # the worlds (rows of ids) this move is still drawn for
        for _ in range(redraws + 1):
            checked = grid is not None and not drop
            saved = sim.get_state(ids[rows]) if checked else None
            wp, durations = _move(sim, ids[rows], [rngs[i] for i in rows], drop)
            res = execute(
                sim,
                carry_schedule(wp, durations),
                ids[rows],
                grasp_radius=1.0,
                settle_steps=settle_steps,
                settle_speed=settle_speed,
            )
            steps[rows] += res["steps"]
            if not checked:
                break
            folded = flatness_measures(grid, sim.vertices(ids[rows]))["fold_deficit"] > max_fold
            if not folded.any():
                break
            sim.set_state(saved[folded], ids[rows][folded])  # undone: this push is not drawn
            rows = rows[folded]
    return steps


def _move(sim, ids, rngs, drop: bool):
    """One random move per world of ``ids`` (each drawing from its generator in ``rngs``): the
    ``(waypoints (n, 3, 3), durations (3,))`` of a lift-and-drop or a pinch-and-push."""
    n = len(ids)
    sc = sim.scene
    centre = sc.flat_positions[:, :2].mean(0)
    verts = sim.vertices(ids)
    vi = np.array([r.integers(sc.nvert) for r in rngs])
    grab = verts[np.arange(n), vi]
    if drop:  # lift, carry, (drop = release in the air)
        lift = np.array([r.uniform(0.08, 0.18) for r in rngs])
        carry = np.array([r.normal(0.0, 0.05, 2) for r in rngs])
        up = grab + np.c_[np.zeros((n, 2)), lift]
        over = up + np.c_[carry, np.zeros(n)]
        over[:, :2] = centre + np.clip(over[:, :2] - centre, -0.25, 0.25)
        return np.stack([grab, up, over], 1), np.array([0.0, 0.6, 0.4])
    # pinch and push along the table towards the garment's centre (plus noise)
    to_c = centre - grab[:, :2]
    dist = np.array([r.uniform(0.04, 0.10) for r in rngs])
    dirn = to_c / np.maximum(np.linalg.norm(to_c, axis=1, keepdims=True), 1e-6)
    dirn = dirn + np.array([r.normal(0, 0.3, 2) for r in rngs])
    dirn /= np.linalg.norm(dirn, axis=1, keepdims=True)
    low = grab.copy()
    low[:, 2] = sc.rest_z + 0.01
    end = low + np.c_[dirn * dist[:, None], np.zeros(n)]
    return np.stack([grab, low, end], 1), np.array([0.0, 0.05, 0.3])
