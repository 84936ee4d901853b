"""Time integrators as diffrax solver classes."""

from ._explicit import SemiImplicitEuler as SemiImplicitEuler

__all__ = ["SemiImplicitEuler"]
