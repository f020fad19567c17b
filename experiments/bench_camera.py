"""Benchmark the perception as a real camera's control loop: PNG on disk → features JSON.

    python experiments/bench_camera.py [FOLDER_OR_PNG ...] [--passes 5] [--no-first]
        [--json results/bench_camera.jsonl]

Inputs: 16-bit depth PNGs (default: the shared real Kinect-class depth frames,
``../shared/data/real/clopema_ctu/cloD*.png``). Batch 1, frame by frame, after a warm-up pass
(one compile per frame shape and grid-spacing step). Each timed pass perceives every frame with its own
noise-chosen sigma (``PerceptionParams(sigma_auto=True)``: chosen inside the compiled
perception from its own height map) and with every threshold jittered by up to ±20 % (a camera
loop that tunes them live); the compile counts before and after show whether anything
recompiled. Breakdown per frame: load, plane (the jitted table-plane fit, done once and given to
the perception), perceive (the whole jitted perception, sigma and garment mask included; the
two are also timed apart on the frame's height map, outside the end-to-end time), JSON; end to
end is load → JSON. The NumPy reference (``reference_numpy.py``) runs the same frames once for
the ratio. ``--no-first`` skips the first-result test: a new process to its first result, with
an empty (cold) and then a filled (warm) compilation cache. Targets (issue 24): ≤ 60 ms per
frame end to end, no recompiles, ≤ 5 s to the first result with a warm cache.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _bench import append_row

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / ".." / "shared" / "data" / "real" / "clopema_ctu"

FIRST = """
import time; t0 = time.perf_counter()
from jaxcloth.compile_cache import enable_compilation_cache; enable_compilation_cache()
from jaxcloth.perceive_files import perceive_file
perceive_file({path!r})
print(time.perf_counter() - t0)
"""


def first_result(path: Path, cache: str) -> float:
    """Seconds from a new Python process's start to its first features JSON."""
    env = dict(os.environ, JAXCLOTH_CACHE_DIR=cache)
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-c", FIRST.format(path=str(path))],
        env=env,
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    if out.returncode != 0:
        raise RuntimeError(out.stderr.strip().splitlines()[-1])
    return time.perf_counter() - t0


