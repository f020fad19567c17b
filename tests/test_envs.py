"""MuJoCo cloth scenes: registry, garments, states, batched stepping, grasping, sensors, metrics."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

from envs import (
    GARMENTS,
    IDEAL,
    SCENES,
    CoverageGrid,
    DepthSensor,
    XtionConfig,
    coverage,
    flat,
    garment_mesh,
    iou_with_flat,
    make_scene,
    make_simulator,
    max_wrinkle_height,
    normalized_improvement,
    perception_params,
    pull_and_release,
    single_wrinkle,
)
from jaxcloth.geometry import PerceptionParams, perceive


@pytest.fixture(scope="module")
def towel():
    return make_scene("towel")


@pytest.mark.parametrize("name", sorted(SCENES))
def test_every_registered_scene_compiles_and_steps(name):
    scene = make_scene(name)
    sim = make_simulator(scene, 2, nthread=1)
    sim.reset()
    sim.step(50)
    assert not sim.failed.any(), sim.fail_reason
    v = sim.vertices()
    assert np.all(np.isfinite(v)) and v.shape == (2, scene.nvert, 3)
    assert np.all(v[..., 2] > scene.table_z - 0.01)


@pytest.mark.parametrize("name", sorted(GARMENTS))
def test_garment_meshes(name):
    m = garment_mesh(name)
    assert 450 <= len(m.vertices) <= 700  # about 25 x 25 vertices
    assert m.triangles.min() == 0 and m.triangles.max() == len(m.vertices) - 1
    e1 = m.vertices[m.triangles[:, 1], :2] - m.vertices[m.triangles[:, 0], :2]
    e2 = m.vertices[m.triangles[:, 2], :2] - m.vertices[m.triangles[:, 0], :2]
    assert np.all(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0)  # counter-clockwise
    assert m.boundary.any() and not m.boundary.all()
    assert garment_mesh(name, resolution=15).vertices.shape[0] < len(m.vertices)
    with pytest.raises(ValueError, match="unknown garment"):
        garment_mesh("kilt")


def test_flat_towel_coverage(towel):
    sim = make_simulator(towel, 2, nthread=1)
    flat(sim)
    grid = CoverageGrid(towel)
    np.testing.assert_allclose(coverage(grid, sim.vertices()), 1.0, atol=0.01)
    np.testing.assert_allclose(iou_with_flat(grid, sim.vertices()), 1.0, atol=0.01)
    # the flat garment's highest vertex sits at rest_z (measured: 0.24 mm below it, the flex
    # radius pressed into the table)
    np.testing.assert_allclose(max_wrinkle_height(towel, sim.vertices()), 0.0, atol=3e-4)
    # a towel folded in half covers half its area
    v = sim.vertices()[:1].copy()
    x = v[0, :, 0]
    mid = np.median(x)
    v[0, x > mid, 0] = 2 * mid - v[0, x > mid, 0]
    assert coverage(grid, v)[0] == pytest.approx(0.5, abs=0.01)
    np.testing.assert_allclose(normalized_improvement([0.9, 0.5], [0.5, 0.5]), [0.8, 0.0])


def test_single_wrinkle_survives_settling_and_is_seen_at_its_angle(towel):
    sim = make_simulator(towel, 1, nthread=2)
    placed = 0.03
    single_wrinkle(sim, math.radians(30), placed, 0.08)
    sim.settle(200, speed=0.0)  # one more second
    h = max_wrinkle_height(towel, sim.vertices())[0]
    assert h >= 0.6 * placed
    sensor = DepthSensor(towel, IDEAL)
    frame = jax.tree.map(lambda x: x[0], sensor.frames(sim))
    sensor.close()
    f = perceive(frame, perception_params(towel))
    w = f.wrinkles
    assert int(w.valid.sum()) >= 1
    # the camera's image y runs along world -y: a 30° crest (world) is at -30° in the image
    got = math.degrees(float(w.direction[0]))
    assert abs(got - (-30.0)) <= 5.0


def test_occlusion_gap_follows_each_sensors_view(towel):
    """The shadow a 3 cm crest casts, from the cameras' poses as the cell places them (not the
    compiled model's): the stereo head's oblique view hides more than the default gap, so its
    walks cross that and climb; the top camera and the Xtion keep the defaults."""
    from envs.registry import SHADOW_CREST_HEIGHT, occlusion_shadow
    from envs.scene import stereo_camera_poses, xtion_camera_pose

    pts = towel.flat_positions

    def shadow(centres):
        v = np.asarray(centres)[:, None, :] - pts[None]
        return SHADOW_CREST_HEIGHT * float(np.max(np.hypot(v[..., 0], v[..., 1]) / v[..., 2]))

    left, right = stereo_camera_poses()
    assert occlusion_shadow(towel, "stereo") == pytest.approx(shadow([left[:3, 3], right[:3, 3]]), rel=1e-6)
    assert occlusion_shadow(towel, "xtion") == pytest.approx(shadow([xtion_camera_pose()[:3, 3]]), rel=1e-6)
    default = PerceptionParams()
    stereo = perception_params(towel, "stereo")
    assert stereo.occlusion_gap == pytest.approx(occlusion_shadow(towel, "stereo"), abs=1e-4)
    assert stereo.occlusion_gap > default.occlusion_gap and stereo.crest_climb > 0
    for sensor in ("ideal", "xtion"):
        p = perception_params(towel, sensor)
        assert (p.occlusion_gap, p.crest_climb) == (default.occlusion_gap, default.crest_climb)
    with pytest.raises(ValueError, match="sensor"):
        occlusion_shadow(towel, "kinect")


def test_pull_moves_the_grasped_vertex(towel):
    sim = make_simulator(towel, 2, nthread=2)
    flat(sim)
    v0 = sim.vertices()
    edge = int(
        np.argmin(v0[0, :, 0] + 10 * np.abs(v0[0, :, 1] - v0[0, :, 1].mean()))
    )  # middle of the left edge
    grasp = np.full((2, 2, 3), np.nan)
    grasp[:, 0] = v0[:, edge]
    pulls = np.zeros((2, 2, 3))
    pulls[:, 0, 0] = -0.10  # 10 cm outwards
    res = pull_and_release(sim, grasp, pulls, settle_steps=100)
    assert res["grasped"][:, 0].all() and not res["grasped"][:, 1].any()
    moved = sim.vertices()[:, edge] - v0[:, edge]
    np.testing.assert_allclose(np.linalg.norm(moved[:, :2], axis=1), 0.10, atol=0.015)
    assert not sim.failed.any()


def test_a_pull_moves_the_cloth_by_its_distance_when_the_vertex_is_off_the_grasp_point(towel):
    """The seven poses grasp 1 cm inside the edge; the nearest vertex (2 cm mesh) is the edge
    vertex 9 mm away. With a wrinkle to take up the slack (a crest along y), the pull's 12 mm
    must move that vertex, and the half of the towel behind it, 12 mm (not 12 − 9)."""
    sim = make_simulator(towel, 1, nthread=1)
    single_wrinkle(sim, math.pi / 2, 0.03, 0.08)
    v0 = sim.vertices()
    edge = int(np.argmin(v0[0, :, 0] + 10 * np.abs(v0[0, :, 1] - v0[0, :, 1].mean())))
    grasp = np.full((1, 2, 3), np.nan)
    grasp[:, 0] = v0[:, edge] + np.array([0.009, 0.0, 0.0])  # 9 mm inside the left edge
    pulls = np.zeros((1, 2, 3))
    pulls[:, 0, 0] = -0.012  # 12 mm outwards
    res = pull_and_release(sim, grasp, pulls, settle_steps=100)
    assert res["grasp_vertex"][0, 0] == edge
    moved = sim.vertices()[0, edge] - v0[0, edge]
    assert moved[0] == pytest.approx(-0.012, abs=0.003)  # it springs back ~2 mm on release
    assert abs(moved[1]) < 0.002


@pytest.mark.parametrize("contact", ["vertex", "element"])
def test_table_contact_rests_slides_and_keeps_cloth_cloth_contact(contact):
    """Vertex spheres and flex elements rest the cloth at the table top + flex radius, slide it
    by a pull's distance, and leave cloth-cloth contact on: a half folded over from 2 cm lies
    on the other half (two flex radii above it), not through it."""
    from envs.scene import FLEX_RADIUS

    scene = make_scene("towel_crumpled", resolution=13, table_contact=contact)
    sim = make_simulator(scene, 1, nthread=1)
    flat(sim)
    v0 = sim.vertices()
    np.testing.assert_allclose(v0[0, :, 2], scene.rest_z, atol=5e-4)
    edge = int(np.argmin(v0[0, :, 0] + 10 * np.abs(v0[0, :, 1] - v0[0, :, 1].mean())))
    grasp = np.full((1, 2, 3), np.nan)
    grasp[:, 0] = v0[:, edge]
    pulls = np.zeros((1, 2, 3))
    pulls[:, 0, 0] = -0.08
    pull_and_release(sim, grasp, pulls, settle_steps=100)
    moved = sim.vertices()[0] - v0[0]
    assert moved[edge, 0] == pytest.approx(-0.08, abs=0.01)
    assert np.mean(moved[:, 0]) < -0.02  # the cloth slides with it, against friction
    # fold the right half over the left one, 2 cm up, and let it fall
    sim.reset()
    v = sim.vertices()
    x = v[0, :, 0]
    mid = np.median(x)
    upper = x > mid + 1e-6
    v[0, upper, 0] = 2 * mid - x[upper]
    v[0, upper, 2] += 0.02
    sim.set_vertices(v)
    sim.step(300)
    assert not sim.failed.any()
    z = sim.vertices()[0, :, 2] - scene.rest_z
    assert np.median(z[upper]) > 1.5 * FLEX_RADIUS, np.median(z[upper])
    assert np.all(np.abs(z[~upper]) < 0.002)


def test_table_contact_names_bad_values():
    with pytest.raises(ValueError, match="table_contact"):
        make_scene("towel", table_contact="mesh")


def test_native_is_bit_identical_with_1_and_2_threads(towel):
    out = []
    for threads in (1, 2):
        sim = make_simulator(towel, 3, nthread=threads)
        single_wrinkle(sim, 0.3, 0.02, 0.06, settle_steps=30)
        grasp = np.full((3, 2, 3), np.nan)
        grasp[:, 1] = sim.vertices()[:, 0]
        pulls = np.zeros((3, 2, 3))
        pulls[:, 1] = [0.05, -0.05, 0.0]
        pull_and_release(sim, grasp, pulls, settle_steps=20)
        out.append(sim.get_state())
    np.testing.assert_array_equal(out[0], out[1])


def test_a_worlds_pull_does_not_depend_on_the_other_worlds_of_its_batch(towel):
    # each world pulls at its own speed: a 4 cm pull beside a 20 cm one (which takes 5x longer)
    # ends in the state the 4 cm pull reaches alone, bit for bit
    def pulled(lengths):
        n = len(lengths)
        sim = make_simulator(towel, n, nthread=2)
        flat(sim)
        grasp = np.full((n, 2, 3), np.nan)
        grasp[:, 0] = sim.vertices()[:, 0]
        pulls = np.zeros((n, 2, 3))
        pulls[:, 0, 0] = -np.asarray(lengths)
        res = pull_and_release(sim, grasp, pulls, settle_steps=40)
        return sim.get_state([0])[0], res["steps"]

    alone, steps_alone = pulled([0.04])
    batched, steps = pulled([0.04, 0.20])
    np.testing.assert_array_equal(batched, alone)
    assert steps[0] == steps_alone[0] < steps[1]


def test_state_save_restore_and_replay_are_exact(towel):
    sim = make_simulator(towel, 2, nthread=2)
    single_wrinkle(sim, -0.4, 0.02, 0.06, settle_steps=20)
    sim.grasp(0, [3, 7])
    s = sim.get_state()
    sim.step(15)
    a = sim.vertices()
    sim.reset()
    sim.set_state(s)
    sim.step(15)
    np.testing.assert_array_equal(sim.vertices(), a)
    assert list(sim.held[:, 0]) == [3, 7]


def test_an_unstable_world_is_flagged_and_the_others_finish(towel):
    sim = make_simulator(towel, 3, nthread=2)
    flat(sim)
    q = sim.qvel.copy()
    q[1, sim.scene.vertex_dof[:, 2]] = 200.0  # world 1 blows up
    sim.qvel[:] = q
    sim.step(40)
    assert list(sim.failed) == [False, True, False]
    assert sim.fail_reason[1]
    steps_before = sim.steps.copy()
    sim.step(10)
    assert sim.steps[1] == steps_before[1] and np.all(sim.steps[[0, 2]] == steps_before[[0, 2]] + 10)
    assert np.all(np.isfinite(sim.vertices([0, 2])))


def test_rendered_depth_agrees_with_vertex_heights(towel):
    sim = make_simulator(towel, 1, nthread=1)
    single_wrinkle(sim, 1.0, 0.03, 0.08, settle_steps=40)
    sensor = DepthSensor(towel, IDEAL)
    fr = sensor.frames(sim)
    sensor.close()
    v = sim.vertices()[0]
    K, T = np.asarray(fr.K[0], float), np.asarray(fr.T_world_cam[0], float)
    pc = (v - T[:3, 3]) @ T[:3, :3]
    u = np.round(K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]).astype(int)
    r = np.round(K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]).astype(int)
    depth = np.asarray(fr.depth[0])[r, u]
    # the rendered surface is the flex's top side, one radius above the vertex
    err = np.abs(depth - (pc[:, 2] - 0.004))
    assert np.median(err) < 5e-4 and np.percentile(err, 90) < 3e-3


def test_xtion_model_is_noisy_quantised_and_seeded(towel):
    sim = make_simulator(towel, 1, nthread=1)
    flat(sim)
    ideal = DepthSensor(towel, IDEAL, camera="xtion").frames(sim)  # the Xtion's own view
    a = DepthSensor(towel, XtionConfig(), seed=3).frames(sim)
    b = DepthSensor(towel, XtionConfig(), seed=3).frames(sim)
    np.testing.assert_array_equal(np.asarray(a.depth), np.asarray(b.depth))
    both = np.asarray(a.valid[0]) & np.asarray(ideal.valid[0])
    diff = np.asarray(a.depth[0])[both] - np.asarray(ideal.depth[0])[both]
    assert 0.001 < diff.std() < 0.01  # millimetres of noise at 1.1 m
    # quantised to the model's disparity levels: f b / z in whole 1/8 px (depth steps of
    # z² / (f b) / 8, 3.5 mm at 1.1 m); without quantisation r would spread over whole pixels
    cfg = XtionConfig()
    zm = np.asarray(a.depth[0], np.float64)[both]
    r = cfg.quant_focal_px * cfg.quant_baseline / zm / cfg.quant_subpixel
    assert np.abs(r - np.round(r)).max() < 1e-3
    assert np.median(np.abs(np.diff(np.unique(np.round(r))))) == 1  # neighbouring levels are used
    assert np.asarray(a.valid).mean() < np.asarray(ideal.valid).mean()  # dropouts


def _tool_poses(camera: np.ndarray, forward: np.ndarray, yaws: int = 12) -> np.ndarray:
    """TCP poses ``(yaws, 4, 4)`` of an arm whose flange carries a camera at ``camera`` looking
    along ``forward`` (the tool axis), for ``yaws`` turns about that axis."""
    from jaxcloth.policy.cell import CELL

    z = forward / np.linalg.norm(forward)
    x0 = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
    x0 /= np.linalg.norm(x0)
    out = []
    for a in np.linspace(0, 2 * np.pi, yaws, endpoint=False):
        x = np.cos(a) * x0 + np.sin(a) * np.cross(z, x0)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
        T[:3, 3] = camera + (CELL.tool_gripper + CELL.tool_tip) * z
        out.append(T)
    return np.array(out)


def test_xtion_is_where_an_arm_can_hold_it(towel):
    from envs.scene import xtion_camera_pose
    from jaxcloth.policy import ArmIK
    from jaxcloth.policy.cell import CELL

    T = xtion_camera_pose(CELL)
    centre = np.array([*CELL.table_centre, CELL.table_top])
    ray = centre - T[:3, 3]
    assert np.linalg.norm(ray) == pytest.approx(CELL.xtion_range)
    np.testing.assert_allclose(ray / np.linalg.norm(ray), T[:3, 2], atol=1e-12)  # aimed at the centre
    assert math.degrees(math.acos(-T[2, 2])) == pytest.approx(10.0)
    assert T[1, 3] > CELL.table_centre[1]  # on the robot's side of the table
    # an arm holds it at its flange, looking along the tool axis; straight down, 1.0 m above the
    # table centre is beyond both arms (0.90 m is not)
    iks = [ArmIK(arm, restarts=40, iterations=60) for arm in ("r1", "r2")]
    held = [ik.solve(_tool_poses(T[:3, 3], T[:3, 2]))[1].any() for ik in iks]
    assert any(held)
    down = np.array([0.0, 0.0, -1.0])
    assert not any(ik.solve(_tool_poses(centre + [0, 0, 1.0], down))[1].any() for ik in iks)
    assert any(ik.solve(_tool_poses(centre + [0, 0, 0.9], down))[1].any() for ik in iks)
    # its frames see the whole flat towel, and its depth is the plane's
    sim = make_simulator(towel, 1, nthread=1)
    flat(sim)
    sensor = DepthSensor(towel, IDEAL, camera="xtion")
    fr = sensor.frames(sim)
    garment = sensor.render_silhouette(sim.qpos_rows([0])[0])
    sensor.close()
    assert not (garment[0].any() or garment[-1].any() or garment[:, 0].any() or garment[:, -1].any())
    assert garment.mean() > 0.1
    np.testing.assert_allclose(np.asarray(fr.T_world_cam[0]), T, atol=1e-5)


@pytest.mark.slow  # ~145 s on a cold machine: MuJoCo Warp compiles its kernels for the CPU
def test_mjx_parity_on_a_small_towel_without_plasticity():
    pytest.importorskip("mujoco_warp")
    scene = make_scene("towel_parity")
    native = make_simulator(scene, 2, nthread=1)
    native.reset()
    v = native.vertices()
    # drop it from 5 cm, tilted, so that contact makes the motion sensitive
    tilt = v.copy()
    tilt[..., 2] += 0.05 + 0.1 * (v[..., 0] - v[..., 0].mean())
    tilt[1] += 1e-6  # world 1: the same start, 1 µm off
    native.set_vertices(tilt)
    mjx = make_simulator(scene, 1, backend="mjx")
    mjx.reset()
    mjx.set_vertices(tilt[:1])
    n = 120
    native.step(n)
    mjx.step(n)
    a, b = native.vertices()
    spread = np.linalg.norm(a - b, axis=-1).mean()
    dist = np.linalg.norm(mjx.vertices()[0] - a, axis=-1).mean()
    assert not mjx.failed.any()
    assert dist <= max(spread, 0.005), (dist, spread)


# ~40 s; a regression test of the facet-spanning template
@pytest.mark.slow
def test_a_wrinkle_along_the_mesh_rows_is_seen_and_measured():
    # crests nearly along the mesh rows (6.4°): with a contour template narrower than the 2 cm
    # facets, the creases between facets put Laplacian zero crossings next to the crest and 3 of
    # these 5 placements were missed altogether (perception halted at once)
    from envs import EpisodeConfig, setup
    from envs.starts import wrinkle_draws
    from jaxcloth.geometry import perceive_batch

    cfg = EpisodeConfig(start="single_wrinkle", wrinkle=(math.radians(6.43), 0.03, 0.08))
    sim, sensor, _, params = setup(cfg, 5, 2)
    a, h, w, c = wrinkle_draws(cfg, range(5), sim.scene)
    single_wrinkle(sim, a, h, w, center=c)
    crest = max_wrinkle_height(sim.scene, sim.vertices())
    f = perceive_batch(sensor.frames(sim, keys=np.arange(5), frame_index=0), params)
    sensor.close()
    wr = jax.tree.map(np.asarray, f.wrinkles)
    assert not np.asarray(f.halt).any()
    np.testing.assert_array_equal(wr.valid.sum(1), 1)
    # the contours are the profile's inflections: half the crest height, half its footprint
    # (the settled ridge is no exact raised cosine: within 40 %)
    np.testing.assert_allclose(wr.height[:, 0], crest / 2, rtol=0.4)
    np.testing.assert_allclose(wr.width[:, 0], w / 2, rtol=0.4)
    assert np.all(np.abs(np.degrees(wr.direction[:, 0]) + 6.43) <= 5.0)  # image y = world -y


# ------------------------------------------------------------------ the Xtion model and its sources
def _plane_depth(z, tilt=0.0, size=(480, 640), f=580.0):
    """Ideal depth of a plane at ``z`` m on the optical axis, tilted by ``tilt`` rad about the
    camera's x axis, seen by a pinhole of focal ``f`` px."""
    h, w = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    ry = (v - (h - 1) / 2) / f
    # plane through (0, 0, z) with normal (0, sin t, -cos t)... depth t along the ray (x, y, 1)
    n = np.array([0.0, np.sin(tilt), np.cos(tilt)])
    return z * n[2] / (n[1] * ry + n[2])


