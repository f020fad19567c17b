"""Tuning perception parameters over paired seeds by successive halving (``jaxcloth tune``).

:func:`successive_halving` is the optimiser, in numpy, for any ``evaluate(values, seeds)``:

1. ``candidates`` points are drawn in the parameter box with :mod:`scipy.stats.qmc` (a scrambled
   Sobol sequence, or a Latin hypercube), from ``seed``;
2. every round, each surviving candidate and the **baseline** (the paper's defaults, unless
   given) run on the round's new seeds; all of them have run on the same seeds so far, so each
   candidate is judged on its **paired differences** from the baseline, seed by seed;
3. the best ``1/eta`` of the candidates by the objective survive; the next round adds ``eta``
   times as many new seeds, until one candidate is left. The seeds per round are sized so that
   all rounds (the baseline's episodes included) spend the ``budget``; what rounding leaves is
   spent on more seeds for the last survivor.

**Objectives** (lower is better; ``OBJECTIVES``):

* ``"rni"`` (default): the mean RNI, at a final coverage no lower than the baseline's on the
  same seeds (mean final coverage ≥ the baseline's − ``coverage_tolerance``, 0.005). A candidate
  that misses the coverage ranks after every one that meets it (by its shortfall);
* ``"rni_any"``: the mean RNI, whatever the coverage;
* ``"coverage"``: the mean final coverage, negated (most coverage first).

:func:`tune_episodes` runs it on flattening episodes: the candidates of a round are one
multi-parameter sweep (``EpisodeConfig.sweep = "a,b"``), so they share batches and one compiled
perception, on any executor, from a bank of starts if given; every episode is an ordinary
record (carrying its parameter values) in ``out_dir``, so a rerun resumes. ``out_dir/tune.json``
holds every round (candidates, scores, survivors), the best setting, its paired difference from
the baseline with a bootstrap confidence interval, and the episodes used; ``out_dir/tune.png``
plots the rounds.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = [
    "OBJECTIVES",
    "draw_candidates",
    "halving_plan",
    "successive_halving",
    "tune_episodes",
    "plot_tune",
]


def _rni(m):
    return np.asarray(m["rni"], float)


#: objective name → per-seed values to minimise (from per-seed metrics) and whether the coverage
#: constraint applies
OBJECTIVES: dict[str, tuple[Callable, bool]] = {
    "rni": (_rni, True),
    "rni_any": (_rni, False),
    "coverage": (lambda m: -np.asarray(m["final_coverage"], float), False),
}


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


def halving_plan(candidates: int, eta: int, budget: int) -> tuple[list[int], list[int]]:
    """``(survivors per round, new seeds per round)``: round ``r`` runs ``⌈candidates / eta^r⌉``
    candidates (until one is left) and the baseline on ``m·eta^r`` new seeds, with ``m`` the
    largest that keeps all rounds within ``budget`` episodes; the rest of the budget goes to
    more seeds in the last round. Raises ``ValueError`` if the budget cannot give every round
    one seed per ``eta^r``."""
    if candidates < 2 or eta < 2:
        raise ValueError(f"need candidates >= 2 and eta >= 2, got {candidates}, {eta}")
    n = [candidates]
    while n[-1] > 1:
        n.append(max(1, math.ceil(n[-1] / eta)))
    weight = sum((k + 1) * eta**r for r, k in enumerate(n))
    m = budget // weight
    if m < 1:
        raise ValueError(
            f"a budget of {budget} episodes is too small for {candidates} candidates halved by {eta}: "
            f"it needs at least {weight} (fewer candidates need less)"
        )
    seeds = [m * eta**r for r in range(len(n))]
    seeds[-1] += (budget - m * weight) // (n[-1] + 1)
    return n, seeds


def bootstrap_ci(diffs: np.ndarray, seed: int, n: int = 4000, level: float = 0.95) -> tuple[float, float]:
    """The ``level`` percentile-bootstrap interval of the mean of ``diffs`` (resampled seeds)."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(diffs), (n, len(diffs)))
    means = diffs[idx].mean(1)
    a = (1 - level) / 2
    return float(np.quantile(means, a)), float(np.quantile(means, 1 - a))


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
      objective: a key of :data:`OBJECTIVES`.
      candidates, eta: points drawn, and the survivors' fraction ``1/eta`` per round.
      seed: seed of the draw and of the bootstrap; first_seed: the episodes use seeds
        ``first_seed, first_seed + 1, …`` (round by round).
      on_round: called with the result so far after every round (to write it as it goes).

    Returns:
      ``{"names", "baseline", "objective", "rounds": [...], "best": {...}, "episodes"}``: each
      round's seeds, candidates, scores, coverage, feasibility and survivors; the best values,
      their score, the mean paired difference from the baseline (candidate − baseline) over every
      seed they ran, its 95 % bootstrap interval, and the episodes used.
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"objective must be one of {sorted(OBJECTIVES)}, got {objective!r}")
    names = list(names)
    ranges = np.asarray(ranges, float).reshape(-1, 2)
    if len(ranges) != len(names):
        raise ValueError(f"{len(names)} names but {len(ranges)} ranges")
    if baseline is None or len(baseline) != len(names):
        raise ValueError("give the baseline's values, one per name")
    per_seed, constrained = OBJECTIVES[objective]
    survivors, seeds_per_round = halving_plan(candidates, eta, budget)
    points = [tuple(float(x) for x in p) for p in draw_candidates(ranges, candidates, seed, method)]
    base = tuple(float(x) for x in baseline)
    history: dict = {}  # value tuple -> {"objective": [...], "coverage": [...]} over seeds so far
    alive = list(range(candidates))
    rounds, used, next_seed, all_seeds = [], 0, int(first_seed), []
    result: dict = {}
    for r, m in enumerate(seeds_per_round):
        seeds = list(range(next_seed, next_seed + m))
        next_seed += m
        all_seeds += seeds
        values = list(dict.fromkeys([points[i] for i in alive] + [base]))
        metrics = evaluate(values, seeds)
        used += len(values) * len(seeds)
        for v, met in zip(values, metrics):
            h = history.setdefault(v, {"objective": [], "coverage": []})
            h["objective"] += list(per_seed(met))
            h["coverage"] += list(np.asarray(met["final_coverage"], float))
        b_obj = np.array(history[base]["objective"])
        b_cov = float(np.mean(history[base]["coverage"]))
        rows = []
        for i in alive:
            h = history[points[i]]
            diff = np.array(h["objective"]) - b_obj
            cov = float(np.mean(h["coverage"]))
            short = max(0.0, b_cov - coverage_tolerance - cov) if constrained else 0.0
            rows.append(
                dict(
                    index=i,
                    values=list(points[i]),
                    score=float(np.mean(h["objective"])),
                    paired_difference=float(diff.mean()),
                    final_coverage=cov,
                    feasible=short == 0.0,
                    shortfall=short,
                )  # fmt: skip
            )
        order = sorted(
            rows, key=lambda row: (not row["feasible"], row["shortfall"], row["paired_difference"])
        )
        keep = (
            [row["index"] for row in order[: survivors[r + 1]]]
            if r + 1 < len(survivors)
            else [order[0]["index"]]
        )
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
        alive = keep
        best = points[alive[0]]
        diffs = np.array(history[best]["objective"]) - b_obj
        lo, hi = bootstrap_ci(diffs, seed)
        result = {
            "names": names,
            "ranges": ranges.tolist(),
            "baseline": list(base),
            "objective": objective,
            "coverage_tolerance": coverage_tolerance,
            "candidates": candidates,
            "eta": eta,
            "budget": budget,
            "rounds": rounds,
            "best": {
                "values": dict(zip(names, best)),
                "score": float(np.mean(history[best]["objective"])),
                "final_coverage": float(np.mean(history[best]["coverage"])),
                "baseline_score": float(b_obj.mean()),
                "baseline_coverage": b_cov,
                "paired_difference": float(diffs.mean()),
                "paired_difference_ci95": [lo, hi],
                "seeds": len(all_seeds),
            },
            "episodes": used,
            "done": r + 1 == len(survivors),
        }
        if on_round is not None:
            on_round(result)
    return result


