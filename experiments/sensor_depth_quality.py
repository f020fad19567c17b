"""Depth quality of the simulated sensors on the same crumpled towels, and the stereo head's
render scale against its cost (issue 25, items 1 and 2).

    python experiments/sensor_depth_quality.py [--states 6] [--seed 0] [--scales 0.125,0.25,0.5]
        [--json results/sensor_depth_quality.jsonl]

Each state (a crumpled 25 × 25 towel start, one per seed) is seen by the Xtion model and by the
stereo head rendered at each ``--scales`` of the real head's 4928 × 3264 px (f = 7,300 px,
baseline 0.287 m, REFERENCE §6). Each sensor's depth is compared with the ideal render of the
same state from the same camera (the Xtion's on the arm, the head's left camera), on the
garment (MuJoCo's segmentation render of the flex):

* the depth error along the camera's axis, ``z_sensor − z_ideal`` (m): RMSE and the 95th
  percentile of its magnitude, over garment pixels both have;
* the valid fraction: garment pixels with depth over garment pixels;
* terracing: the sensor's disparities ``f · b / z`` (stereo: the matcher's rectified pair; the
  Xtion: its projector-camera pair, 580 px × 7.5 cm, whose readings are quantised to 1/8 px) on
  the garment, their fractional parts in 10 bins, and the share within 0.1 px of a whole
  disparity: 0.20 if the fractions are uniform, more where the depth terraces at whole-pixel
  disparities.

The stereo head's depth lives in its rectified left camera; each valid pixel is taken back to
the unrectified left camera (whose ideal depth and silhouette are rendered) and compared along
that camera's axis at its nearest pixel there. Times: milliseconds per frame for rendering
(the pair) and for rectifying and matching, medians over the states; the Xtion's render and
sensor model alike. One JSON row is appended to ``--json``.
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


def quality(err, valid, garment, disparity) -> dict:
    """Error statistics over ``garment`` pixels (``err``: m, NaN where not compared)."""
    e = err[np.isfinite(err)]
    frac = np.mod(disparity[np.isfinite(disparity)], 1.0)
    hist = np.histogram(frac, bins=10, range=(0.0, 1.0))[0]
    near = np.minimum(frac, 1.0 - frac) <= 0.1
    return {
        "rmse_m": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
        "p95_m": float(np.percentile(np.abs(e), 95)) if e.size else float("nan"),
        "valid": float((valid & garment).sum() / max(garment.sum(), 1)),
        "compared": int(e.size),
        "fraction_hist": (hist / max(hist.sum(), 1)).round(4).tolist(),
        "near_whole": float(near.mean()) if frac.size else float("nan"),
    }


def xtion_state(sensor, ideal, q, key):
    """One Xtion frame of state ``q``: error, valid, garment, disparity and render/model ms."""
    t0 = time.perf_counter()
    z_true = ideal.render_depth(q)
    t1 = time.perf_counter()
    z, ok = sensor.measure(z_true, key, 0)
    t2 = time.perf_counter()
    garment = ideal.render_silhouette(q)
    cfg = sensor.config
    err = np.where(ok & garment & np.isfinite(z_true), z - z_true, np.nan)
    disp = np.where(ok & garment, cfg.quant_focal_px * cfg.quant_baseline / np.where(ok, z, 1.0), np.nan)
    return err, ok, garment, disp, (t1 - t0) * 1e3, (t2 - t1) * 1e3


def stereo_state(head, ideal_left, q):
    """One stereo frame of state ``q`` against the unrectified left camera's ideal render."""
    t0 = time.perf_counter()
    left, right = head.pair.render(q)
    t1 = time.perf_counter()
    depth, valid = head.match_pair(left, right)
    t2 = time.perf_counter()
    z_true = ideal_left.render_depth(q)
    garment_left = ideal_left.render_silhouette(q)
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(head.K).T  # rectified camera
    X_rect = rays * np.where(valid, depth, np.nan)[..., None]
    X_left = X_rect @ head.rect["R1"]  # X_left = R1ᵀ X_rect
    p = X_left @ head.pair.K.T
    ul, vl = np.rint(p[..., 0] / p[..., 2]), np.rint(p[..., 1] / p[..., 2])
    inside = valid & (ul >= 0) & (ul < W) & (vl >= 0) & (vl < H)
    iu, iv = np.where(inside, ul, 0).astype(int), np.where(inside, vl, 0).astype(int)
    on_garment = inside & garment_left[iv, iu]
    err = np.where(on_garment, X_left[..., 2] - z_true[iv, iu], np.nan)
    err[~np.isfinite(err)] = np.nan
    disp = np.where(on_garment, head.K[0, 0] * head.baseline / np.where(valid, depth, 1.0), np.nan)
    # the valid fraction is counted on the left camera's garment: its pixels that some valid
    # rectified pixel lands on
    hit = np.zeros((H, W), bool)
    hit[iv[inside], iu[inside]] = True
    return err, hit, garment_left, disp, (t1 - t0) * 1e3, (t2 - t1) * 1e3


