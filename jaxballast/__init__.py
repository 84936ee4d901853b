"""jaxballast: a JAX-vectorized, differentiable simulator of railway ballast as plane rigid
polygonal grains.

Pipeline: geometry -> broadphase -> narrowphase -> forces -> integrators -> scenes -> metrics
-> viz. See the README for a tour.
"""

from ._boundaries import Motion as Motion, box_polygons as box_polygons
from ._broadphase import Pairs as Pairs, brute_force_pairs as brute_force_pairs
from ._broadphase import cell_list_pairs as cell_list_pairs, find_pairs as find_pairs
from ._config import Capacity as Capacity, Params as Params, PhysicsConfig as PhysicsConfig
from ._contacts import ContactState as ContactState, Flags as Flags
from ._dynamics import Kin as Kin, Status as Status
from ._forces import ContactForces as ContactForces
from ._geometry import Shapes as Shapes, chamfer as chamfer, mass_properties as mass_properties
from ._geometry import pack_shapes as pack_shapes, validate_polygon as validate_polygon
from ._geometry import world_vertices as world_vertices
from ._grading import Grading as Grading, generate_polygons as generate_polygons
from ._grading import sieve_size as sieve_size
from ._io import load as load, load_series as load_series, save as save
from ._io import save_series as save_series
from ._scene import Scene as Scene, make_scene as make_scene
from ._simulate import Run as Run, Settle as Settle, SimulationError as SimulationError
from ._simulate import Solution as Solution, State as State, initial_state as initial_state
from ._simulate import simulate as simulate, solve as solve, stable_step as stable_step
from ._simulate import boundary_reactions as boundary_reactions, contacts_of as contacts_of
from .integrators import SemiImplicitEuler as SemiImplicitEuler

__version__ = "0.1.0"

__all__ = [
    "Capacity", "ContactForces", "ContactState", "Flags", "Grading", "Kin", "Motion", "Pairs",
    "Params", "PhysicsConfig", "Run", "Scene", "SemiImplicitEuler", "Settle", "Shapes",
    "SimulationError", "Solution", "State", "Status", "box_polygons", "brute_force_pairs",
    "cell_list_pairs", "chamfer", "find_pairs", "generate_polygons", "initial_state",
    "make_scene", "mass_properties", "pack_shapes", "sieve_size", "simulate", "solve",
    "stable_step", "validate_polygon", "world_vertices", "contacts_of", "boundary_reactions",
    "load", "load_series", "save", "save_series",
]
