"""Outline pulls (jaxcloth.policy.outline): the raised edge found where it is, its excess against
the closed form, and the pulls planned from it."""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest

from jaxcloth.geometry.frame import HeightMap
from jaxcloth.policy import OutlineParams, outline_peaks, outline_plans

SPACING = 0.005
REST = 0.002  # m: the cloth's resting height


def _features(heights, garment):
    """A batch of height maps on a world-aligned grid (x along columns, y along rows)."""
    heights = np.asarray(heights, np.float32)
    b = len(heights)
    hm = HeightMap(
        height=heights,
        valid=np.ones(heights.shape, bool),
        plane=np.tile(np.array([0.0, 0.0, 1.0, 0.0], np.float32), (b, 1)),
        origin=np.zeros((b, 3), np.float32),
        u_axis=np.tile(np.array([1.0, 0.0, 0.0], np.float32), (b, 1)),
        v_axis=np.tile(np.array([0.0, 1.0, 0.0], np.float32), (b, 1)),
        spacing=(SPACING, SPACING),
    )
    return types.SimpleNamespace(height_map=hm, garment=np.asarray(garment, bool))


def _garment(shape=(120, 160), box=(20, 100, 20, 140)):
    g = np.zeros(shape, bool)
    r0, r1, c0, c1 = box
    g[r0:r1, c0:c1] = True
    return g


def _corner_cone(g, corner, height, run):
    """The garment at rest, its cloth raised by a cone of ``height`` over ``run`` (m) at ``corner``."""
    rows, cols = np.indices(g.shape)
    d = np.hypot(rows - corner[0], cols - corner[1]) * SPACING
    return np.where(g, REST + height * np.clip(1.0 - d / run, 0.0, None), 0.0)


def test_a_raised_corner_is_found_with_its_height_direction_and_excess():
    g = _garment()
    height, run = 0.02, 0.04
    h = _corner_cone(g, (20, 20), height, run)
    peaks = outline_peaks(_features([h], [g]), [0])
    assert peaks.found[0]
    np.testing.assert_allclose(peaks.rc[0], [20, 20])
    assert peaks.height[0] == pytest.approx(height, rel=1e-5)
    # outwards: from the garment's centroid (row 59.5, col 79.5) through the corner, in world xy
    out = np.array([20 - 79.5, 20 - 59.5])
    np.testing.assert_allclose(peaks.outward[0, :2], out / np.linalg.norm(out), atol=1e-6)
    assert peaks.outward[0, 2] == 0.0
    np.testing.assert_allclose(peaks.point[0], [20 * SPACING, 20 * SPACING, REST + height], atol=1e-6)
    # a straight rise of `height` over `run` holds sqrt(run² + height²) − run
    closed = np.hypot(run, height) - run
    assert peaks.excess[0] == pytest.approx(closed, rel=0.1)


def test_no_peak_on_a_flat_garment_or_inside_it():
    g = _garment()
    flat = np.where(g, REST, 0.0)
    bump = _corner_cone(g, (60, 80), 0.02, 0.04)  # a raised bump in the middle: a wrinkle's business
    low = _corner_cone(g, (20, 20), 0.004, 0.04)  # a corner lower than the paper's halting distance
    peaks = outline_peaks(_features([flat, bump, low], [g, g, g]), [0, 1, 2])
    assert not peaks.found.any()
    assert peaks.height[1] < 0.005 and peaks.height[2] == pytest.approx(0.004, rel=1e-5)
    assert np.isnan(peaks.point).all()


def test_a_tent_inside_the_edge_is_grasped_on_the_outline_beyond_it():
    """A ridge 2 cm inside the top edge (rows 22-26, peak row 24; the band is rows 20-25): the
    grasp is where the outward line leaves the garment (row 20), on flat cloth, so the pull
    stretches the tent out."""
    g = _garment()
    rows, cols = np.indices(g.shape)
    height, run = 0.015, 0.01
    tent = (
        height * np.clip(1.0 - np.abs(rows - 24) * SPACING / run, 0.0, None) * ((cols >= 60) & (cols < 100))
    )
    h = np.where(g, REST + tent, 0.0)
    peaks = outline_peaks(_features([h], [g]), [0])
    assert peaks.found[0]
    assert peaks.rc[0][0] == 24 and 60 <= peaks.rc[0][1] < 100
    grasp, peak = peaks.grasp[0], peaks.point[0]
    assert 20 * SPACING <= grasp[1] < 21 * SPACING  # the top edge: the last cell row is 20
    assert grasp[2] == pytest.approx(REST, abs=1e-6)  # the flat cloth beyond the tent
    along = (grasp - peak)[:2]
    np.testing.assert_allclose(along / np.linalg.norm(along), peaks.outward[0, :2], atol=1e-6)
    # both flanks of the tent: 2 (sqrt(run² + height²) − run) along a line nearly across it
    assert peaks.excess[0] == pytest.approx(2 * (np.hypot(run, height) - run), rel=0.1)
    plans = outline_plans(peaks)
    np.testing.assert_allclose(plans.single_point[0], grasp)
    np.testing.assert_allclose(plans.start_points[0], np.tile(peak, (3, 1)))


