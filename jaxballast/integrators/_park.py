r"""Park's implicit method (fixed or adaptive step, and BDF2) with a block-diagonal Newton
iteration.

Park (1975) averages BDF2 and BDF3 and applies the formula to both the poses and the
velocities:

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
  detected once (it includes the approaching contacts, vertices within ``capacity.gap``
  of touching, so a contact that begins during the step is in it); iterations update the
  depth, its rate, which contacts act (one that penetrated at the predictor acts while
  ``max(0, c Delta + mu dDelta) > 0``, a continuous law; an approaching one only while
  ``Delta > 0``; with unclipped tension any only while ``Delta > 0``) and the stick/slip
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
- **Stop test** (Hairer and Wanner's estimate of the iteration error):
  ``theta_k = |dq_k| / |dq_{k-1}|``;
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
- **Adaptive step**: the Milne estimate ``E = (y_{n+1} - y^P)/11`` of
  ``q`` and ``v`` (corrector error ``h^3 y'''/10``, predictor error ``-h^3 y'''``) is the
  ``y_error`` of every step, for a diffrax controller (error order 3); when the step
  changes from ``h`` to ``r h`` the history is resampled on the quadratic through the three
  stored points (:func:`resample_history`).
- **BDF2** (``method="bdf2"``): the same machinery with ``v_{n+1} = (3 q_{n+1} - 4 q_n +
  q_{n-1})/(2h)`` and ``a_{n+1}`` from ``v`` likewise (``a1 = 3/2``, ``a0 = 9/4``); local
  error ``2 h^3 y'''/9``, so ``E = 2 (y_{n+1} - y^P)/11``. Twice Park's error constant and
  more numerical damping: a reference for comparisons.
- **Start:** a Taylor history at ``t0`` with ``a_0 = M^{-1} F(q_0, v_0)``:
  ``q_{-j} = q_0 - j h v_0 + (j h)^2 a_0 / 2``, ``v_{-j} = v_0 - j h a_0``.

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

from .._compile import one_shot_filter_jit
from .._contacts import ContactState, commit, detect, init_contacts
from .._dynamics import (
    accelerations,
    advance_tools,
    all_bodies,
    fresh_loads,
    loads,
    mass_matrix,
    observe,
    predict_tools,
)
from .._forces import ContactForces, ContactList, add_to_pairs, body_loads, contact_forces
from .._scene import Scene
from .._state import Kin, Status, ToolState
from ._base import GrainSolver, step_status

__all__ = [
    "NEWTON",
    "Park",
    "ParkState",
    "park_residual",
    "park_state",
    "resample_history",
]

NEWTON = int(Status.NEWTON)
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


# --- the contact list of a step -------------------------------------------------------------


# --- Park's formulas ----------------------------------------------------------------------


class _History(eqx.Module):
    """The known part of one step: ``hq``, ``hv`` ``(grains, 3)``, the predictors of ``q``
    and ``v``, ``h`` and the method's ``a1`` (``a0 = a1^2``)."""

    hq: Float[Array, "grains 3"]
    hv: Float[Array, "grains 3"]
    q_pred: Float[Array, "grains 3"]
    h: Float[Array, ""]
    v_pred: Float[Array, "grains 3"] | None = None
    tools: ToolState | None = None  # the tools held at their prediction during the step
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
        hq, hv, pred(q0, st.q1, st.q2), h, pred(v0, st.v1, st.v2), a1=_A1[method],
        a0=_A0[method],
    )  # fmt: skip


