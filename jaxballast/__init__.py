"""jaxballast: a JAX-vectorized, differentiable simulator of railway ballast as plane rigid
polygonal grains.

Pipeline: geometry -> broadphase -> narrowphase -> forces -> integrators -> scenes -> metrics
-> viz. See the README for a tour.
"""

from . import metrics as metrics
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
from ._ensemble import Ensemble as Ensemble
from ._ensemble import ensemble as ensemble
from ._ensemble import stack_members as stack_members
from ._forces import ContactForces as ContactForces
from ._forces import ContactList as ContactList
from ._geometry import Shapes as Shapes
from ._geometry import chamfer as chamfer
from ._geometry import mass_properties as mass_properties
from ._geometry import pack_shapes as pack_shapes
from ._geometry import validate_polygon as validate_polygon
from ._geometry import world_vertices as world_vertices
from ._grading import Grading as Grading
from ._grading import generate_polygons as generate_polygons
from ._grading import sieve_size as sieve_size
from ._io import checkpoint_writer as checkpoint_writer
from ._io import load as load
from ._io import load_checkpoint as load_checkpoint
from ._io import load_series as load_series
from ._io import save as save
from ._io import save_checkpoint as save_checkpoint
from ._io import save_series as save_series
from ._io import save_vtk as save_vtk
from ._scene import Scene as Scene
from ._scene import make_scene as make_scene
from ._simulate import Checkpoint as Checkpoint
from ._simulate import Interrupted as Interrupted
from ._simulate import boundary_reactions as boundary_reactions
from ._simulate import contacts_of as contacts_of
from ._simulate import initial_state as initial_state
from ._simulate import park_solve as park_solve
from ._simulate import reference_simulate as reference_simulate
from ._simulate import reference_solve as reference_solve
from ._simulate import simulate as simulate
from ._simulate import solve as solve
from ._simulate import stable_step as stable_step
from ._state import HARD as HARD
from ._state import Kin as Kin
from ._state import Observed as Observed
from ._state import Run as Run
from ._state import Settle as Settle
from ._state import SimulationError as SimulationError
from ._state import Solution as Solution
from ._state import State as State
from ._state import Status as Status
from ._state import ToolState as ToolState
from ._timestep import accurate_step as accurate_step
from ._timestep import beta_for_restitution as beta_for_restitution
from ._timestep import discrete_restitution as discrete_restitution
from ._tools import Tools as Tools
from ._tune import TuneBounds as TuneBounds
from ._tune import Tuned as Tuned
from ._tune import TuneStep as TuneStep
from ._tune import WaveformBounds as WaveformBounds
from ._tune import compaction_objective as compaction_objective
from ._tune import ensemble_objective as ensemble_objective
from ._tune import gradient_check as gradient_check
from ._tune import tune as tune
from ._version import __version__ as __version__
from .integrators import GrainSolver as GrainSolver
from .integrators import Park as Park
from .integrators import ParkState as ParkState
from .integrators import SemiImplicitEuler as SemiImplicitEuler
from .integrators import park_state as park_state

__all__ = [
    "Capacity", "ContactForces", "ContactList", "ContactState", "Flags", "GrainSolver",
    "Grading", "HARD", "Interrupted", "Kin", "Motion", "Observed", "Pairs", "Params", "Park",
    "ParkState", "PhysicsConfig", "Run", "Scene", "SemiImplicitEuler", "Settle", "Shapes",
    "SimulationError", "Solution", "State", "Status", "box_polygons", "boundary_reactions",
    "brute_force_pairs", "cell_list_pairs", "chamfer", "contacts_of", "find_pairs",
    "generate_polygons", "initial_state", "load", "load_series", "make_scene",
    "mass_properties", "metrics", "pack_shapes", "park_solve", "park_state",
    "reference_simulate", "reference_solve", "save", "save_series", "save_vtk", "save_checkpoint",
    "ensemble", "Ensemble", "Tools", "ToolState", "TuneBounds", "Tuned", "TuneStep",
    "WaveformBounds", "compaction_objective", "tune", "gradient_check", "ensemble_objective",
    "stack_members",
    "load_checkpoint", "checkpoint_writer", "Checkpoint", "sieve_size",
    "simulate", "solve", "stable_step", "accurate_step", "beta_for_restitution",
    "discrete_restitution", "validate_polygon", "world_vertices",
]  # fmt: skip
