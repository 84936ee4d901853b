r"""Park's implicit method (fixed or adaptive step, and BDF2) with a block-diagonal Newton
iteration.

Park (1975) averages BDF2 and BDF3 and applies the formula to both the poses and the
velocities (numerics.md §1.1):

.. math::  v_{n+1} = \frac{10 q_{n+1} - 15 q_n + 6 q_{n-1} - q_{n-2}}{6h},\qquad
           a_{n+1} = \frac{10 v_{n+1} - 15 v_n + 6 v_{n-1} - v_{n-2}}{6h}

With the history terms ``hq = -(15 q_n - 6 q_{n-1} + q_{n-2}) / (6h)`` (and ``hv`` alike),
``a1 = 5/3`` and ``a0 = 25/9``: ``v(q) = (a1/h) q + hq``, ``a(q) = (a0/h^2) q + (a1/h) hq + hv``,
and every step solves

.. math::  R(q) = M a(q) - F(q, v(q), t_{n+1}) = 0

for the ``3 N`` grain coordinates. Order 2, A-stable, with a little numerical damping of the
fast (contact) modes.

- **Topology frozen per step** at the predictor ``q^P = 3 q_n - 3 q_{n-1} + q_{n-2}``: the
  compact contact list (pairs, vertex to edge assignment, friction history ``xi_n``) is
  detected once; iterations update the depth, its rate, which contacts act (with clipped
  tension a listed contact acts while ``max(0, c Delta + mu dDelta) > 0``, a continuous
  law; with ``depth_mask`` or unclipped tension only while ``Delta > 0``) and the stick/slip
  return map. The new ``xi`` (from the last residual evaluation) is stored in the contact
  slots after the iteration, as :func:`update_contacts` does.
- **Newton** ``q <- q - G^{-1} R`` with the full residual and, by `jacobian`: ``"block"``
  per-body ``3 x 3`` blocks ``G_i = M_i a0/h^2 - (a1/h) C_ii - K_ii`` (``K_ii``, ``C_ii`` the
  derivatives of the contact loads on body i with respect to its own ``q_i`` and ``qdot_i``,
  cross terms dropped: block-Jacobi, linear convergence); ``"none"`` ``G = M a0/h^2``
  (fixed point); ``"dense"`` the full ``3N x 3N`` Jacobian (small N only). The fixed point
  is the exact Park solution whatever ``G`` is; ``G`` is stop-gradiented. By default
  (`refresh` ``"step"``) ``G`` is built at the predictor, rebuilt at the first iterate and
  after any slow iteration (``theta > 0.5``), and otherwise reused (a chord iteration, as
  diffrax's ``VeryChord``): building the blocks (a ``jacfwd`` per contact) costs far more
  than a residual; ``"iteration"`` rebuilds it at every iterate.
- **Stop test** (Hairer and Wanner, numerics.md §1.3): ``theta_k = |dq_k| / |dq_{k-1}|``;
  converged when ``eta_k |dq_k| <= kappa`` with ``eta_k = theta_k / (1 - theta_k)``, at the
  first iteration when ``|dq_0| <= kappa`` (no rate is carried over from the last step: a
  contact that opens or closes changes it), or when ``|dq_k| <= 1e-3 kappa`` (round-off).
  The norm is the max over grains of ``|dq| / (atol + rtol |q|)``, the angle measured as arc
  length at the circumradius (m). When ``theta_k > 0.9`` the iteration takes half the step
  instead (the contact and stick/slip switches make it cycle between two iterates with
  ``theta = 1``, and the half step lands between them) and goes on. Failure: ``max_iters``
  iterations without convergence. With a constant step a failed step is accepted,
  counted and flagged with :data:`NEWTON`; with an adaptive controller its error estimate
  is ``inf`` and the controller rejects it.
- **Adaptive step** (numerics.md §1.2): the Milne estimate ``E = (y_{n+1} - y^P)/11`` of
  ``q`` and ``v`` (corrector error ``h^3 y'''/10``, predictor error ``-h^3 y'''``) is the
  ``y_error`` of every step, for a diffrax controller (error order 3); when the step
  changes from ``h`` to ``r h`` the history is resampled on the quadratic through the three
  stored points (:func:`resample_history`).
- **BDF2** (``method="bdf2"``): the same machinery with ``v_{n+1} = (3 q_{n+1} - 4 q_n +
  q_{n-1})/(2h)`` and ``a_{n+1}`` from ``v`` likewise (``a1 = 3/2``, ``a0 = 9/4``); local
  error ``2 h^3 y'''/9``, so ``E = 2 (y_{n+1} - y^P)/11``. Twice Park's error constant and
  more numerical damping: a reference for comparisons.
- **Start:** a Taylor history at ``t0`` with ``a_0 = M^{-1} F(q_0, v_0)``:
  ``q_{-j} = q_0 - j h v_0 + (j h)^2 a_0 / 2``, ``v_{-j} = v_0 - j h a_0`` (numerics.md §1.2).

Reference: K. C. Park, "An improved stiffly stable method for direct integration of
nonlinear structural dynamic equations", J. Appl. Mech. 42 (1975) 464-470.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, Literal

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._contacts import ContactState, _maybe_rebuild, all_pairs, init_contacts, update_contacts
from .._dynamics import Kin, Status, accelerations, all_bodies, loads
from .._forces import ContactForces, _depth, body_loads, contact_forces
from .._scene import Scene
from ._explicit import status_code

__all__ = [
    "NEWTON",
    "Park",
    "ParkState",
    "FrozenContacts",
    "freeze_contacts",
    "frozen_forces",
    "park_residual",
    "park_state",
    "park_solve",
    "resample_history",
]

NEWTON = Status.NEWTON
"""Status bit: a Newton iteration of a step did not converge (the step was accepted: constant
step only; an adaptive controller rejects such steps)."""

A1 = 5.0 / 3.0
A0 = 25.0 / 9.0
Method = Literal["park", "bdf2"]
_A1 = {"park": A1, "bdf2": 1.5}  # a1 of each method
_A0 = {"park": A0, "bdf2": 2.25}  # a0 = a1^2
_SAME_STEP = 1e-10  # relative step change below which the history is kept (round-off)
_MILNE = {"park": 1.0 / 11.0, "bdf2": 2.0 / 11.0}  # E = _MILNE (y_{n+1} - y^P)
_THETA_MAX = 0.9  # above: the iteration is too slow or cycling; take a half step
_REFRESH = 0.5  # refresh="step": rebuild the matrix after an iteration slower than this
_FLOOR = 1e-3  # increments below this fraction of kappa count as converged (round-off)
JacobianKind = Literal["block", "none", "dense"]
Refresh = Literal["step", "iteration"]


class ParkState(eqx.Module):
    """Solver state of :class:`Park`.

    `contacts`: the :class:`ContactState`; `q1`, `q2`, `v1`, `v2` ``(grains, 3)`` the history
    ``q_{n-1}``, ``q_{n-2}``, ``v_{n-1}``, ``v_{n-2}`` (poses m, m, rad; velocities m/s, rad/s);
    `h` the step (s) the history is spaced at (the adaptive version resamples the history
    when the step changes); `iters` Newton iterations of the last step; `total_iters` all
    iterations so far; `failed` steps whose iteration did not converge (accepted anyway, in
    fixed-step mode); `steps` accepted steps (a rejected step leaves the state unchanged,
    so ``num_steps - steps`` of a diffrax solve is the number of rejected steps).
    """

    contacts: ContactState
    q1: Float[Array, "grains 3"]
    q2: Float[Array, "grains 3"]
    v1: Float[Array, "grains 3"]
    v2: Float[Array, "grains 3"]
    h: Float[Array, ""]
    iters: Int[Array, ""]
    total_iters: Int[Array, ""]
    failed: Int[Array, ""]
    steps: Int[Array, ""]

    @property
    def flags(self):
        """The contact :class:`Flags` (so code reading ``state.contacts.flags`` works)."""
        return self.contacts.flags


class FrozenContacts(eqx.Module):
    """A compact contact list fixed for one step (capacity ``C``).

    `body_a` vertex owner, `body_b` edge owner, `vertex`, `edge` ``(C,)`` indices; `listed`
    ``(C,)`` whether the entry holds a contact found at the predictor; `slot` ``(C,)`` its flat
    slot in the :class:`ContactState` (``n_slots`` for empty entries); `xi` ``(C,)`` the stick
    displacement ``xi_n`` (m) carried into the step; `depth_mask` (static) whether a listed
    contact acts only while ``Delta > 0``.
    """

    body_a: Int[Array, " C"]
    body_b: Int[Array, " C"]
    vertex: Int[Array, " C"]
    edge: Int[Array, " C"]
    listed: Bool[Array, " C"]
    slot: Int[Array, " C"]
    xi: Float[Array, " C"]
    depth_mask: bool = eqx.field(static=True, default=False)


# --- the frozen contact list ---------------------------------------------------------------


def freeze_contacts(
    scene: Scene, q_all: Float[Array, "bodies 3"], cs: ContactState, depth_mask: bool = False
) -> tuple[FrozenContacts, ContactState]:
    """Detect the contacts at body poses ``q_all`` (rebuilding the neighbour list when due)
    and return the compact list with its friction history ``xi_n``, without evaluating forces.

    The detection is that of :func:`update_contacts` (its forces are unused and compiled
    away): a slot is listed when it is given an edge. The returned state has the updated pair
    list and flags and the old slot history (written by :func:`_store_history`)."""
    cs = _maybe_rebuild(scene, q_all[: scene.n_grains], cs)
    zero = jnp.zeros((), q_all.dtype)
    _, found = update_contacts(scene, q_all, jnp.zeros_like(q_all), cs, zero)
    n_slots = found.edge.shape[0]
    (slot,) = jnp.nonzero(found.edge >= 0, size=scene.capacity.contacts, fill_value=n_slots)
    listed = slot < n_slots
    s = jnp.minimum(slot, n_slots - 1)
    nv = scene.shapes.max_vertices
    pair, direction, vertex = s // (2 * nv), (s // nv) % 2, s % nv
    idx, _ = all_pairs(scene, q_all, cs)
    edge = jnp.where(listed, found.edge[s], 0)
    xi = jnp.where(listed & (cs.edge[s] == edge), cs.xi[s], 0.0)
    body_a, body_b = idx[pair, direction], idx[pair, 1 - direction]
    frozen = FrozenContacts(body_a, body_b, vertex, edge, listed, slot, xi, depth_mask)
    return frozen, ContactState(cs.pairs, cs.q_ref, cs.xi, cs.edge, found.flags)


def _store_history(cs: ContactState, fc: FrozenContacts, cf: ContactForces) -> ContactState:
    """Write the new stick displacements and edges back to their slots (others are reset)."""
    xi = jnp.zeros_like(cs.xi).at[fc.slot].set(cf.xi, mode="drop")
    edge = jnp.full_like(cs.edge, -1).at[fc.slot].set(jnp.where(cf.mask, fc.edge, -1), mode="drop")
    return ContactState(cs.pairs, cs.q_ref, xi, edge, cs.flags)


def _depths(scene: Scene, fc: FrozenContacts, q_all) -> Float[Array, " C"]:
    sh = scene.shapes
    rho_a, rho_b = sh.rho[fc.body_a, fc.vertex], sh.rho[fc.body_b, fc.edge]
    one = lambda qa, qb, ra, rb, eb: _depth(qa, qb, ra, rb, eb)[0]
    return jax.vmap(one)(q_all[fc.body_a], q_all[fc.body_b], rho_a, rho_b, sh.e[fc.body_b, fc.edge])


def _acting(scene: Scene, fc: FrozenContacts, q_all) -> Bool[Array, " C"]:
    """Which listed contacts may act: all of them (the clipped law ``max(0, c Delta + mu
    dDelta)`` switches them off, continuously), or those with ``Delta > 0`` when
    ``fc.depth_mask`` or when tension is not clipped."""
    if fc.depth_mask or not scene.config.clip_tension:
        return fc.listed & (_depths(scene, fc, q_all) > 0.0)
    return fc.listed


def frozen_forces(scene: Scene, fc: FrozenContacts, q_all, v_all, h) -> ContactForces:
    """Forces of the frozen list at body poses and velocities ``(bodies, 3)``: a listed
    contact acts as :func:`_acting` says; ``h`` (s) is the step of the stick law."""
    mask = _acting(scene, fc, q_all)
    return contact_forces(
        scene.shapes, scene.params, scene.config, q_all, v_all,
        fc.body_a, fc.body_b, fc.vertex, fc.edge, mask, fc.xi, h,
    )  # fmt: skip


def _grain_forces(scene: Scene, fc: FrozenContacts, t, q, v, h):
    """Contact plus gravity loads on the grains ``(grains, 3)`` (N, N, N m per m) and the
    contact forces."""
    q_all, v_all = all_bodies(scene, t, q, v)
    cf = frozen_forces(scene, fc, q_all, v_all, h)
    load = body_loads(scene.n_bodies, q_all, cf)[: scene.n_grains]
    if scene.config.gravity:
        load = load.at[:, 1].add(-scene.shapes.mass[: scene.n_grains] * scene.params.g)
    return load, cf


def _mass(scene: Scene) -> Float[Array, "grains 3"]:
    g = scene.n_grains
    return jnp.stack([scene.shapes.mass[:g]] * 2 + [scene.shapes.inertia[:g]], axis=1)


# --- Park's formulas ----------------------------------------------------------------------


class _History(eqx.Module):
    """The known part of one step: ``hq``, ``hv`` ``(grains, 3)``, the predictors of ``q``
    and ``v``, ``h`` and the method's ``a1`` (``a0 = a1^2``)."""

    hq: Float[Array, "grains 3"]
    hv: Float[Array, "grains 3"]
    q_pred: Float[Array, "grains 3"]
    h: Float[Array, ""]
    v_pred: Float[Array, "grains 3"] | None = None
    a1: float = eqx.field(static=True, default=A1)
    a0: float = eqx.field(static=True, default=A0)

    def velocity(self, q):
        return (self.a1 / self.h) * q + self.hq

    def acceleration(self, q):
        return (self.a0 / self.h**2) * q + (self.a1 / self.h) * self.hq + self.hv


