"""The errors the commands report in one line: a bad input, and an output another run holds."""

__all__ = ["InputError", "OutputBusy"]


class InputError(ValueError):
    """A user-facing input problem, with a one-line message that names it (the file, the field, the
    shape, the units). The CLI prints it and exits with status 2."""


class OutputBusy(RuntimeError):
    """An output (a results folder, a bank) that another process is writing: the CLI exits with
    status 1."""
