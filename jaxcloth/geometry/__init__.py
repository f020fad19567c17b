"""Depth-map perception kernels: height maps, curvatures, shape types, ridges, wrinkle contours.

Every kernel is a pure function of one ``(H, W)`` map (rows ``y`` down, columns ``x`` right),
heights in metres positive towards the camera, spacing in metres per pixel; batch with
``jax.vmap``, compile with ``jax.jit``. Missing pixels are handled by validity masks.
"""

from jaxcloth.geometry.curvature import SurfaceCurvatures, surface_curvatures
from jaxcloth.geometry.filters import fill_invalid, gaussian_derivatives, gaussian_kernels
from jaxcloth.geometry.frame import DepthFrame, HeightMap, back_project, intrinsics_matrix
from jaxcloth.geometry.plane import fit_table_plane, table_plane
from jaxcloth.geometry.resample import default_grid_spacing, grid_spacing, height_map
from jaxcloth.geometry.shape_index import (
    SHAPE_TYPES,
    curvedness,
    majority_filter,
    shape_index,
    shape_types,
)
from jaxcloth.geometry.smoothing import bspline_surface
from jaxcloth.geometry.topology import laplacian, ridges, wrinkle_contours

__all__ = [
    "DepthFrame",
    "HeightMap",
    "SHAPE_TYPES",
    "SurfaceCurvatures",
    "back_project",
    "bspline_surface",
    "curvedness",
    "default_grid_spacing",
    "fill_invalid",
    "fit_table_plane",
    "gaussian_derivatives",
    "gaussian_kernels",
    "height_map",
    "intrinsics_matrix",
    "laplacian",
    "majority_filter",
    "ridges",
    "shape_index",
    "shape_types",
    "surface_curvatures",
    "wrinkle_contours",
]

from jaxcloth.geometry.garment import (  # noqa: E402
    GarmentMask,
    garment_mask,
    garment_threshold,
    height_noise,
    label_components,
    mask_extent,
)
from jaxcloth.geometry.grasp_candidates import GraspCandidates, grasp_candidates  # noqa: E402
from jaxcloth.geometry.image_mask import grid_mask_in_image, image_mask_on_grid  # noqa: E402
from jaxcloth.geometry.noise import (  # noqa: E402
    auto_sigma,
    crease_kernel,
    crease_sigma,
    estimate_noise,
    noise_kernel,
    sigma_for_noise,
    suggest_sigma,
)
from jaxcloth.geometry.params import AUTO_SIGMA_MAX, DEFAULT_SIGMA_MAX, RecompileWarning  # noqa: E402
from jaxcloth.geometry.pipeline import (  # noqa: E402
    Features,
    PerceptionParams,
    Wrinkles,
    compiled_count,
    perceive,
    perceive_batch,
    sigma_ladder,
    spacing_ladder,
)
from jaxcloth.geometry.triplets import Triplets, cross_section_length, match_triplets  # noqa: E402

__all__ += [
    "Features",
    "GarmentMask",
    "garment_mask",
    "garment_threshold",
    "height_noise",
    "label_components",
    "mask_extent",
    "image_mask_on_grid",
    "grid_mask_in_image",
    "GraspCandidates",
    "PerceptionParams",
    "Triplets",
    "Wrinkles",
    "cross_section_length",
    "grasp_candidates",
    "match_triplets",
    "perceive",
    "perceive_batch",
    "compiled_count",
    "grid_spacing",
    "sigma_ladder",
    "spacing_ladder",
    "table_plane",
    "estimate_noise",
    "noise_kernel",
    "crease_kernel",
    "crease_sigma",
    "sigma_for_noise",
    "suggest_sigma",
    "auto_sigma",
    "AUTO_SIGMA_MAX",
    "DEFAULT_SIGMA_MAX",
    "RecompileWarning",
]
