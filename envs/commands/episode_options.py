"""The episode options that ``jaxcloth flatten``, ``sweep``, ``tune``, ``starts build``, the demo
and the experiment scripts share: one table (:data:`EPISODE_OPTIONS`), with the defaults of
:class:`~envs.config.EpisodeConfig` and :func:`~envs.episode.run_episodes`, and the
configurations built from parsed arguments."""

from __future__ import annotations

import dataclasses
import inspect

from envs.config import ARMS, SENSORS, STARTS, EpisodeConfig
from envs.episode import run_episodes
from envs.scene import TABLE_CONTACTS
from jaxcloth.cli.options import SEED, Option, add_options, int_at_least

__all__ = ["EPISODE_OPTIONS", "SCENE", "RUN", "add_episode_options", "parse_settings", "params_file_settings",
           "episode_config", "executor_args"]  # fmt: skip

_CONFIG = {f.name: f.default for f in dataclasses.fields(EpisodeConfig)}
_RUN = {k: p.default for k, p in inspect.signature(run_episodes).parameters.items()}
#: the most worlds, threads or workers an option takes
MOST_PARALLEL = 4096

#: every episode option, by name (the parsed attribute)
EPISODE_OPTIONS = {
    "episodes": Option(("--episodes",), dict(type=int_at_least(1), default=16, help="episodes")),
    "garment": Option(("--garment",), dict(default=_CONFIG["garment"], help="towel, tshirt, shorts, ...")),
    "start": Option(("--start",), dict(default=_CONFIG["start"], choices=STARTS)),
    "resolution": Option(("--resolution",), dict(
        type=int_at_least(3, 200), default=_CONFIG["resolution"], help="garment vertices per side")),
    "table_contact": Option(("--table-contact",), dict(
        default=_CONFIG["table_contact"], choices=TABLE_CONTACTS,
        help="cloth-table contact: vertex spheres (default) or MuJoCo's flex elements (slower)")),
    "arms": Option(("--arms",), dict(default=_CONFIG["arms"], choices=ARMS)),
    "outline_pulls": Option(("--outline-pulls",), dict(
        action="store_true", default=_CONFIG["outline_pulls"],
        help="pull a raised or curled garment edge first where perception halts, where the wrinkle "
        "pulls have stalled and where none is planable (beyond the paper; records name those "
        "actions in outline_pull_iterations)")),
    "sensor": Option(("--sensor",), dict(default=_CONFIG["sensor"], choices=SENSORS)),
    "seed": Option(("--seed",), dict(type=SEED, default=0, help="first episode seed (seeds S, S+1, ...)")),
    "max_iterations": Option(("--max-iterations",), dict(
        type=int_at_least(0, 10_000), default=_CONFIG["max_iterations"], help="iteration cap")),
    "batch": Option(("--batch",), dict(
        type=int_at_least(1, MOST_PARALLEL), default=_RUN["batch"],
        help="worlds simulated together (per worker or actor)")),
    "threads": Option(("--threads",), dict(
        type=int_at_least(1, MOST_PARALLEL), default=_RUN["threads"],
        help="MuJoCo threads in all (default: all CPUs)")),
    "starts": Option(("--starts",), dict(
        default=None, metavar="BANK",
        help="a bank of starts (jaxcloth starts build): its seeds start from it, bit-exactly, instead "
        "of being simulated (the same records); a bank of another scene or MuJoCo is refused")),
    "workers": Option(("--workers",), dict(
        type=int_at_least(1, MOST_PARALLEL), default=_RUN["workers"],
        help="local worker processes, each with its own batch and threads/workers MuJoCo threads (2 keeps "
        "both cores of a 2-core machine busy; each pays a start of its own); the same records")),
    "ray": Option(("--ray",), dict(
        default=None, metavar="ADDRESS",
        help="run on a Ray cluster (host:port of its head, or 'local' to start one here): one actor per "
        "CPU; needs the ray extra (pip install 'jaxcloth[ray]'); the same records")),
    "set": Option(("--set",), dict(
        action="append", default=[], metavar="NAME=VALUE",
        help="override a perception parameter (a PerceptionParams array leaf, e.g. coeff_spring=2.5; "
        "repeatable): check a tuned setting on fresh seeds")),
    "params": Option(("--params",), dict(
        default=None, metavar="PARAMS.json",
        help="perception parameters from a file (jaxcloth calibrate writes them; a file calibrated for "
        "another sensor is refused); --set overrides single values")),
    "render": Option(("--render",), dict(
        type=int_at_least(0), default=0, metavar="N",
        help="render the first N episodes run: OUT/renders/<seed>/sheet.png (one row per iteration: "
        "the cell camera, the height map with the chosen wrinkle and grasp points, the planned pull) "
        "and episode.mp4; the records are the same")),
    "out": Option(("--out",), dict(default="results/flatten", help="output folder (episodes.jsonl, .csv)")),
}  # fmt: skip

