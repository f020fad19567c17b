"""What an episode is: the configurations of the runner's tasks (SI units).

* :class:`EpisodeConfig`: a flattening episode (the paper's five experiments: the start, the
  sensor, one or two arms, the iteration cap, the action's speeds, perception overrides, a swept
  perception parameter);
* :class:`GraspConfig`: a grasp trial (paper §V-A: a crumpled garment, up to ``shots`` grasp
  attempts with the alternating strategies, success when the garment hangs from the gripper).

Both are frozen and hashable; both name their scene (garment, resolution, table contact, sensor,
crop, perception overrides), which the runner builds once per worker and reuses. Invalid values
are refused when a config is made, before any work.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable

from envs.scene import TABLE_CONTACTS

__all__ = ["EpisodeConfig", "GraspConfig", "SENSORS", "STARTS", "ARMS", "config_id"]

#: the simulated sensors (:mod:`envs.sensors`, :mod:`envs.stereo_sensor`)
SENSORS = ("ideal", "xtion", "stereo")
#: the named start states (:mod:`envs.starts`)
STARTS = ("wrinkled", "crumpled", "single_wrinkle", "flat")
#: the arm set-ups: both arms (Algorithm 2, single-arm fallback) or one
ARMS = ("dual", "single")


def _check_scene(cfg) -> None:
    from envs.garments import GARMENTS

    if cfg.garment not in GARMENTS:
        raise ValueError(f"unknown garment {cfg.garment!r}; registered: {sorted(GARMENTS)}")
    if cfg.sensor not in SENSORS:
        raise ValueError(f"sensor must be 'ideal', 'xtion' or 'stereo', got {cfg.sensor!r}")
    if not callable(cfg.start) and cfg.start not in STARTS:
        raise ValueError(f"start must be one of {', '.join(STARTS)} or a callable, got {cfg.start!r}")
    if cfg.table_contact not in TABLE_CONTACTS:
        raise ValueError(f"table_contact must be one of {TABLE_CONTACTS}, got {cfg.table_contact!r}")
    if isinstance(cfg.resolution, bool) or not isinstance(cfg.resolution, int) or cfg.resolution < 3:
        raise ValueError(f"resolution must be an int >= 3 (vertices per side), got {cfg.resolution!r}")
    if cfg.perception:
        from jaxcloth.geometry import PerceptionParams

        names = {f.name for f in dataclasses.fields(PerceptionParams)}
        for item in cfg.perception:
            if len(item) != 2 or item[0] not in names:
                raise ValueError(
                    f"perception overrides are (name, value) pairs of PerceptionParams, got {item!r}"
                )


def _jsonable(perception) -> dict:
    """Perception overrides as JSON gives them back (tuples as lists, NumPy values as Python
    ones), so that a resumed run recognises its own records."""
    return json.loads(json.dumps({str(n): v for n, v in perception}, default=lambda o: o.tolist()))


def config_id(cfg, exclude=("sweep",)) -> str:
    """A stable 12-hex-digit digest of every field of ``cfg`` but ``exclude`` (a callable start by
    its qualified name): records carry it, so a run resumes only the records of the same
    configuration (another cap, resolution or pull speed is another run). A field added later
    with ``key_when_set`` in its metadata counts only when it differs from its default, so the
    configurations before it keep their digests."""
    items = {}
    for f in dataclasses.fields(cfg):
        if f.name in exclude:
            continue
        v = getattr(cfg, f.name)
        if f.metadata.get("key_when_set") and v == f.default:
            continue
        if callable(v):
            v = f"{getattr(v, '__module__', '')}.{getattr(v, '__qualname__', repr(v))}"
        items[f.name] = v
    text = json.dumps(
        items, sort_keys=True, default=lambda o: o.tolist() if hasattr(o, "tolist") else repr(o)
    )
    return hashlib.sha256(text.encode()).hexdigest()[:12]


class _SceneFields:
    """What a config's scene is (read by :func:`envs.loop.setup` and the start bank)."""

    @property
    def start_name(self) -> str:
        return self.start if isinstance(self.start, str) else getattr(self.start, "__name__", "custom")

    @property
    def scene_name(self) -> str:
        """The registered scene: wrinkled and crumpled starts need the garment's self-colliding
        variant."""
        return f"{self.garment}_crumpled" if self.start in ("wrinkled", "crumpled") else self.garment

    def scene_config(self):
        """The :class:`~envs.scene.SceneConfig` of this config: the registered scene
        (:attr:`scene_name`) at this resolution and table contact."""
        from envs.registry import default_config

        return dataclasses.replace(
            default_config(self.scene_name), resolution=self.resolution, table_contact=self.table_contact
        )

    def setup_key(self) -> tuple:
        """What the setup (simulator, sensor, compiled perception) depends on, but for the number
        of worlds: a worker keeps one setup per key."""
        return (
            self.scene_name,
            self.resolution,
            self.table_contact,
            self.sensor,
            self.crop,
            repr(self.perception),
        )

    def start_key(self) -> tuple:
        """What a start state depends on: the scene and the start (with its wrinkle draws); with
        the seed, the key of a start cache or bank."""
        k = (self.garment, self.resolution, self.start, self.table_contact)
        if self.start == "single_wrinkle":
            k += (tuple(round(float(x), 9) for x in self.wrinkle), self.wrinkle_jitter)
        return k


