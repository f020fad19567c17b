"""Benchmark the JAX coarse-to-fine matcher against OpenCV's matchers on stereo pairs with ground truth.

    python experiments/bench_stereo.py --data ../shared/data/stereo [--json FILE] [--pairs a,b]

For each of the 8 primary pairs (the data README: flagged pairs are skipped) and each method —
jaxcloth (1-D search on these rectified pairs), jaxcloth_2d (also ±2 px vertically),
jaxcloth_fast (the occlusion check instead of the left-right check's second search, two row
bands on the two cores, a 5 × 5 census and a 5 × 5 median: ``MatchParams(lr_check=False,
occlusion_check=True, stripes=2, window=5, median=5)``),
StereoSGBM HH and 3WAY (blockSize 5, P1 600, P2 2400) and StereoBM (blockSize 11),
all run in this process with the same disparity range (the GT maximum rounded up to 16) — on
non-occluded pixels with ground truth (occlusion from the left GT with the README's z-buffer
test): bad-1.0 and bad-2.0 (% of pixels off by more than 1 / 2 px), MAE (px), density (valid
fraction before filling), mean |vertical disparity| (jaxcloth_2d; the others are 1-D) and
Mpix/s (best of 3 runs, after a warm-up that compiles). Invalid pixels are filled per row with
the smaller nearest valid neighbour before the error metrics, as the README's reference does.

Inputs. Each method gets the pair as stored (colour PNGs), as a user would pass it: jaxcloth
converts it to grey inside ``match`` (timed; ``jaxcloth_fast_grey`` is ``jaxcloth_fast`` given
the grey pair, ``to_gray`` outside the timing, as the grey SGBM variants are given theirs: the
same disparities), StereoSGBM matches all three channels
(``sgbm_hh_colour``, ``sgbm_3way_colour``; the data README's reference numbers are these: this
script reproduces them within 0.2 points, against 1.3-1.5 points more bad-2.0 on grey), and
StereoBM, which takes one channel, the grey images. ``sgbm_hh`` and ``sgbm_3way`` are StereoSGBM
on the grey images (8-bit, ``cv2.IMREAD_GRAYSCALE``): faster (about 1.6x for 3WAY) and less
accurate; the summary compares jaxcloth with both.

The jaxcloth methods share one two-thread pool (``match(..., executor=...)``, a camera loop's
use; OpenCV keeps its own pool too): without it each call starts its threads.

JSON (appended to FILE): per method the means over pairs, e.g.
``{"jaxcloth": {"bad1": ..., "bad2": ..., "mae": ..., "density": ..., "mpix_s": ...}, ...}``.
The data is read from its folder and never copied.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import argparse
import functools
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from _bench import append_row

PRIMARY = (
    "mb2001_tsukuba", "mb2001_venus", "mb2003_teddy", "mb2003_cones",
    "mb2006half_aloe", "mb2006half_flowerpots", "eth3d_playground", "eth3d_terrace",
)  # fmt: skip
GT_SCALE = {"mb2001_tsukuba": 16.0, "mb2001_venus": 8.0, "mb2003_teddy": 4.0, "mb2003_cones": 4.0}


def read_pfm(path: Path) -> np.ndarray:
    with path.open("rb") as f:
        kind = f.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise ValueError(f"{path}: not a PFM file")
        w, h = (int(v) for v in f.readline().split())
        scale = float(f.readline())
        data = np.frombuffer(f.read(), "<f4" if scale < 0 else ">f4")
    ch = 3 if kind == b"PF" else 1
    return np.flipud(data.reshape(h, w, ch)[..., 0] if ch == 3 else data.reshape(h, w)).astype(np.float32)


def load_images(folder: Path, colour: bool = False):
    """Left and right: grey uint8 ``(H, W)`` (``cv2.IMREAD_GRAYSCALE``), or with ``colour`` RGB
    uint8 ``(H, W, 3)``."""
    for f in ("left.png", "right.png"):
        if not (folder / f).exists():
            raise FileNotFoundError(f"{folder / f} is missing")
    if colour:  # OpenCV reads BGR
        return tuple(
            cv2.cvtColor(cv2.imread(str(folder / f)), cv2.COLOR_BGR2RGB) for f in ("left.png", "right.png")
        )
    return tuple(cv2.imread(str(folder / f), cv2.IMREAD_GRAYSCALE) for f in ("left.png", "right.png"))


def load_pair(folder: Path, colour: bool = False):
    """Left, right (:func:`load_images`) and the GT disparity ``(H, W)`` float32, px (NaN unknown)."""
    left, right = load_images(folder, colour)
    name = folder.name
    if (folder / "gt_left.pfm").exists():
        gt = read_pfm(folder / "gt_left.pfm")
        gt[~np.isfinite(gt)] = np.nan
    else:
        path = folder / ("gt_left.pgm" if (folder / "gt_left.pgm").exists() else "gt_left.png")
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw.ndim == 3:
            raw = raw[..., 0]
        gt = raw.astype(np.float32) / GT_SCALE.get(name, 2.0)
        gt[raw == 0] = np.nan
    return left, right, gt


def occlusion_mask(gt: np.ndarray) -> np.ndarray:
    """True where the left pixel is occluded in the right view (README's z-buffer test)."""
    H, W = gt.shape
    g = np.nan_to_num(gt, nan=-1e9)
    occ = np.zeros_like(gt, bool)
    xs = np.arange(W)
    occ |= (xs[None, :] - np.nan_to_num(gt, nan=0)) < 0
    for k in range(1, int(np.nanmax(gt)) + 2):
        shifted = np.full_like(g, -1e9)
        shifted[:, :-k] = g[:, k:]
        occ |= shifted - k > g + 0.5
    return occ


def fill_rows(d: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid pixels per row with the smaller of the nearest valid neighbours."""
    out = d.copy()
    H, W = d.shape
    idx = np.arange(W)
    for y in range(H):
        v = valid[y]
        if not v.any():
            out[y] = 0.0
            continue
        left_i = np.maximum.accumulate(np.where(v, idx, -1))
        right_i = np.minimum.accumulate(np.where(v, idx, W)[::-1])[::-1]
        lv = np.where(left_i >= 0, d[y, np.clip(left_i, 0, W - 1)], np.inf)
        rv = np.where(right_i < W, d[y, np.clip(right_i, 0, W - 1)], np.inf)
        out[y] = np.where(v, d[y], np.minimum(lv, rv))
    return out


def metrics(d, valid, gt, occ, dy=None):
    mask = np.isfinite(gt) & ~occ
    filled = fill_rows(np.where(valid, d, 0.0), valid)
    err = np.abs(filled - gt)[mask]
    out = {
        "bad1": float(100 * np.mean(err > 1.0)),
        "bad2": float(100 * np.mean(err > 2.0)),
        "mae": float(np.mean(err)),
        "density": float(np.mean(valid[mask])),
    }
    if dy is not None:
        out["mean_abs_vertical"] = float(np.nanmean(np.abs(dy[mask & valid])))
    return out


def _timed(fn, repeats=3):
    fn()  # warm-up (compiles)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best


#: the OpenCV methods: (matcher, input)
OPENCV = {
    "sgbm_hh_colour": ("sgbm_hh", "colour"),
    "sgbm_3way_colour": ("sgbm_3way", "colour"),
    "sgbm_hh": ("sgbm_hh", "grey"),
    "sgbm_3way": ("sgbm_3way", "grey"),
    "bm": ("bm", "grey"),
}


def run_opencv(kind, left, right, ndisp):
    """``kind``'s matcher (an :data:`OPENCV` matcher name) on the pair as given: disparity,
    valid mask and the best time, s."""
    if kind == "bm":
        m = cv2.StereoBM_create(numDisparities=ndisp, blockSize=11)
    else:
        mode = cv2.STEREO_SGBM_MODE_HH if kind == "sgbm_hh" else cv2.STEREO_SGBM_MODE_SGBM_3WAY
        m = cv2.StereoSGBM_create(0, ndisp, 5, P1=600, P2=2400, mode=mode)

    def fn():
        return m.compute(left, right)

    raw, dt = _timed(fn)
    d = raw.astype(np.float32) / 16.0
    return d, raw > m.getMinDisparity() * 16 - 1, dt


# MatchParams overrides of the jaxcloth methods
JAXCLOTH = {
    "jaxcloth": {},
    "jaxcloth_2d": {"max_vertical": 2},
    "jaxcloth_fast": {"lr_check": False, "occlusion_check": True, "stripes": 2, "median": 5, "window": 5},
}
JAXCLOTH["jaxcloth_fast_grey"] = JAXCLOTH["jaxcloth_fast"]  # the grey pair prepared outside the timing


@functools.cache
def _pool():
    """The one thread pool of every jaxcloth call (created on first use)."""
    import concurrent.futures

    return concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="bench-match")


def run_jaxcloth(left, right, ndisp, **overrides):
    import dataclasses

    from jaxcloth.stereo import MatchParams, match

    p = dataclasses.replace(MatchParams(), max_disparity=ndisp, **overrides)

    def fn():  # the images as given (colour: converted to grey inside match, in the time)
        r = match(left, right, p, executor=_pool())
        r.dx.block_until_ready()
        return r

    r, dt = _timed(fn)
    return np.nan_to_num(np.asarray(r.dx)), np.asarray(r.valid), np.asarray(r.dy), dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("../shared/data/stereo"))
    ap.add_argument("--json", type=Path, default=Path("results/bench_stereo.jsonl"))
    ap.add_argument("--pairs", default=",".join(PRIMARY))
    ap.add_argument("--methods", default=",".join([*JAXCLOTH, *OPENCV]))
    args = ap.parse_args(argv)
    if not args.data.is_dir():
        print(f"bench_stereo: error: data folder not found: {args.data}", file=sys.stderr)
        return 2
    methods = args.methods.split(",")
    unknown = [m for m in methods if m not in (*JAXCLOTH, *OPENCV)]
    if unknown:
        print(f"bench_stereo: error: unknown method(s): {', '.join(unknown)}", file=sys.stderr)
        return 2
    cv2.setNumThreads(os.cpu_count() or 1)
    from jaxcloth.stereo.matcher import to_gray

    per = {m: [] for m in methods}
    print(
        f"{'pair':24} {'method':16} {'bad1%':>7} {'bad2%':>7} {'MAE':>6} {'dens':>5} {'|dy|':>5} "
        f"{'Mpix/s':>7}"
    )
    for name in args.pairs.split(","):
        left, right, gt = load_pair(args.data / name)
        grey, colour = (left, right), load_images(args.data / name, colour=True)
        occ = occlusion_mask(gt)
        ndisp = int(16 * np.ceil((np.nanmax(gt) + 1) / 16))
        mpix = left.size / 1e6
        for m in methods:
            if m in JAXCLOTH:
                pair = tuple(map(to_gray, colour)) if m.endswith("_grey") else colour
                d, v, dy, dt = run_jaxcloth(*pair, ndisp, **JAXCLOTH[m])
                r = metrics(d, v, gt, occ, dy)
            else:
                kind, inputs = OPENCV[m]
                d, v, dt = run_opencv(kind, *(colour if inputs == "colour" else grey), ndisp)
                r = metrics(d, v, gt, occ)
            r["mpix_s"] = mpix / dt
            per[m].append(r)
            print(
                f"{name:24} {m:16} {r['bad1']:7.2f} {r['bad2']:7.2f} {r['mae']:6.3f} {r['density']:5.3f} "
                f"{r.get('mean_abs_vertical', float('nan')):5.2f} {r['mpix_s']:7.2f}"
            )
    means = {m: {k: float(np.mean([r[k] for r in rs])) for k in rs[0]} for m, rs in per.items() if rs}
    print("\nmean over pairs")
    for m, r in means.items():
        print(
            f"  {m:16} bad1 {r['bad1']:6.2f} %  bad2 {r['bad2']:6.2f} %  MAE {r['mae']:.3f}  "
            f"density {r['density']:.3f}  {r['mpix_s']:.2f} Mpix/s"
        )
    for name in ("jaxcloth", "jaxcloth_fast", "jaxcloth_fast_grey"):
        for ref, what in (("sgbm_3way_colour", "colour"), ("sgbm_3way", "grey")):
            if name in means and ref in means:
                j, s = means[name], means[ref]
                print(
                    f"  {name} / SGBM 3WAY ({what}) throughput: {j['mpix_s'] / s['mpix_s']:.2f}x; "
                    f"bad-2.0 {j['bad2']:.2f} vs {s['bad2']:.2f}"
                )
    row = dict(
        means, benchmark="stereo", time=time.strftime("%Y-%m-%dT%H:%M:%S"), pairs=args.pairs.split(",")
    )
    append_row(args.json, row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
