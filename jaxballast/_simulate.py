"""Entry points: the state, a pure ``solve`` (jit, vmap, grad, jvp) and a checked ``simulate``
that raises clear errors and grows overflowing buffers.

Stepping goes through ``diffrax.diffeqsolve`` with our own solver classes, so saving, the
progress meter, the "stop when settled" event and checkpointed adjoints come from diffrax.
"""

from __future__ import annotations

import dataclasses
import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._config import Params
from ._contacts import ContactState, Flags, init_contacts, resize_contacts, update_contacts
from ._dynamics import Kin, Status, accelerations, all_bodies, kinetic_energy, loads
from ._forces import ContactForces
from ._scene import Scene
from .integrators import SemiImplicitEuler

__all__ = [
    "State", "Settle", "Solution", "Run", "initial_state", "solve", "simulate", "stable_step",
    "contacts_of", "boundary_reactions", "SimulationError",
]


class State(eqx.Module):
    """A snapshot of a simulation: time `t` (s), grain poses `q` and velocities `v`
    ``(grains, 3)``, and the :class:`ContactState` (neighbour list, friction history, flags)."""

    t: Float[Array, ""]
    q: Float[Array, "grains 3"]
    v: Float[Array, "grains 3"]
    contacts: ContactState


@eqx.filter_jit
def initial_state(scene: Scene, q, v=None, t=0.0) -> State:
    """The state at time ``t`` for grain poses ``q`` and velocities ``v`` (default at rest)."""
    q = jnp.asarray(q, dtype=float)
    v = jnp.zeros_like(q) if v is None else jnp.asarray(v, dtype=q.dtype)
    return State(jnp.asarray(t, q.dtype), q, v, init_contacts(scene, q))


@dataclasses.dataclass(frozen=True)
class Settle:
    """Stop when the grains have settled: kinetic energy below `kinetic_energy` (J per m) at
    a time at least `min_time` (s) after the start of the solve."""

    kinetic_energy: float
    min_time: float = 0.05

    def __post_init__(self):
        if not (math.isfinite(self.kinetic_energy) and self.kinetic_energy > 0):
            raise ValueError(
                "Settle.kinetic_energy must be a finite energy > 0 (J/m); "
                f"got {self.kinetic_energy!r}"
            )
        if not (math.isfinite(self.min_time) and self.min_time >= 0):
            raise ValueError(f"Settle.min_time must be >= 0 (s); got {self.min_time!r}")


class Solution(eqx.Module):
    """What :func:`solve` returns. `ts` ``(T,)`` saved times (``inf`` past an early stop),
    `q`, `v` ``(T, grains, 3)``; `final` the :class:`State` at the end; `status` the
    :class:`Status` bits; `settled` whether the settle event stopped the solve; `steps`."""

    ts: Float[Array, " T"]
    q: Float[Array, "T grains 3"]
    v: Float[Array, "T grains 3"]
    final: State
    status: Int[Array, ""]
    settled: Bool[Array, ""]
    steps: Int[Array, ""]


def _vector_field(t, y: Kin, scene: Scene):
    """``(v, a)`` with the contacts found from scratch and no friction history: diffrax's
    step-size initialisation, and the ODE of :func:`reference_solve` (exact there, since it
    needs friction without history)."""
    cs = init_contacts(scene, y.q)
    load, _, _, _ = loads(scene, t, y.q, y.v, cs, jnp.zeros((), y.q.dtype))
    return Kin(y.v, accelerations(scene, load), jnp.zeros_like(y.status))


def _events(scene: Scene, t0, settle: Settle | None):
    stop_on_status = lambda t, y, args, **kw: (y.status.astype(jnp.int32) & Status.HARD) > 0
    if settle is None:
        return diffrax.Event(stop_on_status)
    ke, t_min = settle.kinetic_energy, settle.min_time
    settled = lambda t, y, args, **kw: (t >= t0 + t_min) & (kinetic_energy(args, y.v) < ke)
    return diffrax.Event([stop_on_status, settled])