@dataclasses.dataclass(frozen=True)
class EpisodeConfig(_SceneFields):
    """A flattening episode (SI units).

    Attributes:
      garment: registered garment.
      sensor: ``"ideal"``, ``"xtion"`` or ``"stereo"``.
      arms: ``"dual"`` (Algorithm 2, single-arm fallback) or ``"single"``.
      start: ``"wrinkled"`` (the paper's randomly wrinkled, spread garment: pinch-and-push moves,
        any that folds the cloth drawn again; :func:`envs.initial_states.highly_wrinkled`),
        ``"crumpled"`` (the same moves, folds kept), ``"single_wrinkle"``, ``"flat"``, or a callable
        ``start(sim, seeds (n,), ids (n,))`` that sets the initial states (recorded under its
        ``__name__``; a callable start is never taken from a bank of starts).
      wrinkle: ``(angle, height, width)`` of a single-wrinkle start (rad, m, m).
      wrinkle_jitter: repeats (seeds) of a single-wrinkle start differ as placements by hand do
        (crest ±2 cm, height and width ×0.85–1.15, angle ±2°); off: every seed is the same.
      max_iterations: iteration cap (30).
      resolution: garment resolution (25: 25 × 25 vertices).
      pull_speed: m/s of the pulling move.
      settle_steps: most settling steps after each action.
      settle_speed: at-rest vertex speed, m/s.
      perception: overrides of the sim's :class:`~jaxcloth.geometry.PerceptionParams`, as
        ``(name, value)`` pairs.
      planner_error: Algorithm 2's error ("offset" or "paper").
      crop: perceive a square of this many metres around the table centre (None: the whole image).
      alternatives: where no arm can act on the largest wrinkle (from either side), try up to this
        many next-largest ones in the same iteration; if none is planable the episode ends
        ``failed`` (its state would never change again).
      table_contact: how the cloth touches the table (:class:`envs.scene.SceneConfig`:
        ``"vertex"`` spheres, the default, or MuJoCo's flex ``"element"`` contact); records
        carry it, so a resumed run never mixes the two.
      outline_pulls: pull a raised or curled garment edge first where perception halts, where
        the wrinkle pulls have stalled, and where no wrinkle pull is planable
        (:func:`~jaxcloth.policy.decide_iteration`; beyond the paper, off by default); where
        perception halts, the episode halts ``flat`` when there is none an arm can pull.
      sweep: name of a :class:`~jaxcloth.geometry.PerceptionParams` array leaf swept by
        :func:`~envs.episode.run_episodes`'s ``values`` (worlds with different values share one
        batch and one compiled perception call), or several names joined by commas
        (``"coeff_spring,halt_distance"``), whose values are then tuples, one number per name
        (records carry them as a list).
    """

    garment: str = "towel"
    sensor: str = "ideal"
    arms: str = "dual"
    start: str | Callable = "wrinkled"
    wrinkle: tuple[float, float, float] = (0.0, 0.03, 0.08)
    wrinkle_jitter: bool = True
    max_iterations: int = 30
    resolution: int = 25
    pull_speed: float = 0.5
    settle_steps: int = 150
    settle_speed: float = 0.05
    perception: tuple = ()
    planner_error: str = "offset"
    crop: float | None = 0.8
    alternatives: int = 2
    table_contact: str = "vertex"
    sweep: str | None = None
    outline_pulls: bool = dataclasses.field(default=False, metadata=dict(key_when_set=True))

    def __post_init__(self):
        _check_scene(self)
        if not isinstance(self.outline_pulls, bool):
            raise ValueError(f"outline_pulls must be True or False, got {self.outline_pulls!r}")
        if self.arms not in ARMS:
            raise ValueError(f"arms must be 'dual' or 'single', got {self.arms!r}")
        if self.sweep is not None:
            from jaxcloth.geometry import PerceptionParams

            names = self.sweep_names
            bad = [n for n in names if n not in PerceptionParams.sweep_names()]
            if bad or len(set(names)) != len(names) or not names:
                raise ValueError(
                    f"cannot sweep {self.sweep!r}: not distinct array leaves of PerceptionParams "
                    f"({', '.join(PerceptionParams.sweep_names())})"
                )
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        if self.planner_error not in ("offset", "paper"):
            raise ValueError(f"planner_error must be 'offset' or 'paper', got {self.planner_error!r}")

    @property
    def sweep_names(self) -> tuple[str, ...]:
        """The swept parameters' names (``()`` without a sweep)."""
        return tuple(n.strip() for n in self.sweep.split(",")) if self.sweep else ()

    def key(self) -> dict:
        """The fields that identify this configuration's records (with the seed and the swept
        value: one record each); a run resumes the records that match."""
        k = {
            "garment": self.garment,
            "sensor": self.sensor,
            "arms": self.arms,
            "start": self.start_name,
            "table_contact": self.table_contact,
        }
        if self.start == "single_wrinkle":
            k["wrinkle"] = [round(float(x), 6) for x in self.wrinkle]
        if self.perception:  # overridden perception parameters: a run with others is another run
            k["perception"] = _jsonable(self.perception)
        if self.sweep:
            k["sweep_param"] = self.sweep
        if self.outline_pulls:
            k["outline_pulls"] = True
        k["config_id"] = config_id(self)
        return k


