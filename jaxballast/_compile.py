"""How the library compiles the programs it runs once per state rather than once per step.

The contact forces of one state, its energy, its summaries (over one state or a saved
trajectory), porosity maps, surface heights, force chains and contact statistics, a new
state's first contact list and a run's starting solver state are each evaluated once or a
few times per run, so their compile time, not their run time, is what a user waits for.
Called on concrete arrays, they are compiled with XLA's LLVM optimisation off and its
expensive passes skipped: the contact-force program of a 20-grain scene then takes about
60 % of the time to trace and compile (1.3 s against 2.2 s on one core) and one evaluation
takes 1.9 ms instead of 0.6 ms. Called on traced values (inside a run program, under
``jax.vmap`` or ``jax.grad``) they are the plain jitted functions, inlined and compiled as
their caller is, and so they are when called on concrete arrays inside another trace (a
closure under ``jax.jit``): JAX allows compile options on top-level programs only. The run
programs, whose step is evaluated thousands of times, keep XLA's defaults.

Inside the run programs, :func:`computed_once` keeps XLA from evaluating an expensive value
again in every array that reads it (the poses' sines and cosines, the boundaries' poses).
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

#: XLA options of the programs run once per state (see the module docstring).
ONE_SHOT_OPTIONS = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def _traced(args, kwargs) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((args, kwargs)))


def _dispatch(fun, plain, cheap):
    @functools.wraps(fun)
    def call(*args, **kwargs):
        if _traced(args, kwargs):
            return plain(*args, **kwargs)
        try:
            return cheap(*args, **kwargs)
        except ValueError as error:  # concrete arguments inside another trace (a closure)
            if "compiler_options" not in str(error):
                raise
            return plain(*args, **kwargs)

    return call


def one_shot_filter_jit(fun):
    """:func:`equinox.filter_jit`, with :data:`ONE_SHOT_OPTIONS` when called on concrete
    arrays. ``__wrapped__`` is `fun`."""
    return _dispatch(
        fun, eqx.filter_jit(fun), eqx.filter_jit(fun, compiler_options=ONE_SHOT_OPTIONS)
    )


def one_shot_jit(fun=None, **kwargs):
    """:func:`jax.jit` (`kwargs`: e.g. ``static_argnames``), with :data:`ONE_SHOT_OPTIONS`
    when called on concrete arrays. ``__wrapped__`` is `fun`."""
    if fun is None:
        return functools.partial(one_shot_jit, **kwargs)
    cheap = jax.jit(fun, compiler_options=ONE_SHOT_OPTIONS, **kwargs)
    return _dispatch(fun, jax.jit(fun, **kwargs), cheap)


def computed_once(x: Array) -> Array:
    """``x`` itself, written to a buffer of its own: XLA's loop fusion inlines an elementwise
    producer into each of its consumers and evaluates it once per element they write, so
    an expensive value (a sine, a square root) broadcast into larger arrays, or read by
    several of them, is computed many times over. A scatter is never inlined into its
    consumers: copying ``x`` through one (at its own positions, into zeros) makes XLA
    compute it once and read it. The value, its derivatives and its batching are those
    of ``x``. Used for the sines and cosines of the poses (:func:`jaxballast._geometry.rotate`)
    and the boundaries' poses (a vibration's sine, read by every contact with the boundary)."""
    if not isinstance(x, jax.core.Tracer):  # a concrete value is computed once already
        return x
    flat = x.reshape(-1)
    at = jnp.arange(flat.shape[0])
    once = jnp.zeros_like(flat).at[at].set(flat, unique_indices=True, indices_are_sorted=True)
    return once.reshape(x.shape)
