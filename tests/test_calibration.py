"""Calibration by gradient: the loss's stages against the hard pipeline's, its gradient against
finite differences, recovery of the truth's wrinkles from wrong parameters, determinism, the
mesh truth against closed forms, and parameter files."""

from __future__ import annotations

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from jaxcloth import synthetic
from jaxcloth.errors import InputError
from jaxcloth.geometry import PerceptionParams, perceive, ridges, surface_curvatures
from jaxcloth.geometry.calibration_loss import CalibrationBatch, calibration_loss, smoothed_surface
from jaxcloth.geometry.filters import gaussian_derivatives, gaussian_derivatives_banded
from jaxcloth.params_file import FORMAT, read_params_file, write_params_file

SPACING = 0.002
SHAPE = (150, 170)
SIGMA_MAX = 0.016
WRINKLE = synthetic.Wrinkle(center=(0.0, 0.0), angle=0.3, height=0.006, width=0.06, length=0.2)
GARMENT = (0.26, 0.26)


def test_banded_derivatives_equal_the_taps():
    rng = np.random.default_rng(0)
    z = jnp.asarray(rng.normal(0, 1e-3, (40, 53)), jnp.float32)
    r = (9, 11)
    taps = gaussian_derivatives(z, jnp.array([2.3, 2.9]), radius=r)
    band = gaussian_derivatives_banded(z, jnp.array([2.3, 2.9]), r)
    for a, b in zip(taps, band):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-7)


def test_smoothed_surface_is_the_pipelines():
    z = synthetic.wrinkled_surface(SHAPE, SPACING, [WRINKLE], noise=3e-4, seed=1, garment=GARMENT).astype(
        np.float32
    )
    valid = jnp.ones(SHAPE, bool)
    c = surface_curvatures(
        jnp.asarray(z), SPACING, sigma=0.006, sigma_max=SIGMA_MAX, valid=valid, filled=True
    )
    f, k1, k2 = smoothed_surface(jnp.asarray(z), valid, (SPACING, SPACING), jnp.float32(0.006), SIGMA_MAX)
    np.testing.assert_allclose(np.asarray(f), np.asarray(c.height), atol=1e-7)
    scale = float(jnp.abs(c.k_max).max())
    np.testing.assert_allclose(np.asarray(k1), np.asarray(c.k_max), atol=1e-5 * scale)
    np.testing.assert_allclose(np.asarray(k2), np.asarray(c.k_min), atol=1e-5 * scale)


def _batch(noise=1e-3, seed=3, reference=True):
    """One synthetic garment with known truth: a cosine wrinkle on a table-wide garment, white
    height noise; the crest sampled along its line, flat cells away from it."""
    z_true = synthetic.wrinkled_surface(SHAPE, SPACING, [WRINKLE], base=0.002, garment=GARMENT)
    z = z_true + np.random.default_rng(seed).normal(0, noise, SHAPE)
    x, y = synthetic.grid_coordinates(SHAPE, SPACING)
    d = np.array([np.cos(WRINKLE.angle), np.sin(WRINKLE.angle)])
    across = -(x - WRINKLE.center[0]) * d[1] + (y - WRINKLE.center[1]) * d[0]
    s = np.linspace(-0.08, 0.08, 24)
    centre = (np.array(SHAPE) - 1) / 2
    crest_rc = np.stack([centre[0] + s * d[1] / SPACING, centre[1] + s * d[0] / SPACING], -1)
    ref = surface_curvatures(jnp.asarray(z_true, jnp.float32), SPACING, sigma=0.006)
    mask = z_true > 0
    flat = ((np.abs(across) > 0.06) & (np.abs(x) < 0.1) & (np.abs(y) < 0.1))[None]
    b = 1
    f32 = lambda a: jnp.asarray(a, jnp.float32)[None]  # noqa: E731
    return CalibrationBatch(
        height=f32(z),
        valid=jnp.ones((b, *SHAPE), bool),
        tested=f32(z),
        level=jnp.zeros(b),
        spread=jnp.full(b, noise),
        true_height=f32(z_true),
        true_mask=jnp.asarray(mask)[None],
        true_k_max=f32(ref.k_max) if reference else None,
        flat_cells=jnp.asarray(flat),
        crest_rc=f32(crest_rc),
        crest_step=f32([d[0], -d[1]]),
        crest_w=jnp.ones((b, 24)),
        trip_rc=jnp.zeros((b, 4, 3, 2)),
        trip_w=jnp.zeros((b, 4)),
        wrinkle_ge=jnp.zeros((b, 2)),
        wrinkle_excess=jnp.ones((b, 2)),
        wrinkle_w=jnp.zeros((b, 2)),
        max_ge=jnp.zeros(b),
        truly_flat=jnp.zeros(b),
        halt_w=jnp.zeros(b),
    ), z


