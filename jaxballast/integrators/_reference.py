r"""Reference solutions from diffrax's own adaptive solvers (default ``Kvaerno5``).

With friction free of history (``PhysicsConfig.friction`` ``"regularized"`` or ``"none"``)
the grains obey an exact first-order ODE in ``y = (q, v)``:

.. math::  \dot q = v,\qquad \dot v = M^{-1} F(q, v, t)

with the contacts found from scratch at every evaluation (``init_contacts`` and ``loads`` with
no stick history, :func:`jaxballast._simulate._vector_field`). Any diffrax solver integrates it
under a ``PIDController``; the default ``diffrax.Kvaerno5()`` (ESDIRK, order 5, L-stable) builds
the dense ``(6N + 1)``-square Jacobian with ``jax.jacfwd`` once per step and solves its stages
with a chord iteration at the controller's tolerances. Meant for small ``N`` (tens of grains),
as the accuracy reference of the fixed-step and Park integrators.

Failures are values (``throw=False``): :data:`Status.NONFINITE`, :data:`Status.OVERFLOW` (a
buffer too small at an accepted step, a saved state or the final state; the solve stops at
the first accepted step that overflows) and :data:`Status.SOLVER` (diffrax did not reach
``t_end``: ``max_steps`` or a failed root find). :func:`reference_simulate` checks them, grows
overflowing buffers and retries, and raises :class:`jaxballast.SimulationError` otherwise.
"""

from __future__ import annotations

import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp

from .._contacts import Flags, init_contacts, overflowed
from .._dynamics import Kin, Status, loads
from .._scene import Scene

__all__ = ["reference_solve", "reference_simulate", "check_reference_args"]

FRICTION_LAWS = ("regularized", "none")  # the friction laws without history


def reference_solve(
    scene: Scene,
    state,
    t_end,
    *,
    rtol=1e-6,
    atol=1e-8,
    dt0=None,
    n_saves: int = 0,
    max_steps: int = 200_000,
    solver: diffrax.AbstractSolver | None = None,
    adjoint: diffrax.AbstractAdjoint | None = None,
    dtmin=None,
    dtmax=None,
):
    """Integrate from ``state`` to ``t_end`` (s) with an adaptive diffrax solver.

    **Arguments:**

    - `scene`: a :class:`Scene` whose ``config.friction`` is ``"regularized"`` or ``"none"``.
    - `state`: the :class:`jaxballast.State` at ``state.t`` (its contact history is unused).
    - `t_end`: the end time (s), ``> state.t``; traced (a new value does not recompile).
    - `rtol`, `atol`: tolerances of ``diffrax.PIDController(rtol, atol, pcoeff=0.3,
      icoeff=0.3)`` (``atol`` in m, m/s and rad, rad/s alike); also the root finder's.
    - `dt0`: first step (s); ``None`` lets diffrax choose it.
    - `n_saves`: evenly spaced snapshots over ``(state.t, t_end]`` (static).
    - `max_steps`: accepted plus rejected steps allowed (static).
    - `solver`: any diffrax solver (default ``diffrax.Kvaerno5()``; e.g. ``Tsit5()``).
    - `adjoint`: default ``diffrax.RecursiveCheckpointAdjoint()``.
    - `dtmin`: smallest step (s), forced (``force_dtmin=True``) when given.
    - `dtmax`: largest step (s); default ``1 / max k_c`` (at least two steps per contact
      and, at the speeds of a fill, a move per step well inside the sensitivity zone:
      without a cap a high-order step in free flight can put its stages past a thin wall,
      where no force acts, and the grain tunnels through).

    **Returns:** ``(solution, stats)``: a :class:`jaxballast.Solution` (``settled`` False,
    ``steps`` accepted plus rejected; ``final.contacts`` a fresh :class:`ContactState` at the
    final poses whose flags hold the largest buffer sizes seen) and a dict of scalars
    ``accepted``, ``rejected``, ``steps`` and ``result`` (the ``diffrax.RESULTS`` code, 0 =
    success). Pure: jit, vmap and differentiate it; check ``solution.status``.
    """
    check_reference_args(scene, state, t_end, rtol, atol, dt0, n_saves, max_steps, dtmin, dtmax)
    dtype = jnp.asarray(state.q).dtype
    arr = lambda x: None if x is None else jnp.asarray(x, dtype)
    return _reference_solve(
        scene, state, arr(t_end), arr(rtol), arr(atol), arr(dt0), arr(dtmin), arr(dtmax),
        n_saves=n_saves, max_steps=max_steps, solver=solver, adjoint=adjoint,
    )  # fmt: skip


