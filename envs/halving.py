"""Successive halving over paired seeds: the tuner's optimiser, in NumPy, for any
``evaluate(values, seeds)`` (:mod:`envs.tune` runs it on flattening episodes):

1. ``candidates`` points are drawn in the parameter box with :mod:`scipy.stats.qmc` (a scrambled
   Sobol sequence, or a Latin hypercube), from ``seed``;
2. every round, each surviving candidate and the **baseline** (the paper's defaults, unless
   given) run on the round's new seeds, so each candidate is judged on its **paired
   differences** from the baseline, seed by seed;
3. with ``proposals=True`` (the default), from the second round on one more candidate joins:
   the minimiser in the box of a response surface (a separable quadratic, weighted least squares)
   fitted to every feasible candidate's paired difference so far (:func:`propose`). A fixed
   draw of a few points misses an optimum between them or at the box's edge (where a trend
   still falls); the surface, fitted across all candidates, points at it. A proposal on a
   candidate already run (within :data:`PROPOSAL_RESOLUTION`) that an earlier round dropped
   revives it instead: it rejoins with its seeds so far and runs the round's new ones (a
   candidate dropped by the noise of a few seeds, which the surface of all the evidence still
   prefers, gets the seeds to show it);
4. the best ``1/eta`` of the candidates by the objective survive, ranked by the mean paired
   difference over the seeds that all of the round's candidates ran (every seed so far when
   none joined late; the round's new seeds when a proposal did). A late entrant so meets the
   others on the same seeds, and not their longer histories, whose first seeds are the ones
   the survivors were chosen on: their means there are optimistic (the winner's curse).
   Feasibility (the coverage constraint) uses all of a candidate's seeds. The next round adds
   ``eta`` times as many new seeds, until one candidate is left. The seeds per round are sized
   so that all rounds (the baseline's episodes included) spend the ``budget``; what rounding,
   or a proposal that falls on a candidate still running, leaves is spent on more seeds in the
   last round.

A proposal joins late: its reported score and paired difference cover fewer seeds than the
candidates it competes with.

**Objectives** (lower is better; ``OBJECTIVES``):

* ``"rni"`` (default): the mean RNI, at a final coverage no lower than the baseline's on the
  same seeds (mean final coverage ≥ the baseline's − ``coverage_tolerance``, 0.005). A candidate
  that misses the coverage ranks after every one that meets it (by its shortfall);
* ``"rni_any"``: the mean RNI, whatever the coverage;
* ``"coverage"``: the mean final coverage, negated (most coverage first);
* ``"true_flat_actions"``: the mean number of actions until the cloth was first truly flat
  (:mod:`envs.flatness`), an episode that never was counting as its iteration cap;
* ``"true_deficit@K"`` (any ``K`` ≥ 0, e.g. ``"true_deficit@6"``): the mean wrinkle + fold
  deficit after ``K`` actions (an episode that ended sooner keeps its final cloth). Neither truth
  objective depends on when perception halts.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

__all__ = ["OBJECTIVES", "objective_values", "draw_candidates", "halving_plan", "successive_halving",
           "propose", "bootstrap_ci", "PROPOSAL_RESOLUTION"]  # fmt: skip


def _rni(m):
    return np.asarray(m["rni"], float)


#: objective name → per-seed values to minimise (from per-seed metrics) and whether the coverage
#: constraint applies
OBJECTIVES: dict[str, tuple[Callable, bool]] = {
    "rni": (_rni, True),
    "rni_any": (_rni, False),
    "coverage": (lambda m: -np.asarray(m["final_coverage"], float), False),
    "true_flat_actions": (lambda m: np.asarray(m["true_flat_actions"], float), False),
}


def objective_values(name: str) -> tuple[Callable, bool]:
    """The per-seed values and coverage constraint of the objective ``name`` (module docstring):
    a key of :data:`OBJECTIVES` or ``"true_deficit@K"``. The per-seed metrics have ``rni``,
    ``final_coverage``, ``true_flat_actions`` and ``shape_deficits`` ``(seeds, K_max + 1)``, the
    wrinkle + fold deficit after 0, 1, … actions."""
    if name in OBJECTIVES:
        return OBJECTIVES[name]
    head, _, k = str(name).partition("@")
    if head == "true_deficit" and k.isdigit():

        def after_k(m, k=int(k)):
            d = np.asarray(m["shape_deficits"], float)
            return d[:, min(k, d.shape[1] - 1)]

        return after_k, False
    raise ValueError(f"objective must be one of {sorted(OBJECTIVES)} or true_deficit@K, got {name!r}")


def draw_candidates(ranges, n: int, seed: int, method: str = "sobol") -> np.ndarray:
    """``(n, d)`` points in the box ``ranges`` (``d`` pairs ``(low, high)``), from a scrambled
    Sobol sequence or a Latin hypercube (:mod:`scipy.stats.qmc`) seeded by ``seed``."""
    import warnings

    from scipy.stats import qmc

    ranges = np.asarray(ranges, float).reshape(-1, 2)
    if np.any(ranges[:, 1] <= ranges[:, 0]):
        raise ValueError(f"every range must have low < high, got {ranges.tolist()}")
    d = len(ranges)
    if method == "sobol":
        sampler = qmc.Sobol(d, scramble=True, seed=seed)
        with warnings.catch_warnings():  # n need not be a power of 2 (balance is then approximate)
            warnings.simplefilter("ignore", UserWarning)
            unit = sampler.random(n)
    elif method == "lhs":
        unit = qmc.LatinHypercube(d, seed=seed).random(n)
    else:
        raise ValueError(f"method must be 'sobol' or 'lhs', got {method!r}")
    return qmc.scale(unit, ranges[:, 0], ranges[:, 1])


def halving_plan(
    candidates: int, eta: int, budget: int, proposals: bool = False
) -> tuple[list[int], list[int]]:
    """``(survivors per round, new seeds per round)``: round ``r`` runs ``⌈candidates / eta^r⌉``
    candidates (until one is left; plus one proposed candidate from round 1 on if ``proposals``)
    and the baseline on ``m·eta^r`` new seeds, with ``m`` the largest that keeps all rounds within
    ``budget`` episodes; the rest of the budget goes to more seeds in the last round. Raises
    ``ValueError`` if the budget cannot give every round one seed per ``eta^r``."""
    if candidates < 2 or eta < 2:
        raise ValueError(f"need candidates >= 2 and eta >= 2, got {candidates}, {eta}")
    n = [candidates]
    while n[-1] > 1:
        n.append(max(1, math.ceil(n[-1] / eta)))
    runs = [k + 1 + (1 if proposals and r > 0 else 0) for r, k in enumerate(n)]  # baseline included
    weight = sum(k * eta**r for r, k in enumerate(runs))
    m = budget // weight
    if m < 1:
        raise ValueError(
            f"a budget of {budget} episodes is too small for {candidates} candidates halved by {eta}: "
            f"it needs at least {weight} (fewer candidates need less)"
        )
    seeds = [m * eta**r for r in range(len(n))]
    seeds[-1] += (budget - m * weight) // runs[-1]
    return n, seeds


def bootstrap_ci(diffs: np.ndarray, seed: int, n: int = 4000, level: float = 0.95) -> tuple[float, float]:
    """The ``level`` percentile-bootstrap interval of the mean of ``diffs`` (resampled seeds)."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(diffs), (n, len(diffs)))
    means = diffs[idx].mean(1)
    a = (1 - level) / 2
    return float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


