"""Flattening heuristic, seven poses, IK, collisions, Algorithm 2, fallback and grasp strategies."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxcloth import synthetic
from jaxcloth.geometry import PerceptionParams, perceive
from jaxcloth.policy import (
    CELL,
    GRIPPER_CLOSED,
    HOME,
    POSE_NAMES,
    Planner,
    PlannerParams,
    add_cell,
    plan_flattening,
    plan_grasp,
    select_pair,
    seven_poses,
    strategy_for_attempt,
)
from jaxcloth.policy.cell import MA1400_JOINTS, arm_urdf, mount_transform
from jaxcloth.policy.ik import rotation_error

SP = 0.002


@pytest.fixture(scope="module")
def planner():
    return Planner()


def _features(wrinkles, garment=(0.44, 0.34)):
    z = synthetic.wrinkled_surface((200, 260), SP, wrinkles, garment=garment)
    return perceive(synthetic.top_down_frame(z, SP), PerceptionParams())


def test_one_table_generates_urdf_and_mujoco_with_the_same_kinematics(planner):
    spec = mujoco.MjSpec()
    add_cell(spec)
    m = spec.compile()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    lim = np.array([[j.lower, j.upper] for j in MA1400_JOINTS])
    for arm, off in (("r1", 0), ("r2", 6)):
        q = rng.uniform(lim[:, 0], lim[:, 1], (5, 6))
        T = planner.ik[arm].fk(q)
        for qi, Ti in zip(q, T):
            d.qpos[off : off + 6] = qi
            mujoco.mj_kinematics(m, d)
            site = m.site(f"{arm}_tcp").id
            # pytorch-kinematics parses the URDF in float32: agreement to 1e-6
            np.testing.assert_allclose(d.site_xpos[site], Ti[:3, 3], atol=1e-6)
            np.testing.assert_allclose(d.site_xmat[site].reshape(3, 3), Ti[:3, :3], atol=1e-6)
    # the arms' bases are 0.5 m apart and rolled outwards; reach 1.4345 m (spec 1434 mm)
    b1, b2 = mount_transform("r1")[:3, 3], mount_transform("r2")[:3, 3]
    assert np.linalg.norm(b1 - b2) == pytest.approx(0.5)
    assert b1[0] < 0 < b2[0]  # the right arm is on world -x: the robot faces -y


def test_straight_wrinkle_gives_perpendicular_pulls_and_contour_grasps():
    wr = synthetic.Wrinkle(center=(0.02, 0.03), angle=0.0, height=0.01, width=0.04, length=0.2)
    f = _features([wr])
    p = plan_flattening(f)
    assert bool(p.valid) and not bool(p.done)
    pull = np.asarray(p.pull_direction)
    assert abs(abs(pull[1]) - 1) < 1e-3 and abs(pull[0]) < 1e-3  # ±y (world)
    starts = np.asarray(p.start_points)
    # the garment's edge nearest to the wrinkle (wrinkle at image y = +3 cm, world y = -3 cm)
    edge_y = -0.17
    single = np.asarray(p.single_point)
    assert single[1] == pytest.approx(edge_y, abs=0.01) and single[0] == pytest.approx(starts[1, 0], abs=0.01)
    dual = np.asarray(p.dual_points)
    np.testing.assert_allclose(dual[:, 1], edge_y, atol=0.01)
    np.testing.assert_allclose(sorted(dual[:, 0]), sorted(starts[[0, 2], 0]), atol=0.01)
    assert dual[0, 0] < dual[1, 0]  # row 0 for the right arm
    assert float(p.distance) == pytest.approx(float(f.wrinkles.pull_distance[0]))
    np.testing.assert_allclose(
        np.asarray(p.single_grasp_direction)[:2], [0, 1], atol=0.05
    )  # into the garment


def test_an_occlusion_shadow_on_the_wrinkle_is_not_the_garment_contour():
    """Missing depth along the wrinkle's flank on its near side (an oblique camera's shadow):
    the grasp rays cross it and stop at the garment's edge, not at the shadow's rim (a grasp
    there would pull on the wrinkle's flank and push it up)."""
    wr = synthetic.Wrinkle(center=(0.02, 0.03), angle=0.0, height=0.01, width=0.04, length=0.2)
    z = synthetic.wrinkled_surface((200, 260), SP, [wr], garment=(0.44, 0.34))
    frame = synthetic.top_down_frame(z, SP)
    _, y = synthetic.grid_coordinates((200, 260), SP)
    s = y - wr.center[1]  # image rows: +y, towards the nearer edge
    shadow = (s > 0.35 * wr.width) & (s < 0.65 * wr.width)
    frame = dataclasses.replace(frame, valid=frame.valid & jnp.asarray(~shadow))
    p = plan_flattening(perceive(frame, PerceptionParams()))
    assert bool(p.valid)
    np.testing.assert_allclose(np.asarray(p.dual_points)[:, 1], -0.17, atol=0.01)
    assert np.asarray(p.single_point)[1] == pytest.approx(-0.17, abs=0.01)


def test_diagonal_wrinkle_gives_45_degree_pulls():
    wr = synthetic.Wrinkle(angle=math.radians(45), height=0.01, width=0.04, length=0.2)
    p = plan_flattening(_features([wr]))
    pull = np.asarray(p.pull_direction)
    # perpendicular to the crest: the crest runs at 45° in the image, whose rows run along world
    # −y (synthetic.top_down_frame), so at −45° in the world, and the pull at 45° or 225°
    crest = np.array([math.cos(math.radians(45)), -math.sin(math.radians(45))])
    assert abs(float(pull[:2] @ crest)) < math.sin(math.radians(3)) * np.linalg.norm(pull[:2])
    ang = math.degrees(math.atan2(pull[1], pull[0])) % 180
    assert ang == pytest.approx(45.0, abs=3.0)


def test_halted_perception_means_done_and_no_action(planner):
    f = _features([])
    p = plan_flattening(f)
    assert bool(f.halt) and bool(p.done)
    act = planner.plan(p)
    assert act.mode[0] == 0 and not act.arms.any() and act.done[0]


def test_seven_poses_geometry():
    P = seven_poses(
        np.array([0.0, -1.0, 0.705]), np.array([0.0, -1.0, 0.0]), np.array([0.0, 1.0, 0.0]), 0.05, 0.70
    )
    assert P.shape == (7, 4, 4) and len(POSE_NAMES) == 7
    pos = P[:, :3, 3]
    # plan, touch-table, grasping in the vertical plane through the grasp point along g (x = 0)
    np.testing.assert_allclose(pos[:, 0], 0.0, atol=1e-12)
    assert pos[0, 2] > pos[1, 2] and pos[1, 2] == pytest.approx(0.705)
    assert pos[3, 1] - pos[2, 1] == pytest.approx(0.05) and pos[3, 2] > pos[2, 2]  # pulled and lifted
    assert pos[4, 2] == pytest.approx(pos[2, 2])  # put on the table
    assert list(GRIPPER_CLOSED) == [False, False, True, True, False, False, False]
    R = P[2, :3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert R[2, 2] == pytest.approx(-math.sin(math.radians(45)))  # the tool points down 45°


def test_ik_reaches_reachable_targets_and_rejects_unreachable(planner):
    rng = np.random.default_rng(1)
    lim = np.array([[j.lower, j.upper] for j in MA1400_JOINTS])
    for arm in ("r1", "r2"):
        ik = planner.ik[arm]
        q = rng.uniform(lim[:, 0], lim[:, 1], (300, 6))
        T = ik.fk(q)
        qs, ok, pe, re = ik.solve(T)
        assert ok.mean() >= 0.99
        assert np.all(pe[ok] <= 1e-3) and np.all(re[ok] <= 0.01)
        Tc = ik.fk(qs[ok])
        np.testing.assert_allclose(Tc[:, :3, 3], T[ok, :3, 3], atol=1.01e-3)
        far = T[:20].copy()
        far[:, :3, 3] = mount_transform(arm)[:3, 3] + np.array([0.0, 0.0, 2.5])  # beyond 1.4345 m reach
        assert not ik.solve(far)[1].any()


#: two world TCP poses of the right arm (top 3 rows) from a 96-episode benchmark run (crumpled
#: towels, seeds 10000-10095, batch 16), solved together, at which pytorch-kinematics 0.10's
#: damped least-squares step met an exactly singular matrix (bit-exact: rounded, they do not)
_SINGULAR_STEP_POSES = (
    (0.5929287991028657, -0.5694011938846079, -0.569401193884608, 0.18360392139053663),
    (-0.8052548908230447, -0.4192639746064324, -0.41926397460643244, -1.0211415854306038),
    (0.0, 0.7071067811865477, -0.7071067811865475, 0.705),
    (-0.9004624689184514, 0.3075445838161412, 0.3075445838161412, -0.21269108236388048),
    (0.43493372146717596, 0.6367231179762177, 0.6367231179762178, -1.1319738308543335),
    (0.0, 0.7071067811865476, -0.7071067811865475, 0.705),
)


def test_ik_survives_an_exactly_singular_step(monkeypatch):
    import torch

    from jaxcloth.policy import ArmIK

    ik = ArmIK("r1", restarts=20, limit_refinement=10)  # the settings of the run that met it
    P = np.tile(np.eye(4), (2, 1, 1))
    P[:, :3] = np.array(_SINGULAR_STEP_POSES).reshape(2, 3, 4)
    # poses on which pytorch-kinematics' own solver raised (whether it still does depends on
    # the library's and torch's numerics): the planner's solve does not raise
    q, ok, pe, re = ik.solve(P)
    assert ok[0]  # the first pose is reachable (the second is not, within tolerance)
    lim = np.array([[j.lower, j.upper] for j in MA1400_JOINTS])

    def solved(q, ok, pe, re):
        np.testing.assert_allclose(ik.fk(q[ok])[:, :3, 3], P[ok, :3, 3], atol=1.01e-3)
        assert np.all(pe[ok] <= 1e-3) and np.all(re[ok] <= 0.01)
        assert np.all((q[ok] >= lim[:, 0] - 1e-6) & (q[ok] <= lim[:, 1] + 1e-6))

    solved(q, ok, pe, re)
    # a solver that raises (an exactly singular step) on every batch that holds the first pose:
    # that pose alone gets the damped solver's answer, and every other pose keeps its own answer
    # bit for bit (the batch is split until the pose that raises is alone)
    rng = np.random.default_rng(3)
    P = np.concatenate([P, ik.fk(rng.uniform(lim[:, 0], lim[:, 1], (6, 6)))])
    own = ik.solve(P)
    damped_alone = ik.ik_damped.solve
    first = torch.tensor(ik.T_mount_inv @ P[0], dtype=torch.float32)
    calls = []

    class Singular:
        def __init__(self, solver):
            self.solver = solver

        def solve(self, target):
            calls.append(len(target))
            if (target.get_matrix() == first).all(-1).all(-1).any():
                raise torch.linalg.LinAlgError("singular")
            return self.solver.solve(target)

    monkeypatch.setattr(ik, "ik", Singular(ik.ik))
    before = ik.fallback_solves
    q2, ok2, pe2, re2 = ik.solve(P)
    assert ik.fallback_solves - before == 1 and len(calls) > 1
    assert ok2[0]
    solved(q2, ok2, pe2, re2)
    np.testing.assert_array_equal(q2[1:], own[0][1:])
    np.testing.assert_array_equal(ok2[1:], own[1][1:])
    monkeypatch.setattr(ik, "ik", type("Damped", (), {"solve": staticmethod(damped_alone)})())
    np.testing.assert_array_equal(q2[:1], ik.solve(P[:1])[0])


def test_a_poses_ik_answer_does_not_depend_on_what_is_solved_with_it(planner):
    # every restart runs every iteration, so a pose gets the same answer, bit for bit, alone, in
    # any order and beside any other poses (with pytorch-kinematics' early stops it did not)
    ik = planner.ik["r1"]
    rng = np.random.default_rng(5)
    lim = np.array([[j.lower, j.upper] for j in MA1400_JOINTS])
    P = ik.fk(rng.uniform(lim[:, 0], lim[:, 1], (24, 6)))
    P[::5, :3, 3] += np.array([0.0, 0.35, 0.0])  # some nearly or not reachable
    q, ok, pe, re = ik.solve(P)
    assert 0 < ok.sum() < len(P)

    def same(a, b):
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])

    for i in (0, 1, 5, 7, 13, 23):
        same([x[i : i + 1] for x in (q, ok)], ik.solve(P[i : i + 1]))
    perm = rng.permutation(len(P))
    same([x[perm] for x in (q, ok)], ik.solve(P[perm]))
    other = ik.fk(rng.uniform(lim[:, 0], lim[:, 1], (40, 6)))
    mixed = ik.solve(np.concatenate([other[:20], P, other[20:]]))
    same((q, ok), [x[20:44] for x in mixed])


