"""The true flatness measure (envs.flatness) and the coverage raster it shares, against closed
forms (tilted, shrunk and folded garments) and an independent rasteriser (scikit-image)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs import (
    CoverageGrid,
    action_effects,
    coverage,
    flatness_measures,
    make_scene,
    shape_deficit,
    truly_flat,
)
from envs.flatness import DEFICITS, FLAT_EXCESS_LENGTH, FLAT_FOLD_DEFICIT, FLAWS, flaw, mesh_lines
from envs.metrics import overlap_area, triangle_areas


@pytest.fixture(scope="module", params=["towel", "tshirt", "shorts"])
def garment(request):
    scene = make_scene(request.param)
    return scene, CoverageGrid(scene)


def _rotated(p, axis_angle, tilt):
    """The flat positions ``p`` rotated by ``tilt`` about a horizontal axis through their centre."""
    a = np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    rot = np.eye(3) + math.sin(tilt) * k + (1 - math.cos(tilt)) * k @ k
    c = p.mean(0)
    return (p - c) @ rot.T + c


def test_a_flat_garment_has_no_deficit_and_covers_its_area(garment):
    scene, grid = garment
    p = scene.flat_positions[None]
    d = flatness_measures(grid, p)
    assert d["fold_deficit"][0] == 0.0  # the triangles partition the cells: no cell has two layers
    np.testing.assert_allclose([d["wrinkle_deficit"][0], d["strain_deficit"][0]], 0.0, atol=1e-9)
    np.testing.assert_allclose(coverage(grid, p), 1.0, atol=1e-6)
    assert truly_flat(d).all()


@settings(max_examples=12, deadline=None)
@given(st.floats(0, 2 * math.pi), st.floats(0.0, math.radians(70)))
def test_a_tilted_towel_loses_one_minus_cos_of_its_area_to_wrinkles(axis_angle, tilt):
    scene = make_scene("towel")
    grid = CoverageGrid(scene)
    v = _rotated(scene.flat_positions, axis_angle, tilt)[None]
    d = flatness_measures(grid, v)
    assert d["wrinkle_deficit"][0] == pytest.approx(1 - math.cos(tilt), abs=1e-9)
    assert d["fold_deficit"][0] == 0.0 and abs(d["strain_deficit"][0]) < 1e-9
    assert coverage(grid, v)[0] == pytest.approx(math.cos(tilt), abs=1e-9)


def test_a_shrunk_mesh_is_strain_and_a_folded_one_is_fold(garment):
    scene, grid = garment
    p = scene.flat_positions
    c = p.mean(0)
    q = p.copy()
    q[:, :2] = c[:2] + 0.9 * (p[:, :2] - c[:2])
    d = flatness_measures(grid, q[None])
    assert d["strain_deficit"][0] == pytest.approx(1 - 0.81, abs=1e-9)
    assert d["fold_deficit"][0] == 0.0 and d["wrinkle_deficit"][0] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("at", [1 / 3, 1 / 2, 2 / 3])
def test_a_folded_towel_is_fold(at):
    """A towel folded over a column of vertices, the flap 2 mm above: its fold deficit is the
    area of the flap that lands on cloth."""
    scene = make_scene("towel")
    grid = CoverageGrid(scene)
    p = scene.flat_positions
    x = p[:, 0]
    cols = np.unique(np.round(x, 9))
    line = cols[int(round(at * (len(cols) - 1)))]
    flap = x > line + 1e-9
    q = p.copy()
    q[flap, 0] = 2 * line - x[flap]
    q[flap, 2] += 0.002
    a, _ = triangle_areas(p[None], grid.triangles)
    tri_in_flap = (x >= line - 1e-9)[grid.triangles].all(1)  # the triangles that turn over
    mirrored = ((2 * line - x) >= cols[0] - 1e-9)[grid.triangles].all(1)  # and land on cloth
    expect = a[0, tri_in_flap & mirrored].sum() / grid.flat_area
    d = flatness_measures(grid, q[None])
    # the raster's error lies along the overlap's outline: half a cell times its length at most
    outline = 2 * (np.ptp(p[:, 0]) + np.ptp(p[:, 1]))
    assert d["fold_deficit"][0] == pytest.approx(expect, abs=0.5 * grid.cell * outline / grid.flat_area)
    assert d["wrinkle_deficit"][0] < 0.002  # only the crease's column of triangles tilts
    assert not truly_flat(d).any()


def test_the_deficits_sum_to_one_minus_coverage_and_single_layers_never_overlap():
    scene = make_scene("towel")
    grid = CoverageGrid(scene)
    rng = np.random.default_rng(0)
    p = scene.flat_positions
    # noise well under the 2 cm spacing flips no triangle: the cloth stays in one layer
    v = p[None] + rng.normal(0, [0.002, 0.002, 0.01], (4,) + p.shape)
    assert grid.layers(v).max() == 1
    assert np.all(overlap_area(grid, v) == 0.0)
    d = flatness_measures(grid, v)
    np.testing.assert_allclose(sum(d[k] for k in DEFICITS), 1 - coverage(grid, v), atol=1e-12)
    # given the coverage, the same deficits
    d2 = flatness_measures(grid, v, coverage(grid, v))
    for k in DEFICITS:
        np.testing.assert_allclose(d2[k], d[k], atol=1e-12)
    assert np.all(d["wrinkle_deficit"] > 0)


def test_the_covered_cells_agree_with_scikit_image():
    """The union of the triangles' cells against scikit-image's polygon raster (centre sampling)
    of each triangle, on a crumpled-looking mesh with overlaps: they differ only along edges."""
    draw = pytest.importorskip("skimage.draw")
    scene = make_scene("towel")
    grid = CoverageGrid(scene)
    rng = np.random.default_rng(1)
    p = scene.flat_positions
    c = p.mean(0)
    v = p.copy()
    v[:, :2] = c[:2] + (p[:, :2] - c[:2]) * 0.8 + rng.normal(0, 0.012, (len(p), 2))  # folds here and there
    ours = grid.masks(v[None])[0]
    ref = np.zeros_like(ours)
    pix = (v[:, :2] - grid.origin) / grid.cell - 0.5
    for tri in pix[grid.triangles]:
        rr, cc = draw.polygon(tri[:, 1], tri[:, 0], shape=ref.shape)
        ref[rr, cc] = True
    assert ours.sum() == pytest.approx(ref.sum(), rel=0.01)
    assert (ours ^ ref).sum() < 0.02 * ref.sum()
    assert overlap_area(grid, v[None])[0] > 0


def test_truly_flat_and_the_effects_of_actions():
    d = {"max_excess_length": np.array([0.0, FLAT_EXCESS_LENGTH, FLAT_EXCESS_LENGTH + 1e-4, 0.0]),
         "fold_deficit": np.array([0.0, FLAT_FOLD_DEFICIT, 0.0, FLAT_FOLD_DEFICIT + 1e-4]),
         "wrinkle_deficit": np.array([0.0, 0.02, 0.0, 0.0])}  # fmt: skip
    assert truly_flat(d).tolist() == [True, True, False, False]
    np.testing.assert_allclose(shape_deficit(d), d["wrinkle_deficit"] + d["fold_deficit"])
    effects = action_effects([0.10, 0.10, 0.10], [0.05, 0.1005, 0.2])
    assert effects.tolist() == ["flatter", "unchanged", "worse"]


def test_bad_vertices_are_refused():
    scene = make_scene("towel")
    grid = CoverageGrid(scene)
    with pytest.raises(ValueError, match=r"\(n, V, 3\)"):
        flatness_measures(grid, scene.flat_positions)


def test_the_mesh_lines_are_its_rows_and_columns(garment):
    scene, _ = garment
    m = scene.mesh
    edges, line = mesh_lines(m)
    assert np.all(np.diff(line) >= 0) and len(np.unique(line)) == line[-1] + 1
    d = m.vertices[edges[:, 1], :2] - m.vertices[edges[:, 0], :2]
    np.testing.assert_allclose(d.max(1), m.spacing, rtol=1e-9)  # grid edges from the lower end
    np.testing.assert_allclose(np.abs(d).min(1), 0.0, atol=1e-12)
    same = np.diff(line) == 0
    assert np.all(edges[1:, 0][same] == edges[:-1, 1][same])  # each line one unbroken run
    if m.grid_shape is not None:  # a full rectangle: one line per row and per column
        assert line[-1] + 1 == sum(m.grid_shape)


@pytest.mark.parametrize("tilt", [0.05, 0.3, 0.8])
def test_the_largest_excess_length_of_a_tilt_and_of_tents(tilt):
    """A towel tilted about the y axis, clear of the table: every row is L(1 − cos θ) too long
    in 3-D, no column is. Tents of half-width a and height h over columns of vertices, on cloth
    lying on the table: each is a wrinkle of excess 2(√(a² + h²) − a), the largest counts."""
    scene = make_scene("towel")
    grid = CoverageGrid(scene)
    p = scene.flat_positions
    side = np.ptp(p[:, 0])
    v = _rotated(p, math.pi / 2, tilt)
    v[:, 2] += scene.rest_z + 0.002 - v[:, 2].min()
    got = flatness_measures(grid, v[None])["max_excess_length"][0]
    assert got == pytest.approx(side * (1 - math.cos(tilt)), rel=1e-9)
    s = scene.mesh.spacing
    x0, a, h = p[:, 0].min(), 3 * s, 0.01 + 0.02 * tilt
    q = p.copy()
    for centre, height in ((x0 + 5 * s, h), (x0 + 16 * s, 0.6 * h)):  # two wrinkles on every row
        q[:, 2] += height * np.clip(1 - np.abs(p[:, 0] - centre) / a, 0, None)
    m = flatness_measures(grid, q[None])
    tent = 2 * (math.hypot(a, h) - a)
    assert m["max_excess_length"][0] == pytest.approx(tent, rel=1e-9)
    assert m["max_inner_excess_length"][0] == pytest.approx(tent, rel=1e-9)
    assert m["fold_deficit"][0] == 0.0
    # an edge raised on a ramp 2 spacings wide (down to the table where the first tent starts):
    # a wrinkle that reaches the outline, larger than the tents, which the inner measure leaves out
    ramp = np.clip(1 - (p[:, 0] - x0) / (2 * s), 0, None)
    q[:, 2] += 4 * h * ramp
    m = flatness_measures(grid, q[None])
    assert m["max_excess_length"][0] == pytest.approx(math.hypot(2 * s, 4 * h) - 2 * s, rel=1e-9)
    assert m["max_excess_length"][0] > tent
    assert m["max_inner_excess_length"][0] == pytest.approx(tent, rel=1e-9)


@pytest.mark.parametrize("rows", [0, 1, 3])
def test_cloth_hanging_over_the_table_edge_is_off_the_table_and_tilted(rows):
    """The towel slid towards the robot until ``rows`` rows of its mesh squares lie beyond the
    table's near edge, that strip bent down about the edge by 60°: the share off the table is the
    strip's area over the towel's, and the strip's tilt loses (1 − cos 60°) of it to wrinkles."""
    scene = make_scene("towel")
    grid = CoverageGrid(scene)
    p = scene.flat_positions.copy()
    assert flatness_measures(grid, p[None])["off_table_share"][0] == 0.0
    cell = scene.config.cell
    edge = cell.table_centre[1] + cell.table_size[1] / 2  # the near edge, +y
    s = scene.mesh.spacing
    ys = np.unique(np.round(p[:, 1], 9))
    p[:, 1] += edge - ys[len(ys) - 1 - rows]  # that row of vertices on the edge
    out = np.maximum(p[:, 1] - edge, 0.0)
    p[:, 1] -= out * (1 - math.cos(math.pi / 3))
    p[:, 2] -= out * math.sin(math.pi / 3)
    m = flatness_measures(grid, p[None])
    strip = rows * s * np.ptp(p[:, 0]) / scene.mesh.area
    assert m["off_table_share"][0] == pytest.approx(strip, rel=1e-6)
    assert m["wrinkle_deficit"][0] == pytest.approx(strip * (1 - math.cos(math.pi / 3)), rel=1e-6, abs=1e-12)
    assert m["fold_deficit"][0] == 0.0


