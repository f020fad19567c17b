"""Benchmark the perception against a NumPy/SciPy/scikit-image reference, in one process.

    python experiments/bench_perception.py [--batch 1 16] [--repeats 5] [--json FILE] [--skip-full]

Input: 480×640 synthetic wrinkled garments (1.5 mm pixels, 12 seeded wrinkles each), seen from
above by a depth camera. Two benchmarks, each against ``experiments/reference_numpy.py`` (the same
stages written with NumPy/SciPy/skimage, one frame at a time) in the same run:

* low/mid level: surface_curvatures + shape_types + ridges + wrinkle_contours on height maps
  (vmapped; for batches, also looped over the frames with ``lax.map`` one, two or four at a time);
* full: ``perceive`` (height map with a fitted table plane → wrinkles, triplets, pull distance,
  grasp candidates) on depth frames.

jaxcloth is compiled ahead of time, vmapped over the batch and timed with ``block_until_ready``
(best of ``--repeats``). Prints ms per frame for both and the ratio, checks that both found the
same things, and appends one JSON row (machine, config, times).
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _bench import append_row

sys.path.insert(0, str(Path(__file__).resolve().parent))
import reference_numpy as ref  # noqa: E402

from jaxcloth import synthetic  # noqa: E402
from jaxcloth.geometry import (  # noqa: E402
    PerceptionParams,
    perceive,
    perceive_batch,
    ridges,
    shape_types,
    surface_curvatures,
    wrinkle_contours,
)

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


def bench_full(args):
    """The whole ``perceive`` on depth frames, against the NumPy reference of the same stages."""
    heights = make_heights(max(args.batch), seed=100)
    frames = [synthetic.top_down_frame(h.astype(np.float64), SPACING) for h in heights]
    plane_fit = PerceptionParams(plane_threshold=0.0015, spacing=SPACING)
    t_ref, ref_out = [], None
    for fr in frames[:2]:
        plane = np.array([0.0, 0.0, 1.0, 0.0])
        t0 = time.perf_counter()
        out = ref.perceive(
            np.asarray(fr.depth, np.float64),
            np.asarray(fr.valid),
            np.asarray(fr.K, np.float64),
            np.asarray(fr.T_world_cam, np.float64),
            plane,
            SPACING,
        )
        t_ref.append(time.perf_counter() - t0)
        ref_out = ref_out or out
    ref_ms = 1e3 * float(np.median(t_ref))
    print(
        f"full perceive, {SHAPE[0]}x{SHAPE[1]} depth frames "
        "(table plane fitted by jaxcloth; given to the reference)"
    )
    print(f"  reference (NumPy/SciPy/skimage): {ref_ms:8.1f} ms/frame")
    rows = []
    batch_all = jax.tree.map(lambda *x: jnp.stack(x), *frames)
    for b in args.batch:
        fb = jax.tree.map(lambda x, b=b: x[:b], batch_all)
        t = time_call(lambda x: perceive_batch(x, plane_fit), fb, repeats=args.repeats)
        vm = jax.jit(jax.vmap(perceive, in_axes=(0, None))).lower(fb, plane_fit).compile()
        tv = time_call(vm, fb, plane_fit, repeats=2)
        ms, ms_v = 1e3 * t / b, 1e3 * tv / b
        rows.append(
            {
                "batch": b,
                "jaxcloth_ms_per_frame": ms,
                "jaxcloth_vmap_ms_per_frame": ms_v,
                "reference_ms_per_frame": ref_ms,
                "speedup": ref_ms / ms,
            }
        )
        print(
            f"  jaxcloth batch {b:3d} (perceive_batch): {ms:8.1f} ms/frame   speedup x{ref_ms / ms:5.1f}"
            f"   (jax.vmap(perceive): {ms_v:.1f} ms/frame)"
        )
    f0 = perceive(frames[0], plane_fit)
    ours = sorted(float(v) for v, ok in zip(f0.wrinkles.volume, f0.wrinkles.valid) if ok)[::-1]
    refs, _ = ref_out
    # the truth of frame 0: its wrinkles' length x triplet width x triplet height (they overlap:
    # the count is the generator's; experiments/bench_perception_accuracy.py scores separated ones)
    truth = sorted(w.length * w.width * w.height for w in synthetic.random_wrinkles(12, 100, extent=0.6))
    agree = {
        "wrinkles_jaxcloth": len(ours),
        "wrinkles_reference": len(refs),
        "wrinkles_true": len(truth),
        "largest_volume_jaxcloth": ours[0] if ours else 0.0,
        "largest_volume_reference": float(refs[0]["volume"]) if refs else 0.0,
        "largest_volume_true": truth[-1],
    }
    print(
        f"  frame 0: {agree['wrinkles_jaxcloth']} wrinkles (reference {agree['wrinkles_reference']}, "
        f"true {agree['wrinkles_true']}), largest volume {agree['largest_volume_jaxcloth'] * 1e6:.1f} cm³ "
        f"(reference {agree['largest_volume_reference'] * 1e6:.1f}, true {truth[-1] * 1e6:.1f} cm³)"
    )
    return rows, agree


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", type=Path, default=Path("results/bench_perception.jsonl"))
    parser.add_argument("--skip-full", action="store_true", help="only the low/mid-level stages")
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
        if b > 1:  # the same kernels looped over the frames in one compiled call, chunk by chunk
            for chunk in (1, 2, 4):
                looped = jax.jit(lambda x, c=chunk: jax.lax.map(kernels, x, batch_size=c)).lower(x).compile()
                tl = time_call(looped, x, repeats=args.repeats)
                rows[-1][f"lax_map_chunk{chunk}_ms_per_frame"] = 1e3 * tl / b
                print(f"    lax.map, {chunk} frame(s) at a time:  {1e3 * tl / b:8.1f} ms/frame")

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

    full_rows, full_agree = ([], {}) if args.skip_full else bench_full(args)

    record = {
        "benchmark": "perception",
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
        "full_perceive": full_rows,
        "full_agreement": full_agree,
    }
    append_row(args.json, record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
