"""The ``jaxcloth`` command under generated arguments and damaged input files.

Every case must end in one of two ways: a clear one-line error with exit status 2 (argparse's
and the commands' own checks), or a valid run, which here means that the command got past its
checks to its work (the episode loop, the bank's simulation, the perception, the matcher): that
work is replaced by a sentinel, so 200+ cases take seconds. Never a traceback.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import uuid
import zipfile

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxcloth.cli import main


class Reached(BaseException):
    """The command passed its checks and began its work (not an Exception: nothing catches it)."""


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Input files of every kind, sound and damaged."""
    from envs import EpisodeConfig, build_bank

    d = tmp_path_factory.mktemp("fuzz")
    bank = d / "bank"
    build_bank(EpisodeConfig(resolution=5), [0], bank, batch=1, threads=1, progress=False)
    out = {"bank": bank}
    # a truncated shard, a manifest that is not JSON, a manifest without its shard's arrays
    for name, damage in (
        (
            "bank_truncated",
            lambda p: p.with_suffix(".npz").write_bytes(p.with_suffix(".npz").read_bytes()[:900]),
        ),
        ("bank_bad_json", lambda p: p.write_text("{not json")),
        (
            "bank_wrong_shape",
            lambda p: p.write_text(json.dumps(dict(json.loads(p.read_text()), seeds=[0, 1]))),
        ),
        ("bank_not_zip", lambda p: p.with_suffix(".npz").write_bytes(b"PK\x03\x04garbage")),
    ):
        dst = d / name
        dst.mkdir()
        for f in bank.iterdir():
            (dst / f.name).write_bytes(f.read_bytes())
        damage(next(dst.glob("shard-*.json")))
        out[name] = dst
    (d / "empty_dir").mkdir()
    out["empty_dir"] = d / "empty_dir"
    out["missing"] = d / "no_such_thing"
    out["a_file"] = d / "a_file.txt"
    out["a_file"].write_text("hello")
    # results folders: torn lines in the middle and at the end, a line that is a JSON list
    res = d / "results_torn"
    res.mkdir()
    (res / "episodes.jsonl").write_text('{"seed": 0, "task": "other"}\n{"seed": 1, "ta\n[1, 2]\n{"seed": 2')
    out["results_torn"] = res
    res = d / "results_is_dir"
    (res / "episodes.jsonl").mkdir(parents=True)
    out["results_is_dir"] = res
    # depth inputs
    depth = np.full((60, 80), 1000, np.uint16)
    depth[20:40, 20:60] = 980
    cv2.imwrite(str(d / "depth.png"), depth)
    cv2.imwrite(str(d / "colour.png"), np.zeros((60, 80, 3), np.uint8))
    cv2.imwrite(str(d / "zeros.png"), np.zeros((60, 80), np.uint16))
    np.save(d / "depth3d.npy", np.ones((2, 3, 4)))
    (d / "empty.png").write_bytes(b"")
    for k in ("depth.png", "colour.png", "zeros.png", "depth3d.npy", "empty.png"):
        out[k] = d / k
    # parameter files: intrinsics and stereo calibrations
    for name, text in (
        ("K.json", json.dumps({"fx": 80.0, "fy": 80.0, "cx": 40.0, "cy": 30.0})),
        ("K_negative.json", json.dumps({"fx": -80.0, "fy": 80.0, "cx": 40.0, "cy": 30.0})),
        ("K_missing.json", json.dumps({"fx": 80.0})),
        ("K_text.json", json.dumps({"fx": "eighty", "fy": 80.0, "cx": 40.0, "cy": 30.0})),
        ("K_garbage.json", "{{{"),
        ("K_list.json", "[1, 2, 3]"),
        ("calib_garbage.yaml", "%YAML:1.0\n---\nK1: [oops"),
        ("calib_empty.json", "{}"),
    ):
        (d / name).write_text(text)
        out[name] = d / name
    return out


@pytest.fixture
def sentinels(monkeypatch):
    """The commands' work replaced by :class:`Reached`."""
    import envs.local_executors as executors
    import envs.starts as starts
    import jaxcloth.geometry as geometry
    import jaxcloth.stereo as stereo

    def reached(*a, **k):
        raise Reached

    monkeypatch.setattr(executors.InProcess, "run", reached)
    monkeypatch.setattr(executors.LocalPool, "__init__", reached)
    monkeypatch.setattr(starts, "simulate_starts", reached)
    monkeypatch.setattr(geometry, "perceive", reached)
    monkeypatch.setattr(stereo, "match", reached)
    import envs.ray_executor as ray_executor

    monkeypatch.setattr(ray_executor.RayExecutor, "__init__", reached)


