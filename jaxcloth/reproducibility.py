"""One numerical baseline on every x86-64 machine with AVX2, and the fingerprint that says so.

Several libraries pick their CPU code by the host's instruction set when they load, and the
results differ in the last bits between those code paths (another vector width sums in another
order; a fused multiply-add rounds once where a multiply and an add round twice). A crumpled
cloth is chaotic, so a last-bit difference in a depth frame becomes another wrinkle chosen a few
actions later. :func:`pin` fixes a common baseline, AVX2 with FMA (x86-64-v3), before the
libraries load. ``import jaxcloth`` calls it, so it is set in one place for every command, test,
worker process and Ray actor:

========================  ==============================  ===========================================
library                   knob (environment)              value
========================  ==============================  ===========================================
XLA (JAX's CPU code)      ``XLA_FLAGS``                   ``--xla_cpu_max_isa=AVX2`` and no YNNPACK
                                                          fusions (their kernels pick the ISA at run time)
NumPy's SIMD dispatch     ``NPY_DISABLE_CPU_FEATURES``    the AVX-512 groups (NumPy 2.4: ``X86_V4``...)
torch's CPU kernels       ``ATEN_CPU_CAPABILITY``         ``avx2``
torch's MKL               ``MKL_CBWR``                    ``AVX2`` (conditional numerical reproducibility)
OpenCV's dispatch         ``OPENCV_CPU_DISABLE``          the host's AVX-512 targets (only where it has any)
OpenCV's Intel IPP        ``OPENCV_IPP``                  ``avx2`` (IPP picks its code per CPU)
Mesa's llvmpipe (the      ``LP_NATIVE_VECTOR_WIDTH``      ``256`` (its JIT would use 512-bit vectors where
off-screen renderer)                                      it can)
========================  ==============================  ===========================================

A knob the caller has already set is left as it is, and so are ``OPENBLAS_CORETYPE`` and
``OPENBLAS_L2_SIZE`` (some machines set them to avoid faulty kernels): OpenBLAS's kernel is part
of the fingerprint instead, and no record depends on it (the golden-record test covers that).
``JAXCLOTH_NATIVE_ISA=1`` switches the pins off (each library's fastest code for the host; the
records may then differ from other machines').

A library that was imported before jaxcloth cannot be pinned any more (NumPy reads its knob at
import): :func:`fingerprint` says which pins took effect, and ``jaxcloth check`` reports it.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import sys

__all__ = [
    "BASELINE",
    "FingerprintMismatch",
    "CONTINUATION_ITEMS",
    "PACKAGES",
    "START_ITEMS",
    "continuation",
    "cpu_flags",
    "differences",
    "fingerprint",
    "pin",
    "start_items",
]

#: the common instruction-set baseline (x86-64-v3: AVX, AVX2, FMA, BMI2)
BASELINE = "AVX2"
#: the packages whose versions are part of the fingerprint (their code computes the records)
PACKAGES = (
    "jax",
    "jaxlib",
    "numpy",
    "scipy",
    "mujoco",
    "torch",
    "pytorch-kinematics",
    "opencv-python-headless",
)
#: XLA flags of the pin: the ISA cap, and no YNNPACK fusions (jaxlib 0.10 fuses dots and reductions
#: into YNNPACK kernels, which choose their instruction set at run time whatever the cap says);
#: an XLA that does not know a flag aborts, so the second is given only to the jaxlib it was
#: written for
_XLA_PIN = f"--xla_cpu_max_isa={BASELINE}"
_XLA_NO_YNN = "--xla_cpu_experimental_ynn_fusion_type="
_XLA_NO_YNN_JAXLIB = ("0.10.",)
#: OpenCV's AVX-512 dispatch targets and the CPU flags each needs (OpenCV names one the host lacks
#: on every import, so only the host's are given)
_OPENCV_AVX512 = {
    "AVX512F": ("avx512f",),
    "AVX512-COMMON": ("avx512f", "avx512cd"),
    "AVX512-SKX": ("avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"),
    "AVX512-CLX": ("avx512_vnni",),
    "AVX512-CNL": ("avx512ifma", "avx512vbmi"),
    "AVX512-ICL": ("avx512_vbmi2", "avx512_bitalg", "avx512_vpopcntdq"),
}
#: CPU flags the fingerprint lists (the ones the libraries above dispatch on)
_FLAGS = (
    "sse4_2",
    "avx",
    "avx2",
    "fma",
    "f16c",
    "avx512f",
    "avx512bw",
    "avx512vl",
    "avx512_fp16",
    "amx_tile",
)
#: NumPy's AVX-512 dispatch targets by the name its version uses (2.4 renamed them to x86-64-v4 groups)
_NUMPY_AVX512 = {
    "new": "X86_V4 AVX512_ICL AVX512_SPR",
    "old": "AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR",
}
_OFF_VALUES = {"1", "true", "yes", "on"}

#: what :func:`pin` did in this process: knob -> (value in force, how it came to be)
_PINNED: dict[str, tuple[str | None, str]] = {}


class FingerprintMismatch(ValueError):
    """Two processes that must give the same records compute them with different code paths or
    package versions (the message names the items)."""


def _cpuinfo(field: str) -> str | None:
    """The first CPU's ``field`` in Linux's ``/proc/cpuinfo`` (None where it cannot be read)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(field):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_flags() -> set[str]:
    """The host CPU's feature flags (Linux ``/proc/cpuinfo``; empty where it cannot be read)."""
    return set((_cpuinfo("flags") or "").split())


