"""MuJoCo cloth scenes of the CloPeMa dual-arm cell: garments, initial states, batched stepping,
action execution, simulated depth sensors and flattening metrics.

Off-screen rendering uses EGL unless ``MUJOCO_GL`` says otherwise (set before MuJoCo is imported).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")


from envs.batch import MjxBatch, NativeBatch, make_simulator
from envs.executor import Schedule, execute, pull_and_release
from envs.garments import GARMENTS, GarmentMesh, GarmentSpec, garment, garment_mesh
from envs.metrics import CoverageGrid, coverage, iou_with_flat, max_wrinkle_height, normalized_improvement
from envs.registry import SCENES, default_config, make_scene, perception_params, register
from envs.scene import Scene, SceneConfig, build_scene
from envs.sensors import IDEAL, DepthSensor, XtionConfig
from envs.wrinkles import flat, highly_wrinkled, single_wrinkle

__all__ = [
    "GARMENTS",
    "IDEAL",
    "SCENES",
    "CoverageGrid",
    "DepthSensor",
    "GarmentMesh",
    "GarmentSpec",
    "MjxBatch",
    "NativeBatch",
    "Scene",
    "SceneConfig",
    "Schedule",
    "XtionConfig",
    "build_scene",
    "coverage",
    "default_config",
    "execute",
    "flat",
    "garment",
    "garment_mesh",
    "highly_wrinkled",
    "iou_with_flat",
    "make_scene",
    "make_simulator",
    "max_wrinkle_height",
    "normalized_improvement",
    "perception_params",
    "pull_and_release",
    "register",
    "single_wrinkle",
]
