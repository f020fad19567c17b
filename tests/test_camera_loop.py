"""Perception in a camera loop: one compile while sigma and thresholds change, jit == eager,
gradients, the jitted noise kernel, the garment mask, PCD files and many frames in one call."""

from __future__ import annotations

import csv
import dataclasses
import math
import struct
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from jaxcloth import synthetic
from jaxcloth.geometry import (
    DEFAULT_SIGMA_MAX,
    PerceptionParams,
    compiled_count,
    estimate_noise,
    garment_mask,
    label_components,
    perceive,
    sigma_ladder,
    spacing_ladder,
)

SP = 0.004
SHAPE = (48, 64)
REAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"


def _tiny(noise=0.0, seed=0):
    wr = synthetic.Wrinkle(angle=0.3, height=0.012, width=0.05, length=0.14)
    z = synthetic.wrinkled_surface(SHAPE, SP, [wr], garment=(0.2, 0.14), noise=noise, seed=seed)
    return synthetic.top_down_frame(z, SP), z


#: the tiny perception of the jit/eager/gradient checks: small padded sizes keep the eager run
#: (op by op) short
TINY = PerceptionParams(sigma=0.006, sigma_max=0.008, max_triplets=128, max_segments=16, max_wrinkles=4)


def test_sigma_and_thresholds_change_without_recompiling_and_jit_equals_eager():
    frame, _ = _tiny()
    p = TINY
    f0 = perceive(frame, p)
    assert bool(f0.wrinkles.valid.any())
    n = compiled_count()
    f1 = perceive(frame, p.replace(sigma=0.0075, min_k_max=1.5, coeff_spring=2.0, garment_noise_factor=4.0))
    perceive(frame, p.replace(sigma=0.0065, halt_distance=0.01))
    assert compiled_count() == n  # no new compile
    assert float(f1.wrinkles.pull_distance[0]) != float(f0.wrinkles.pull_distance[0])
    # the same call eagerly (no jit anywhere) gives the same features
    with jax.disable_jit():
        e = perceive(frame, p)
    assert np.array_equal(np.asarray(e.wrinkles.valid), np.asarray(f0.wrinkles.valid))
    assert np.array_equal(np.asarray(e.garment), np.asarray(f0.garment))
    np.testing.assert_allclose(float(e.max_pull), float(f0.max_pull), rtol=1e-4)


def test_gradients_of_perceive_in_coeff_spring_and_sigma():
    frame, _ = _tiny()
    f0 = perceive(frame, TINY)

    # the pull distance is linear in Coeff_spring (closed form), and finite in sigma
    def pull(c, s):
        return perceive(frame, TINY.replace(coeff_spring=c, sigma=s)).max_pull

    gc, gs = jax.grad(pull, argnums=(0, 1))(jnp.float32(1.1), jnp.float32(0.006))
    assert float(gc) == pytest.approx(float(f0.max_pull) / 1.1, rel=1e-4)
    assert math.isfinite(float(gs)) and float(f0.max_pull) > 0


def test_sigma_bound_follows_the_ladder_and_refuses_a_larger_sigma():
    assert sigma_ladder(0.002) == pytest.approx(0.002)
    assert sigma_ladder(0.0107) == pytest.approx(0.001 * 2**3.5)
    assert spacing_ladder(0.002) == pytest.approx(0.002)
    s = spacing_ladder(0.00183)
    assert 0.00183 <= s <= 0.00183 * 2 ** (1 / 8)
    # the default bound holds the usual range, 2-16 mm, in one program; a larger sigma climbs
    for s in (0.002, 0.003, 0.009, 0.0125, 0.016):
        assert PerceptionParams(sigma=s).sigma_max == DEFAULT_SIGMA_MAX == 0.016
        assert PerceptionParams().replace(sigma=s).sigma_max == DEFAULT_SIGMA_MAX
    assert PerceptionParams(sigma=0.017).sigma_max == pytest.approx(0.001 * 2**4.5)
    assert PerceptionParams.sweep(sigma=[0.002, 0.02]).sigma_max >= 0.02
    p = PerceptionParams(sigma=0.003, sigma_max=0.004)  # a bound given stays, and climbs the ladder
    assert p.replace(sigma=0.0025).sigma_max == p.sigma_max  # within the bound: same compile
    assert p.replace(sigma=0.005).sigma_max == pytest.approx(0.001 * 2**2.5)
    assert PerceptionParams.sweep(p, sigma=[0.002, 0.007]).sigma_max == pytest.approx(0.008)

    frame, _ = _tiny()
    with pytest.raises(ValueError, match="exceeds sigma_max"):
        perceive(frame, dataclasses.replace(p, sigma=jnp.float32(0.02)))