def solve(
    scene: Scene,
    state: State,
    n_steps: int,
    dt,
    *,
    n_saves: int = 0,
    settle: Settle | None = None,
    solver: diffrax.AbstractSolver | None = None,
    adjoint: diffrax.AbstractAdjoint | None = None,
    progress: bool = False,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    max_steps: int | None = None,
) -> Solution:
    """Integrate ``n_steps`` fixed steps of ``dt`` (s) from ``state``. Pure and jit-compiled:
    ``jax.vmap`` it over a batch of scenes and states, differentiate it with ``jax.grad``
    (checkpointed adjoint, the default) or ``jax.jvp`` (pass ``diffrax.ForwardMode()``).

    ``n_saves`` evenly spaced snapshots are saved over the run (the final state is always
    returned). Failures are values: check ``status`` (or use :func:`simulate`, which does).
    The solve stops early on a hard :class:`Status` bit (overflow, non-finite state); an
    implicit solver's Newton failures are counted in ``status`` and the solve goes on.
    A solver with a ``wrap_contacts(scene, state, dt)`` method (e.g. ``Park``) builds its own
    solver state from ``state``; the returned ``final.contacts`` is always a
    :class:`ContactState`. ``dt`` is traced: a new value does not recompile.

    An adaptive `stepsize_controller` (default ``diffrax.ConstantStepSize()``; e.g.
    ``diffrax.PIDController`` with ``Park``) integrates to ``t0 + n_steps dt`` starting
    with step ``dt``, in at most `max_steps` steps, accepted and rejected (default
    ``n_steps + 1``); ``steps`` counts both.
    """
    dt = jnp.asarray(dt, jnp.asarray(state.q).dtype)
    return _solve(
        scene, state, n_steps, dt, n_saves=n_saves, settle=settle, solver=solver,
        adjoint=adjoint, progress=progress, stepsize_controller=stepsize_controller,
        max_steps=max_steps,
    )  # fmt: skip


@eqx.filter_jit
def _solve(
    scene, state, n_steps, dt, *, n_saves, settle, solver, adjoint, progress,
    stepsize_controller=None, max_steps=None,
):  # fmt: skip
    solver = SemiImplicitEuler() if solver is None else solver
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    wrap = getattr(solver, "wrap_contacts", None)
    solver_state = state.contacts if wrap is None else wrap(scene, state, dt)
    t0 = state.t
    t1 = t0 + n_steps * dt
    ts = t0 + dt * _save_steps(n_steps, n_saves) if n_saves else None
    subs = [diffrax.SubSaveAt(t1=True)] + ([diffrax.SubSaveAt(ts=ts)] if n_saves else [])
    saveat = diffrax.SaveAt(subs=subs, solver_state=True)
    meter = diffrax.TqdmProgressMeter(max(1, n_steps // 100)) if progress else None
    controller, dt0 = fixed_grid(t0, dt, n_steps, stepsize_controller)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_vector_field),
        solver,
        t0,
        t1,
        dt0,
        Kin(state.q, state.v, jnp.zeros((), state.q.dtype)),
        args=scene,
        saveat=saveat,
        stepsize_controller=controller,
        max_steps=n_steps + 1 if max_steps is None else max_steps,
        solver_state=solver_state,
        event=_events(scene, t0, settle),
        throw=False,
        adjoint=adjoint,
        progress_meter=diffrax.NoProgressMeter() if meter is None else meter,
    )
    final_y = jax.tree_util.tree_map(lambda a: a[0], sol.ys[0])
    contacts = getattr(sol.solver_state, "contacts", sol.solver_state)
    final = State(sol.ts[0][0], final_y.q, final_y.v, contacts)
    settled = jnp.zeros((), bool)
    if settle is not None:
        settled = jnp.asarray(sol.event_mask[1])
    empty = lambda tree: jax.tree_util.tree_map(lambda a: a[:0], tree)
    saved_t, saved = (sol.ts[1], sol.ys[1]) if n_saves else (sol.ts[0][:0], empty(sol.ys[0]))
    return Solution(
        ts=saved_t,
        q=saved.q,
        v=saved.v,
        final=final,
        status=final_y.status.astype(jnp.int32),
        settled=settled,
        steps=sol.stats["num_steps"],
    )