@pytest.mark.parametrize("distance", [0.8, 1.0, 1.5])
def test_xtion_noise_on_a_flat_plane_matches_its_formula(distance):
    from envs.sensors import sensor_model

    cfg = XtionConfig(random_dropout=0.0)
    z = np.full((480, 640), distance)
    depth, ok = sensor_model(z, cfg, np.random.default_rng(7))
    assert ok.mean() > 0.99
    measured = (depth[ok] - distance).std()
    expected = float(cfg.axial_sigma(distance))  # Nguyen et al. 2012 at normal incidence
    assert measured == pytest.approx(expected, rel=0.10), (measured, expected)
    # the published figures: 1.5 mm at 0.8 m, 1.9 mm at 1 m, 3.5 mm at 1.5 m
    assert expected == pytest.approx({0.8: 0.0015, 1.0: 0.00188, 1.5: 0.0035}[distance], rel=0.02)
    # quantised: neighbouring levels of z² / (f b) / 8
    r = depth[ok] / float(cfg.step(distance))
    assert np.abs(r - np.round(r)).max() < 0.05
    # out of the working range: no depth
    assert not sensor_model(np.full((8, 8), 0.6), cfg, np.random.default_rng(0))[1].any()


def test_xtion_incidence_lateral_noise_and_projector_shadow():
    from envs.sensors import incidence, projector_shadow, sensor_model

    K = np.array([[580.0, 0, 319.5], [0, 580.0, 239.5], [0, 0, 1]])
    tilted = _plane_depth(1.0, np.deg2rad(40.0))
    theta = incidence(tilted, K)
    # the ray through the image centre meets the 40°-tilted plane at 40°
    assert np.rad2deg(theta[240, 320]) == pytest.approx(40.0, abs=0.5)
    cfg = XtionConfig()
    assert cfg.axial_sigma(1.0, np.deg2rad(40.0)) > cfg.axial_sigma(1.0, 0.0)
    assert float(cfg.lateral_sigma_px(0.0)) == pytest.approx(0.8)
    # a 10 cm block on a table 1 m away: the projector (7.5 cm to the camera's +x) leaves a band
    # left of the block's left edge unlit, f b (1/z_block − 1/z_table) px wide
    z = np.full((60, 200), 1.0)
    z[:, 100:150] = 0.9
    sh = projector_shadow(z, K, 0.075)
    width = 580 * 0.075 * (1 / 0.9 - 1 / 1.0)  # 4.8 px
    cols = np.nonzero(sh[30])[0]
    assert cols.max() == 99 and len(cols) == pytest.approx(width, abs=1.0)
    assert not sh[:, 100:].any()  # the block's top and the table to its right are lit
    still = XtionConfig(lateral_px=0.0, lateral_angle_px=0.0, random_dropout=0.0, edge_dropout=0.0)
    depth, ok = sensor_model(z, still, np.random.default_rng(1), K)
    assert not ok[:, 96:100].any() and ok[:, 60:90].all()
    # lateral noise moves the block's edges by about 0.8 px
    moved = sensor_model(z, XtionConfig(shadow=False, edge_dropout=0.0), np.random.default_rng(2), K)[0]
    edge = (moved[:, 99:102] < 0.95).mean(0)
    assert 0.05 < edge[0] < 0.5 and 0.5 < edge[1] < 0.95


