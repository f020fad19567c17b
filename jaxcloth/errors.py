"""The error of a bad input (a missing file, a bad format, unusable content)."""

__all__ = ["InputError"]


class InputError(ValueError):
    """A user-facing input problem, with a one-line message that names it (the file, the field, the
    shape, the units). The CLI prints it and exits with status 2."""
