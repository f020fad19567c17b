"""The tuner (envs.halving, envs.tune): successive halving on a known optimum, --set, and resume
after a kill."""

from __future__ import annotations

import json

import numpy as np
import pytest

from envs.halving import draw_candidates, halving_plan, propose, successive_halving


def synthetic(optimum, noise_seed=0, bad_above=None):
    """An objective with a known optimum: RNI = 4 + 20 |x − optimum|² + a per-seed term shared by
    every candidate (a hard or an easy start: the paired differences remove it); coverage falls
    by 0.02 above ``bad_above`` in the first parameter."""
    calls = []

    def evaluate(values, seeds):
        calls.append((list(values), list(seeds)))
        out = []
        for v in values:
            x = np.asarray(v, float)
            per_seed = np.array([np.random.default_rng([noise_seed, s]).normal(0, 3) for s in seeds])
            rni = 4 + 20 * np.sum((x - optimum) ** 2) + per_seed
            cov = np.full(len(seeds), 0.99 - (0.02 if bad_above is not None and x[0] > bad_above else 0.0))
            out.append({"rni": rni, "final_coverage": cov})
        return out

    return evaluate, calls


def test_halving_spends_the_budget_and_finds_a_known_optimum():
    evaluate, calls = synthetic(np.array([2.5, 0.01]))
    res = successive_halving(
        evaluate, ["coeff_spring", "halt_distance"], [(0.9, 4.0), (0.003, 0.015)], 200,
        baseline=[1.1, 0.005], candidates=16, eta=2, seed=3, proposals=False,
    )  # fmt: skip
    assert res["episodes"] <= 200 and res["episodes"] >= 190
    assert res["episodes"] == sum(len(v) * len(s) for v, s in calls)
    # the rounds halve the candidates, and every round's seeds are new
    assert [len(r["candidates"]) for r in res["rounds"]] == [16, 8, 4, 2, 1]
    seeds = [s for r in res["rounds"] for s in r["seeds"]]
    assert len(seeds) == len(set(seeds))
    # the best of the 16 drawn points: the one nearest the optimum (the paired noise cancels)
    pts = draw_candidates([(0.9, 4.0), (0.003, 0.015)], 16, 3)
    nearest = pts[np.argmin(((pts - [2.5, 0.01]) ** 2).sum(1))]
    best = res["best"]["values"]
    np.testing.assert_allclose([best["coeff_spring"], best["halt_distance"]], nearest)
    assert res["best"]["paired_difference"] < 0
    lo, hi = res["best"]["paired_difference_ci95"]
    assert lo <= res["best"]["paired_difference"] <= hi < 0


def test_the_response_surface_finds_the_minimiser_between_draws_and_at_the_edge():
    rng = np.random.default_rng(0)
    u = rng.uniform(0, 1, (12, 2))
    bowl = 3 + 2 * (u[:, 0] - 0.3) ** 2 + 5 * (u[:, 1] - 0.8) ** 2  # separable: recovered exactly
    np.testing.assert_allclose(propose(u, bowl, np.ones(12)), [0.3, 0.8], atol=1e-9)
    falling = 4 - 2 * u[:, 0] + 0.5 * u[:, 1]  # a trend: the better end of each coordinate
    np.testing.assert_allclose(propose(u[:4], falling[:4], np.ones(4)), [1.0, 0.0])  # linear fit
    np.testing.assert_allclose(propose(u, falling, np.ones(12)), [1.0, 0.0], atol=1e-9)
    cap = 3 - (u[:, 0] - 0.4) ** 2 + (u[:, 1] - 0.5) ** 2  # curves down in x: the better end
    np.testing.assert_allclose(propose(u, cap, np.ones(12)), [1.0, 0.5], atol=1e-9)
    assert propose(u[:3], bowl[:3], np.ones(3)) is None  # too few points for a 2-d surface


