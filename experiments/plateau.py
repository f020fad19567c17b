"""Why flattening episodes plateau: the same wrinkled towels flattened under variants of the
loop, each judged by the cloth (:mod:`envs.flatness`).

    python experiments/plateau.py [--episodes 32] [--seed 0] [--starts BANK] [--out DIR]
        [--max-iterations 12]

Ideal depth, dual arm, the default wrinkled start (one bank of starts for every variant with
``--starts``), capped at ``--max-iterations`` actions:

* **defaults**: the sim's defaults (Coeff_spring 2.2, halting at 5 mm);
* **no halt**: perception never halts (halting distance 0): does acting on go on flattening?
* **longer settle**: up to 3 s of settling after each action, until the cloth moves under 1 cm/s
  (the default: 0.75 s, 5 cm/s): is the release and settle cut short?
* **longer pulls**: Coeff_spring 5.9 (the truth-tuned value, ``experiments/tune_truth.py``;
  the sim's default is 2.2): are the pulls too short?

For each: the share of actions that made the cloth flatter, left it or made it worse; truly flat
within the cap and at the end; the final largest wrinkle, inside the outline and of all, and how
often the largest reaches the garment's edge. Writes DIR/plateau.txt, DIR/plateau.json and the
records under DIR (resumes).
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import dataclasses
import json
import sys

from _common import fmt, parser, run, save_table

from envs.episode import EpisodeConfig, summarize

#: Coeff_spring of the longer pulls: the truth-tuned value (experiments/tune_truth.py), 2.7 × the sim's
LONG_PULLS = 5.9


def variants(base: EpisodeConfig) -> dict[str, EpisodeConfig]:
    return {
        "defaults": base,
        "no halt": dataclasses.replace(base, perception=(("halt_distance", 0.0),)),
        "longer settle": dataclasses.replace(base, settle_steps=600, settle_speed=0.01),
        "longer pulls": dataclasses.replace(base, perception=(("coeff_spring", LONG_PULLS),)),
    }


def main(argv=None) -> int:
    p = parser(__doc__, episodes=32, out="results/plateau")
    p.set_defaults(max_iterations=12)
    args = p.parse_args(argv)
    from jaxcloth.policy import Planner

    planner = Planner()
    base = EpisodeConfig(start=args.start, resolution=args.resolution, max_iterations=args.max_iterations)
    rows, out = [], {}
    for name, cfg in variants(base).items():
        recs = run(cfg, args, planner)
        s = summarize(recs)
        out[name] = s
        rows.append([
            name, str(s["episodes"]), f"{s['rni_mean']:.2f}",
            " / ".join(fmt(s[k], ".0f", pct=True) for k in ("actions_flatter", "actions_unchanged",
                                                            "actions_worse")),
            fmt(s["truly_flat"], ".0f", pct=True), fmt(s["final_truly_flat"], ".0f", pct=True),
            fmt(s["premature_halt_rate"], ".0f", pct=True),
            f"{1e3 * s['final_max_excess_length']:.1f} / {1e3 * s['final_max_inner_excess_length']:.1f}",
            fmt(s["final_largest_at_edge"], ".0f", pct=True), f"{s['final_wrinkle_deficit']:.4f}",
        ])  # fmt: skip
    save_table(
        args.out / "plateau.txt",
        f"Plateau (wrinkled towels, ideal depth, dual arm, cap {args.max_iterations})",
        ["variant", "episodes", "RNI", "actions flatter / same / worse", "truly flat (ever)", "at the end",
         "premature halts", "largest wrinkle / inside mm", "largest at edge", "final wrinkle deficit"],
        rows,
    )  # fmt: skip
    (args.out / "plateau.json").write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
