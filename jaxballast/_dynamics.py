"""Equations of motion of the grains: ``M a = F_contact(q, v) + F_gravity``.

Per grain ``q = (x, y, phi)``, ``M = diag(m, m, J)``; boundaries follow their prescribed
:class:`Motion`, except the free degrees of freedom of tools (:mod:`._tools`), which carry a
:class:`ToolState` of their own. This module evaluates the loads (gravity is applied here and
nowhere else), the mass matrix and the accelerations on a contact list from
:mod:`._contacts`, and the tools' step; the integrators step the grains.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._compile import computed_once
from ._contacts import ContactState, detect, evaluate
from ._forces import ContactForces, ContactList, add_to_pairs, body_loads, dashpots
from ._scene import Scene
from ._state import Observed, ToolState

__all__ = [
    "boundary_state", "all_bodies", "mass_matrix", "loads", "accelerations", "kinetic_energy",
    "observe", "fresh_loads", "dashpot_blocks", "damped_accelerations", "start_tools",
    "advance_tools", "predict_tools", "tool_accelerations",
]  # fmt: skip


def boundary_state(
    scene: Scene, t, tools: ToolState | None = None
) -> tuple[Float[Array, "B 3"], Float[Array, "B 3"]]:
    """Poses and velocities of the boundary bodies at time ``t`` (s); the free degrees of
    freedom of the tools from their state ``tools`` (required when the scene has tools)."""
    qb, vb = _prescribed_poses(scene, t)
    if scene.tools is None:
        return qb, vb
    if tools is None:
        raise ValueError("the scene has tools: pass their ToolState (State.tools)")
    with jax.named_scope("tools"):
        rows = jnp.asarray(scene.tools.bodies)
        free = scene.tools.free_mask(qb.dtype)
        pick = lambda own, prescribed: free * own.astype(qb.dtype) + (1.0 - free) * prescribed
        qb = qb.at[rows].set(pick(tools.q, qb[rows]))
        vb = vb.at[rows].set(pick(tools.v, vb[rows]))
    return qb, vb


def _prescribed_poses(scene: Scene, t):
    if scene.config.moving_boundaries:
        with jax.named_scope("moving_boundaries"):
            return scene.motion(t)
    return scene.motion.at_rest()


def all_bodies(scene: Scene, t, q, v, tools: ToolState | None = None):
    """Grain and boundary poses and velocities stacked ``(bodies, 3)`` at time ``t`` (the
    tools' free degrees of freedom from ``tools``)."""
    qb, vb = computed_once(jnp.stack(boundary_state(scene, t, tools)).astype(q.dtype))
    return jnp.concatenate([q, qb]), jnp.concatenate([v, vb])


def start_tools(scene: Scene, t, dtype=None) -> ToolState | None:
    """The tools' state at time ``t`` (s) as the motion puts them (None without tools)."""
    if scene.tools is None:
        return None
    qb, vb = _prescribed_poses(scene, jnp.asarray(t, scene.motion.pose0.dtype))
    rows = np.asarray(scene.tools.bodies)
    dtype = qb.dtype if dtype is None else dtype
    return ToolState(qb[rows].astype(dtype), vb[rows].astype(dtype))


def _prescribed(scene: Scene, t, tools: ToolState, q, v) -> ToolState:
    """``(q, v)`` ``(T, 3)`` with the prescribed degrees of freedom set from the motion at
    ``t``."""
    qb, vb = boundary_state(scene, t, ToolState(q, v))
    rows = jnp.asarray(scene.tools.bodies)
    return ToolState(qb[rows].astype(tools.q.dtype), vb[rows].astype(tools.v.dtype))


def tool_accelerations(
    scene: Scene, t, reactions: Float[Array, "B 3"], dtype
) -> Float[Array, "T 3"]:
    """The free degrees of freedom's accelerations ``(T, 3)`` of the tools at time ``t`` (s)
    under ``reactions`` (the grains' loads on the boundary bodies, N/m, N/m, N m/m), the
    applied load and the weight (0 for the prescribed ones)."""
    tl = scene.tools
    rows = jnp.asarray(tl.bodies)
    force = reactions[rows].astype(dtype) + tl.load(t).astype(dtype)
    if scene.config.gravity:
        force = force.at[:, 1].add(-tl.mass.astype(dtype) * scene.params.g)
    inv = jnp.stack([1.0 / tl.mass] * 2 + [1.0 / tl.inertia], axis=1).astype(dtype)
    return tl.free_mask(dtype) * force * inv


def advance_tools(
    scene: Scene, t0, t1, tools: ToolState | None, reactions: Float[Array, "B 3"]
) -> ToolState | None:
    """The tools' state at ``t1`` from ``t0`` (s): a semi-implicit Euler step of the free
    degrees of freedom under ``reactions`` (see :func:`tool_accelerations`, with the applied
    load at ``t0``); the prescribed ones from the motion at ``t1``."""
    if scene.tools is None:
        return None
    with jax.named_scope("tools"):
        h = t1 - t0
        v1 = tools.v + h * tool_accelerations(scene, t0, reactions, tools.q.dtype)
        q1 = tools.q + h * v1
        return _prescribed(scene, t1, tools, q1, v1)


def predict_tools(scene: Scene, t1, h, tools: ToolState | None) -> ToolState | None:
    """The tools' state at ``t1 = t0 + h`` predicted from ``t0`` at constant velocity (the
    pose an implicit step holds them at during its iteration)."""
    if scene.tools is None:
        return None
    return _prescribed(scene, t1, tools, tools.q + h * tools.v, tools.v)


def mass_matrix(scene: Scene) -> Float[Array, "grains 3"]:
    """The diagonal of ``M`` per grain: ``(m, m, J)`` (kg/m, kg/m, kg m^2/m)."""
    g = scene.n_grains
    return jnp.stack([scene.shapes.mass[:g]] * 2 + [scene.shapes.inertia[:g]], axis=1)


def loads(
    scene: Scene, t, q, v, contacts: ContactList, h, tools: ToolState | None = None
) -> tuple[Float[Array, "grains 3"], ContactForces, Float[Array, "B 3"]]:
    """Generalised forces ``(Fx, Fy, Mz)`` (N, N, N m per m thickness) on the grains at time
    ``t`` (s), poses ``q`` and velocities ``v`` ``(grains, 3)``, from the contact list and
    gravity; with the contact forces and the loads on the boundary bodies (their reactions).
    ``h`` (s) is the step of the stick law; ``tools`` the tools' state."""
    q_all, v_all = all_bodies(scene, t, q, v, tools)
    cf = evaluate(scene, contacts, q_all, v_all, h)
    total = body_loads(scene.n_bodies, q_all, cf)
    g = scene.n_grains
    grain = total[:g]
    if scene.config.gravity:
        with jax.named_scope("gravity"):
            grain = grain.at[:, 1].add(-scene.shapes.mass[:g] * scene.params.g)
    return grain, cf, total[g:]


def fresh_loads(scene: Scene, t, q, v, cs: ContactState, h, tools: ToolState | None = None):
    """:func:`loads` with the contacts detected at ``(t, q)`` from ``cs``; also returns the
    contact list and the contact state after detection (history not yet committed)."""
    q_all, _ = all_bodies(scene, t, q, v, tools)
    found, cs = detect(scene, q_all, cs)
    load, cf, reactions = loads(scene, t, q, v, found, h, tools)
    return load, cf, reactions, found, cs


def accelerations(scene: Scene, load: Float[Array, "grains 3"]) -> Float[Array, "grains 3"]:
    """``M^{-1} F`` for the grains."""
    g = scene.n_grains
    inv = jnp.stack([scene.shapes.inv_mass[:g]] * 2 + [scene.shapes.inv_inertia[:g]], axis=1)
    return load * inv


def dashpot_blocks(
    scene: Scene, q_all: Float[Array, "bodies 3"], cf: ContactForces
) -> Float[Array, "grains 3 3"]:
    """The dashpots' damping matrix, block diagonal per grain ``(grains, 3, 3)`` (N s/m,
    N s, N m s per m): ``D_i = sum_c mu_c g g^T + d_c s s^T`` over the contacts acting on
    grain ``i``, ``g = (n, r x n)`` and ``s = (t, r x t)`` the rates of the contact's depth
    and slip in the grain's velocity (``r`` from its centroid to the contact point), with
    the coefficients of :func:`~jaxballast._forces.dashpots`. Symmetric positive
    semi-definite; the other grain of a contact is not coupled (its block is its own)."""
    mu, d_t = dashpots(scene.shapes, scene.params, scene.config, cf)
    t = jnp.stack([-cf.normal[:, 1], cf.normal[:, 0]], -1)  # B's edge direction
    blocks = []
    for body in (cf.body_a, cf.body_b):
        arm = cf.point - q_all[body, :2]
        rows = [jnp.concatenate([d, (arm[:, 0] * d[:, 1] - arm[:, 1] * d[:, 0])[:, None]], 1)
                for d in (cf.normal, t)]  # fmt: skip
        block = mu[:, None, None] * rows[0][:, :, None] * rows[0][:, None, :]
        blocks.append(block + d_t[:, None, None] * rows[1][:, :, None] * rows[1][:, None, :])
    out = jnp.zeros((scene.n_bodies, 3, 3), cf.force.dtype)
    return add_to_pairs(out, cf.body_a, cf.body_b, *blocks)[: scene.n_grains]


def damped_accelerations(
    scene: Scene, load: Float[Array, "grains 3"], blocks: Float[Array, "grains 3 3"], h
) -> Float[Array, "grains 3"]:
    """``(M + h D)^{-1} F`` per grain: the accelerations of a step whose dashpots act at the
    new velocity (``D`` from :func:`dashpot_blocks`, ``h`` the step, s). The block is made
    dimensionless, ``I + h M^{-1/2} D M^{-1/2}`` (eigenvalues >= 1), and solved by Cramer's
    rule."""
    s = jnp.sqrt(accelerations(scene, jnp.ones_like(load)))  # M^{-1/2} per degree of freedom
    a = jnp.eye(3, dtype=load.dtype) + h * s[:, :, None] * blocks * s[:, None, :]
    return s * _solve3(a, s * load)


def _solve3(a: Float[Array, "n 3 3"], b: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
    """Batched 3x3 solves by Cramer's rule (for well-conditioned blocks)."""
    c0 = jnp.cross(a[:, :, 1], a[:, :, 2])
    c1 = jnp.cross(a[:, :, 2], a[:, :, 0])
    c2 = jnp.cross(a[:, :, 0], a[:, :, 1])
    det = jnp.sum(a[:, :, 0] * c0, -1)
    x = jnp.stack([jnp.sum(b * c, -1) for c in (c0, c1, c2)], -1)
    return x / det[:, None]


def kinetic_energy(scene: Scene, v: Float[Array, "grains 3"]) -> Float[Array, ""]:
    """Total kinetic energy of the grains (J per m thickness)."""
    m = mass_matrix(scene)
    return 0.5 * jnp.sum(m * v**2)


def observe(scene: Scene, cf: ContactForces, reactions: Float[Array, "B 3"]) -> Observed:
    """The :class:`Observed` contact quantities of a step's forces: boundary reactions,
    number of acting contacts, largest and mean force magnitude, coordination number.

    Distinct pairs are counted without sorting: the contacts of one pair are adjacent in the
    list (it is sorted by slot), so a pair starts where the pair row changes."""
    dtype = cf.force.dtype
    mag = jnp.where(cf.mask, jnp.sqrt(jnp.sum(cf.force**2, -1) + 1e-300), 0.0)
    n = jnp.sum(cf.mask)
    prev = jnp.concatenate([jnp.full((1,), -1, cf.pair.dtype), cf.pair[:-1]])
    prev_on = jnp.concatenate([jnp.zeros((1,), bool), cf.mask[:-1]])
    first = cf.mask & ~((cf.pair == prev) & prev_on)
    g = scene.n_grains
    both = (cf.body_a < g) & (cf.body_b < g)
    ends = jnp.where(both, 2.0, 1.0).astype(dtype)
    coordination = jnp.sum(jnp.where(first, ends, 0.0)) / g
    return Observed(
        reactions=reactions.astype(dtype),
        contacts=n.astype(dtype),
        max_force=jnp.max(mag, initial=0.0),
        mean_force=jnp.sum(mag) / jnp.maximum(n, 1).astype(dtype),
        coordination=coordination,
    )