def _cpu_model() -> str:
    return _cpuinfo("model name") or platform.processor() or platform.machine()


def _version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def _numpy_names() -> str:
    v = _version("numpy") or "2.4"
    major, minor = (int(x) for x in v.split(".")[:2])
    return _NUMPY_AVX512["new" if (major, minor) >= (2, 4) else "old"]


def _native() -> bool:
    return os.environ.get("JAXCLOTH_NATIVE_ISA", "").strip().lower() in _OFF_VALUES


def _set(knob: str, value: str, loaded: str | None) -> None:
    """Set environment variable ``knob`` to ``value`` unless the caller set it, or the library
    that reads it (module ``loaded``) is already imported."""
    if knob in os.environ:
        _PINNED[knob] = (os.environ[knob], "set by the caller")
    elif loaded is not None and loaded in sys.modules:
        _PINNED[knob] = (None, f"not pinned: {loaded} was imported before jaxcloth")
    else:
        os.environ[knob] = value
        _PINNED[knob] = (value, "pinned")


def pin() -> dict[str, tuple[str | None, str]]:
    """Fix the libraries' CPU dispatch to :data:`BASELINE` (module docstring), once per process,
    before they load. Returns ``{knob: (value in force or None, how)}``."""
    if _PINNED:
        return dict(_PINNED)
    if _native():
        _PINNED["JAXCLOTH_NATIVE_ISA"] = (os.environ["JAXCLOTH_NATIVE_ISA"], "pins off: native code paths")
        return dict(_PINNED)
    if platform.machine().lower() not in ("x86_64", "amd64"):
        _PINNED["arch"] = (platform.machine(), "not x86-64: no pins")
        return dict(_PINNED)
    flags = cpu_flags()
    xla = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_max_isa" in xla:
        _PINNED["XLA_FLAGS"] = (xla, "set by the caller")
    else:  # read when JAX's CPU backend starts (its first computation), not at import
        extra = [_XLA_PIN]
        if (_version("jaxlib") or "").startswith(_XLA_NO_YNN_JAXLIB) and "ynn_fusion_type" not in xla:
            extra.append(_XLA_NO_YNN)
        os.environ["XLA_FLAGS"] = " ".join([xla, *extra]).strip()
        how = (
            "pinned"
            if "jax" not in sys.modules
            else "pinned after jax was imported (in force unless it had computed)"
        )
        _PINNED["XLA_FLAGS"] = (os.environ["XLA_FLAGS"], how)
    _set("NPY_DISABLE_CPU_FEATURES", _numpy_names(), "numpy")
    avx512 = [name for name, need in _OPENCV_AVX512.items() if set(need) <= flags]
    if avx512:
        _set("OPENCV_CPU_DISABLE", ",".join(avx512), "cv2")
    if "avx2" in flags:  # on an older CPU these would ask for code it cannot run
        _set("ATEN_CPU_CAPABILITY", "avx2", "torch")
        _set("MKL_CBWR", BASELINE, "torch")
        _set("OPENCV_IPP", "avx2", "cv2")
        _set("LP_NATIVE_VECTOR_WIDTH", "256", "mujoco")
    return dict(_PINNED)


