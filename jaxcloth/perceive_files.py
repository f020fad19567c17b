"""Perceiving depth files: one, or many in one call (``jaxcloth perceive``).

:func:`expand_inputs` turns files, folders and globs into the depth files they name;
:func:`perceive_files` perceives them one by one with one compiled perception per frame shape
and grid spacing (sigma is chosen per frame from its noise and creases inside the compiled
perception, so a new value does not recompile), writes each frame's JSON report and overlay, and
``summary.csv`` with one row per frame. A file that cannot be read or perceived is reported and
skipped; the others go on.
"""

from __future__ import annotations

import csv
import glob
import json
import os
import time
from pathlib import Path

import numpy as np

__all__ = [
    "DEPTH_SUFFIXES",
    "COLOUR_SUFFIXES",
    "expand_inputs",
    "load_colour",
    "colour_garment_mask",
    "perceive_file",
    "perceive_files",
    "SUMMARY_FIELDS",
]

#: the depth files :func:`jaxcloth.io.load_frame` reads
DEPTH_SUFFIXES = (".png", ".npy", ".ply", ".pcd")
#: the colour images ``--rgb`` reads (OpenCV)
COLOUR_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: the columns of ``summary.csv``
SUMMARY_FIELDS = (
    "stem",
    "source",
    "status",
    "wrinkles",
    "halt",
    "max_pull_m",
    "garment_area_m2",
    "mask",
    "sigma_m",
    "ms",
    "error",
)


def expand_inputs(items, suffixes=DEPTH_SUFFIXES) -> list[Path]:
    """The files named by ``items`` (files, folders, glob patterns), in order, each once.

    A folder stands for its files with one of ``suffixes`` (default :data:`DEPTH_SUFFIXES`),
    sorted; a glob for its sorted matches. A name that is none of these is kept, so that reading
    it reports it (a missing file is an error of that frame, not of the call).
    """
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in suffixes and q.is_file())
        elif not p.exists() and glob.has_magic(str(item)):
            out += [Path(q) for q in sorted(glob.glob(str(item))) if Path(q).is_file()]
        else:
            out.append(p)
    return list(dict.fromkeys(out))


