"""The flattening and grasping policy and dual-arm planning on the CloPeMa cell."""

from jaxcloth.policy.actions import FlatteningStep, flattening_step, merge_steps, outline_step
from jaxcloth.policy.cell import CELL, HOME, CellSpec, add_cell, arm_urdf, mount_transform
from jaxcloth.policy.collisions import CollisionChecker
from jaxcloth.policy.flatten import FlattenParams, FlattenPlan, plan_flattening
from jaxcloth.policy.grasp_strategy import GraspPlan, plan_grasp, ranked_candidates, strategy_for_attempt
from jaxcloth.policy.ik import ArmIK
from jaxcloth.policy.iteration import NO_ACTION, IterationDecision, decide_iteration
from jaxcloth.policy.outline import OutlineParams, OutlinePeaks, outline_peaks, outline_plans, stalled
from jaxcloth.policy.planning import ActionPlan, Planner, PlannerParams, select_pair
from jaxcloth.policy.poses import GRIPPER_CLOSED, POSE_NAMES, PoseParams, grasp_poses, seven_poses
from jaxcloth.policy.schedule import Schedule, flattening_schedule, grasp_schedule

__all__ = [
    "CELL",
    "GRIPPER_CLOSED",
    "HOME",
    "NO_ACTION",
    "POSE_NAMES",
    "ActionPlan",
    "ArmIK",
    "CellSpec",
    "CollisionChecker",
    "FlattenParams",
    "FlattenPlan",
    "FlatteningStep",
    "GraspPlan",
    "IterationDecision",
    "OutlineParams",
    "OutlinePeaks",
    "Planner",
    "PlannerParams",
    "PoseParams",
    "Schedule",
    "add_cell",
    "arm_urdf",
    "decide_iteration",
    "flattening_schedule",
    "flattening_step",
    "grasp_poses",
    "grasp_schedule",
    "merge_steps",
    "mount_transform",
    "outline_peaks",
    "outline_plans",
    "outline_step",
    "plan_flattening",
    "plan_grasp",
    "ranked_candidates",
    "select_pair",
    "seven_poses",
    "stalled",
    "strategy_for_attempt",
]