def mean_quality(rows) -> dict:
    out = {k: float(np.mean([r[k] for r in rows])) for k in ("rmse_m", "p95_m", "valid", "near_whole")}
    out["fraction_hist"] = np.mean([r["fraction_hist"] for r in rows], 0).round(4).tolist()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scales", default="0.125,0.25,0.5")
    p.add_argument("--json", type=Path, default=Path("results/sensor_depth_quality.jsonl"))
    args = p.parse_args(argv)
    scales = [float(s) for s in args.scales.split(",")]

    import dataclasses

    from envs import EpisodeConfig
    from envs.loop import setup
    from envs.scene import build_scene
    from envs.sensors import IDEAL, DepthSensor, XtionConfig
    from envs.starts import simulate_starts
    from envs.stereo_sensor import StereoHeadSensor

    seeds = list(range(args.seed, args.seed + args.states))
    config = dataclasses.replace(EpisodeConfig(), sensor="ideal")
    world = setup(config, args.states)
    simulate_starts(config, world.sim, list(range(args.states)), seeds)
    qpos = world.sim.qpos_rows(np.arange(args.states))
    row = {
        "benchmark": "sensor_depth_quality", "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "cores": os.cpu_count(), "states": args.states, "seed": args.seed,
    }  # fmt: skip

    xt = DepthSensor(world.sensor.scene, XtionConfig())
    ideal = DepthSensor(world.sensor.scene, IDEAL, camera=xt.camera)  # the Xtion's own view
    rows, render_ms, model_ms = [], [], []
    for s, q in zip(seeds, qpos):
        err, ok, garment, disp, r_ms, m_ms = xtion_state(xt, ideal, q, s)
        rows.append(quality(err, ok, garment, disp))
        render_ms.append(r_ms)
        model_ms.append(m_ms)
    row["xtion"] = {
        **mean_quality(rows), "size": list(xt.size), "render_ms": float(np.median(render_ms)),
        "sensor_ms": float(np.median(model_ms)),
    }  # fmt: skip
    lines = [
        f"{'sensor':14} {'px':>11} {'render ms':>9} {'match ms':>9} {'RMSE mm':>8} {'p95 mm':>7} "
        f"{'valid':>6} {'near-whole':>10}"
    ]

    def line(name, r, size, a, b):
        return (
            f"{name:14} {size[1]:>5}x{size[0]:<5} {a:9.0f} {b:9.0f} {r['rmse_m'] * 1e3:8.2f} "
            f"{r['p95_m'] * 1e3:7.2f} {r['valid']:6.3f} {r['near_whole']:10.3f}"
        )

    x = row["xtion"]
    lines.append(line("xtion", x, xt.size, x["render_ms"], x["sensor_ms"]))
    row["stereo"] = {}
    for scale in scales:
        scene = build_scene(dataclasses.replace(config.scene_config(), stereo_scale=scale))
        try:
            head = StereoHeadSensor(scene)
        except ValueError as err:  # larger than this machine's off-screen buffer
            lines.append(f"stereo {scale:g}: not run ({err})")
            continue
        ideal_left = DepthSensor(scene, IDEAL, size=head.pair.size, camera="stereo_left")
        rows, render_ms, match_ms = [], [], []
        for q in qpos:
            err, ok, garment, disp, r_ms, m_ms = stereo_state(head, ideal_left, q)
            rows.append(quality(err, ok, garment, disp))
            render_ms.append(r_ms)
            match_ms.append(m_ms)
        # the first frame compiles the matcher for this size: medians over the rest
        r = {
            **mean_quality(rows), "size": list(head.pair.size), "render_ms": float(np.median(render_ms[1:])),
            "match_ms": float(np.median(match_ms[1:])), "first_match_ms": match_ms[0],
        }  # fmt: skip
        row["stereo"][str(scale)] = r
        lines.append(line(f"stereo {scale:g}", r, head.pair.size, r["render_ms"], r["match_ms"]))
        head.close()
        ideal_left.close()
    print(
        f"{args.states} crumpled towels (seeds {seeds[0]}..{seeds[-1]}), on the garment; Xtion 'match ms' "
        "is its noise model\n" + "\n".join(lines)
    )
    append_row(args.json, row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
