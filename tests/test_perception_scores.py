"""Perception scores against a truth (envs.perception_scores): matching, recall, precision and the
pull errors, on hand-made cases whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from envs.perception_scores import summarise

TRUTH = dict(
    ends=np.array([[-0.05, 0.0], [0.05, 0.0]]), direction=0.0, height=0.01, width=0.05, excess=0.004,
    pull_excess=0.01,
)  # fmt: skip


def _found(x, direction, pull, excess=0.005):
    return dict(
        xy=np.array([x, 0.001]), direction=direction, height=0.012, width=0.045, excess=excess, pull=pull
    )


def test_a_match_its_errors_and_the_signed_pull_ratio():
    # one truth found (pull 1.5 e, G − E 1.25 of the profile's), one found wrinkle far away
    s = summarise([([TRUTH], [_found(0.0, 0.02, 0.015), _found(0.5, 0.0, 0.01)])])
    assert s["recall"] == 1.0 and s["precision"] == 0.5
    assert s["pull_rel_median"] == pytest.approx(0.5)
    assert s["pull_ratio_median"] == pytest.approx(1.5)
    assert s["ge_rel_median"] == pytest.approx(0.25)
    assert s["height_mm_median"] == pytest.approx(2.0) and s["width_mm_median"] == pytest.approx(5.0)
    assert s["direction_deg_median"] == pytest.approx(np.degrees(0.02))


def test_a_short_pull_reads_below_one_and_a_wrong_direction_is_no_match():
    s = summarise([([TRUTH], [_found(0.0, 0.0, 0.005)])])
    assert s["pull_ratio_median"] == pytest.approx(0.5) and s["pull_rel_median"] == pytest.approx(0.5)
    miss = summarise([([TRUTH], [_found(0.0, np.pi / 2, 0.01)])])
    assert miss["recall"] == 0.0 and miss["precision"] == 0.0 and miss["pull_ratio_median"] is None
