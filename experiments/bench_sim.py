"""Benchmark the batched cloth simulation against raw ``mujoco.batch`` stepping, in one run.

    python experiments/bench_sim.py [--quick] [--json FILE] [--threads N]
        [--sections stepping,contact,mjx,episode]

* world-steps/s of ``envs`` (NativeBatch: stepping in chunks with per-world failure checks)
  and of raw ``mujoco.batch.Batch.step`` for the same steps, at B = 16 and 64, for 15 × 15 and
  25 × 25 towels; their ratio is ``native_over_raw``;
* the table contact: raw world-steps/s of crumpled 25 × 25 towels with vertex spheres (the
  default) and with MuJoCo's flex-element contact, stepped from the same states; their ratio;
* MJX (``impl="warp"``) world-steps/s on the 15 × 15 towel at B = 16;
* one episode batch: crumple (lift-and-drop and pinch-and-push, self-collision on) + 10 pulls, each
  with a render of the ideal depth, on 25 × 25 towels → steps per episode and episodes/hour.

``--quick`` shortens every measurement (for a smoke run). Appends one JSON row.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is imported
import platform
import sys
import time
from pathlib import Path

import mujoco
import mujoco.batch as mjb
import numpy as np
from _bench import append_row

from envs import IDEAL, DepthSensor, highly_wrinkled, make_scene, make_simulator, pull_and_release


def bench_stepping(resolution, nworld, nstep, threads, chunk=10, rounds=4):
    """Best-of-``rounds`` world-steps/s of envs and of raw mujoco.batch, measured alternately."""
    scene = make_scene("towel", resolution=resolution)
    sim = make_simulator(scene, nworld, nthread=threads)
    sim.reset()
    sim.step(5)
    raw = mjb.Batch(scene.model, nsim=nworld, nthread=threads)
    sim.copy_state_into(raw)  # the same state, so both step the same contacts
    ours, rawr = 0.0, 0.0
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(nstep // chunk):
            sim.step(chunk)
        ours = max(ours, nworld * nstep / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        for _ in range(nstep // chunk):
            raw.step(nstep=chunk)
        rawr = max(rawr, nworld * nstep / (time.perf_counter() - t0))
    return ours, rawr


def bench_contact(nworld, nstep, threads, rounds=3):
    """Best-of-``rounds`` raw ``mujoco.batch`` world-steps/s of crumpled 25 × 25 towels with
    each table contact, every round from the same crumpled states (made with the vertex contact;
    both models have the same state layout)."""
    scenes = {c: make_scene("towel_crumpled", table_contact=c) for c in ("vertex", "element")}
    sim = make_simulator(scenes["vertex"], nworld, nthread=threads)
    highly_wrinkled(sim, seeds=np.arange(nworld))
    batches = {c: mjb.Batch(sc.model, nsim=nworld, nthread=threads) for c, sc in scenes.items()}
    best = dict.fromkeys(batches, 0.0)
    for _ in range(rounds):
        for c, b in batches.items():
            sim.copy_state_into(b)
            t0 = time.perf_counter()
            b.step(nstep=nstep)
            best[c] = max(best[c], nworld * nstep / (time.perf_counter() - t0))
    return best


def bench_mjx(nworld, nstep):
    scene = make_scene("towel", resolution=15, plasticity=False)
    sim = make_simulator(scene, nworld, backend="mjx")
    sim.reset()
    sim.step(2)  # compile
    t0 = time.perf_counter()
    sim.step(nstep)
    return nworld * nstep / (time.perf_counter() - t0)


def bench_episode(nworld, threads, pulls=10, seed=0):
    """Crumple + ``pulls`` random edge pulls with a render before each, on 25 × 25 towels."""
    scene = make_scene("towel_crumpled")
    sim = make_simulator(scene, nworld, nthread=threads)
    sensor = DepthSensor(scene, IDEAL)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    steps = highly_wrinkled(sim, seeds=np.arange(nworld) + seed).astype(np.int64)
    render_s = 0.0
    steps_per_action = [steps.mean()]
    for _ in range(pulls):
        tr = time.perf_counter()
        sensor.frames(sim)
        render_s += time.perf_counter() - tr
        v = sim.vertices()
        centre = v.mean(1)
        # grasp the vertex farthest from the centre in a random direction and pull outwards
        d = rng.normal(size=(nworld, 2))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        score = np.einsum("nvk,nk->nv", v[..., :2] - centre[:, None, :2], d)
        idx = np.argmax(score, 1)
        grasp = np.full((nworld, 2, 3), np.nan)
        grasp[:, 0] = v[np.arange(nworld), idx]
        pull = np.zeros((nworld, 2, 3))
        pull[:, 0, :2] = 0.08 * d
        steps += pull_and_release(sim, grasp, pull, settle_steps=150)["steps"]
        steps_per_action.append(steps.mean())
    wall = time.perf_counter() - t0
    sensor.close()
    return {
        "episode_steps": float(steps.mean()),
        "crumple_steps": float(steps_per_action[0]),
        "steps_per_action": float(np.mean(np.diff(steps_per_action))),
        "actions": pulls,
        "episode_wall_s": wall,
        "render_s": render_s,
        "episodes_per_hour": nworld * 3600.0 / wall,
        "failed": int(sim.failed.sum()),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--json", type=Path, default=Path("results/bench_sim.jsonl"))
    parser.add_argument(
        "--sections", default="stepping,contact,mjx,episode", help="comma-separated parts to run"
    )
    args = parser.parse_args(argv)
    sections = set(args.sections.split(","))
    unknown = sections - {"stepping", "contact", "mjx", "episode"}
    if unknown:
        parser.error(f"unknown sections {sorted(unknown)}; choose from stepping, contact, mjx, episode")
    nstep = 20 if args.quick else 200
    record = {
        "benchmark": "sim",
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "machine": {"platform": platform.platform(), "cores": os.cpu_count(), "threads": args.threads},
        "quick": args.quick,
        "sections": sorted(sections),
    }
    print(f"cloth stepping, {args.threads} threads, MuJoCo {mujoco.__version__}")
    if "stepping" in sections:
        rows = []
        for res in (15, 25):
            for b in (16, 64):
                ours, raw = bench_stepping(res, b, nstep if b == 16 else nstep // 2, args.threads)
                rows.append(
                    {
                        "resolution": res,
                        "nworld": b,
                        "native_world_steps_per_s": ours,
                        "raw_world_steps_per_s": raw,
                        "native_over_raw": ours / raw,
                    }
                )
                print(
                    f"  towel {res}x{res}, B={b:3d}: envs {ours:8.1f}  raw mujoco.batch {raw:8.1f} "
                    f"world-steps/s  ratio {ours / raw:.3f}"
                )
        main_row = next(r for r in rows if r["resolution"] == 25 and r["nworld"] == 64)
        keys = ("native_world_steps_per_s", "raw_world_steps_per_s", "native_over_raw")
        record.update({k: main_row[k] for k in keys})
        record["rows"] = rows
    if "contact" in sections:
        rates = bench_contact(16, nstep // 2, args.threads)
        ratio = rates["vertex"] / rates["element"]
        print(
            f"  table contact, crumpled towel 25x25, B= 16: vertex spheres {rates['vertex']:8.1f}  "
            f"flex elements {rates['element']:8.1f} world-steps/s  ratio {ratio:.2f}"
        )
        record["contact"] = {f"{c}_world_steps_per_s": r for c, r in rates.items()}
        record["contact"]["vertex_over_element"] = ratio
    if "mjx" in sections:
        record["mjx_world_steps_per_s"] = mjx_rate = bench_mjx(16, 5 if args.quick else 20)
        print(f"  mjx (warp, CPU) towel 15x15, B=16: {mjx_rate:8.1f} world-steps/s")
    if "episode" in sections:
        ep = bench_episode(4 if args.quick else 16, args.threads, pulls=2 if args.quick else 10)
        print(
            f"  episode (crumple + pulls + renders, 25x25, B={4 if args.quick else 16}): "
            f"{ep['episode_steps']:.0f} steps (crumple {ep['crumple_steps']:.0f}, "
            f"{ep['steps_per_action']:.0f} per action), {ep['episode_wall_s']:.1f} s wall, "
            f"renders {ep['render_s']:.1f} s -> {ep['episodes_per_hour']:.0f} episodes/hour"
        )
        record.update(episode_steps=ep["episode_steps"], episodes_per_hour=ep["episodes_per_hour"])
        record["episode"] = ep
    append_row(args.json, record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