def test_the_reach_test_keeps_every_reachable_pose_and_is_tight(planner):
    # the reach test lets IK skip poses no configuration reaches: it must never reject a pose
    # that forward kinematics produced, and should reject poses just beyond the shell
    rng = np.random.default_rng(2)
    lim = np.array([[j.lower, j.upper] for j in MA1400_JOINTS])
    for arm in ("r1", "r2"):
        ik = planner.ik[arm]
        T = ik.fk(rng.uniform(lim[:, 0], lim[:, 1], (20000, 6)))
        assert ik.reachable(T).all()
        # push each pose's T origin away from the L circle (in its meridian plane, outside the
        # circle's radius) to 2 cm beyond the shell
        local = ik.T_mount_inv @ T
        circle_r, circle_z, max_dist, tool = ik.shell
        t = local[:, :3, 3] - tool * local[:, :3, 2]
        rho = np.hypot(t[:, 0], t[:, 1])
        # tight: random configurations come within 1 cm of the shell
        assert np.hypot(rho - circle_r, t[:, 2] - circle_z).max() >= max_dist - 0.01
        keep = rho > circle_r
        local, t, rho = local[keep], t[keep], rho[keep]
        foot = np.stack([t[:, 0] / rho * circle_r, t[:, 1] / rho * circle_r, np.full(len(t), circle_z)], 1)
        u = (t - foot) / np.linalg.norm(t - foot, axis=1, keepdims=True)
        far = local.copy()
        far[:, :3, 3] += foot + u * (max_dist + 0.02) - t
        far = ik.T_mount @ far
        assert not ik.reachable(far).any()
        q, ok, pe, _ = ik.solve(far[:50])
        assert not ok.any() and np.isnan(q).all() and np.isinf(pe).all()
    assert max_dist == pytest.approx(0.614 + math.hypot(0.2, 0.64) + 0.03)  # |L→U| + |U→B| + |B→T|