def tune_episodes(
    config,
    names,
    ranges,
    budget: int,
    out_dir,
    *,
    objective: str = "rni",
    candidates: int = 8,
    eta: int = 2,
    seed: int = 0,
    first_seed: int = 0,
    baseline=None,
    method: str = "sobol",
    batch: int = 16,
    progress: bool = True,
    **run,
) -> dict:
    """:func:`successive_halving` on flattening episodes of ``config`` (module docstring).

    ``baseline`` defaults to the paper's values (:class:`~jaxcloth.geometry.PerceptionParams`'
    defaults) of ``names``. ``run`` goes to :func:`~envs.episode.run_episodes` (``threads``,
    ``starts``, ``workers``, ``ray``, ``executor``, ``planner``). Writes ``out_dir/tune.json``
    after every round and ``out_dir/tune.png`` at the end; returns the result.
    """
    from envs.episode import run_episodes
    from jaxcloth.geometry import PerceptionParams

    names = [n.strip() for n in (names.split(",") if isinstance(names, str) else names)]
    if baseline is None:
        defaults = PerceptionParams()
        baseline = [float(getattr(defaults, n)) for n in names]
    cfg = dataclasses.replace(config, sweep=",".join(names))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    def evaluate(values, seeds):
        recs = run_episodes(cfg, seeds, values=values, batch=batch, out_dir=out, progress=progress, **run)
        by = {}
        for r in recs:
            v = r["sweep_value"]
            by.setdefault(tuple(v) if isinstance(v, list) else (v,), []).append(r)
        metrics = []
        for v in values:
            rs = sorted(by[tuple(round(float(x), 9) for x in v)], key=lambda r: r["seed"])
            if [r["seed"] for r in rs] != list(seeds):
                raise RuntimeError(f"missing episodes for {v}")
            metrics.append({k: np.array([r[k] for r in rs], float) for k in ("rni", "final_coverage")})
        return metrics

    def write(result):
        tmp = out / ".tune.json.tmp"
        tmp.write_text(json.dumps(result, indent=1))
        os.replace(tmp, out / "tune.json")

    result = successive_halving(
        evaluate, names, ranges, budget, baseline=baseline, objective=objective, candidates=candidates,
        eta=eta, seed=seed, first_seed=first_seed, method=method, on_round=write,
    )  # fmt: skip
    plot_tune(result, out / "tune.png")
    return result


