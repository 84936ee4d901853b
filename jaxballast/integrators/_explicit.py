r"""The explicit scheme: semi-implicit (symplectic) Euler with a fixed step.

.. math::  v_{n+1} = v_n + h\,M^{-1}F(q_n, v_n, t_n),\qquad q_{n+1} = q_n + h\,v_{n+1}

The dashpot and the stick law see ``v_n``. One contact of frequency ``omega`` and damping
ratio ``zeta`` is stable for ``h omega <= 2(sqrt(1+zeta^2) - zeta)`` (the amplification
factor of the damped oscillator under this scheme stays within the unit circle);
:func:`jaxballast.stable_step` proposes a step from that bound.
"""

from __future__ import annotations

from typing import ClassVar

import diffrax
import equinox as eqx

from .._contacts import ContactState, commit, init_contacts
from .._dynamics import accelerations, advance_tools, fresh_loads, observe
from .._state import Kin
from ._base import GrainSolver, step_status

__all__ = ["SemiImplicitEuler"]


class SemiImplicitEuler(GrainSolver):
    """Semi-implicit Euler for the grain equations, as a diffrax solver.

    The solver state is the :class:`~jaxballast.ContactState` (neighbour list, friction
    history, flags). Run it through :func:`jaxballast.solve` (fixed step).
    """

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
        y1, cs = _advance(args, t0, t1, y0, solver_state)
        return y1, None, dict(y0=y0, y1=y1), cs, diffrax.RESULTS.successful

    def func(self, terms, t0, y0: Kin, args):
        return terms.vf(t0, y0, args)


@eqx.filter_jit
def _advance(scene, t0, t1, y0: Kin, cs: ContactState) -> tuple[Kin, ContactState]:
    """One step from ``(t0, y0)`` to ``t1``: the state and the committed contacts. A jitted
    function of its own: diffrax traces a solver's step several times per solve (shapes,
    then the loop), and JAX traces a jitted function once per argument structure, so the
    contact pipeline is traced once per solve program instead of four times."""
    h = t1 - t0
    load, cf, reactions, found, cs = fresh_loads(scene, t0, y0.q, y0.v, cs, h, y0.tools)
    cs = commit(cs, found, cf)
    v1 = y0.v + h * accelerations(scene, load)
    q1 = y0.q + h * v1
    obs = None if y0.obs is None else observe(scene, cf, reactions)
    tools = advance_tools(scene, t0, t1, y0.tools, reactions)
    y1 = Kin(q1, v1, step_status(scene, cs, q1, v1, y0.status, tools=tools), obs, tools)
    return y1, cs
