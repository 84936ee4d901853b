"""jaxballast: a JAX-vectorized, differentiable simulator of railway ballast as plane rigid
polygonal grains.

Pipeline: geometry -> broadphase -> narrowphase -> forces -> integrators -> scenes -> metrics
-> viz. See the README for a tour.
"""

from ._boundaries import Motion as Motion
from ._boundaries import box_polygons as box_polygons
from ._broadphase import Pairs as Pairs
from ._broadphase import brute_force_pairs as brute_force_pairs
from ._broadphase import cell_list_pairs as cell_list_pairs
from ._broadphase import find_pairs as find_pairs
from ._config import Capacity as Capacity
from ._config import Params as Params
from ._config import PhysicsConfig as PhysicsConfig
from ._contacts import ContactState as ContactState
from ._contacts import Flags as Flags
from ._dynamics import Kin as Kin
from ._dynamics import Status as Status
from ._forces import ContactForces as ContactForces
from ._geometry import Shapes as Shapes
from ._geometry import chamfer as chamfer
from ._geometry import mass_properties as mass_properties
from ._geometry import pack_shapes as pack_shapes
from ._geometry import validate_polygon as validate_polygon
from ._geometry import world_vertices as world_vertices
from ._grading import Grading as Grading
from ._grading import generate_polygons as generate_polygons
from ._grading import sieve_size as sieve_size
from ._io import load as load
from ._io import load_series as load_series
from ._io import save as save
from ._io import save_series as save_series
from ._scene import Scene as Scene
from ._scene import make_scene as make_scene
from ._simulate import Run as Run
from ._simulate import Settle as Settle
from ._simulate import SimulationError as SimulationError
from ._simulate import Solution as Solution
from ._simulate import State as State
from ._simulate import boundary_reactions as boundary_reactions
from ._simulate import contacts_of as contacts_of
from ._simulate import initial_state as initial_state
from ._simulate import simulate as simulate
from ._simulate import solve as solve
from ._simulate import stable_step as stable_step
from .integrators import Park as Park
from .integrators import ParkState as ParkState
from .integrators import SemiImplicitEuler as SemiImplicitEuler
from .integrators import park_solve as park_solve
from .integrators import park_state as park_state
from .integrators import reference_simulate as reference_simulate
from .integrators import reference_solve as reference_solve

__version__ = "0.1.0"

__all__ = [
    "Capacity", "ContactForces", "ContactState", "Flags", "Grading", "Kin", "Motion", "Pairs",
    "Params", "PhysicsConfig", "Run", "Scene", "SemiImplicitEuler", "Settle", "Shapes",
    "SimulationError", "Solution", "State", "Status", "box_polygons", "brute_force_pairs",
    "cell_list_pairs", "chamfer", "find_pairs", "generate_polygons", "initial_state",
    "make_scene", "mass_properties", "pack_shapes", "sieve_size", "simulate", "solve",
    "stable_step", "validate_polygon", "world_vertices", "contacts_of", "boundary_reactions",
    "load", "load_series", "save", "save_series", "reference_solve", "reference_simulate",
    "Park", "ParkState", "park_solve", "park_state",
]  # fmt: skip