INTS = st.sampled_from(["-1", "0", "1", "2", "x", "1.5", "", "99999999999999999999"])
FLOATS = st.sampled_from(["nan", "-0.1", "0", "inf", "abc", "0.01", "1e-9", "-inf"])
BANKS = st.sampled_from(
    ["bank", "bank_truncated", "bank_bad_json", "bank_wrong_shape", "bank_not_zip", "empty_dir", "missing",
     "a_file"]
)  # fmt: skip
OUTS = st.sampled_from(["fresh", "results_torn", "results_is_dir", "a_file"])
DEPTHS = st.sampled_from(
    ["depth.png", "colour.png", "zeros.png", "depth3d.npy", "empty.png", "missing", "empty_dir"]
)
INTRINSICS = st.sampled_from(["K.json", "K_negative.json", "K_missing.json", "K_text.json", "K_garbage.json",
                              "K_list.json", "missing"])  # fmt: skip
CALIBS = st.sampled_from(["calib_garbage.yaml", "calib_empty.json", "missing", "K.json"])


def _optional(name, values):
    return st.one_of(st.just([]), values.map(lambda v: [name, v]))


@st.composite
def episode_args(draw, files, command):
    args = [command]
    for name, values in (
        ("--episodes", INTS),
        ("--seed", INTS),
        ("--batch", INTS),
        ("--threads", INTS),
        ("--max-iterations", INTS),
        ("--resolution", st.sampled_from(["5", "2", "-3", "x"])),
        ("--workers", INTS),
        ("--garment", st.sampled_from(["towel", "sock", ""])),
        ("--sensor", st.sampled_from(["ideal", "sonar"])),
        ("--arms", st.sampled_from(["dual", "three"])),
        ("--start", st.sampled_from(["crumpled", "exploded"])),
    ):
        args += draw(_optional(name, values))
    args += draw(_optional("--starts", BANKS.map(lambda k: str(files[k]))))
    if command == "flatten":
        sets = ["coeff_spring=2", "coeff_spring=x", "nope=1", "sigma", "halt_distance=-1", "coeff_spring=nan"]
        args += draw(_optional("--set", st.sampled_from(sets)))
        args += draw(_optional("--render", INTS))
    if command == "sweep":
        args += ["--param", draw(st.sampled_from(["coeff_spring", "nope"]))]
        args += ["--values", draw(st.sampled_from(["1,2", "", "1:2:3", "a,b", "1:2:x", "2:1:0"]))]
    if command == "tune":
        args += ["--params", draw(st.sampled_from(["coeff_spring", "nope", "coeff_spring,halt_distance"]))]
        args += ["--ranges", draw(st.sampled_from(["1:2", "2:1", "x:y", "1:2,3", "0.5:9"]))]
        args += ["--budget", draw(INTS)]
        args += draw(_optional("--objective", st.sampled_from(["rni", "fastest"])))
    out = draw(OUTS)
    args += ["--out", str(files[out]) if out != "fresh" else str(files["empty_dir"] / uuid.uuid4().hex)]
    return args


@st.composite
def cli_args(draw, files):
    command = draw(st.sampled_from(["flatten", "sweep", "tune", "starts", "perceive", "match", "bogus"]))
    if command in ("flatten", "sweep", "tune"):
        return draw(episode_args(files, command))
    if command == "starts":
        args = ["starts", draw(st.sampled_from(["build", "eat"]))]
        args += draw(_optional("--count", INTS)) + draw(_optional("--seed", INTS))
        args += draw(_optional("--batch", INTS)) + draw(
            _optional("--garment", st.sampled_from(["towel", "sock"]))
        )
        args += ["--resolution", "5", "--out", str(files["empty_dir"] / uuid.uuid4().hex)]
        return args
    if command == "perceive":
        args = ["perceive", *(str(files[k]) for k in draw(st.lists(DEPTHS, min_size=1, max_size=2)))]
        args += draw(_optional("--intrinsics", INTRINSICS.map(lambda k: str(files[k]))))
        args += draw(_optional("--sigma", FLOATS)) + draw(_optional("--sigma-max", FLOATS))
        args += draw(_optional("--depth-scale", FLOATS))
        return args + ["--out", str(files["empty_dir"] / uuid.uuid4().hex)]
    if command == "match":
        args = ["match", str(files[draw(DEPTHS)]), str(files[draw(DEPTHS)])]
        args += draw(_optional("--calib", CALIBS.map(lambda k: str(files[k]))))
        args += draw(_optional("--max-disparity", INTS)) + draw(_optional("--levels", INTS))
        return args + ["--out", str(files["empty_dir"] / uuid.uuid4().hex)]
    return ["bogus", "--help-me"]


