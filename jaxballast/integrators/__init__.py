"""Time integrators as diffrax solver classes, and an adaptive diffrax reference solve."""

from ._explicit import SemiImplicitEuler as SemiImplicitEuler
from ._park import Park as Park
from ._park import ParkState as ParkState
from ._park import park_solve as park_solve
from ._park import park_state as park_state
from ._reference import reference_simulate as reference_simulate
from ._reference import reference_solve as reference_solve

__all__ = [
    "Park", "ParkState", "SemiImplicitEuler", "park_solve", "park_state", "reference_simulate",
    "reference_solve",
]  # fmt: skip
