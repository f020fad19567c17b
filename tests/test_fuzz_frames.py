"""Fuzzing ``load_frame`` and ``perceive``: 1,000 generated depth inputs, each must give a clear
error or a valid (possibly empty) result."""

from __future__ import annotations

import numpy as np
import pytest

from jaxcloth.errors import InputError
from jaxcloth.geometry import PerceptionParams, perceive
from jaxcloth.io import load_frame

pytestmark = pytest.mark.slow

SHAPES = [(8, 8), (40, 52), (96, 128)]


def _depth(rng, shape):
    """A depth map of one of several kinds, in metres (float) or millimetres (uint16)."""
    kind = rng.integers(0, 9)
    z = rng.choice([0.5, 1.0, 2.0]) + np.zeros(shape)
    if kind == 0:
        pass  # constant
    elif kind == 1:
        z[:] = rng.choice([0.0, np.nan, np.inf])  # all invalid
    elif kind == 2:
        z = z - 0.02 * np.exp(-((np.arange(shape[1]) - shape[1] / 2) ** 2) / 50.0)  # a crest
    elif kind == 3:
        z = z + rng.normal(0, rng.choice([1e-4, 3e-3, 0.05]), shape)
    elif kind == 4:
        z = np.full(shape, rng.choice([1e6, 1e-6, -1.0]))  # huge, tiny, negative
    elif kind == 5:
        z = rng.uniform(0.3, 3.0, shape)  # garbage
    else:
        z = z - 0.01 * np.sin(np.arange(shape[1]) / 3.0)[None, :]
    holes = rng.random(shape) < rng.choice([0.0, 0.05, 0.5, 0.99])
    z = np.where(holes, rng.choice([0.0, np.nan, np.inf]), z)
    if rng.random() < 0.3:
        with np.errstate(invalid="ignore"):
            mm = np.where(np.isfinite(z) & (z > 0) & (z < 60.0), np.round(z * 1000), 0)
        return mm.astype(np.uint16), "png", kind
    return z.astype(rng.choice([np.float32, np.float64])), "npy", kind


def _check(features, params):
    """What any result must satisfy: finite, non-negative wrinkle measures, directions in
    [−π/2, π/2), the halt the pull distances imply, unit normals of valid grasp candidates."""
    w = features.wrinkles
    valid = np.asarray(w.valid)
    assert valid.dtype == bool
    for name in ("length", "width", "height", "volume", "pull_distance"):
        a = np.asarray(getattr(w, name))[valid]
        assert np.all(np.isfinite(a)) and np.all(a >= 0), (name, a)
    d = np.asarray(w.direction)[valid]
    assert np.all((d >= -np.pi / 2 - 1e-6) & (d < np.pi / 2 + 1e-6)), d
    pulls = np.asarray(w.pull_distance)[valid]
    max_pull = float(features.max_pull)
    assert max_pull == pytest.approx(float(pulls.max()) if pulls.size else 0.0, abs=1e-9)
    assert np.asarray(features.halt).dtype == bool
    assert bool(features.halt) == (max_pull < float(params.halt_distance))
    g = features.grasp
    gv = np.asarray(g.valid)
    assert gv.dtype == bool
    norms = np.linalg.norm(np.asarray(g.normal)[gv], axis=-1)
    np.testing.assert_allclose(norms, 1.0, atol=1e-4)
    assert np.all(np.isfinite(np.asarray(g.height)[gv]))


def test_1000_generated_frames_give_a_clear_error_or_a_valid_result(tmp_path):
    import cv2

    rng = np.random.default_rng(2026)
    outcomes = {"result": 0, "error": 0}
    # a fixed grid spacing: one compile per shape (the frame's own spacing would compile once
    # per ladder step, and random depth gives random steps); among the first 40 frames, those
    # of the clean kinds (a table at 0.5, 1 or 2 m) take the spacing from the frame
    fixed = PerceptionParams(sigma=0.004, sigma_max=0.008, spacing=0.002)
    own = PerceptionParams(sigma=0.004, sigma_max=0.008)
    for i in range(1000):
        shape = SHAPES[rng.integers(0, len(SHAPES))]
        z, kind, what = _depth(rng, shape)
        params = own if i < 40 and what in (0, 2, 6) else fixed
        path = tmp_path / f"f{i % 7}.{kind}"
        if kind == "png":
            cv2.imwrite(str(path), z)
        else:
            np.save(path, z)
        try:
            frame, _ = load_frame(path)
            f = perceive(frame, params)
        except (InputError, ValueError) as e:
            msg = str(e)
            assert msg and "\n" not in msg.strip() and len(msg) < 400, msg
            outcomes["error"] += 1
            continue
        _check(f, params)
        outcomes["result"] += 1
        if i % 100 == 99:
            print(i + 1, outcomes, flush=True)
    print(outcomes)
    assert outcomes["result"] > 100 and outcomes["error"] > 100


def test_a_4000_by_3000_frame(tmp_path):
    x = np.arange(4000)[None, :]
    z = (1.0 - 0.01 * np.exp(-((x - 2000) ** 2) / 2e4)) * np.ones((3000, 1))
    path = tmp_path / "big.npy"
    np.save(path, z.astype(np.float32))
    frame, _ = load_frame(path)
    assert frame.shape == (3000, 4000)
    params = PerceptionParams(sigma=0.002)
    f = perceive(frame, params)  # a large frame is perceived, not refused
    _check(f, params)
    assert int(np.sum(np.asarray(f.wrinkles.valid))) >= 1  # the fold across the middle
