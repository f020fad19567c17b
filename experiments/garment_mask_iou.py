"""The garment mask against the simulator's garment silhouette: IoU over crumpled towels.

    python experiments/garment_mask_iou.py [--states 8] [--seed 0] [--sensors ideal,xtion]
        [--json results/garment_mask_iou.jsonl]

Each state (a crumpled 25 × 25 towel start, one per seed) is rendered by each sensor and
perceived with the runner's perception parameters; the mask on the height-map grid is read at
every image pixel's table-plane position and compared with MuJoCo's segmentation render of the
flex (pixels whose nearest surface is the garment). Targets (issue 24): IoU ≥ 0.95 with ideal
depth, ≥ 0.9 with the Xtion model. One JSON row is appended to ``--json``.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from _bench import append_row  # noqa: E402


def mask_in_image(features, frame) -> np.ndarray:
    """``(H, W)`` bool: the grid's garment mask at each image pixel's table-plane position
    (pixels without depth: False)."""
    from jaxcloth.geometry import back_project

    hm = features.height_map
    pts = np.asarray(back_project(frame))  # (H, W, 3) world points
    ok = np.asarray(frame.valid)
    rows, cols, _ = (np.asarray(a) for a in hm.from_world(pts.reshape(-1, 3)))
    r = np.rint(rows).astype(int).reshape(ok.shape)
    c = np.rint(cols).astype(int).reshape(ok.shape)
    g = np.asarray(features.garment)
    inside = ok & (r >= 0) & (r < g.shape[0]) & (c >= 0) & (c < g.shape[1])
    out = np.zeros(ok.shape, bool)
    out[inside] = g[r[inside], c[inside]]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sensors", default="ideal,xtion")
    p.add_argument("--json", type=Path, default=Path("results/garment_mask_iou.jsonl"))
    args = p.parse_args(argv)

    import dataclasses

    import jax

    from envs import EpisodeConfig
    from envs.loop import setup
    from envs.starts import simulate_starts
    from jaxcloth.geometry import perceive_batch

    row = {"benchmark": "garment_mask_iou", "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "states": args.states}
    seeds = list(range(args.seed, args.seed + args.states))
    lines = []
    for kind in args.sensors.split(","):
        config = dataclasses.replace(EpisodeConfig(), sensor=kind)
        world = setup(config, args.states)
        simulate_starts(config, world.sim, list(range(args.states)), seeds)
        sensor = world.sensor
        frames = world.sensor.frames(world.sim, keys=seeds, frame_index=0)
        feats = perceive_batch(frames, world.params)
        ious = []
        for w in range(args.states):
            f = jax.tree.map(lambda x, w=w: x[w], feats)
            fr = jax.tree.map(lambda x, w=w: x[w], frames)
            truth = sensor.render_silhouette(world.sim.qpos_rows([w])[0])
            got = mask_in_image(f, fr)
            ious.append(float((got & truth).sum() / max((got | truth).sum(), 1)))
        row[kind] = {"iou": ious, "mean": float(np.mean(ious)), "min": float(np.min(ious))}
        target = 0.95 if kind == "ideal" else 0.9
        lines.append(
            f"{kind}: garment-mask IoU mean {np.mean(ious):.3f}, min {np.min(ious):.3f} over "
            f"{args.states} crumpled towels (target >= {target})"
        )
    print("\n".join(lines))
    append_row(args.json, row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