def reference_simulate(
    scene: Scene,
    state,
    t_end: float,
    *,
    rtol: float = 1e-6,
    atol: float = 1e-8,
    dt0: float | None = None,
    n_saves: int = 0,
    max_steps: int = 200_000,
    solver: diffrax.AbstractSolver | None = None,
    dtmin: float | None = None,
    dtmax: float | None = None,
    max_retries: int = 6,
    warn_depth: float = 0.5,
):
    """:func:`reference_solve`, checked like :func:`jaxballast.simulate`: buffer overflow
    grows the capacity and redoes the solve; a non-finite state or a solve that did not reach
    ``t_end`` raises :class:`jaxballast.SimulationError`; deep penetrations warn.

    **Returns:** ``(run, stats)``: a :class:`jaxballast.Run` (the scene it used, the
    :class:`Solution`, the number of retries) and the ``stats`` of the last solve.
    """
    from .._simulate import Run, SimulationError, _grow, _report_depth

    if not (isinstance(max_retries, int) and max_retries >= 0):
        raise ValueError(f"max_retries must be an integer >= 0; got {max_retries!r}")
    kw = dict(rtol=rtol, atol=atol, dt0=dt0, n_saves=n_saves, max_steps=max_steps)
    for retry in range(max_retries + 1):
        sol, stats = reference_solve(scene, state, t_end, solver=solver, dtmin=dtmin, dtmax=dtmax,
                                     **kw)  # fmt: skip
        status = int(sol.status)
        if status & Status.OVERFLOW:
            scene, state = _grow(scene, state, sol.final.contacts.flags)
            continue
        if status & Status.NONFINITE:
            raise SimulationError("the state became non-finite (NaN or inf)")
        if status & Status.SOLVER:
            raise SimulationError(_failure_message(sol, stats, max_steps))
        _report_depth(sol.final.contacts.flags, warn_depth)
        return Run(scene, sol, retry), stats
    raise SimulationError(f"buffers still overflow after {max_retries} retries")


def _failure_message(sol, stats, max_steps: int) -> str:
    code = int(stats["result"])
    why = "max_steps reached" if code == _code(diffrax.RESULTS.max_steps_reached) else "failed"
    return (
        f"the adaptive solve stopped at t = {float(sol.final.t):.6g} s ({why}; diffrax "
        f"result {code}) after {int(stats['steps'])} steps of max_steps = {max_steps}; "
        "raise max_steps, loosen rtol/atol or give dtmin"
    )


def check_reference_args(
    scene, state, t_end, rtol, atol, dt0, n_saves, max_steps, dtmin, dtmax=None
):
    """Raise ``ValueError`` on a friction law with history or a bad argument (concrete
    values only: traced ones pass through)."""
    if scene.config.friction not in FRICTION_LAWS:
        raise ValueError(
            "reference_solve integrates an ODE without friction history: "
            f"PhysicsConfig.friction must be one of {FRICTION_LAWS}; "
            f"got {scene.config.friction!r} (use scene.with_config(friction='regularized'))"
        )
    q = jnp.shape(state.q)
    if q != (scene.n_grains, 3):
        raise ValueError(f"state.q must have shape ({scene.n_grains}, 3); got {q}")
    for name, val in (("rtol", rtol), ("atol", atol)):
        _check_positive(name, _concrete(val), "")
    t0, t1 = _concrete(state.t), _concrete(t_end)
    if t1 is not None and not math.isfinite(t1):
        raise ValueError(f"t_end must be a finite time (s); got {t_end!r}")
    if t0 is not None and t1 is not None and not t1 > t0:
        raise ValueError(f"t_end must be > state.t = {t0:g} s; got t_end = {t1:g} s")
    for name, val in (("dt0", dt0), ("dtmin", dtmin), ("dtmax", dtmax)):
        if val is not None:
            _check_positive(name, _concrete(val), " (s)")
    if not (isinstance(n_saves, int) and n_saves >= 0):
        raise ValueError(f"n_saves must be an integer >= 0; got {n_saves!r}")
    if not (isinstance(max_steps, int) and max_steps >= 1):
        raise ValueError(f"max_steps must be an integer >= 1; got {max_steps!r}")


def _check_positive(name, val, unit):
    if val is not None and not (math.isfinite(val) and val > 0):
        raise ValueError(f"{name} must be finite and > 0{unit}; got {val!r}")


def _concrete(x) -> float | None:
    """``float(x)`` for a concrete scalar, ``None`` for a tracer."""
    try:
        return float(x)
    except (TypeError, jax.errors.ConcretizationTypeError):
        return None


def _code(result) -> jax.Array:
    """The int32 code of a ``diffrax.RESULTS`` item."""
    return jnp.asarray(result._value, jnp.int32)


def _contact_flags(scene: Scene, t, q, v) -> Flags:
    """Buffer sizes needed to evaluate the forces at ``(t, q, v)`` from scratch, as the
    vector field does (pairs, cells, candidates, contacts)."""
    _, _, cs, _ = loads(scene, t, q, v, init_contacts(scene, q), jnp.zeros((), q.dtype))
    return cs.flags


def _finite(y: Kin) -> jax.Array:
    return jnp.all(jnp.isfinite(y.q)) & jnp.all(jnp.isfinite(y.v))