def test_a_wrinkled_start_is_spread_and_the_same_in_any_batch():
    """The ``wrinkled`` start redraws the pushes that fold the cloth: every start stays under the
    fold threshold, is still wrinkled, and a seed's start does not depend on its batch (the
    redraws run on subsets of the worlds)."""
    from envs import flatness_measures, highly_wrinkled
    from envs.flatness import FLAT_FOLD_DEFICIT

    scene = make_scene("towel_crumpled", resolution=13)
    grid = CoverageGrid(scene)
    sim = make_simulator(scene, 3, nthread=1)
    highly_wrinkled(sim, seeds=[3, 4, 5], max_fold=FLAT_FOLD_DEFICIT)
    m = flatness_measures(grid, sim.vertices())
    assert np.all(m["fold_deficit"] <= FLAT_FOLD_DEFICIT), m["fold_deficit"]
    assert np.all(m["wrinkle_deficit"] > 0.01), m["wrinkle_deficit"]
    alone = make_simulator(scene, 1, nthread=1)
    highly_wrinkled(alone, seeds=[5], max_fold=FLAT_FOLD_DEFICIT)
    np.testing.assert_array_equal(alone.vertices()[0], sim.vertices()[2])
    # the same moves without redraws fold seeds 3 and 5 (fold deficit 0.049, 0.017)
    highly_wrinkled(sim, seeds=[3, 4, 5])
    assert (flatness_measures(grid, sim.vertices())["fold_deficit"] > FLAT_FOLD_DEFICIT).sum() >= 1
