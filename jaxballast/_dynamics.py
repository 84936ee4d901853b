"""Equations of motion of the grains: ``M a = F_contact(q, v) + F_gravity``.

Per grain ``q = (x, y, phi)``, ``M = diag(m, m, J)``; boundaries follow their prescribed
:class:`Motion`. This module evaluates the loads (gravity is applied here and nowhere else),
the mass matrix and the accelerations on a contact list from :mod:`._contacts`; the
integrators step them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._contacts import ContactState, detect, evaluate
from ._forces import ContactForces, ContactList, body_loads
from ._scene import Scene
from ._state import Observed

__all__ = [
    "boundary_state", "all_bodies", "mass_matrix", "loads", "accelerations", "kinetic_energy",
    "observe", "fresh_loads",
]  # fmt: skip


def boundary_state(scene: Scene, t) -> tuple[Float[Array, "B 3"], Float[Array, "B 3"]]:
    """Poses and velocities of the boundary bodies at time ``t`` (s)."""
    if scene.config.moving_boundaries:
        with jax.named_scope("moving_boundaries"):
            return scene.motion(t)
    return scene.motion.at_rest()


def all_bodies(scene: Scene, t, q, v):
    """Grain and boundary poses and velocities stacked ``(bodies, 3)`` at time ``t``."""
    qb, vb = boundary_state(scene, t)
    return jnp.concatenate([q, qb.astype(q.dtype)]), jnp.concatenate([v, vb.astype(v.dtype)])


def mass_matrix(scene: Scene) -> Float[Array, "grains 3"]:
    """The diagonal of ``M`` per grain: ``(m, m, J)`` (kg/m, kg/m, kg m^2/m)."""
    g = scene.n_grains
    return jnp.stack([scene.shapes.mass[:g]] * 2 + [scene.shapes.inertia[:g]], axis=1)


def loads(
    scene: Scene, t, q, v, contacts: ContactList, h
) -> tuple[Float[Array, "grains 3"], ContactForces, Float[Array, "B 3"]]:
    """Generalised forces ``(Fx, Fy, Mz)`` (N, N, N m per m thickness) on the grains at time
    ``t`` (s), poses ``q`` and velocities ``v`` ``(grains, 3)``, from the contact list and
    gravity; with the contact forces and the loads on the boundary bodies (their reactions).
    ``h`` (s) is the step of the stick law."""
    q_all, v_all = all_bodies(scene, t, q, v)
    cf = evaluate(scene, contacts, q_all, v_all, h)
    total = body_loads(scene.n_bodies, q_all, cf)
    g = scene.n_grains
    grain = total[:g]
    if scene.config.gravity:
        with jax.named_scope("gravity"):
            grain = grain.at[:, 1].add(-scene.shapes.mass[:g] * scene.params.g)
    return grain, cf, total[g:]


def fresh_loads(scene: Scene, t, q, v, cs: ContactState, h):
    """:func:`loads` with the contacts detected at ``(t, q)`` from ``cs``; also returns the
    contact list and the contact state after detection (history not yet committed)."""
    q_all, _ = all_bodies(scene, t, q, v)
    found, cs = detect(scene, q_all, cs)
    load, cf, reactions = loads(scene, t, q, v, found, h)
    return load, cf, reactions, found, cs


def accelerations(scene: Scene, load: Float[Array, "grains 3"]) -> Float[Array, "grains 3"]:
    """``M^{-1} F`` for the grains."""
    g = scene.n_grains
    inv = jnp.stack([scene.shapes.inv_mass[:g]] * 2 + [scene.shapes.inv_inertia[:g]], axis=1)
    return load * inv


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