def plot_tune(result: dict, path) -> None:
    """Left: every round's candidates' scores (the survivors filled) against the baseline's;
    right: the candidates in the first two parameters, coloured by the last round they reached."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    last: dict = {}
    for rnd in result["rounds"]:
        r = rnd["round"]
        for c in rnd["candidates"]:
            kept = c["index"] in rnd["survivors"]
            face = "tab:blue" if kept else "none"
            if c["feasible"]:
                a.scatter(r, c["score"], s=30, marker="o", facecolors=face, edgecolors="tab:blue")
            else:  # an unfilled marker takes one colour
                a.scatter(r, c["score"], s=30, marker="x", color="tab:blue")
            last[c["index"]] = (r, c["values"])
        a.plot([r - 0.3, r + 0.3], [rnd["baseline_score"]] * 2, color="tab:red")
    a.set_xlabel("round (more seeds each)")
    a.set_ylabel(f"objective ({result['objective']}, lower is better)")
    a.set_title("candidates (filled: kept; ×: coverage below the baseline's); red: baseline", fontsize=8)
    names = result["names"]
    xs = [v[1][0] for v in last.values()]
    ys = [v[1][1] if len(names) > 1 else v[0] for v in last.values()]
    sc = b.scatter(xs, ys, c=[v[0] for v in last.values()], cmap="viridis", s=30)
    best = result["best"]["values"]
    b.scatter([best[names[0]]], [best[names[1]] if len(names) > 1 else len(result["rounds"]) - 1],
              marker="*", s=200, color="tab:red")  # fmt: skip
    b.set_xlabel(names[0])
    b.set_ylabel(names[1] if len(names) > 1 else "last round reached")
    fig.colorbar(sc, ax=b, label="last round reached")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
