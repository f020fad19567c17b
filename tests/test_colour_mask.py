"""The garment mask from colour (``--rgb``): masks between pixels and the grid, the table
colour model trained where depth sees the table, GrabCut, and the CLI's stem matching."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from jaxcloth import synthetic
from jaxcloth.geometry import PerceptionParams, grid_mask_in_image, image_mask_on_grid, perceive

SP = 0.003
SHAPE = (120, 160)
GARMENT = (0.27, 0.2)  # m, a rectangle centred on the grid


def _scene(seed=0, noise=0.0):
    """A garment on a table seen from 1 m: the depth frame, a registered colour image (BGR) and
    the garment's true pixels."""
    wr = synthetic.Wrinkle(angle=0.4, height=0.01, width=0.04, length=0.15)
    z = synthetic.wrinkled_surface(SHAPE, SP, [wr], garment=GARMENT, base=0.002)
    frame = synthetic.top_down_frame(z, SP, noise=noise, seed=seed)
    x, y = synthetic.grid_coordinates(SHAPE, SP)
    truth = (np.abs(x) <= GARMENT[0] / 2) & (np.abs(y) <= GARMENT[1] / 2)
    rng = np.random.default_rng(seed)
    img = np.where(truth[..., None], [150, 60, 40], [60, 110, 170]).astype(float)  # blue cloth, tan table
    img = np.clip(img + rng.normal(0, 8, img.shape), 0, 255).astype(np.uint8)
    return frame, img, truth


def _iou(a, b):
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_masks_between_pixels_and_grid_round_trip():
    frame, _, truth = _scene()
    f = perceive(frame, PerceptionParams(sigma=0.006))
    hm = f.height_map
    on_grid = np.asarray(image_mask_on_grid(truth, frame, hm))
    back = np.asarray(grid_mask_in_image(on_grid, frame, hm))
    assert _iou(back, truth) > 0.97
    # the depth mask read into the image is the garment too
    assert _iou(np.asarray(grid_mask_in_image(f.garment, frame, hm)), truth) > 0.9


def test_colour_mask_replaces_the_depth_mask():
    from jaxcloth.perceive_files import colour_garment_mask

    frame, img, truth = _scene(noise=0.0005)
    params = PerceptionParams(sigma=0.006)
    f = perceive(frame, params)
    colour = colour_garment_mask(img, frame, f)
    assert colour.shape == truth.shape and _iou(colour, truth) > 0.97
    g = perceive(frame, params, garment=colour)
    area = float(g.segmentation.area)
    assert area == pytest.approx(GARMENT[0] * GARMENT[1], rel=0.06)
    # ridges live on the garment: an empty colour mask leaves no wrinkle
    empty = perceive(frame, params, garment=np.zeros(truth.shape, bool))
    assert not np.asarray(empty.ridges).any() and not np.asarray(empty.wrinkles.valid).any()
    with pytest.raises(ValueError, match="bool mask of the frame's pixels"):
        perceive(frame, params, garment=np.zeros((10, 10), bool))


@pytest.mark.slow
def test_cli_rgb_matched_by_stem(tmp_path):
    from jaxcloth.cli import main

    d, c = tmp_path / "depth", tmp_path / "colour"
    d.mkdir()
    c.mkdir()
    for i in range(2):
        frame, img, _ = _scene(seed=i)
        np.save(d / f"f{i}.npy", np.asarray(frame.depth))
    cv2.imwrite(str(c / "f0.png"), img)  # f1 has no colour image: its mask comes from depth
    K = np.asarray(frame.K)
    intr = tmp_path / "k.json"
    intr.write_text(f'{{"fx": {K[0, 0]}, "fy": {K[1, 1]}, "cx": {K[0, 2]}, "cy": {K[1, 2]}}}')
    out = tmp_path / "out"
    args = [
        "perceive",
        str(d),
        "--rgb",
        str(c),
        "--intrinsics",
        str(intr),
        "--sigma",
        "0.006",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    with open(out / "summary.csv") as fh:
        rows = {r["stem"]: r for r in csv.DictReader(fh)}
    assert rows["f0"]["mask"] == "colour" and rows["f1"]["mask"] == "depth"
    report = json.loads((out / "f0" / "perception.json").read_text())
    assert report["garment"]["method"] == "colour"
    assert report["garment"]["area_m2"] == pytest.approx(GARMENT[0] * GARMENT[1], rel=0.06)
    # a colour image of another size is not registered to the depth: a clear error, exit 2
    cv2.imwrite(str(c / "f0.png"), cv2.resize(img, (80, 60)))
    one = ["perceive", str(d / "f0.npy"), "--rgb", str(c / "f0.png"), "--intrinsics", str(intr)]
    assert main(one + ["--out", str(tmp_path / "o2")]) == 2