def test_proposals_reach_an_optimum_at_the_boxs_edge_that_the_draw_misses():
    # RNI falls all the way to the range's top (the grid benchmark's shape), with per-episode noise
    # that the pairing does not remove: the drawn points stop short of the edge
    def evaluate(values, seeds):
        out = []
        for v in values:
            x = float(v[0])
            shared = np.array([np.random.default_rng([7, s]).normal(0, 3) for s in seeds])
            own = np.array([np.random.default_rng([7, s, round(1e6 * x)]).normal(0, 1) for s in seeds])
            out.append(
                {"rni": 9.5 - 1.4 * (x - 0.9) + shared + own, "final_coverage": np.full(len(seeds), 0.99)}
            )
        return out

    drawn = draw_candidates([(0.9, 4.0)], 8, 0).max()
    assert drawn < 3.9
    plain = successive_halving(evaluate, ["c"], [(0.9, 4.0)], 192, baseline=[1.1], candidates=8, seed=0,
                               proposals=False)  # fmt: skip
    res = successive_halving(evaluate, ["c"], [(0.9, 4.0)], 192, baseline=[1.1], candidates=8, seed=0,
                             proposals=True)  # fmt: skip
    assert plain["best"]["values"]["c"] <= drawn
    assert res["best"]["values"]["c"] == pytest.approx(4.0) and res["best"]["proposed"]
    assert 185 <= res["episodes"] <= 192
    # one proposal per round from the second, marked in the record
    assert [sum(c["proposed"] for c in r["candidates"]) for r in res["rounds"]][0] == 0
    assert all(any(c["proposed"] for c in r["candidates"]) for r in res["rounds"][1:2])
    # each round's record keeps its own survivors (a later proposal is not added to them)
    plan = halving_plan(8, 2, 192, proposals=True)[0]
    assert [len(r["survivors"]) for r in res["rounds"]] == plan[1:] + [1]


def test_a_proposal_on_a_dropped_candidate_revives_it(monkeypatch):
    import envs.halving as tune

    def evaluate(values, seeds):  # the lowest value is best, the highest worst
        return [
            {"rni": np.full(len(seeds), 5.0 + float(v[0])), "final_coverage": np.full(len(seeds), 0.99)}
            for v in values
        ]

    drawn = draw_candidates([(0.0, 1.0)], 4, 0)[:, 0]
    worst = int(np.argmax(drawn))
    # the surface points at the worst drawn candidate, which round 0 drops
    monkeypatch.setattr(tune, "propose", lambda units, scores, weights: np.array([drawn[worst]]))
    res = tune.successive_halving(evaluate, ["a"], [(0.0, 1.0)], 60, baseline=[0.5], candidates=4, seed=0)
    r0, r1 = res["rounds"][:2]
    assert worst not in r0["survivors"]
    back = [c for c in r1["candidates"] if c["index"] == worst]
    assert len(back) == 1 and back[0]["revived"] and not back[0]["proposed"]
    assert back[0]["seeds"] == len(r0["seeds"]) + len(r1["seeds"])  # its earlier seeds count
    assert len(res["rounds"][1]["candidates"]) == 3  # two survivors and the revived one
    assert res["best"]["values"]["a"] == pytest.approx(drawn.min())