def _known_part(y0, y1, y2, h, method: Method):
    """The history term ``hy`` of ``y' = (a1/h) y_{n+1} + hy`` ``(grains, 3)``."""
    if method == "bdf2":
        return -(4.0 * y0 - y1) / (2.0 * h)
    return -(15.0 * y0 - 6.0 * y1 + y2) / (6.0 * h)


def _history(q0, v0, st: ParkState, h, method: Method = "park") -> _History:
    """The known part of a step of ``h`` (s) from ``(q0, v0)`` and the history of ``st``
    (spaced at ``h``: resample it first, :func:`resample_history`)."""
    hq = _known_part(q0, st.q1, st.q2, h, method)
    hv = _known_part(v0, st.v1, st.v2, h, method)
    pred = lambda y0, y1, y2: 3.0 * y0 - 3.0 * y1 + y2
    return _History(
        hq, hv, pred(q0, st.q1, st.q2), h, pred(v0, st.v1, st.v2), _A1[method], _A0[method]
    )  # fmt: skip


def resample_history(y0, y1, y2, r):
    """The history ``(y_{n-1}, y_{n-2})`` respaced from step ``h`` to ``r h``: values at
    ``tau = -r`` and ``-2 r`` of the quadratic through ``y_n, y_{n-1}, y_{n-2}`` (``tau =
    (t - t_n)/h``; numerics.md §1.2):

    .. math::  y(\tau) = y_n + \tau (3y_n - 4y_{n-1} + y_{n-2})/2
               + \tau^2 (y_n - 2y_{n-1} + y_{n-2})/2

    Any array shapes (broadcast with ``r``); exact for quadratic trajectories."""
    d1 = 0.5 * (3.0 * y0 - 4.0 * y1 + y2)
    d2 = 0.5 * (y0 - 2.0 * y1 + y2)
    at = lambda tau: y0 + tau * d1 + tau**2 * d2
    return at(-r), at(-2.0 * r)


