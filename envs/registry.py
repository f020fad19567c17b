"""Registry of named cloth scenes, each with a ``default_config()`` (the playground pattern).

    from envs import make_scene, SCENES
    scene = make_scene("towel")                        # default configuration
    scene = make_scene("towel_crumpled", resolution=15)  # with overrides

Every entry returns a fresh :class:`~envs.scene.SceneConfig`; nothing shared is mutated.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from envs.scene import Scene, SceneConfig, build_scene

__all__ = ["SCENES", "register", "default_config", "make_scene", "perception_params"]

SCENES: dict[str, Callable[[], SceneConfig]] = {}


def register(name: str):
    """Decorator: register a ``default_config`` function under ``name``."""

    def deco(fn: Callable[[], SceneConfig]):
        if name in SCENES:
            raise ValueError(f"scene {name!r} is already registered")
        SCENES[name] = fn
        return fn

    return deco


def default_config(name: str) -> SceneConfig:
    """The default configuration of scene ``name``."""
    try:
        return SCENES[name]()
    except KeyError:
        raise ValueError(f"unknown scene {name!r}; registered: {sorted(SCENES)}") from None


def make_scene(name: str, **overrides) -> Scene:
    """Build scene ``name`` with its default configuration and ``overrides``."""
    return build_scene(dataclasses.replace(default_config(name), **overrides))


for _g in ("towel", "tshirt", "shorts", "shirt", "sweater", "jeans", "jacket"):
    register(_g)(lambda g=_g: SceneConfig(garment=g))
    # crumpled starts need cloth-cloth contact (DESIGN §3)
    register(f"{_g}_crumpled")(lambda g=_g: SceneConfig(garment=g, selfcollide="auto"))


@register("towel_parity")
def _towel_parity() -> SceneConfig:
    """A small towel without plasticity, for MJX-versus-native parity (MJX ignores plasticity)."""
    return SceneConfig(garment="towel", resolution=7, plasticity=False)


def perception_params(scene: Scene, sensor: str = "ideal", **overrides):
    """:class:`~jaxcloth.geometry.PerceptionParams` suited to a scene and its sensor.

    The rendered cloth is a triangle mesh: its curvature lives on the edges, so the smoothing
    scale must span the facets (0.6 × the mesh spacing); a noisy Xtion needs more (the noise-based
    rule of :func:`jaxcloth.io.suggest_sigma` for its noise, about 15 mm), and so does the stereo
    head. The head's depth also moves by a few millimetres between neighbouring pixels (one
    pixel of disparity is 12 mm at 2 m, and the matcher's sub-pixel noise is 0.1–0.2 px), so
    the height map's orthographic resampling does not settle to its 2 mm tolerance in whole
    bands of cells, which then count as unmeasured: on a single 3 cm wrinkle 59 % of the grid
    was measured, and perception found no wrinkle at −45° or 19° (σ = 12 mm; at 0° one of
    1.8 mm) nor at −45°, −6°, 19° or 45° (σ = 20 mm); with a 1 cm tolerance and σ = 15 mm, 76 %
    and one wrinkle at each of these angles (1.0 cm triplet height; 1.2 cm with ideal depth).
    The table plane is known in simulation and given.

    The contours' Laplacian needs the same facet-spanning scale: with the default 16-pixel
    template (σ = 2 px, 3.5 mm on the sim's 1.7 mm grid) the creases between the 2 cm facets
    put Laplacian zero crossings within millimetres of a crest, the triplet walks stop there,
    and a 3 cm wrinkle running along the mesh rows was measured from a few lopsided triplets or
    missed (halting at once). With ``spacing`` given (the grid, m) the template is
    ``4 σ / spacing`` pixels wide (its Gaussian σ is half the smoothing σ, 0.3 × the mesh
    spacing), unless ``contour_window`` is given too. Measured (ideal depth, 25 × 25 towel):
    half the smoothing σ finds every wrinkle along the mesh rows; the full σ moves the contours
    of small residual wrinkles outwards and keeps crumpled towels from ever halting flat
    (12 % of 16 in 12 iterations, against 69 % at half).

    ``coeff_spring`` is 2.2, twice the paper's 1.10. The pull distance is the excess length
    G − E between the two wrinkle contours, which are the inflection lines; on a cosine
    profile (the sim's placed wrinkles, and the shape a buckled cloth takes) they bound exactly
    half of the profile's excess length (the slope² of a cosine has equal mass on each quarter
    period), so the paper's coefficient pulls out about half a wrinkle. Measured (25 × 25 towel,
    ideal depth, dual arm): single wrinkles at the benchmark's 8 angles × 5, RNI 2.02 ± 0.57 at
    1.10 (12 % at RNI 1) and 1.00 ± 0 at 2.2 (all); 16 crumpled towels (cap 12): RNI 10.0, 50 %
    halted flat, coverage 0.804 → 0.944 at 1.10; 8.19, 88 %, 0.978 at 2.2; 6.06, 94 %, 0.987 at
    3.0. The paper's value stays the default of :class:`PerceptionParams` (real depth maps,
    whose noise lengthens the measured geodesic); sweep it for other garments or sensors.
    """
    from jaxcloth.geometry import PerceptionParams

    sigma = 0.6 * scene.mesh.spacing
    if sensor in ("xtion", "stereo"):
        sigma = max(sigma, 0.015)
    kw = dict(sigma=round(sigma, 4), plane=(0.0, 0.0, 1.0, -scene.table_z), coeff_spring=2.2)
    if sensor == "stereo":
        kw["resample_tolerance"] = 0.01
    spacing = overrides.get("spacing")
    if spacing is not None:
        cell = float(np.min(np.atleast_1d(spacing)))
        kw["contour_window"] = max(16, int(round(4 * sigma / cell)))
    kw.update(overrides)
    return PerceptionParams(**kw)
