"""What the kernels' bound ``sigma_max`` costs: ``perceive`` with the default bound,
:data:`~jaxcloth.geometry.DEFAULT_SIGMA_MAX` (16 mm: one compiled program over 2–16 mm), against
the bound at the sigma's own ladder step (:func:`~jaxcloth.geometry.sigma_ladder`: the smallest
program that holds it).

    python experiments/bench_sigma_bound.py [--sigmas 0.002 0.004 0.008 0.0125] [--repeats 7] [--json FILE]

A 480 × 640 synthetic wrinkled garment (1.5 mm pixels), seen from above. Per sigma and bound:
the first call (the compile, or a load from the compilation cache), then ``--repeats`` calls of
each bound in turn (alternating, so that the machine's drift falls on both alike): the median
and best ms, the ratio of the default bound's median to the ladder's, and the wrinkles found
(the bound sizes the Gaussian windows, whose extra taps are the Gaussian's tail, so it can move
a result). Appends one JSON row.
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
import warnings
from pathlib import Path

import jax
import numpy as np
from _bench import append_row

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_perception import SPACING, make_heights  # noqa: E402

from jaxcloth import synthetic  # noqa: E402
from jaxcloth.geometry import (  # noqa: E402
    DEFAULT_SIGMA_MAX,
    PerceptionParams,
    RecompileWarning,
    perceive,
    sigma_ladder,
)


def first_call(frame, params) -> tuple[float, int]:
    """``(first call s, wrinkles)``."""
    t0 = time.perf_counter()
    f = jax.block_until_ready(perceive(frame, params))
    return time.perf_counter() - t0, int(np.sum(np.asarray(f.wrinkles.valid)))


def alternating(frame, params: dict, repeats: int) -> dict[str, list[float]]:
    """Seconds of ``repeats`` calls of each params, in turn."""
    times = {name: [] for name in params}
    for _ in range(repeats):
        for name, p in params.items():
            t0 = time.perf_counter()
            jax.block_until_ready(perceive(frame, p))
            times[name].append(time.perf_counter() - t0)
    return times


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sigmas", type=float, nargs="+", default=[0.002, 0.004, 0.008, 0.0125])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--json", type=Path, default=Path("results/bench_sigma_bound.jsonl"))
    args = p.parse_args(argv)
    warnings.simplefilter("ignore", RecompileWarning)  # every bound here is a new program, on purpose
    frame = synthetic.top_down_frame(make_heights(1, seed=100)[0].astype(np.float64), SPACING)
    rows = []
    print(f"perceive, 480x640, the default bound ({1e3 * DEFAULT_SIGMA_MAX:.0f} mm) vs its ladder step")
    for sigma in args.sigmas:
        params = {
            "ladder": PerceptionParams(sigma=sigma, sigma_max=sigma_ladder(sigma), plane_threshold=0.0015),
            "default": PerceptionParams(sigma=sigma, plane_threshold=0.0015),
        }
        row = {"sigma": sigma}
        for name, pp in params.items():
            first, n = first_call(frame, pp)
            row[name] = {"sigma_max": pp.sigma_max, "first_call_s": first, "wrinkles": n}
        for name, ts in alternating(frame, params, args.repeats).items():
            row[name].update(ms=1e3 * float(np.median(ts)), best_ms=1e3 * float(np.min(ts)))
        row["ratio"] = row["default"]["ms"] / row["ladder"]["ms"]
        rows.append(row)
        lad, dft = row["ladder"], row["default"]
        print(
            f"  sigma {1e3 * sigma:4.1f} mm: ladder bound {1e3 * lad['sigma_max']:5.2f} mm "
            f"{lad['ms']:6.1f} ms (best {lad['best_ms']:.1f}; first call {lad['first_call_s']:.1f} s, "
            f"{lad['wrinkles']} wrinkles); default bound {dft['ms']:6.1f} ms (best {dft['best_ms']:.1f}; "
            f"first {dft['first_call_s']:.1f} s, {dft['wrinkles']} wrinkles): x{row['ratio']:.2f}",
            flush=True,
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