#: a proposal closer than this to a candidate already run (in every coordinate, as a fraction of
#: the range) is not run again
PROPOSAL_RESOLUTION = 0.02


def propose(units: np.ndarray, scores: np.ndarray, weights: np.ndarray) -> np.ndarray | None:
    """The minimiser in the unit box of a response surface fitted to candidates' scores.

    Args:
      units: ``(n, d)`` candidates in the unit box (each range mapped to [0, 1]).
      scores: ``(n,)`` their paired differences from the baseline (lower is better).
      weights: ``(n,)`` the seeds behind each score (a mean of ``k`` seeds weighs ``k``).

    Returns:
      ``(d,)`` in [0, 1]: the minimiser of the weighted least-squares surface
      ``a + Σ b_i u_i + Σ c_i u_i²`` (separable quadratic; linear where ``n < 2d + 2``, so that
      the fit keeps a residual) over the box. Each coordinate is minimised on its own: at
      ``−b_i / 2c_i`` clipped to [0, 1] where the surface curves up, else at the better end (a
      trend that still falls at the range's edge proposes the edge). ``None`` if ``n < d + 2``.
    """
    units = np.asarray(units, float)
    n, d = units.shape
    if n < d + 2:
        return None
    quadratic = n >= 2 * d + 2
    cols = [np.ones(n), *units.T] + ([*(units**2).T] if quadratic else [])
    a = np.stack(cols, 1) * np.sqrt(weights)[:, None]
    coef = np.linalg.lstsq(a, np.asarray(scores, float) * np.sqrt(weights), rcond=None)[0]
    b = coef[1 : 1 + d]
    c = coef[1 + d :] if quadratic else np.zeros(d)
    best = np.where(b + c < 0, 1.0, 0.0)  # the better end: f(1) - f(0) = b + c
    bowl = c > 0
    best[bowl] = np.clip(-b[bowl] / (2 * c[bowl]), 0.0, 1.0)
    return best


