"""Contact bookkeeping: the fast compaction and capacity growth."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxballast as jb
from jaxballast._contacts import _nonzero


@pytest.mark.parametrize("n, density, size", [(1, 1.0, 1), (37, 0.3, 8), (1000, 0.05, 80),
                                              (1000, 0.05, 20), (4099, 0.5, 3000), (64, 0.0, 5)])
def test_packed_nonzero_equals_jnp_nonzero(n, density, size):
    rng = np.random.default_rng(n + size)
    flags = jnp.asarray(rng.random(n) < density)
    want = jnp.nonzero(flags, size=size, fill_value=n)[0]
    np.testing.assert_array_equal(_nonzero(flags, size), want)
    two_d = flags[: (n // 2) * 2].reshape(2, -1) if n > 1 else flags.reshape(1, 1)
    want2 = jnp.nonzero(two_d.reshape(-1), size=size, fill_value=two_d.size)[0]
    np.testing.assert_array_equal(_nonzero(two_d, size), want2)


def test_capacity_grows_only_what_overflowed():
    cap = jb.Capacity(pairs=10, cell=4, contacts=20, candidates=30)
    grown = cap.grown(pairs_needed=5, cell_needed=9, contacts_needed=20, candidates_needed=31)
    assert (grown.pairs, grown.contacts) == (10, 20)
    assert grown.cell >= 9 and grown.candidates >= 31
    assert jb.Capacity(contacts=50).grown(candidates_needed=80).candidates >= 80


@pytest.mark.parametrize("field", ["pairs", "cell", "contacts", "candidates"])
def test_capacity_rejects_non_positive_sizes(field):
    with pytest.raises(ValueError, match=field):
        jb.Capacity(**{field: 0})
