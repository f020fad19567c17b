"""``PerceptionParams``: every threshold of the perception, and the static bounds that size it.

Numeric thresholds (and the smoothing scale ``sigma``) are array leaves: they may be traced,
vmapped or swept without recompiling (``jax.vmap(perceive, in_axes=(None, 0))`` over a params
pytree with stacked leaves). Sizes, windows and the kernels' bound ``sigma_max`` are static
fields: changing them recompiles. :func:`sigma_ladder` and :func:`spacing_ladder` put the
static bounds on ladders, so that nearby values share one compiled function.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["PerceptionParams", "prepare", "sigma_ladder", "spacing_ladder", "SPACING_STEPS", "AUTO_SIGMA_MAX",
           "DEFAULT_SIGMA_MAX", "RecompileWarning", "warn_new_bound"]  # fmt: skip


def _static(default, doc=""):
    return dataclasses.field(default=default, metadata=dict(static=True, doc=doc))


def _leaf(default, doc=""):
    return dataclasses.field(default_factory=lambda: np.asarray(default, np.float32), metadata=dict(doc=doc))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PerceptionParams:
    """Every threshold of the perception; paper values by default (sources per field).

    Array leaves (sweepable with ``vmap``):
      plane_eps: curvedness (1/m) below which a pixel is "plane" (ours; 0.5 m⁻¹ = 2 m radius).
      min_k_max: ridge threshold on ``k_max``, 1/m (ours; keeps 0.5 cm × 10 cm wrinkles).
      ridge_along_ratio: ridge sharpness test, see :func:`ridges` (ours).
      contour_min_slope: Laplacian change across a contour, 1/m² (ours).
      link_distance: metres between segment ends to link (REFERENCE §2.5 suggests ~5 px; a
        crossing leaves a gap about one wrinkle width wide in both crests: ours 3 cm).
      link_angle: degrees of tangent disagreement when linking (REFERENCE §2.5: ~30°; ours 25°
        so that wrinkles crossing at 30° are not joined).
      bridge_distance: straight wrinkle parts up to this far apart (m) are re-linked when the
        surface between their ends stays at least 3/4 of the lower end's height: the crest
        runs on through the gap, over the dome where two crossing wrinkles add up or under a
        higher wrinkle lying across it (ours: 0.1 m; 0 turns it off).
      split_rmse: polynomial RMSE that triggers Hough splitting, metres (paper Alg. 1: 2 px of
        its stereo head, ≈0.25 mm/px at 1 m, so 0.5 mm; our ridge points are sub-pixel).
      hough_min_angle: degrees between the two Hough peaks (paper Alg. 1: 20°).
      coeff_spring: pull-distance coefficient (paper §V-B: 1.10).
      halt_distance: garment is flat when every pull distance is below this, m (paper: 0.5 cm).
      triplet_tolerance: a wrinkle's width, height and pull distance average its triplets
        within this fraction of its median width and height (ours: 0.25; the paper averages
        all, but near crossings and occlusions triplets measure another profile).
      triplet_symmetry: ... and only its symmetric triplets: the two contour points' distances
        from the ridge point differ by at most this fraction of their sum (ours: 0.1). A
        wrinkle's cross-section is symmetric about its crest (the contours are the Laplacian's
        zero crossings, unchanged by a slope); where another wrinkle runs within a width, one
        contour point lies on it and the triplet is lopsided (at a 30° crossing, most are). A
        wrinkle without any symmetric triplet averages all of them.
      mahalanobis_threshold: central-point outlier threshold (paper §V-A: 0.5).
      min_wrinkle_height: wrinkles whose mean triplet height is lower are dropped, m (ours:
        1 mm, below what the halting rule can ever act on).
      wrinkle_noise_factor: ... and so are those lower than this many times the table's
        measured height spread (the garment mask's ``noise``; ours: 3, the garment threshold's
        factor: a wrinkle must stand out of the sensor's noise).
      min_wrinkle_aspect: wrinkles shorter than this times their width are dropped (ours: 1; a
        wrinkle is elongated, and the fragments where two crests meet are not).
      garment_height: the garment mask's lowest height threshold, m (ours: 1 mm, the cloth's
        thickness on ideal depth).
      garment_noise_factor: ... and its threshold is at least this many times the table's
        measured height spread above the table's level (ours: 3).
      garment_min_area: garment components smaller than this are table, m² (ours: 20 cm²).
      garment_min_fraction: ... and so are those under this fraction of the largest (ours: 0.05).
      sigma: curvature smoothing scale, m (the Gaussian derivatives' standard deviation; ours:
        2 mm, more for noisy depth, see :func:`jaxcloth.geometry.suggest_sigma`). Clipped to
        ``sigma_max``. With ``sigma_auto`` it is the smallest scale the automatic choice may
        take.

    Static fields (recompile when changed):
      sigma_max: the largest ``sigma`` (m) the compiled kernels hold: it sizes the Gaussian
        windows (``3.5 sigma_max`` per side), so any ``sigma`` up to it runs in the same
        compiled function. None (the default): :data:`DEFAULT_SIGMA_MAX` (16 mm), so that
        every ``sigma`` of the usual range (2–16 mm) shares one compiled program; a ``sigma``
        above it gets the step of a ladder of √2 steps from 1 mm (…, 16, 22.6, 32, … mm) that
        holds it. Set at construction; a larger ``sigma`` given to :meth:`replace` or
        :meth:`sweep` moves it up the ladder, and :func:`perceive` refuses a concrete
        ``sigma`` above it. A smaller bound is faster where ``sigma`` is small (the
        windows are narrower: ``experiments/bench_sigma_bound.py`` gives the cost), and the
        windows' extra taps are the Gaussian's tail, so results move slightly with the bound;
      sigma_auto: True: the compiled perception chooses sigma itself, from the height map it
        perceives (:func:`jaxcloth.geometry.auto_sigma`: the noise and crease rules of
        :func:`~jaxcloth.geometry.suggest_sigma`), within ``[sigma, sigma_max]``;
        :attr:`Features.sigma` gives the value used. It costs no second height map and no
        recompile per frame. Turning it on raises an unset or smaller ``sigma_max`` to
        :data:`AUTO_SIGMA_MAX` (the crease rule's ceiling);
      method: ``"gaussian"`` or ``"bspline"`` (the B-spline's knots are static: with
      ``knot_spacing`` None they come from the concrete ``sigma``, which then recompiles);
      knot_spacing: B-spline knots, px (None: from sigma); penalty: P-spline λ;
      majority_window: shape-type majority filter, px (ours: 5);
      contour_window: Laplace template, px (paper: 16); its Gaussian σ is window/8 px or,
        when larger, half of ``sigma`` (with ``sigma_max``: the contours see the surface at
        the curvatures' scale);
      max_half_width: longest triplet search per side, m; step_px: search step, px;
      occlusion_gap: the longest run of unmeasured cells (an occlusion shadow behind a steep
      flank, a dropout) a triplet search may cross on the filled height, m (ours: 15 mm; 0:
      none, the paper's strict rule, which loses every wrinkle whose far flank is hidden);
      crest_climb: the longest rise a triplet search may climb from its ridge point to the
      cross-section's crest before descending, m (0, the default: every step descends, the
      paper's rule). The ridge point is where the curvature peaks, beside the highest point on
      a skewed profile (a flank hidden in an occlusion shadow and filled), and the strict rule
      then fails on that side at the first step;
      resample_tolerance: a height-map cell whose orthographic resampling still moves by more
        than this after its last iteration is unmeasured, m (ours: 2 mm; see
        :func:`~jaxcloth.geometry.height_map`; noisy depth needs more);
      geodesic_sigma: the pull distance's geodesic ``G`` runs on the height map smoothed by a
        Gaussian of this standard deviation, m (0, the default: on the filled height itself). A
        noisy height map lengthens every surface path by its noise, so ``G − E`` reads its
        noise as excess length; a scale of a millimetre or two, far below a wrinkle's width,
        removes it (:func:`envs.registry.perception_params` sets 1.5 mm for the noisy sensors);
      max_triplets, max_segments, max_wrinkles: padded sizes;
      split_depth: Hough splitting rounds (ours: 2); min_wrinkle_points: ridge points per
      wrinkle (ours: 6); min_wrinkle_triplets: averaged triplets a wrinkle needs (ours: 3; the
      fragments left where two crests meet have one or two); mahalanobis_window: px (paper:
      32); min_neighbours: triplets in it;
      normal_window: px for grasp normals; spacing: grid spacing (m, None: from the frame);
      shape: grid shape (None: the image's); plane: world table plane ``(n, d)`` as a tuple
      (None: fitted); plane_threshold: RANSAC inlier band, m; edge_margin: ridge points this
      close to the garment's outline are dropped (the outline of a flat garment is a step, not a
      wrinkle), m (ours: 6 mm); corner_radius: ridge points where the ridge tangents within
      this radius spread over more than ``link_angle`` end their segment, m (ours: 7.5 mm; see
      :func:`group_wrinkles`; 0 turns it off); garment_radius: the garment mask's opening and
      closing half-size, m (ours: 4 mm).
    """

    plane_eps: jnp.ndarray = _leaf(0.5)
    min_k_max: jnp.ndarray = _leaf(1.0)
    ridge_along_ratio: jnp.ndarray = _leaf(0.1)
    contour_min_slope: jnp.ndarray = _leaf(5.0)
    link_distance: jnp.ndarray = _leaf(0.03)
    link_angle: jnp.ndarray = _leaf(25.0)
    bridge_distance: jnp.ndarray = _leaf(0.1)
    split_rmse: jnp.ndarray = _leaf(0.0005)
    hough_min_angle: jnp.ndarray = _leaf(20.0)
    coeff_spring: jnp.ndarray = _leaf(1.10)
    halt_distance: jnp.ndarray = _leaf(0.005)
    triplet_tolerance: jnp.ndarray = _leaf(0.25)
    triplet_symmetry: jnp.ndarray = _leaf(0.1)
    mahalanobis_threshold: jnp.ndarray = _leaf(0.5)
    min_wrinkle_height: jnp.ndarray = _leaf(0.001)
    wrinkle_noise_factor: jnp.ndarray = _leaf(3.0)
    min_wrinkle_aspect: jnp.ndarray = _leaf(1.0)
    garment_height: jnp.ndarray = _leaf(0.001)
    garment_noise_factor: jnp.ndarray = _leaf(3.0)
    garment_min_area: jnp.ndarray = _leaf(0.002)
    garment_min_fraction: jnp.ndarray = _leaf(0.05)
    sigma: jnp.ndarray = _leaf(0.002)

    sigma_max: float | None = _static(None)
    sigma_auto: bool = _static(False)
    method: str = _static("gaussian")
    knot_spacing: float | None = _static(None)
    penalty: float = _static(0.0)
    majority_window: int = _static(5)
    contour_window: int = _static(16)
    max_half_width: float = _static(0.06)
    step_px: float = _static(1.0)
    occlusion_gap: float = _static(0.015)
    crest_climb: float = _static(0.0)
    resample_tolerance: float = _static(0.002)
    geodesic_sigma: float = _static(0.0)
    max_triplets: int = _static(2048)
    max_segments: int = _static(96)
    max_wrinkles: int = _static(32)
    split_depth: int = _static(2)
    min_wrinkle_points: int = _static(6)
    min_wrinkle_triplets: int = _static(3)
    mahalanobis_window: int = _static(32)
    min_neighbours: int = _static(3)
    normal_window: int = _static(7)
    spacing: float | tuple[float, float] | None = _static(None)
    shape: tuple[int, int] | None = _static(None)
    plane: tuple[float, float, float, float] | None = _static(None)
    plane_threshold: float = _static(0.01)
    edge_margin: float = _static(0.006)
    corner_radius: float = _static(0.0075)
    garment_radius: float = _static(0.004)

    def __post_init__(self):
        # numbers given for array leaves become float32 arrays (a Python float is weakly typed
        # for jit: mixing the two would compile twice). Host (NumPy) arrays: a jitted call takes
        # them as cheaply as device arrays, while making a device array is a dispatch per leaf,
        # paid by every params a camera loop builds
        for f in dataclasses.fields(self):
            x = getattr(self, f.name)
            if not f.metadata.get("static") and isinstance(x, (int, float, np.number, np.ndarray)):
                object.__setattr__(self, f.name, _host_leaf(x))
        # resolve the kernel bound from a concrete sigma (pytree unflattening passes tracers or
        # placeholders: then the bound is already set, or stays None and perceive says so)
        if self.sigma_max is None:
            bound = _default_bound(self.sigma)
            if self.sigma_auto:
                bound = AUTO_SIGMA_MAX if bound is None else max(bound, AUTO_SIGMA_MAX)
            if bound is not None:
                object.__setattr__(self, "sigma_max", bound)

    def replace(self, **changes) -> PerceptionParams:
        """A copy with some fields changed (numbers become float32 array leaves). A new ``sigma``
        above ``sigma_max`` moves ``sigma_max`` up the ladder, and turning ``sigma_auto`` on raises
        it to at least :data:`AUTO_SIGMA_MAX` (unless it is given too)."""
        leaves = {f.name for f in dataclasses.fields(self) if not f.metadata.get("static")}
        changes = {k: (_as_leaf(v) if k in leaves else v) for k, v in changes.items()}
        if "sigma_max" not in changes:
            bound = self.sigma_max
            if "sigma" in changes:
                bound = _grow_bound(bound, changes["sigma"])
            if changes.get("sigma_auto") and not self.sigma_auto:
                bound = AUTO_SIGMA_MAX if bound is None else max(bound, AUTO_SIGMA_MAX)
            changes["sigma_max"] = bound
        return dataclasses.replace(self, **changes)

    @classmethod
    def sweep_names(cls) -> tuple[str, ...]:
        """The fields that are array leaves (sweepable without recompiling)."""
        return tuple(f.name for f in dataclasses.fields(cls) if not f.metadata.get("static"))

    @classmethod
    def leaf_range(cls, name: str) -> tuple[float, float]:
        """The values an array leaf may take, ``(low, high)`` inclusive (its unit's sensible
        domain: distances 0–1 m, angles 0–90°, fractions 0–1, curvatures 0–1000 1/m, …).

        Raises ``ValueError`` naming the leaves if ``name`` is not one."""
        if name not in _LEAF_RANGES:
            raise ValueError(
                f"unknown perception parameter {name!r}; the array leaves are {', '.join(cls.sweep_names())}"
            )
        return _LEAF_RANGES[name]

    @classmethod
    def sweep(cls, base: PerceptionParams | None = None, **values) -> PerceptionParams:
        """Params whose named leaves are stacked 1-D arrays (same length) and the rest broadcast.

        ``jax.vmap(perceive, in_axes=(None, 0))(frame, PerceptionParams.sweep(coeff_spring=[1, 1.1]))``
        """
        base = base or cls()
        lengths = {len(np.atleast_1d(v)) for v in values.values()}
        if len(lengths) != 1:
            raise ValueError(f"swept values must have one common length, got {sorted(lengths)}")
        (n,) = lengths
        leaves = {f.name for f in dataclasses.fields(base) if not f.metadata.get("static")}
        unknown = set(values) - leaves
        if unknown:
            raise ValueError(f"cannot sweep {sorted(unknown)}: not array leaves of PerceptionParams")
        out = {}
        for name in leaves:
            if name in values:
                out[name] = jnp.asarray(values[name], jnp.float32).reshape(n)
            else:
                out[name] = jnp.broadcast_to(getattr(base, name), (n,))
        if "sigma" in values:
            out["sigma_max"] = _grow_bound(base.sigma_max, out["sigma"])
        return dataclasses.replace(base, **out)


def _host_leaf(x) -> np.ndarray:
    """A number or NumPy array as a float32 NumPy array (a copy, so the caller's array cannot
    change the params)."""
    return np.array(x, np.float32)


def _as_leaf(x):
    """An array leaf's value: host numbers stay on the host (:func:`_host_leaf`); JAX arrays and
    tracers become float32 JAX values."""
    if isinstance(x, (int, float, np.number, np.ndarray)):
        return _host_leaf(x)
    return jnp.asarray(x, jnp.float32)


#: the ladder of sigma_max values: 1 mm × √2^k
_SIGMA_LADDER_BASE = 0.001
#: the kernels' bound with ``sigma_auto`` (m): the crease rule's ceiling
#: (:data:`jaxcloth.geometry.noise.CREASE_SIGMA_MAX`), a step of the ladder
AUTO_SIGMA_MAX = 0.016
#: the default kernel bound (m) for any ``sigma`` up to it: one compiled program over the usual
#: range of sigma, 2–16 mm (the ideal sensor's 12.5 mm and the noisy sensors' 15 mm among them)
DEFAULT_SIGMA_MAX = AUTO_SIGMA_MAX


def sigma_ladder(sigma: float) -> float:
    """The smallest step of the ladder ``1 mm × √2^k`` (k ≥ 0) that holds ``sigma`` (m): the
    default :attr:`PerceptionParams.sigma_max` of a sigma above :data:`DEFAULT_SIGMA_MAX`."""
    sigma = float(sigma)
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a positive number of metres, got {sigma!r}")
    k = max(0, math.ceil(2 * math.log2(sigma / _SIGMA_LADDER_BASE) - 1e-4))  # float32 sigma on a step
    return round(_SIGMA_LADDER_BASE * 2 ** (k / 2), 9)


def _concrete_max(x):
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        a = np.asarray(x, np.float64)
    except (TypeError, ValueError):
        return None
    if a.size == 0 or not np.all(np.isfinite(a)):
        return None
    return float(a.max())


def _sigma_bound(sigma):
    m = _concrete_max(sigma)
    return None if m is None or m <= 0 else sigma_ladder(m)


def _default_bound(sigma):
    """The default kernel bound of a concrete ``sigma``: :data:`DEFAULT_SIGMA_MAX`, or the
    ladder step above a larger sigma (None for a traced one)."""
    bound = _sigma_bound(sigma)
    return None if bound is None else max(bound, DEFAULT_SIGMA_MAX)


def _grow_bound(current, sigma):
    new = _default_bound(sigma) if current is None else _sigma_bound(sigma)
    if current is None or (new is not None and new > current):
        return new
    return current


# the domain of each array leaf (module: PerceptionParams.leaf_range)
_LEAF_RANGES = {
    "plane_eps": (0.0, 100.0),  # 1/m
    "min_k_max": (0.0, 1000.0),  # 1/m
    "ridge_along_ratio": (0.0, 1.0),
    "contour_min_slope": (0.0, 1e4),  # 1/m²
    "link_distance": (0.0, 1.0),  # m
    "link_angle": (0.0, 90.0),  # degrees
    "bridge_distance": (0.0, 1.0),  # m
    "split_rmse": (0.0, 0.1),  # m
    "hough_min_angle": (0.0, 90.0),  # degrees
    "coeff_spring": (0.0, 10.0),
    "halt_distance": (0.0, 0.5),  # m
    "triplet_tolerance": (0.0, 1.0),
    "triplet_symmetry": (0.0, 1.0),
    "mahalanobis_threshold": (0.0, 100.0),
    "min_wrinkle_height": (0.0, 0.2),  # m
    "wrinkle_noise_factor": (0.0, 100.0),
    "min_wrinkle_aspect": (0.0, 100.0),
    "garment_height": (0.0, 0.2),  # m
    "garment_noise_factor": (0.0, 100.0),
    "garment_min_area": (0.0, 10.0),  # m²
    "garment_min_fraction": (0.0, 1.0),
    "sigma": (1e-4, 0.1),  # m
}


#: steps per octave of the grid-spacing ladder (2^(1/8): 9 % apart)
SPACING_STEPS = 8


def spacing_ladder(spacing: float) -> float:
    """The grid spacing (m) :func:`perceive` uses for a frame whose pixels cover ``spacing`` m
    at the table: the next step up of the ladder ``1 mm × 2^(k/8)``, so that frames from one camera
    at table distances within a step (9 %) share one compiled function (the grid is then up to
    9 % coarser than the pixels). Up, never down: the grid has the image's shape, so a finer
    grid would crop the image's border."""
    spacing = float(spacing)
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"grid spacing must be a positive number of metres, got {spacing!r}")
    k = math.ceil(SPACING_STEPS * math.log2(spacing / 1e-3) - 0.01)  # within 0.1 % counts as on it
    return float(1e-3 * 2.0 ** (k / SPACING_STEPS))


def prepare(params: PerceptionParams, spacing) -> PerceptionParams:
    """``params`` ready for a compiled perception on a grid of ``spacing`` (m): the static
    bounds checked against concrete leaves (a clear error before any work) and the B-spline's
    knots fixed from a concrete sigma."""
    if params.sigma_max is None:
        raise ValueError(
            "params.sigma_max is unset and sigma is traced: give PerceptionParams(sigma_max=...) "
            "(metres, the largest sigma to be used)"
        )
    sigma = _concrete_max(params.sigma)
    if sigma is not None:
        lo, hi = _LEAF_RANGES["sigma"]
        if not (lo <= sigma <= hi):
            raise ValueError(f"sigma {sigma!r} m is outside [{lo}, {hi}] m (metres, not millimetres?)")
        if sigma > params.sigma_max * (1 + 1e-6):
            raise ValueError(
                f"sigma {sigma!r} m exceeds sigma_max {params.sigma_max!r} m: the compiled kernels "
                "hold at most sigma_max (use params.replace(sigma=...), which raises the bound)"
            )
    for name in ("geodesic_sigma", "crest_climb"):
        g = getattr(params, name)
        if not (isinstance(g, (int, float)) and np.isfinite(g) and 0.0 <= g <= 0.1):
            raise ValueError(f"{name} must be 0 or a positive number of metres up to 0.1, got {g!r}")
    if params.method == "bspline" and params.knot_spacing is None:
        if params.sigma_auto:
            raise ValueError("method='bspline' with sigma_auto needs a static knot_spacing (pixels)")
        if sigma is None:
            raise ValueError("method='bspline' with a traced sigma needs a static knot_spacing (pixels)")
        d = float(np.min(np.atleast_1d(spacing)))
        params = dataclasses.replace(params, knot_spacing=max(2.0, 2.0 * sigma / d))
    return params


class RecompileWarning(UserWarning):
    """A perception call compiles another program where one could have served: the frames'
    shape and grid spacing already have a compiled perception, with another kernel bound."""


#: the kernel bounds ``sigma_max`` (m) each ``(frame shape, grid spacing)`` was perceived with
_BOUNDS: dict[tuple, set] = {}


def warn_new_bound(shape, spacing, sigma_max: float) -> None:
    """Warn (:class:`RecompileWarning`, once per new bound) when frames of ``shape`` on a grid of
    ``spacing`` (m) that were perceived with another ``sigma_max`` now need one more: a new
    compiled program (tens of seconds on a CPU). A sweep over sigma that gives
    ``PerceptionParams(sigma_max=...)`` its largest sigma compiles once."""
    key = (tuple(int(n) for n in shape), spacing)
    seen = _BOUNDS.setdefault(key, set())
    if sigma_max in seen:
        return
    if seen:
        warnings.warn(
            f"perceive compiles another program for {key[0][0]} x {key[0][1]} frames: kernels for sigma up "
            f"to {sigma_max:g} m (this process also has {', '.join(f'{b:g}' for b in sorted(seen))} m); "
            "give PerceptionParams(sigma_max=...) the largest sigma you will use to share one (unset, "
            f"it is {DEFAULT_SIGMA_MAX:g} m for any sigma up to that)",
            RecompileWarning,
            stacklevel=3,
        )
    seen.add(sigma_max)