def test_a_late_entrant_is_ranked_on_the_seeds_it_shares(monkeypatch):
    import envs.halving as tune

    # every setting's true RNI is 5 + a, and the proposal (a = 0) is the best; the drawn
    # candidates got lucky on round 0's seeds (2 actions fewer there), so on all their seeds
    # the best drawn one (a = 0.05) looks better than the proposal; on the seeds both ran it is not
    drawn = draw_candidates([(0.0, 1.0)], 4, 0)[:, 0]
    first: set = set()

    def evaluate(values, seeds):
        first.update(seeds if not first else ())
        luck = np.array([-2.0 if s in first else 0.0 for s in seeds])
        return [
            {
                "rni": 5.0 + float(v[0]) + (luck if np.isin(v[0], drawn) else np.zeros(len(seeds))),
                "final_coverage": np.full(len(seeds), 0.99),
            }
            for v in values
        ]

    monkeypatch.setattr(tune, "propose", lambda units, scores, weights: np.array([0.0]))
    res = tune.successive_halving(evaluate, ["a"], [(0.0, 1.0)], 60, baseline=[0.5], candidates=4, seed=0)
    r1 = res["rounds"][1]
    entrant = next(c for c in r1["candidates"] if c["proposed"])
    lucky = next(c for c in r1["candidates"] if c["values"][0] == pytest.approx(drawn.min()))
    assert entrant["values"][0] == 0.0 and entrant["shared_seeds"] == len(r1["seeds"])
    assert lucky["seeds"] == len(res["rounds"][0]["seeds"]) + len(r1["seeds"])
    assert lucky["paired_difference"] < entrant["paired_difference"]  # all seeds: the luck counts
    assert lucky["shared_difference"] > entrant["shared_difference"]  # the same seeds: it does not
    assert r1["survivors"] == [entrant["index"]]
    assert res["best"]["values"]["a"] == 0.0


def test_a_candidate_below_the_baselines_coverage_does_not_win():
    # the optimum lies where coverage falls: the default objective keeps to the baseline's coverage
    evaluate, _ = synthetic(np.array([3.5]), bad_above=3.0)
    res = successive_halving(
        evaluate, ["coeff_spring"], [(0.9, 4.0)], 120, baseline=[1.1], candidates=8, seed=1
    )
    assert res["best"]["values"]["coeff_spring"] <= 3.0
    free = successive_halving(
        evaluate,
        ["coeff_spring"],
        [(0.9, 4.0)],
        120,
        baseline=[1.1],
        candidates=8,
        seed=1,
        objective="rni_any",
    )
    assert free["best"]["values"]["coeff_spring"] > 3.0


def test_bad_tuner_arguments_are_refused():
    with pytest.raises(ValueError, match="too small"):
        halving_plan(16, 2, 50)
    with pytest.raises(ValueError, match="low < high"):
        draw_candidates([(1.0, 1.0)], 4, 0)
    evaluate, _ = synthetic(np.array([1.0]))
    with pytest.raises(ValueError, match="objective"):
        successive_halving(evaluate, ["a"], [(0, 1)], 100, baseline=[0.5], objective="speed")


