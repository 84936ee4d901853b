r"""The explicit scheme: semi-implicit (symplectic) Euler with a fixed step.

.. math::  v_{n+1} = v_n + h\,M^{-1}F(q_n, v_n, t_n),\qquad q_{n+1} = q_n + h\,v_{n+1}

The stick law sees ``v_n``, and so does the dashpot by default (``dashpot="explicit"``).
One contact of frequency ``omega`` and damping ratio ``zeta`` is then stable for ``h omega
<= 2(sqrt(1+zeta^2) - zeta)`` (the amplification factor of the damped oscillator under this
scheme stays within the unit circle): strong damping shrinks the step (at ``zeta = 1.24``,
restitution 0.1, to 0.35 of the undamped bound).

``dashpot="implicit"`` makes the dashpots act at the new velocity, each grain's coupled
to its own new velocity and its contact partners' old one (block Jacobi):

.. math::  v_{n+1} = v_n + h\,(M + hD)^{-1}F(q_n, v_n, t_n)

with ``D`` the dashpots' damping matrix per grain (``3 x 3``,
:func:`~jaxballast._dynamics.dashpot_blocks`). Damping alone then never goes unstable, and
one damped contact is stable wherever the undamped one is (``h omega <= 2`` between two free
grains; ``2 zeta + 2 sqrt(zeta^2 + 1)`` against a boundary), so
:func:`jaxballast.stable_step` drops the dashpot from its bound. In a pile the dashpots of a
grain's contact partners act at their old velocity, and that is not covered: a fill of
4000 grains went unstable at 0.9 of the bound (grains ejected within 0.15 s; simulate's
energy check raised), so the proposed step keeps a safety factor of 0.5 (still 1.6x the
explicit dashpot's step at ``beta = 1.24``). The scheme is first order; the restitution of
an impact at a given step is that of :func:`jaxballast.discrete_restitution` with
``dashpot="implicit"``.
"""

from __future__ import annotations

from typing import ClassVar, Literal

import diffrax
import equinox as eqx
import jax

from .._contacts import ContactState, commit, init_contacts
from .._dynamics import (
    accelerations,
    advance_tools,
    all_bodies,
    damped_accelerations,
    dashpot_blocks,
    fresh_loads,
    observe,
)
from .._state import Kin
from ._base import GrainSolver, step_status

__all__ = ["SemiImplicitEuler"]


class SemiImplicitEuler(GrainSolver):
    """Semi-implicit Euler for the grain equations, as a diffrax solver.

    The solver state is the :class:`~jaxballast.ContactState` (neighbour list, friction
    history, flags). Run it through :func:`jaxballast.solve` (fixed step).

    - `dashpot` (static): ``"explicit"`` (the default: the dashpots see the old velocity)
      or ``"implicit"`` (they act at the new one, per grain; see the module notes), whose
      stable step does not shrink with damping. Traced only when the scene has damping.
    """

    dashpot: Literal["explicit", "implicit"] = eqx.field(static=True, default="explicit")

    def __check_init__(self):
        if self.dashpot not in ("explicit", "implicit"):
            raise ValueError(
                f"SemiImplicitEuler.dashpot must be 'explicit' or 'implicit'; got {self.dashpot!r}"
            )

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation

    def order(self, terms):
        return 1

    def init(self, terms, t0, t1, y0: Kin, args) -> ContactState:
        return init_contacts(args, y0.q)

    def start(self, scene, state, dt) -> ContactState:
        if not isinstance(state.contacts, ContactState):
            return state.contact_state  # e.g. a Park state: keep its contacts and history
        return state.contacts

    def step(self, terms, t0, t1, y0: Kin, args, solver_state: ContactState, made_jump):
        y1, cs = _advance(args, t0, t1, y0, solver_state, self.dashpot == "implicit")
        return y1, None, dict(y0=y0, y1=y1), cs, diffrax.RESULTS.successful

    def func(self, terms, t0, y0: Kin, args):
        return terms.vf(t0, y0, args)


@eqx.filter_jit
def _advance(scene, t0, t1, y0: Kin, cs: ContactState, implicit: bool) -> tuple[Kin, ContactState]:
    """One step from ``(t0, y0)`` to ``t1``: the state and the committed contacts. A jitted
    function of its own: diffrax traces a solver's step several times per solve (shapes,
    then the loop), and JAX traces a jitted function once per argument structure, so the
    contact pipeline is traced once per solve program instead of four times. `implicit`
    (static): the dashpots act at the new velocity."""
    h = t1 - t0
    load, cf, reactions, found, cs = fresh_loads(scene, t0, y0.q, y0.v, cs, h, y0.tools)
    cs = commit(cs, found, cf)
    if implicit and scene.config.damping:
        with jax.named_scope("damping"):
            q_all, _ = all_bodies(scene, t0, y0.q, y0.v, y0.tools)
            acc = damped_accelerations(scene, load, dashpot_blocks(scene, q_all, cf), h)
    else:
        acc = accelerations(scene, load)
    v1 = y0.v + h * acc
    q1 = y0.q + h * v1
    obs = None if y0.obs is None else observe(scene, cf, reactions)
    tools = advance_tools(scene, t0, t1, y0.tools, reactions)
    y1 = Kin(q1, v1, step_status(scene, cs, q1, v1, y0.status, tools=tools), obs, tools)
    return y1, cs