def _respaced(q0, v0, st: ParkState, h) -> ParkState:
    """``st`` with its history resampled to step ``h`` (s) when ``h != st.h`` beyond
    round-off (relative 1e-10: a constant step ``t1 - t0`` varies by a few ulp), with static
    shapes (both branches are computed, one is selected)."""
    r = h / st.h
    change = jnp.abs(r - 1.0) > _SAME_STEP
    q1, q2 = resample_history(q0, st.q1, st.q2, r)
    v1, v2 = resample_history(v0, st.v1, st.v2, r)
    pick = lambda new, old: jnp.where(change, new, old)
    return dataclasses.replace(
        st, q1=pick(q1, st.q1), q2=pick(q2, st.q2), v1=pick(v1, st.v1), v2=pick(v2, st.v2),
        h=jnp.asarray(h, st.h.dtype),
    )  # fmt: skip


def park_residual(scene: Scene, fc: FrozenContacts, t1, q, hist: _History):
    """``R(q) = M a(q) - F(q, v(q), t1)`` ``(grains, 3)`` (N, N, N m per m) on the frozen
    list, and the contact forces."""
    load, cf = _grain_forces(scene, fc, t1, q, hist.velocity(q), hist.h)
    return _mass(scene) * hist.acceleration(q) - load, cf


