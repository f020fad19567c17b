"""jaxcloth: the robot-vision architecture and dual-arm garment flattening of Sun et al. in JAX.

Importing it fixes the numerical libraries' CPU code paths to one baseline before they load
(:func:`jaxcloth.reproducibility.pin`), so the same seed gives the same record on every x86-64
machine with AVX2.
"""

from jaxcloth.reproducibility import pin as _pin

_pin()

__version__ = "0.1.0"
