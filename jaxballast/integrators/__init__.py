"""Time integrators of the grain equations as diffrax solver classes."""

from ._base import GrainSolver as GrainSolver
from ._explicit import SemiImplicitEuler as SemiImplicitEuler
from ._park import Park as Park
from ._park import ParkState as ParkState
from ._park import park_state as park_state

__all__ = ["GrainSolver", "Park", "ParkState", "SemiImplicitEuler", "park_state"]
