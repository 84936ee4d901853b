"""Time integrators as diffrax solver classes, and an adaptive diffrax reference solve."""

from ._explicit import SemiImplicitEuler as SemiImplicitEuler
from ._reference import reference_simulate as reference_simulate
from ._reference import reference_solve as reference_solve

__all__ = ["SemiImplicitEuler", "reference_simulate", "reference_solve"]
