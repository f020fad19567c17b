"""Closed-loop flattening episodes: determinism across thread counts, resume, failed worlds."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from envs import EpisodeConfig, LocalPool, StartCache, TornRecords, read_records, run_episodes, summarize
from envs.initial_states import flat, single_wrinkle

# a small towel and a short cap keep these fast; the loop is the same as the full-size one
CFG = EpisodeConfig(resolution=13, start="single_wrinkle", wrinkle=(0.3, 0.03, 0.08), max_iterations=2)


def _strip(records):
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in records]


@pytest.fixture(scope="module")
def planner():
    from jaxcloth.policy import Planner

    return Planner()


def test_same_seed_same_records_with_1_and_2_threads(planner):
    a = run_episodes(CFG, [3, 4], batch=2, threads=1, progress=False, planner=planner)
    b = run_episodes(CFG, [3, 4], batch=2, threads=2, progress=False, planner=planner)
    assert _strip(a) == _strip(b)
    assert [r["seed"] for r in a] == [3, 4]
    for r in a:
        assert r["halt_reason"] in ("flat", "cap")
        assert r["iterations"] == len(r["coverage"]) == len(r["normalized_improvement"])
        assert 0.5 < r["final_coverage"] <= 1.05


def failing_start(sim, seeds, ids):
    raise ValueError("this start fails on purpose")


# ~3 min on 2 cores (two worker processes start and compile); in-process resume stays in the default run
@pytest.mark.slow
def test_worker_processes_give_the_same_records_and_resume(tmp_path, planner):
    out = tmp_path / "run"
    halt = dataclasses.replace(CFG, sweep="halt_distance")
    ridge = dataclasses.replace(CFG, sweep="min_k_max")

    def local(cfg, values):
        return run_episodes(cfg, [4, 3], values=values, batch=2, threads=2, progress=False, planner=planner)

    vals = [0.005, 0.02]
    with LocalPool(2, threads=2, keep_starts=True) as pool:
        two = run_episodes(halt, [4, 3], values=vals, batch=2, out_dir=out, executor=pool, progress=False)
        assert _strip(two) == _strip(local(halt, vals))  # in job order, from either worker
        assert sorted(r["seed"] for r in read_records(out / "episodes.jsonl")) == [3, 3, 4, 4]
        redo = run_episodes(halt, [3, 4], values=[0.02, 0.005], out_dir=out, progress=False, executor=pool)
        assert redo.ran == 0 and _strip(redo) == _strip(local(halt, [0.02, 0.005]))
        # the same workers again (compiled), with the starts they kept from the first call
        again = run_episodes(ridge, [4, 3], values=[2.0], batch=2, progress=False, executor=pool)
        assert _strip(again) == _strip(local(ridge, [2.0]))
        # Every seed's start is kept by the worker that ran it. Jobs go to whichever worker asks
        # first, so one worker may have run both seeds in the first call, and the other may then
        # take one of them in the second and simulate its start again: 2 to 4 kept in all.
        kept = pool.starts_kept
        assert len(kept) == 2 and 2 <= sum(kept) <= 4 and max(kept) <= 2, kept
        with pytest.raises(ValueError, match="give executor alone"):
            run_episodes(CFG, [5], threads=2, executor=pool, progress=False)
    with pytest.raises(RuntimeError, match="LocalPool is closed"):
        run_episodes(CFG, [5], executor=pool, progress=False)
    # workers=N (a pool for the call): a worker's error stops the run with the worker's traceback
    bad = dataclasses.replace(CFG, start=failing_start)
    with pytest.raises(RuntimeError, match="(?s)worker process failed.*fails on purpose"):
        run_episodes(bad, [0, 1], batch=1, threads=2, workers=2, progress=False)
    with pytest.raises(ValueError, match="workers must be a positive int"):
        run_episodes(CFG, [0], workers=0, progress=False)
    with pytest.raises(ValueError, match="workers must be a positive int"):
        LocalPool(0)
    with pytest.raises(ValueError, match="StartCache lives in one process"):
        run_episodes(CFG, [0], workers=2, cache=StartCache(), progress=False)


def test_jobs_are_handed_out_as_whole_seeds_own_seeds_first_at_most_an_even_share():
    from envs.local_executors import hand_out

    def groups(seeds, values=1):  # as run_episodes orders them: values × seeds
        out = {}
        for i, (v, s) in enumerate((v, s) for v in range(values) for s in seeds):
            out.setdefault(s, []).append((i, (s, v)))
        return out

    home: dict = {}
    g = groups([5, 6, 7, 8], values=2)  # 8 jobs, 2 per seed
    a = hand_out(g, home, 0, 8, 2)  # an even share: 4 of the 8
    assert sorted({job[0] for _, job in a}) == [5, 6] and len(a) == 4
    b = hand_out(g, home, 1, 1, 2)  # one free slot, but a seed is never split
    assert [job[0] for _, job in b] == [7, 7]
    assert [job[0] for _, job in hand_out(g, home, 1, 5, 2)] == [8, 8]
    assert hand_out(g, home, 0, 3, 2) == [] and not g  # none left
    assert home == {5: 0, 6: 0, 7: 1, 8: 1}
    # the next call: each worker first gets the seeds it ran, then new ones, then the others'
    g = groups([5, 6, 7, 8, 9])
    assert [job[0] for _, job in hand_out(g, home, 1, 2, 2)] == [7, 8]
    assert [job[0] for _, job in hand_out(g, home, 1, 1, 2)] == [9]
    assert [job[0] for _, job in hand_out(g, home, 1, 1, 2)] == [5]  # taken from worker 0
    assert home[5] == 1 and list(g) == [6]


def wrinkle_odd_seeds(sim, seeds, ids):
    """Flat towels for even seeds, a wrinkle for odd ones (its size and so its pull distance
    differ with the seed): episodes of different lengths and pulls of different durations."""
    flat(sim, ids)
    seeds = np.asarray(seeds)
    odd = seeds % 2 == 1
    if odd.any():
        size = 1.0 + 0.25 * (seeds[odd] % 4 == 1)  # seeds 1, 5, 9, ...: a larger wrinkle
        single_wrinkle(sim, 0.3, 0.024 * size, 0.064 * size, ids=np.asarray(ids)[odd])


@pytest.mark.slow  # ~2 min; the 1- vs 2-thread identity stays in the default run
def test_records_do_not_depend_on_batch_size_order_or_slot(planner):
    # with 2 slots for 3 episodes the third runs in whichever slot frees first; with 3, the two
    # wrinkles (of different sizes) are pulled together, and at 0.1 m/s their pulls take
    # different times (3-4 cm: above the 0.1 s minimum)
    cfg = dataclasses.replace(CFG, start=wrinkle_odd_seeds, max_iterations=3, pull_speed=0.1)

    def run(seeds, batch, threads):
        recs = run_episodes(cfg, seeds, batch=batch, threads=threads, progress=False, planner=planner)
        return {r["seed"]: r for r in _strip(recs)}

    a = run([3, 4, 5], 2, 2)
    b = run([5, 4, 3], 2, 2)
    c = run([3, 4, 5], 3, 1)
    alone = run([3], 1, 1)
    assert sorted(a) == [3, 4, 5]
    assert a == b == c
    assert alone[3] == a[3]
    assert a[4]["rni"] < min(a[3]["rni"], a[5]["rni"])  # the flat towel's slot is refilled first


def test_an_interrupted_run_resumes_without_loss_or_duplicates(tmp_path, planner):
    out = tmp_path / "run"
    first = run_episodes(CFG, [0], batch=2, threads=2, out_dir=out, progress=False, planner=planner)
    assert len(first) == 1
    with (out / "episodes.jsonl").open("a") as f:
        f.write('{"seed": 1, "garment": "tow')  # a write torn by a kill
    with pytest.warns(TornRecords, match="line 2"):
        second = run_episodes(CFG, [0, 1], batch=2, threads=2, out_dir=out, progress=False, planner=planner)
    assert (out / "episodes.jsonl.torn").read_text() == '{"seed": 1, "garment": "tow\n'  # kept aside
    assert second.ran == 1  # seed 0 was finished, seed 1 is run again
    assert [r["seed"] for r in second] == [0, 1] and _strip(second[:1]) == _strip(first)
    recs = read_records(out / "episodes.jsonl")
    assert sorted(r["seed"] for r in recs) == [0, 1]
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert all(json.loads(line) for line in lines)  # no torn line left behind
    assert len((out / "episodes.csv").read_text().splitlines()) == 1 + 2
    # the same seeds again: nothing to do
    third = run_episodes(CFG, [0, 1], out_dir=out, progress=False, planner=planner)
    assert third.ran == 0 and list(third) == list(second)
    # another table contact is another physics: its run does not take these records as its own
    other = dataclasses.replace(CFG, table_contact="element")
    again = run_episodes(other, [0], batch=2, threads=2, out_dir=out, progress=False, planner=planner)
    assert [r["table_contact"] for r in again] == ["element"]
    assert {r["table_contact"] for r in second} == {"vertex"}
    # the resumed record equals a fresh run of that seed
    fresh = run_episodes(CFG, [1], batch=2, threads=2, progress=False, planner=planner)
    assert _strip(fresh) == _strip([r for r in recs if r["seed"] == 1])


def blow_up_seed_1(sim, seeds, ids):
    single_wrinkle(sim, 0.3, 0.03, 0.08, ids=ids)
    q = sim.qvel.copy()
    for i, s in zip(ids, seeds):
        if s == 1:
            q[i, sim.scene.vertex_dof[:, 2]] = 200.0
    sim.qvel[:] = q
    sim.step(5, ids)  # it goes unstable while settling, before the first action


def test_an_unstable_world_is_recorded_failed_and_the_others_finish(planner):
    cfg = EpisodeConfig(resolution=13, start=blow_up_seed_1, max_iterations=2)
    recs = run_episodes(cfg, [0, 1], batch=2, threads=2, progress=False, planner=planner)
    by_seed = {r["seed"]: r for r in recs}
    assert by_seed[1]["halt_reason"] == "failed" and by_seed[1]["fail_reason"]
    assert by_seed[0]["halt_reason"] in ("flat", "cap")
    assert by_seed[0]["start"] == "blow_up_seed_1"
    s = summarize(recs)
    assert s["failed"] == 1 and s["episodes"] == 2


def test_bad_configs_are_refused_before_any_work():
    with pytest.raises(ValueError, match="sensor"):
        EpisodeConfig(sensor="lidar")
    with pytest.raises(ValueError, match="garment"):
        EpisodeConfig(garment="scarf")
    with pytest.raises(ValueError, match="arms"):
        EpisodeConfig(arms="three")
    with pytest.raises(ValueError, match="max_iterations"):
        EpisodeConfig(max_iterations=0)
    with pytest.raises(ValueError, match="table_contact"):
        EpisodeConfig(table_contact="mesh")


def test_cli_refuses_bad_episode_arguments_with_exit_2(tmp_path, capsys):
    from jaxcloth.cli import main

    assert main(["flatten", "--garment", "scarf", "--out", str(tmp_path)]) == 2
    assert main(["sweep", "--param", "max_wrinkles", "--values", "1,2", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "unknown garment" in err[0] and "cannot sweep" in err[1]


def test_sweep_values_and_table():
    from envs.sweep import parse_values, sweep_table

    assert parse_values("0.9,1.1, 1.3") == [0.9, 1.1, 1.3]
    assert parse_values("1:2:3") == [1.0, 1.5, 2.0]
    recs = [
        {
            "sweep_param": "coeff_spring",
            "sweep_value": v,
            "rni": rni,
            "final_coverage": c,
            "halt_reason": "flat",
            "final_truly_flat": c > 0.905,
            "final_max_excess_length": 0.1 - c / 10,
        }
        for v, rni, c in [
            (1.0, 3, 0.90),
            (1.0, 5, 0.92),
            (1.5, 2, 0.91),
            (1.5, 2, 0.91),
            (2.0, 9, 0.80),
            (2.0, 7, 0.8),
        ]
    ]
    t = sweep_table(recs, "coeff_spring")
    assert [r["value"] for r in t["rows"]] == [1.0, 1.5, 2.0]
    assert t["rows"][0]["rni_mean"] == 4.0 and t["rows"][0]["final_coverage"] == pytest.approx(0.91)
    assert [r["final_truly_flat"] for r in t["rows"]] == [0.5, 1.0, 0.0]
    assert t["rows"][0]["final_max_excess_length"] == pytest.approx(0.1 - 0.091)
    # 1.0 and 1.5 tie on coverage within a standard error; 1.5 needs fewer iterations
    assert t["best"] == 1.5


def test_a_second_writer_on_the_same_folder_is_refused(tmp_path):
    from envs import FolderBusy, ResultStore

    first = ResultStore(tmp_path)
    with pytest.raises(FolderBusy, match="another run"):
        ResultStore(tmp_path)
    with pytest.raises(FolderBusy, match="another run"):  # and so is a run into it
        run_episodes(CFG, [0], out_dir=tmp_path, progress=False)
    first.close()
    ResultStore(tmp_path).close()  # free again


# ~1 min; resume and thread identity stay in the default run
@pytest.mark.slow
def test_a_sweep_restores_each_seeds_start_exactly(planner, monkeypatch):
    # every seed runs once per value; its crumpled start is made once and restored for the
    # other values: the records must equal runs that make every start afresh
    import envs.tasks as tasks

    cfg = EpisodeConfig(resolution=13, max_iterations=2, sweep="coeff_spring")
    values = [1.1, 2.2]
    started = []
    make = tasks.simulate_starts
    monkeypatch.setattr(
        tasks,
        "simulate_starts",
        lambda c, sim, slots, seeds: (started.extend(seeds), make(c, sim, slots, seeds)),
    )
    swept = run_episodes(cfg, [5, 6], values=values, batch=2, threads=2, progress=False, planner=planner)
    assert sorted(started) == [5, 6]  # the second value's starts were restored
    alone = [
        r
        for v in values
        for r in run_episodes(cfg, [5, 6], values=[v], batch=2, threads=2, progress=False, planner=planner)
    ]
    key = lambda r: (r["sweep_value"], r["seed"])  # noqa: E731
    assert _strip(sorted(swept, key=key)) == _strip(sorted(alone, key=key))
    assert len(swept) == 4 and all(r["steps"] > 0 for r in swept)


# ~2 min; the bank tests of test_runner.py keep starts shared across runs checked by default
@pytest.mark.slow
def test_a_shared_start_cache_carries_starts_across_parameters(planner, monkeypatch):
    # a sweep of several parameters passes one StartCache: the second parameter's episodes
    # restore the first's starts, and their records equal runs that make every start afresh
    import envs.tasks as tasks

    started = []
    make = tasks.simulate_starts
    monkeypatch.setattr(
        tasks,
        "simulate_starts",
        lambda c, sim, slots, seeds: (started.extend(seeds), make(c, sim, slots, seeds)),
    )
    cache = StartCache()
    first = EpisodeConfig(resolution=13, max_iterations=1, sweep="coeff_spring")
    second = EpisodeConfig(resolution=13, max_iterations=1, sweep="halt_distance")
    kw = dict(batch=2, threads=2, progress=False, planner=planner)
    run_episodes(first, [5, 6], values=[2.2], cache=cache, **kw)
    assert sorted(started) == [5, 6] and len(cache) == 2
    cached = run_episodes(second, [5, 6], values=[0.005], cache=cache, **kw)
    assert sorted(started) == [5, 6]  # nothing simulated again
    fresh = run_episodes(second, [5, 6], values=[0.005], **kw)
    assert sorted(started) == [5, 5, 6, 6]
    key = lambda r: r["seed"]  # noqa: E731
    assert _strip(sorted(cached, key=key)) == _strip(sorted(fresh, key=key))
    # another start is another key: a flat start of the same seeds is simulated
    flat_start = EpisodeConfig(resolution=13, max_iterations=1, start="flat", sweep="halt_distance")
    run_episodes(flat_start, [5], values=[0.005], cache=cache, **kw)  # (a sweep: the same compile)
    assert started[-1:] == [5] and len(cache) == 3
