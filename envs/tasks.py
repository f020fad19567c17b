"""Tasks: what the runner (:mod:`envs.loop`) runs in its world slots.

A task supplies what differs between experiments; the runner does the rest (slots and batching,
sensing, the batched perception call, executing schedules, records and resume). Per episode:

* its **start**: :meth:`Task.start_key` (what the start depends on: a cache or bank looks it
  up by this and the seed) and :meth:`Task.simulate_starts`;
* :meth:`Task.begin`: its bookkeeping once the start is in place;
* every iteration, after the runner has sensed and perceived every running world,
  :meth:`Task.decide`: which episodes end now and the :class:`~jaxcloth.policy.Schedule` of the
  others (the decisions are the policy's, :mod:`jaxcloth.policy`); the runner executes it;
* :meth:`Task.observe`: what the executed actions did (metrics, success), which episodes end,
  and what the executor must still do before the next sensing (:class:`Aftercare`);
* :meth:`Task.record`: the episode's record, whose fields are the task's ``schema``; and
  :meth:`Task.summarize` over records.

:class:`FlattenTask` is the paper's flattening loop (its five experiments configure it);
:class:`~envs.grasp_trials.GraspTask` its grasp trials. A task's episode depends only on its seed and
config, so a record does not depend on the batch, the slot, the executor or where its start came from.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from envs.config import EpisodeConfig
from envs.flatness import (
    FLAT_FOLD_DEFICIT,
    FLAWS,
    MEASURES,
    action_effects,
    flatness_measures,
    flaw,
    shape_deficit,
    truly_flat,
)
from envs.metrics import coverage, iou_with_flat, max_wrinkle_height, normalized_improvement
from envs.starts import simulate_starts

__all__ = ["Task", "FlattenTask", "Decision", "Aftercare", "Episode", "COVERAGE_FLAT"]

#: the coverage that counts as flat in the learning literature (Seita et al. 2020; REFERENCE §5):
#: ``actions_to_092`` is the first action that reaches it
COVERAGE_FLAT = 0.92


class Episode:
    """One running episode in a world slot: its job and what its task keeps of it.

    Attributes:
      index: the job's index in its run; seed, value: the job (value: the swept value or None).
      start_from: ``"bank"`` (restored from a bank of starts) or ``"simulated"`` (made in this
        run; a start cache only saves making it twice).
      it: iterations so far (the sensor's frame index).
      reason, note: why it ended (``""`` while running) and a detail for failures.
      wall: its share of the run's wall time, s.
    """

    def __init__(self, index: int, seed: int, value, start_from: str):
        self.index, self.seed, self.value = int(index), int(seed), value
        self.start_from = start_from
        self.it = 0
        self.reason = ""
        self.note = ""
        self.wall = 0.0


@dataclasses.dataclass
class Decision:
    """A task's decision for one iteration.

    Attributes:
      ended: world → ``(reason, note)`` of the episodes that end now, without acting.
      worlds: ``(k,)`` the worlds that act, ascending; schedule: their :class:`Schedule`.
      settle_steps, settle_speed: settling after the schedule (see ``sim.settle``).
      grasp_radius: how far a gripper reaches for the nearest vertex when it closes, m.
      info: what :meth:`Task.observe` needs of the decision.
    """

    ended: dict
    worlds: np.ndarray
    schedule: object = None
    settle_steps: int = 0
    settle_speed: float = 0.05
    grasp_radius: float = 0.03
    info: object = None


@dataclasses.dataclass
class Aftercare:
    """What the executor does after an iteration's actions, before the next sensing: open both
    grippers in ``release`` and let ``settle`` settle for up to ``settle_steps``."""

    release: np.ndarray
    settle: np.ndarray
    settle_steps: int = 0


class Task:
    """The interface the runner drives (module docstring). Subclasses set ``name`` (records
    carry it as ``task``), ``schema`` (every field a record may have, in CSV order) and
    ``csv_name``, and implement the methods."""

    name: str = ""
    schema: tuple[str, ...] = ()
    csv_name: str = "episodes.csv"
    #: an :class:`envs.render.EpisodeRenders` that the loop shows chosen episodes to, or None
    watch = None

    #: the config class this task runs (None: any)
    config_type: type | None = None

    def __init__(self, config):
        if self.config_type is not None and not isinstance(config, self.config_type):
            raise TypeError(
                f"{type(self).__name__} needs a {self.config_type.__name__}, got {type(config).__name__}"
            )
        self.config = config

    def key(self) -> dict:
        """The fields a record of this task's config matches (resume, filtering)."""
        return {"task": self.name, **self.config.key()}

    def start_key(self) -> tuple:
        return self.config.start_key()

    def simulate_starts(self, sim, slots, seeds) -> None:
        simulate_starts(self.config, sim, slots, seeds)

    def begin(self, eps: list[Episode], sim, worlds, grid) -> None:
        """Bookkeeping of new episodes whose starts are in the worlds ``worlds``."""

    def decide(self, features, eps: dict, planner) -> Decision:
        """The iteration's decision for the running episodes ``eps`` (world → episode), from
        the batched features (row = world)."""
        raise NotImplementedError

    def observe(self, sim, eps: dict, decision: Decision, result: dict | None, grid):
        """After the decision's schedule ran (``result`` from :func:`envs.actuation.execute`, or
        None if nothing acted): ``(worlds that end, Aftercare or None)``."""
        raise NotImplementedError

    def record(self, ep: Episode, sim, w: int, grid) -> dict:
        raise NotImplementedError

    @staticmethod
    def summarize(records) -> dict:
        raise NotImplementedError

    def _head(self, ep: Episode) -> dict:
        """The fields every record starts with: the task, the seed, the config's key."""
        return {"task": self.name, "seed": int(ep.seed), **self.config.key()}


# ---------------------------------------------------------------------------------- flattening
class FlattenTask(Task):
    """Closed-loop flattening (:class:`~envs.config.EpisodeConfig`).

    Every iteration, for every running world, :func:`~jaxcloth.policy.decide_iteration` decides:
    perception halts (``flat``), the iteration cap is reached (``cap``), or
    :func:`~jaxcloth.policy.flattening_step` plans an action (the largest wrinkle, its other side,
    then the next ones; none planable: ``failed``, the state would never change again), which is
    executed with a settle; with ``outline_pulls`` a raised edge is pulled first where perception
    halts, where the wrinkle pulls have stalled (the task keeps each episode's history of the
    largest perceived pull) and where no wrinkle pull is planable. The episode also ends
    ``failed`` when its simulation goes unstable. RNI, the paper's "required number of
    iterations", is the number of flattening actions executed until the halt.

    After every action the record takes, from the simulator's mesh: coverage, normalized
    improvement, the highest vertex (``max_wrinkle_height``) and the true flatness measures of
    :mod:`envs.flatness` (:data:`~envs.flatness.MEASURES`: ``wrinkle_deficit``, ``fold_deficit``,
    ``strain_deficit``, ``max_excess_length``, ``max_inner_excess_length``, ``off_table_share``;
    lists aligned with ``coverage``, the value after action 1, 2, …; the start's in ``initial_*``,
    the end's in ``final_*``), and each action's change in the wrinkle + fold deficit
    (``deficit_change``) and its effect (``action_effects``: ``"flatter"``, ``"unchanged"`` or
    ``"worse"``, by :data:`~envs.flatness.EFFECT_TOLERANCE`). ``rni_true`` is the number of actions
    until the cloth was first truly flat (:func:`envs.flatness.truly_flat`; 0 for a flat start),
    whatever perception decided, empty if it never was; ``final_flaw`` what keeps the cloth from
    being truly flat at the end (:func:`envs.flatness.flaw`); ``final_truly_flat`` whether it is at the
    end; a ``flat`` halt on cloth that is not truly flat is a ``premature_halt``. ``folded_start``:
    the start's fold deficit is above :data:`~envs.flatness.FLAT_FOLD_DEFICIT`. These compare
    sensors and settings without depending on their own halting decisions.
    """

    name = "flatten"
    config_type = EpisodeConfig
    csv_name = "episodes.csv"
    schema = (
        "task",
        "seed",
        "garment",
        "sensor",
        "arms",
        "outline_pulls",
        "start",
        "table_contact",
        "wrinkle",
        "perception",
        "sweep_param",
        "sweep_value",
        "config_id",
        "resolution",
        "max_iterations",
        "start_from",
        "rni",
        "halt_reason",
        "iterations",
        "dual_arm_iterations",
        "dual_arm_success_rate",
        "outline_pull_iterations",
        "initial_coverage",
        "final_coverage",
        "coverage",
        "normalized_improvement",
        "final_iou",
        "final_max_wrinkle_height",
        "max_wrinkle_height",
        "initial_wrinkle_deficit",
        "initial_fold_deficit",
        "initial_strain_deficit",
        "initial_max_excess_length",
        "initial_max_inner_excess_length",
        "initial_off_table_share",
        "final_wrinkle_deficit",
        "final_fold_deficit",
        "final_strain_deficit",
        "final_max_excess_length",
        "final_max_inner_excess_length",
        "final_off_table_share",
        "wrinkle_deficit",
        "fold_deficit",
        "strain_deficit",
        "max_excess_length",
        "max_inner_excess_length",
        "off_table_share",
        "deficit_change",
        "action_effects",
        "folded_start",
        "rni_true",
        "final_truly_flat",
        "final_flaw",
        "premature_halt",
        "actions_to_092",
        "steps",
        "wall_time_s",
        "fail_reason",
    )

    def begin(self, eps, sim, worlds, grid):
        v = sim.vertices(worlds)
        c0 = coverage(grid, v)
        d0 = flatness_measures(grid, v, c0)
        for i, (ep, c) in enumerate(zip(eps, c0)):
            ep.c0 = float(c)
            ep.cov, ep.ni, ep.dual, ep.height, ep.effects, ep.changes = [], [], [], [], [], []
            ep.outline = []
            ep.seen = []  # the largest perceived pull at each wrinkle pull since the last outline pull
            ep.d0 = {k: round(float(d0[k][i]), 5) for k in MEASURES}
            ep.deficits = {k: [] for k in MEASURES}
            ep.true_flat = 0 if truly_flat(ep.d0) else None  # actions until the cloth was first truly flat

    def decide(self, features, eps, planner):
        from jaxcloth.policy import decide_iteration

        cfg = self.config
        worlds = list(eps)
        choice = decide_iteration(
            features,
            planner,
            worlds,
            iterations=[eps[w].it for w in worlds],
            max_iterations=cfg.max_iterations,
            outline=cfg.outline_pulls,
            outline_made=[len(eps[w].outline) for w in worlds],
            pull_history=[eps[w].seen for w in worlds],
            arms=cfg.arms,
            alternatives=cfg.alternatives,
            speed=cfg.pull_speed,
        )
        step, ended = choice.step, choice.ended
        max_pull = np.asarray(features.max_pull)
        for w, edge in zip(step.worlds.tolist(), step.outline.tolist()):  # the stall history
            eps[w].seen = [] if edge else [*eps[w].seen, float(max_pull[w])]
        return Decision(
            ended=ended,
            worlds=step.worlds,
            schedule=step.schedule,
            settle_steps=cfg.settle_steps,
            settle_speed=cfg.settle_speed,
            info=step,
        )

    def observe(self, sim, eps, decision, result, grid):
        rows = decision.worlds
        ended = []
        if len(rows):
            v = sim.vertices(rows)
            cov = coverage(grid, v)
            height = max_wrinkle_height(sim.scene, v)
            deficits = flatness_measures(grid, v, cov)
            info = decision.info
            for i, (w, d, c, h) in enumerate(zip(rows, info.dual_success, cov, height)):
                ep = eps[int(w)]
                ep.it += 1
                if d:
                    ep.dual.append(ep.it)
                if info.outline[i]:
                    ep.outline.append(ep.it)
                ep.cov.append(round(float(c), 5))
                ep.height.append(round(float(h), 5))
                before = shape_deficit(_last_deficits(ep))
                for k in MEASURES:
                    ep.deficits[k].append(round(float(deficits[k][i]), 5))
                now = _last_deficits(ep)  # as recorded: the end's verdict reads the same values
                after = shape_deficit(now)
                ep.changes.append(round(float(after - before), 5))
                ep.effects.append(str(action_effects(before, after)))
                if truly_flat(now) and ep.true_flat is None:
                    ep.true_flat = ep.it
                ep.ni.append(round(float(normalized_improvement(c, ep.c0)), 5))
                if sim.failed[w]:
                    ep.reason = "failed"
                    ended.append(int(w))
        return ended, None

    def record(self, ep, sim, w, grid):
        cfg = self.config
        v = sim.vertices([w])
        hist = ep.cov
        c0 = getattr(ep, "c0", math.nan)
        target = COVERAGE_FLAT
        to92 = next((k + 1 for k, c in enumerate(hist) if c >= target), 0 if c0 >= target else None)
        failed = ep.reason == "failed"
        d0 = getattr(ep, "d0", {})
        last = _last_deficits(ep) if d0 else {k: math.nan for k in MEASURES}
        flat_end = bool(truly_flat(last)) if d0 else False
        outline = getattr(ep, "outline", [])
        wrinkle_pulls = ep.it - len(outline)  # the dual-arm success rate is Algorithm 2's, on wrinkles
        rec = self._head(ep)
        if cfg.sweep:
            rec["sweep_value"] = list(ep.value) if isinstance(ep.value, tuple) else ep.value
        rec |= {
            "resolution": cfg.resolution,
            "max_iterations": cfg.max_iterations,
            "start_from": ep.start_from,
            "rni": ep.it,
            "halt_reason": ep.reason or "cap",
            "iterations": ep.it,
            "dual_arm_iterations": list(getattr(ep, "dual", [])),
            "dual_arm_success_rate": (len(ep.dual) / wrinkle_pulls)
            if (wrinkle_pulls and cfg.arms == "dual")
            else None,
            "outline_pull_iterations": list(outline),
            "initial_coverage": round(c0, 5),
            "final_coverage": round(float(coverage(grid, v)[0]), 5),
            "coverage": hist,
            "normalized_improvement": ep.ni,
            "final_iou": round(float(iou_with_flat(grid, v)[0]), 5),
            "final_max_wrinkle_height": round(float(max_wrinkle_height(sim.scene, v)[0]), 5),
            "max_wrinkle_height": list(getattr(ep, "height", [])),
            **{f"initial_{k}": d0.get(k, math.nan) for k in MEASURES},
            **{f"final_{k}": last[k] for k in MEASURES},
            **{k: list(getattr(ep, "deficits", {}).get(k, [])) for k in MEASURES},
            "deficit_change": list(getattr(ep, "changes", [])),
            "action_effects": list(getattr(ep, "effects", [])),
            "folded_start": bool(d0.get("fold_deficit", math.nan) > FLAT_FOLD_DEFICIT),
            "rni_true": getattr(ep, "true_flat", None),
            "final_truly_flat": flat_end,
            "final_flaw": str(flaw(last)) if d0 else "",
            "premature_halt": ep.reason == "flat" and not flat_end,
            "actions_to_092": to92,
            "steps": int(sim.steps[w]),
            "wall_time_s": round(ep.wall, 3),
            "fail_reason": (sim.fail_reason[w] or ep.note) if failed else "",
        }
        return rec

    @staticmethod
    def summarize(records) -> dict:
        """Means over records: RNI (flat episodes, and all); the truth (:mod:`envs.flatness`):
        ``rni_true`` (over the episodes that were ever truly flat; ``truly_flat`` their share,
        ``truly_flat_within_12`` the share within 12 actions), ``final_truly_flat``, the final
        deficits, ``final_flaws`` (the share of each :data:`~envs.flatness.FLAWS` at the end), the
        premature-halt rate (of the episodes perception halted as flat), the
        shares of actions that made the cloth flatter, left it unchanged or made it worse, the
        share of folded starts and of starts perception halted on at once; coverage, dual-arm
        success, failures."""
        records = list(records)
        if not records:
            return {}
        rni = np.array([r["rni"] for r in records], float)
        flat_ = np.array([r["halt_reason"] == "flat" for r in records])
        dual = [r["dual_arm_success_rate"] for r in records if r["dual_arm_success_rate"] is not None]
        true = [r["rni_true"] for r in records if r.get("rni_true") is not None]
        premature = [bool(r.get("premature_halt")) for r in records if r["halt_reason"] == "flat"]
        done = [r for r in records if r["halt_reason"] != "failed"]
        effects = [e for r in records for e in r.get("action_effects", [])]

        def mean(key, rows=done):
            x = [r[key] for r in rows if r.get(key) is not None]
            return float(np.mean(x)) if x else math.nan

        def mean_of(x):
            return float(np.mean(x)) if len(x) else math.nan

        def share(what):
            return float(np.mean([e == what for e in effects])) if effects else math.nan

        return {
            "episodes": len(records),
            "rni_mean": float(rni.mean()),
            "rni_std": float(rni.std()),
            "rni_mean_flat": float(rni[flat_].mean()) if flat_.any() else math.nan,
            "halted_flat": float(flat_.mean()),
            "rni_true_mean": float(np.mean(true)) if true else math.nan,
            "truly_flat": len(true) / len(records),
            "truly_flat_within_12": sum(t <= 12 for t in true) / len(records),
            "final_truly_flat": float(np.mean([bool(r.get("final_truly_flat")) for r in records])),
            "premature_halt_rate": float(np.mean(premature)) if premature else math.nan,
            "final_wrinkle_deficit": mean("final_wrinkle_deficit"),
            "final_fold_deficit": mean("final_fold_deficit"),
            "final_max_excess_length": mean("final_max_excess_length"),
            "final_max_inner_excess_length": mean("final_max_inner_excess_length"),
            "final_largest_at_edge": mean_of(
                [r["final_max_inner_excess_length"] < r["final_max_excess_length"] for r in done]
            ),
            "final_max_wrinkle_height": mean("final_max_wrinkle_height"),
            "final_flaws": (
                {k: mean_of([r.get("final_flaw") == k for r in done]) for k in FLAWS} if done else {}
            ),
            "actions_flatter": share("flatter"),
            "actions_unchanged": share("unchanged"),
            "actions_worse": share("worse"),
            "folded_starts": mean("folded_start", records),
            "halted_at_once": float(np.mean([r["rni"] == 0 and r["halt_reason"] == "flat" for r in records])),
            "final_coverage": float(np.mean([r["final_coverage"] for r in records])),
            "initial_coverage": float(np.mean([r["initial_coverage"] for r in records])),
            "dual_arm_success_rate": float(np.mean(dual)) if dual else math.nan,
            "failed": int(sum(r["halt_reason"] == "failed" for r in records)),
            "failed_no_action": int(sum(r.get("fail_reason", "").startswith("no planable") for r in records)),
        }


def _last_deficits(ep: Episode) -> dict:
    """The episode's deficits now: after its last action, or its start's."""
    return {k: (ep.deficits[k][-1] if ep.deficits[k] else ep.d0[k]) for k in MEASURES}