def test_one_batched_solve_serves_both_arms(planner):
    # the planner solves both arms' poses in one call of the right arm's solver; each arm's
    # solutions must reach its own poses, inside its limits, and solve what that arm's own
    # solver solves. The premise: the two chains differ only in their names
    assert arm_urdf("r1").replace("r1", "arm") == arm_urdf("r2").replace("r2", "arm")
    rng = np.random.default_rng(4)
    lim = np.array([[j.lower, j.upper] for j in MA1400_JOINTS])
    requests = []
    for arm in ("r1", "r2"):
        T = planner.ik[arm].fk(rng.uniform(lim[:, 0], lim[:, 1], (24, 6)))
        T[-4:, :3, 3] += np.array([0.0, 0.0, 2.5])  # beyond reach
        requests.append((arm, T.reshape(24, 1, 4, 4)))
    solved = planner.reach(requests)
    for (arm, P), (q, ok) in zip(requests, solved):
        assert q.shape == (24, 1, 6) and ok.shape == (24, 1)
        _, ok_own, _, _ = planner.ik[arm].solve(P[:, 0])
        np.testing.assert_array_equal(ok[:, 0], ok_own)
        assert ok[:20].mean() >= 0.9 and not ok[20:].any()
        Tq = planner.ik[arm].fk(q[ok])
        np.testing.assert_allclose(Tq[:, :3, 3], P[ok][:, :3, 3], atol=1.01e-3)
        assert np.all(rotation_error(Tq[:, :3, :3], P[ok][:, :3, :3]) <= 0.0101)
        assert np.all((q[ok] >= lim[:, 0] - 1e-6) & (q[ok] <= lim[:, 1] + 1e-6))


