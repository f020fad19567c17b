"""The runner: banks of starts, the grasp task, what flattening must do, and Ray executors.

The Ray test starts a real 2-node cluster on 127.0.0.1 (two ``ray start --block`` processes, one
CPU each) and stops both by their process ids; without the ``ray`` extra it is skipped.
"""

from __future__ import annotations

import dataclasses
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from envs import (
    BankMismatch,
    EpisodeConfig,
    GraspConfig,
    StartBank,
    build_bank,
    make_simulator,
    run_episodes,
)

# a small crumpled towel: its start is what a bank holds
CRUMPLED = EpisodeConfig(resolution=13, max_iterations=1)
SINGLE = EpisodeConfig(resolution=13, start="single_wrinkle", wrinkle=(0.3, 0.03, 0.08), max_iterations=2)


def _strip(records, drop=("wall_time_s",)):
    return [{k: v for k, v in r.items() if k not in drop} for r in records]


@pytest.fixture(scope="module")
def planner():
    from jaxcloth.policy import Planner

    return Planner()


SEEDS = [5, 6, 8]  # any seeds: the executors' records are compared with each other (two act here)


@pytest.fixture(scope="module")
def bank(tmp_path_factory):
    return build_bank(
        CRUMPLED, SEEDS[:2], tmp_path_factory.mktemp("bank"), batch=2, threads=2, progress=False
    )


@pytest.fixture(scope="module")
def local(planner):
    """The in-process records of SEEDS, starts simulated: the reference of the other executors."""
    return list(run_episodes(CRUMPLED, SEEDS, batch=2, threads=2, progress=False, planner=planner))


@pytest.mark.slow  # the bank fixture: ~50 s; make test-slow runs it
def test_a_bank_restores_bit_identical_states_and_gives_the_same_records(bank, local, planner, monkeypatch):
    import envs.tasks as tasks
    from envs.scene import build_scene
    from envs.starts import simulate_starts

    # the bank's states are those simulate_starts makes, to the bit, with their step counts
    sim = make_simulator(build_scene(CRUMPLED.scene_config()), 2, nthread=1)
    simulate_starts(CRUMPLED, sim, np.arange(2), SEEDS[:2])
    for w, seed in enumerate(SEEDS[:2]):
        state, steps = bank.start(seed)
        assert state.dtype == np.float64 and state.shape == (sim.state_size,)
        np.testing.assert_array_equal(state, sim.get_state([w])[0])
        assert steps == sim.steps[w] > 0
    # restored into a world it is that world's state again
    sim.reset()
    sim.set_state(np.stack([bank.start(SEEDS[1])[0]]), [1])
    np.testing.assert_array_equal(sim.get_state([1])[0], bank.start(SEEDS[1])[0])
    man = bank.manifest
    assert man["mujoco"] and man["state_size"] == sim.state_size and bank.seeds == SEEDS[:2]

    made = []
    real = tasks.simulate_starts
    monkeypatch.setattr(
        tasks, "simulate_starts", lambda c, s, slots, seeds: (made.extend(seeds), real(c, s, slots, seeds))
    )
    kw = dict(batch=2, threads=2, progress=False, planner=planner)
    banked = run_episodes(CRUMPLED, SEEDS, starts=bank.path, **kw)
    assert made == SEEDS[2:]  # only the seed the bank lacks was simulated
    assert [r["start_from"] for r in banked] == ["bank", "bank", "simulated"]
    drop = ("wall_time_s", "start_from")
    assert _strip(banked, drop) == _strip(local, drop)
    assert any(r["iterations"] >= 1 for r in local)  # the records compared hold actions, not only starts