def successive_halving(
    evaluate,
    names,
    ranges,
    budget: int,
    *,
    baseline=None,
    objective: str = "rni",
    candidates: int = 8,
    eta: int = 2,
    seed: int = 0,
    first_seed: int = 0,
    method: str = "sobol",
    proposals: bool = True,
    coverage_tolerance: float = 0.005,
    on_round=None,
) -> dict:
    """Successive halving over paired seeds (module docstring).

    Args:
      evaluate: ``evaluate(values, seeds) -> list of metrics``: for each value tuple (one number
        per name) a dict of per-seed arrays (``"rni"``, ``"final_coverage"``, in ``seeds`` order).
      names: the parameters' names; ranges: their ``(low, high)`` boxes.
      budget: episodes to spend in all (the baseline's included).
      baseline: the reference values (one per name); the objective's coverage constraint and
        the reported difference are against it.
      objective: a key of :data:`OBJECTIVES` or ``"true_deficit@K"`` (:func:`objective_values`).
      candidates, eta: points drawn, and the survivors' fraction ``1/eta`` per round.
      seed: seed of the draw and of the bootstrap; first_seed: the episodes use seeds
        ``first_seed, first_seed + 1, …`` (round by round).
      proposals: from the second round on, one more candidate per round: the minimiser of a
        response surface fitted to every feasible candidate's paired difference so far
        (:func:`propose`). It joins on the round's new seeds and is judged, like every candidate,
        by its paired difference from the baseline on the seeds it ran (or revives a dropped
        candidate it falls on). This reaches optima between the drawn points, and at the box's
        edge, which a fixed draw misses. False: the drawn candidates only.
      on_round: called with the result so far after every round (to write it as it goes).

    Returns:
      ``{"names", "baseline", "objective", "rounds": [...], "best": {...}, "episodes"}``: each
      round's seeds, candidates (``proposed`` marks the surface's; ``shared_difference``, the
      ranking's paired difference over the ``shared_seeds`` all of them ran), scores, coverage,
      feasibility and survivors; the best values, their score, the mean paired difference from the baseline
      (candidate − baseline) over every seed they ran, its 95 % bootstrap interval, and the
      episodes used.
    """
    names = list(names)
    ranges = np.asarray(ranges, float).reshape(-1, 2)
    if len(ranges) != len(names):
        raise ValueError(f"{len(names)} names but {len(ranges)} ranges")
    if baseline is None or len(baseline) != len(names):
        raise ValueError("give the baseline's values, one per name")
    per_seed, constrained = objective_values(objective)
    survivors, seeds_per_round = halving_plan(candidates, eta, budget, proposals)
    lo_, span = ranges[:, 0], ranges[:, 1] - ranges[:, 0]
    points = [tuple(float(x) for x in p) for p in draw_candidates(ranges, candidates, seed, method)]
    proposed: set[int] = set()
    revived: set[int] = set()
    base = tuple(float(x) for x in baseline)
    history: dict = {}  # value tuple -> {seed: (objective, coverage)}
    alive = list(range(candidates))
    rounds, used, next_seed, all_seeds = [], 0, int(first_seed), []
    result: dict = {}
    rows_by: dict = {}

    def paired(v):
        h, b = history[v], history[base]
        s = sorted(h)
        diff = np.array([h[k][0] - b[k][0] for k in s])
        obj = np.array([h[k][0] for k in s])
        return diff, obj, float(np.mean([h[k][1] for k in s])), float(np.mean([b[k][1] for k in s]))

    for r, m in enumerate(seeds_per_round):
        if proposals and r > 0:
            fit = [i for i in rows_by if rows_by[i]["feasible"]]
            u = propose(
                (np.array([points[i] for i in fit]) - lo_) / span,
                np.array([rows_by[i]["paired_difference"] for i in fit]),
                np.array([rows_by[i]["seeds"] for i in fit], float),
            ) if fit else None  # fmt: skip
            if u is not None:
                run = np.array(points) if points else np.zeros((0, len(names)))
                near = np.flatnonzero(np.all(np.abs((run - lo_) / span - u) < PROPOSAL_RESOLUTION, 1))
                if len(near) == 0:  # a new point
                    points.append(tuple(float(x) for x in lo_ + u * span))
                    proposed.add(len(points) - 1)
                    alive.append(len(points) - 1)
                elif int(near[0]) not in alive:  # the surface points again at one dropped earlier
                    alive.append(int(near[0]))
                    revived.add(int(near[0]))
        values = list(dict.fromkeys([points[i] for i in alive] + [base]))
        last = r + 1 == len(seeds_per_round)
        if last:  # what the plan or a skipped proposal left goes to the last round
            m = max(m, (budget - used) // len(values))
        seeds = list(range(next_seed, next_seed + m))
        next_seed += m
        all_seeds += seeds
        metrics = evaluate(values, seeds)
        used += len(values) * len(seeds)
        for v, met in zip(values, metrics):
            h = history.setdefault(v, {})
            for s, o, c in zip(seeds, per_seed(met), np.asarray(met["final_coverage"], float)):
                h[s] = (float(o), float(c))
        b_obj = np.array([history[base][s][0] for s in sorted(history[base])])
        b_cov = float(np.mean([history[base][s][1] for s in history[base]]))
        rows = []
        for i in alive:
            diff, obj, cov, bcov = paired(points[i])
            short = max(0.0, bcov - coverage_tolerance - cov) if constrained else 0.0
            rows.append(
                dict(
                    index=i,
                    values=list(points[i]),
                    proposed=i in proposed,
                    revived=i in revived,
                    seeds=len(obj),
                    score=float(obj.mean()),
                    paired_difference=float(diff.mean()),
                    final_coverage=cov,
                    feasible=short == 0.0,
                    shortfall=short,
                )  # fmt: skip
            )
            rows_by[i] = rows[-1]
        # ranked on the seeds every one of them ran: a candidate that joined late (a proposal)
        # is compared with the others on the same seeds, not with their longer histories,
        # whose first seeds are those the survivors were chosen on (their means there are
        # optimistic: the winner's curse)
        shared = sorted(set.intersection(*(set(history[points[row["index"]]]) for row in rows)))
        for row in rows:
            h, b = history[points[row["index"]]], history[base]
            row["shared_seeds"] = len(shared)
            row["shared_difference"] = float(np.mean([h[k][0] - b[k][0] for k in shared]))
        order = sorted(
            rows, key=lambda row: (not row["feasible"], row["shortfall"], row["shared_difference"])
        )
        keep = [row["index"] for row in order[: survivors[r + 1]]] if not last else [order[0]["index"]]
        rounds.append(
            dict(
                round=r,
                seeds=seeds,
                candidates=rows,
                baseline_score=float(b_obj.mean()),
                baseline_coverage=b_cov,
                survivors=keep,
            )  # fmt: skip
        )
        alive = list(keep)  # (a proposal joins alive, not the round's record)
        best = points[alive[0]]
        diffs, obj, cov, bcov = paired(best)
        lo, hi = bootstrap_ci(diffs, seed)
        result = {
            "names": names,
            "ranges": ranges.tolist(),
            "baseline": list(base),
            "objective": objective,
            "coverage_tolerance": coverage_tolerance,
            "candidates": candidates,
            "eta": eta,
            "proposals": proposals,
            "budget": budget,
            "rounds": rounds,
            "best": {
                "values": dict(zip(names, best)),
                "proposed": alive[0] in proposed,
                "score": float(obj.mean()),
                "final_coverage": cov,
                "baseline_score": float(np.mean([history[base][s][0] for s in history[best]])),
                "baseline_coverage": bcov,
                "paired_difference": float(diffs.mean()),
                "paired_difference_ci95": [lo, hi],
                "seeds": len(diffs),
            },
            "episodes": used,
            "done": last,
        }
        if on_round is not None:
            on_round(result)
    return result