def test_crossed_arms_are_not_planable(planner):
    cx, cy = CELL.table_centre
    # right arm grasps on the left and the left arm on the right: the arms cross
    pts = np.array([[[cx + 0.12, cy + 0.1, 0.705], [cx - 0.12, cy + 0.1, 0.705]]])
    dirs = np.zeros((1, 2, 3))
    dirs[..., 1] = -1.0
    pull = np.array([[0.0, 1.0, 0.0]])
    P, _ = planner.poses(pts[:, 0], dirs[:, 0], pull, np.array([0.05]), np.zeros(1))
    qr, okr = planner.reach([("r1", P[:, :, 2])])[0]
    P2, _ = planner.poses(pts[:, 1], dirs[:, 1], pull, np.array([0.05]), np.zeros(1))
    ql, okl = planner.reach([("r2", P2[:, :, 2])])[0]
    assert okr.all() and okl.all()  # each alone is reachable
    assert not planner.collision.path_free(qr[:, 0], ql[:, 0])[0]
    # uncrossed, the same points are fine
    ok, k, *_ = planner.plan_dual(pts[:, ::-1], dirs, pull, np.array([0.05]))
    assert ok[0] and tuple(k[0]) == (0, 0)


def test_algorithm2_takes_the_least_offset_planable_pair_when_the_ideal_collides(planner):
    cx, cy = CELL.table_centre
    pts = np.array([[[cx - 0.04, cy + 0.1, 0.705], [cx + 0.04, cy + 0.1, 0.705]]])  # grippers too close
    dirs = np.zeros((1, 2, 3))
    dirs[..., 1] = -1.0
    pull = np.array([[0.0, 1.0, 0.0]])
    dist = np.array([0.05])
    ok, k, q, P, g = planner.plan_dual(pts, dirs, pull, dist)
    assert ok[0] and tuple(k[0]) != (0, 0)
    # brute force: every pair's planability, and the least error among the planable
    ks = planner.offsets()
    ang = ks * planner.params.d_interval
    Pr, _ = planner.poses(pts[:, 0], dirs[:, 0], pull, dist, ang)
    Pl, _ = planner.poses(pts[:, 1], dirs[:, 1], pull, dist, ang)
    qr, okr = planner.reach([("r1", Pr[:, :, 2])])[0]
    ql, okl = planner.reach([("r2", Pl[:, :, 2])])[0]
    m = len(ks)
    plan = np.zeros((m, m), bool)
    for i in range(m):
        for j in range(m):
            if okr[0, i] and okl[0, j]:
                plan[i, j] = planner.collision.path_free(qr[:, i], ql[:, j])[0]
    c = m // 2
    assert not plan[c, c]  # the ideal pair collides
    err = (1 + np.abs(ks))[:, None] * (1 + np.abs(ks))[None, :]
    best = np.min(np.where(plan, err, np.inf))
    i, j = np.nonzero(ks == k[0, 0])[0][0], np.nonzero(ks == k[0, 1])[0][0]
    assert plan[i, j] and err[i, j] == best


