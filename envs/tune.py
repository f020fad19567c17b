"""Tuning perception parameters on flattening episodes by successive halving (``jaxcloth tune``).

The optimiser is :func:`envs.halving.successive_halving`; :func:`tune_episodes` runs it on
flattening episodes: the candidates of a round are one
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
import os
from pathlib import Path

import numpy as np

from envs.flatness import shape_deficit
from envs.halving import successive_halving

__all__ = ["tune_episodes", "plot_tune", "truth_metrics"]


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
    proposals: bool = True,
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
            metrics.append(truth_metrics(rs))
        return metrics

    def write(result):
        tmp = out / ".tune.json.tmp"
        tmp.write_text(json.dumps(result, indent=1))
        os.replace(tmp, out / "tune.json")

    result = successive_halving(
        evaluate, names, ranges, budget, baseline=baseline, objective=objective, candidates=candidates,
        eta=eta, seed=seed, first_seed=first_seed, method=method, proposals=proposals, on_round=write,
    )  # fmt: skip
    plot_tune(result, out / "tune.png")
    return result


def truth_metrics(records) -> dict[str, np.ndarray]:
    """The per-seed metrics of :func:`envs.halving.objective_values` from flattening records (one
    per seed): ``rni``, ``final_coverage``, ``true_flat_actions`` (``rni_true``, or the cap when
    the cloth was never truly flat) and ``shape_deficits`` ``(seeds, cap + 1)``, the wrinkle + fold
    deficit after 0, 1, … actions, an episode that ended sooner keeping its final value."""
    cap = max(int(r["max_iterations"]) for r in records)
    deficits = np.empty((len(records), cap + 1))
    for i, r in enumerate(records):
        start = {k: r[f"initial_{k}"] for k in ("wrinkle_deficit", "fold_deficit")}
        d = [float(shape_deficit(start))] + list(shape_deficit(r))
        deficits[i] = (d + [d[-1]] * (cap + 1))[: cap + 1]
    return {
        "rni": np.array([r["rni"] for r in records], float),
        "final_coverage": np.array([r["final_coverage"] for r in records], float),
        "true_flat_actions": np.array(
            [r["max_iterations"] if r["rni_true"] is None else r["rni_true"] for r in records], float
        ),
        "shape_deficits": deficits,
    }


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
    kinds = [any(c["index"] == i and c.get("proposed") for r in result["rounds"] for c in r["candidates"])
             for i in last]  # fmt: skip
    sc = b.scatter(xs, ys, c=[v[0] for v in last.values()], cmap="viridis", s=30,
                   marker="o")  # fmt: skip
    for (x, y), k in zip(zip(xs, ys), kinds):
        if k:
            b.scatter([x], [y], marker="D", s=60, facecolors="none", edgecolors="k")
    best = result["best"]["values"]
    b.scatter([best[names[0]]], [best[names[1]] if len(names) > 1 else len(result["rounds"]) - 1],
              marker="*", s=200, color="tab:red")  # fmt: skip
    b.set_title("◇: proposed by the response surface; ★: best", fontsize=8)
    b.set_xlabel(names[0])
    b.set_ylabel(names[1] if len(names) > 1 else "last round reached")
    fig.colorbar(sc, ax=b, label="last round reached")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