def test_only_the_asked_worlds_are_measured():
    g = _garment()
    raised = _corner_cone(g, (99, 139), 0.015, 0.05)
    feats = _features([np.where(g, REST, 0.0), raised], [g, g])
    peaks = outline_peaks(feats, [1])
    assert peaks.found.tolist() == [True]
    np.testing.assert_allclose(peaks.rc[0], [99, 139])
    assert len(outline_peaks(feats, []).found) == 0


def test_outline_plans_pull_outwards_by_the_excess_with_the_arm_the_pull_prefers():
    g = _garment()
    left = _corner_cone(g, (20, 20), 0.02, 0.04)  # pull towards world -x: the right arm
    right = _corner_cone(g, (20, 139), 0.03, 0.02)  # towards +x: the left arm
    feats = _features([left, right, np.where(g, REST, 0.0)], [g, g, g])
    params = OutlineParams()
    peaks = outline_peaks(feats, [0, 1, 2], params)
    plans = outline_plans(peaks, params)
    assert plans.done.tolist() == [False, False, True]
    np.testing.assert_allclose(
        plans.distance[:2], np.maximum(params.gain * peaks.excess[:2], params.min_distance), rtol=1e-6
    )
    assert plans.distance[2] == 0.0
    np.testing.assert_allclose(plans.pull_direction[:2], peaks.outward[:2])
    np.testing.assert_allclose(plans.single_grasp_direction[:2], -peaks.outward[:2])
    np.testing.assert_allclose(plans.single_point[:2], peaks.grasp[:2])
    np.testing.assert_allclose(peaks.grasp[:2], peaks.point[:2], atol=1e-6)  # corners: on the outline
    assert plans.single_arm[:2].tolist() == [0, 1]
    assert np.isnan(plans.dual_points).all()  # single arm: Planner.plan never tries Algorithm 2
    doubled = outline_plans(peaks, dataclasses.replace(params, gain=2.0, min_distance=1e-4))
    np.testing.assert_allclose(doubled.distance[:2], 2.0 * peaks.excess[:2], rtol=1e-6)


def test_outline_params_refuse_a_non_positive_value():
    with pytest.raises(ValueError, match="OutlineParams.band"):
        OutlineParams(band=0.0)
    with pytest.raises(ValueError, match="OutlineParams.gain"):
        OutlineParams(gain=float("nan"))


def test_outline_pulls_are_off_by_default_and_keep_the_configs_digest():
    from envs import EpisodeConfig
    from envs.config import config_id

    base = EpisodeConfig()
    assert base.outline_pulls is False and "outline_pulls" not in base.key()
    on = dataclasses.replace(base, outline_pulls=True)
    assert on.key()["outline_pulls"] is True and config_id(on) != config_id(base)
    # the digest of a config without the field's value is the one it had before the field existed
    items = {
        f.name: getattr(base, f.name)
        for f in dataclasses.fields(base)
        if f.name not in ("sweep", "outline_pulls")
    }
    import hashlib
    import json

    text = json.dumps(
        items, sort_keys=True, default=lambda o: o.tolist() if hasattr(o, "tolist") else repr(o)
    )
    assert config_id(base) == hashlib.sha256(text.encode()).hexdigest()[:12]
    with pytest.raises(ValueError, match="outline_pulls"):
        EpisodeConfig(outline_pulls="yes")


