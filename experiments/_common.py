"""Shared parts of the experiment scripts: arguments, running (resumable), tables, figures."""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import argparse
import atexit
import dataclasses
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is imported

import numpy as np  # noqa: E402

from envs import EpisodeConfig, summarize  # noqa: E402
from envs.commands.episode_options import add_episode_options, executor_args, parse_settings  # noqa: E402
from envs.episode import run_episodes  # noqa: E402
from jaxcloth.cli.options import Parser  # noqa: E402


def parser(doc: str, episodes: int, out: str) -> argparse.ArgumentParser:
    """An experiment's arguments: the episode options of ``jaxcloth flatten`` (one table,
    :data:`envs.commands.episode_options.EPISODE_OPTIONS`), per condition, resumable in ``out``."""
    p = Parser(prog=Path(sys.argv[0]).name, description=doc.splitlines()[0])
    add_episode_options(
        p,
        ("episodes", "seed", "threads", "batch", "workers", "ray", "starts", "out", "render",
         "max_iterations", "resolution", "start", "params", "set", "outline_pulls"),
        episodes=dict(default=episodes, help=f"episodes per condition ({episodes})"),
        starts=dict(metavar="BANK[,BANK...]", help="banks of starts (jaxcloth starts build): each condition "
                    "starts from the bank built for its scene and start (a condition without one simulates "
                    "its starts, and says so)"),
        out=dict(type=Path, default=Path(out), help="output folder (resumes there)"),
        render=dict(help="render the first N episodes of each condition: OUT/renders/<condition>/<seed>/ "
                    "(contact sheet, video; the records are the same)"),
        params=dict(metavar="PARAMS.json[,...]", help="perception parameter files (jaxcloth calibrate): each "
                    "condition takes the one calibrated for its sensor (a condition without one keeps the "
                    "defaults, and says so)"),
        set=dict(help="override a perception parameter in every condition (NAME=VALUE, repeatable; after "
                 "--params and --coeff-spring), e.g. a setting tuned on the truth"),
        outline_pulls=dict(help="every condition pulls a raised or curled garment edge first where "
                           "perception halts, where its wrinkle pulls have stalled, and where none is "
                           "planable (beyond the paper; EpisodeConfig.outline_pulls)"),
    )  # fmt: skip
    p.add_argument(
        "--coeff-spring",
        type=float,
        default=None,
        help="Coeff_spring of the pull distance (default: the sim's, see "
        "envs.registry.perception_params); records carry it",
    )
    return p


_EXECUTOR: list = []


def executor(args) -> dict:
    """``run_episodes`` arguments for the script's executor: with ``--workers`` > 1 or ``--ray``,
    one executor started at the script's first condition and kept for the others (its workers
    keep their compiled perception), closed at exit; else this process with ``--threads``."""
    try:
        chosen = executor_args(args)  # one of --workers and --ray, as the CLI checks it
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    if chosen["workers"] <= 1 and chosen["ray"] is None:
        return {"threads": args.threads}
    if not _EXECUTOR:
        if chosen["ray"] is not None:
            from envs.ray_executor import RayExecutor

            _EXECUTOR.append(RayExecutor(chosen["ray"], threads=args.threads))
        else:
            from envs import LocalPool

            _EXECUTOR.append(LocalPool(chosen["workers"], threads=args.threads))
        atexit.register(_EXECUTOR[0].close)
    return {"executor": _EXECUTOR[0]}


_BANKS: dict = {}


def bank_for(config, paths: str | None):
    """The bank among the comma-separated ``paths`` that was built for ``config``'s scene and
    start, or None (with a note on stderr)."""
    if not paths:
        return None
    from envs import BankMismatch, StartBank, open_bank

    for path in paths.split(","):
        if path not in _BANKS:
            _BANKS[path] = StartBank(path)
        try:
            return open_bank(_BANKS[path], config)
        except BankMismatch:
            continue
    print(
        f"note: no bank in {paths} was built for {config.garment} / {config.start_name}: "
        "its starts are simulated",
        file=sys.stderr,
    )
    return None


def params_for(sensor: str, paths: str | None) -> tuple:
    """``((name, value), ...)`` of the first of the comma-separated parameter files ``paths``
    calibrated for ``sensor`` (or for no sensor in particular); ``()`` (with a note on stderr)
    when none is. A bad file ends the script with its one-line error."""
    if not paths:
        return ()
    from jaxcloth.errors import InputError
    from jaxcloth.params_file import read_params_file

    for path in paths.split(","):
        try:
            values, made_for = read_params_file(path)
        except InputError as e:
            raise SystemExit(f"error: --params {e}") from None
        if made_for in (None, sensor):
            return tuple(values.items())
    print(f"note: no parameter file in {paths} was calibrated for {sensor}: its defaults are used",
          file=sys.stderr)  # fmt: skip
    return ()