def taylor_history(scene: Scene, t0, q0, v0, cs: ContactState, h) -> ParkState:
    """A fresh :class:`ParkState`: Taylor history at ``t0`` spaced at step ``h`` (s), with the
    acceleration from the explicit forces (friction history of ``cs``, no stick increment)."""
    load, _, _, _ = loads(scene, t0, q0, v0, cs, jnp.zeros((), q0.dtype))
    a = accelerations(scene, load)
    back = lambda j: (q0 - j * h * v0 + 0.5 * (j * h) ** 2 * a, v0 - j * h * a)
    (q1, v1), (q2, v2) = back(1.0), back(2.0)
    zero = jnp.zeros((), jnp.int32)
    h = jnp.asarray(h, q0.dtype)
    return ParkState(cs, q1, q2, v1, v2, h, zero, zero, zero, zero)


# --- iteration matrices -------------------------------------------------------------------


def _contact_blocks(scene: Scene, fc: FrozenContacts, q_all, v_all, h):
    """``K_ii``, ``C_ii`` ``(bodies, 3, 3)``: derivatives of each contact's load on its two
    bodies with respect to the same body's pose and velocity, summed per body."""
    mask = _acting(scene, fc, q_all)

    def one(a, b, vertex, edge, on, xi):
        two = jnp.stack([a, b])
        sub = jax.tree_util.tree_map(lambda x: x[two], scene.shapes)
        col = lambda x: jnp.reshape(x, (1,))
        i0, i1 = jnp.zeros(1, jnp.int32), jnp.ones(1, jnp.int32)

        def load(q2, v2):
            cf = contact_forces(
                sub, scene.params, scene.config, q2, v2, i0, i1, col(vertex), col(edge),
                col(on), col(xi), h,
            )  # fmt: skip
            return body_loads(2, q2, cf)

        jq, jv = jax.jacfwd(load, argnums=(0, 1))(q_all[two], v_all[two])
        own = lambda j: jnp.stack([j[0, :, 0, :], j[1, :, 1, :]])
        return own(jq), own(jv)

    kb, cb = jax.vmap(one)(fc.body_a, fc.body_b, fc.vertex, fc.edge, mask, fc.xi)
    total = lambda blk: (
        jnp.zeros((scene.n_bodies, 3, 3), blk.dtype).at[fc.body_a].add(blk[:, 0])
        .at[fc.body_b].add(blk[:, 1])
    )  # fmt: skip
    return total(kb), total(cb)


