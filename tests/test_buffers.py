"""Fixed-capacity buffers (jaxballast/_buffers.py): the packed nonzero against numpy's."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxballast._buffers import nonzero


def _want(flags, size):
    """The oracle: numpy's flat indices of the True entries, the first ``size`` of them,
    padded with ``flags.size``."""
    hit = np.flatnonzero(np.asarray(flags))[:size]
    return np.concatenate([hit, np.full(size - hit.size, flags.size)])


_jit_nonzero = jax.jit(nonzero, static_argnums=1)  # one program per shape, not per op


@pytest.mark.parametrize(
    "n, density, size",
    [
        (1, 1.0, 1),
        (37, 0.3, 8),
        (1000, 0.05, 80),
        (1000, 0.05, 20),
        (4099, 0.5, 3000),
        (64, 0.0, 5),
    ],
)
def test_packed_nonzero_equals_numpys_flat_nonzero(n, density, size):
    rng = np.random.default_rng(n + size)
    flags = rng.random(n) < density
    np.testing.assert_array_equal(_jit_nonzero(jnp.asarray(flags), size), _want(flags, size))
    if n == 37:  # once outside jit too, against jnp.nonzero
        want = jnp.nonzero(flags, size=size, fill_value=n)[0]
        np.testing.assert_array_equal(nonzero(jnp.asarray(flags), size), want)
    two_d = flags[: (n // 2) * 2].reshape(2, -1) if n > 1 else flags.reshape(1, 1)
    np.testing.assert_array_equal(_jit_nonzero(jnp.asarray(two_d), size), _want(two_d, size))


@pytest.mark.parametrize("rows, width, size", [((300, 0, 41), 18, 200), ((5, 7), 31, 30),
                                               ((3,), 32, 50)])  # fmt: skip
def test_nonzero_of_parts_is_that_of_their_concatenation(rows, width, size):
    """A tuple of masks ``(R_i, 2, width / 2)`` (one with no rows) gives the indices of their
    concatenation, at the packed width (18, 31) and past it (32: the concatenating path)."""
    rng = np.random.default_rng(width)
    trail = (2, width // 2) if width % 2 == 0 else (width,)
    parts = tuple(rng.random((r, *trail)) < 0.2 for r in rows)
    got = _jit_nonzero(tuple(map(jnp.asarray, parts)), size)
    np.testing.assert_array_equal(got, _want(np.concatenate(parts), size))
