"""The speed cost of machine-independent records: this tree against a baseline tree, in one run.

    python experiments/bench_reproducibility.py --baseline ../jaxcloth-before [--rounds 2] [--episodes 8]

Each round runs the same workload in a fresh process of each tree (``PYTHONPATH`` puts the tree's
``jaxcloth`` and ``envs`` first; both use this venv), alternating, so drifts of the machine fall
on both sides:

* perception: ``perceive_batch`` on 16 ideal frames of crumpled 25 × 25 towels (480 × 640),
  milliseconds per frame (median of 5 calls after a warm-up);
* episodes: ``run_episodes`` of ``--episodes`` crumpled 25 × 25 towels (dual arm, ideal depth,
  starts simulated, at most 4 actions; 16 worlds, the perception's batch above, so nothing is
  compiled inside the timing), episodes per hour, and actions per hour and world-steps per
  second (the two trees' episodes need not take the same actions: their records differ).

Prints both sides per round and the ratio of the medians (this tree / baseline), with each
side's numerical fingerprint, and appends a JSON row to ``--out``. Make the baseline tree with
``git worktree add ../jaxcloth-before <commit>``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

WORKLOAD = r"""
import json, statistics, sys, time
import jaxcloth
import numpy as np
import jax
from envs import EpisodeConfig, run_episodes
from envs.loop import setup
from jaxcloth.geometry import perceive_batch
out = {"jaxcloth": jaxcloth.__file__}
import os
# only the tree's own module (an editable install would serve this tree's to the baseline)
if os.path.exists(os.path.join(os.path.dirname(jaxcloth.__file__), "reproducibility.py")):
    from jaxcloth.reproducibility import fingerprint
    fp = fingerprint()
    out["fingerprint"] = {k: fp[k] for k in ("xla_isa", "xla_ynn", "numpy_dispatch", "torch_capability")}
else:
    out["fingerprint"] = "no pins"
out["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "")
cfg = EpisodeConfig(max_iterations=4)
w = setup(cfg, 16, 2)
ids = np.arange(16)
w.sim.reset(ids)
from envs.starts import simulate_starts
simulate_starts(cfg, w.sim, ids, list(range(16)))
frames = w.sensor.frames(w.sim, ids, keys=ids, frame_index=np.zeros(16, int))
jax.block_until_ready(perceive_batch(frames, w.params))
times = []
for _ in range(5):
    t = time.perf_counter()
    jax.block_until_ready(perceive_batch(frames, w.params))
    times.append(time.perf_counter() - t)
out["perception_ms_per_frame"] = 1e3 * statistics.median(times) / 16
w.close()
n = int(sys.argv[1])
t = time.perf_counter()
recs = list(run_episodes(cfg, range(1000, 1000 + n), batch=16, threads=2, progress=False))
wall = time.perf_counter() - t
out["episodes_per_hour"] = 3600 * n / wall
out["actions_per_hour"] = 3600 * sum(r["iterations"] for r in recs) / wall
out["steps_per_second"] = sum(r["steps"] for r in recs) / wall
out["rni"] = [r["rni"] for r in recs]
print("RESULT " + json.dumps(out))
"""


def run(tree: Path, episodes: int) -> dict:
    env = dict(os.environ, PYTHONPATH=f"{tree}{os.pathsep}{tree / 'experiments'}")
    for knob in ("XLA_FLAGS", "NPY_DISABLE_CPU_FEATURES", "ATEN_CPU_CAPABILITY", "MKL_CBWR", "OPENCV_IPP"):
        env.pop(knob, None)  # this process's pins: each tree sets its own
    proc = subprocess.run(
        [sys.executable, "-c", WORKLOAD, str(episodes)], env=env, cwd=tree, capture_output=True, text=True
    )
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"the workload failed in {tree}:\n{proc.stderr[-3000:]}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", required=True, type=Path, help="the baseline tree (a git worktree)")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--out", type=Path, default=Path("results/bench_reproducibility.jsonl"))
    args = p.parse_args(argv)
    here = Path(__file__).resolve().parents[1]
    if not (args.baseline / "jaxcloth").is_dir():
        p.error(f"--baseline {args.baseline}: not a jaxcloth tree")
    sides = {"baseline": args.baseline.resolve(), "this": here}
    rows = {k: [] for k in sides}
    for r in range(args.rounds):
        for name, tree in sides.items():
            res = run(tree, args.episodes)
            rows[name].append(res)
            print(f"round {r + 1} {name:8s}: perception {res['perception_ms_per_frame']:6.1f} ms/frame, "
                  f"{res['episodes_per_hour']:6.0f} episodes/h, {res['actions_per_hour']:6.0f} actions/h, "
                  f"{res['steps_per_second']:5.0f} world-steps/s ({res['jaxcloth']}; {res['fingerprint']})",
                  flush=True)  # fmt: skip
    metrics = ("perception_ms_per_frame", "episodes_per_hour", "actions_per_hour", "steps_per_second")
    med = {k: {m: statistics.median(x[m] for x in v) for m in metrics} for k, v in rows.items()}
    ratio_p = med["this"]["perception_ms_per_frame"] / med["baseline"]["perception_ms_per_frame"]
    ratio_e = med["this"]["episodes_per_hour"] / med["baseline"]["episodes_per_hour"]
    ratio_a = med["this"]["actions_per_hour"] / med["baseline"]["actions_per_hour"]
    print(f"perception ms/frame: baseline {med['baseline']['perception_ms_per_frame']:.1f}, this "
          f"{med['this']['perception_ms_per_frame']:.1f} (x{ratio_p:.3f}); episodes/h: baseline "
          f"{med['baseline']['episodes_per_hour']:.0f}, this {med['this']['episodes_per_hour']:.0f} "
          f"(x{ratio_e:.3f}); actions/h: baseline {med['baseline']['actions_per_hour']:.0f}, this "
          f"{med['this']['actions_per_hour']:.0f} (x{ratio_a:.3f}); medians of {args.rounds}")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("a") as f:
        row = {"time": time.strftime("%Y-%m-%dT%H:%M:%S"), "medians": med, "rounds": rows}
        f.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