def block_matrix(scene: Scene, fc: FrozenContacts, t1, q, hist: _History):
    """Per-grain blocks ``G_i = M_i a0/h^2 - (a1/h) C_ii - K_ii`` ``(grains, 3, 3)`` (the
    method's ``a1``, ``a0`` from `hist`)."""
    q_all, v_all = all_bodies(scene, t1, q, hist.velocity(q))
    k, c = _contact_blocks(scene, fc, q_all, v_all, hist.h)
    g = scene.n_grains
    m = jax.vmap(jnp.diag)(_mass(scene)) * (hist.a0 / hist.h**2)
    return m - (hist.a1 / hist.h) * c[:g] - k[:g]


def iteration_matrix(kind: JacobianKind, scene, fc, t1, q, hist):
    """The iteration matrix at ``q``, ready to apply: ``None`` (``"none"``), the inverse
    blocks ``G_i^{-1}`` ``(grains, 3, 3)`` (``"block"``) or the LU factors of the dense
    ``3N x 3N`` Jacobian (``"dense"``). Stop-gradiented: it changes only the rate."""
    if kind == "none":
        return None
    if kind == "block":
        return jax.lax.stop_gradient(jnp.linalg.inv(block_matrix(scene, fc, t1, q, hist)))
    fun = lambda x: park_residual(scene, fc, t1, x.reshape(q.shape), hist)[0].reshape(-1)
    jac = jax.lax.stop_gradient(jax.jacfwd(fun)(q.reshape(-1)))
    return jax.scipy.linalg.lu_factor(jac)


def _apply(kind: JacobianKind, scene, hist, mat, r):
    """The increment ``-G^{-1} R`` ``(grains, 3)`` for a matrix from :func:`iteration_matrix`."""
    if kind == "none":
        return -r / (_mass(scene) * (hist.a0 / hist.h**2))
    if kind == "block":
        return -jnp.einsum("gij,gj->gi", mat, r)
    return -jax.scipy.linalg.lu_solve(mat, r.reshape(-1)).reshape(r.shape)


def _increment(kind: JacobianKind, scene, fc, t1, q, hist, r):
    """The Newton increment ``-G^{-1} R`` ``(grains, 3)`` with the matrix built at ``q``."""
    return _apply(kind, scene, hist, iteration_matrix(kind, scene, fc, t1, q, hist), r)


# --- the Newton iteration -----------------------------------------------------------------


class _Newton(eqx.Module):
    """Carry of the iteration: iterate `q`, norm of the last increment, count, flags, the
    forces of the last residual evaluation, the iteration matrix in use (`refresh`
    ``"step"``; see :func:`iteration_matrix`) and whether it is to be rebuilt."""

    q: Float[Array, "grains 3"]
    norm: Float[Array, ""]
    k: Int[Array, ""]
    done: Bool[Array, ""]
    cf: ContactForces
    mat: object = None
    stale: Bool[Array, ""] | None = None


def _scaled_norm(scene: Scene, dq, q, atol, rtol):
    """``max |dq| / (atol + rtol |q|)``, angles as arc length at the circumradius."""
    g = scene.n_grains
    scale = jnp.stack([jnp.ones(g), jnp.ones(g), scene.shapes.radius[:g]], 1).astype(q.dtype)
    err = jnp.abs(dq) * scale / (atol + rtol * jnp.abs(q) * scale)
    return jax.lax.stop_gradient(jnp.max(err))


