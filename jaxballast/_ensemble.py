"""Ensembles: many beds (seeds, gradings, parameters) run as one batched program.

The members are stacked into one scene and one state with a leading batch axis and
:func:`~jaxballast.solve` is ``jax.vmap``-ped over them inside one ``jax.jit``; with several
devices the batch axis is sharded over them (``jax.sharding``), so each device runs its share
of the members. Members must have the same bodies (grain and boundary counts) and the same
static configuration; their vertex capacities are padded to the largest and their buffers
sized to the largest each member needs (a member whose buffers overflow grows every member's
and the whole batch is run again, from the start, outside jit).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._config import Capacity
from ._contacts import MEMBERS, members_axis
from ._geometry import Shapes
from ._scene import Scene
from ._simulate import initial_state, max_steps_for, solve, stable_step
from ._state import HARD, Settle, SimulationError, Solution, State, Status
from .metrics import bed_columns

__all__ = ["Ensemble", "ensemble", "stack_members"]


@dataclasses.dataclass(frozen=True)
class Ensemble:
    """What :func:`ensemble` returns: the batched `scene` (leading axis B, buffers as grown),
    the batched :class:`~jaxballast.Solution` (every array with a leading axis B), the step
    `dt` (s) and the number of `retries` after buffer overflow."""

    scene: Scene
    solution: Solution
    dt: float
    retries: int

    def member(self, i: int) -> Solution:
        """The solution of member `i`."""
        return jax.tree_util.tree_map(lambda a: a[i], self.solution)


def ensemble(
    scenes: Sequence[Scene],
    states: Sequence[State],
    duration: float,
    dt: float | None = None,
    *,
    n_saves: int = 0,
    series: bool = False,
    settle: Settle | None = None,
    max_retries: int = 4,
    devices: Sequence | None = None,
) -> Ensemble:
    """Run `duration` s of every member ``(scenes[i], states[i])`` as one batched program.

    - `dt` (s): one step for all; default the smallest :func:`~jaxballast.stable_step` of
      the members.
    - `n_saves`, `series`, `settle`: as for :func:`~jaxballast.solve` (a settled member
      stops on its own; the batch runs until the last one does). The series' bed height
      and porosity of every member are measured on the columns of the first member's
      :func:`~jaxballast.metrics.bed_columns` (the members share a box).
    - `devices`: shard the batch over these devices, which must divide it (default: every
      device of the job, ``jax.devices()``, when there are several and they divide the
      batch; one otherwise).

    **Several processes** (``jax.distributed.initialize`` called first, e.g. one process per
    machine; on CPUs with ``jax.config.update("jax_cpu_collectives_implementation",
    "gloo")`` before it): every process calls ``ensemble`` with the same members, each runs
    the members whose shard lies on its own devices, and every process gets the whole
    result.

    Members must share their bodies and static configuration (an error names what differs).
    States whose scene had to be padded or resized start from their poses and velocities
    with a fresh contact history. A non-finite member or one that fails the solver raises
    :class:`~jaxballast.SimulationError` naming the member.
    """
    scenes, states = list(scenes), list(states)
    if not scenes or len(scenes) != len(states):
        raise ValueError(f"ensemble: give as many states as scenes (>= 1); got {len(scenes)} "
                         f"scenes and {len(states)} states")  # fmt: skip
    if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"ensemble: duration must be a time > 0 (s); got {duration!r}")
    if devices is not None and len(scenes) % len(devices):
        raise ValueError(
            f"ensemble: {len(devices)} devices do not divide the {len(scenes)} members"
        )
    _check_alike(scenes)
    # every member's bed height on the same columns: the first member's (they share a box)
    columns = bed_columns(scenes[0]) if series and scenes[0].container is not None else None
    dt = float(min(float(stable_step(s)) for s in scenes)) if dt is None else float(dt)
    capacity = _largest([s.capacity for s in scenes])
    width = max(s.shapes.max_vertices for s in scenes)
    retries = 0
    while True:
        members = [_fit(s, st, width, capacity) for s, st in zip(scenes, states, strict=True)]
        scene_b = _stack([m[0] for m in members])
        state_b = _stack([m[1] for m in members])
        placed = _place(scene_b, state_b, len(members), devices)
        sol = _gathered(_batched(*placed, duration, dt, n_saves, series, settle, columns))
        status = np.asarray(sol.status)
        if np.any(status & Status.OVERFLOW):
            if retries >= max_retries:
                raise SimulationError(f"ensemble: buffers still overflow after {retries} retries")
            flags = sol.final.contacts.flags
            capacity = capacity.grown(
                pairs_needed=int(np.max(flags.pairs_needed)),
                cell_needed=int(np.max(flags.cell_needed)),
                contacts_needed=int(np.max(flags.contacts_needed)),
                candidates_needed=int(np.max(flags.candidates_needed)),
            )
            retries += 1
            continue
        bad = np.flatnonzero(status & (HARD | Status.SOLVER | Status.STEPS))
        if bad.size:
            i = int(bad[0])
            raise SimulationError(
                f"ensemble: member {i} failed ({Status.of(status[i]).describe()}) before "
                f"t = {float(sol.final.t[i]):.6g} s"
            )
        return Ensemble(scene_b, sol, dt, retries)


def stack_members(scenes: Sequence[Scene], states: Sequence[State]) -> tuple[Scene, State]:
    """The members stacked into one scene and one state with a leading batch axis, as
    :func:`ensemble` runs them (vertex tables padded to the largest, buffers the largest any
    member has; a state whose scene changed restarts from its poses and velocities). For
    ``jax.vmap`` over a function of one scene and state, e.g. an ensemble-averaged
    objective. Members must share their bodies and static configuration."""
    scenes, states = list(scenes), list(states)
    if not scenes or len(scenes) != len(states):
        raise ValueError(f"stack_members: give as many states as scenes (>= 1); got "
                         f"{len(scenes)} scenes and {len(states)} states")  # fmt: skip
    _check_alike(scenes)
    capacity = _largest([s.capacity for s in scenes])
    width = max(s.shapes.max_vertices for s in scenes)
    members = [_fit(s, st, width, capacity) for s, st in zip(scenes, states, strict=True)]
    return _stack([m[0] for m in members]), _stack([m[1] for m in members])


@eqx.filter_jit
def _run_all(scene_b, state_b, duration, dt, n_saves, series, settle, max_steps, columns):
    def run(sc, st):
        return solve(sc, st, duration, dt, n_saves=n_saves, series=series, settle=settle,
                     max_steps=max_steps, bed_columns=columns)  # fmt: skip

    with members_axis():  # neighbour-list rebuilds decided batch-wide
        return jax.vmap(run, axis_name=MEMBERS)(scene_b, state_b)


def _batched(scene_b, state_b, duration, dt, n_saves, series, settle, columns) -> Solution:
    dtype = state_b.q.dtype
    return _run_all(scene_b, state_b, jnp.asarray(duration, dtype), jnp.asarray(dt, dtype),
                    n_saves, series, settle, max_steps_for(duration, dt), columns)  # fmt: skip


def _check_alike(scenes: Sequence[Scene]):
    first = scenes[0]
    for i, s in enumerate(scenes[1:], start=1):
        for name in ("n_grains", "n_boundaries"):
            if getattr(s, name) != getattr(first, name):
                raise ValueError(f"ensemble: member {i} has {name} = {getattr(s, name)}, "
                                 f"member 0 {getattr(first, name)}; members must share their "
                                 "bodies")  # fmt: skip
        for name in ("config", "container"):  # static: they decide the program
            if getattr(s, name) != getattr(first, name):
                raise ValueError(f"ensemble: member {i} has {name} = {getattr(s, name)}, "
                                 f"member 0 {getattr(first, name)}; members must share it "
                                 "(e.g. the same box)")  # fmt: skip


def _largest(capacities: Sequence[Capacity]) -> Capacity:
    """Field by field the largest of the members' buffer sizes, skins and approach gaps (a
    larger skin or gap lists more candidates, never fewer contacts)."""
    first = capacities[0]
    sizes = {}
    for f in dataclasses.fields(first):
        values = [getattr(c, f.name) for c in capacities]
        if all(v is None for v in values):
            sizes[f.name] = None
        else:
            sizes[f.name] = max(v for v in values if v is not None)
    return dataclasses.replace(first, **sizes)


def _pad_shapes(shapes: Shapes, width: int) -> Shapes:
    """The vertex tables padded to `width` vertices (padding: masked, zero)."""
    extra = width - shapes.max_vertices
    if extra == 0:
        return shapes

    def pad(a):
        a = jnp.asarray(a)
        if a.ndim >= 2 and a.shape[1] == shapes.max_vertices:
            widths = [(0, 0), (0, extra)] + [(0, 0)] * (a.ndim - 2)
            return jnp.pad(a, widths)
        return a

    return jax.tree_util.tree_map(pad, shapes)


def _fit(scene: Scene, state: State, width: int, capacity: Capacity):
    """The member's scene with `width` vertices and `capacity`, and its state (rebuilt from
    poses and velocities when the scene changed)."""
    if scene.shapes.max_vertices == width and scene.capacity == capacity:
        return scene, state
    fitted = dataclasses.replace(scene, shapes=_pad_shapes(scene.shapes, width))
    fitted = fitted.with_capacity(capacity)
    return fitted, initial_state(fitted, state.q, state.v, state.t)


def _stack(trees):
    leaves0, treedef = jax.tree_util.tree_flatten(trees[0])
    for i, t in enumerate(trees[1:], start=1):
        if jax.tree_util.tree_structure(t) != treedef:
            raise ValueError(f"ensemble: member {i} differs from member 0 in its static "
                             "structure (configuration, motion or buffers)")  # fmt: skip
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


def _place(scene_b, state_b, n: int, devices):
    """Shard the batch axis over `devices` (default: every device of the job, when there
    are several and they divide the batch). Devices of other processes get their shards
    from those processes (each holds the whole batch: the same members everywhere)."""
    devices = list(jax.devices()) if devices is None else list(devices)
    if len(devices) <= 1 or n % len(devices):  # one device runs the whole batch
        return scene_b, state_b
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(devices), ("batch",))
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    here = jax.process_index()
    if all(d.process_index == here for d in devices):
        put = lambda a: jax.device_put(a, sharding)  # noqa: E731
    else:  # a global array: this process's shards from its copy of the batch
        put = lambda a: jax.make_array_from_callback(  # noqa: E731
            a.shape, sharding, lambda index: np.asarray(a)[index]
        )
    put_array = lambda a: put(a) if isinstance(a, jax.Array) else a  # noqa: E731
    return jax.tree_util.tree_map(put_array, scene_b), jax.tree_util.tree_map(put_array, state_b)


def _gathered(sol: Solution) -> Solution:
    """`sol` with every array whole on this process (a batch sharded over several processes
    is gathered from all of them; otherwise `sol` as it is)."""
    arrays = [a for a in jax.tree_util.tree_leaves(sol) if isinstance(a, jax.Array)]
    if all(a.is_fully_addressable for a in arrays):
        return sol
    from jax.experimental import multihost_utils

    whole = multihost_utils.process_allgather(sol, tiled=True)
    return jax.tree_util.tree_map(jnp.asarray, whole)