def fixed_grid(t0, dt, n_steps: int, controller=None):
    """The step-size controller and ``dt0`` for ``diffrax.diffeqsolve``: `controller` with
    first step ``dt`` when one is given, else ``diffrax.StepTo`` on the grid ``t0 + k dt``,
    ``k = 0..n_steps``: exactly ``n_steps`` steps of ``dt``. (``ConstantStepSize`` adds
    ``dt`` to ``t`` step by step, and the round-off can leave a last step of ~1e-16 s, which
    an implicit method's history would be resampled to.)"""
    if controller is not None:
        return controller, dt
    return diffrax.StepTo(ts=t0 + dt * jnp.arange(n_steps + 1, dtype=dt.dtype)), None


def _save_steps(n_steps: int, n_saves: int) -> np.ndarray:
    """Step counts ``round(n_steps (i + 1) / n_saves)``, ``i < n_saves``, of the evenly spaced
    snapshots ``(n_saves,)``: the last one is the end of the run."""
    return np.round(n_steps * np.arange(1, n_saves + 1) / n_saves)


class Run(eqx.Module):
    """A checked run: the :class:`Scene` it used (capacities may have grown), the
    :class:`Solution`, and the number of retries after buffer overflow."""

    scene: Scene
    solution: Solution
    retries: int = eqx.field(static=True)

    @property
    def final(self) -> State:
        return self.solution.final


class SimulationError(RuntimeError):
    """A run could not be completed (non-finite state, buffers that would not fit)."""


def simulate(
    scene: Scene,
    state: State,
    duration: float,
    dt: float,
    *,
    n_saves: int = 0,
    settle: Settle | None = None,
    solver: diffrax.AbstractSolver | None = None,
    progress: bool = False,
    max_retries: int = 6,
    warn_depth: float = 0.5,
) -> Run:
    """Run ``duration`` seconds in steps of ``dt`` and check the result.

    Buffer overflow (pairs, cells, contacts) grows the capacity and redoes the run; a
    non-finite state raises :class:`SimulationError`; penetrations beyond ``warn_depth`` of a
    zone depth, or deeper than the zone, are reported with a warning. Arguments are checked
    before any work starts; with the explicit solver a step above ``2 / k_c`` (unstable for
    every contact) raises :class:`SimulationError` then too.
    """
    _check_run_args(duration, dt, n_saves, max_retries)
    if solver is None or isinstance(solver, SemiImplicitEuler):
        _check_step(scene, dt)
    n_steps = max(1, int(round(duration / dt)))
    for retry in range(max_retries + 1):
        sol = solve(
            scene, state, n_steps, dt, n_saves=n_saves, settle=settle, solver=solver,
            progress=progress,
        )  # fmt: skip
        status = int(sol.status)
        if status & Status.OVERFLOW:
            scene, state = _grow(scene, state, sol.final.contacts.flags)
            continue
        if status & Status.NONFINITE:
            raise SimulationError(
                "the state became non-finite (NaN or inf); the step dt="
                f"{dt:g} s is probably above the stable step {_proposed_step(scene):g} s"
            )
        if status & Status.NEWTON:
            import warnings

            warnings.warn(
                "some implicit steps did not converge within the Newton iteration limit and "
                "were accepted; lower dt or raise max_iters",
                stacklevel=2,
            )
        _report_depth(sol.final.contacts.flags, warn_depth)
        return Run(scene, sol, retry)
    raise SimulationError(f"buffers still overflow after {max_retries} retries")


def _check_run_args(duration, dt, n_saves, max_retries):
    for name, val in (("duration", duration), ("dt", dt)):
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a finite time > 0 (s); got {val!r}")
    if dt > duration:
        raise ValueError(f"dt must be <= duration; got dt={dt!r} > duration={duration!r}")
    if not (isinstance(n_saves, int) and n_saves >= 0):
        raise ValueError(f"n_saves must be an integer >= 0; got {n_saves!r}")
    if not (isinstance(max_retries, int) and max_retries >= 0):
        raise ValueError(f"max_retries must be an integer >= 0; got {max_retries!r}")


def _proposed_step(scene: Scene) -> float:
    return float(stable_step(scene.params, scene.shapes, scene.n_grains))


