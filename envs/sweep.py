"""Parameter sweeps over closed-loop flattening episodes, and their summaries and figures.

A sweep runs every seed once per value of one :class:`~jaxcloth.geometry.PerceptionParams`
array leaf (``coeff_spring``, ``halt_distance``, ``mahalanobis_threshold``, the curvature
thresholds, ...). Worlds with different values share a batch: perception runs once per
iteration for the whole batch with one parameter row per world (one compiled call, no
recompiling per value). Each seed's start is simulated once and restored for its other values
(``run_episodes`` keeps the start state of a seed that runs again; a shared
:class:`~envs.starts.StartCache`, a pool made with ``keep_starts`` or a bank of starts carries
them from one parameter's sweep to the next). Results go to ``OUT/episodes.jsonl`` as episodes
finish, so a sweep resumes where it stopped.

The best value is the one with the highest mean final coverage; ties (within one standard error
of the best) go to the lower mean RNI.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from envs.config import EpisodeConfig
from envs.episode import run_episodes
from envs.starts import StartCache

__all__ = ["run_sweep", "sweep_table", "plot_sweep", "parse_values"]


def parse_values(text: str) -> list[float]:
    """``"0.9,1.1,1.3"`` or ``"0.9:1.5:7"`` (start:stop:count) → floats."""
    text = text.strip()
    if ":" in text:
        a, b, n = text.split(":")
        return [float(v) for v in np.linspace(float(a), float(b), int(n))]
    return [float(v) for v in text.split(",") if v.strip()]


def sweep_table(records: list[dict], param: str) -> dict:
    """Per value: episodes, mean ± s.e. RNI, mean final coverage, fraction halted flat, and the
    truth (:mod:`envs.flatness`): the fraction truly flat at the end and the mean final largest
    wrinkle (m); and the best."""
    rows = []
    recs = [r for r in records if r.get("sweep_param") == param]
    for v in sorted({r["sweep_value"] for r in recs}):
        sel = [r for r in recs if r["sweep_value"] == v]
        rni = np.array([r["rni"] for r in sel], float)
        cov = np.array([r["final_coverage"] for r in sel], float)
        n = len(sel)
        rows.append(
            {
                "value": v,
                "episodes": n,
                "rni_mean": float(rni.mean()),
                "rni_se": float(rni.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan,
                "final_coverage": float(cov.mean()),
                "coverage_se": float(cov.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan,
                "halted_flat": float(np.mean([r["halt_reason"] == "flat" for r in sel])),
                "final_truly_flat": float(np.mean([bool(r.get("final_truly_flat")) for r in sel])),
                "final_max_excess_length": float(
                    np.mean([r.get("final_max_excess_length", math.nan) for r in sel])
                ),
                "failed": int(sum(r["halt_reason"] == "failed" for r in sel)),
            }
        )
    best = None
    if rows:
        top = max(rows, key=lambda r: r["final_coverage"])
        se = 0.0 if math.isnan(top["coverage_se"]) else top["coverage_se"]
        near = [r for r in rows if r["final_coverage"] >= top["final_coverage"] - se]
        best = min(near, key=lambda r: r["rni_mean"])["value"]
    return {"param": param, "rows": rows, "best": best}


def run_sweep(
    config: EpisodeConfig,
    param: str,
    values,
    seeds,
    out_dir,
    *,
    batch: int = 16,
    threads: int | None = None,
    progress: bool = True,
    planner=None,
    cache: StartCache | None = None,
    starts=None,
    workers: int = 1,
    ray: str | None = None,
    executor=None,
    render: int = 0,
) -> dict:
    """Run (or resume) a sweep of ``param`` over ``values`` × ``seeds``; returns :func:`sweep_table`
    and writes it to ``OUT/sweep_<param>.json``.

    The other arguments are :func:`~envs.episode.run_episodes`'. Each seed's start is simulated
    once per call for all its values; across the sweeps of several parameters it is kept by one
    ``cache`` (one process), by an executor made with ``keep_starts`` (its workers keep their
    seeds' starts and stay compiled), or read from a bank (``starts``). ``render``: the first
    seeds' episodes at every value, to ``OUT/renders/<param>/<seed>_<value>/``."""
    out_dir = Path(out_dir)
    cfg = dataclasses.replace(config, sweep=param)
    recs = run_episodes(
        cfg,
        seeds,
        values=values,
        batch=batch,
        threads=threads,
        out_dir=out_dir,
        progress=progress,
        planner=planner,
        cache=cache,
        starts=starts,
        workers=workers,
        ray=ray,
        executor=executor,
        render=render,
        render_dir=out_dir / "renders" / param,
    )
    table = sweep_table(list(recs), param)
    (out_dir / f"sweep_{param}.json").write_text(json.dumps(table, indent=2))
    return table


def plot_sweep(tables: list[dict], path) -> None:
    """RNI and final coverage against the swept value, one column per parameter."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(tables), figsize=(3.6 * len(tables), 5.4), squeeze=False)
    for j, t in enumerate(tables):
        x = [r["value"] for r in t["rows"]]
        for i, (key, se, label) in enumerate(
            (("rni_mean", "rni_se", "RNI (iterations)"), ("final_coverage", "coverage_se", "final coverage"))
        ):
            ax = axes[i, j]
            ax.errorbar(
                x,
                [r[key] for r in t["rows"]],
                yerr=[np.nan_to_num(r[se]) for r in t["rows"]],
                marker="o",
                capsize=3,
            )
            if t["best"] is not None:
                ax.axvline(t["best"], color="tab:red", lw=0.8, ls="--")
            ax.set_xlabel(t["param"])
            if j == 0:
                ax.set_ylabel(label)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
