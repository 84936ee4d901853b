r"""Contact kinematics and force laws: linear viscoelastic normal force, Coulomb friction.

Convention: the vertex ``x`` of body A lies behind edge ``k`` of body B;
``n`` is B's outward edge normal, ``t = e_k`` its edge direction and
``v_rel = v_A(P) - v_B(P)`` at the contact point ``P = x + (Delta/2) n`` (applied to both
bodies, so force pairs are collinear and angular momentum is conserved).

Normal force on A, along ``n``:

.. math::  \lambda = \max(0,\ c\Delta + \mu\dot\Delta),\quad c = m^* k_c^2,\quad
           \mu = 2\beta\sqrt{c\,m^*},\quad m^* = (1/m_A + 1/m_B)^{-1}

with ``dDelta/dt`` the exact time derivative of ``Delta(q)`` (``jax.jvp``). Friction along
``t``: elastic stick ``F* = -(k_t xi* + d_t v_t)`` with ``k_t = kappa_t c``,
``d_t = 2 beta sqrt(k_t m*)``, ``xi* = xi + v_t h``, capped at ``f lambda`` (Cundall-Strack);
or the history-free ``-f lambda v_t / sqrt(v_t^2 + v_eps^2)``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._config import Params, PhysicsConfig
from ._geometry import Shapes, rotate, rotate_by, rotation

__all__ = [
    "add_to_pairs",
    "ContactList",
    "ContactForces",
    "contact_kinematics",
    "normal_force",
    "friction_force",
    "contact_forces",
    "body_loads",
    "dashpots",
    "depth",
]


def _perp(a):
    return jnp.stack([-a[..., 1], a[..., 0]], -1)


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def depth(qa, qb, rho_a, rho_b, e_b):
    """Depth ``Delta = nu . (x - p)`` of A's vertex behind B's edge line, and the geometry.
    ``x - p`` is summed as ``(c_A - c_B) + (r_A - r_B)`` (centroids first, then the rotated
    offsets): numbers of a grain's size, not of the world coordinates, which in float32 round
    at about the depth of a resting contact a few metres from the origin."""
    r_a = rotate(qa[2], rho_a)
    turn_b = rotation(qb[2])  # once for B's two vectors
    e = rotate_by(turn_b, e_b)
    nu = _perp(e)
    d = (qa[:2] - qb[:2]) + (r_a - rotate_by(turn_b, rho_b))
    return _dot(nu, d), (qa[:2] + r_a, e)


def contact_kinematics(qa, qb, va, vb, rho_a, rho_b, e_b):
    """One contact: ``(Delta, dDelta/dt, point (2,), n (2,), t (2,), v_t)``.

    ``qa, qb, va, vb`` are ``(3,)`` poses and velocities of the vertex owner A and the edge owner
    B; ``rho_a`` the vertex, ``rho_b`` the edge start and ``e_b`` the edge direction in their
    body frames.
    """
    fun = lambda qa_, qb_: depth(qa_, qb_, rho_a, rho_b, e_b)
    (delta, (x, e)), (ddelta, _) = jax.jvp(fun, (qa, qb), (va, vb))
    n = -_perp(e)
    point = x + 0.5 * delta * n
    vel = lambda q, v: v[:2] + v[2] * _perp(point - q[:2])
    v_rel = vel(qa, va) - vel(qb, vb)
    return delta, ddelta, point, n, e, _dot(e, v_rel)


def normal_force(delta, ddelta, m_star, params: Params, config: PhysicsConfig):
    """Normal force magnitude ``lambda`` (N per m thickness) for depth ``delta`` (m)."""
    c = m_star * params.k_c**2
    lam = c * delta
    if config.damping:
        with jax.named_scope("damping"):
            damp = _dashpot(params, m_star) * ddelta
            if config.onset_ramp:
                damp = damp * jnp.minimum(1.0, delta / params.ramp)
            lam = lam + damp
    if config.clip_tension:
        lam = jnp.maximum(lam, 0.0)
    return lam


def _dashpot(params: Params, m_star):
    """The normal dashpot coefficient ``mu = 2 beta sqrt(c m*)`` (N s/m per m)."""
    return 2.0 * params.beta * jnp.sqrt(m_star * params.k_c**2 * m_star)


def _stick_spring(params: Params, m_star):
    """The stick spring ``k_t = kappa_t c`` (N/m per m)."""
    return params.kappa_t * m_star * params.k_c**2


def _stick_dashpot(params: Params, m_star, k_t):
    """The stick dashpot ``d_t = 2 beta sqrt(k_t m*)`` (N s/m per m)."""
    return 2.0 * params.beta * jnp.sqrt(k_t * m_star)


def friction_force(lam, v_t, xi, m_star, h, params: Params, config: PhysicsConfig):
    """Tangential force along ``t`` and the new stick displacement ``xi`` (m).

    ``stick_slip``: trial ``F* = -(k_t (xi + v_t h) + d_t v_t)``; stick if ``|F*| <= f lambda``,
    else slide at ``f lambda`` in the trial direction and reset ``xi = -F_t / k_t``.
    ``regularized``: ``-f lambda v_t / sqrt(v_t^2 + v_eps^2)``, ``xi`` unchanged.
    """
    cap = params.friction * jnp.maximum(lam, 0.0)
    if config.friction == "regularized":
        return -cap * v_t / jnp.sqrt(v_t**2 + params.v_eps**2), xi
    k_t = _stick_spring(params, m_star)
    xi_trial = xi + v_t * h
    trial = -k_t * xi_trial
    if config.damping:
        with jax.named_scope("damping"):
            trial = trial - _stick_dashpot(params, m_star, k_t) * v_t
    stick = jnp.abs(trial) <= cap
    f_t = jnp.where(stick, trial, cap * jnp.sign(trial))
    return f_t, jnp.where(stick, xi_trial, -f_t / k_t)


class ContactList(eqx.Module):
    """A compact list of vertex contacts, capacity ``C``: what detection finds and the force
    law evaluates.

    - `body_a` vertex owner, `body_b` edge owner, `vertex` (of A), `edge` (of B) ``(C,)``.
    - `mask` ``(C,)``: the entry holds a contact that acts.
    - `xi` ``(C,)``: the stick displacement (m) carried into the step.
    - `pair` ``(C,)``: row of the contact's body pair in the pair list (entries of one pair
      are adjacent: the list is sorted by slot).
    - `slot` ``(C,)``: the flat history slot (``n_slots`` for empty entries).
    - `touching` ``(C,)``: the vertex penetrated where the list was made. A listed contact
      that did not (an approaching one, within ``capacity.gap``) acts only while
      ``Delta > 0``; a touching one acts by the force law wherever the list is evaluated (an
      implicit step keeps its list through the Newton iteration, and the clipped law
      ``max(0, c Delta + mu dDelta)`` switches it off continuously). ``None``: every listed
      contact is touching.
    """

    body_a: Int[Array, " C"]
    body_b: Int[Array, " C"]
    vertex: Int[Array, " C"]
    edge: Int[Array, " C"]
    mask: Bool[Array, " C"]
    xi: Float[Array, " C"]
    pair: Int[Array, " C"]
    slot: Int[Array, " C"]
    touching: Bool[Array, " C"] | None = None

    @property
    def capacity(self) -> int:
        return self.body_a.shape[0]


class ContactForces(eqx.Module):
    """Forces of a compact contact list, capacity ``C`` (force and point per contact).

    `body_a`, `body_b` ``(C,)``: vertex owner and edge owner; `mask` ``(C,)``; `pair` ``(C,)``
    the pair-list row (see :class:`ContactList`); `point` ``(C, 2)`` (m); `normal` ``(C, 2)``
    outward normal of B's edge; `depth` ``(C,)`` (m); `normal_force` ``(C,)`` and
    `tangential_force` ``(C,)`` (N per m); `force` ``(C, 2)`` total force on A (B gets
    ``-force``); `xi` ``(C,)`` new stick displacement (m); `stick` ``(C,)``.
    """

    body_a: Int[Array, " C"]
    body_b: Int[Array, " C"]
    mask: Bool[Array, " C"]
    point: Float[Array, "C 2"]
    normal: Float[Array, "C 2"]
    depth: Float[Array, " C"]
    normal_force: Float[Array, " C"]
    tangential_force: Float[Array, " C"]
    force: Float[Array, "C 2"]
    xi: Float[Array, " C"]
    stick: Bool[Array, " C"]
    pair: Int[Array, " C"] | None = None


def contact_forces(
    shapes: Shapes,
    params: Params,
    config: PhysicsConfig,
    q: Float[Array, "bodies 3"],
    v: Float[Array, "bodies 3"],
    contacts: ContactList,
    h: Float[Array, ""],
) -> ContactForces:
    """Evaluate every contact of a compact list (vmapped) for body poses ``q`` and
    velocities ``v`` ``(bodies, 3)``; ``h`` is the step (s) used by the stick law.

    Which listed contacts act: see :attr:`ContactList.touching` (an approaching contact,
    listed before it touches, has no force and no stick displacement until it does; with
    unclipped tension a contact acts only while ``Delta > 0``). The returned `mask` holds
    the acting ones."""
    c = contacts
    body_a, body_b, mask = c.body_a, c.body_b, c.mask
    kin = jax.vmap(contact_kinematics)(
        q[body_a],
        q[body_b],
        v[body_a],
        v[body_b],
        shapes.rho[body_a, c.vertex],
        shapes.rho[body_b, c.edge],
        shapes.e[body_b, c.edge],
    )
    delta, ddelta, point, n, t, v_t = kin
    m_star = 1.0 / (shapes.inv_mass[body_a] + shapes.inv_mass[body_b])
    if not config.clip_tension:  # see ContactList.touching
        mask = mask & (delta > 0.0)
    elif c.touching is not None:
        mask = mask & ((delta > 0.0) | c.touching)
    lam = jnp.where(mask, normal_force(delta, ddelta, m_star, params, config), 0.0)
    force = lam[:, None] * n
    f_t = jnp.zeros_like(lam)
    stick = jnp.zeros_like(mask)
    new_xi = jnp.zeros_like(c.xi)
    if config.friction != "none":
        with jax.named_scope("friction"):
            f_t, new_xi = friction_force(lam, v_t, c.xi, m_star, h, params, config)
            f_t = jnp.where(mask, f_t, 0.0)
            new_xi = jnp.where(mask, new_xi, 0.0)
            stick = mask & (jnp.abs(f_t) < params.friction * lam)
            force = force + f_t[:, None] * t
    return ContactForces(
        body_a, body_b, mask, point, n, jnp.where(mask, delta, 0.0), lam, f_t, force, new_xi,
        stick, c.pair,
    )  # fmt: skip


def body_loads(
    n_bodies: int, q: Float[Array, "bodies 3"], cf: ContactForces
) -> Float[Array, "bodies 3"]:
    """Sum contact forces and torques about each centroid: ``(Fx, Fy, Mz)`` per body."""
    fa = cf.force
    arm_a = cf.point - q[cf.body_a, :2]
    arm_b = cf.point - q[cf.body_b, :2]
    load_a = jnp.concatenate([fa, _cross(arm_a, fa)[:, None]], 1)
    load_b = jnp.concatenate([-fa, -_cross(arm_b, fa)[:, None]], 1)
    return add_to_pairs(jnp.zeros((n_bodies, 3), fa.dtype), cf.body_a, cf.body_b, load_a, load_b)


def add_to_pairs(out, body_a, body_b, on_a, on_b):
    """``out.at[body_a].add(on_a).at[body_b].add(on_b)`` as one scatter of both halves (the
    same sums in the same order): two scatters made XLA compute their shared inputs twice,
    once in each scatter's fusion."""
    return out.at[jnp.concatenate([body_a, body_b])].add(jnp.concatenate([on_a, on_b]))