NAMES = ("sigma", "min_k_max")
LO, HI = np.array([0.001, 0.0]), np.array([0.016, 40.0])


def _fit(batch, x0, maxiter=40):
    base = PerceptionParams(sigma_max=SIGMA_MAX)

    def params(x):
        v = LO + x * (HI - LO)
        return base.replace(sigma=v[0], min_k_max=v[1], sigma_max=SIGMA_MAX)

    f = jax.jit(jax.value_and_grad(lambda x: calibration_loss(params(x), batch, (SPACING, SPACING))[0]))

    def fun(x):
        v, g = f(jnp.asarray(x, jnp.float32))
        return float(v), np.asarray(g, np.float64)

    res = minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=[(0, 1)] * 2, options=dict(maxiter=maxiter))
    return LO + res.x * (HI - LO), res, f


def _crest_found(z, sigma, min_k_max) -> float:
    """The hard ridges' share of crest samples with a ridge cell within 3 cells."""
    c = surface_curvatures(jnp.asarray(z, jnp.float32), SPACING, sigma=float(sigma))
    r = np.asarray(ridges(c, min_k_max=float(min_k_max)))
    from scipy.ndimage import maximum_filter

    near = maximum_filter(r, size=7)
    batch, _ = _batch()
    rc = np.round(np.asarray(batch.crest_rc[0])).astype(int)
    return float(near[rc[:, 0], rc[:, 1]].mean())


def _wrinkles_found(z, sigma, min_k_max) -> list[float]:
    """|cos| between the true crest and each wrinkle the hard pipeline finds in ``z``."""
    frame = synthetic.top_down_frame(z, SPACING)
    p = PerceptionParams(sigma_max=SIGMA_MAX).replace(sigma=float(sigma), min_k_max=float(min_k_max))
    w = perceive(frame, p).wrinkles
    d = np.array([np.cos(WRINKLE.angle), np.sin(WRINKLE.angle)])
    return [abs(float(np.dot(np.asarray(w.axis[i]), d))) for i in np.flatnonzero(np.asarray(w.valid))]


@pytest.mark.parametrize("reference", [True, False], ids=["fixed-scale-truth", "same-scale-truth"])
def test_calibration_recovers_the_truths_wrinkle_from_wrong_parameters(reference):
    batch, z = _batch(reference=reference)
    wrong = np.array([0.0015, 30.0])  # too little smoothing for the noise, a threshold above the crest
    assert WRINKLE.crest_curvature < wrong[1]
    assert _wrinkles_found(z, *wrong) == []  # the hard pipeline misses the wrinkle
    x0 = (wrong - LO) / (HI - LO)
    fitted, res, _ = _fit(batch, x0)
    p_wrong = PerceptionParams(sigma_max=SIGMA_MAX).replace(
        sigma=wrong[0], min_k_max=wrong[1], sigma_max=SIGMA_MAX
    )
    assert res.fun < 0.5 * float(calibration_loss(p_wrong, batch, (SPACING, SPACING))[0])
    assert fitted[1] < WRINKLE.crest_curvature  # the threshold went under the crest's curvature
    assert fitted[0] > 0.003  # and the smoothing above the noise's scale
    assert _crest_found(z, *fitted) >= 0.9
    # the whole hard pipeline gives the wrinkle back, in its direction, and nothing else
    found = _wrinkles_found(z, *fitted)
    assert len(found) == 1 and found[0] > 0.99, found


@pytest.mark.parametrize("reference", [True, False], ids=["fixed-scale-truth", "same-scale-truth"])
def test_gradient_agrees_with_finite_differences_at_the_calibrated_point(reference):
    batch, _ = _batch(reference=reference)
    fitted, res, f = _fit(batch, np.array([0.3, 0.5]), maxiter=15)
    x = (fitted - LO) / (HI - LO)
    x = np.clip(x, 0.05, 0.95)  # inside the box: both sides of a central difference exist
    _, g = f(jnp.asarray(x, jnp.float32))
    for i in range(2):
        e = np.zeros(2)
        e[i] = 2e-3
        fd = (
            float(f(jnp.asarray(x + e, jnp.float32))[0]) - float(f(jnp.asarray(x - e, jnp.float32))[0])
        ) / 4e-3
        assert abs(float(g[i]) - fd) <= 0.05 * max(abs(fd), 1e-2), (i, float(g[i]), fd)


