"""A picture of one frame's perception: shape types, ridges, contours, numbered wrinkles and grasp
candidates (:func:`overlay_png`)."""

from __future__ import annotations

import os

import numpy as np

__all__ = ["overlay_png", "disparity_png", "wrinkle_curve", "SHAPE_TYPE_COLOURS"]

#: one colour per shape type (cup … cap, then plane), in SHAPE_TYPES order
SHAPE_TYPE_COLOURS = (
    "#08306b",
    "#2171b5",
    "#d62728",
    "#ff9896",
    "#bbbbbb",
    "#ffdd71",
    "#ffbf00",
    "#8c564b",
    "#e377c2",
    "#f7f7f7",
)


def wrinkle_curve(wrinkles, i: int, spacing, n: int = 40) -> np.ndarray:
    """``(n, 2)`` grid ``(col, row)`` (fractional cells) of wrinkle ``i``'s fitted polynomial,
    from one frame's :class:`~jaxcloth.geometry.Wrinkles` and the height map's ``(dy, dx)``."""
    dy, dx = spacing
    u = np.linspace(-1, 1, n)
    c = np.asarray(wrinkles.polynomial[i])
    v = sum(c[k] * u**k for k in range(c.size))
    a = np.asarray(wrinkles.axis[i])
    perp = np.array([-a[1], a[0]])
    pts = np.asarray(wrinkles.centroid[i]) + (u * float(wrinkles.u_scale[i]))[:, None] * a + v[:, None] * perp
    return np.stack([pts[:, 0] / dx, pts[:, 1] / dy], -1)


def overlay_png(features, path: str | os.PathLike, *, top_candidates: int = 10) -> None:
    """Write a PNG of the shape types with ridges, contours, numbered wrinkles and grasp picks."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    from jaxcloth.geometry import SHAPE_TYPES

    f = features
    types = np.asarray(f.types)
    colours = list(SHAPE_TYPE_COLOURS)
    h, w = types.shape
    fig, ax = plt.subplots(figsize=(min(14, 4 + w / 60), min(10, 1 + h / 60)), constrained_layout=True)
    ax.imshow(types, cmap=ListedColormap(colours), vmin=-0.5, vmax=9.5, interpolation="nearest")
    # the table (outside the garment mask) greyed out: nothing there is perceived
    table = ~np.asarray(f.garment)
    ax.imshow(
        np.where(table, 1.0, np.nan), cmap=ListedColormap(["#9a9a9a"]), alpha=0.85, interpolation="nearest"
    )
    ys, xs = np.nonzero(np.asarray(f.contours))
    ax.scatter(xs, ys, s=0.2, c="#1f77b4")
    ys, xs = np.nonzero(np.asarray(f.ridges))
    ax.scatter(xs, ys, s=0.4, c="k")
    wr = f.wrinkles
    for i in np.nonzero(np.asarray(wr.valid))[0]:
        cells = wrinkle_curve(wr, i, f.height_map.spacing)
        ax.plot(cells[:, 0], cells[:, 1], "-", color="#2ca02c" if i else "#e41a1c", lw=2)
        mid = cells[len(cells) // 2]
        ax.text(
            mid[0],
            mid[1],
            str(i + 1),
            color="white",
            fontsize=9,
            weight="bold",
            bbox=dict(boxstyle="round,pad=0.15", fc="#e41a1c" if i == 0 else "#2ca02c", ec="none"),
        )
    g = f.grasp
    n = min(int(g.n_valid), top_candidates)
    tr = np.asarray(f.triplets.ridge)
    for r, j in enumerate(np.asarray(g.by_flatness)[:n]):
        ax.plot(tr[j, 1], tr[j, 0], marker="*", ms=12 if r == 0 else 7, color="#ff00ff", mec="k", mew=0.5)
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in colours]
    ax.legend(handles, SHAPE_TYPES, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=7)
    ax.set_title(
        f"{int(np.sum(np.asarray(wr.valid)))} wrinkles (1 = largest volume), halt={bool(f.halt)}; "
        "ridges black, contours blue, grasp candidates magenta"
    )
    ax.set_xticks([])
    ax.set_yticks([])
    fig.savefig(path, dpi=110)
    plt.close(fig)


def disparity_png(disparity, path: str | os.PathLike) -> None:
    """Write ``(H, W)`` disparity (px, NaN invalid) as a turbo-coloured PNG, its 1st to 99th
    percentile stretched over the colour map and invalid pixels black."""
    import cv2

    d = np.asarray(disparity, np.float32)
    ok = np.isfinite(d)
    lo, hi = np.percentile(d[ok], [1, 99]) if ok.any() else (0.0, 1.0)
    u8 = np.clip((np.nan_to_num(d, nan=lo) - lo) / max(hi - lo, 1e-6) * 255, 0, 255).astype(np.uint8)
    colour = cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)
    colour[~ok] = 0
    cv2.imwrite(str(path), colour)