def _check_step(scene: Scene, dt: float):
    """Refuse an explicit step above ``2 / k_c``: every contact is unstable there (its
    frequency is at least ``k_c``), and an unstable contact ejects grains or lets them pass
    through each other rather than producing a non-finite state."""
    limit = 2.0 / float(np.max(scene.params.k_c))
    if dt > limit:
        raise SimulationError(
            f"the step dt={dt:g} s is above 2/k_c = {limit:g} s, where every contact is "
            f"unstable; the stable step is about {_proposed_step(scene):g} s (stable_step)"
        )


def _grow(scene: Scene, state: State, flags: Flags) -> tuple[Scene, State]:
    cap = scene.capacity.grown(
        pairs_needed=int(np.max(flags.pairs_needed)),
        cell_needed=int(np.max(flags.cell_needed)),
        contacts_needed=int(np.max(flags.contacts_needed)),
        candidates_needed=int(np.max(flags.candidates_needed)),
    )
    bigger = scene.with_capacity(cap)
    contacts = eqx.filter_jit(resize_contacts)(bigger, state.contacts)
    return bigger, dataclasses.replace(state, contacts=contacts)


def _report_depth(flags: Flags, warn_depth: float):
    import warnings

    ratio, deep = float(np.max(flags.max_ratio)), int(np.max(flags.deep))
    if deep > 0:
        warnings.warn(
            f"{deep} vertices were found deeper than their sensitivity zone (no force there); "
            "raise k_c, lower dt or raise zone_fraction",
            stacklevel=3,
        )
    elif ratio > warn_depth:
        warnings.warn(
            f"the deepest contact reached {ratio:.2f} of its zone depth (warn at {warn_depth})",
            stacklevel=3,
        )


def stable_step(
    params: Params, shapes=None, n_grains: int | None = None, packing: float | None = None,
    safety: float = 0.9,
) -> Float[Array, ""]:
    r"""A stable explicit step (s) from ``k_c``, ``beta``, ``kappa_t`` and the grains' mass
    properties (numerics.md §2.4):

    .. math::  h = s\,\frac{2(\sqrt{1+\beta^2}-\beta)}{\omega_{max}},\quad
               \omega_{max} = p\,k_c\sqrt{1+\kappa_t}

    A single contact between two grains at arm ``R`` from their centroids has
    ``omega^2 = k_c^2 m^*/m_eff <= k_c^2 (1 + m R^2 / J)``; several contacts sharing a grain
    raise it further (Gershgorin). With `shapes` (and `n_grains`) given,
    ``p = sqrt(2 max(1 + m R^2/J))``; without, ``p = packing`` (default 3, dense packings
    of compact grains). ``s`` is a safety factor. The regularised friction law needs in
    addition ``h < 2 m v_eps / (f lambda)``.
    """
    if packing is None and shapes is not None:
        g = shapes.n_bodies if n_grains is None else n_grains
        m, j, r = shapes.mass[:g], shapes.inertia[:g], shapes.radius[:g]
        packing = jnp.sqrt(2.0 * jnp.max(1.0 + m * r**2 / j))
    elif packing is None:
        packing = 3.0
    beta = params.beta
    omega = packing * params.k_c * jnp.sqrt(1.0 + params.kappa_t)
    return safety * 2.0 * (jnp.sqrt(1.0 + beta**2) - beta) / omega


@eqx.filter_jit
def contacts_of(scene: Scene, state: State) -> ContactForces:
    """The contact forces acting in ``state`` (compact list; the history is not advanced):
    body indices, points, normals, depths, normal and tangential forces, force vectors."""
    q_all, v_all = all_bodies(scene, state.t, state.q, state.v)
    cf, _ = update_contacts(scene, q_all, v_all, state.contacts, jnp.zeros((), state.q.dtype))
    return cf


@eqx.filter_jit
def boundary_reactions(scene: Scene, state: State) -> Float[Array, "B 3"]:
    """Loads ``(Fx, Fy, Mz)`` the grains exert on each boundary body in ``state`` (N per m)."""
    _, _, _, reactions = loads(
        scene, state.t, state.q, state.v, state.contacts, jnp.zeros((), state.q.dtype)
    )
    return reactions