def _stop(t, y: Kin, args: Scene, **kwargs):
    """Event: stop at the first accepted step whose state overflows a buffer or is not
    finite (later steps would integrate wrong forces)."""
    return overflowed(args, _contact_flags(args, t, y.q, y.v)) | ~_finite(y)


@eqx.filter_jit
def _reference_solve(scene, state, t_end, rtol, atol, dt0, dtmin, dtmax, *, n_saves, max_steps,
                     solver, adjoint):  # fmt: skip
    from .._simulate import _vector_field

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_vector_field),
        diffrax.Kvaerno5() if solver is None else solver,
        state.t,
        t_end,
        dt0,
        Kin(state.q, state.v, jnp.zeros((), state.q.dtype)),
        args=scene,
        saveat=_saveat(state.t, t_end, n_saves),
        stepsize_controller=_controller(rtol, atol, dtmin, _dtmax(scene, dtmax, rtol.dtype)),
        max_steps=max_steps,
        event=diffrax.Event(_stop),
        throw=False,
        adjoint=diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint,
    )
    return _solution(scene, sol, n_saves), _stats(sol)


def _dtmax(scene: Scene, dtmax, dtype):
    """The largest step (s): `dtmax`, or ``1 / max k_c``."""
    if dtmax is not None:
        return dtmax
    return (1.0 / jnp.max(jnp.asarray(scene.params.k_c))).astype(dtype)


def _controller(rtol, atol, dtmin, dtmax) -> diffrax.PIDController:
    """PI step control up to `dtmax` (s); the step is forced at `dtmin` when one is given."""
    return diffrax.PIDController(
        rtol, atol, pcoeff=0.3, icoeff=0.3, dtmin=dtmin, dtmax=dtmax,
        force_dtmin=dtmin is not None,
    )  # fmt: skip


def _saveat(t0, t_end, n_saves: int) -> diffrax.SaveAt:
    """The final state and ``n_saves`` evenly spaced states over ``(t0, t_end]``."""
    subs = [diffrax.SubSaveAt(t1=True)]
    if n_saves:
        frac = jnp.arange(1, n_saves + 1, dtype=t0.dtype) / n_saves
        subs.append(diffrax.SubSaveAt(ts=jnp.minimum(t0 + (t_end - t0) * frac, t_end)))
    return diffrax.SaveAt(subs=subs)


def _stats(sol) -> dict:
    s = sol.stats
    return dict(
        accepted=s["num_accepted_steps"], rejected=s["num_rejected_steps"],
        steps=s["num_steps"], result=_code(sol.result),
    )  # fmt: skip


def _solution(scene: Scene, sol, n_saves: int):
    """A :class:`Solution` with the status bits and a fresh contact state at the end."""
    from .._simulate import Solution, State

    final_y = jax.tree_util.tree_map(lambda a: a[0], sol.ys[0])
    t_final = sol.ts[0][0]
    if n_saves:
        ts, saved = sol.ts[1], sol.ys[1]
    else:
        ts, saved = sol.ts[0][:0], jax.tree_util.tree_map(lambda a: a[:0], sol.ys[0])
    flags, finite = _checked_flags(scene, t_final, final_y, ts, saved)
    contacts = eqx.tree_at(lambda c: c.flags, init_contacts(scene, final_y.q), flags)
    status = (
        jnp.where(overflowed(scene, flags), Status.OVERFLOW, 0)
        | jnp.where(finite, 0, Status.NONFINITE)
        | jnp.where(_solver_failed(sol.result), Status.SOLVER, 0)
    )
    return Solution(
        ts=ts, q=saved.q, v=saved.v, final=State(t_final, final_y.q, final_y.v, contacts),
        status=status.astype(jnp.int32), settled=jnp.zeros((), bool),
        steps=sol.stats["num_steps"],
    )  # fmt: skip


def _checked_flags(scene: Scene, t_final, final_y: Kin, ts, saved: Kin):
    """The largest buffer sizes needed over the saved states that were reached and the final
    state (vmapped), and whether all of those are finite."""
    reached = jnp.isfinite(ts)
    pick = lambda a, b: jnp.where(reached.reshape((-1,) + (1,) * (a.ndim - 1)), a, b[None])
    q = jnp.concatenate([pick(saved.q, final_y.q), final_y.q[None]])
    v = jnp.concatenate([pick(saved.v, final_y.v), final_y.v[None]])
    t = jnp.concatenate([jnp.where(reached, ts, t_final), t_final[None]])
    finite = jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(v))
    flags = jax.vmap(_contact_flags, in_axes=(None, 0, 0, 0))(scene, t, q, v)
    return jax.tree_util.tree_map(lambda a: jnp.max(a, axis=0), flags), finite


def _solver_failed(result) -> jax.Array:
    """Whether diffrax stopped short of ``t_end`` for a reason other than our event."""
    code = _code(result)
    ok = (code == _code(diffrax.RESULTS.successful)) | (
        code == _code(diffrax.RESULTS.event_occurred)
    )
    return ~ok
