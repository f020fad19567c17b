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

from envs.garments import GARMENTS
from envs.scene import Scene, SceneConfig, build_scene

__all__ = ["SCENES", "register", "default_config", "make_scene", "perception_params", "occlusion_shadow"]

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


for _g in GARMENTS:
    register(_g)(lambda g=_g: SceneConfig(garment=g))
    # crumpled starts need cloth-cloth contact (DESIGN §3)
    register(f"{_g}_crumpled")(lambda g=_g: SceneConfig(garment=g, selfcollide="auto"))


@register("towel_parity")
def _towel_parity() -> SceneConfig:
    """A small towel without plasticity, for MJX-versus-native parity (MJX ignores plasticity)."""
    return SceneConfig(garment="towel", resolution=7, plasticity=False)


#: the smoothing scale of a rendered mesh as a multiple of its vertex spacing: it spans the facets
FACET_SIGMA = 0.6
#: the sensors with noise (:mod:`envs.sensors`, :mod:`envs.stereo_sensor`)
NOISY_SENSORS = ("xtion", "stereo")
#: m: the least smoothing scale of a noisy sensor (the noise rule of
#: :func:`jaxcloth.geometry.suggest_sigma` on the Xtion model's and the head's depth)
NOISY_SENSOR_SIGMA = 0.015
#: m: the noisy sensors' geodesic smoothing (``PerceptionParams.geodesic_sigma``): their depth's
#: pixel noise would otherwise read as excess length
NOISY_SENSOR_GEODESIC_SIGMA = 0.0015
#: twice the paper's Coeff_spring (1.10): the contours bound half a cosine profile's excess length
SIM_COEFF_SPRING = 2.2
#: m: the stereo head's resampling tolerance (its depth moves by millimetres between pixels)
STEREO_RESAMPLE_TOLERANCE = 0.01
#: m: the crest height whose occlusion shadow a sensor's triplet walks must cross (the crests of
#: the wrinkled starts and of the placed wrinkles reach about 3 cm)
SHADOW_CREST_HEIGHT = 0.03
#: m: how far a triplet walk may climb to its cross-section's crest where a sensor's shadows
#: are longer than the default occlusion gap (``PerceptionParams.crest_climb``)
SHADOW_CREST_CLIMB = 0.003
#: the cameras each simulated sensor's depth comes from (a stereo point needs both)
SENSOR_CAMERAS = dict(ideal=("top",), xtion=("xtion",), stereo=("stereo_left", "stereo_right"))
#: cells: the paper's 16 × 16 Laplace template, the contour window's least width
CONTOUR_WINDOW_MIN = 16
#: the contour window's width in smoothing scales (its Gaussian σ half the smoothing σ)
CONTOUR_WINDOW_SIGMAS = 4


def perception_params(scene: Scene, sensor: str = "ideal", **overrides):
    """:class:`~jaxcloth.geometry.PerceptionParams` suited to a scene and its sensor.

    * ``sigma``: the rendered cloth is a triangle mesh whose curvature lives on the edges, so the
      smoothing scale spans the facets (0.6 × the mesh spacing, m); a noisy sensor (Xtion, stereo
      head) needs at least 15 mm (the noise-based rule of :func:`jaxcloth.geometry.suggest_sigma`).
    * ``resample_tolerance`` (stereo head): 1 cm. The head's depth moves by millimetres between
      neighbouring pixels (sub-pixel disparity noise), so with the 2 mm default the orthographic
      resampling leaves whole bands of cells unmeasured.
    * ``contour_window`` (with ``spacing``, the grid's m per cell, given): the contours'
      Laplacian needs the same facet-spanning scale, else the creases between facets put zero
      crossings beside a crest and the triplet walks stop there. The template is
      ``4 σ / spacing`` cells wide (its Gaussian σ half the smoothing σ), at least 16.
    * ``coeff_spring``: 2.2, twice the paper's 1.10. The pull distance is the excess length
      G − E between the two wrinkle contours, the inflection lines; on a cosine profile (the
      sim's placed wrinkles, and the shape a buckled cloth takes) they bound half of the
      profile's excess length, so the paper's coefficient pulls out about half a wrinkle. The
      paper's value stays the default of :class:`PerceptionParams` (real depth maps, whose noise
      lengthens the measured geodesic); sweep it for other garments or sensors
      (``experiments/sweep.py``; the figures are in the issue notes and the README).
    * ``geodesic_sigma`` (Xtion, stereo head): 1.5 mm. A noisy height map lengthens every surface
      path by its noise, so on the raw height these sensors' ``G − E`` across a wrinkle reads
      well above ideal depth's; on the height smoothed at 1.5 mm, far below a wrinkle's width,
      they read what ideal depth reads, and one Coeff_spring serves every sensor (the figures:
      ``experiments/bench_perception_accuracy.py --sources towel``).
    * ``occlusion_gap`` and ``crest_climb`` (the stereo head): a crest of
      :data:`SHADOW_CREST_HEIGHT` hides the cloth behind it over
      :func:`occlusion_shadow` (its height times the tangent of the sensor's line of sight from
      the vertical); where that is longer than the default gap (15 mm), the triplet walks may
      cross it, and may climb :data:`SHADOW_CREST_CLIMB` to the crest (the filled shadow skews
      the profile, so the curvature's peak lies on the visible flank).
    * ``plane``: the table plane is known in simulation and given.

    ``overrides`` (any :class:`PerceptionParams` field) win.
    """
    from jaxcloth.geometry import PerceptionParams

    sigma = FACET_SIGMA * scene.mesh.spacing
    kw = dict(plane=(0.0, 0.0, 1.0, -scene.table_z), coeff_spring=SIM_COEFF_SPRING)
    if sensor in NOISY_SENSORS:
        sigma = max(sigma, NOISY_SENSOR_SIGMA)
        kw["geodesic_sigma"] = NOISY_SENSOR_GEODESIC_SIGMA
    kw["sigma"] = round(sigma, 4)
    if sensor == "stereo":
        kw["resample_tolerance"] = STEREO_RESAMPLE_TOLERANCE
    shadow = occlusion_shadow(scene, sensor)
    if shadow > PerceptionParams().occlusion_gap:
        kw["occlusion_gap"] = round(shadow, 4)
        kw["crest_climb"] = SHADOW_CREST_CLIMB
    spacing = overrides.get("spacing")
    if spacing is not None:
        cell = float(np.min(np.atleast_1d(spacing)))
        kw["contour_window"] = max(CONTOUR_WINDOW_MIN, int(round(CONTOUR_WINDOW_SIGMAS * sigma / cell)))
    kw.update(overrides)
    return PerceptionParams(**kw)


def occlusion_shadow(scene: Scene, sensor: str, crest: float = SHADOW_CREST_HEIGHT) -> float:
    """The longest shadow (m, on the table) that a crest ``crest`` m high casts in ``sensor``'s
    view anywhere on the flat garment's footprint: ``crest · tan θ``, with ``θ`` the largest angle
    between the vertical and a line of sight from any of the sensor's cameras
    (:data:`SENSOR_CAMERAS`) to a vertex of the flat garment."""
    if sensor not in SENSOR_CAMERAS:
        raise ValueError(f"sensor must be one of {sorted(SENSOR_CAMERAS)}, got {sensor!r}")
    pts = np.asarray(scene.flat_positions, float)
    tan = 0.0
    for name in SENSOR_CAMERAS[sensor]:
        v = np.asarray(scene.model.cam(name).pos, float)[None] - pts
        tan = max(tan, float(np.max(np.hypot(v[:, 0], v[:, 1]) / v[:, 2])))
    return crest * tan
