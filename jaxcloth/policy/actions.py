"""One flattening decision for a batch of worlds: which wrinkle, which side, which arms, which motion.

:func:`flattening_step` turns a batch of perceived :class:`~jaxcloth.geometry.Features` into
actions, the paper's greedy rule with the fallbacks a planner needs:

1. the largest wrinkle (volume rank 0), pulled towards its nearer garment contour
   (:func:`~jaxcloth.policy.plan_flattening`);
2. where no arm can act on it (Algorithm 2 and the single-arm fallback both fail, or its pull
   would end off the table: :meth:`~jaxcloth.policy.Planner.plan`), the same wrinkle from its
   other side;
3. then the next-largest wrinkles, each from both sides, up to ``alternatives`` more;
4. where every one of those pulls would end off the table, the largest wrinkle from its nearer
   side, pulled only as far as the table allows (:meth:`~jaxcloth.policy.Planner.table_reach`);
5. a world where nothing is planable is reported as such (its state, and so its next
   perception, would repeat: the episode cannot go on).

:func:`outline_step` plans the optional outline pulls of :mod:`jaxcloth.policy.outline` (a raised
or curled edge; beyond the paper; :func:`~jaxcloth.policy.decide_iteration` says where they are
tried), and :func:`merge_steps` joins the steps of one iteration.

The planned seven poses become a :class:`~jaxcloth.policy.Schedule`
(:func:`~jaxcloth.policy.flattening_schedule`) that any executor runs.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from jaxcloth.policy.flatten import FlattenParams, plan_flattening
from jaxcloth.policy.outline import OutlineParams, outline_peaks, outline_plans
from jaxcloth.policy.schedule import Schedule, flattening_schedule

__all__ = ["FlatteningStep", "flattening_step", "outline_step", "merge_steps"]


@dataclasses.dataclass
class FlatteningStep:
    """The actions of one flattening iteration.

    Attributes:
      worlds: ``(k,)`` the batch rows that act, ascending.
      schedule: their :class:`Schedule` (row ``i`` for ``worlds[i]``).
      poses: ``(k, 2, 7, 4, 4)`` the planned seven TCP poses per arm (NaN where unused).
      arms: ``(k, 2)`` bool, the arms used (0 right r1, 1 left r2).
      dual_success: ``(k,)`` Algorithm 2 planned both arms (the paper's dual-arm success).
      choice: ``(k, 2)`` the wrinkle's volume rank and whether it was pulled from its far side.
      shortened: ``(k,)`` bool, the pull was shortened to end on the table (step 4 of the module
        docstring).
      unplanable: ``(u,)`` rows asked for where no action is planable.
      outline: ``(k,)`` bool, an outline pull (:func:`outline_step`; ``choice`` is then ``(-1, 0)``).
    """

    worlds: np.ndarray
    schedule: Schedule
    poses: np.ndarray
    arms: np.ndarray
    dual_success: np.ndarray
    choice: np.ndarray
    unplanable: np.ndarray
    shortened: np.ndarray
    outline: np.ndarray


def flattening_step(
    features,
    planner,
    worlds,
    *,
    arms: str = "dual",
    alternatives: int = 2,
    speed: float = 0.5,
    lift_time: float = 0.1,
    params: FlattenParams | None = None,
) -> FlatteningStep:
    """Plan the flattening actions of the batch rows ``worlds`` (module docstring).

    Args:
      features: batched :class:`~jaxcloth.geometry.Features` (leading axis B).
      planner: a :class:`~jaxcloth.policy.Planner`.
      worlds: ``(n,)`` the rows to plan for (those still running and not halted).
      arms: ``"dual"`` or ``"single"``.
      alternatives: next-largest wrinkles tried after the largest.
      speed: pull speed, m/s; lift_time: seconds to put the edge down.
      params: :class:`~jaxcloth.policy.FlattenParams`.
    """
    if alternatives < 0:
        raise ValueError(f"alternatives must be >= 0, got {alternatives}")
    pending = np.asarray(worlds, int)
    rows, poses, used, dual, choice, short = [], [], [], [], [], []
    off_table = np.ones(len(pending), bool)  # every pull tried so far would end off the table
    tries = [(r, f, False) for r in range(alternatives + 1) for f in (False, True)] + [(0, False, True)]
    for rank, flip, shorten in tries:
        if not len(pending):
            break
        sel = np.flatnonzero(off_table) if shorten else np.arange(len(pending))
        if not len(sel):
            continue
        these = pending[sel]
        plans = jax.tree.map(np.asarray, plan_flattening(features, params, rank=rank, flip=flip))
        mine = jax.tree.map(lambda x, a=these: x[a], plans)
        if shorten:
            reach = planner.table_reach(mine, arms=arms)  # ≤ 0: a grasp point is off the table: refused
            d = np.where(reach > 0, np.minimum(mine.distance, reach), mine.distance)
            mine = dataclasses.replace(mine, distance=d.astype(np.float32))
        else:
            off_table &= ~planner.on_table(mine, arms=arms)
        act = planner.plan(mine, arms=arms)
        doing = act.mode > 0
        rows.append(these[doing])
        poses.append(act.poses[doing])
        used.append(act.arms[doing])
        dual.append(act.dual_success[doing])
        choice.append(np.tile([rank, int(flip)], (int(doing.sum()), 1)))
        short.append(np.full(int(doing.sum()), shorten))
        keep = np.ones(len(pending), bool)
        keep[sel[doing]] = False
        pending, off_table = pending[keep], off_table[keep]
    if rows:
        rows = np.concatenate(rows)
        order = np.argsort(rows, kind="stable")
        rows = rows[order]
        parts = (poses, used, dual, choice, short)
        poses, used, dual, choice, short = (np.concatenate(x)[order] for x in parts)
    else:
        rows = np.zeros(0, int)
        poses = np.zeros((0, 2, 7, 4, 4))
        used = np.zeros((0, 2), bool)
        dual = np.zeros(0, bool)
        choice = np.zeros((0, 2), int)
        short = np.zeros(0, bool)
    return FlatteningStep(
        worlds=rows,
        schedule=flattening_schedule(poses, used, speed=speed, lift_time=lift_time),
        poses=poses,
        arms=used,
        dual_success=dual,
        choice=choice,
        unplanable=pending,
        shortened=short,
        outline=np.zeros(len(rows), bool),
    )


def outline_step(
    features,
    planner,
    worlds,
    *,
    arms: str = "dual",
    speed: float = 0.5,
    lift_time: float = 0.1,
    params: OutlineParams | None = None,
    made=None,
) -> FlatteningStep:
    """Plan outline pulls (:mod:`jaxcloth.policy.outline`) for the batch rows ``worlds`` (those
    :func:`~jaxcloth.policy.decide_iteration` tries them for): a world that has made
    ``params.max_pulls`` of them already
    (``made``: ``(n,)`` counts, default none), has no raised edge, or whose pull no arm can make
    or would end off the table, is in ``unplanable``. Other arguments as :func:`flattening_step`'s."""
    p = params or OutlineParams()
    worlds = np.asarray(worlds, int)
    made = np.zeros(len(worlds), int) if made is None else np.asarray(made, int)
    if made.shape != worlds.shape:
        raise ValueError(f"made must have one count per world {worlds.shape}, got shape {made.shape}")
    doing = np.zeros(len(worlds), bool)
    may = np.flatnonzero(made < p.max_pulls)
    if len(may):
        act = planner.plan(outline_plans(outline_peaks(features, worlds[may], p), p), arms=arms)
        doing[may[act.mode > 0]] = True
    k = int(doing.sum())
    poses = act.poses[act.mode > 0] if k else np.zeros((0, 2, 7, 4, 4))
    used = act.arms[act.mode > 0] if k else np.zeros((0, 2), bool)
    return FlatteningStep(
        worlds=worlds[doing],
        schedule=flattening_schedule(poses, used, speed=speed, lift_time=lift_time),
        poses=poses,
        arms=used,
        dual_success=np.zeros(k, bool),
        choice=np.tile([-1, 0], (k, 1)),
        unplanable=worlds[~doing],
        shortened=np.zeros(k, bool),
        outline=np.ones(k, bool),
    )


def merge_steps(*steps: FlatteningStep, speed: float = 0.5, lift_time: float = 0.1) -> FlatteningStep:
    """The actions of the steps of one iteration, over disjoint worlds, as one step (rows
    ascending, one schedule; ``speed`` and ``lift_time`` as they were planned with)."""
    if not steps:
        raise ValueError("merge_steps needs at least one step")
    rows = np.concatenate([s.worlds for s in steps])
    order = np.argsort(rows, kind="stable")

    def cat(name):
        return np.concatenate([getattr(s, name) for s in steps])[order]

    poses, used = cat("poses"), cat("arms")
    return FlatteningStep(
        worlds=rows[order],
        schedule=flattening_schedule(poses, used, speed=speed, lift_time=lift_time),
        poses=poses,
        arms=used,
        dual_success=cat("dual_success"),
        choice=cat("choice"),
        unplanable=np.sort(np.concatenate([s.unplanable for s in steps])),
        shortened=cat("shortened"),
        outline=cat("outline"),
    )