def test_calibration_is_deterministic():
    batch, _ = _batch()
    a, ra, _ = _fit(batch, np.array([0.2, 0.6]), maxiter=8)
    b, rb, _ = _fit(batch, np.array([0.2, 0.6]), maxiter=8)
    assert np.array_equal(a, b) and ra.fun == rb.fun


# ----------------------------------------------------------------------------- the mesh's truth


class _Grid:
    """A HeightMap's grid: z = 0 table, cell (r, c) at world (c d, r d)."""

    def __init__(self, shape, d):
        self.height = np.zeros(shape)
        self.plane = np.array([0.0, 0.0, 1.0, 0.0])
        self.origin = np.zeros(3)
        self.u_axis = np.array([1.0, 0.0, 0.0])
        self.v_axis = np.array([0.0, 1.0, 0.0])
        self.spacing = (d, d)


def _sheet(n=21, side=0.2, z=lambda x, y: 0 * x):
    g = np.linspace(0, side, n)
    x, y = np.meshgrid(g, g)
    v = np.stack([x.ravel(), y.ravel(), z(x, y).ravel()], -1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    tri = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return v, tri


def test_surface_heights_of_a_tilted_sheet_are_the_plane():
    from envs.frame_truth import surface_heights

    v, tri = _sheet(z=lambda x, y: 0.01 + 0.1 * x - 0.05 * y)
    hm = _Grid((60, 60), 0.005)
    h = surface_heights(hm, v, tri, radius=0.002)
    r, c = np.mgrid[0:60, 0:60] * 0.005
    inside = (r <= 0.2) & (c <= 0.2)
    assert np.isfinite(h[inside]).all() and np.isnan(h[~inside]).all()
    np.testing.assert_allclose(h[inside], 0.012 + 0.1 * c[inside] - 0.05 * r[inside], atol=1e-9)


def test_cross_excess_of_a_tent_is_its_closed_form():
    from envs.flatness import CONTACT_HEIGHT
    from envs.frame_truth import cross_excess

    d = 0.001
    h = np.zeros((200, 200))
    c = np.arange(200) * d
    half, top = 0.03, 0.012  # a tent 6 cm wide, 1.2 cm high, along the rows
    h[:, :] = np.clip(top * (1 - np.abs(c - 0.1) / half), 0, None)[None]
    e, w = cross_excess(h, (d, d), (100, 95), (1.0, 0.0), rest=0.0)
    # between the points where the tent comes within CONTACT_HEIGHT of the table
    c = CONTACT_HEIGHT
    inner = half * (1 - c / top)
    want = 2 * (np.hypot(inner, top - c) - inner)
    assert abs(e - want) < 0.02 * want
    assert abs(w - 2 * inner) <= 3 * d
    # a second tent beside it: the walk stops in the valley between them
    h2 = h + np.clip(top * (1 - np.abs(c - 0.16) / half), 0, None)[None]
    e2, w2 = cross_excess(np.maximum(h, h2 - h), (d, d), (100, 100), (1.0, 0.0), rest=0.0)
    assert abs(e2 - want) < 0.05 * want


# ----------------------------------------------------------------------------- parameter files


def test_params_file_round_trip_and_errors(tmp_path):
    p = write_params_file(tmp_path / "p.json", {"sigma": 0.012, "coeff_spring": 1.9}, sensor="xtion")
    assert read_params_file(p) == ({"sigma": 0.012, "coeff_spring": 1.9}, "xtion")
    bad = {
        "not json": ("{", "not JSON"),
        "list": ("[1]", "JSON object"),
        "field": (
            json.dumps({"format": FORMAT, "params": {"sigma": 0.01}, "extra": 1}),
            "unknown field 'extra'",
        ),
        "format": (json.dumps({"format": "x", "params": {"sigma": 0.01}}), "'format'"),
        "leaf": (json.dumps({"format": FORMAT, "params": {"sigma_max": 0.01}}), "params.sigma_max is not"),
        "range": (json.dumps({"format": FORMAT, "params": {"sigma": 5.0}}), "params.sigma = 5.0 is outside"),
        "type": (json.dumps({"format": FORMAT, "params": {"sigma": "a"}}), "finite number"),
    }
    for name, (text, msg) in bad.items():
        f = tmp_path / f"{name}.json"
        f.write_text(text)
        with pytest.raises(InputError, match=msg.replace("(", r"\(")) as e:
            read_params_file(f)
        assert "\n" not in str(e.value)
    with pytest.raises(InputError, match="cannot read"):
        read_params_file(tmp_path / "missing.json")


def _cli_error(*args) -> str:
    """The one stderr line of a ``jaxcloth`` command that must exit 2."""
    r = subprocess.run([sys.executable, "-m", "jaxcloth.cli", *args], capture_output=True, text=True)
    lines = [ln for ln in r.stderr.strip().splitlines() if ln]
    assert r.returncode == 2 and len(lines) == 1, (args, r.returncode, r.stderr)
    return lines[0]


def test_cli_refuses_a_bad_or_foreign_params_file(tmp_path):
    f = tmp_path / "p.json"
    out = ("--episodes", "1", "--out", str(tmp_path / "o"))
    f.write_text(json.dumps({"format": FORMAT, "params": {"halt_distance": -1.0}}))
    assert "params.halt_distance" in _cli_error("flatten", "--params", str(f), *out)
    write_params_file(f, {"sigma": 0.012}, sensor="stereo")
    assert "calibrated for the stereo sensor" in _cli_error(
        "flatten", "--params", str(f), "--sensor", "xtion", *out
    )
    missing = str(tmp_path / "no.json")
    assert "cannot read the parameter file" in _cli_error(
        "perceive", "x.png", "--params", missing, "--out", out[-1]
    )


def test_calibrate_refuses_bad_options_before_any_work(tmp_path):
    cases = {
        ("--keep", "nonsense"): "--keep nonsense: not a calibrated parameter",
        ("--out", str(tmp_path / "p.txt")): "the parameter file is .json",
        ("--starts", str(tmp_path / "nobank")): "no bank of starts there",
        ("--set", "sigma=5"): "--set sigma=5 is out of range",
        ("--set", "sigma"): "--set wants NAME=VALUE",
        ("--params", str(tmp_path / "none.json")): "cannot read the parameter file",
    }
    for extra, msg in cases.items():
        args = {"--sensor": "xtion", "--starts": str(tmp_path), "--out": str(tmp_path / "p.json")}
        args.update(dict([extra]))
        assert msg in _cli_error("calibrate", *[x for kv in args.items() for x in kv]), extra


def test_calibrate_starts_from_set_and_params(tmp_path):
    import argparse

    from envs.commands.calibrate_command import start_settings

    f = tmp_path / "p.json"
    write_params_file(f, {"sigma": 0.012, "coeff_spring": 4.0}, sensor="xtion")
    args = argparse.Namespace(sensor="xtion", params=str(f), set=["coeff_spring=5.5", "min_k_max=2"])
    assert dict(start_settings(args)) == {"sigma": 0.012, "coeff_spring": 5.5, "min_k_max": 2.0}
    assert start_settings(argparse.Namespace(sensor="ideal", params=None, set=[])) == ()
    with pytest.raises(InputError, match="calibrated for the xtion sensor"):
        start_settings(argparse.Namespace(sensor="stereo", params=str(f), set=[]))


# ----------------------------------------------------------------------------- the command's chain


def test_calibrate_on_simulated_frames_lowers_the_loss_and_scores_the_hard_pipeline():
    from envs import EpisodeConfig
    from envs.calibrate import BOUNDS, CALIBRATED, calibrate
    from envs.calibration_data import placed_at
    from envs.calibration_scores import hard_scores, soft_scores
    from envs.calibration_truth import frame_truths
    from envs.loop import setup

    world = setup(EpisodeConfig(sensor="ideal", start="flat"), 2)
    try:
        data = placed_at(world, np.deg2rad([20.0, 110.0]), [0.03, 0.02], [0.10, 0.08])
        scene, p0 = world.sim.scene, world.params
    finally:
        world.close()
    assert data.placed.all() and not data.truly_flat.any()
    res = calibrate(data, p0, scene, rounds=1, maxiter=3)  # the truth's curvature at the fitted sigma
    (r,) = res["rounds"]
    assert r["end_loss"] < r["start_loss"]
    fitted = res["params"]
    for n in CALIBRATED:
        lo, hi = BOUNDS[n]
        assert lo <= float(getattr(fitted, n)) <= hi
    truth = frame_truths(data, fitted, scene)
    # the mesh's truth: the wrinkles stand out of a cloth that covers the true mask
    assert truth.mask.any(axis=(1, 2)).all() and (truth.height.max(axis=(1, 2)) > 0.015).all()
    hard = hard_scores(data, fitted, truth)
    soft = soft_scores(data, fitted, truth)
    assert 0.0 <= hard["placed_recall"] <= 1.0 and hard["mask_iou"] > 0.9
    assert abs(soft["soft_mask_iou"] - hard["mask_iou"]) < 0.1  # the soft mask stage against the hard mask
    assert abs(soft["soft_halts"] - soft["hard_halts"]) <= 0.5