def load_colour(path, shape) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 colour image (OpenCV's BGR order) registered to a depth frame of
    ``shape`` ``(H, W)``: the same pixels. Raises :class:`~jaxcloth.io.InputError` naming the
    problem (unreadable file, another size)."""
    import cv2

    from jaxcloth.errors import InputError

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{path}: cannot read a colour image (missing, or not an image)")
    if img.shape[:2] != tuple(shape):
        raise InputError(
            f"{path}: the colour image is {img.shape[1]}x{img.shape[0]} px, the depth {shape[1]}x{shape[0]}: "
            "--rgb needs a colour image registered to the depth frame (the same pixels)"
        )
    return img


def colour_garment_mask(image, frame, features, *, seed: int = 0, iterations: int = 3):
    """``(H, W)`` bool garment mask of a colour image registered to ``frame``, from colour.

    The table's colour model (:class:`jaxcloth.stereo.TableModel`, a Gaussian mixture) is trained
    on the pixels the depth calls table (valid depth outside the depth garment mask of
    ``features``, read back into the image); :func:`jaxcloth.stereo.segment` scores every pixel
    against it and GrabCut refines the result (paper §III). Falls back to the depth mask when
    fewer than 1,000 pixels are table.
    """
    from jaxcloth.geometry import grid_mask_in_image
    from jaxcloth.stereo import TableModel, segment

    garment = np.asarray(grid_mask_in_image(features.garment, frame, features.height_map))
    table = np.asarray(frame.valid) & ~garment
    if table.sum() < 1000:
        return garment
    model = TableModel(seed=seed).fit(image, table)
    return segment(image, model, iterations=iterations)


def perceive_file(path, *, params=None, sigma=None, intrinsics=None, depth_scale=None, rgb=None):
    """Perceive one depth file. Returns ``(features, report, notes, sigma, ms)``.

    ``params`` (a :class:`~jaxcloth.geometry.PerceptionParams`) gives every other setting and
    the kernels' bound ``sigma_max`` (a larger sigma raises it: see
    :meth:`~jaxcloth.geometry.PerceptionParams.replace`); ``sigma`` (m) None: from the frame's
    noise and creases, chosen inside the compiled perception (``sigma_auto``: the rule of
    :func:`~jaxcloth.geometry.suggest_sigma`, within ``[params.sigma, sigma_max]``, so that
    frames with new noise levels do not recompile; a frame whose rule asks for more than the
    default bound is perceived again with kernels sized for it, unless ``params`` already set
    ``sigma_auto`` and its bound). ``rgb``: a colour image
    registered to the depth (:func:`load_colour`): the garment mask comes from colour
    (:func:`colour_garment_mask`). ``ms`` is the wall time from the file(s) on disk to the JSON
    report, milliseconds.
    """
    from jaxcloth.geometry import PerceptionParams, perceive, suggest_sigma, table_plane
    from jaxcloth.io import load_frame
    from jaxcloth.report import features_to_json

    t0 = time.perf_counter()
    frame, notes = load_frame(path, intrinsics=intrinsics, depth_scale=depth_scale)
    image = None if rgb is None else load_colour(rgb, frame.depth.shape)
    params = params or PerceptionParams()
    plane = table_plane(frame, params)  # fitted once, for the grid spacing and the perception
    bound_given = params.sigma_auto  # the caller set the automatic choice's bound
    if sigma is None:  # chosen inside the compiled perception: one compile for every frame
        params = params.replace(sigma_auto=True)
    else:
        params = params.replace(sigma=sigma, sigma_auto=False)
    features = perceive(frame, params, plane=plane)
    if sigma is None:
        sigma = float(features.sigma)
        at_bound = sigma >= params.sigma_max * (1 - 1e-6)
        if at_bound and not bound_given:
            # noisier than the default bound holds: the rule's own sigma, with kernels sized
            # for it (one more compile for such frames)
            wanted = suggest_sigma(frame, plane=plane)
            if wanted > sigma * (1 + 1e-6):
                params = params.replace(sigma=wanted, sigma_auto=False)
                features = perceive(frame, params, plane=plane)
                notes.append(
                    f"the noise calls for sigma = {wanted * 1e3:.1f} mm, above the automatic bound "
                    f"{sigma * 1e3:.1f} mm: perceived with kernels for it (one more compile)"
                )
                sigma, at_bound = float(features.sigma), False
        notes.append(
            f"curvature smoothing sigma = {sigma * 1e3:.1f} mm, chosen for the depth noise and the "
            "surface's creases (--sigma)"
        )
        if at_bound:
            notes.append(
                f"sigma reached its bound sigma_max = {params.sigma_max * 1e3:.1f} mm (--sigma-max raises it)"
            )
    method = "depth"
    if image is not None:
        features = perceive(frame, params, plane=plane, garment=colour_garment_mask(image, frame, features))
        method = "colour"
        notes.append(f"garment mask from colour ({rgb}: table colour model and GrabCut)")
    report = features_to_json(features, source=str(path), notes=notes, mask_method=method)
    ms = (time.perf_counter() - t0) * 1e3
    return features, report, notes, float(sigma), ms


def _row(path, status, report=None, sigma=None, ms=None, error=""):
    row = dict.fromkeys(SUMMARY_FIELDS, "")
    row.update(stem=Path(path).stem, source=str(path), status=status, error=error)
    if report is not None:
        row.update(
            wrinkles=len(report["wrinkles"]),
            halt=report["halt"],
            max_pull_m=report["max_pull_distance_m"],
            garment_area_m2=report["garment"]["area_m2"],
            mask=report["garment"]["method"],
            sigma_m=sigma,
            ms=round(ms, 1),
        )
    return row


def perceive_files(
    paths,
    out,
    *,
    sigma=None,
    intrinsics=None,
    depth_scale=None,
    overlays=True,
    progress=True,
    params=None,
    rgb=(),
) -> list[dict]:
    """Perceive several depth files; write ``OUT/<stem>/perception.json``, ``overlay.png`` and
    ``OUT/summary.csv`` (:data:`SUMMARY_FIELDS`, written as the frames go).

    ``rgb``: colour images registered to the depth frames, matched by file stem (a depth file
    without one keeps the mask from depth). Two inputs with one stem get ``<stem>``,
    ``<stem>-2``, … folders. Returns the summary rows; a failed frame's row has ``status``
    ``"error"`` and the one-line ``error``.
    """
    from tqdm.auto import tqdm

    from jaxcloth.errors import InputError
    from jaxcloth.geometry import PerceptionParams
    from jaxcloth.overlay import overlay_png

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    params = params or PerceptionParams()
    colour = {Path(c).stem: Path(c) for c in rgb}
    rows, used = [], set()
    with open(out / "summary.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=SUMMARY_FIELDS)
        writer.writeheader()
        for path in tqdm(paths, desc="frames", unit="frame", disable=not progress):
            stem, k = Path(path).stem, 2
            name = stem
            while name in used:
                name, k = f"{stem}-{k}", k + 1
            used.add(name)
            try:
                features, report, _, s, ms = perceive_file(
                    path,
                    params=params,
                    sigma=sigma,
                    intrinsics=intrinsics,
                    depth_scale=depth_scale,
                    rgb=colour.get(Path(path).stem),
                )
            except (InputError, ValueError, OSError) as e:
                row = _row(path, "error", error=str(e).splitlines()[0] if str(e) else type(e).__name__)
            else:
                d = out / name
                d.mkdir(exist_ok=True)
                (d / "perception.json").write_text(json.dumps(report, indent=2))
                if overlays:
                    overlay_png(features, d / "overlay.png")
                row = _row(path, "ok", report, s, ms)
            rows.append(row)
            writer.writerow(row)
            fh.flush()
            os.fsync(fh.fileno())
    return rows