def resample_history(y0, y1, y2, r):
    """The history ``(y_{n-1}, y_{n-2})`` respaced from step ``h`` to ``r h``: values at
    ``tau = -r`` and ``-2 r`` of the quadratic through ``y_n, y_{n-1}, y_{n-2}`` (``tau =
    (t - t_n)/h``):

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


def park_residual(scene: Scene, fc: ContactList, t1, q, hist: _History):
    """``R(q) = M a(q) - F(q, v(q), t1)`` ``(grains, 3)`` (N, N, N m per m) on the step's
    contact list, the contact forces and the boundary reactions."""
    v = hist.velocity(q)
    load, cf, reactions = loads(scene, t1, q, v, fc, hist.h, hist.tools)
    return mass_matrix(scene) * hist.acceleration(q) - load, cf, reactions


def taylor_history(scene: Scene, t0, q0, v0, cs: ContactState, h, tools=None) -> ParkState:
    """A fresh :class:`ParkState`: Taylor history at ``t0`` spaced at step ``h`` (s), with the
    acceleration from the explicit forces (friction history of ``cs``, no stick increment;
    the tools at their state ``tools``)."""
    load = fresh_loads(scene, t0, q0, v0, cs, jnp.zeros((), q0.dtype), tools)[0]
    a = accelerations(scene, load)
    back = lambda j: (q0 - j * h * v0 + 0.5 * (j * h) ** 2 * a, v0 - j * h * a)
    (q1, v1), (q2, v2) = back(1.0), back(2.0)
    zero = jnp.zeros((), jnp.int32)
    h = jnp.asarray(h, q0.dtype)
    return ParkState(cs, q1, q2, v1, v2, h, zero, zero, zero, zero)


# --- iteration matrices -------------------------------------------------------------------


def _contact_blocks(scene: Scene, fc: ContactList, q_all, v_all, h):
    """``K_ii``, ``C_ii`` ``(bodies, 3, 3)``: derivatives of each contact's load on its two
    bodies with respect to the same body's pose and velocity (``jax.jacfwd`` over that one
    contact's inputs on the step's contact list), summed per body."""

    def one(c: ContactList):
        two = jnp.stack([c.body_a, c.body_b])
        sub = jax.tree_util.tree_map(lambda x: x[two], scene.shapes)
        col = lambda x: jnp.reshape(x, (1,))
        i0, i1 = jnp.zeros(1, jnp.int32), jnp.ones(1, jnp.int32)
        single = ContactList(
            i0, i1, col(c.vertex), col(c.edge), col(c.mask), col(c.xi), col(c.pair),
            col(c.slot), None if c.touching is None else col(c.touching),
        )  # fmt: skip

        def load(q2, v2):
            cf = contact_forces(sub, scene.params, scene.config, q2, v2, single, h)
            return body_loads(2, q2, cf)

        jq, jv = jax.jacfwd(load, argnums=(0, 1))(q_all[two], v_all[two])
        own = lambda j: jnp.stack([j[0, :, 0, :], j[1, :, 1, :]])
        return own(jq), own(jv)

    kb, cb = jax.vmap(one)(fc)
    total = lambda blk: add_to_pairs(  # noqa: E731
        jnp.zeros((scene.n_bodies, 3, 3), blk.dtype), fc.body_a, fc.body_b, blk[:, 0], blk[:, 1]
    )
    return total(kb), total(cb)


def block_matrix(scene: Scene, fc: ContactList, t1, q, hist: _History):
    """Per-grain blocks ``G_i = M_i a0/h^2 - (a1/h) C_ii - K_ii`` ``(grains, 3, 3)`` (the
    method's ``a1``, ``a0`` from `hist`)."""
    q_all, v_all = all_bodies(scene, t1, q, hist.velocity(q), hist.tools)
    k, c = _contact_blocks(scene, fc, q_all, v_all, hist.h)
    g = scene.n_grains
    m = jax.vmap(jnp.diag)(mass_matrix(scene)) * (hist.a0 / hist.h**2)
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
        return -r / (mass_matrix(scene) * (hist.a0 / hist.h**2))
    if kind == "block":
        return -jnp.sum(mat * r[:, None, :], axis=-1)  # elementwise: see _geometry.rotate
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


class Park(GrainSolver):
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
    every iterate.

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
        cs = init_contacts(args, y0.q)
        return taylor_history(args, t0, y0.q, y0.v, cs, t1 - t0, y0.tools)

    def start(self, scene: Scene, state, dt) -> ParkState:
        """The solver state to start from a :class:`State` with step ``dt`` (s): its
        contacts if they already are a :class:`ParkState` (a continued run), else a Taylor
        history at ``state.t`` keeping the friction history of its :class:`ContactState`."""
        if isinstance(state.contacts, ParkState):
            return state.contacts
        dt = jnp.asarray(dt, state.q.dtype)
        return taylor_history(
            scene, state.t, state.q, state.v, state.contacts, dt, getattr(state, "tools", None)
        )

    wrap_contacts = start

    def contacts(self, solver_state: ParkState) -> ContactState:
        return solver_state.contacts

    def step(self, terms, t0, t1, y0: Kin, args, solver_state: ParkState, made_jump):
        if not isinstance(solver_state, ParkState):
            raise TypeError(
                "Park needs a ParkState as solver state, got "
                f"{type(solver_state).__name__}: run it through jaxballast.solve"
            )
        return _park_step(self, t0, t1, y0, args, solver_state)

    def _step(self, t0, t1, y0: Kin, scene: Scene, solver_state: ParkState):
        h = t1 - t0
        st = _respaced(y0.q, y0.v, solver_state, h)
        hist = _history(y0.q, y0.v, st, h, self.method)
        held = predict_tools(scene, t1, h, y0.tools)
        hist = dataclasses.replace(hist, tools=held)
        q_all, _ = all_bodies(scene, t1, hist.q_pred, y0.v, held)
        fc, cs = detect(scene, q_all, st.contacts)
        it = self._iterate(scene, fc, t1, hist)
        v1 = hist.velocity(it.q)
        cs = commit(cs, fc, it.cf)
        failed = ~it.done
        extra = jnp.where(failed, NEWTON, 0)
        obs, tools = None, None
        if y0.obs is not None or held is not None:
            q_end, _ = all_bodies(scene, t1, it.q, v1, held)
            reactions = body_loads(scene.n_bodies, q_end, it.cf)[scene.n_grains :]
            if y0.obs is not None:
                obs = observe(scene, it.cf, reactions)
            tools = advance_tools(scene, t0, t1, y0.tools, reactions)
        status = step_status(scene, cs, it.q, v1, y0.status, extra, tools)
        y1 = Kin(it.q, v1, status, obs, tools)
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
        zero = lambda tree: jax.tree_util.tree_map(jnp.zeros_like, tree)
        return Kin(
            est(y1.q, hist.q_pred), est(y1.v, hist.v_pred), zero(y1.status), zero(y1.obs),
            zero(y1.tools),
        )  # fmt: skip

    def func(self, terms, t0, y0: Kin, args):
        return terms.vf(t0, y0, args)

    # -- the iteration --

    def _iterate(self, scene, fc, t1, hist) -> _Newton:
        """Newton from the predictor until the stop test passes or `max_iters` is reached."""
        q0 = hist.q_pred
        shape = jax.eval_shape(lambda q: park_residual(scene, fc, t1, q, hist)[1], q0)
        cf0 = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shape)
        f, t = jnp.zeros((), bool), jnp.ones((), q0.dtype)
        mat = stale = None
        if self.refresh == "step" and self.jacobian != "none":
            # built inside the loop at the first iteration (the predictor): one copy of the
            # matrix code in the program; until then a placeholder of its shape
            shapes = jax.eval_shape(
                lambda q: iteration_matrix(self.jacobian, scene, fc, t1, q, hist), q0
            )
            mat = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
            stale = jnp.ones((), bool)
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
        r, cf, _ = park_residual(scene, fc, t1, c.q, hist)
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


def park_state(scene: Scene, state, dt):
    """``state`` (a :class:`State`) with its contacts replaced by a :class:`ParkState`
    (:meth:`Park.start`). :func:`jaxballast.solve` does this itself; use it to inspect or
    to hand-build the start of an implicit run."""
    return dataclasses.replace(state, contacts=_start(scene, state, dt))


@eqx.filter_jit
def _park_step(solver: Park, t0, t1, y0: Kin, scene: Scene, solver_state: ParkState):
    """:meth:`Park.step` in a jitted function of its own: diffrax traces a solver's step
    several times per solve, JAX a jitted function once per argument structure."""
    return solver._step(t0, t1, y0, scene, solver_state)


@one_shot_filter_jit
def _start(scene, state, dt):
    return Park().start(scene, state, dt)