class Park(diffrax.AbstractSolver):
    """Park's implicit method for the grain equations, as a diffrax solver (fixed or
    adaptive step).

    ``args`` of the solve is the :class:`Scene`; ``y`` a :class:`Kin`; the solver state a
    :class:`ParkState` (contact state, history, Newton counters): build it with
    :meth:`init` (diffrax does when no ``solver_state`` is passed), :func:`park_state` or
    run through :func:`park_solve`.

    **Step control.** With ``diffrax.ConstantStepSize`` every step is accepted (a Newton
    failure is flagged with :data:`NEWTON`). Every step also returns the Milne error
    estimate ``E = (y_{n+1} - y^P)/11`` of ``q`` and ``v`` (``2/11`` for BDF2) as
    ``y_error`` (a :class:`Kin` with status 0), ``inf`` when the Newton iteration failed,
    so that e.g. ``diffrax.PIDController(rtol, atol, pcoeff=0.3, icoeff=0.3)`` controls the
    step (error order 3: ``h ~ err^(-1/3)``) and rejects failed steps (diffrax then keeps the
    old solver state and retries smaller). When the step changes the history is resampled
    (:func:`resample_history`), with static shapes and no restart. Poses (m, m, rad) and
    velocities (m/s, m/s, rad/s) enter the controller's norm as they are. The force jumps
    when a contact is first listed (to the dashpot's ``mu dDelta``), so the step over a
    contact onset errs by ``O(h [a])`` and, at tight tolerances, must shrink below the
    round-off limit of ``v = (a1/h) q + hq``: give the controller a ``dtmin`` with
    ``force_dtmin=True`` (e.g. 1e-8 s), and Newton tolerances (`atol`, `rtol`) well below
    the controller's.

    **Methods** (`method`, static): ``"park"`` (default) ``v_{n+1} = (10 q_{n+1} - 15 q_n +
    6 q_{n-1} - q_{n-2})/(6h)``, ``a1 = 5/3``, ``a0 = 25/9``, local error ``h^3 y'''/10``;
    ``"bdf2"`` ``v_{n+1} = (3 q_{n+1} - 4 q_n + q_{n-1})/(2h)`` (``a`` from ``v`` likewise),
    ``a1 = 3/2``, ``a0 = 9/4``, local error ``2 h^3 y'''/9`` (its derivative formula errs by
    ``-h^2 y'''/3`` against Park's ``-h^2 y'''/6``) and more numerical damping; both order 2,
    A-stable, same predictor, Newton iteration and start.

    **Fields** (static): `method` ``"park"`` | ``"bdf2"``; `jacobian` ``"block"`` |
    ``"none"`` | ``"dense"``; `max_iters` (default 8); `kappa` the stop tolerance on the
    estimated iteration error (0.05); `unroll`: iterate a fixed ``max_iters`` times with
    ``lax.scan`` (masked after convergence) so reverse-mode gradients work, instead of a
    ``lax.while_loop``; `refresh`: ``"step"`` (default) builds the iteration matrix at the
    predictor and the first iterate (and again after a slow iteration), ``"iteration"`` at
    every iterate;
    `depth_mask`: a listed contact acts only while ``Delta > 0`` (always so when tension is
    not clipped). Off by default: the dashpot makes the force jump from 0 to ``mu dDelta``
    at ``Delta = 0`` and Newton then cycles between the two sides; without the mask the
    clipped law ``max(0, c Delta + mu dDelta)`` is continuous.

    **Fields** (traced): `atol` (m, default 1e-7) and `rtol` (1e-7), the scale of the Newton
    stop test's norm (not the step controller's tolerances).
    """

    jacobian: JacobianKind = eqx.field(static=True, default="block")
    method: Method = eqx.field(static=True, default="park")
    max_iters: int = eqx.field(static=True, default=8)
    kappa: float = eqx.field(static=True, default=0.05)
    atol: Float[Array, ""] = eqx.field(default=1e-7, converter=jnp.asarray)
    rtol: Float[Array, ""] = eqx.field(default=1e-7, converter=jnp.asarray)
    unroll: bool = eqx.field(static=True, default=False)
    refresh: Refresh = eqx.field(static=True, default="step")
    depth_mask: bool = eqx.field(static=True, default=False)

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation

    def __check_init__(self):
        if self.method not in ("park", "bdf2"):
            raise ValueError(f"Park.method must be 'park' or 'bdf2'; got {self.method!r}")
        if self.jacobian not in ("block", "none", "dense"):
            raise ValueError(
                f"Park.jacobian must be 'block', 'none' or 'dense'; got {self.jacobian!r}"
            )
        if self.refresh not in ("step", "iteration"):
            raise ValueError(f"Park.refresh must be 'step' or 'iteration'; got {self.refresh!r}")
        if not (isinstance(self.max_iters, int) and self.max_iters >= 1):
            raise ValueError(f"Park.max_iters must be an integer >= 1; got {self.max_iters!r}")
        if not self.kappa > 0:
            raise ValueError(f"Park.kappa must be > 0; got {self.kappa!r}")

    def order(self, terms):
        return 2

    def error_order(self, terms):
        """The local order of the Milne estimate (``h^3``): the controller scales the step
        by ``err^(-1/3)``."""
        return 3

    def init(self, terms, t0, t1, y0: Kin, args) -> ParkState:
        return taylor_history(args, t0, y0.q, y0.v, init_contacts(args, y0.q), t1 - t0)

    def wrap_contacts(self, scene: Scene, state, dt) -> ParkState:
        """The solver state to start from a :class:`State` with step ``dt`` (s): its
        contacts if they already are a :class:`ParkState` (a continued run), else a Taylor
        history at ``state.t`` keeping the friction history of its :class:`ContactState`."""
        if isinstance(state.contacts, ParkState):
            return state.contacts
        dt = jnp.asarray(dt, state.q.dtype)
        return taylor_history(scene, state.t, state.q, state.v, state.contacts, dt)

    def step(self, terms, t0, t1, y0: Kin, args, solver_state: ParkState, made_jump):
        if not isinstance(solver_state, ParkState):
            raise TypeError(
                "Park needs a ParkState as solver state, got "
                f"{type(solver_state).__name__}: use park_solve(...) or "
                "jb.solve(scene, park_state(scene, state, dt), ..., solver=Park())"
            )
        scene = args
        h = t1 - t0
        st = _respaced(y0.q, y0.v, solver_state, h)
        hist = _history(y0.q, y0.v, st, h, self.method)
        q_all, _ = all_bodies(scene, t1, hist.q_pred, y0.v)
        fc, cs = freeze_contacts(scene, q_all, st.contacts, self.depth_mask)
        it = self._iterate(scene, fc, t1, hist)
        v1 = hist.velocity(it.q)
        cs = _store_history(cs, fc, it.cf)
        failed = ~it.done
        status = status_code(scene, cs, it.q, v1, y0.status)
        status = jnp.where(failed, status.astype(jnp.int32) | NEWTON, status).astype(status.dtype)
        y1 = Kin(it.q, v1, status)
        new = ParkState(
            cs, y0.q, st.q1, y0.v, st.v1, jnp.asarray(h, y0.q.dtype), it.k,
            st.total_iters + it.k, st.failed + failed.astype(jnp.int32), st.steps + 1,
        )  # fmt: skip
        y_error = self._error(hist, y1, failed)
        return y1, y_error, dict(y0=y0, y1=y1), new, diffrax.RESULTS.successful

    def _error(self, hist: _History, y1: Kin, failed) -> Kin:
        """Milne's estimate of the local error of ``q`` and ``v`` (``inf`` after a failed
        Newton iteration or a non-finite result), a :class:`Kin` with status 0."""
        c = _MILNE[self.method]
        bad = failed | ~(jnp.all(jnp.isfinite(y1.q)) & jnp.all(jnp.isfinite(y1.v)))
        est = lambda y, pred: jnp.where(bad, jnp.inf, c * (y - pred))
        return Kin(est(y1.q, hist.q_pred), est(y1.v, hist.v_pred), jnp.zeros_like(y1.status))

    def func(self, terms, t0, y0: Kin, args):
        return terms.vf(t0, y0, args)

    # -- the iteration --

    def _iterate(self, scene, fc, t1, hist) -> _Newton:
        """Newton from the predictor until the stop test passes or `max_iters` is reached."""
        q0 = hist.q_pred
        shape = jax.eval_shape(lambda q: park_residual(scene, fc, t1, q, hist)[1], q0)
        cf0 = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shape)
        f, t = jnp.zeros((), bool), jnp.ones((), q0.dtype)
        mat = None
        if self.refresh == "step":
            mat = iteration_matrix(self.jacobian, scene, fc, t1, q0, hist)
        stale = f if mat is not None else None
        start = _Newton(q0, t, jnp.zeros((), jnp.int32), f, cf0, mat, stale)
        body = lambda c: self._iteration(scene, fc, t1, hist, c)
        if not self.unroll:
            running = lambda c: ~c.done & (c.k < self.max_iters)
            return jax.lax.while_loop(running, body, start)

        def masked(c, _):
            new = body(c)
            return jax.tree_util.tree_map(lambda a, b: jnp.where(c.done, a, b), c, new), None

        return jax.lax.scan(masked, start, None, length=self.max_iters)[0]

    def _iteration(self, scene, fc, t1, hist, c: _Newton) -> _Newton:
        """One Newton iteration, damped to half a step when the increment barely shrinks
        (``theta > 0.9``): contact and stick/slip switches make the plain iteration cycle
        between two iterates, and the half step lands between them. With `refresh`
        ``"step"`` the matrix built at the predictor is rebuilt at the first iterate and
        after any slow iteration (``theta > 0.5``): a contact that closes or opens after the
        predictor is not in the predictor's blocks, and without it the iteration diverges
        for that body (at ``h k_c = 0.7`` 7 % of the steps failed with the predictor's blocks
        alone, 0.05 % with the rebuild)."""
        r, cf = park_residual(scene, fc, t1, c.q, hist)
        mat = c.mat
        if self.refresh == "iteration":
            mat = iteration_matrix(self.jacobian, scene, fc, t1, c.q, hist)
        elif c.mat is not None:
            build = lambda q: iteration_matrix(self.jacobian, scene, fc, t1, q, hist)
            mat = jax.lax.cond(c.stale, build, lambda q: c.mat, c.q)
        dq = _apply(self.jacobian, scene, hist, mat, r)
        norm = _scaled_norm(scene, dq, c.q, self.atol, self.rtol)
        theta = norm / jnp.maximum(c.norm, jnp.finfo(norm.dtype).tiny)
        first = c.k == 0
        slow = ~first & (theta > _THETA_MAX)
        eta = jnp.where(first, 1.0, theta / jnp.maximum(1.0 - theta, 1e-300))
        done = (~slow & (eta * norm <= self.kappa)) | (norm <= _FLOOR * self.kappa)
        step = jnp.where(slow, 0.5, 1.0) * dq
        stale = None if c.stale is None else first | (theta > _REFRESH)
        kept = c.mat if self.refresh == "iteration" else mat
        return _Newton(c.q + step, norm, c.k + 1, done, cf, kept, stale)


