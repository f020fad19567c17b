"""The stereo matcher's settings (:class:`MatchParams`), shared by the driver
(:mod:`jaxcloth.stereo.matcher`) and its stages (:mod:`jaxcloth.stereo.costs`,
:mod:`jaxcloth.stereo.sgm`)."""

from __future__ import annotations

import dataclasses

__all__ = ["MatchParams", "COSTS"]

#: the matching costs :class:`MatchParams` takes
COSTS = ("census", "zncc")


@dataclasses.dataclass(frozen=True)
class MatchParams:
    """Matcher settings (pixels of the full-resolution image; all static).

    Attributes:
      max_disparity: largest horizontal disparity searched, px.
      min_disparity: smallest, px (negative for verged heads).
      max_vertical: vertical disparity searched either way, px (0 for rectified pairs).
      levels: pyramid halvings (the coarsest level is 1 / 2^levels of the image).
      cost: ``"census"`` (Hamming distance of census transforms) or ``"zncc"`` (1 − ZNCC).
      window: census window side, or ZNCC window side, px at every level (odd; census ≤ 9).
      aggregate: box over which census costs are averaged, px (odd; 1: none).
      zncc_weight: ZNCC cost scale, ``zncc_weight · (1 − ZNCC)`` (cost units of ``P1``/``P2``).
      P1: SGM penalty for a 1-px disparity step between neighbours (census: bits).
      P2: SGM penalty for a larger step (a discontinuity).
      sgm_from: the finest level whose costs SGM smooths (0: every level; slower, more accurate).
      radius: horizontal residual searched at each finer level, px of that level.
      radius_y: vertical residual searched at each finer level (0 when ``max_vertical`` is 0).
      median: median filter side between levels and after the finest (1: none; 3 or 5).
      min_texture: smallest standard deviation of the left image over a ``window`` box (image
        units) of a valid match: on a flat patch every candidate costs the same.
      lr_tolerance: largest left-right disagreement of a valid match, px.
      lr_check: run the left-right check (a second search, from the right image).
      occlusion_check: reject a match whose right pixel is also the match of a larger
        disparity (the uniqueness constraint: it is occluded), within ``lr_tolerance``; no
        second search, so about half the work of the left-right check.
      stripes: match ``stripes`` bands of rows independently (each with ``stripe_margin`` rows
        of context either side; on two threads when called eagerly, like StereoSGBM's 3WAY
        mode), and join them. SGM's vertical paths end at a band's edge, inside the margin.
      stripe_margin: rows of context either side of a band, px; None: ``2 · 2^levels`` (two
        rows of the coarsest level). The margin is matched twice (by both bands), so it costs
        time; wider margins did not change ``experiments/bench_stereo.py``'s accuracy.
      refine: Gauss-Newton steps on the images after the finest level's sub-pixel fit (0: none):
        each moves ``d`` by ``Σ (R_d − L) ∂R_d/∂x / Σ (∂R_d/∂x)²`` over a ``window`` box (``R_d``:
        the right image sampled at ``x − d``, linearly), at most half a pixel. The cost fit
        alone locks sub-pixel disparities towards whole pixels (depth in terraces); the
        images' own gradients do not.
    """

    max_disparity: int = 64
    min_disparity: int = 0
    max_vertical: int = 0
    levels: int = 2
    cost: str = "census"
    window: int = 7
    aggregate: int = 3
    zncc_weight: float = 14.0
    P1: float = 1.1
    P2: float = 13.0
    sgm_from: int = 1
    radius: int = 1
    radius_y: int = 1
    median: int = 3
    min_texture: float = 1.0
    lr_tolerance: float = 1.0
    lr_check: bool = True
    occlusion_check: bool = False
    stripes: int = 1
    stripe_margin: int | None = None
    refine: int = 0

    def __post_init__(self):
        if self.max_disparity <= self.min_disparity:
            raise ValueError(
                f"max_disparity ({self.max_disparity}) must exceed min_disparity ({self.min_disparity})"
            )
        if self.cost not in COSTS:
            raise ValueError(f"cost must be one of {COSTS}, got {self.cost!r}")
        if self.window < 3 or self.window % 2 == 0 or (self.cost == "census" and self.window > 9):
            raise ValueError(f"window must be odd, >= 3 (and <= 9 for census), got {self.window}")
        if self.aggregate < 1 or self.aggregate % 2 == 0:
            raise ValueError(f"aggregate must be odd and >= 1, got {self.aggregate}")
        if self.levels < 0 or self.radius < 1 or self.radius_y < 0 or self.max_vertical < 0:
            raise ValueError("levels >= 0, radius >= 1, radius_y >= 0 and max_vertical >= 0 are required")
        if self.median not in (1, 3, 5):
            raise ValueError(f"median must be 1, 3 or 5, got {self.median}")
        if not (0 <= self.P1 <= self.P2):
            raise ValueError(f"0 <= P1 <= P2 is required, got P1={self.P1}, P2={self.P2}")
        if self.refine < 0:
            raise ValueError(f"refine >= 0 is required, got {self.refine}")
        if self.stripes < 1 or (self.stripe_margin is not None and self.stripe_margin < 0):
            raise ValueError(
                f"stripes >= 1 and stripe_margin >= 0 are required, got {self.stripes}, {self.stripe_margin}"
            )
