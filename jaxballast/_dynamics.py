"""Equations of motion of the grains: ``M a = F_contact(q, v) + F_gravity``.

Per grain ``q = (x, y, phi)``, ``M = diag(m, m, J)``; boundaries follow their prescribed
:class:`Motion`. This module evaluates loads and accelerations; integrators step them.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._contacts import ContactState, update_contacts
from ._forces import ContactForces, body_loads
from ._scene import Scene

__all__ = ["Kin", "boundary_state", "loads", "accelerations"]


class Kin(eqx.Module):
    """The integrated variables ``y`` of the grains: poses `q` ``(grains, 3)`` (m, m, rad),
    velocities `v` ``(grains, 3)`` (m/s, m/s, rad/s) and a float `status` (0 = fine; > 0 a
    flag of :class:`Status` was raised and the solve stops)."""

    q: Float[Array, "grains 3"]
    v: Float[Array, "grains 3"]
    status: Float[Array, ""]


class Status:
    """Bits of :attr:`Kin.status`."""

    OVERFLOW = 1
    NONFINITE = 2
    NEWTON = 4  # an implicit step's Newton iteration did not converge (step accepted)
    SOLVER = 8  # the adaptive solver did not reach t_end: max_steps or step-size underflow
    HARD = OVERFLOW | NONFINITE | SOLVER  # bits that stop a solve (the result is not valid)


def boundary_state(scene: Scene, t) -> tuple[Float[Array, "B 3"], Float[Array, "B 3"]]:
    """Poses and velocities of the boundary bodies at time ``t``."""
    if scene.config.moving_boundaries:
        with jax.named_scope("moving_boundaries"):
            return scene.motion(t)
    return scene.motion.at_rest()


def all_bodies(scene: Scene, t, q, v):
    """Grain and boundary poses and velocities stacked ``(bodies, 3)``."""
    qb, vb = boundary_state(scene, t)
    return jnp.concatenate([q, qb.astype(q.dtype)]), jnp.concatenate([v, vb.astype(v.dtype)])


def loads(
    scene: Scene, t, q, v, cs: ContactState, h
) -> tuple[Float[Array, "grains 3"], ContactForces, ContactState, Float[Array, "B 3"]]:
    """Generalised forces on the grains ``(Fx, Fy, Mz)`` (N, N, N m per m thickness) and on
    the boundary bodies (their reactions), with the contact forces and the new contact state."""
    q_all, v_all = all_bodies(scene, t, q, v)
    cf, cs = update_contacts(scene, q_all, v_all, cs, h)
    total = body_loads(scene.n_bodies, q_all, cf)
    g = scene.n_grains
    grain = total[:g]
    if scene.config.gravity:
        with jax.named_scope("gravity"):
            grain = grain.at[:, 1].add(-scene.shapes.mass[:g] * scene.params.g)
    return grain, cf, cs, total[g:]


def accelerations(scene: Scene, load: Float[Array, "grains 3"]) -> Float[Array, "grains 3"]:
    """``M^{-1} F`` for the grains."""
    g = scene.n_grains
    inv = jnp.stack([scene.shapes.inv_mass[:g]] * 2 + [scene.shapes.inv_inertia[:g]], axis=1)
    return load * inv


def kinetic_energy(scene: Scene, v: Float[Array, "grains 3"]) -> Float[Array, ""]:
    """Total kinetic energy of the grains (J per m thickness)."""
    g = scene.n_grains
    m, j = scene.shapes.mass[:g], scene.shapes.inertia[:g]
    return 0.5 * jnp.sum(m * (v[:, 0] ** 2 + v[:, 1] ** 2) + j * v[:, 2] ** 2)
