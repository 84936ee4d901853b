"""The stand-in for diffrax's clip-threshold chain (jaxballast/_diffrax_compat.py): the same
values bit for bit, one loop in the program, nothing changed outside the block."""

import diffrax._integrate as integrate
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxballast._diffrax_compat import ChainedPrevbefore, short_clip_chain


def _values(dtype):
    info = np.finfo(dtype)
    special = [0.0, -0.0, info.tiny, -info.tiny, info.smallest_subnormal, 1e-30, -1e-30, 1.0,
               -1.0, 0.375, 3.0e5, -7.25, info.max, -info.max, np.inf, -np.inf, np.nan]  # fmt: skip
    rng = np.random.default_rng(0)
    return np.concatenate([special, rng.normal(size=24) * 10.0 ** rng.integers(-8, 8, 24)])


def _chain(prevbefore, x, n):
    for _ in range(n):
        x = prevbefore(x)
    return x


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_chain_of_calls_gives_the_chained_values_bit_for_bit(dtype):
    """100 chained calls (what diffrax makes of ``t1``), 1 call, and calls on an unrelated
    value between chains, each equal to equinox's own chain, under jit."""
    x = jnp.asarray(_values(dtype), dtype)

    def ours(x):
        stand_in = ChainedPrevbefore()
        long = _chain(stand_in.prevbefore, x, 100)
        fresh = stand_in.prevbefore(x * 2)  # not the last result: one step of its own
        return long, fresh, _chain(stand_in.prevbefore, fresh, 3)

    def theirs(x):
        fresh = eqxi.prevbefore(x * 2)
        return _chain(eqxi.prevbefore, x, 100), fresh, _chain(eqxi.prevbefore, fresh, 3)

    for a, b in zip(jax.jit(ours)(x), jax.jit(theirs)(x), strict=True):
        np.testing.assert_array_equal(np.asarray(a).view(np.uint8), np.asarray(b).view(np.uint8))


def test_the_chain_becomes_one_loop_in_the_program():
    """After XLA's dead-code removal, 100 chained calls compile to a program a fraction of
    the size of equinox's chain (one loop of one step instead of 100 steps)."""

    def size(prevbefore):
        text = jax.jit(lambda t: _chain(prevbefore, t, 100)).lower(1.0).compile().as_text()
        return sum(" = " in line for line in text.splitlines())

    ours, theirs = size(ChainedPrevbefore().prevbefore), size(eqxi.prevbefore)
    assert ours < theirs / 5, (ours, theirs)


def test_the_stand_in_is_seen_only_inside_the_block():
    assert integrate.eqxi is eqxi
    with short_clip_chain():
        assert isinstance(integrate.eqxi, ChainedPrevbefore)
        assert integrate.eqxi.while_loop is eqxi.while_loop  # every other name is equinox's
        with short_clip_chain():  # nested (a solve traced inside a solve): unchanged
            assert isinstance(integrate.eqxi, ChainedPrevbefore)
        assert isinstance(integrate.eqxi, ChainedPrevbefore)
    assert integrate.eqxi is eqxi
    with pytest.raises(RuntimeError), short_clip_chain():
        raise RuntimeError
    assert integrate.eqxi is eqxi