def dashpots(
    shapes: Shapes, params: Params, config: PhysicsConfig, cf: ContactForces
) -> tuple[Float[Array, " C"], Float[Array, " C"]]:
    """The dashpot coefficients acting in each contact of `cf` (N s/m per m): normal
    ``mu`` (times the onset ramp) where the contact acts and its normal force is not
    clipped to 0, and tangential ``d_t`` where it sticks (``stick_slip`` friction); 0
    elsewhere, and both 0 without damping. The force on A is ``-mu dDelta/dt n - d_t v_t t``
    from these terms: what an implicit treatment of the dashpot takes implicitly."""
    zero = jnp.zeros_like(cf.normal_force)
    if not config.damping:
        return zero, zero
    m_star = 1.0 / (shapes.inv_mass[cf.body_a] + shapes.inv_mass[cf.body_b])
    mu = _dashpot(params, m_star)
    if config.onset_ramp:
        mu = mu * jnp.minimum(1.0, cf.depth / params.ramp)
    acting = cf.mask & (cf.normal_force > 0.0) if config.clip_tension else cf.mask
    mu = jnp.where(acting, mu, 0.0)
    if config.friction != "stick_slip":
        return mu, zero
    d_t = _stick_dashpot(params, m_star, _stick_spring(params, m_star))
    return mu, jnp.where(cf.stick, d_t, 0.0)