#: the options of a scene (what a bank of starts is built for)
SCENE = ("garment", "start", "resolution", "table_contact")
#: the options of a run of episodes
RUN = ("episodes", *SCENE, "arms", "outline_pulls", "sensor", "seed", "max_iterations", "batch", "threads",
       "starts", "workers", "ray")  # fmt: skip


def add_episode_options(parser, names=RUN, **changes) -> None:
    """Add :data:`EPISODE_OPTIONS`' ``names`` to ``parser`` (``changes``: see
    :func:`~jaxcloth.cli.options.add_options`)."""
    add_options(parser, EPISODE_OPTIONS, names, **changes)


def parse_settings(items) -> tuple:
    """``("NAME=VALUE", ...)`` → ``((name, value), ...)`` of
    :class:`~jaxcloth.geometry.PerceptionParams` array leaves, each checked against its
    :meth:`~jaxcloth.geometry.PerceptionParams.leaf_range` (``ValueError`` names the problem)."""
    from jaxcloth.geometry import PerceptionParams

    out = {}
    for item in items or ():
        name, eq, text = item.partition("=")
        name = name.strip()
        if not eq:
            raise ValueError(f"--set wants NAME=VALUE, got {item!r}")
        lo, hi = PerceptionParams.leaf_range(name)
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"--set {name}: {text!r} is not a number") from None
        if not (lo <= value <= hi) or value != value:
            raise ValueError(f"--set {name}={text} is out of range [{lo:g}, {hi:g}]")
        out[name] = value
    return tuple(out.items())


def params_file_settings(path, sensor: str | None) -> tuple:
    """``((name, value), ...)`` of a ``--params`` file (:func:`jaxcloth.params_file.read_params_file`;
    ``InputError`` names the problem), refused when it was calibrated for a sensor other than
    ``sensor``; ``()`` without a file."""
    if path is None:
        return ()
    from jaxcloth.errors import InputError
    from jaxcloth.params_file import read_params_file

    values, made_for = read_params_file(path)
    if sensor is not None and made_for is not None and made_for != sensor:
        raise InputError(f"--params {path} was calibrated for the {made_for} sensor, this run uses {sensor}")
    return tuple(values.items())


def perception_settings(args) -> tuple:
    """``((name, value), ...)``: the perception overrides of parsed ``--params`` and ``--set``
    options (``--set`` wins; either may be absent). ``InputError`` names a bad file, ``ValueError``
    a bad ``--set``."""
    settings = dict(params_file_settings(getattr(args, "params", None), getattr(args, "sensor", None)))
    settings.update(parse_settings(getattr(args, "set", None)))
    return tuple(settings.items())


def episode_config(args, **extra) -> EpisodeConfig:
    """The :class:`~envs.config.EpisodeConfig` of parsed episode options (the scene's, the arms',
    the outline pulls', the sensor's, the cap's and ``--set``'s; options not parsed keep the
    config's defaults)."""
    settings = perception_settings(args)
    if settings:
        extra["perception"] = settings
    names = (*SCENE, "arms", "outline_pulls", "sensor", "max_iterations")
    given = {k: getattr(args, k) for k in names if hasattr(args, k)}
    return EpisodeConfig(**given, **extra)


def executor_args(args) -> dict:
    """``run_episodes``' executor arguments from ``--workers`` / ``--ray`` (one of them)."""
    if args.ray is not None and args.workers != 1:
        raise ValueError("give --workers or --ray, not both")
    return {"workers": args.workers, "ray": args.ray}
