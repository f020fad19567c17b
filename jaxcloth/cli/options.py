"""The command line's parts: a parser with one-line errors, bounded number types, a table of
options, and the :class:`Command` every ``jaxcloth`` subcommand is.

A table of options is ``{name: Option}``; :func:`add_options` adds the named ones to a parser,
each with changes a caller gives (another default, help or type), so that the CLI and the
experiment scripts build their arguments from one table.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable

__all__ = ["Parser", "MOST", "int_at_least", "COUNT", "SEED", "Option", "add_options", "Command", "examples"]


class Parser(argparse.ArgumentParser):
    """argparse with a one-line error (the usage is in ``--help``), exit status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


#: the largest count an argument takes (episodes, starts, a budget): far beyond any run, well
#: below what a list of jobs can hold
MOST = 10_000_000


def int_at_least(low: int, most: int = MOST):
    """An argparse type: an int in ``[low, most]``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if not low <= value <= most:
            raise argparse.ArgumentTypeError(f"must be in [{low}, {most:,}], got {value}")
        return value

    parse.__name__ = f"int in [{low}, {most}]"
    return parse


#: a count of at least one (episodes, starts, a budget)
COUNT = int_at_least(1)
#: seeds: NumPy's generators take any int >= 0; banks and records keep them as int64
SEED = int_at_least(0, 2**62)


@dataclasses.dataclass(frozen=True)
class Option:
    """One command-line option: its flags and ``argparse.add_argument``'s keyword arguments."""

    flags: tuple[str, ...]
    kwargs: dict = dataclasses.field(default_factory=dict)


def add_options(parser: argparse.ArgumentParser, table: dict[str, Option], names, **changes) -> None:
    """Add ``table``'s options ``names`` (in that order) to ``parser``; ``changes[name]`` is a dict
    of keyword arguments that replace the table's for this parser (a default, a help, a type)."""
    unknown = sorted(set(changes) - set(names))
    if unknown:
        raise KeyError(f"changes to options not added: {unknown}")
    for name in names:
        option = table[name]
        parser.add_argument(*option.flags, **{**option.kwargs, **changes.get(name, {})})


def examples(*lines: str) -> str:
    """An epilog of example command lines."""
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)


@dataclasses.dataclass(frozen=True)
class Command:
    """A ``jaxcloth`` subcommand.

    ``build(parser)`` adds its arguments (and subcommands) to its parser; ``run(args)`` runs it and
    returns the exit status. ``run`` reports a bad input by raising
    :class:`~jaxcloth.errors.InputError`, ``ValueError`` or ``OSError`` (exit status 2), an output
    another run holds by :class:`~jaxcloth.errors.OutputBusy` (status 1).
    """

    name: str
    help: str
    build: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    examples: tuple[str, ...] = ()
