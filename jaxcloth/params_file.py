"""Perception parameter files: what ``jaxcloth calibrate`` writes and ``--params FILE`` reads.

A parameter file is JSON::

    {"format": "jaxcloth-params/1",
     "sensor": "stereo",                      # optional: the sensor it was fitted for
     "params": {"sigma": 0.0183, "coeff_spring": 1.9, ...},
     "calibration": {...}}                    # optional: how it was made (free form)

``params`` maps :class:`~jaxcloth.geometry.PerceptionParams` array leaves (the sweepable
thresholds, SI units as each field states) to numbers within
:meth:`~jaxcloth.geometry.PerceptionParams.leaf_range`. :func:`read_params_file` checks all of
it before any work and raises :class:`~jaxcloth.errors.InputError` with one line naming the
file and the field.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from jaxcloth.errors import InputError
from jaxcloth.geometry.params import PerceptionParams

__all__ = ["FORMAT", "read_params_file", "write_params_file"]

FORMAT = "jaxcloth-params/1"
_KEYS = ("format", "sensor", "params", "calibration")


def read_params_file(path) -> tuple[dict[str, float], str | None]:
    """``(values, sensor)``: the leaf values of a parameter file and the sensor it names (None).

    Raises:
      InputError: the file is missing or not JSON, has a field other than those of the module
        docstring, another format, a parameter that is not an array leaf, or a value that is
        not a finite number in the leaf's range.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise InputError(f"{p}: cannot read the parameter file ({e.strerror or e})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{p}: not JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{p}: a parameter file is a JSON object, got {type(doc).__name__}")
    unknown = sorted(set(doc) - set(_KEYS))
    if unknown:
        raise InputError(f"{p}: unknown field {unknown[0]!r} (a parameter file has {', '.join(_KEYS)})")
    if doc.get("format") != FORMAT:
        raise InputError(f"{p}: field 'format' must be {FORMAT!r}, got {doc.get('format')!r}")
    sensor = doc.get("sensor")
    if sensor is not None and not isinstance(sensor, str):
        raise InputError(f"{p}: field 'sensor' must be a string, got {sensor!r}")
    values = doc.get("params")
    if not isinstance(values, dict) or not values:
        raise InputError(f"{p}: field 'params' must be an object of parameter values")
    leaves = PerceptionParams.sweep_names()
    out = {}
    for name, v in values.items():
        if name not in leaves:
            raise InputError(
                f"{p}: params.{name} is not a perception parameter (the array leaves: {', '.join(leaves)})"
            )
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(f"{p}: params.{name} must be a finite number, got {v!r}")
        lo, hi = PerceptionParams.leaf_range(name)
        if not lo <= v <= hi:
            raise InputError(f"{p}: params.{name} = {v!r} is outside [{lo:g}, {hi:g}]")
        out[name] = float(v)
    return out, sensor


def write_params_file(path, values: dict[str, float], *, sensor: str | None = None, calibration=None) -> Path:
    """Write a parameter file (module docstring) that :func:`read_params_file` reads back."""
    doc = {"format": FORMAT}
    if sensor is not None:
        doc["sensor"] = sensor
    doc["params"] = {k: float(v) for k, v in values.items()}
    if calibration is not None:
        doc["calibration"] = calibration
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2))
    tmp.replace(p)
    read_params_file(p)  # what was written reads back
    return p