def test_a_new_kernel_bound_says_it_recompiles_once():
    """A sweep over sigma within the default bound (2-16 mm) shares one program; a bound that
    moves (given, or a sigma above 16 mm) compiles again, and says so once per new program
    (RecompileWarning)."""
    import warnings

    from jaxcloth.geometry import RecompileWarning

    wr = synthetic.Wrinkle(angle=0.3, height=0.012, width=0.05, length=0.14)
    z = synthetic.wrinkled_surface((37, 53), SP, [wr], garment=(0.2, 0.14))  # a shape of its own
    frame = synthetic.top_down_frame(z, SP)
    small = dict(spacing=SP, max_triplets=64, max_segments=8, max_wrinkles=2)

    def warned(**params) -> list[str]:
        with warnings.catch_warnings(record=True) as got:
            warnings.simplefilter("always", RecompileWarning)
            perceive(frame, PerceptionParams(**small, **params))
        return [str(w.message) for w in got if issubclass(w.category, RecompileWarning)]

    assert warned(sigma=0.008) == []  # the first program for this shape
    for s in (0.002, 0.004, 0.009, 0.011, 0.014, 0.016):  # the usual range: the same program
        assert warned(sigma=s) == []
    (msg,) = warned(sigma=0.009, sigma_max=0.008 * 2**0.5)  # a bound of its own: another program
    assert "another program" in msg and "sigma_max" in msg and "37 x 53" in msg and "\n" not in msg
    assert warned(sigma=0.010, sigma_max=0.008 * 2**0.5) == []  # the same bound: no new program
    assert len(warned(sigma=0.02)) == 1  # above 16 mm: the ladder's next step, said once
    assert warned(sigma=0.022) == [] and warned(sigma=0.004, sigma_max=0.016) == []


def test_sigma_auto_is_suggest_sigma_inside_the_perception():
    from jaxcloth.geometry import AUTO_SIGMA_MAX, suggest_sigma
    from jaxcloth.geometry.noise import CREASE_SIGMA_MAX

    assert AUTO_SIGMA_MAX == CREASE_SIGMA_MAX  # the bound holds the crease rule's largest scale
    assert PerceptionParams(sigma_auto=True).sigma_max == AUTO_SIGMA_MAX
    assert PerceptionParams().replace(sigma_auto=True).sigma_max == AUTO_SIGMA_MAX
    assert PerceptionParams(sigma_auto=True, sigma_max=0.004).sigma_max == 0.004
    auto = TINY.replace(sigma=0.002, sigma_auto=True)
    frames = [_tiny(noise, seed)[0] for noise, seed in ((0.0001, 1), (0.0003, 2))]
    perceive(frames[0], auto)
    n = compiled_count()
    feats = [perceive(frame, auto) for frame in frames]
    assert compiled_count() == n  # a new noise level, a new sigma: no new compile
    assert float(feats[0].sigma) != float(feats[1].sigma)
    for frame, f in zip(frames, feats):
        want = suggest_sigma(frame)
        assert 0.002 < want < AUTO_SIGMA_MAX
        assert float(f.sigma) == pytest.approx(want, rel=1e-5)
        # the same features as the perception given that sigma
        g = perceive(frame, auto.replace(sigma=float(f.sigma), sigma_auto=False, sigma_max=auto.sigma_max))
        assert np.array_equal(np.asarray(g.wrinkles.valid), np.asarray(f.wrinkles.valid))
        np.testing.assert_allclose(float(g.max_pull), float(f.max_pull), rtol=1e-5)
        # the floor and the ceiling hold
        assert float(perceive(frame, auto.replace(sigma=0.012)).sigma) == pytest.approx(max(0.012, want))
    low = dataclasses.replace(auto, sigma_max=0.004)
    assert float(perceive(frame, low).sigma) == pytest.approx(0.004)

    def pull(c):  # the gradient in a threshold still flows with the scale chosen inside
        return perceive(frame, auto.replace(coeff_spring=c)).max_pull

    assert float(jax.grad(pull)(jnp.float32(1.1))) == pytest.approx(float(f.max_pull) / 1.1, rel=1e-4)


