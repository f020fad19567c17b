"""Renders of episodes: contact sheets and videos (envs.render); they change no record."""

from __future__ import annotations

import numpy as np
import pytest

from envs import EpisodeConfig, run_episodes

# a small crumpled towel, capped at 2 actions (seed 6 takes 2 and then halts: 3 perceptions, 3 rows)
CFG = EpisodeConfig(resolution=13, max_iterations=2)


@pytest.fixture(scope="module")
def planner():
    from jaxcloth.policy import Planner

    return Planner()


@pytest.fixture(scope="module")
def rendered(tmp_path_factory, planner):
    out = tmp_path_factory.mktemp("rendered")
    recs = run_episodes(
        CFG, [6, 8], batch=2, threads=2, out_dir=out, render=1, progress=False, planner=planner
    )
    return out, recs


@pytest.mark.slow  # the rendered episodes' fixture: ~50 s on a cold compile cache
def test_a_contact_sheet_has_one_row_per_perception_of_three_panels(rendered):
    import cv2

    out, recs = rendered
    assert sorted(p.name for p in (out / "renders").iterdir()) == ["6"]  # the first seed only
    r = recs[0]
    assert r["seed"] == 6 and r["iterations"] >= 1  # an action to see (seed 6 acts: the golden records)
    sheet = cv2.imread(str(out / "renders" / "6" / "sheet.png"))
    rows = r["iterations"] + 1  # the last perception halts or meets the cap
    assert sheet.shape == (rows * (18 + 240), 3 * 320, 3)

    # the cloth moved: in the camera panels of the first and the last row the cloth (blue on the
    # brown table) covers other pixels
    def cloth(panel):
        b, r = panel[..., 0].astype(int), panel[..., 2].astype(int)
        return (b > 80) & (b > 1.5 * r)

    first, last = cloth(sheet[18 : 18 + 240, :320]), cloth(sheet[-240:, :320])
    assert first.mean() > 0.1 and last.mean() > 0.1
    moved = (first ^ last).sum() / (first | last).sum()
    assert moved > 0.05, moved
    # and each row's panels are pictures, not blanks
    for k in range(rows):
        top = k * (18 + 240) + 18
        for j in range(3):
            assert sheet[top : top + 240, 320 * j : 320 * (j + 1)].std() > 10


@pytest.mark.slow  # the rendered episodes' fixture: ~50 s on a cold compile cache
def test_the_video_opens_and_has_a_frame_per_move_settle_start_and_end(rendered):
    from envs.render import video_frames
    from jaxcloth.policy import flattening_schedule

    out, recs = rendered
    # frames: the start, every waypoint the gripper moves to, every settle, the end
    moves = int((flattening_schedule(np.zeros((1, 2, 7, 4, 4)), np.ones((1, 2), bool), speed=0.5,
                                     lift_time=0.1).durations[0] > 0).sum())  # fmt: skip
    expected = 1 + recs[0]["iterations"] * (moves + 1) + 1
    assert video_frames(out / "renders" / "6" / "episode.mp4") == expected


@pytest.mark.slow  # the rendered episodes' fixture: ~50 s on a cold compile cache
def test_rendering_changes_no_record(rendered, planner):
    out, recs = rendered
    plain = run_episodes(CFG, [6, 8], batch=2, threads=2, progress=False, planner=planner)
    strip = lambda rs: [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rs]  # noqa: E731
    assert strip(recs) == strip(plain)


def test_render_needs_an_output_folder_and_a_count():
    with pytest.raises(ValueError, match="render needs out_dir"):
        run_episodes(CFG, [5], render=1, progress=False)
    with pytest.raises(ValueError, match="render must be an int"):
        run_episodes(CFG, [5], render=-1, progress=False)


@pytest.mark.slow  # ~40 s: a perception compile per sensor
def test_the_sensor_sheet_shows_one_state_to_each_sensor(tmp_path):
    import cv2

    from envs.render import sensor_sheet

    path = sensor_sheet(CFG, 6, tmp_path / "s.png", sensors=("ideal", "xtion"))
    img = cv2.imread(str(path))
    assert img.shape == (18 + 240, 3 * 320, 3)
    ideal, xtion = img[18:, 320:640].astype(int), img[18:, 640:].astype(int)
    # the same state, seen through another depth model: alike, not equal
    assert 0 < np.abs(ideal - xtion).mean() < 60