def test_algorithm2_paper_rule_is_degenerate_and_behind_a_switch():
    ks = np.arange(-6, 7)
    c = 6
    planable = np.zeros((1, 13, 13), bool)
    planable[0, c + 1, c + 1] = True  # offsets (1, 1)
    planable[0, c, c + 5] = True  # offsets (0, 5)
    ok, i, j = select_pair(planable, ks, "offset")
    assert ok[0] and (ks[i[0]], ks[j[0]]) == (1, 1)  # error 2·2 = 4 < 1·6
    ok, i, j = select_pair(planable, ks, "paper")
    assert ok[0] and (ks[i[0]], ks[j[0]]) == (0, 5)  # e_l·e_r = 0 whenever one offset is zero
    planable[0, c, c] = True
    assert tuple(ks[k[0]] for k in select_pair(planable, ks, "offset")[1:]) == (0, 0)  # ideal first
    assert not select_pair(np.zeros((1, 13, 13), bool), ks)[0][0]
    with pytest.raises(ValueError, match="error"):
        Planner(params=PlannerParams(error="nonsense"))


def _features_on_the_table(params=None):
    """Features (batch of 1) of a vertical wrinkle right of a synthetic garment's centre, the
    garment put on the cell's table (the camera pose shifted to the table centre)."""
    import jax

    wr = synthetic.Wrinkle(angle=math.radians(90), height=0.01, width=0.04, length=0.2, center=(0.06, 0.0))
    z = synthetic.wrinkled_surface((200, 260), SP, [wr], garment=(0.44, 0.34))
    frame = synthetic.top_down_frame(z, SP)
    T = np.array(frame.T_world_cam)
    T[:3, 3] += [CELL.table_centre[0], CELL.table_centre[1], CELL.table_top]
    frame = type(frame)(frame.depth, frame.valid, frame.K, T.astype(np.float32))
    return jax.tree.map(lambda x: x[None], perceive(frame, params or PerceptionParams()))


