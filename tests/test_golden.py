"""The golden records (envs/golden_records.json) reproduced on this machine, and ``jaxcloth check``.

This is the one test that holds the chaotic outcomes of particular seeds: crumpled-towel
episodes with ideal and Xtion depth, grasp trials, the single-wrinkle benchmark and the
perception's reports on the shared real frames. Discrete fields must agree exactly, floats
within envs.golden's tolerance. A failure names the case, the record, the field, the first
stage of the first iteration that parts, and the fingerprint items in which this machine differs
from the one that wrote the file.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from envs import golden
from jaxcloth.cli import main

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def _user_env() -> dict:
    """The environment a user's process has: without the test run's XLA -O0 (conftest), which
    compiles other numerics than the default level the golden records were made at."""
    flags = [t for t in os.environ.get("XLA_FLAGS", "").split() if "xla_backend_optimization_level" not in t]
    env = dict(os.environ, XLA_FLAGS=" ".join(flags))
    if not flags:
        env.pop("XLA_FLAGS")
    return env


def _check(*argv) -> subprocess.CompletedProcess:
    """``jaxcloth check ARGV`` in a process of its own, as a user runs it."""
    cmd = [sys.executable, "-m", "jaxcloth.cli", "check", *map(str, argv)]
    return subprocess.run(cmd, env=_user_env(), capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def want():
    return golden.load()


@pytest.fixture(scope="module")
def have(want, tmp_path_factory):
    """This machine's golden document, written by ``jaxcloth check --write``."""
    path = tmp_path_factory.mktemp("golden") / "here.json"
    data = ["--data", REAL] if REAL.is_dir() else []
    proc = _check("--write", path, *data)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return golden.load(path)


def test_the_golden_records_cover_every_case(want):
    assert set(want["records"]) == set(golden.CASES)
    n = {case: len(recs) for case, recs in want["records"].items()}
    assert n == {"flatten_ideal": 4, "flatten_xtion": 4, "grasp": 4, "single_wrinkle": 16, "real_frames": 3}
    # the cases hold outcomes, not only starts: actions, halts at the cap, grasps and wrinkles
    flat = want["records"]["flatten_ideal"] + want["records"]["flatten_xtion"]
    assert sum(r["iterations"] for r in flat) >= 4
    assert any(r["wrinkles"] for r in want["records"]["real_frames"])
    for case, stages in want["stages"].items():
        assert all(set(s) == {"start", "frame", "features", "plan"} for s in stages.values()), case


def test_the_golden_records_are_reproduced_on_this_machine(want, have):
    differs = golden.compare(want, have)
    assert differs == [], "\n".join(differs)
    if not REAL.is_dir():
        pytest.skip(f"the real frames were not checked: no {REAL}")


def test_compare_names_the_record_field_and_stage_that_differ(want, have):
    altered = json.loads(json.dumps(want))
    rec = altered["records"]["flatten_ideal"][1]
    rec["final_coverage"] += 0.01
    altered["stages"]["flatten_ideal"][str(rec["seed"])]["features"] = "0" * 16
    lines = golden.compare(altered, have)
    assert len(lines) == 1, lines
    assert f"flatten_ideal seed {rec['seed']}: field 'final_coverage'" in lines[0]
    assert "first differing stage of iteration 1: features" in lines[0]
    # a float within the tolerance is the same record; an integer one off is not
    altered = json.loads(json.dumps(want))
    altered["records"]["flatten_xtion"][0]["final_coverage"] += 0.4 * golden.ABS_TOL
    assert golden.compare(altered, have) == []
    altered["records"]["grasp"][0]["shots"] += 1
    assert "field 'shots'" in golden.compare(altered, have)[0]


def test_jaxcloth_check_passes_here_and_fails_naming_the_field_of_an_altered_record(want, have, tmp_path):
    proc = _check("--cases", "single_wrinkle,grasp")
    assert proc.returncode == 0 and "all 20 records of grasp, single_wrinkle agree" in proc.stdout, proc
    altered = json.loads(json.dumps(want))
    rec = altered["records"]["single_wrinkle"][5]
    rec["iterations"] += 1
    path = tmp_path / "golden.json"
    path.write_text(json.dumps(altered))
    proc = _check("--cases", "single_wrinkle", "--golden", path)
    assert proc.returncode == 1, proc
    line = (
        f"DIFFERS single_wrinkle seed {rec['seed']} wrinkle {json.dumps(rec['wrinkle'])}: field 'iterations'"
    )
    assert line in proc.stdout and "1 of 16 records differ" in proc.stdout, proc.stdout


def test_jaxcloth_check_refuses_a_file_that_is_not_golden_records(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2")
    assert main(["check", "--golden", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.json" in err and len(err.strip().splitlines()) == 1
    assert main(["check", "--cases", "flatten_sideways"]) == 2
    assert "flatten_sideways" in capsys.readouterr().err