def run(config: EpisodeConfig, args, planner=None, seeds=None) -> list[dict]:
    """Run (or resume) one condition; returns all its records for these seeds."""
    seeds = list(range(args.seed, args.seed + args.episodes)) if seeds is None else list(seeds)
    params = params_for(config.sensor, getattr(args, "params", None))
    if params:
        config = dataclasses.replace(config, perception=tuple(config.perception) + params)
    if getattr(args, "coeff_spring", None) is not None:
        config = dataclasses.replace(
            config, perception=tuple(config.perception) + (("coeff_spring", float(args.coeff_spring)),)
        )
    try:
        settings = parse_settings(getattr(args, "set", None))
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    if settings:
        config = dataclasses.replace(config, perception=tuple(config.perception) + settings)
    if getattr(args, "outline_pulls", False):
        config = dataclasses.replace(config, outline_pulls=True)
    starts = bank_for(config, getattr(args, "starts", None))
    return list(
        run_episodes(
            config,
            seeds,
            batch=args.batch,
            out_dir=args.out,
            planner=planner,
            starts=starts,
            render=getattr(args, "render", 0),
            render_dir=args.out / "renders" / condition_name(config),
            **executor(args),
        )
    )


def condition_name(config) -> str:
    """A folder name for a condition: garment, arms, sensor, start (and its overrides' id)."""
    name = f"{config.garment}_{config.arms}_{config.sensor}_{config.start_name}"
    other = config.perception or getattr(config, "outline_pulls", False)
    return name + (f"_{config.key()['config_id']}" if other else "")


def fmt(x, spec=".2f", pct=False) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    return f"{100 * x:{spec}} %" if pct else f"{x:{spec}}"


def print_table(title: str, header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = [title, "  ".join(h.ljust(w) for h, w in zip(header, widths))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    text = "\n".join(lines)
    print(text)
    return text


def save_table(path: Path, title: str, header: list[str], rows: list[list[str]]) -> str:
    """:func:`print_table`, and the table written to ``path`` (its folder made)."""
    text = print_table(title, header, rows)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n")
    return text


def summary_row(label: str, recs: list[dict], paper_rni=None, paper_dual=None) -> list[str]:
    s = summarize(recs)
    return [
        label,
        str(s.get("episodes", 0)),
        f"{fmt(s.get('rni_mean'))} ± {fmt(s.get('rni_std'))}",
        fmt(paper_rni, ".1f") if paper_rni is not None else "—",
        fmt(s.get("dual_arm_success_rate"), ".1f", pct=True),
        fmt(paper_dual, ".1f", pct=True) if paper_dual is not None else "—",
        fmt(s.get("halted_flat"), ".0f", pct=True),
        f"{fmt(s.get('rni_true_mean'))} ({fmt(s.get('truly_flat'), '.0f', pct=True)})",
        fmt(s.get("truly_flat_within_12"), ".0f", pct=True),
        fmt(s.get("final_truly_flat"), ".0f", pct=True),
        fmt(s.get("premature_halt_rate"), ".0f", pct=True),
        f"{fmt(s.get('final_wrinkle_deficit'), '.4f')} / {fmt(s.get('final_fold_deficit'), '.4f')}",
        f"{fmt(1e3 * s.get('final_max_excess_length', math.nan), '.1f')} / "
        f"{fmt(1e3 * s.get('final_max_inner_excess_length', math.nan), '.1f')} "
        f"({fmt(s.get('final_largest_at_edge'), '.0f', pct=True)})",
        " / ".join(
            fmt(s.get(k), ".0f", pct=True) for k in ("actions_flatter", "actions_unchanged", "actions_worse")
        ),
        fmt(1000 * s["final_max_wrinkle_height"] if "final_max_wrinkle_height" in s else None, ".1f"),
        f"{fmt(s.get('initial_coverage'), '.3f')} → {fmt(s.get('final_coverage'), '.3f')}",
        str(s.get("failed", 0)),
    ]


SUMMARY_HEADER = [
    "condition",
    "episodes",
    "RNI (ours)",
    "RNI (paper)",
    "dual-arm success",
    "(paper)",
    "halted flat",
    "rni_true (truly flat)",
    "truly flat <= 12",
    "truly flat at end",
    "premature halts",
    "final wrinkle / fold deficit",
    "largest wrinkle / inside mm (at edge)",
    "actions flatter / same / worse",
    "final true max height mm",
    "coverage start → end",
    "failed",
]


def plot_conditions(groups: dict[str, list[dict]], path: Path, title: str) -> None:
    """Left: RNI per condition (mean ± s.d., points per episode); right: mean coverage per
    iteration (an episode that halted keeps its last coverage)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    names = list(groups)
    rng = np.random.default_rng(0)
    for i, n in enumerate(names):
        rni = np.array([r["rni"] for r in groups[n]], float)
        if not len(rni):
            continue
        a.bar(i, rni.mean(), yerr=rni.std(), color="tab:blue", alpha=0.6, capsize=4)
        a.scatter(i + rng.uniform(-0.2, 0.2, len(rni)), rni, s=8, color="k", zorder=3)
        cov = [[r["initial_coverage"]] + list(r["coverage"]) for r in groups[n]]
        m = max(len(c) for c in cov)
        padded = np.array([c + [c[-1]] * (m - len(c)) for c in cov])
        b.plot(np.arange(m), padded.mean(0), marker=".", label=n)
    a.set_xticks(range(len(names)), names, rotation=20, ha="right")
    a.set_ylabel("RNI (iterations to halt)")
    b.set_xlabel("iteration")
    b.set_ylabel("mean coverage")
    b.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
