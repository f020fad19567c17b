"""JAX's persistent compilation cache for jaxcloth's entry points.

Compiling the perception for a frame shape takes tens of seconds on a CPU; every new process
(a ``jaxcloth`` command, a worker process, a Ray actor) would pay it again. With the cache on,
compiled programs are stored on disk and a later process with the same program loads them.

The cache folder is ``$JAXCLOTH_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/jaxcloth`` (by default
``~/.cache/jaxcloth``). ``JAXCLOTH_CACHE_DIR=off`` (or ``0``, ``none``, or empty) switches it off.
A cache set up by the caller (``jax.config`` or ``JAX_COMPILATION_CACHE_DIR``) is left as it is.
Per JAX's documentation the cache is trusted code: keep it in a folder only you can write to.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir", "enable_compilation_cache"]

_OFF = {"", "0", "off", "none", "false", "no"}
#: compiles shorter than this are not written (loading costs about as much)
MIN_COMPILE_SECONDS = 0.5


def cache_dir() -> Path | None:
    """The compilation cache folder the environment asks for (None: switched off)."""
    value = os.environ.get("JAXCLOTH_CACHE_DIR")
    if value is not None:
        return None if value.strip().lower() in _OFF else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxcloth"


def enable_compilation_cache() -> Path | None:
    """Switch JAX's persistent compilation cache on in :func:`cache_dir` (once per process;
    before the first compile). Returns the folder in use, or None when switched off."""
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current:
        return Path(current)
    path = cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a read-only home: run without the cache
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