def test_set_overrides_a_perception_leaf_and_refuses_unknown_names_and_values(capsys):
    from envs.commands.episode_options import parse_settings
    from jaxcloth.cli import main

    assert parse_settings(["coeff_spring=2.5", "halt_distance=0.004"]) == (
        ("coeff_spring", 2.5),
        ("halt_distance", 0.004),
    )
    for bad, why in [
        ("coeff_sprung=2", "unknown perception parameter 'coeff_sprung'"),
        ("coeff_spring=-1", "out of range"),
        ("halt_distance=2", "out of range"),
        ("coeff_spring", "NAME=VALUE"),
        ("max_wrinkles=8", "unknown perception parameter 'max_wrinkles'"),  # static: not an array leaf
        ("coeff_spring=abc", "not a number"),
    ]:
        assert main(["flatten", "--episodes", "1", "--set", bad, "--out", "/nonexistent/never"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and why in err[0], (bad, err)
    assert (
        main(["tune", "--params", "coeff_spring", "--ranges", "0.5:20", "--budget", "10", "--out", "/x"]) == 2
    )
    assert "must have low < high inside" in capsys.readouterr().err


@pytest.mark.slow  # ~85 s (two compiles of the perception); the tuner's logic stays in the default run
def test_a_killed_tune_resumes_without_rerunning_episodes(tmp_path, monkeypatch):
    import envs.episode as episode
    from envs import EpisodeConfig
    from envs.tune import tune_episodes

    cfg = EpisodeConfig(resolution=13, max_iterations=1)
    kw = dict(names=["coeff_spring", "halt_distance"], ranges=[(0.9, 4.0), (0.003, 0.015)], budget=7,
              candidates=2, eta=2, seed=0, first_seed=20, batch=3, threads=2, progress=False,
              proposals=False)  # fmt: skip
    ran = []
    real = episode.run_episodes

    def counted(*a, **k):
        recs = real(*a, **k)
        ran.append(recs.ran)
        return recs

    def killed_after_one(*a, **k):
        if ran:
            raise KeyboardInterrupt  # the kill, between two rounds
        return counted(*a, **k)

    out = tmp_path / "tune"
    monkeypatch.setattr(episode, "run_episodes", killed_after_one)
    with pytest.raises(KeyboardInterrupt):
        tune_episodes(cfg, out_dir=out, **kw)
    first = json.loads((out / "tune.json").read_text())
    assert len(first["rounds"]) == 1 and not first["done"] and ran == [3]
    monkeypatch.setattr(episode, "run_episodes", counted)
    res = tune_episodes(cfg, out_dir=out, **kw)
    assert ran == [3, 0, 4]  # the first round's 3 episodes were not run again
    assert res["done"] and res["episodes"] == 7 and (out / "tune.png").exists()
    lines = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(lines) == 7 and all(
        isinstance(r["sweep_value"], list) and len(r["sweep_value"]) == 2 for r in lines
    )
    assert len({(r["seed"], tuple(r["sweep_value"])) for r in lines}) == 7  # each once
    # a swept setting gives the records of a run with that setting fixed (--set)
    r0 = lines[0]
    fixed = dict(zip(["coeff_spring", "halt_distance"], r0["sweep_value"]))
    import dataclasses

    again = real(
        dataclasses.replace(cfg, perception=tuple(fixed.items())), [r0["seed"]], threads=2, progress=False
    )
    keys = ("rni", "halt_reason", "final_coverage", "coverage", "steps")
    assert {k: again[0][k] for k in keys} == {k: r0[k] for k in keys}


def _record(rni, rni_true, deficits, cap=10):
    """A flattening record's truth fields: ``deficits`` the wrinkle + fold deficit at the start
    and after each action (split 3:1 between the two)."""
    return {"rni": rni, "final_coverage": 1 - deficits[-1], "max_iterations": cap, "rni_true": rni_true,
            "initial_wrinkle_deficit": 0.75 * deficits[0], "initial_fold_deficit": 0.25 * deficits[0],
            "wrinkle_deficit": [0.75 * d for d in deficits[1:]],
            "fold_deficit": [0.25 * d for d in deficits[1:]]}  # fmt: skip


def test_the_truth_objectives_read_the_cloth_not_the_halt():
    from envs.halving import objective_values
    from envs.tune import truth_metrics

    # an early halt on cloth never truly flat, and a longer episode that flattened it at action 4
    early = _record(2, None, [0.2, 0.1, 0.08])
    long = _record(5, 4, [0.2, 0.1, 0.05, 0.02, 0.004, 0.004])
    m = truth_metrics([early, long])
    np.testing.assert_allclose(m["true_flat_actions"], [10, 4])  # never flat: the cap
    assert m["shape_deficits"].shape == (2, 11)
    np.testing.assert_allclose(m["shape_deficits"][0, :4], [0.2, 0.1, 0.08, 0.08])  # the final kept
    np.testing.assert_allclose(m["shape_deficits"][1, 4:7], 0.004)
    values, constrained = objective_values("true_deficit@3")
    np.testing.assert_allclose(values(m), [0.08, 0.02])
    assert not constrained
    np.testing.assert_allclose(objective_values("true_deficit@99")[0](m), [0.08, 0.004])  # past the cap
    np.testing.assert_allclose(objective_values("true_flat_actions")[0](m), [10, 4])
    np.testing.assert_allclose(objective_values("rni")[0](m), [2, 5])  # RNI prefers the early halt
    for bad in ("true_deficit@", "true_deficit@-1", "deficit@3", "bogus"):
        with pytest.raises(ValueError, match="objective must be one of"):
            objective_values(bad)
