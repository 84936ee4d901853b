"""Metrics of a bed, taken from a scene and a state (or a solution).

Every function here takes the :class:`~jaxballast.Scene` and a :class:`~jaxballast.State`
and puts the boundary bodies at their poses at the state's time (moving walls included), so
no caller stacks poses by hand. Quantities are per metre of thickness: areas m^2, masses
kg/m, energies J/m, forces N/m. The geometry kernels (exact clipped areas, surface
profiles, contact statistics on raw arrays) are in :mod:`jaxballast._metrics`.

**The bed region** (one definition, used by the CLI, the series saved by
:func:`jaxballast.solve`, the notebooks and the experiments): the container interior between
its walls, ``x0 <= x <= x1``, from its floor ``y0`` up to ``h - d``, where ``d`` is the mean
grain size (mean circumscribed diameter ``2 R``) and ``h`` the bed height: the mean, over
columns about one grain size wide across the container, of the top of the grain material in
each column (a column no grain reaches counts as the floor). Leaving out the top layer keeps
the loose surface out of the bed's porosity. A bed lower than one grain size has an empty
region and its porosity is NaN. It needs a scene with a container
(``make_scene(..., container=...)``; the fill scenes have one).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _dynamics
from . import _metrics as m
from ._compile import one_shot_filter_jit
from ._contacts import update_contacts
from ._dynamics import all_bodies, observe, start_tools
from ._forces import ContactForces, body_loads
from ._state import Observed, State

__all__ = [
    "bodies", "container", "mean_grain_size", "bed_columns", "bed_height", "bed_region",
    "porosity", "local_porosity", "surface_height", "settlement", "kinetic_energy",
    "potential_energy", "elastic_energy", "cog_height", "speeds", "contacts",
    "coordination_number", "boundary_reactions", "force_chains", "contact_force_per_grain",
    "observed", "summary", "snapshot_series", "UNITS", "unit_of",
]  # fmt: skip


def bodies(scene, state: State):
    """Poses and velocities of all bodies ``(bodies, 3)`` (grains, then boundaries at the
    state's time)."""
    return all_bodies(scene, state.t, state.q, state.v, _tool_state(scene, state))


def container(scene) -> tuple[float, float, float, float]:
    """The container interior ``(x0, y0, x1, y1)`` (m) of the scene; an error if it has none."""
    box = getattr(scene, "container", None)
    if box is None:
        raise ValueError(
            "this metric needs the scene's container (its interior x0, y0, x1, y1): build the "
            "scene with make_scene(..., container=...) or pass a region"
        )
    return tuple(float(x) for x in box)


def mean_grain_size(scene) -> Float[Array, ""]:
    """Mean circumscribed diameter ``2 R`` (m) of the grains."""
    return 2.0 * jnp.mean(scene.shapes.radius[: scene.n_grains])


def bed_columns(scene) -> int:
    """The number of columns (static) of the bed height: the container width over the mean
    grain size, at least 1. Needs concrete shapes (call it outside jit)."""
    x0, _, x1, _ = container(scene)
    try:
        d = float(np.asarray(mean_grain_size(scene)))
    except (jax.errors.ConcretizationTypeError, jax.errors.TracerArrayConversionError) as err:
        raise ValueError(
            "bed_columns needs concrete shapes (not traced, e.g. under jax.vmap over scenes); "
            "pass the number of columns (solve's bed_columns, a metric's n_columns)"
        ) from err
    return max(1, int(round((x1 - x0) / d)))


def _x_edges(scene, n_columns, dtype):
    x0, _, x1, _ = container(scene)
    return jnp.linspace(x0, x1, n_columns + 1, dtype=dtype)


def _bed_height(scene, q_all, n_columns: int) -> Float[Array, ""]:
    x_edges = _x_edges(scene, n_columns, q_all.dtype)
    h = m.surface_height(scene.shapes, q_all, x_edges)
    floor = container(scene)[1]
    return jnp.mean(jnp.where(jnp.isfinite(h), h, floor))


def _bed_region(scene, q_all, n_columns: int) -> Float[Array, " 4"]:
    x0, y0, x1, _ = container(scene)
    top = _bed_height(scene, q_all, n_columns) - mean_grain_size(scene)
    return jnp.stack([jnp.asarray(x0, q_all.dtype), y0, x1, top]).astype(q_all.dtype)


def bed_height(scene, state: State, n_columns: int | None = None) -> Float[Array, ""]:
    """Bed height ``h`` (m) as defined in the module docstring."""
    n = bed_columns(scene) if n_columns is None else n_columns
    return _bed_height(scene, bodies(scene, state)[0], n)


def bed_region(scene, state: State, n_columns: int | None = None) -> Float[Array, " 4"]:
    """The bed region ``(x0, y0, x1, h - d)`` (m) of the module docstring."""
    n = bed_columns(scene) if n_columns is None else n_columns
    return _bed_region(scene, bodies(scene, state)[0], n)


def _porosity_in(scene, q_all, region):
    empty = region[3] <= region[1]
    safe = jnp.where(empty, region.at[3].set(region[1] + 1.0), region)
    return jnp.where(empty, jnp.nan, m.porosity(scene.shapes, q_all, safe))


def porosity(scene, state: State, region=None) -> Float[Array, ""]:
    """Porosity (-) of the grains in `region` ``(x0, y0, x1, y1)`` (m; default the bed
    region), exact clipped areas. NaN for an empty region."""
    q_all = bodies(scene, state)[0]
    region = bed_region(scene, state) if region is None else jnp.asarray(region, q_all.dtype)
    return _porosity_in(scene, q_all, region)


def local_porosity(scene, state: State, nx: int, ny: int, region=None) -> Float[Array, "ny nx"]:
    """Porosity of each window of an ``ny x nx`` grid over `region` (default the bed
    region); row ``j`` is the ``j``-th from the bottom."""
    q_all = bodies(scene, state)[0]
    region = bed_region(scene, state) if region is None else jnp.asarray(region, q_all.dtype)
    return m.local_porosity(scene.shapes, q_all, region, nx, ny)


def surface_height(scene, state: State, x_edges=None) -> Float[Array, " K"]:
    """Top-surface profile (m) over columns ``x_edges`` (default the bed columns across the
    container); ``-inf`` where no grain reaches a column."""
    q_all = bodies(scene, state)[0]
    if x_edges is None:
        x_edges = _x_edges(scene, bed_columns(scene), q_all.dtype)
    return m.surface_height(scene.shapes, q_all, jnp.asarray(x_edges, q_all.dtype))


settlement = m.settlement


def kinetic_energy(scene, state: State) -> Float[Array, ""]:
    """Kinetic energy of the grains (J/m)."""
    return _dynamics.kinetic_energy(scene, state.v)


def potential_energy(scene, state: State) -> Float[Array, ""]:
    """Gravitational energy ``sum m g y`` of the grains (J/m; 0 with gravity off)."""
    if not scene.config.gravity:
        return jnp.zeros((), state.q.dtype)
    return jnp.sum(scene.shapes.mass[: scene.n_grains] * scene.params.g * state.q[:, 1])


def elastic_energy(scene, state: State, cf: ContactForces | None = None) -> Float[Array, ""]:
    """Energy stored in the contact springs (J/m): ``c Delta^2 / 2`` per acting contact and
    ``k_t xi^2 / 2`` per stick spring; `cf` the contact forces of ``state`` if already
    computed (:func:`contacts`)."""
    cf = _given(scene, state, cf)
    sh, p = scene.shapes, scene.params
    m_star = 1.0 / (sh.inv_mass[cf.body_a] + sh.inv_mass[cf.body_b])
    c = m_star * p.k_c**2
    normal = 0.5 * c * jnp.maximum(cf.depth, 0.0) ** 2
    stick = 0.5 * p.kappa_t * c * cf.xi**2 if scene.config.friction == "stick_slip" else 0.0
    return jnp.sum(jnp.where(cf.mask, normal + stick, 0.0))


def cog_height(scene, state: State) -> Float[Array, ""]:
    """Height (m) of the grains' centre of gravity."""
    mass = scene.shapes.mass[: scene.n_grains]
    return jnp.sum(mass * state.q[:, 1]) / jnp.sum(mass)


def speeds(scene, state: State) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """Mean and maximum centroid speed ``|v_xy|`` (m/s) of the grains."""
    speed = jnp.sqrt(jnp.sum(state.v[:, :2] ** 2, -1))
    return jnp.mean(speed), jnp.max(speed)


@one_shot_filter_jit
def contacts(scene, state: State) -> ContactForces:
    """The contact forces acting in ``state`` (the compact list; the friction history is
    read, not advanced): bodies, points, normals, depths, normal and tangential forces."""
    q_all, v_all = bodies(scene, state)
    h = jnp.zeros((), state.q.dtype)
    cf, _ = update_contacts(scene, q_all, v_all, state.contact_state, h)
    return cf


def _reactions(scene, q_all, cf: ContactForces):
    return body_loads(scene.n_bodies, q_all, cf)[scene.n_grains :]


@one_shot_filter_jit
def _reactions_of(scene, state: State, cf: ContactForces) -> Float[Array, "B 3"]:
    """:func:`boundary_reactions` from given forces, in one program (op by op, its few
    dozen operations each compiled a program of their own)."""
    return _reactions(scene, bodies(scene, state)[0], cf)


@one_shot_filter_jit
def _observed_of(scene, state: State, cf: ContactForces) -> Observed:
    return observe(scene, cf, _reactions_of(scene, state, cf))


def _given(scene, state, cf) -> ContactForces:
    """The contact forces passed in (e.g. from :func:`contacts`, to reuse them across
    metrics), or those of ``state``."""
    return contacts(scene, state) if cf is None else cf


def boundary_reactions(scene, state: State, cf: ContactForces | None = None) -> Float[Array, "B 3"]:
    """Loads ``(Fx, Fy, Mz)`` the grains exert on each boundary body (N/m, N/m, N m/m);
    `cf` the contact forces of ``state`` if already computed (every contact metric takes
    them)."""
    return _reactions_of(scene, state, _given(scene, state, cf))


def observed(scene, state: State, cf: ContactForces | None = None) -> Observed:
    """The contact quantities of ``state`` (reactions, contact count, largest and mean force,
    coordination number) as the series of a solve record them."""
    return _observed_of(scene, state, _given(scene, state, cf))


def coordination_number(scene, state: State, cf: ContactForces | None = None):
    """Mean number of distinct contacting partners per grain (boundaries count as partners)."""
    cf = _given(scene, state, cf)
    return m.coordination_number(scene.n_grains, cf.body_a, cf.body_b, cf.mask)


def contact_force_per_grain(scene, state: State, cf: ContactForces | None = None):
    """Summed contact force magnitude on each body ``(bodies,)`` (N/m)."""
    cf = _given(scene, state, cf)
    return m.contact_force_per_grain(scene.n_bodies, cf.body_a, cf.body_b, cf.force, cf.mask)


def force_chains(
    scene, state: State, grains_only: bool = True, cf: ContactForces | None = None
) -> m.ForceChains:
    """Segments between the centres of contacting bodies weighted by the force they carry
    (grain-grain pairs only, by default)."""
    cf = _given(scene, state, cf)
    q_all = bodies(scene, state)[0]
    n = scene.n_grains if grains_only else None
    return m.force_chain_segments(q_all, cf.body_a, cf.body_b, cf.force, cf.mask, n)


# SI units of the saved series (per metre of thickness where the model is plane).
UNITS = {
    "t": "s", "kinetic_energy": "J/m", "cog_height": "m", "mean_speed": "m/s",
    "max_speed": "m/s", "bed_height": "m", "porosity": "-", "contacts": "-",
    "max_force": "N/m", "mean_force": "N/m", "coordination": "-", "stage": "-",
    "local_porosity": "-",
}  # fmt: skip


def unit_of(name: str) -> str:
    """The SI unit of a series `name` (:data:`UNITS`; a boundary reaction's ``*_fx``,
    ``*_fy`` in N/m and ``*_mz`` in N m/m = N); an error for an unknown name."""
    if name in UNITS:
        return UNITS[name]
    if name.endswith(("_fx", "_fy")):
        return "N/m"
    if name.endswith("_mz"):
        return "N"
    raise KeyError(f"no unit known for the series {name!r} (known: {', '.join(sorted(UNITS))})")


def _tool_state(scene, state):
    """The state's tool state; a state from before the scene had tools (None) has its tools
    where the motion puts them."""
    tools = getattr(state, "tools", None)
    if tools is None and getattr(scene, "tools", None) is not None:
        return start_tools(scene, state.t, jnp.asarray(state.q).dtype)
    return tools


def tool_columns(key: str, values) -> dict:
    """The per-tool, per-axis columns of a saved ``tool_q`` or ``tool_v`` (`key`) of shape
    ``(..., T, 3)``: ``tool0_x``, ``tool0_y``, ``tool0_phi`` (or ``tool0_vx``, ...), each
    ``values[..., i, axis]``."""
    kind = "" if key == "tool_q" else "v"
    values = np.asarray(values)
    return {
        f"tool{i}_{kind}{axis}": values[..., i, c]
        for i in range(values.shape[-2])
        for c, axis in enumerate(("x", "y", "phi"))
    }


def snapshot_series(
    scene, t, q, v, obs: Observed | None, n_columns: int | None, grid: tuple | None = None,
    tools=None,
):  # fmt: skip
    """The metrics saved at one time of a solve (a dict of arrays): ``kinetic_energy``,
    ``cog_height``, ``mean_speed``, ``max_speed``; with a container also ``bed_height`` and
    ``porosity`` (of the bed region), and with a `grid` ``(ny, nx)`` the
    ``local_porosity`` ``(ny, nx)`` of its windows (NaN for an empty bed region); with
    contact observations ``reactions`` ``(B, 3)``, ``contacts``, ``max_force``,
    ``mean_force`` and ``coordination``; with tools their poses ``tool_q`` and velocities
    ``tool_v`` ``(T, 3)`` (m, m, rad; m/s, m/s, rad/s)."""
    tools = _tool_state(scene, State(t, q, v, None, tools))  # once (from the motion if None)
    state = State(t, q, v, None, tools)
    mean, top = speeds(scene, state)
    out = {
        "kinetic_energy": kinetic_energy(scene, state),
        "cog_height": cog_height(scene, state),
        "mean_speed": mean,
        "max_speed": top,
    }
    if n_columns is not None:
        q_all = all_bodies(scene, t, q, v, tools)[0]
        region = _bed_region(scene, q_all, n_columns)
        out["bed_height"] = region[3] + mean_grain_size(scene)
        out["porosity"] = _porosity_in(scene, q_all, region)
        if grid is not None:
            empty = region[3] <= region[1]
            safe = jnp.where(empty, region.at[3].set(region[1] + 1.0), region)
            local = m.local_porosity(scene.shapes, q_all, safe, grid[1], grid[0])
            out["local_porosity"] = jnp.where(empty, jnp.nan, local)
    if obs is not None:
        out.update(
            reactions=obs.reactions, contacts=obs.contacts, max_force=obs.max_force,
            mean_force=obs.mean_force, coordination=obs.coordination,
        )  # fmt: skip
    if getattr(scene, "tools", None) is not None:
        out.update(tool_q=tools.q, tool_v=tools.v)
    return out


def summary(scene, state: State) -> dict[str, float]:
    """Headline metrics of one state as Python floats (SI units): ``time``, ``porosity`` and
    ``bed_height`` (when the scene has a container; porosity ``None`` for a bed lower than a
    grain), ``kinetic_energy``, ``cog_height``, ``mean_speed``, ``max_speed``,
    ``coordination_number``, ``contacts``, ``max_contact_force``."""
    n_columns = bed_columns(scene) if getattr(scene, "container", None) is not None else None
    out = snapshot_series(
        scene, state.t, state.q, state.v, observed(scene, state), n_columns,
        tools=_tool_state(scene, state),
    )  # fmt: skip
    result = {"time": float(state.t)}
    for key, value in out.items():
        if key == "reactions":
            continue
        if key in ("tool_q", "tool_v"):  # per tool and axis: tool0_y, tool0_vy, ...
            result.update({k: float(x) for k, x in tool_columns(key, value).items()})
            continue
        x = float(value)
        result[key] = None if (key == "porosity" and math.isnan(x)) else x
    result["coordination_number"] = result.pop("coordination")
    result["max_contact_force"] = result.pop("max_force")
    return result
