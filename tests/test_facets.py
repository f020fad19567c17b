"""Wrinkles on faceted cloth (a rendered triangle mesh): the crease rule of ``suggest_sigma``
and the direction the CLI's defaults give (issue 24, item 5)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jaxcloth import synthetic
from jaxcloth.geometry import (
    PerceptionParams,
    crease_kernel,
    crease_sigma,
    grid_spacing,
    perceive,
    suggest_sigma,
    table_plane,
)

SP = 0.0015
SHAPE = (400, 400)


def _faceted_frame(angle_deg, diagonal, facet=0.02):
    """A 3 cm high, 10 cm wide cosine wrinkle on a cloth of ``facet`` m flat triangles, rendered
    noise-free from 1 m."""
    wr = synthetic.Wrinkle(
        center=(0.007, -0.004), angle=np.deg2rad(angle_deg), height=0.015, width=0.05, length=0.35
    )
    z = synthetic.faceted(
        np.zeros(SHAPE),
        SP,
        facet=facet,
        diagonal=diagonal,
        sample=lambda x, y: synthetic.wrinkle_height(x, y, wr),
    )
    return synthetic.top_down_frame(z + 0.002, SP)


def _smooth_frame(noise=0.0):
    wr = synthetic.Wrinkle(center=(0.007, -0.004), angle=0.4, height=0.015, width=0.05, length=0.35)
    return synthetic.top_down_frame(synthetic.wrinkled_surface(SHAPE, SP, [wr], noise=noise), SP)


def _crease(frame):
    plane = table_plane(frame)
    sp = grid_spacing(frame, plane)
    sp = (float(sp), float(sp)) if np.ndim(sp) == 0 else tuple(map(float, sp))
    return [float(x) for x in jax.jit(crease_kernel, static_argnums=2)(frame, plane, sp)]


def test_faceted_surfaces_are_piecewise_planar_on_the_vertex_grid():
    x, y = synthetic.grid_coordinates(SHAPE, SP)
    plane = 0.01 + 0.1 * x - 0.05 * y
    for d in ("rising", "falling", "alternate"):
        np.testing.assert_allclose(
            synthetic.faceted(plane, SP, diagonal=d)[20:-20, 20:-20], plane[20:-20, 20:-20]
        )
    # a crease along the image's falling diagonal (x = y, y down) is kept by "falling" facets
    # (their diagonals lie on it) and cut across by "rising" ones
    vee = np.abs(x - y)
    f = lambda px, py: np.abs(px - py)  # noqa: E731
    assert np.abs(synthetic.faceted(vee, SP, diagonal="falling", sample=f) - vee).max() < 1e-12
    assert np.abs(synthetic.faceted(vee, SP, diagonal="rising", sample=f) - vee).max() > 0.005
    with pytest.raises(ValueError, match="diagonal"):
        synthetic.faceted(vee, SP, diagonal="up")


def test_crease_kernel_tells_facets_from_smooth_and_noisy_cloth():
    for diagonal in ("rising", "falling"):
        fraction, gap = _crease(_faceted_frame(30, diagonal))
        assert fraction >= 0.25 and 0.005 < gap < 0.05, (diagonal, fraction, gap)
    for noise in (0.0, 0.001):
        fraction, _ = _crease(_smooth_frame(noise))
        assert fraction < 0.15, (noise, fraction)
    np.testing.assert_allclose(float(crease_sigma(0.5, 0.012)), 0.012)
    np.testing.assert_allclose(float(crease_sigma(0.5, 0.04)), 0.016)
    assert float(crease_sigma(0.1, 0.012)) == 0.0
    # a smooth noise-free frame keeps the noise rule's fine scale
    assert suggest_sigma(_smooth_frame()) == pytest.approx(suggest_sigma(_smooth_frame(), creases=False))


def test_crease_kernel_under_vmap_equals_a_loop():
    frames = [_faceted_frame(a, "rising") for a in (10, 50)]
    batch = jax.tree.map(lambda *xs: np.stack(xs), *frames)
    plane = table_plane(frames[0])
    sp = grid_spacing(frames[0], plane)
    sp = (float(sp), float(sp)) if np.ndim(sp) == 0 else tuple(map(float, sp))
    got = jax.jit(jax.vmap(lambda f: crease_kernel(f, plane, sp)))(batch)
    for i, f in enumerate(frames):
        want = crease_kernel(f, plane, sp)
        # cell counts: a few cells at the thresholds move with float32 rounding (eager vs fused)
        np.testing.assert_allclose([float(got[0][i]), float(got[1][i])], [float(w) for w in want], rtol=5e-3)


def _check_cli_direction(angle, diagonal):
    frame = _faceted_frame(angle, diagonal)
    w = perceive(frame, PerceptionParams(sigma_auto=True)).wrinkles  # the CLI's defaults
    valid = np.asarray(w.valid)
    assert valid.sum() >= 1, (angle, diagonal)
    # the image's y axis points down: a crest at +angle in (x, y-down) is at +angle here
    got = np.rad2deg(float(w.direction[0]))
    err = abs((got - angle + 90) % 180 - 90)
    assert err <= 5.0, (angle, diagonal, got)
    assert valid.sum() == 1, (angle, diagonal, np.rad2deg(np.asarray(w.direction)[valid]))


@pytest.mark.parametrize("angle, diagonal", [(20, "rising"), (135, "falling")])
def test_cli_defaults_follow_the_crest_on_faceted_cloth(angle, diagonal):
    """The CLI's defaults (sigma chosen inside the perception by suggest_sigma's rule, every other
    setting the default) give one
    wrinkle along the crest, within 5 degrees (the slow test sweeps the half turn)."""
    _check_cli_direction(angle, diagonal)


@pytest.mark.slow
@pytest.mark.parametrize("diagonal", ["rising", "falling"])
def test_cli_defaults_follow_the_crest_at_every_angle(diagonal):
    for angle in (0, 20, 45, 70, 100, 135, 160):
        _check_cli_direction(angle, diagonal)


@pytest.mark.slow
def test_quantisation_stripes_do_not_become_wrinkles(tilt_deg=6.0):
    """Kinect-class depth in 3-4 mm steps on a table tilted about the image's vertical axis
    shows vertical terraces (stripes): with the CLI's defaults a flat garment has no wrinkle,
    and a real one keeps its direction."""
    from jaxcloth.geometry import DepthFrame

    sp, shape = SP, SHAPE  # the facet tests' compile
    x, _ = synthetic.grid_coordinates(shape, sp)
    for wrinkles in ([], [synthetic.Wrinkle(angle=0.5, height=0.01, width=0.04, length=0.22)]):
        z = synthetic.wrinkled_surface(shape, sp, wrinkles, garment=(0.45, 0.4))
        ideal = synthetic.top_down_frame(z, sp)
        depth = np.asarray(ideal.depth, float) + np.tan(np.deg2rad(tilt_deg)) * x
        step = depth**2 / (580 * 0.075) / 8 * 1.2  # 3.5 mm at 1 m
        frame = DepthFrame.from_depth(
            np.round(depth / step) * step, np.asarray(ideal.K), np.asarray(ideal.T_world_cam)
        )
        w = perceive(frame, PerceptionParams(sigma_auto=True)).wrinkles  # the CLI's defaults
        valid = np.asarray(w.valid)
        assert valid.sum() == len(wrinkles), np.rad2deg(np.asarray(w.direction)[valid])
        if wrinkles:
            assert abs(np.rad2deg(float(w.direction[0])) - np.rad2deg(0.5)) <= 5.0