def _run(argv) -> tuple[int | str, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code
        except Reached:
            rc = "reached"
    return rc, err.getvalue()


@settings(max_examples=220, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_every_generated_command_line_ends_in_one_error_line_or_a_run(files, sentinels, data, recwarn):
    argv = data.draw(cli_args(files))
    rc, err = _run(argv)
    assert "Traceback" not in err, (argv, err)
    if rc in ("reached", 0):
        return
    progress = re.compile(r"\d+%\|")  # tqdm's bars
    lines = [
        ln for ln in err.splitlines() if ln.strip() and ": warning: " not in ln and not progress.search(ln)
    ]
    assert rc == 2, (argv, rc, err)
    assert all(": error: " in line for line in lines), (argv, err)
    # one line; perceive on several frames names each bad frame on a line of its own
    frames = sum(1 for a in argv[1:] if not a.startswith("-")) if argv[0] == "perceive" else 1
    assert 1 <= len(lines) <= max(1, frames), (argv, err)


@pytest.mark.parametrize(
    "argv_tail, where",
    [
        (["flatten", "--episodes", "-1"], "--episodes"),
        (["flatten", "--episodes", "2", "--starts", "{bank_truncated}"], "shard-00000.npz"),
        (["flatten", "--episodes", "2", "--starts", "{bank_bad_json}"], "shard-00000"),
        (["flatten", "--episodes", "2", "--starts", "{bank_wrong_shape}"], "shard-00000.npz"),
        (["starts", "build", "--count", "0", "--out", "{empty_dir}/b"], "--count"),
        (["flatten", "--episodes", "2", "--out", "{results_is_dir}"], "episodes.jsonl is not a file"),
        (["flatten", "--episodes", "2", "--out", "{a_file}"], "a_file.txt is a file"),
        (["perceive", "{depth3d.npy}"], "depth3d.npy"),
        (["perceive", "{depth.png}", "--intrinsics", "{K_garbage.json}"], "K_garbage.json"),
    ],
)
def test_named_errors(files, sentinels, argv_tail, where, tmp_path):
    """The errors a new user met, each naming its argument or file, before any work."""
    argv = []
    for a in argv_tail:
        for k, v in files.items():
            a = a.replace("{" + k + "}", str(v))
        argv.append(a)
    if argv[0] == "flatten":
        argv += ["--resolution", "5"] + ([] if "--out" in argv else ["--out", str(tmp_path / "out")])
    rc, err = _run(argv)
    assert rc == 2 and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1 and where in err, err


def test_a_torn_line_in_the_middle_is_moved_aside_named_and_its_seed_rerun(tmp_path):
    from envs.results import TORN, ResultStore, TornRecords

    jsonl = tmp_path / "episodes.jsonl"
    good = [json.dumps({"seed": s, "task": "flatten"}) for s in range(3)]
    jsonl.write_text(f"{good[0]}\n{good[1][:9]}\n{good[2]}\n")
    with pytest.warns(TornRecords, match=r"line 2\b.*episodes.jsonl.torn"):
        store = ResultStore(tmp_path)
    with store:
        assert store.done({"task": "flatten"}) == {(0, None), (2, None)}  # seed 1 runs again
    assert jsonl.read_text() == f"{good[0]}\n{good[2]}\n"
    assert (tmp_path / TORN).read_text() == good[1][:9] + "\n"  # nothing lost
    with ResultStore(tmp_path):  # a sound file: no warning (filterwarnings = error)
        pass


def test_a_damaged_shard_is_named_when_the_bank_opens(files):
    from envs.starts import DamagedBank, StartBank

    for name in ("bank_truncated", "bank_not_zip", "bank_wrong_shape", "bank_bad_json"):
        with pytest.raises(DamagedBank, match="shard-00000"):
            StartBank(files[name])
    assert len(StartBank(files["bank"])) == 1
    with zipfile.ZipFile(next(files["bank"].glob("*.npz"))) as z:  # the sound bank is whole
        assert z.testzip() is None


def test_a_bank_of_another_start_fingerprint_or_an_old_format_is_refused(files, tmp_path):
    from envs import EpisodeConfig
    from envs.episode import open_bank
    from envs.starts import BankMismatch

    config = EpisodeConfig(resolution=5)
    assert open_bank(files["bank"], config).seeds == [0]
    for change, match in (
        (lambda m: m["fingerprint"]["packages"].update(numpy="1.0.0"), r"numpy 1\.0\.0 -> "),
        (lambda m: m.update(format=1), "no numerical fingerprint"),
        # an item a start does not depend on (the perception's XLA) leaves the bank usable
        (lambda m: m["fingerprint"].update(xla_isa="AVX512"), None),
    ):
        bank = tmp_path / f"bank{len(list(tmp_path.iterdir()))}"
        bank.mkdir()
        for f in files["bank"].iterdir():
            (bank / f.name).write_bytes(f.read_bytes())
        mf = next(bank.glob("shard-*.json"))
        man = json.loads(mf.read_text())
        change(man)
        mf.write_text(json.dumps(man))
        if match is None:
            assert open_bank(bank, config).seeds == [0]
        else:
            with pytest.raises(BankMismatch, match=match):
                open_bank(bank, config)