# --- entry points -------------------------------------------------------------------------


@eqx.filter_jit
def park_state(scene: Scene, state, dt):
    """``state`` (a :class:`State`) with its contacts replaced by a :class:`ParkState`
    (:meth:`Park.wrap_contacts`), so that
    ``jb.solve(scene, park_state(scene, state, dt), n, dt, solver=Park())`` runs as is.

    Note: ``jb.solve`` stops at the first raised status bit, :data:`NEWTON` included; use
    :func:`park_solve` to go on past Newton failures."""
    return dataclasses.replace(state, contacts=Park().wrap_contacts(scene, state, dt))


@eqx.filter_jit
def park_solve(
    scene: Scene,
    state,
    n_steps: int,
    dt,
    *,
    solver: Park | None = None,
    n_saves: int = 0,
    adjoint: diffrax.AbstractAdjoint | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    max_steps: int | None = None,
):
    """Integrate ``n_steps`` fixed Park steps of ``dt`` (s) from ``state`` (a :class:`State`
    whose contacts are a :class:`ContactState`, started with a Taylor history, or a
    :class:`ParkState` from an earlier run, continued).

    Like :func:`jaxballast.solve`, but a Newton failure (status bit :data:`NEWTON`) does not
    stop the solve; only overflow and non-finite states do.

    With an adaptive `stepsize_controller` (e.g. ``diffrax.PIDController(rtol=1e-4,
    atol=1e-6, pcoeff=0.3, icoeff=0.3)``) the solve runs to ``t0 + n_steps dt`` starting
    with step ``dt``, in at most `max_steps` steps, accepted and rejected (default
    ``n_steps + 1``); ``solution.steps`` counts both, ``park.steps`` the accepted ones.

    **Returns:** ``(solution, park)``: a :class:`Solution` (its ``final.contacts`` is the
    plain :class:`ContactState`) and the final :class:`ParkState` (history and counters).
    """
    from .._simulate import _vector_field, fixed_grid

    solver = Park() if solver is None else solver
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    dt = jnp.asarray(dt, state.q.dtype)
    hard = Status.OVERFLOW | Status.NONFINITE
    stop = lambda t, y, args, **kw: (y.status.astype(jnp.int32) & hard) > 0
    controller, dt0 = fixed_grid(state.t, dt, n_steps, stepsize_controller)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_vector_field), solver, state.t, state.t + n_steps * dt, dt0,
        Kin(state.q, state.v, jnp.zeros((), state.q.dtype)), args=scene,
        saveat=_saveat(state.t, dt, n_steps, n_saves), stepsize_controller=controller,
        max_steps=n_steps + 1 if max_steps is None else max_steps,
        solver_state=solver.wrap_contacts(scene, state, dt), event=diffrax.Event(stop),
        throw=False, adjoint=adjoint,
    )  # fmt: skip
    return _solution(sol, n_saves), sol.solver_state


