"""jaxballast: a JAX-vectorized, differentiable simulator of railway ballast as plane rigid
polygonal grains."""

__version__ = "0.1.0"