def _plan_on_the_table():
    """The plan (batch of 1, NumPy) of :func:`_features_on_the_table`."""
    import jax

    return jax.tree.map(np.asarray, plan_flattening(_features_on_the_table()))


def test_fallback_uses_the_left_arm_for_a_leftward_pull(planner):
    import jax

    p = _plan_on_the_table()
    assert np.asarray(p.pull_direction)[0, 0] > 0.9  # a vertical wrinkle right of centre: pull towards +x
    assert int(p.single_arm[0]) == 1
    act = planner.plan(p, arms="single")
    assert act.mode[0] == 1 and act.arms[0].tolist() == [False, True]  # the left arm (r2)
    # dual planning that cannot succeed falls back to one arm, the same left arm
    bad = jax.tree.map(lambda x: x, p)
    bad = type(p)(
        **{**bad.__dict__, "dual_points": np.asarray(p.dual_points) + np.array([0, 3.0, 0])}
    )  # out of reach
    act = planner.plan(bad, arms="dual")
    assert not act.dual_success[0] and act.mode[0] == 1 and act.arms[0].tolist() == [False, True]


def test_a_pull_that_would_end_off_the_table_is_not_planned(planner):
    # the pull's end, where the put-on-table pose puts the cloth down, must lie table_margin
    # inside the front table's edge: closed form on the table's near edge (+y)
    margin = planner.params.table_margin
    edge = CELL.table_centre[1] + CELL.table_size[1] / 2
    pts = np.array([[[0.0, edge - 0.05, CELL.table_top]]])
    toward = np.array([[0.0, 1.0, 0.0]])
    assert planner.lands_on_table(pts, toward, np.array([0.05 - margin - 1e-4]))[0, 0]
    assert not planner.lands_on_table(pts, toward, np.array([0.05 - margin + 1e-4]))[0, 0]
    assert planner.lands_on_table(pts, -toward, np.array([0.3]))[0, 0]  # away from the edge
    # a planned single-arm pull towards +x, lengthened until it would end within the margin of
    # the table's +x edge, is refused; just short of it, it is planned
    p = _plan_on_the_table()
    x_end = CELL.table_centre[0] + CELL.table_size[0] / 2 - margin
    reach = (x_end - p.single_point[0, 0]) / p.pull_direction[0, 0]
    for d, planned in ((reach - 0.002, True), (reach + 0.002, False)):
        q = type(p)(**{**p.__dict__, "distance": np.array([d], np.float32)})
        assert (planner.plan(q, arms="single").mode[0] == 1) == planned
    assert PlannerParams().table_margin == margin


