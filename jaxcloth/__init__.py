"""jaxcloth: the robot-vision architecture and dual-arm garment flattening of Sun et al. in JAX."""

__version__ = "0.1.0"
