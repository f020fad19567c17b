"""The ``jaxcloth perceive`` command end to end, and its errors."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from jaxcloth import synthetic
from jaxcloth.cli import main
from jaxcloth.io import read_ply

SP = 0.002


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    wr = [
        synthetic.Wrinkle(center=(-0.06, 0.0), angle=0.5, height=0.012, width=0.045, length=0.18),
        synthetic.Wrinkle(center=(0.1, 0.05), angle=-1.0, height=0.008, width=0.035, length=0.12),
    ]
    z = synthetic.wrinkled_surface((200, 260), SP, wr, garment=(0.46, 0.36))
    frame = synthetic.top_down_frame(z, SP)
    png = d / "depth.png"
    cv2.imwrite(str(png), np.round(np.asarray(frame.depth) * 1000).astype(np.uint16))
    K = d / "K.json"
    K.write_text(
        json.dumps(
            {
                k: float(v)
                for k, v in zip(
                    ("fx", "fy", "cx", "cy"), (frame.K[0, 0], frame.K[1, 1], frame.K[0, 2], frame.K[1, 2])
                )
            }
        )
    )
    return d, png, K, wr, z


def test_perceive_png_end_to_end(scene, tmp_path):
    _, png, K, wr, _ = scene
    out = tmp_path / "out"
    assert main(["perceive", str(png), "--intrinsics", str(K), "--out", str(out)]) == 0
    report = json.loads((out / "perception.json").read_text())
    assert (out / "overlay.png").stat().st_size > 10_000
    assert report["halt"] is False
    ws = report["wrinkles"]
    assert len(ws) == 2
    assert [w["volume_m3"] for w in ws] == sorted((w["volume_m3"] for w in ws), reverse=True)
    for w in ws:
        assert set(w) >= {
            "direction_deg",
            "length_m",
            "width_m",
            "height_m",
            "volume_m3",
            "pull_distance_m",
            "endpoints_px",
            "polynomial",
            "n_triplets",
        }
        assert -90 <= w["direction_deg"] < 90
    dirs = sorted(w["direction_deg"] for w in ws)
    assert dirs[0] == pytest.approx(np.degrees(-1.0), abs=3) and dirs[1] == pytest.approx(
        np.degrees(0.5), abs=3
    )
    big = ws[0]
    assert big["height_m"] == pytest.approx(0.012, rel=0.15) and big["width_m"] == pytest.approx(
        0.045, rel=0.15
    )
    cands = report["grasp_candidates"]
    assert cands and set(cands[0]) >= {"point_m", "normal", "rotation_deg", "height_m", "flatness"}
    assert [c["flatness"] for c in cands] == sorted((c["flatness"] for c in cands), reverse=True)


# ~50 s (a CLI process compiles perception); the PNG end-to-end test stays in the default run
@pytest.mark.slow
def test_perceive_json_path_and_ply(scene, tmp_path):
    _, _, _, wr, z = scene
    # a point cloud of the garment surface (world frame, z up), binary PLY
    x, y = synthetic.grid_coordinates(z.shape, SP)
    pts = np.stack([x.ravel(), -y.ravel(), z.ravel()], -1).astype(np.float32)
    ply = tmp_path / "cloud.ply"
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    ply.write_bytes(header.encode() + pts.tobytes())
    np.testing.assert_allclose(read_ply(ply), pts, rtol=1e-6)
    js = tmp_path / "r" / "report.json"
    assert main(["perceive", str(ply), "--out", str(tmp_path / "o"), "--json", str(js)]) == 0
    report = json.loads(js.read_text())
    assert len(report["wrinkles"]) == 2
    assert report["wrinkles"][0]["height_m"] == pytest.approx(0.012, rel=0.2)


def _run(args):
    return subprocess.run([sys.executable, "-m", "jaxcloth.cli", *args], capture_output=True, text=True)


def test_bad_inputs_exit_2(tmp_path):
    rgb = tmp_path / "rgb.png"
    cv2.imwrite(str(rgb), np.zeros((20, 30, 3), np.uint8))
    zeros = tmp_path / "zeros.png"
    cv2.imwrite(str(zeros), np.zeros((20, 30), np.uint16))
    txt = tmp_path / "depth.txt"
    txt.write_text("1 2 3")
    cases = {
        str(tmp_path / "missing.png"): "not found",
        str(txt): "unknown depth file type",
        str(rgb): "channels",
        str(zeros): "no valid depth",
    }
    for path, msg in cases.items():
        r = _run(["perceive", path, "--out", str(tmp_path / "o")])
        assert r.returncode == 2, (path, r.stderr)
        lines = [ln for ln in r.stderr.strip().splitlines() if ln]
        assert len(lines) == 1 and msg in lines[0], r.stderr