def test_where_every_pull_would_leave_the_table_the_largest_is_shortened_to_end_on_it(planner):
    from jaxcloth.policy import flattening_step

    f = _features_on_the_table()
    step = flattening_step(f, planner, np.array([0]))
    assert step.worlds.tolist() == [0] and not step.shortened.any()
    # pulls 40 times the excess reach past the table edge from either side of the wrinkle
    long = _features_on_the_table(PerceptionParams(coeff_spring=40.0))
    plan = jax.tree.map(np.asarray, plan_flattening(long))
    assert plan.distance[0] > 0.2 and not planner.on_table(plan)[0]
    step = flattening_step(long, planner, np.array([0]))
    assert step.worlds.tolist() == [0] and step.shortened.tolist() == [True]
    assert step.choice.tolist() == [[0, 0]]  # the largest wrinkle, from its nearer side
    put_down = step.poses[0][step.arms[0]][:, 4, :2, 3]  # the put-on-table pose of each arm used
    half = np.asarray(CELL.table_size) / 2 - planner.params.table_margin
    assert np.all(np.abs(put_down - np.asarray(CELL.table_centre)) <= half + 1e-6)
    reach = planner.table_reach(plan)[0]
    assert 0 < reach < plan.distance[0]
    # a world no arm can act on, on the table or off it, is reported, never dropped
    refuse = type("Unreachable", (), {})()
    refuse.on_table, refuse.table_reach = planner.on_table, planner.table_reach
    refuse.plan = lambda p, arms: dataclasses.replace(planner.plan(p, arms), mode=np.zeros(len(p.done), int))
    for feats in (f, long):
        step = flattening_step(feats, refuse, np.array([0]))
        assert step.worlds.tolist() == [] and step.unplanable.tolist() == [0]


def test_grasp_strategies_alternate_and_try_candidates_in_order(planner):
    import jax

    wr = [
        synthetic.Wrinkle(center=(-0.06, 0.0), angle=0.3, height=0.015, width=0.04, length=0.16),
        synthetic.Wrinkle(center=(0.1, 0.02), angle=-1.0, height=0.006, width=0.04, length=0.14),
    ]
    z = synthetic.wrinkled_surface((200, 260), SP, wr, garment=(0.44, 0.34))
    frame = synthetic.top_down_frame(z, SP)
    T = np.array(frame.T_world_cam)
    T[:3, 3] += [CELL.table_centre[0], CELL.table_centre[1], CELL.table_top]
    frame = type(frame)(frame.depth, frame.valid, frame.K, T.astype(np.float32))
    f = perceive(frame, PerceptionParams())
    assert [strategy_for_attempt(i) for i in range(3)] == ["flatness", "height", "flatness"]
    g0 = plan_grasp(planner, f.grasp, attempt=0)
    g1 = plan_grasp(planner, f.grasp, attempt=1)
    assert g0.ok and g1.ok and g0.strategy == "flatness" and g1.strategy == "height"
    # each strategy's pick, against the candidates' own heights and h/w: the candidates ranked
    # better than it are exactly the ones it tried before (and found unplanable)
    valid = np.asarray(f.grasp.valid)
    flatness, height = np.asarray(f.grasp.flatness), np.asarray(f.grasp.height)
    assert valid[g0.candidate] and valid[g1.candidate]
    assert (valid & (flatness > flatness[g0.candidate])).sum() == g0.tried - 1
    assert (valid & (height > height[g1.candidate])).sum() == g1.tried - 1
    assert height[g1.candidate] > np.median(height[valid]) and flatness[g0.candidate] > np.median(
        flatness[valid]
    )
    # before-grasp pose above the point along the normal, grasping pose at it
    pt = np.asarray(f.grasp.point)[g1.candidate]
    np.testing.assert_allclose(g1.poses[1, :3, 3], pt, atol=1e-9)
    assert g1.poses[0, 2, 3] > g1.poses[1, 2, 3] + 0.05
    assert jax.numpy.isfinite(g1.q).all()
    assert np.all(np.abs(g1.q - HOME) < 2 * np.pi)


def test_home_is_inside_the_joint_limits_collision_free_and_points_the_tool_down(planner):
    lim = np.array([[j.lower, j.upper] for j in MA1400_JOINTS])
    assert np.all((HOME >= lim[:, 0]) & (HOME <= lim[:, 1]))
    assert not planner.collision.in_collision(HOME[None], HOME[None])[0]
    for arm in ("r1", "r2"):
        T = planner.ik[arm].fk(HOME[None])[0]
        local = planner.ik[arm].T_mount_inv @ T  # in the mount frame: straight down
        np.testing.assert_allclose(local[:3, 2], [0.0, 0.0, -1.0], atol=1e-6)
        assert T[2, 3] > CELL.table_top + 0.5  # well above the table
        # the home pose itself solves back to home (the IK's first restart)
        q, ok, _, _ = planner.ik[arm].solve(T[None])
        assert ok[0] and np.abs(q[0] - HOME).max() < 1e-3
