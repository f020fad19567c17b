"""The ``jaxcloth`` command.

    jaxcloth perceive DEPTH... [--rgb COLOUR...] [--intrinsics K.json] [--depth-scale S] [--sigma M]
        [--out DIR] [--json FILE]
    jaxcloth match LEFT RIGHT [--calib FILE] [--out DIR] [--max-disparity D] [--max-vertical V]
    jaxcloth flatten --episodes N --garment G --arms dual|single --sensor ideal|xtion|stereo
                     --seed S --out DIR [--starts BANK] [--workers W | --ray ADDRESS]
                     [--set NAME=VALUE ...] [--render N]
    jaxcloth sweep --param NAME --values 0.9,1.1,1.3 --episodes N --out DIR
                   [--starts BANK] [--workers W | --ray ADDRESS]
    jaxcloth tune --params A,B --ranges LO:HI,LO:HI --budget EPISODES [--objective rni] [--seed S]
                  [--starts BANK] [--workers W | --ray ADDRESS] --out DIR
    jaxcloth starts build --garment G --start crumpled --count N --seed S --out BANK
    jaxcloth check [--golden FILE] [--data DIR] [--cases A,B] [--write FILE]
    jaxcloth demo [--episodes 16] [--render 2] [--out DIR]

``perceive`` and ``match`` are this package's (:mod:`jaxcloth.cli.perceive_command`,
:mod:`jaxcloth.cli.match_command`) and load neither MuJoCo nor torch. The simulation's commands are
found through the ``jaxcloth.commands`` entry-point group, which the ``envs`` package registers
(pyproject.toml; :mod:`envs.commands`): each entry is a :class:`~jaxcloth.cli.options.Command`,
loaded only when it runs (or for ``--help``). So the ``jaxcloth`` package never imports ``envs``.

A bad input (missing file, unknown extension, 3-channel PNG, no valid depth, an unknown garment
or parameter, a bank of starts built for another scene or MuJoCo) prints a one-line error and
exits with status 2; an output folder another run is writing to, with status 1. ``perceive`` on
several frames reports each bad file and goes on: status 3 when some frames failed, 2 when all
did. ``flatten``, ``sweep``, ``tune`` and ``starts build`` write as they go; the same command
again resumes.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from importlib.metadata import entry_points

from jaxcloth.cli.match_command import MATCH
from jaxcloth.cli.options import Command, Parser, examples
from jaxcloth.cli.perceive_command import PERCEIVE
from jaxcloth.errors import InputError, OutputBusy

__all__ = ["main", "commands", "ENTRY_POINT_GROUP"]

#: the entry-point group of the commands other packages add (``envs``: the simulation's)
ENTRY_POINT_GROUP = "jaxcloth.commands"
BUILT_IN = {c.name: c for c in (PERCEIVE, MATCH)}


def commands(name: str | None = None) -> dict[str, Command]:
    """The built-in commands and those of the entry-point group (only ``name``'s, if given and
    not built in: loading one imports its package)."""
    found = dict(BUILT_IN)
    if name in BUILT_IN:
        return found
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if name is None or ep.name == name:
            command = ep.load()
            if not isinstance(command, Command) or command.name != ep.name:
                raise TypeError(f"entry point {ep.name} = {ep.value} is not the Command {ep.name!r}")
            found[ep.name] = command
    return found


def _parser(found: dict[str, Command]) -> argparse.ArgumentParser:
    raw = argparse.RawDescriptionHelpFormatter
    parser = Parser(
        prog="jaxcloth",
        description="jaxcloth: garment perception and flattening",
        formatter_class=raw,
        epilog=examples(
            "jaxcloth perceive depth.png --out results/perceive",
            "jaxcloth flatten --episodes 64 --garment towel --out results/towel",
            "jaxcloth starts build --garment towel --count 1000 --out banks/towel",
        ),
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for command in found.values():
        p = sub.add_parser(
            command.name, help=command.help, formatter_class=raw, epilog=examples(*command.examples)
        )
        command.build(p)
        p.set_defaults(run=command.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    name = next((a for a in argv if not a.startswith("-")), None)
    found = commands(name)
    if name not in found:  # --help, no command or an unknown one: every command, for argparse to list
        found = commands()
    args = _parser(found).parse_args(argv)

    from jaxcloth.compile_cache import enable_compilation_cache

    enable_compilation_cache()

    def one_line(message, category, filename, lineno, file=None, line=None):
        print(f"jaxcloth {args.command}: warning: {message}", file=sys.stderr)

    warnings.showwarning = one_line
    try:
        return args.run(args)
    except (InputError, ValueError, OSError) as e:  # OSError: a path that is not what it must be
        print(f"jaxcloth {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OutputBusy as e:
        print(f"jaxcloth {args.command}: error: {e}", file=sys.stderr)
        return 1

