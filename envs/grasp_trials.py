"""Grasp trials (:class:`GraspTask`): the paper's grasping experiment as a task of the runner
(:mod:`envs.loop`; the task protocol is :mod:`envs.tasks`)."""

from __future__ import annotations

import math

import numpy as np

from envs.config import GraspConfig
from envs.tasks import Aftercare, Decision, Task

__all__ = ["GraspTask", "LIFT_SLACK"]

#: m: a grasp succeeds when its vertex ends within this below the lift height above the table
LIFT_SLACK = 0.05


class GraspTask(Task):
    """Grasp trials (:class:`~envs.config.GraspConfig`; the protocol is in its docstring).

    Every iteration is one shot of every running trial: the policy picks a candidate with the
    shot's strategy (:func:`~jaxcloth.policy.plan_grasp`, skipping those already tried); a trial
    with none planable spends the shot without acting. The trial ends at its first success, after
    ``shots`` shots, or when its simulation goes unstable.
    """

    name = "grasp"
    config_type = GraspConfig
    csv_name = "grasping.csv"
    schema = (
        "task",
        "seed",
        "experiment",
        "garment",
        "sensor",
        "start",
        "table_contact",
        "max_shots",
        "perception",
        "config_id",
        "resolution",
        "start_from",
        "success",
        "single_shot",
        "shots",
        "strategies",
        "failed",
        "fail_reason",
        "steps",
        "wall_time_s",
    )

    def begin(self, eps, sim, worlds, grid):
        for ep in eps:
            ep.success = False
            ep.tried, ep.strategies = [], []

    def decide(self, features, eps, planner):
        import jax

        from jaxcloth.policy import grasp_schedule, plan_grasp

        cfg = self.config
        grasp = jax.tree.map(np.asarray, features.grasp)
        rows, poses, arm = [], [], []
        for w, ep in eps.items():
            g = plan_grasp(planner, jax.tree.map(lambda x, w=w: x[w], grasp), ep.it, exclude=ep.tried)
            ep.strategies.append(g.strategy)
            if g.ok:
                ep.tried.append(g.candidate)
                rows.append(w)
                poses.append(g.poses)
                arm.append(g.arm)
        rows = np.array(rows, int)
        sched = grasp_schedule(
            np.array(poses).reshape(-1, 2, 4, 4), np.array(arm, int), lift=cfg.lift, hold_steps=cfg.hang_steps
        )
        return Decision(
            ended={}, worlds=rows, schedule=sched, grasp_radius=cfg.grip_radius, info=np.array(arm)
        )

    def observe(self, sim, eps, decision, result, grid):
        cfg = self.config
        rows, arm = decision.worlds, decision.info
        back = []
        if len(rows):
            v = sim.vertices(rows)
            for r, w in enumerate(rows):
                held = result["grasped"][r, arm[r]]
                top = sim.scene.table_z + cfg.lift - LIFT_SLACK
                lifted = held and v[r, result["grasp_vertex"][r, arm[r]], 2] >= top
                if held and lifted and not sim.failed[w]:
                    eps[int(w)].success = True
                else:
                    back.append(int(w))
        ended = []
        for w, ep in eps.items():
            ep.it += 1  # a shot, taken or not (no planable candidate)
            if ep.success or sim.failed[w] or ep.it >= cfg.shots:
                ended.append(w)
        back = np.array(back, int)
        care = Aftercare(release=back, settle=back, settle_steps=cfg.settle_steps) if len(back) else None
        return ended, care

    def record(self, ep, sim, w, grid):
        rec = self._head(ep)
        success = bool(getattr(ep, "success", False))
        rec |= {
            "resolution": self.config.resolution,
            "start_from": ep.start_from,
            "success": success,
            "single_shot": bool(success and ep.it == 1),
            "shots": int(ep.it),
            "strategies": list(getattr(ep, "strategies", [])),
            "failed": bool(sim.failed[w]),
            "fail_reason": sim.fail_reason[w],
            "steps": int(sim.steps[w]),
            "wall_time_s": round(ep.wall, 3),
        }
        return rec

    @staticmethod
    def summarize(records) -> dict:
        """Single-shot success, shots per successful grasp, success within the shots."""
        records = list(records)
        if not records:
            return {}
        succ = [r["shots"] for r in records if r["success"]]
        return {
            "trials": len(records),
            "single_shot_success": float(np.mean([r["single_shot"] for r in records])),
            "shots_per_success": float(np.mean(succ)) if succ else math.nan,
            "success_within_shots": float(np.mean([r["success"] for r in records])),
            "failed": int(sum(r["failed"] for r in records)),
        }