def _openblas_core() -> str | None:
    """The kernel OpenBLAS chose for NumPy (``Haswell``, ``SkylakeX``, ``Zen``, ...), if NumPy
    bundles a scipy-openblas that says."""
    import ctypes
    import glob

    try:
        import numpy
    except ImportError:
        return None
    libs = os.path.join(os.path.dirname(os.path.dirname(numpy.__file__)), "numpy.libs")
    for path in sorted(glob.glob(os.path.join(libs, "libscipy_openblas*.so*"))):
        lib = ctypes.CDLL(path)
        for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                return fn().decode()
    return None


def _levels(flags: set[str], names: tuple[str, str, str]) -> str:
    """The host's x86-64 level under three names: (no AVX2, AVX2 + FMA, AVX-512)."""
    if {"avx512f", "avx512bw", "avx512vl", "avx512dq"} <= flags:
        return names[2]
    if {"avx2", "fma"} <= flags:
        return names[1]
    return names[0]


def _numpy_dispatch(flags: set[str]) -> str:
    """NumPy's highest SIMD dispatch group in force (x86-64-v2, -v3 or -v4): the host's, lowered
    by ``NPY_DISABLE_CPU_FEATURES`` where that was set before NumPy loaded."""
    host = _levels(flags, ("X86_V2", "X86_V3", "X86_V4"))
    disabled = os.environ.get("NPY_DISABLE_CPU_FEATURES", "").replace(",", " ").split()
    early = _PINNED.get("NPY_DISABLE_CPU_FEATURES", (None, ""))[0] is not None
    if host == "X86_V4" and early and ({"X86_V4", "AVX512F", "AVX512_SKX"} & set(disabled)):
        return "X86_V3"
    return host


def _torch_capability(flags: set[str]) -> str:
    """The code torch's CPU kernels dispatch to (``DEFAULT``, ``AVX2``, ``AVX512``): the host's,
    capped by ``ATEN_CPU_CAPABILITY``."""
    order = ("DEFAULT", "AVX2", "AVX512")
    host = _levels(flags, order)
    cap = os.environ.get("ATEN_CPU_CAPABILITY", "").upper()
    return cap if cap in order and order.index(cap) < order.index(host) else host


def _effective_xla_isa(flags: set[str]) -> str:
    """The instruction set XLA generates code for: the host's, capped by ``--xla_cpu_max_isa``."""
    levels = ("SSE4_2", "AVX", "AVX2", "AVX512", "AVX512_VNNI", "AVX512_BF16", "AMX")
    host = "SSE4_2"
    for level, flag in (("AVX", "avx"), ("AVX2", "avx2"), ("AVX512", "avx512f")):
        if flag in flags:
            host = level
    cap = None
    for token in os.environ.get("XLA_FLAGS", "").split():
        if token.startswith("--xla_cpu_max_isa="):
            cap = token.split("=", 1)[1].upper()
    if cap in levels and levels.index(cap) < levels.index(host):
        return cap
    return host


def _opencv_dispatch(flags: set[str]) -> str:
    """OpenCV's highest dispatch target in force: ``AVX512`` where the host has it and
    ``OPENCV_CPU_DISABLE`` does not switch it off, else ``AVX2`` (or ``SSE4_2``)."""
    off = set(os.environ.get("OPENCV_CPU_DISABLE", "").replace(" ", ",").split(","))
    if "avx512f" in flags and "AVX512F" not in off:
        return "AVX512"
    return "AVX2" if "avx2" in flags else "SSE4_2"


