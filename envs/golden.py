"""Golden records: reference results that every machine and every locked install reproduces.

:func:`make_golden` runs a small fixed set of cases and returns their records with the
fingerprint of the process that made them (:func:`jaxcloth.reproducibility.fingerprint`):

* ``flatten_ideal``, ``flatten_xtion``: wrinkled 13 × 13 towels (the default start), dual arm,
  ideal and Xtion depth;
* ``grasp``: grasp trials on crumpled towels;
* ``single_wrinkle``: the single-wrinkle benchmark's task at four angles in −45..45°;
* ``real_frames``: the perception's report on the shared real Kinect frames (where the data is).

Besides the records, each flattening and grasp case keeps digests (SHA-256, 16 hex digits) of the
stages of its first iteration, per seed: the start's state, the sensor's frame, the perception's
features and the planner's joint angles. :func:`compare` checks a new run against the golden one:
discrete fields (integers, strings, booleans, None) exactly, floats within :data:`ABS_TOL` +
:data:`REL_TOL` · |value|; where a record differs it names the first stage whose digest
differs and the fingerprint items in which the two processes differ (package versions, CPU,
the pins), which explain it. ``jaxcloth check`` runs both.

The records are the runner's own (:func:`envs.episode.run_episodes`), so they depend on the seed
and config alone; ``wall_time_s`` is left out.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from pathlib import Path

import numpy as np

from jaxcloth.reproducibility import continuation, differences, fingerprint

__all__ = [
    "ABS_TOL",
    "REL_TOL",
    "GOLDEN_PATH",
    "CASES",
    "STAGES",
    "compare",
    "fingerprint_differences",
    "load",
    "make_golden",
    "stage_digests",
    "write",
]

#: the committed golden records
GOLDEN_PATH = Path(__file__).with_name("golden_records.json")
#: float tolerance: records keep 5 decimals, so one unit in the last place, plus a relative part
#: for large values (integers, such as steps, are compared exactly)
ABS_TOL = 1e-5
REL_TOL = 1e-6
#: fields that are not results: the wall time differs on every run
SKIP_FIELDS = ("wall_time_s",)
#: the first iteration's stages whose digests the golden cases keep, in the order they happen
STAGES = ("start", "frame", "features", "plan")
FORMAT = 1
#: the worlds of every golden run: one batch shape, so the cases share their compiled perception
#: (the runner makes no more worlds than a run has seeds: every run has BATCH seeds)
BATCH = 4
#: the golden seeds of each case
FLATTEN_SEEDS = (0, 1, 2, 3)
GRASP_SEEDS = (0, 1, 2, 3)
#: seeds of each single-wrinkle angle (placements jittered per seed, as the benchmark's repeats)
WRINKLE_SEEDS = (0, 1, 2, 3)
WRINKLE_ANGLES_DEG = (-45.0, -15.0, 15.0, 45.0)
#: the real frames' height-map grid, m per cell (a Kinect frame at ~1.1 m: about 2 mm)
REAL_FRAME_SPACING = (0.002, 0.002)


def _flatten(sensor: str):
    """A wrinkled 13 × 13 towel, dual arm: three actions with ideal depth, two with the Xtion
    (whose process also compiles the real frames' perception: the check's slower half)."""
    from envs.config import EpisodeConfig

    return EpisodeConfig(resolution=13, max_iterations=3 if sensor == "ideal" else 2, sensor=sensor)


def _cases() -> dict:
    """name -> (config, seeds) of the episode cases."""
    from envs.config import EpisodeConfig, GraspConfig

    cases = {
        "flatten_ideal": [(_flatten("ideal"), FLATTEN_SEEDS)],
        "flatten_xtion": [(_flatten("xtion"), FLATTEN_SEEDS)],
        "grasp": [(GraspConfig(garment="towel", resolution=13), GRASP_SEEDS)],
        "single_wrinkle": [
            (
                EpisodeConfig(
                    start="single_wrinkle",
                    resolution=13,
                    max_iterations=2,
                    wrinkle=(math.radians(a), 0.03, 0.08),
                ),
                WRINKLE_SEEDS,
            )
            for a in WRINKLE_ANGLES_DEG
        ],
    }
    return cases


CASES = ("flatten_ideal", "flatten_xtion", "grasp", "single_wrinkle", "real_frames")


def _digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a))
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def stage_digests(config, seeds, planner) -> dict:
    """Digests of the first iteration's stages per seed: ``{seed: {"start", "frame",
    "features", "plan"}}`` (the start state, the sensor's depth and validity, every leaf of the
    perception's features, the planner's grasp joint angles and modes). The same code path as
    the runner's first iteration (:mod:`envs.loop`), one batch of all seeds (at most
    :data:`BATCH`)."""
    import jax

    from envs.episode import task_for
    from envs.loop import setup
    from jaxcloth.geometry import perceive_batch
    from jaxcloth.policy import plan_flattening

    if not 1 <= len(seeds) <= BATCH:
        raise ValueError(f"stage_digests takes 1 to {BATCH} seeds, got {len(seeds)}")
    task = task_for(config)
    world = setup(task.config, BATCH, 1)
    try:
        sim, sensor = world.sim, world.sensor
        ids = np.arange(len(seeds))
        sim.reset(ids)
        task.simulate_starts(sim, ids, list(seeds))
        states = sim.get_state(ids)
        frames = sensor.frames(sim, ids, keys=np.asarray(seeds), frame_index=np.zeros(len(seeds), int))
        # the runner's fixed batch: idle rows repeat a frame and are masked out
        row = np.minimum(np.arange(BATCH), len(seeds) - 1)
        frames = jax.tree.map(lambda x: x[row], frames)
        active = np.arange(BATCH) < len(seeds)
        feats = jax.tree.map(lambda x: x[: len(seeds)], perceive_batch(frames, world.params, active=active))
        leaves = [np.asarray(x) for x in jax.tree.leaves(feats)]
        plans = jax.tree.map(np.asarray, plan_flattening(feats))
        act = planner.plan(plans, arms=getattr(task.config, "arms", "dual"))
        out = {}
        for i, s in enumerate(seeds):
            digests = (
                _digest(states[i]),
                _digest(np.asarray(frames.depth)[i], np.asarray(frames.valid)[i]),
                _digest(*(x[i] for x in leaves)),
                _digest(np.nan_to_num(act.q_grasp[i], nan=-9.0), act.mode[i]),
            )
            out[str(s)] = dict(zip(STAGES, digests))
        return out
    finally:
        world.close()


def _episode_records(config, seeds, planner) -> list[dict]:
    from envs.episode import run_episodes

    recs = run_episodes(config, list(seeds), batch=BATCH, threads=1, progress=False, planner=planner)
    return [{k: v for k, v in r.items() if k not in SKIP_FIELDS} for r in recs]


def _real_frames(data: Path | None) -> list[dict] | None:
    """The perception's report (``jaxcloth perceive``'s JSON) of each shared real frame, every
    frame on the grid :data:`REAL_FRAME_SPACING`."""
    if data is None:
        return None
    paths = sorted(Path(data).glob("clopema_ctu/cloD*.png"))
    if not paths:
        return None
    from jaxcloth.geometry import PerceptionParams
    from jaxcloth.perceive_files import perceive_file

    # one grid spacing for every frame (the spacing is a static size: one compiled perception;
    # by default the frames' own spacings, 2.0 and 2.2 mm, would compile it twice)
    params = PerceptionParams(spacing=REAL_FRAME_SPACING)
    out = []
    for p in paths:
        _, report, _, sigma, _ = perceive_file(p, params=params)
        report["source"] = p.name  # where the data lies is not a result
        out.append({"frame": p.name, "sigma": round(float(sigma), 7), **_rounded(report)})
    return out


def _rounded(value, digits: int = 7):
    """A JSON report with its floats rounded (records keep 5 decimals; reports keep more)."""
    if isinstance(value, float):
        return round(value, digits) if math.isfinite(value) else repr(value)
    if isinstance(value, dict):
        return {k: _rounded(v, digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_rounded(v, digits) for v in value]
    return value


#: the cases grouped by the perception program they compile (one batch of ideal frames; one of
#: Xtion frames; the real frames' own): ``make_golden`` runs the groups in parallel processes
GROUPS = (("flatten_ideal", "grasp", "single_wrinkle"), ("flatten_xtion", "real_frames"))


def make_golden(cases=CASES, *, data: str | Path | None = None, workers: int = 1, progress=print) -> dict:
    """Run the golden cases (a subset of :data:`CASES`) and return the golden document:
    ``{"format", "fingerprint", "tolerance", "records": {case: [...]}, "stages": {case: {...}},
    "seconds": {case: s}}``. ``data``: the folder of the shared real data (``shared/data/real``),
    without which ``real_frames`` is left out. ``workers`` > 1 runs the :data:`GROUPS` in that
    many processes at once (the same records: each depends on its seed and config alone)."""
    cases = [c for c in CASES if c in set(cases)]
    groups = [[c for c in g if c in cases] for g in GROUPS]
    groups = [g for g in groups if g]
    out = {
        "format": FORMAT,
        "fingerprint": fingerprint(),
        "tolerance": {"abs": ABS_TOL, "rel": REL_TOL},
        "records": {},
        "stages": {},
        "seconds": {},
    }
    data = None if data is None else str(data)
    if workers > 1 and len(groups) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(min(workers, len(groups)), mp_context=ctx) as pool:
            futures = [pool.submit(_run_cases, g, data) for g in groups]
            parts = [f.result() for f in as_completed(futures)]
    else:
        parts = [_run_cases(g, data) for g in groups]
    for part in parts:
        for key in ("records", "stages", "seconds"):
            out[key].update(part[key])
    out["records"] = {c: out["records"][c] for c in cases if c in out["records"]}
    if progress:
        for c in out["records"]:
            progress(f"  {c}: {len(out['records'][c])} records in {out['seconds'][c]:.1f} s")
    return out


def _run_cases(cases, data: str | None) -> dict:
    """The records, stage digests and seconds of ``cases`` (one process)."""
    from jaxcloth.policy import Planner

    planner = Planner()
    out = {"records": {}, "stages": {}, "seconds": {}}
    table = _cases()
    for name in cases:
        t0 = time.perf_counter()
        if name == "real_frames":
            recs = _real_frames(Path(data) if data is not None else None)
            if recs is None:
                continue
            out["records"][name] = recs
        else:
            recs, stages = [], {}
            for config, seeds in table[name]:
                recs += _episode_records(config, seeds, planner)
                if config.start != "single_wrinkle":
                    stages.update(stage_digests(config, seeds, planner))
            out["records"][name] = recs
            if stages:
                out["stages"][name] = stages
        out["seconds"][name] = round(time.perf_counter() - t0, 1)
    return out


def _same(a, b) -> bool:
    """Whether two record values agree: floats within the tolerance, everything else exactly."""
    if isinstance(a, float) or isinstance(b, float):
        if any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in (a, b)):
            return False
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return abs(a - b) <= ABS_TOL + REL_TOL * abs(a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


def _key(case: str, rec: dict) -> str:
    if case == "real_frames":
        return rec["frame"]
    key = f"seed {rec['seed']}"
    if "wrinkle" in rec:
        key += f" wrinkle {rec['wrinkle']}"
    return key


def compare(golden: dict, new: dict) -> list[str]:
    """One line per difference between a golden document and a new one (empty: they agree).

    Each line names the case, the record (seed, or frame), the field with both values, the first
    stage of the first iteration whose digest differs, and the fingerprint items in which the
    two processes differ. A case the new document lacks (no real data here) is not compared."""
    lines = []
    fp_diff = fingerprint_differences(golden, new)
    why = f"; fingerprint: {', '.join(fp_diff)}" if fp_diff else "; the fingerprints agree"
    for case, want in golden["records"].items():
        have = new["records"].get(case)
        if have is None:
            continue
        have_by = {_key(case, r): r for r in have}
        for rec in want:
            k = _key(case, rec)
            got = have_by.get(k)
            if got is None:
                lines.append(f"{case} {k}: missing from this run")
                continue
            for field in sorted(set(rec) | set(got)):
                if not _same(rec.get(field), got.get(field)):
                    stage = _first_stage(golden, new, case, rec)
                    lines.append(
                        f"{case} {k}: field {field!r} is {_short(got.get(field))}, golden "
                        f"{_short(rec.get(field))}{stage}{why}"
                    )
                    break
    return lines


def fingerprint_differences(golden: dict, new: dict) -> list[str]:
    """The items, one line each, in which the processes that made two golden documents differ
    where a record can depend on them (:func:`~jaxcloth.reproducibility.continuation`)."""
    return differences(continuation(golden["fingerprint"]), continuation(new["fingerprint"]))


def _first_stage(golden, new, case, rec) -> str:
    want = golden.get("stages", {}).get(case, {}).get(str(rec.get("seed")))
    have = new.get("stages", {}).get(case, {}).get(str(rec.get("seed")))
    if not want or not have:
        return ""
    for stage in STAGES:
        if want.get(stage) != have.get(stage):
            return f"; first differing stage of iteration 1: {stage}"
    return "; iteration 1's stages agree to the bit (it parts later)"


def _short(v, n: int = 60) -> str:
    text = json.dumps(v)
    return text if len(text) <= n else text[: n - 3] + "..."


def load(path: str | Path = GOLDEN_PATH) -> dict:
    """A golden document from ``path``; ``ValueError`` naming the file if it is not one."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"no golden records at {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not a golden-records JSON file ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("records"), dict):
        raise ValueError(f"{path}: not a golden-records file of format {FORMAT}")
    return doc


def write(doc: dict, path: str | Path = GOLDEN_PATH) -> None:
    Path(path).write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