def test_noise_kernel_measures_white_noise():
    from jaxcloth.geometry import height_map, height_noise

    rng = np.random.default_rng(3)
    for sigma_n in (0.0005, 0.002):
        z = rng.normal(0, sigma_n, (120, 160))
        assert float(height_noise(jnp.asarray(z, jnp.float32), jnp.ones(z.shape, bool))) == pytest.approx(
            sigma_n, rel=0.05
        )
        # the frame's kernel against the NumPy formula on its height map (np.percentile)
        frame = synthetic.top_down_frame(0.01 + z, 0.002)
        plane = (0.0, 0.0, 1.0, 0.0)
        noise, spacing = estimate_noise(frame, plane=plane)
        hm = height_map(frame, plane=jnp.asarray(plane), spacing=spacing)
        h, v = np.asarray(hm.height, np.float64), np.asarray(hm.valid)
        r = h[:-2, 1:-1] + h[2:, 1:-1] + h[1:-1, :-2] + h[1:-1, 2:] - 4 * h[1:-1, 1:-1]
        ok = v[1:-1, 1:-1] & v[:-2, 1:-1] & v[2:, 1:-1] & v[1:-1, :-2] & v[1:-1, 2:]
        r = r[ok]
        r = r[np.abs(r) <= np.percentile(np.abs(r), 99)]
        assert noise == pytest.approx(math.sqrt(np.mean(r**2) / 20), rel=0.02)
    flat = synthetic.top_down_frame(np.full((120, 160), 0.01), 0.002)
    assert estimate_noise(flat, plane=(0.0, 0.0, 1.0, 0.0))[0] < 1e-5


def test_label_components_match_scipy():
    rng = np.random.default_rng(1)
    for _ in range(4):
        m = ndimage.binary_opening(rng.random((50, 70)) < 0.55).astype(np.int32)
        lab = np.asarray(jax.jit(label_components)(jnp.asarray(m)))
        ref1, n1 = ndimage.label(m)
        ref0, n0 = ndimage.label(1 - m)
        ref = np.where(m == 1, ref1, ref0 + n1)
        # the same partition: labels map one to one
        assert len(set(zip(lab.ravel().tolist(), ref.ravel().tolist()))) == len(np.unique(lab)) == n0 + n1


@pytest.mark.parametrize("noise", [0.0, 0.0015])
def test_garment_mask_finds_the_garment_and_drops_specks(noise):
    sp = 0.003
    x, y = synthetic.grid_coordinates((120, 160), sp)
    truth = (np.abs(x + 0.03) <= 0.12) & (np.abs(y) <= 0.09)
    truth |= (x - 0.12) ** 2 + (y - 0.1) ** 2 < 0.03**2  # a second piece: kept
    z = np.where(truth, 0.004 + 0.01 * np.cos(12 * x) ** 2, 0.0)
    z[5, 150] = 0.02  # a speck: dropped
    z[60:64, 40:44] = 0.0  # a hole in the garment (a dropout): filled
    z = z + np.random.default_rng(0).normal(0, noise, z.shape)
    valid = np.ones(z.shape, bool)
    valid[60:64, 40:44] = False
    g = jax.jit(garment_mask, static_argnames=("spacing",))(
        jnp.asarray(z, jnp.float32), jnp.asarray(valid), (sp, sp)
    )
    m = np.asarray(g.mask)
    iou = (m & truth).sum() / (m | truth).sum()
    assert iou >= (0.95 if noise == 0 else 0.9)  # the issue's targets for ideal and Xtion-like depth
    assert not m[5, 150] and m[61, 41]
    assert float(g.area) == pytest.approx(m.sum() * sp * sp)
    r0, c0, r1, c1 = np.asarray(g.bbox)
    rows, cols = np.nonzero(m)
    assert (r0, c0, r1, c1) == (rows.min(), cols.min(), rows.max(), cols.max())