def fingerprint() -> dict:
    """What this process computes the records with: package versions, the CPU, and the code
    paths in force (after :func:`pin`).

    Returns a JSON-serialisable dict: ``python``, ``machine``, ``cpu`` (model), ``cpu_flags``
    (those of :data:`_FLAGS` present), ``packages`` (name -> version), ``pins`` (knob -> value
    in force or None, and how), ``xla_isa`` (the instruction set XLA compiles for), ``xla_ynn``
    (YNNPACK fusions on), ``xla_flags``, ``numpy_dispatch``, ``torch_capability``, ``mkl_cbwr``,
    ``opencv_dispatch``, ``opencv_ipp``, ``llvmpipe_vector_width``, ``openblas_core`` (the
    kernel NumPy's OpenBLAS chose) and ``openblas_env``.
    """
    flags = cpu_flags()
    out = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu": _cpu_model(),
        "cpu_flags": sorted(f for f in _FLAGS if f in flags),
        "packages": {name: _version(name) for name in PACKAGES},
        "pins": {k: list(v) for k, v in pin().items()},
        "xla_isa": _effective_xla_isa(flags),
        "xla_ynn": _XLA_NO_YNN not in os.environ.get("XLA_FLAGS", "").split(),
        # every XLA flag but the dumps: the optimisation level, fast math and the like change the
        # compiled numerics too
        "xla_flags": sorted(
            t for t in os.environ.get("XLA_FLAGS", "").split() if not t.startswith("--xla_dump")
        ),
        "numpy_dispatch": _numpy_dispatch(flags),
        "torch_capability": _torch_capability(flags),
        "mkl_cbwr": os.environ.get("MKL_CBWR"),
        "opencv_dispatch": _opencv_dispatch(flags),
        "opencv_ipp": os.environ.get("OPENCV_IPP", "host"),
        "llvmpipe_vector_width": os.environ.get("LP_NATIVE_VECTOR_WIDTH", "host"),
        "openblas_core": _openblas_core(),
        "openblas_env": {k: os.environ.get(k) for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")},
    }
    return out


#: the fingerprint items a record's numbers depend on: where two processes agree on these, the
#: same seed gives the same record (the CPU model, OpenBLAS's kernel and the pins' bookkeeping
#: are left out: they only explain a difference in these; ``xla_ynn`` is read off ``xla_flags``)
CONTINUATION_ITEMS = (
    "packages",
    "xla_isa",
    "xla_flags",
    "numpy_dispatch",
    "torch_capability",
    "mkl_cbwr",
    "opencv_dispatch",
    "opencv_ipp",
    "llvmpipe_vector_width",
)
#: the items a simulated start depends on (MuJoCo's physics and NumPy's draws and arithmetic in
#: the crumpling moves): a bank of starts is refused where these differ
START_ITEMS = ("mujoco", "numpy", "numpy_dispatch")


def continuation(fp: dict | None = None) -> dict:
    """The part of a fingerprint (default this process's) that decides the records
    (:data:`CONTINUATION_ITEMS`)."""
    fp = fingerprint() if fp is None else fp
    return {k: fp.get(k) for k in CONTINUATION_ITEMS}


def start_items(cont: dict) -> dict:
    """The :data:`START_ITEMS` of a continuation fingerprint (:func:`continuation`)."""
    packages = cont.get("packages") or {}
    return {
        "mujoco": packages.get("mujoco"),
        "numpy": packages.get("numpy"),
        "numpy_dispatch": cont.get("numpy_dispatch"),
    }


def differences(want: dict, have: dict) -> list[str]:
    """One line per item in which fingerprint ``have`` differs from ``want`` (package versions
    one by one), e.g. ``"numpy 2.4.6 -> 2.5.0"`` or ``"xla_isa AVX2 -> AVX512"``."""
    lines = []
    for key in sorted(set(want) | set(have)):
        a, b = want.get(key), have.get(key)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            for k in sorted(set(a) | set(b)):
                if a.get(k) != b.get(k):
                    lines.append(f"{key}: {k} {a.get(k)} -> {b.get(k)}")
        else:
            lines.append(f"{key} {a} -> {b}")
    return lines
