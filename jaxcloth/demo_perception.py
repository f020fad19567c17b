"""Demo: run the perception kernels on a depth map and write a picture of what they found.

    python -m jaxcloth.demo_perception [DEPTH.npy|DEPTH.png] [--out DIR] [--fx F] [--depth-scale S]

Without a file, a synthetic garment with known wrinkles is generated (seeded). Prints a summary
of the shape types, ridges and contours and writes ``DIR/perception.png``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np


def _load(path: Path, fx: float | None, depth_scale: float | None):
    from jaxcloth.geometry import DepthFrame, intrinsics_matrix

    if not path.exists():
        raise SystemExit(f"error: depth file not found: {path}")
    if path.suffix == ".npy":
        depth = np.load(path)
    elif path.suffix == ".png":
        import cv2

        depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if depth is None or depth.ndim != 2:
            raise SystemExit(f"error: {path} is not a single-channel depth PNG")
        depth_scale = 0.001 if depth_scale is None else depth_scale
    else:
        raise SystemExit(f"error: unknown depth file type {path.suffix!r} (use .npy or .png)")
    h, w = depth.shape
    f = fx if fx is not None else 575.0  # Kinect-v1 class sensor, nominal
    return DepthFrame.from_depth(
        depth, intrinsics_matrix(f, f, (w - 1) / 2, (h - 1) / 2), depth_scale=depth_scale
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("depth", nargs="?", type=Path, help="depth map (.npy metres or 16-bit .png mm)")
    parser.add_argument("--out", type=Path, default=Path("results/demo"))
    parser.add_argument("--fx", type=float, default=None, help="focal length, pixels (default 575)")
    parser.add_argument("--depth-scale", type=float, default=None, help="metres per depth unit")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    os.environ.setdefault("MPLBACKEND", "Agg")
    import jax

    from jaxcloth import synthetic
    from jaxcloth.geometry import (
        SHAPE_TYPES,
        height_map,
        ridges,
        shape_types,
        surface_curvatures,
        wrinkle_contours,
    )

    if args.depth is None:
        spacing = 0.002
        wrinkles = synthetic.random_wrinkles(5, args.seed, extent=0.35)
        z = synthetic.wrinkled_surface((300, 400), spacing, wrinkles, garment=(0.6, 0.45))
        frame = synthetic.top_down_frame(z, spacing)
        source = f"synthetic garment, {len(wrinkles)} wrinkles (seed {args.seed})"
    else:
        frame = _load(args.depth, args.fx, args.depth_scale)
        source = str(args.depth)

    t0 = time.perf_counter()
    hm = height_map(frame)
    sp = hm.spacing

    @jax.jit
    def kernels(h, v):
        curv = surface_curvatures(h, sp, valid=v, filled=True)
        types = shape_types(curv.k_max, curv.k_min, valid=v)
        return (
            curv.k_max,
            types,
            ridges(curv, types=types),
            wrinkle_contours(h, sp, valid=v, filled=True),
        )

    k_max, types, crest, contours = jax.block_until_ready(kernels(hm.height, hm.valid))
    elapsed = time.perf_counter() - t0
    types, crest, contours = (np.asarray(a) for a in (types, crest, contours))

    print(f"jaxcloth demo: {source}")
    print(
        f"  grid {types.shape[0]}x{types.shape[1]}, spacing {sp[1] * 1e3:.2f} mm, "
        f"valid {float(np.mean(hm.valid)) * 100:.1f} %, table plane n={np.round(np.asarray(hm.plane[:3]), 3)}"
    )
    print(f"  height range {float(np.min(hm.height)) * 100:.2f} .. {float(np.max(hm.height)) * 100:.2f} cm")
    counts = np.bincount(types.ravel(), minlength=10) / types.size * 100
    print("  shape types (% of pixels): " + ", ".join(f"{n} {c:.1f}" for n, c in zip(SHAPE_TYPES, counts)))
    print(
        f"  ridge pixels {int(crest.sum())}, contour pixels {int(contours.sum())}, "
        f"max k_max {float(np.max(k_max)):.1f} 1/m"
    )
    print(f"  time (incl. compile) {elapsed:.2f} s")

    args.out.mkdir(parents=True, exist_ok=True)
    png = args.out / "perception.png"
    _plot(np.asarray(hm.height), types, crest, contours, png)
    print(f"  wrote {png}")
    return 0


def _plot(height, types, crest, contours, path):
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    from jaxcloth.geometry import SHAPE_TYPES
    from jaxcloth.overlay import SHAPE_TYPE_COLOURS

    colours = list(SHAPE_TYPE_COLOURS)
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.8), constrained_layout=True)
    im = ax[0].imshow(height * 100, cmap="viridis")
    fig.colorbar(im, ax=ax[0], label="height above table (cm)")
    ax[0].set_title("height map")
    ax[1].imshow(types, cmap=ListedColormap(colours), vmin=-0.5, vmax=9.5, interpolation="nearest")
    ys, xs = np.nonzero(contours)
    ax[1].scatter(xs, ys, s=0.3, c="#1f77b4", label="contours")
    ys, xs = np.nonzero(crest)
    ax[1].scatter(xs, ys, s=0.6, c="k", label="ridges")
    ax[1].set_title("shape types, ridges (black), contours (blue)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in colours]
    ax[1].legend(handles, SHAPE_TYPES, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=7)
    for a in ax:
        a.set_xticks([])
        a.set_yticks([])
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