def _saveat(t0, dt, n_steps: int, n_saves: int) -> diffrax.SaveAt:
    """The final state, ``n_saves`` evenly spaced states, the solver state."""
    subs = [diffrax.SubSaveAt(t1=True)]
    if n_saves:
        subs.append(diffrax.SubSaveAt(ts=t0 + dt * jnp.round(jnp.linspace(1, n_steps, n_saves))))
    return diffrax.SaveAt(subs=subs, solver_state=True)


def _solution(sol, n_saves: int):
    """A :class:`Solution` whose final state holds the plain :class:`ContactState`."""
    from .._simulate import Solution, State

    final_y = jax.tree_util.tree_map(lambda a: a[0], sol.ys[0])
    final = State(sol.ts[0][0], final_y.q, final_y.v, sol.solver_state.contacts)
    empty = lambda tree: jax.tree_util.tree_map(lambda a: a[:0], tree)
    saved_t, saved = (sol.ts[1], sol.ys[1]) if n_saves else (sol.ts[0][:0], empty(sol.ys[0]))
    return Solution(
        ts=saved_t, q=saved.q, v=saved.v, final=final,
        status=final_y.status.astype(jnp.int32), settled=jnp.zeros((), bool),
        steps=sol.stats["num_steps"],
    )  # fmt: skip