def machine_check_ms(reps: int = 7) -> float:
    """Median milliseconds of a fixed workload that uses both cores as XLA does (a jitted 1024²
    float32 matmul and 2^20 elementwise sines): this shared machine's speed drifts by tens of
    per cent within minutes, so runs are compared beside this figure."""
    import jax
    import jax.numpy as jnp

    x = jnp.asarray(np.random.default_rng(0).random((1024, 1024)), jnp.float32)
    f = jax.jit(lambda a: jnp.sin(a @ a).sum())
    f(x).block_until_ready()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f(x).block_until_ready()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)) * 1e3


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("inputs", nargs="*", default=[str(DEFAULT / "cloD*.png")])
    p.add_argument("--passes", type=int, default=5)
    p.add_argument("--no-first", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=Path("results/bench_camera.jsonl"))
    args = p.parse_args(argv)

    import jax

    from jaxcloth.compile_cache import enable_compilation_cache

    enable_compilation_cache()
    from jaxcloth.errors import InputError
    from jaxcloth.geometry import (
        PerceptionParams,
        auto_sigma,
        compiled_count,
        garment_mask,
        grid_spacing,
        height_map,
        perceive,
        suggest_sigma,
        table_plane,
    )
    from jaxcloth.io import load_frame, read_depth_image
    from jaxcloth.perceive_files import expand_inputs
    from jaxcloth.report import features_to_json

    def is_depth(q) -> bool:  # a folder may hold the colour images beside the depth
        try:
            read_depth_image(q)
            return True
        except InputError:
            return False

    pngs = [q for q in expand_inputs(args.inputs) if q.suffix.lower() == ".png"]
    paths = [q for q in pngs if is_depth(q)]
    if len(paths) < len(pngs):
        other = sorted(set(pngs) - set(paths))
        print(f"skipping {len(other)} PNGs that are not 16-bit single-channel depth ({other[0].name}, ...)")
    if not paths:
        print("no 16-bit PNG inputs", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    leaves = [n for n in PerceptionParams.sweep_names() if n != "sigma"]
    base = PerceptionParams(sigma_auto=True)
    mask_jit = jax.jit(lambda h, v, spacing: garment_mask(h, v, spacing), static_argnums=2)
    sigma_jit = jax.jit(
        lambda h, v, spacing: auto_sigma(h, v, spacing, maximum=base.sigma_max), static_argnums=2
    )
    hm_jit = jax.jit(lambda f, pl_, spacing: height_map(f, plane=pl_, spacing=spacing), static_argnums=2)

    def one(path, jitter):
        t = [time.perf_counter()]
        frame, notes = load_frame(path)
        jax.block_until_ready(frame.depth)
        t.append(time.perf_counter())
        plane = table_plane(frame).block_until_ready()
        t.append(time.perf_counter())
        features = perceive(frame, base.replace(**jitter), plane=plane)
        jax.block_until_ready(features)
        t.append(time.perf_counter())
        features_to_json(features, source=str(path), notes=notes)
        t.append(time.perf_counter())
        spacing = grid_spacing(frame, plane)
        hm = hm_jit(frame, plane, spacing)
        jax.block_until_ready(hm)
        apart = {}
        for name, fn in (("mask", mask_jit), ("sigma", sigma_jit)):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(hm.height, hm.valid, spacing))
            apart[name] = (time.perf_counter() - t0) * 1e3
        d = np.diff(t) * 1e3
        return dict(load=d[0], plane=d[1], perceive=d[2], json=d[3], total=t[-1] - t[0], **apart)

    def jitter():
        return {n: float(getattr(base, n)) * float(rng.uniform(0.8, 1.2)) for n in leaves}

    t0 = time.perf_counter()
    for q in paths:  # warm-up: compiles
        one(q, {})
    warm_s = time.perf_counter() - t0
    n_compiled = compiled_count()
    check_before = machine_check_ms()
    rows = [one(q, jitter()) for _ in range(args.passes) for q in paths]
    check = (check_before + machine_check_ms()) / 2
    recompiles = compiled_count() - n_compiled
    med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    med["total"] *= 1e3
    p90 = float(np.percentile([r["total"] * 1e3 for r in rows], 90))

    # the NumPy reference on the same frames (plane from jaxcloth, as in bench_perception)
    sys.path.insert(0, str(ROOT / "experiments"))
    import reference_numpy as ref

    ref_ms = []
    for q in paths:
        frame, _ = load_frame(q)
        plane = np.asarray(table_plane(frame))
        spacing = grid_spacing(frame, plane)
        sigma = suggest_sigma(frame)
        ta = time.perf_counter()
        arrays = [np.asarray(a) for a in (frame.depth, frame.valid, frame.K, frame.T_world_cam)]
        ref.perceive(*arrays, plane, float(spacing[0]), sigma=sigma)  # square cells
        ref_ms.append((time.perf_counter() - ta) * 1e3)
    ref_med = float(np.median(ref_ms))

    row = {
        "benchmark": "camera", "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "cores": os.cpu_count(),
        "frames": len(paths), "passes": args.passes, "median_ms": med, "p90_total_ms": p90,
        "recompiles": recompiles, "compiled_functions": n_compiled, "warmup_s": warm_s,
        "reference_ms": ref_med, "ratio": ref_med / med["perceive"], "machine_check_ms": check,
    }  # fmt: skip
    print(
        f"camera loop, {len(paths)} frames x {args.passes} passes, batch 1, sigma and thresholds varying:\n"
        f"  end to end (PNG -> JSON) median {med['total']:.1f} ms, p90 {p90:.1f} ms (target <= 60 ms)\n"
        f"  load {med['load']:.1f}, plane {med['plane']:.1f}, perceive {med['perceive']:.1f} (sigma and "
        f"garment mask included; alone: sigma {med['sigma']:.1f}, mask {med['mask']:.1f}), "
        f"JSON {med['json']:.1f} ms\n"
        f"  recompiles while timing: {recompiles} (compiled perceptions: {n_compiled}, one per shape and "
        f"spacing step; warm-up {warm_s:.1f} s)\n"
        f"  NumPy reference perceive: {ref_med:.0f} ms/frame; jaxcloth perceive {row['ratio']:.1f}x faster\n"
        f"  machine check (a fixed jitted matmul, around the timed passes): {check:.1f} ms"
    )
    if not args.no_first:
        with tempfile.TemporaryDirectory() as d:
            cold = first_result(paths[0], d)
            warm = first_result(paths[0], d)
        row["first_result_cold_s"], row["first_result_warm_s"] = cold, warm
        print(
            f"  first result in a new process: cold cache {cold:.1f} s, warm cache {warm:.1f} s "
            "(target <= 5 s)"
        )
    append_row(args.json, row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