def test_building_a_bank_resumes(bank, tmp_path, monkeypatch):
    import envs.starts as starts

    out = tmp_path / "bank"
    for p in bank.path.glob("shard-*"):
        (out / p.name).parent.mkdir(exist_ok=True)
        (out / p.name).write_bytes(p.read_bytes())
    made = []
    real = starts.simulate_starts
    monkeypatch.setattr(
        starts, "simulate_starts", lambda c, s, slots, seeds: (made.extend(seeds), real(c, s, slots, seeds))
    )
    more = build_bank(CRUMPLED, SEEDS, out, batch=2, threads=2, progress=False)
    assert made == SEEDS[2:] and more.seeds == SEEDS and len(more.manifests) == len(bank.manifests) + 1
    np.testing.assert_array_equal(more.start(SEEDS[0])[0], bank.start(SEEDS[0])[0])
    build_bank(CRUMPLED, SEEDS[1:], out, batch=2, threads=2, progress=False)
    assert made == SEEDS[2:]  # nothing left to make


def test_a_banks_physics_hash_ignores_where_the_cameras_are(monkeypatch):
    from types import SimpleNamespace

    from envs.config import EpisodeConfig
    from envs.starts import bank_manifest

    sim = SimpleNamespace(state_fields=[], state_sizes=[], state_size=0)
    real = EpisodeConfig.scene_config

    def with_cell(**change):
        def scene_config(self):
            sc = real(self)
            return dataclasses.replace(sc, cell=dataclasses.replace(sc.cell, **change))

        monkeypatch.setattr(EpisodeConfig, "scene_config", scene_config)
        return bank_manifest(CRUMPLED, sim)["scene_hash"]

    base = with_cell()
    assert with_cell(xtion_range=1.4, xtion_tilt=0.3, top_camera_height=1.2, stereo_head=(0, 0, 2)) == base
    assert with_cell(table_top=0.75) != base  # the table is physics


