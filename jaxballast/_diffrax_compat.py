"""A compile-time workaround for diffrax's clip threshold, scoped to our own solves.

Every ``diffrax.diffeqsolve`` (0.7) computes ``t1`` minus 100 ULPs, the time past which a step
is rounded to ``t1``, as 100 chained calls of ``equinox.internal.prevbefore``. Inside a
program whose ``t1`` is traced (ours are: durations do not recompile) that chain is about
1 700 scalar instructions in one fusion, and XLA's simplifier takes about half a second over
it: a fifth of the compile of a small run on CPU.

:func:`short_clip_chain` hands diffrax, while one of our solves is traced, a stand-in for
``equinox.internal`` whose ``prevbefore``, called on its own previous result, returns the
same value as a loop of single steps from the chain's start (``lax.fori_loop``). The values
are those of the chain bit for bit (the same function, applied the same number of times);
the program holds one small loop instead of the chain (the earlier, unused partial results
are dead code and removed). Every other name is equinox's own. Nothing outside the block
sees the stand-in.
"""

from __future__ import annotations

import contextlib
import types

import equinox.internal as eqxi
import jax

__all__ = ["short_clip_chain", "ChainedPrevbefore"]


class ChainedPrevbefore(types.ModuleType):
    """``equinox.internal`` with a ``prevbefore`` that folds a chain of calls into a loop."""

    def __init__(self):
        super().__init__("jaxballast_equinox_internal")
        self._last = None  # (result, chain start, steps) of the latest call

    def __getattr__(self, name):
        return getattr(eqxi, name)

    def prevbefore(self, x):
        """``eqxi.prevbefore(x)``; on the result of the previous call, the chain's value as
        one loop from its start."""
        last = self._last
        if last is not None and last[0] is x:
            start, steps = last[1], last[2] + 1
            y = jax.lax.fori_loop(0, steps, lambda _, t: eqxi.prevbefore(t), start)
        else:
            start, steps = x, 1
            y = eqxi.prevbefore(x)
        self._last = (y, start, steps)
        return y


@contextlib.contextmanager
def short_clip_chain():
    """While the block runs (the trace of a ``diffeqsolve``), diffrax's integration loop
    reads :class:`ChainedPrevbefore` as ``eqxi``; a diffrax without that name is left alone."""
    import diffrax._integrate as integrate

    original = getattr(integrate, "eqxi", None)
    if original is not eqxi:  # another layout of diffrax: nothing to do
        yield
        return
    integrate.eqxi = ChainedPrevbefore()
    try:
        yield
    finally:
        integrate.eqxi = original
