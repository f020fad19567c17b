"""Demo (``make demo``): a small closed-loop flattening evaluation in simulation.

    python -m envs.commands.demo [--episodes 16] [--seed 0] [--out results/demo] [--max-iterations 12]
    jaxcloth demo (the same)

Wrinkled 25 × 25 towels (the default start) in the CloPeMa cell, dual arm, ideal depth: sense →
perceive → plan the largest wrinkle's flattening (Algorithm 2, single-arm fallback) → grasp, pull,
release, settle, until perception halts or the cap. Prints the per-episode results and their
summary (RNI beside the truth of :mod:`envs.flatness`), writes ``OUT/episodes.jsonl`` (a rerun
resumes) and ``OUT/flattening.png``, and renders the first ``--render`` episodes
(:mod:`envs.render`): ``OUT/renders/<seed>/sheet.png`` (one row per iteration), ``episode.mp4``
and ``before_after.png``. The perception-only demo on a depth map is
``python -m jaxcloth.demo_perception``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from envs.commands.episode_options import add_episode_options, episode_config
from envs.commands.summaries import truth_text
from envs.episode import run_episodes, summarize
from jaxcloth.cli.options import Command, Parser

__all__ = ["DEMO", "main"]

#: the demo's iteration cap: short of the paper's 30, so that it ends in about a minute
DEMO_MAX_ITERATIONS = 12
#: episodes rendered by default (the first seeds)
DEMO_RENDERS = 2


def _build(p) -> None:
    add_episode_options(
        p, ("episodes", "seed", "max_iterations", "batch", "threads", "render", "out"),
        max_iterations=dict(default=DEMO_MAX_ITERATIONS, help="iteration cap (the paper's: 30)"),
        render=dict(default=DEMO_RENDERS, help="episodes rendered (the first seeds)"),
        out=dict(default="results/demo", help="output folder"),
    )  # fmt: skip


def _run(args) -> int:
    args.out = Path(args.out)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    config = episode_config(args)
    seeds = list(range(args.seed, args.seed + args.episodes))
    t0 = time.perf_counter()
    recs = list(
        run_episodes(
            config, seeds, batch=args.batch, threads=args.threads, out_dir=args.out, render=args.render
        )
    )
    wall = time.perf_counter() - t0
    print(
        f"\n{'seed':>4} {'RNI':>4} {'halt':>6} {'coverage':>17} {'dual-arm its':>14} {'max wrinkle':>12} "
        f"{'wrinkle/fold deficit':>21} {'truly flat at':>13}"
    )
    for r in recs:
        dual = f"{len(r['dual_arm_iterations'])}/{r['iterations']}"
        at = "never" if r["rni_true"] is None else str(r["rni_true"])
        print(
            f"{r['seed']:4d} {r['rni']:4d} {r['halt_reason']:>6} {r['initial_coverage']:7.3f} -> "
            f"{r['final_coverage']:.3f} {dual:>14} {1e3 * r['final_max_wrinkle_height']:9.1f} mm "
            f"{r['final_wrinkle_deficit']:10.4f}/{r['final_fold_deficit']:.4f} {at:>13}"
        )
    s = summarize(recs)
    print(
        f"\n{s['episodes']} towels (dual arm, ideal depth, cap {args.max_iterations}): "
        f"RNI {s['rni_mean']:.2f} ± {s['rni_std']:.2f} (paper, stereo head: 4.7 ± 0.95), "
        f"halted flat {100 * s['halted_flat']:.0f} %, "
        f"coverage {s['initial_coverage']:.3f} -> {s['final_coverage']:.3f}, "
        f"dual-arm planning success {100 * s['dual_arm_success_rate']:.1f} % (paper 65.9 %), "
        f"failed {s['failed']}; {wall:.0f} s"
    )
    print(f"by the cloth: {truth_text(s)}")
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for r in recs:
        cov = [r["initial_coverage"]] + r["coverage"]
        b.plot(range(len(cov)), cov, color="tab:blue", alpha=0.5)
    a.hist([r["rni"] for r in recs], bins=np.arange(args.max_iterations + 2) - 0.5, color="tab:blue")
    a.set_xlabel("RNI (iterations to halt)")
    a.set_ylabel("episodes")
    b.set_xlabel("iteration")
    b.set_ylabel("coverage")
    fig.suptitle("jaxcloth demo: flattening wrinkled towels (dual arm, ideal depth)")
    fig.tight_layout()
    fig.savefig(args.out / "flattening.png", dpi=120)
    print(f"wrote {args.out / 'episodes.jsonl'} and {args.out / 'flattening.png'}")
    for seed in seeds[: args.render]:
        shown = args.out / "renders" / str(seed)
        if not (shown / "render.json").exists():
            continue  # its record came from an earlier run
        st = json.loads((shown / "render.json").read_text())
        print(
            f"seed {seed} rendered ({st['rows']} sheet rows, {st['frames']} video frames, "
            f"{st['render_seconds']:.1f} s not counted in its wall time): {shown / 'sheet.png'}, "
            f"{shown / 'episode.mp4'}, {shown / 'before_after.png'}"
        )
    return 0


DEMO = Command("demo", "the demo: closed-loop flattening of wrinkled towels, summarised", _build, _run,
               ("jaxcloth demo", "jaxcloth demo --episodes 4 --render 1 --out results/demo4"))  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = Parser(prog="python -m envs.commands.demo", description=DEMO.help)
    _build(parser)
    return _run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