class EveryArmReaches:
    """A planner whose single arm reaches every grasp it is given."""

    def plan(self, plans, arms="dual"):
        from jaxcloth.policy import ActionPlan

        n = len(plans.done)
        return ActionPlan(
            mode=np.where(plans.done, 0, 1),
            dual_success=np.zeros(n, bool),
            arms=np.tile([True, False], (n, 1)),
            poses=np.tile(np.eye(4), (n, 2, 7, 1, 1)),
            q_grasp=np.zeros((n, 2, 6)),
            offsets=np.zeros((n, 2), int),
            grasp_directions=np.zeros((n, 2, 3)),
            done=plans.done,
        )


def test_outline_step_acts_on_the_found_peaks_of_worlds_with_pulls_left():
    from jaxcloth.policy import outline_step

    g = _garment()
    raised = _corner_cone(g, (20, 20), 0.02, 0.04)
    feats = _features([raised, np.where(g, REST, 0.0), raised, raised], [g] * 4)
    limit = OutlineParams().max_pulls
    step = outline_step(feats, EveryArmReaches(), [0, 1, 2, 3], made=[0, 0, limit, limit - 1])
    # world 1 has no raised edge, world 2 has made all its pulls: both halt
    assert step.worlds.tolist() == [0, 3] and step.unplanable.tolist() == [1, 2]
    assert step.outline.all() and not step.dual_success.any() and step.choice.tolist() == [[-1, 0]] * 2
    assert step.poses.shape == (2, 2, 7, 4, 4) and step.arms.tolist() == [[True, False]] * 2
    none = outline_step(feats, EveryArmReaches(), [0], made=[OutlineParams().max_pulls])
    assert len(none.worlds) == 0 and none.unplanable.tolist() == [0]
    with pytest.raises(ValueError, match="made must have one count per world"):
        outline_step(feats, EveryArmReaches(), [0, 1], made=[0])


def test_stalled_compares_the_largest_pull_with_the_one_stall_pulls_ago():
    from jaxcloth.policy import stalled

    p = OutlineParams(stall_tolerance=0.001, stall_pulls=2)
    assert not stalled([], 0.01, p) and not stalled([0.01], 0.01, p)  # too few wrinkle pulls yet
    assert stalled([0.0100, 0.0095], 0.0092, p)  # fell 0.8 mm over two pulls
    assert not stalled([0.0100, 0.0095], 0.0085, p)  # fell 1.5 mm
    assert stalled([0.0200, 0.0100, 0.0101], 0.0102, p)  # only the last two count
    assert stalled([0.01, 0.01], 0.02, p)  # rising
    assert not stalled([0.01], 0.0085, dataclasses.replace(p, stall_pulls=1))
    with pytest.raises(ValueError, match="OutlineParams.stall_pulls"):
        OutlineParams(stall_pulls=0)
    with pytest.raises(ValueError, match="OutlineParams.stall_tolerance"):
        OutlineParams(stall_tolerance=-1e-3)


def _routed(monkeypatch, outline, halt, iterations, history=None, no_wrinkle_pull=(), made=None):
    """decide_iteration on four worlds (0, 2: a raised corner; 1, 3: flat) with a planner that
    reaches every grasp and a wrinkle step that acts on every world but ``no_wrinkle_pull``."""
    from jaxcloth.policy import FlatteningStep, flattening_schedule, iteration

    def wrinkle_step(features, planner, worlds, **kw):
        worlds = np.asarray(worlds, int)
        act = worlds[~np.isin(worlds, list(no_wrinkle_pull))]
        k = len(act)
        poses, used = np.tile(np.eye(4), (k, 2, 7, 1, 1)), np.ones((k, 2), bool)
        return FlatteningStep(
            worlds=act,
            schedule=flattening_schedule(poses, used, speed=0.5, lift_time=0.1),
            poses=poses,
            arms=used,
            dual_success=np.ones(k, bool),
            choice=np.zeros((k, 2), int),
            unplanable=np.setdiff1d(worlds, act),
            shortened=np.zeros(k, bool),
            outline=np.zeros(k, bool),
        )

    monkeypatch.setattr(iteration, "flattening_step", wrinkle_step)
    g = _garment()
    raised, flat = _corner_cone(g, (20, 20), 0.02, 0.04), np.where(g, REST, 0.0)
    feats = _features([raised, flat, raised, flat], [g] * 4)
    feats.halt = np.asarray(halt, bool)
    feats.max_pull = np.full(4, 0.008)
    decision = iteration.decide_iteration(
        feats,
        EveryArmReaches(),
        [0, 1, 2, 3],
        iterations=iterations,
        max_iterations=5,
        outline=outline,
        outline_made=made,
        pull_history=history,
    )
    assert len(decision.step.unplanable) == 0
    edge = decision.step.worlds[decision.step.outline].tolist()
    wrinkle = decision.step.worlds[~decision.step.outline].tolist()
    return decision.ended, edge, wrinkle