def test_each_flaw_is_named_in_order():
    """A flat towel has no flaw; tents inside the outline are a ``wrinkle``; a raised edge alone
    is ``outline``; a strip over the table's edge is ``off_table`` before anything else, and a
    fold comes before the wrinkles it leaves."""
    scene = make_scene("towel")
    grid = CoverageGrid(scene)
    p = scene.flat_positions
    s = scene.mesh.spacing
    x0 = p[:, 0].min()
    tent = p.copy()
    tent[:, 2] += 0.02 * np.clip(1 - np.abs(p[:, 0] - (x0 + 8 * s)) / (2 * s), 0, None)
    edge = p.copy()
    edge[:, 2] += 0.03 * np.clip(1 - (p[:, 0] - x0) / (2 * s), 0, None)
    hang = p.copy()
    cell = scene.config.cell
    lip = cell.table_centre[1] + cell.table_size[1] / 2
    hang[:, 1] += lip - np.unique(np.round(p[:, 1], 9))[-3]
    out = np.maximum(hang[:, 1] - lip, 0.0)
    hang[:, 1] -= out * (1 - math.sqrt(0.5))  # bent down 45° about the edge
    hang[:, 2] -= out * math.sqrt(0.5)
    fold = p.copy()
    xs = np.unique(np.round(p[:, 0], 9))
    over = p[:, 0] > xs[-4]  # the last three columns of squares folded back over the towel
    fold[over, 0] = 2 * xs[-4] - p[over, 0]
    fold[over, 2] += 0.004
    v = np.stack([p, tent, edge, hang, fold])
    m = flatness_measures(grid, v)
    got = flaw(m).tolist()
    assert got == ["none", "wrinkle", "outline", "off_table", "fold"]
    assert set(got) == set(FLAWS)
    assert m["fold_deficit"][4] > FLAT_FOLD_DEFICIT and m["off_table_share"][3] > 0
