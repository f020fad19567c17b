"""One iteration's decision for a batch of running flattening episodes: end, pull a wrinkle, or
pull a raised edge.

The paper's rule: an episode ends ``flat`` where perception halts (every pull distance below the
halting distance) and ``cap`` at the iteration cap; else the largest wrinkle is pulled
(:func:`~jaxcloth.policy.flattening_step`, with its fallbacks), and where nothing is planable
the episode ends ``failed`` (its state, and so its perception, would repeat).

With outline pulls on (:mod:`jaxcloth.policy.outline`, beyond the paper), an outline pull
(:func:`~jaxcloth.policy.outline_step`) is tried first, below the cap, in three cases:

1. where perception halts: without a raised edge an arm can pull, the halt stands;
2. where the wrinkle pulls have stalled (:func:`~jaxcloth.policy.stalled`): without one, the
   wrinkle is pulled as before;
3. where no wrinkle pull is planable: without one, the episode fails.

An episode makes at most ``OutlineParams.max_pulls`` outline pulls in all.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxcloth.policy.actions import FlatteningStep, flattening_step, merge_steps, outline_step
from jaxcloth.policy.outline import OutlineParams, stalled

__all__ = ["IterationDecision", "decide_iteration", "NO_ACTION"]

#: the note of an episode that ends ``failed`` because no action is planable
NO_ACTION = "no planable flattening action (out of reach or off the table)"


@dataclasses.dataclass
class IterationDecision:
    """What :func:`decide_iteration` decided.

    Attributes:
      ended: world → ``(reason, note)`` for the episodes that end now without acting: reason
        ``"flat"``, ``"cap"`` or ``"failed"`` (note :data:`NO_ACTION`), note ``""`` otherwise.
      step: the :class:`~jaxcloth.policy.FlatteningStep` of the worlds that act (``outline``
        marks the outline pulls); its ``unplanable`` is empty (those worlds are in ``ended``).
    """

    ended: dict
    step: FlatteningStep


def decide_iteration(
    features,
    planner,
    worlds,
    *,
    iterations,
    max_iterations: int,
    outline: bool = False,
    outline_made=None,
    pull_history=None,
    arms: str = "dual",
    alternatives: int = 2,
    speed: float = 0.5,
    params: OutlineParams | None = None,
) -> IterationDecision:
    """Decide the batch rows ``worlds`` of one iteration (module docstring).

    Args:
      features: batched :class:`~jaxcloth.geometry.Features` (leading axis B).
      planner: a :class:`~jaxcloth.policy.Planner`.
      worlds: ``(n,)`` the batch rows of the running episodes.
      iterations: ``(n,)`` actions each has made.
      max_iterations: the iteration cap.
      outline: whether outline pulls are made.
      outline_made: ``(n,)`` outline pulls each has made (default none).
      pull_history: ``n`` sequences, each episode's largest perceived pull distance (m) at its
        wrinkle pulls since its last outline pull (the :func:`~jaxcloth.policy.stalled` history;
        default empty).
      arms, alternatives, speed: as :func:`~jaxcloth.policy.flattening_step`'s.
      params: :class:`OutlineParams`.
    """
    p = params or OutlineParams()
    worlds = np.asarray(worlds, int)
    n = len(worlds)
    its = np.asarray(iterations, int)
    made = np.zeros(n, int) if outline_made is None else np.asarray(outline_made, int)
    history = [()] * n if pull_history is None else list(pull_history)
    if its.shape != (n,) or made.shape != (n,) or len(history) != n:
        raise ValueError(
            f"iterations, outline_made and pull_history need one entry per world ({n}), got "
            f"{its.shape}, {made.shape} and {len(history)}"
        )
    halt = np.asarray(features.halt)
    max_pull = np.asarray(features.max_pull)
    count = dict(zip(worlds.tolist(), made.tolist()))
    ended, halted, stall, pending = {}, [], [], []
    for w, it, hist in zip(worlds.tolist(), its.tolist(), history):
        below = outline and it < max_iterations
        if halt[w] and below:
            halted.append(w)
        elif halt[w]:
            ended[w] = ("flat", "")
        elif it >= max_iterations:
            ended[w] = ("cap", "")
        elif below and stalled(hist, max_pull[w], p):
            stall.append(w)
        else:
            pending.append(w)

    def edge_pulls(rows):
        rows = np.asarray(rows, int)
        pulls = outline_step(
            features, planner, rows, arms=arms, speed=speed, params=p, made=[count[w] for w in rows.tolist()]
        )
        return pulls, set(pulls.unplanable.tolist())

    steps = []
    tried = halted + stall
    if tried:
        pulls, none = edge_pulls(tried)
        steps.append(pulls)
        ended.update({w: ("flat", "") for w in halted if w in none})  # the halt stands
        pending += [w for w in stall if w in none]  # the wrinkle is pulled as before
    wrinkle = flattening_step(
        features, planner, np.array(sorted(pending), int), arms=arms, alternatives=alternatives, speed=speed
    )
    steps.append(wrinkle)
    # no wrinkle pull planable: a raised edge, unless this world's was tried above, or it fails
    stuck = [w for w in wrinkle.unplanable.tolist() if w not in stall]
    none = set(stuck)
    if outline and stuck:
        pulls, none = edge_pulls(stuck)
        steps.append(pulls)
    ended.update({w: ("failed", NO_ACTION) for w in wrinkle.unplanable.tolist() if w in none or w in stall})
    step = merge_steps(*steps, speed=speed)
    return IterationDecision(ended=ended, step=dataclasses.replace(step, unplanable=np.zeros(0, int)))
