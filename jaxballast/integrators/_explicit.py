r"""The explicit scheme: semi-implicit (symplectic) Euler with a fixed step.

.. math::  v_{n+1} = v_n + h\,M^{-1}F(q_n, v_n, t_n),\qquad q_{n+1} = q_n + h\,v_{n+1}

The dashpot and the stick law see ``v_n``. Stable for ``h omega <= 2(sqrt(1+zeta^2) - zeta)``
(numerics.md §1.4); :func:`jaxballast.stable_step` proposes a step.
"""

from __future__ import annotations

from typing import ClassVar

import diffrax
import jax.numpy as jnp

from .._contacts import ContactState, init_contacts, overflowed
from .._dynamics import Kin, Status, accelerations, loads

__all__ = ["SemiImplicitEuler"]


class SemiImplicitEuler(diffrax.AbstractSolver):
    """Semi-implicit Euler for the grain equations, as a diffrax solver.

    ``args`` of the solve is the :class:`Scene`; ``y`` a :class:`Kin`; the solver state is the
    :class:`ContactState` (neighbour list, friction history, flags). Use with
    ``diffrax.ConstantStepSize``.
    """

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation

    def order(self, terms):
        return 1

    def init(self, terms, t0, t1, y0: Kin, args) -> ContactState:
        return init_contacts(args, y0.q)

    def step(self, terms, t0, t1, y0: Kin, args, solver_state: ContactState, made_jump):
        scene = args
        h = t1 - t0
        load, _, cs, _ = loads(scene, t0, y0.q, y0.v, solver_state, h)
        v1 = y0.v + h * accelerations(scene, load)
        q1 = y0.q + h * v1
        y1 = Kin(q1, v1, status_code(scene, cs, q1, v1, y0.status))
        dense_info = dict(y0=y0, y1=y1)
        return y1, None, dense_info, cs, diffrax.RESULTS.successful

    def func(self, terms, t0, y0: Kin, args):
        return terms.vf(t0, y0, args)


def status_code(scene, cs: ContactState, q1, v1, previous):
    """Float status bits: buffer overflow, non-finite state (kept once raised)."""
    finite = jnp.all(jnp.isfinite(q1)) & jnp.all(jnp.isfinite(v1))
    code = jnp.where(overflowed(scene, cs.flags), Status.OVERFLOW, 0) | jnp.where(
        finite, 0, Status.NONFINITE
    )
    return (previous.astype(jnp.int32) | code).astype(previous.dtype)