def test_ridges_and_grasps_exist_only_on_the_garment():
    frame, z = _tiny(noise=0.0004, seed=2)
    f = perceive(frame, PerceptionParams(sigma=0.007, sigma_max=0.008))  # the first test's compile
    g = np.asarray(f.garment)
    assert not np.any(np.asarray(f.ridges) & ~g) and not np.any(np.asarray(f.contours) & ~g)
    t = f.triplets
    ok = np.asarray(t.valid)
    r = np.asarray(t.ridge)[ok].round().astype(int)
    assert g[r[:, 0], r[:, 1]].all()


def _write_pcd(path, pts, *, width, height, data="ascii", extra=False):
    fields = "x y z rgb" if extra else "x y z"
    n = width * height
    head = (
        f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {' '.join(['4'] * len(fields.split()))}\n"
        f"TYPE {' '.join(['F'] * len(fields.split()))}\nCOUNT {' '.join(['1'] * len(fields.split()))}\n"
        f"WIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    )
    cols = np.concatenate([pts, np.zeros((n, 1))], 1) if extra else pts
    with open(path, "wb") as fh:
        fh.write(head.encode())
        if data == "ascii":
            fh.write("\n".join(" ".join(f"{v:.7g}" for v in row) for row in cols).encode())
        elif data == "binary":
            fh.write(cols.astype("<f4").tobytes())
        else:
            fh.write(struct.pack("<II", 8, 8) + b"\0" * 8)


def test_pcd_ascii_binary_organised_and_errors(tmp_path):
    from jaxcloth.errors import InputError
    from jaxcloth.io import load_frame
    from jaxcloth.pcd import read_pcd

    h, w, fx, cx, cy = 30, 40, 60.0, 19.5, 14.5
    v, u = np.mgrid[0:h, 0:w]
    zz = 1.0 + 0.005 * u
    pts = np.stack([(u - cx) / fx * zz, (v - cy) / fx * zz, zz], -1).reshape(-1, 3)
    pts[7] = np.nan
    for data in ("ascii", "binary"):
        _write_pcd(tmp_path / f"o_{data}.pcd", pts, width=w, height=h, data=data, extra=data == "binary")
        got, shape = read_pcd(tmp_path / f"o_{data}.pcd")
        assert shape == (h, w)
        np.testing.assert_allclose(got, pts, rtol=1e-6, equal_nan=True)
        frame, notes = load_frame(tmp_path / f"o_{data}.pcd")
        np.testing.assert_allclose(np.asarray(frame.K)[[0, 0, 1], [0, 2, 2]], [fx, cx, cy], rtol=1e-4)
        np.testing.assert_allclose(
            np.asarray(frame.depth),
            np.where(np.isfinite(zz), zz, 0).reshape(h, w) * np.asarray(frame.valid),
            rtol=1e-6,
        )
        assert "organised" in notes[0]
    _write_pcd(tmp_path / "u.pcd", pts[np.isfinite(pts).all(1)], width=h * w - 1, height=1, data="binary")
    got, shape = read_pcd(tmp_path / "u.pcd")
    assert shape is None and got.shape == (h * w - 1, 3)
    _write_pcd(tmp_path / "c.pcd", pts, width=w, height=h, data="binary_compressed")
    with pytest.raises(InputError, match="binary_compressed"):
        read_pcd(tmp_path / "c.pcd")
    (tmp_path / "t.pcd").write_bytes((tmp_path / "o_binary.pcd").read_bytes()[:-100])
    with pytest.raises(InputError, match="truncated"):
        read_pcd(tmp_path / "t.pcd")


@pytest.mark.slow
@pytest.mark.skipif(not (REAL / "flatnfold_sample" / "test_8192.pcd").exists(), reason="no shared real data")
def test_shared_pcd_is_read_and_perceived():
    from jaxcloth.pcd import read_pcd
    from jaxcloth.perceive_files import perceive_file

    pts, shape = read_pcd(REAL / "flatnfold_sample" / "test_8192.pcd")
    assert shape is None and pts.shape == (8192, 3)
    assert np.all(np.isfinite(pts)) and np.ptp(pts, 0).max() < 3.0  # metres, a table-top scene
    _, report, notes, sigma, _ = perceive_file(REAL / "flatnfold_sample" / "test_8192.pcd")
    assert report["garment"]["area_m2"] > 0
    # a coarse raster of a sparse cloud: the noise rule asks for more than the automatic bound,
    # and the frame is perceived again with kernels sized for it
    from jaxcloth.geometry import AUTO_SIGMA_MAX

    assert sigma > AUTO_SIGMA_MAX and any("above the automatic bound" in n for n in notes)


def test_cli_many_frames_summary_and_a_bad_file(tmp_path):
    from jaxcloth.cli import main

    d = tmp_path / "frames"
    d.mkdir()
    for i, ang in enumerate((0.2, 1.1)):
        wr = synthetic.Wrinkle(angle=ang, height=0.012, width=0.05, length=0.14)
        z = synthetic.wrinkled_surface(SHAPE, SP, [wr], garment=(0.2, 0.14))
        fr = synthetic.top_down_frame(z, SP)
        np.save(d / f"f{i}.npy", np.asarray(fr.depth))
    (d / "broken.npy").write_bytes(b"not a numpy file")
    intr = tmp_path / "k.json"
    K = np.asarray(fr.K)
    intr.write_text(f'{{"fx": {K[0, 0]}, "fy": {K[1, 1]}, "cx": {K[0, 2]}, "cy": {K[1, 2]}}}')
    out = tmp_path / "out"
    rc = main(["perceive", str(d), "--intrinsics", str(intr), "--sigma", "0.006", "--out", str(out)])
    assert rc == 3  # some frames failed
    with open(out / "summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["stem"] for r in rows] == ["broken", "f0", "f1"]
    assert rows[0]["status"] == "error" and "numpy" in rows[0]["error"].lower()
    for r in rows[1:]:
        assert r["status"] == "ok" and int(r["wrinkles"]) >= 1 and float(r["garment_area_m2"]) > 0.02
        assert (out / r["stem"] / "perception.json").exists() and (out / r["stem"] / "overlay.png").exists()
    assert main(["perceive", str(d / "broken.npy"), str(tmp_path / "none.npy"), "--out", str(out)]) == 2
    # a bound in millimetres is refused before any work
    assert main(["perceive", str(d / "f0.npy"), "--sigma-max", "16", "--out", str(out)]) == 2


def test_garment_mask_and_noise_kernel_under_vmap_equal_a_loop():
    from jaxcloth.geometry import height_noise

    rng = np.random.default_rng(5)
    sp = 0.003
    x, y = synthetic.grid_coordinates((60, 80), sp)
    zs = []
    for i in range(3):
        inside = (np.abs(x - 0.01 * i) <= 0.07 + 0.01 * i) & (np.abs(y) <= 0.05)
        zs.append(np.where(inside, 0.006, 0.0) + rng.normal(0, 0.0005 * i, x.shape))
    z = jnp.asarray(np.stack(zs), jnp.float32)
    v = jnp.ones(z.shape, bool)
    batched = jax.jit(jax.vmap(lambda a, b: garment_mask(a, b, (sp, sp))))(z, v)
    noise = jax.vmap(height_noise)(z, v)
    for i in range(3):
        one = garment_mask(z[i], v[i], (sp, sp))
        assert np.array_equal(np.asarray(batched.mask[i]), np.asarray(one.mask))
        assert float(batched.threshold[i]) == pytest.approx(float(one.threshold), rel=1e-6)
        assert float(noise[i]) == pytest.approx(float(height_noise(z[i], v[i])), rel=1e-6)
