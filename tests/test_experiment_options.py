"""The experiment scripts' shared options (experiments/_common.py) reach every condition's config."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "highly_wrinkled_towel.py"


def _script(*args):
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, env=env)


def test_set_and_outline_pulls_reach_each_condition(tmp_path):
    out = tmp_path / "hw"
    r = _script("--episodes", "1", "--seed", "3", "--start", "flat", "--sensors", "ideal", "--arms", "dual",
                "--max-iterations", "1", "--coeff-spring", "3", "--set", "coeff_spring=4", "--set",
                "halt_distance=0.004", "--outline-pulls", "--out", str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    (rec,) = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert rec["seed"] == 3 and rec["outline_pulls"] is True
    assert rec["perception"] == {"coeff_spring": 4.0, "halt_distance": 0.004}  # --set after --coeff-spring


def test_a_bad_set_is_refused_before_any_episode(tmp_path):
    out = tmp_path / "bad"
    r = _script("--episodes", "1", "--set", "sigma=9", "--out", str(out))
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode != 0 and lines == ["error: --set sigma=9 is out of range [0.0001, 0.1]"], r.stderr
    assert not (out / "episodes.jsonl").exists()
