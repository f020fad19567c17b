"""Grasping strategies (paper §V-A): which candidate, which arm, which poses.

Two rankings of the grasp candidates: **height priority** (the highest point above the table:
least motion) and **flatness priority** (the largest triplet ``h / w``: the region most likely to
fit the gripper). The strategies alternate between attempts (flatness first, as in the paper's
grasping experiment). For a candidate the gripper comes down along ``−normal`` with its jaws on
the candidate's rotation axis: a before-grasp pose ``approach`` above the point and the grasping
pose at it. Candidates are tried in rank order until one is planable for the arm on its side
(the left arm ``r2`` for points at world x > 0), then the other arm.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxcloth.policy.poses import grasp_poses

__all__ = ["STRATEGIES", "strategy_for_attempt", "ranked_candidates", "GraspPlan", "plan_grasp"]

STRATEGIES = ("flatness", "height")


def strategy_for_attempt(attempt: int) -> str:
    """``"flatness"`` on even attempts (0, 2, …), ``"height"`` on odd ones."""
    return STRATEGIES[attempt % 2]


def ranked_candidates(candidates, strategy: str) -> np.ndarray:
    """Valid candidate indices of one frame's :class:`~jaxcloth.geometry.GraspCandidates`, best
    first, by ``"height"`` or ``"flatness"`` priority."""
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    n = int(np.asarray(candidates.n_valid))
    order = np.asarray(candidates.by_height if strategy == "height" else candidates.by_flatness)
    return order[:n]


@dataclasses.dataclass
class GraspPlan:
    """A planned grasp: ``ok``; ``candidate`` index; ``arm`` (0 r1, 1 r2); ``poses`` (2, 4, 4)
    before-grasp and grasping TCP poses; ``q`` (6,) IK at the grasping pose; ``tried`` how many
    candidates were tried; ``strategy``."""

    ok: bool
    candidate: int
    arm: int
    poses: np.ndarray
    q: np.ndarray
    tried: int
    strategy: str


def plan_grasp(
    planner, candidates, attempt: int = 0, *, max_candidates: int = 20, approach: float = 0.10, exclude=()
) -> GraspPlan:
    """Plan a grasp for one frame's candidates on attempt ``attempt`` (see the module docstring).

    Args:
      planner: a :class:`~jaxcloth.policy.planning.Planner`.
      candidates: one frame's :class:`~jaxcloth.geometry.GraspCandidates`.
      attempt: attempt number (sets the strategy).
      max_candidates: at most this many candidates are tried.
      approach: height of the before-grasp pose above the point, m.
      exclude: candidate indices not to try again (earlier failed attempts).
    """
    strategy = strategy_for_attempt(attempt)
    order = [int(i) for i in ranked_candidates(candidates, strategy) if int(i) not in set(exclude)]
    order = order[:max_candidates]
    empty = GraspPlan(False, -1, -1, np.full((2, 4, 4), np.nan), np.full(6, np.nan), len(order), strategy)
    if not order:
        return empty
    pts = np.asarray(candidates.point, float)[order]
    nrm = np.asarray(candidates.normal, float)[order]
    axis = np.asarray(candidates.axis_world, float)[order]
    P = grasp_poses(pts, nrm, axis, approach=approach)  # (m, 2, 4, 4)
    m = len(order)
    side = (pts[:, 0] > 0).astype(int)
    # both arms' before-grasp and grasping poses in one solve of the planner's core; the path
    # from home to the grasping pose, the other arm at home, must be free
    results = {}
    for arm_index, (q, ok) in enumerate(planner.reach([(0, P), (1, P)])):
        ok = ok.all(1)
        free = np.zeros(m, bool)
        free[ok] = planner.alone_free(arm_index, q[ok, 1])
        results[arm_index] = (ok & free, q)
    for r in range(m):
        for arm_index in (side[r], 1 - side[r]):
            good, q = results[arm_index]
            if good[r]:
                return GraspPlan(True, order[r], int(arm_index), P[r], q[r, 1], r + 1, strategy)
    return empty