@dataclasses.dataclass(frozen=True)
class GraspConfig(_SceneFields):
    """A grasp trial (paper §V-A), SI units.

    One trial: the garment crumpled (seeded), then up to ``shots`` attempts: sense, perceive,
    pick a candidate with the attempt's strategy (flatness priority first, then height priority,
    alternating) that one arm can reach, come down along its normal from the before-grasp pose,
    close, lift by ``lift``, hang ``hang_steps``. **Success**: a garment vertex lay within
    ``grip_radius`` of the grasping TCP when the fingers closed, and after the lift the grasped
    point hangs at least ``lift − 0.05`` m above the table, the simulation stable. A failed shot
    releases, lets the garment settle (``settle_steps``), and the next attempt re-senses and skips
    the candidates already tried. The simulator holds a closed grasp rigidly, so slipping is not
    modelled: the rates measure perception and planning, and are upper bounds.

    Attributes:
      garment, sensor, resolution, table_contact, crop, perception: the scene, as in
        :class:`EpisodeConfig`.
      start: the garment's start (``"crumpled"``).
      shots: most grasp attempts per trial.
      grip_radius: m (about the 25 × 25 mesh's half-diagonal spacing).
      lift: m the gripper lifts after closing.
      hang_steps: simulation steps the lifted garment hangs before it is judged.
      settle_steps: most settling steps after a failed shot.
    """

    garment: str = "tshirt"
    sensor: str = "ideal"
    start: str | Callable = "crumpled"
    resolution: int = 25
    table_contact: str = "vertex"
    crop: float | None = 0.8
    perception: tuple = ()
    shots: int = 5
    grip_radius: float = 0.015
    lift: float = 0.30
    hang_steps: int = 40
    settle_steps: int = 100

    # the start's wrinkle fields, for start_key (a grasp trial starts crumpled)
    wrinkle = (0.0, 0.03, 0.08)
    wrinkle_jitter = True
    sweep = None
    max_iterations = None

    def __post_init__(self):
        _check_scene(self)
        if self.shots < 1:
            raise ValueError(f"shots must be >= 1, got {self.shots}")
        if not self.grip_radius > 0 or not self.lift > 0:
            raise ValueError(
                f"grip_radius and lift must be positive metres, got {self.grip_radius}, {self.lift}"
            )

    def key(self) -> dict:
        k = {
            "experiment": "grasping",
            "garment": self.garment,
            "sensor": self.sensor,
            "start": self.start_name,
            "table_contact": self.table_contact,
            "max_shots": self.shots,
        }
        if self.perception:
            k["perception"] = _jsonable(self.perception)
        k["config_id"] = config_id(self)
        return k
