"""JAX's persistent compilation cache for jaxcloth's entry points.

Compiling the perception for a frame shape takes tens of seconds on a CPU; every new process
(a ``jaxcloth`` command, a worker process, a Ray actor) would pay it again. With the cache on,
compiled programs are stored on disk and a later process with the same program loads them.

The cache folder is ``$JAXCLOTH_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/jaxcloth`` (by default
``~/.cache/jaxcloth``). ``JAXCLOTH_CACHE_DIR=off`` (or ``0``, ``none``, or empty) switches it off.
A cache set up by the caller (``jax.config`` or ``JAX_COMPILATION_CACHE_DIR``) is left as it is.
Per JAX's documentation the cache is trusted code: keep it in a folder only you can write to.

A cached compile still needs the program traced and lowered first to find it, seconds for the
perception. :func:`persistent_jit` (the perception, the noise kernels and the table-plane fit use
it) also keeps each program, exported with :mod:`jax.export`, in ``<cache>/export``: a new
process loads it and goes straight to the cached compile. Entries are keyed by jaxcloth's
source and the JAX version, so an edit or an upgrade writes new ones (old ones are never read
again; delete the folder to reclaim the space).
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import os
import pickle
import warnings
from pathlib import Path

__all__ = ["cache_dir", "enable_compilation_cache", "persistent_jit", "PersistentJit"]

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


# --- exported programs: a new process skips tracing and lowering --------------------------------

_SOURCE_HASH = None


def _source_hash() -> str:
    """A digest of jaxcloth's own source files and the JAX versions: an exported program is only
    reused by the code that wrote it."""
    global _SOURCE_HASH
    if _SOURCE_HASH is None:
        import jax
        import jaxlib

        h = hashlib.sha256(f"{jax.__version__} {jaxlib.__version__}".encode())
        root = Path(__file__).resolve().parent
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode())
            h.update(path.read_bytes())
        _SOURCE_HASH = h.hexdigest()
    return _SOURCE_HASH


def _export_dir() -> Path | None:
    """``<compilation cache>/export`` while the compilation cache is on, else None."""
    import jax

    current = jax.config.jax_compilation_cache_dir
    return Path(current) / "export" if current else None


_PLAIN = object()  # a program that could not be exported: the plain jit serves it


class PersistentJit:
    """``jax.jit(fn, static_argnames=...)`` whose programs for concrete arguments are also kept on
    disk as :mod:`jax.export` artefacts (serialised StableHLO), next to the compilation cache.

    A call with concrete arguments (no tracers) looks its program up by ``fn``'s name, the static
    values, the arguments' tree structure, shapes, dtypes and weak types, the backend, and a
    digest of jaxcloth's source and the JAX versions: in this process's memory, else in
    ``<cache>/export``, else it exports ``fn`` there. The exported program's compile then comes
    from the compilation cache, so a new process reaches the result without tracing or lowering
    ``fn`` (seconds for the perception). Called under ``jit``, ``vmap`` or ``grad`` (tracers among
    the arguments), under ``jax.disable_jit()``, or with the cache off, it is the plain
    ``jax.jit`` (differentiable as ever). Results are those of the plain ``jax.jit``: the same
    lowered program. If a program cannot be exported or the folder cannot be written, the call
    falls back to the plain jit.
    Like JAX's own cache, the folder is trusted code (its files are unpickled).
    """

    def __init__(self, fn, static_argnames=()):
        import jax

        functools.update_wrapper(self, fn)
        self._fn = fn
        self._static = tuple(static_argnames)
        self._jit = jax.jit(fn, static_argnames=self._static)
        self._signature = inspect.signature(fn)
        self._programs = {}  # memory key -> (jitted exported call, output tree)
        self._plain = set()  # memory keys of concrete calls the plain jit served

    def __call__(self, *args, **kwargs):
        import jax

        folder = _export_dir()
        if jax.config.jax_disable_jit:
            return self._jit(*args, **kwargs)
        bound = self._signature.bind(*args, **kwargs)
        bound.apply_defaults()
        static = tuple((k, bound.arguments[k]) for k in self._static)
        dynamic = {k: v for k, v in bound.arguments.items() if k not in self._static}
        leaves, tree = jax.tree.flatten(dynamic)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return self._jit(*args, **kwargs)
        avals = tuple((tuple(a.shape), str(a.dtype), bool(a.weak_type)) for a in map(jax.typeof, leaves))
        key = (static, tree, avals)
        if folder is None:
            self._plain.add(key)
            return self._jit(*args, **kwargs)
        program = self._programs.get(key)
        if program is None:
            program = self._programs[key] = self._load_or_export(folder, static, tree, avals, leaves)
        if program is _PLAIN:
            self._plain.add(key)
            return self._jit(*args, **kwargs)
        call, out_tree = program
        return jax.tree.unflatten(out_tree, call(*leaves))

    def _load_or_export(self, folder, static, tree, avals, leaves):
        import jax

        ident = repr((self._fn.__module__, self._fn.__qualname__, static, str(tree), avals))
        ident += jax.default_backend() + _source_hash()
        path = folder / f"{self._fn.__name__}-{hashlib.sha256(ident.encode()).hexdigest()[:32]}.export"
        try:
            with open(path, "rb") as f:
                stored = pickle.load(f)
            exported = jax.export.deserialize(bytearray(stored["exported"]))
            return jax.jit(exported.call), stored["out_tree"]
        except FileNotFoundError:
            pass
        except Exception as err:  # a damaged or foreign file: export anew
            warnings.warn(f"ignoring exported program {path.name}: {err}", stacklevel=3)
        out = {}
        static_kw = dict(static)

        def flat(*flat_leaves):
            result = self._fn(**jax.tree.unflatten(tree, flat_leaves), **static_kw)
            out_leaves, out["tree"] = jax.tree.flatten(result)
            return out_leaves

        try:
            exported = jax.export.export(jax.jit(flat))(*leaves)
            data = pickle.dumps({"exported": bytes(exported.serialize()), "out_tree": out["tree"]})
        except Exception as err:  # effects or custom calls export cannot serialise
            warnings.warn(f"{self._fn.__name__}: not exported ({err}); using jax.jit", stacklevel=3)
            return _PLAIN
        try:
            folder.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_bytes(data)
            os.replace(tmp, path)
        except OSError:
            pass  # a read-only cache: the program still serves this process
        return jax.jit(exported.call), out["tree"]

    def cache_size(self) -> int:
        """Compiled variants this process holds for concrete calls: exported programs and the
        plain jit's (one per static values, tree, shapes and dtypes); calls under a trace
        compile into their caller's program and do not count."""
        return sum(p is not _PLAIN for p in self._programs.values()) + len(self._plain)


def persistent_jit(fn=None, *, static_argnames=()):
    """Decorator: :class:`PersistentJit` of ``fn`` (``@persistent_jit(static_argnames=(...))``)."""
    if fn is None:
        return functools.partial(persistent_jit, static_argnames=static_argnames)
    return PersistentJit(fn, static_argnames)