def test_decide_iteration_without_outline_pulls_is_the_papers_rule(monkeypatch):
    from jaxcloth.policy import NO_ACTION

    ended, edge, wrinkle = _routed(monkeypatch, False, [1, 1, 0, 0], [1, 1, 5, 2], no_wrinkle_pull=[3])
    assert ended == {0: ("flat", ""), 1: ("flat", ""), 2: ("cap", ""), 3: ("failed", NO_ACTION)}
    assert edge == [] and wrinkle == []
    stall = [[0.008, 0.008]] * 4  # a stall history means nothing without outline pulls
    ended, edge, wrinkle = _routed(monkeypatch, False, [0, 0, 0, 0], [2] * 4, history=stall)
    assert ended == {} and edge == [] and wrinkle == [0, 1, 2, 3]


def test_decide_iteration_tries_the_raised_edge_where_perception_halts_stalls_or_cannot_act(monkeypatch):
    from jaxcloth.policy import NO_ACTION

    # halted: the raised corner is pulled, the flat one halts; at the cap a halt is a halt
    ended, edge, wrinkle = _routed(monkeypatch, True, [1, 1, 1, 0], [1, 1, 5, 1])
    assert ended == {1: ("flat", ""), 2: ("flat", "")} and edge == [0] and wrinkle == [3]
    # no wrinkle pull planable: the raised corner is pulled, the flat world fails
    ended, edge, wrinkle = _routed(monkeypatch, True, [0] * 4, [1] * 4, no_wrinkle_pull=[0, 1])
    assert ended == {1: ("failed", NO_ACTION)} and edge == [0] and wrinkle == [2, 3]
    # stalled (the largest pull 8 mm now and two wrinkle pulls ago): the corner first; the flat
    # world pulls its wrinkle as before; world 3 has not stalled, world 2 has no pulls left
    hist = [[0.0085, 0.0082], [0.0085, 0.0082], [0.0085, 0.0082], [0.012, 0.010]]
    limit = OutlineParams().max_pulls
    ended, edge, wrinkle = _routed(monkeypatch, True, [0] * 4, [2] * 4, history=hist, made=[0, 0, limit, 0])
    assert ended == {} and edge == [0] and wrinkle == [1, 2, 3]
    # stalled with neither an edge nor a wrinkle pull planable: it fails
    ended, edge, wrinkle = _routed(monkeypatch, True, [0] * 4, [2] * 4, history=hist, no_wrinkle_pull=[1])
    assert ended == {1: ("failed", NO_ACTION)} and edge == [0, 2] and wrinkle == [3]
    with pytest.raises(ValueError, match="one entry per world"):
        _routed(monkeypatch, True, [0] * 4, [2] * 3)


def test_merge_steps_joins_any_number_of_steps_in_row_order():
    from jaxcloth.policy import FlatteningStep, flattening_schedule, merge_steps

    def one(rows, edge):
        k = len(rows)
        poses = np.tile(np.eye(4), (k, 2, 7, 1, 1)) * (1 + np.asarray(rows, float))[:, None, None, None, None]
        used = np.ones((k, 2), bool)
        return FlatteningStep(
            worlds=np.asarray(rows, int),
            schedule=flattening_schedule(poses, used, speed=0.5, lift_time=0.1),
            poses=poses,
            arms=used,
            dual_success=np.full(k, not edge),
            choice=np.tile([-1 if edge else 0, 0], (k, 1)),
            unplanable=np.array([10 + r for r in rows[:1]], int),
            shortened=np.zeros(k, bool),
            outline=np.full(k, edge),
        )

    step = merge_steps(one([4, 1], True), one([0, 3], False), one([2], True))
    assert step.worlds.tolist() == [0, 1, 2, 3, 4]
    assert step.outline.tolist() == [False, True, True, False, True]
    np.testing.assert_allclose(step.poses[:, 0, 0, 0, 0], [1, 2, 3, 4, 5])  # each row keeps its poses
    assert step.unplanable.tolist() == [10, 12, 14]
    assert step.schedule.waypoints.shape[0] == 5
    with pytest.raises(ValueError, match="at least one step"):
        merge_steps()
