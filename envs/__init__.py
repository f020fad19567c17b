"""MuJoCo cloth scenes of the CloPeMa dual-arm cell and the runner that evaluates the policy in them.

* scenes: :mod:`envs.scene` (the cell and a garment as a flex), :mod:`envs.garments`,
  :mod:`envs.registry` (named scenes), :mod:`envs.initial_states` (initial states);
* simulation and sensing: :mod:`envs.batch` (batched stepping), :mod:`envs.actuation` (running
  schedules), :mod:`envs.sensors` and :mod:`envs.stereo_sensor`, :mod:`envs.metrics`;
* the runner: :mod:`envs.config` (what an episode is), :mod:`envs.tasks` (flattening, grasp
  trials), :mod:`envs.loop`, :mod:`envs.starts` (start cache and bank), :mod:`envs.results`,
  :mod:`envs.local_executors` and :mod:`envs.ray_executor`, with :func:`run_episodes` in front.

Off-screen rendering uses EGL unless ``MUJOCO_GL`` says otherwise (set before MuJoCo is imported).
"""

import os

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

os.environ.setdefault("MUJOCO_GL", "egl")


from envs.actuation import execute, pull_and_release
from envs.batch import NativeBatch, make_simulator
from envs.config import EpisodeConfig, GraspConfig
from envs.episode import open_bank, run_episodes, summarize, task_for
from envs.flatness import (
    FLAT_EXCESS_LENGTH,
    FLAT_FOLD_DEFICIT,
    action_effects,
    flatness_measures,
    shape_deficit,
    truly_flat,
)
from envs.garments import GARMENTS, GarmentMesh, GarmentSpec, garment, garment_mesh
from envs.grasp_trials import GraspTask
from envs.initial_states import flat, highly_wrinkled, single_wrinkle
from envs.local_executors import InProcess, LocalPool
from envs.loop import Setup, setup
from envs.metrics import CoverageGrid, coverage, iou_with_flat, max_wrinkle_height, normalized_improvement
from envs.mjx_batch import MjxBatch
from envs.registry import SCENES, default_config, make_scene, perception_params, register
from envs.results import FolderBusy, Records, ResultStore, TornRecords, read_records
from envs.scene import Scene, SceneConfig, build_scene
from envs.sensors import IDEAL, DepthSensor, XtionConfig
from envs.starts import BankMismatch, DamagedBank, StartBank, StartCache, build_bank
from envs.tasks import FlattenTask, Task

__all__ = [
    "GARMENTS",
    "IDEAL",
    "SCENES",
    "BankMismatch",
    "DamagedBank",
    "CoverageGrid",
    "DepthSensor",
    "EpisodeConfig",
    "FlattenTask",
    "GarmentMesh",
    "GarmentSpec",
    "GraspConfig",
    "GraspTask",
    "InProcess",
    "LocalPool",
    "MjxBatch",
    "NativeBatch",
    "FolderBusy",
    "Records",
    "ResultStore",
    "TornRecords",
    "Scene",
    "SceneConfig",
    "Setup",
    "StartBank",
    "StartCache",
    "Task",
    "XtionConfig",
    "build_bank",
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
    "truly_flat",
    "flatness_measures",
    "shape_deficit",
    "action_effects",
    "FLAT_EXCESS_LENGTH",
    "FLAT_FOLD_DEFICIT",
    "normalized_improvement",
    "open_bank",
    "perception_params",
    "pull_and_release",
    "read_records",
    "register",
    "run_episodes",
    "setup",
    "single_wrinkle",
    "summarize",
    "task_for",
]
