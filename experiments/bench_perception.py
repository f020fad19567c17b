"""Benchmark the perception kernels against a NumPy/SciPy/scikit-image reference, in one process.

    python experiments/bench_perception.py [--batch 1 16] [--repeats 5] [--json FILE]

Input: a 480×640 synthetic wrinkled garment height map (1.5 mm pixels, 12 seeded wrinkles).
Stages timed: surface_curvatures + shape_types + ridges + wrinkle_contours (jit, vmap over the
batch, compiled ahead of time, ``block_until_ready``) against the same stages in
``experiments/reference_numpy.py``, one frame at a time. Prints ms per frame for both and the
ratio, checks that both found the same ridges, and appends one JSON row (machine, config, times).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import reference_numpy as ref  # noqa: E402

from jaxcloth import synthetic  # noqa: E402
from jaxcloth.geometry import ridges, shape_types, surface_curvatures, wrinkle_contours  # noqa: E402

SHAPE = (480, 640)
SPACING = 0.0015


def make_heights(batch: int, seed: int = 0) -> np.ndarray:
    out = []
    for b in range(batch):
        wr = synthetic.random_wrinkles(12, seed + b, extent=0.6)
        out.append(synthetic.wrinkled_surface(SHAPE, SPACING, wr, garment=(0.8, 0.6)))
    return np.stack(out).astype(np.float32)


def kernels(h):
    curv = surface_curvatures(h, SPACING)
    types = shape_types(curv.k_max, curv.k_min, valid=curv.valid)
    return types, ridges(curv, types=types), wrinkle_contours(h, SPACING)


def time_call(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", type=Path, default=Path("results/bench_perception.jsonl"))
    args = parser.parse_args(argv)

    heights = make_heights(max(args.batch))
    # reference: NumPy/SciPy/skimage, one frame at a time (float64, as a user would write it)
    t_ref = []
    for i in range(min(3, len(heights))):
        t0 = time.perf_counter()
        r_types, r_ridges, r_contours = ref.low_mid_level(heights[i].astype(np.float64), SPACING)
        t_ref.append(time.perf_counter() - t0)
    ref_ms = 1e3 * float(np.median(t_ref))

    rows = []
    print(
        f"perception low/mid-level stages, {SHAPE[0]}x{SHAPE[1]}, {jax.devices()[0].platform}, "
        f"{os.cpu_count()} cores"
    )
    print(f"  reference (NumPy/SciPy/skimage): {ref_ms:8.1f} ms/frame")
    for b in args.batch:
        x = jnp.asarray(heights[:b])
        compiled = jax.jit(jax.vmap(kernels)).lower(x).compile()
        t = time_call(compiled, x, repeats=args.repeats)
        ms = 1e3 * t / b
        rows.append(
            {
                "batch": b,
                "jaxcloth_ms_per_frame": ms,
                "reference_ms_per_frame": ref_ms,
                "speedup": ref_ms / ms,
            }
        )
        print(f"  jaxcloth batch {b:3d}:               {ms:8.1f} ms/frame   speedup x{ref_ms / ms:5.1f}")

    # the two implementations must agree on what they found
    types, crest, cont = (np.asarray(a[0]) for a in jax.jit(jax.vmap(kernels))(jnp.asarray(heights[:1])))
    r_types, r_ridges, r_contours = ref.low_mid_level(heights[0].astype(np.float64), SPACING)
    agree = {
        "types": float(np.mean(types == r_types)),
        "ridges_jaccard": float((crest & r_ridges).sum() / max(1, (crest | r_ridges).sum())),
        "contours_jaccard": float((cont & r_contours).sum() / max(1, (cont | r_contours).sum())),
    }
    print(
        f"  agreement with the reference: types {agree['types']:.4f}, ridge Jaccard "
        f"{agree['ridges_jaccard']:.3f}, contour Jaccard {agree['contours_jaccard']:.3f}"
    )

    record = {
        "benchmark": "perception_low_mid",
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cores": os.cpu_count(),
            "jax": jax.__version__,
        },
        "config": {"shape": SHAPE, "spacing_m": SPACING, "repeats": args.repeats},
        "results": rows,
        "agreement": agree,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    with args.json.open("a") as f:
        f.write(json.dumps(record) + "\n")
    print(f"  appended a row to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