def test_a_mismatched_bank_is_refused_before_any_work(bank, tmp_path, capsys):
    from envs import open_bank

    for other, name in [
        (dataclasses.replace(CRUMPLED, resolution=11), "resolution"),
        (dataclasses.replace(CRUMPLED, table_contact="element"), "table_contact"),
        (dataclasses.replace(CRUMPLED, garment="shorts"), "garment"),
        (dataclasses.replace(CRUMPLED, start="flat"), "start"),
    ]:
        with pytest.raises(BankMismatch, match=name):
            open_bank(bank.path, other)
        with pytest.raises(BankMismatch, match=name):
            run_episodes(other, SEEDS[:1], starts=bank.path, progress=False, out_dir=tmp_path / "never")
        assert not (tmp_path / "never" / "episodes.jsonl").exists()
    # another MuJoCo: the manifest says which
    copy = tmp_path / "old"
    copy.mkdir()
    import json

    for p in bank.path.glob("shard-*"):
        data = p.read_bytes()
        if p.suffix == ".json":
            man = json.loads(data)
            man["mujoco"] = "2.3.7"
            data = json.dumps(man).encode()
        (copy / p.name).write_bytes(data)
    with pytest.raises(BankMismatch, match="(?i)mujoco.*2.3.7"):
        open_bank(StartBank(copy), CRUMPLED)
    with pytest.raises(FileNotFoundError, match="no bank of starts"):
        open_bank(tmp_path / "missing", CRUMPLED)
    # the CLI: exit 2 and one line
    from jaxcloth.cli import main

    args = [
        "flatten",
        "--episodes",
        "1",
        "--resolution",
        "13",
        "--starts",
        str(bank.path),
        "--out",
        str(tmp_path / "cli"),
    ]
    assert main(args + ["--garment", "shorts"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "garment" in err[0] and "shorts" in err[0], err


def _old_grasp_trials(cfg: GraspConfig, seeds, planner):
    """The grasp trial loop as experiments/grasp_success.py ran it before the runner: one batch of
    trials, every shot perceived, planned and executed together, then released and settled."""
    import jax

    from envs.actuation import execute
    from envs.initial_states import highly_wrinkled
    from envs.loop import setup
    from jaxcloth.geometry import perceive_batch
    from jaxcloth.policy import Schedule, plan_grasp

    world = setup(EpisodeConfig(garment=cfg.garment, resolution=cfg.resolution), len(seeds), 2)
    sim, sensor, params = world.sim, world.sensor, world.params
    n = len(seeds)
    ids = np.arange(n)
    highly_wrinkled(sim, seeds=list(seeds), ids=ids)
    shots, success = np.zeros(n, int), np.zeros(n, bool)
    tried, strategies = [[] for _ in ids], [[] for _ in ids]
    for attempt in range(cfg.shots):
        live = np.nonzero(~success & ~sim.failed[ids])[0]
        if not len(live):
            break
        frames = sensor.frames(sim, ids, keys=np.asarray(seeds), frame_index=attempt)
        feats = jax.tree.map(np.asarray, perceive_batch(frames, params))
        wp, grasp_at, planned = np.full((n, 2, 3, 3), np.nan), -np.ones((n, 2), int), np.zeros(n, bool)
        for i in live:
            g = plan_grasp(planner, jax.tree.map(lambda x, i=i: x[i], feats.grasp), attempt, exclude=tried[i])
            shots[i] += 1
            strategies[i].append(g.strategy)
            if g.ok:
                tried[i].append(g.candidate)
                at = g.poses[1, :3, 3]
                wp[i, g.arm] = [g.poses[0, :3, 3], at, at + np.array([0.0, 0.0, cfg.lift])]
                grasp_at[i, g.arm] = 1
                planned[i] = True
        rows = np.nonzero(planned)[0]
        if len(rows):
            sched = Schedule(wp[rows], np.array([0.0, 0.3, 0.6]), grasp_at[rows], -np.ones((len(rows), 2)))
            res = execute(sim, sched, ids[rows], grasp_radius=cfg.grip_radius)
            sim.step(cfg.hang_steps, ids[rows])
            v = sim.vertices(ids[rows])
            for r, i in enumerate(rows):
                arm = int(np.nonzero(grasp_at[i] >= 0)[0][0])
                held = res["grasped"][r, arm]
                lifted = held and v[r, res["grasp_vertex"][r, arm], 2] >= sim.scene.table_z + cfg.lift - 0.05
                if held and lifted and not sim.failed[i]:
                    success[i] = True
                else:
                    for a in range(2):
                        sim.release(a, [int(i)])
            back = rows[~success[rows]]
            if len(back):
                sim.settle(cfg.settle_steps, ids[back])
    world.close()
    return [
        {
            "seed": int(s),
            "success": bool(success[i]),
            "single_shot": bool(success[i] and shots[i] == 1),
            "shots": int(shots[i]),
            "strategies": strategies[i],
            "failed": bool(sim.failed[i]),
        }
        for i, s in enumerate(seeds)
    ]


@pytest.mark.slow  # 42 s; the default run keeps the flattening task's records checked
def test_the_grasp_task_gives_the_old_trial_loops_records(planner, tmp_path):
    cfg = GraspConfig(garment="towel", resolution=13, shots=2)
    seeds = [0, 1, 2]
    recs = run_episodes(cfg, seeds, batch=3, threads=2, progress=False, planner=planner, out_dir=tmp_path)
    old = _old_grasp_trials(cfg, seeds, planner)
    assert [{k: r[k] for k in old[0]} for r in recs] == old
    assert any(r["shots"] > 0 for r in old)
    # every field of the task's record is in both the JSON lines and the CSV
    import csv

    with (tmp_path / "grasping.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 and set(recs[0]) <= set(rows[0]) and {"success", "shots"} <= set(rows[0])
    assert all(row[k] == "" for row in rows for k in set(rows[0]) - set(recs[0]))  # fields a record may lack
    by_seed = {int(r["seed"]): (int(r["shots"]), r["success"]) for r in rows}  # CSV rows: as trials end
    assert by_seed == {r["seed"]: (r["shots"], str(r["success"])) for r in recs}


def test_flattening_removes_a_placed_wrinkle_in_one_action(planner):
    kw = dict(batch=4, threads=2, progress=False, planner=planner)
    # a single placed wrinkle (3 cm high, its placement jittered per seed): perception sees it,
    # pulls it out and halts, as in the paper's benchmark (RNI 1); over a set of placements
    one = run_episodes(dataclasses.replace(SINGLE, max_iterations=3), [3, 4, 5, 6], **kw)
    assert sorted(r["seed"] for r in one) == [3, 4, 5, 6]
    for r in one:
        assert r["halt_reason"] == "flat" and r["rni"] >= 1, r  # the wrinkle is seen, and removed
        assert r["max_wrinkle_height"][0] < 0.6 * SINGLE.wrinkle[1], r  # the first action lowers it
        assert r["final_max_wrinkle_height"] < 0.01, r
        _check_true_flatness(r)
    assert sum(r["rni"] == 1 for r in one) >= 3, [r["rni"] for r in one]


def _check_true_flatness(r):
    """A record's truth fields (envs.flatness) agree with its per-action measures."""
    from envs import shape_deficit, truly_flat
    from envs.flatness import DEFICITS, EFFECT_TOLERANCE, FLAT_FOLD_DEFICIT, MEASURES

    h, c = r["max_wrinkle_height"], r["coverage"]
    n = r["iterations"]
    assert len(h) == len(c) == len(r["action_effects"]) == n
    assert all(len(r[k]) == n for k in MEASURES)
    if n:
        assert h[-1] == pytest.approx(r["final_max_wrinkle_height"], abs=1e-5)
    # the deficits sum to 1 - coverage, at the start and after every action
    assert sum(r[f"initial_{k}"] for k in DEFICITS) == pytest.approx(1 - r["initial_coverage"], abs=5e-5)
    for i in range(n):
        assert sum(r[k][i] for k in DEFICITS) == pytest.approx(1 - c[i], abs=5e-5)
        assert r["wrinkle_deficit"][i] >= 0 and r["fold_deficit"][i] >= 0
    states = [{k: r[f"initial_{k}"] for k in MEASURES}] + [{k: r[k][i] for k in MEASURES} for i in range(n)]
    assert states[-1] == {k: r[f"final_{k}"] for k in MEASURES}
    flat_at = [i for i, d in enumerate(states) if truly_flat(d)]
    assert r["rni_true"] == (flat_at[0] if flat_at else None)
    assert r["final_truly_flat"] == bool(truly_flat(states[-1]))
    assert r["premature_halt"] == (r["halt_reason"] == "flat" and not r["final_truly_flat"])
    assert r["folded_start"] == (r["initial_fold_deficit"] > FLAT_FOLD_DEFICIT)
    for i, e in enumerate(r["action_effects"]):
        change = shape_deficit(states[i + 1]) - shape_deficit(states[i])
        assert r["deficit_change"][i] == pytest.approx(change, abs=2e-5)
        tol = EFFECT_TOLERANCE
        assert e == ("flatter" if change < -tol else "worse" if change > tol else "unchanged"), (i, change)


@pytest.fixture(scope="module")
def crumpled_set(planner):
    """One action on each of eight crumpled starts (seeds 0-7, whatever each start is)."""
    return list(run_episodes(CRUMPLED, range(8), batch=8, threads=2, progress=False, planner=planner))


def test_flattening_raises_the_coverage_of_crumpled_towels(crumpled_set):
    """Properties of any start: a well-formed record, and over the set, actions that flatten.
    Which seeds halt at once (a start perceived as flat) is the chaotic outcome the golden
    records pin; here only the set's behaviour is asserted."""
    assert sorted(r["seed"] for r in crumpled_set) == list(range(8))
    for r in crumpled_set:
        _check_true_flatness(r)
        assert r["halt_reason"] in ("flat", "cap"), r
        assert r["iterations"] == len(r["coverage"]) <= CRUMPLED.max_iterations
        if r["halt_reason"] == "cap":
            assert r["iterations"] == CRUMPLED.max_iterations
        assert 0.0 < r["initial_coverage"] <= 1.05 and 0.0 < r["final_coverage"] <= 1.05
        if r["iterations"]:
            assert r["final_coverage"] == r["coverage"][-1]
    acted = [r for r in crumpled_set if r["iterations"]]
    assert len(acted) >= 2, "perception halted at once on nearly every crumpled start"
    gains = np.array([r["final_coverage"] - r["initial_coverage"] for r in acted])
    assert gains.mean() > 0.02, gains
    assert (gains > 0).mean() >= 2 / 3, gains


# --------------------------------------------------------------------------------------------- Ray


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_cluster():
    """A real 2-node Ray cluster on this machine (1 CPU per node); yields its address."""
    ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'jaxcloth[ray]')")
    ray_bin = Path(sys.executable).with_name("ray")
    port = _free_port()
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # Ray's socket paths must stay short
    log = open(Path(temp) / "nodes.log", "w")
    common = ["--node-ip-address=127.0.0.1", "--num-cpus=1", "--block", "--disable-usage-stats"]
    # Ray >= 2.61 authenticates every cluster with a token: one for this cluster, given to both
    # nodes and to this process (the driver)
    token = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    saved = {k: os.environ.get(k) for k in token}
    os.environ.update(token)
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    head = subprocess.Popen(
        [
            str(ray_bin),
            "start",
            "--head",
            f"--port={port}",
            "--include-dashboard=false",
            f"--temp-dir={temp}",
            *common,
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    procs = [head]
    try:
        address = f"127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:  # the head listens before the second node may join
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() > deadline or head.poll() is not None:
                    raise RuntimeError(  # noqa: B904 - the log says why
                        f"the Ray head did not start: {(Path(temp) / 'nodes.log').read_text()[-2000:]}"
                    )
                time.sleep(0.5)
        procs.append(
            subprocess.Popen(
                [str(ray_bin), "start", f"--address={address}", *common],
                stdout=log,
                stderr=subprocess.STDOUT,
                env=env,
            )
        )
        import logging

        ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
        while ray.cluster_resources().get("CPU", 0) < 2 or len([n for n in ray.nodes() if n["Alive"]]) < 2:
            if time.monotonic() > deadline:
                raise RuntimeError("the second Ray node did not join")
            time.sleep(0.5)
        yield address
    finally:
        if ray.is_initialized():
            ray.shutdown()
        for p in reversed(procs):  # each --block process takes its node's children down
            p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        log.close()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.mark.slow  # 113 s (a real two-node cluster); make test-slow runs it
def test_a_two_node_ray_cluster_gives_the_in_process_records_even_when_an_actor_dies(
    ray_cluster, bank, local, tmp_path
):
    import ray

    from envs.ray_executor import RayExecutor

    seeds = SEEDS
    kw = dict(batch=2, progress=False)
    # no replacement actor: the survivor, on the other node, takes the dead one's episodes
    with RayExecutor(ray_cluster, replacements=0) as ex:
        assert ex.n_actors == 2
        nodes = {ray.get(a.node.remote()) for a in ex.actors.values()}
        assert len(nodes) == 2  # one actor on each node
        # from the bank (its starts travel through the object store), into a results folder
        out = tmp_path / "ray"
        on_ray = run_episodes(CRUMPLED, seeds, executor=ex, starts=bank.path, out_dir=out, **kw)
        drop = ("wall_time_s", "start_from")
        assert _strip(on_ray, drop) == _strip(local, drop)
        assert [r["start_from"] for r in on_ray] == ["bank", "bank", "simulated"]
        # a rerun resumes: nothing to do
        assert run_episodes(CRUMPLED, seeds, executor=ex, out_dir=out, **kw).ran == 0

        # kill an actor as soon as it holds episodes (they take seconds: none is finished): its
        # episodes are run again elsewhere; every seed is recorded once, and the records are the same
        import threading

        killed = []

        def kill_one():
            deadline = time.monotonic() + 120
            while not killed and time.monotonic() < deadline:
                held = {r: n for r, n in ex.held().items() if n}
                if held:
                    rank = min(held)
                    os.kill(ex.pids()[rank], signal.SIGKILL)
                    killed.append(rank)
                time.sleep(0.05)

        out2 = tmp_path / "killed"
        from envs import ResultStore, task_for
        from jaxcloth.policy import PlannerParams

        task = task_for(CRUMPLED)
        jobs = [(i, s, None) for i, s in enumerate(seeds)]
        seen = []
        killer = threading.Thread(target=kill_one, daemon=True)
        with ResultStore(out2) as store:

            def emit(index, rec):
                seen.append(index)
                store.write(rec, task.schema, task.csv_name)

            killer.start()
            ex.run(task, jobs, batch=2, planner_params=PlannerParams(), emit=emit)
        killer.join()
        assert killed and ex.requeued >= 1 and len(ex.actors) == 1
        assert sorted(seen) == [0, 1, 2]  # each once
        again = run_episodes(CRUMPLED, seeds, executor=ex, out_dir=out2, **kw)
        assert again.ran == 0 and _strip(again) == _strip(local)
    assert math.isfinite(local[0]["final_coverage"])


def test_records_are_read_in_job_order_first_record_per_job_and_torn_lines_skipped(tmp_path):
    from envs import Records, ResultStore

    schema = ("task", "seed", "sweep_value", "x")
    with ResultStore(tmp_path) as store:
        for seed, value, x in [(3, None, 30), (1, None, 10), (2, 0.5, 20), (1, None, 11), (2, None, 21)]:
            store.write({"task": "t", "seed": seed, "sweep_value": value, "x": x}, schema)
        store.write({"task": "other", "seed": 4, "sweep_value": None, "x": 40}, schema)
    with (tmp_path / "episodes.jsonl").open("a") as f:
        f.write('{"task": "t", "seed": 4, "x"')  # torn by a kill
    jobs = [(1, None), (2, None), (3, None), (4, None), (2, 0.5)]
    recs = Records(jobs, key={"task": "t"}, path=tmp_path, ran=2)
    assert [r["x"] for r in recs] == [10, 21, 30, 20] and len(recs) == 4 and recs.ran == 2
    assert recs[1]["x"] == 21 and [r["x"] for r in recs[2:]] == [30, 20] and recs[-1]["x"] == 20
    made = Records(jobs[:2], made={(2, None): {"x": 2}})
    assert list(made) == [{"x": 2}] and len(made) == 1


@pytest.mark.slow  # a real two-node cluster (the fixture above)
def test_a_ray_run_on_mixed_fingerprints_is_refused_naming_the_node(ray_cluster, monkeypatch, tmp_path):
    import envs.ray_executor as ray_executor
    from jaxcloth.reproducibility import FingerprintMismatch, continuation

    # the driver pretends to another NumPy: every actor's own fingerprint then differs from it
    other = continuation()
    other["packages"] = dict(other["packages"], numpy="0.0.0")
    monkeypatch.setattr(ray_executor, "continuation", lambda: other)
    with ray_executor.RayExecutor(ray_cluster, replacements=0) as ex:
        with pytest.raises(FingerprintMismatch, match=r"Ray node \S+ \(\w+\), actor \d.*numpy 0\.0\.0 -> "):
            run_episodes(CRUMPLED, SEEDS[:1], executor=ex, out_dir=tmp_path / "mixed", batch=1,
                         progress=False)  # fmt: skip
    jsonl = tmp_path / "mixed" / "episodes.jsonl"
    assert not jsonl.exists() or not jsonl.read_text()  # no episode ran
