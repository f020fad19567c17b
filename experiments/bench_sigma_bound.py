"""What the kernels' bound ``sigma_max`` costs: ``perceive`` with the bound at its ladder step (the
default) against one bound of 16 mm for every sigma (one compiled program over 2–16 mm).

    python experiments/bench_sigma_bound.py [--sigmas 0.002 0.004 0.008] [--repeats 5] [--json FILE]

A 480 × 640 synthetic wrinkled garment (1.5 mm pixels), seen from above. Per sigma and bound:
the first call (the compile, or a load from the compilation cache), the best of ``--repeats``
calls after it, the ratio of the 16 mm bound's time to the ladder's, and the wrinkles found (the
bound sizes the Gaussian windows, so it can move a result). Appends one JSON row.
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
import numpy as np
from _bench import append_row

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_perception import SPACING, make_heights  # noqa: E402

from jaxcloth import synthetic  # noqa: E402
from jaxcloth.geometry import AUTO_SIGMA_MAX, PerceptionParams, perceive  # noqa: E402


def timed(frame, params, repeats: int) -> tuple[float, float, int]:
    """``(first call s, best call s, wrinkles)``."""
    t0 = time.perf_counter()
    f = jax.block_until_ready(perceive(frame, params))
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(perceive(frame, params))
        best = min(best, time.perf_counter() - t0)
    return first, best, int(np.sum(np.asarray(f.wrinkles.valid)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sigmas", type=float, nargs="+", default=[0.002, 0.004, 0.008])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", type=Path, default=Path("results/bench_sigma_bound.jsonl"))
    args = p.parse_args(argv)
    frame = synthetic.top_down_frame(make_heights(1, seed=100)[0].astype(np.float64), SPACING)
    rows = []
    print(f"perceive, 480x640, bound at the ladder step vs {1e3 * AUTO_SIGMA_MAX:.0f} mm")
    for sigma in args.sigmas:
        row = {"sigma": sigma}
        for name, bound in (("ladder", None), ("fixed", AUTO_SIGMA_MAX)):
            params = PerceptionParams(sigma=sigma, sigma_max=bound, plane_threshold=0.0015)
            first, best, n = timed(frame, params, args.repeats)
            row[name] = {
                "sigma_max": params.sigma_max,
                "first_call_s": first,
                "ms": 1e3 * best,
                "wrinkles": n,
            }
        row["ratio"] = row["fixed"]["ms"] / row["ladder"]["ms"]
        rows.append(row)
        lad, fix = row["ladder"], row["fixed"]
        print(
            f"  sigma {1e3 * sigma:4.1f} mm: ladder bound {1e3 * lad['sigma_max']:5.2f} mm "
            f"{lad['ms']:6.1f} ms "
            f"(first call {lad['first_call_s']:.1f} s, {lad['wrinkles']} wrinkles); 16 mm bound "
            f"{fix['ms']:6.1f} ms (first {fix['first_call_s']:.1f} s, {fix['wrinkles']} wrinkles): "
            f"x{row['ratio']:.2f}"
        )
    append_row(
        args.json,
        {
            "benchmark": "sigma_bound",
            "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "machine": {"platform": platform.platform(), "cores": os.cpu_count(), "jax": jax.__version__},
            "rows": rows,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
