"""Stream compaction for fixed-capacity buffers: the indices of the set entries of a mask.

Used wherever a long mask (candidate slots, active contacts, kept candidates) becomes a short
list of a static capacity; entries past the capacity are cut (the caller compares the count
with the capacity and reports an overflow).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Int

__all__ = ["nonzero"]

_BITS_PER_ROW = 24


def nonzero(flags: Bool[Array, "..."], size: int) -> Int[Array, " size"]:
    """``jnp.nonzero(flags.reshape(-1), size=size, fill_value=flags.size)[0]``: the flat
    indices of the first ``size`` True entries in increasing order, padded with ``flags.size``.

    Several times faster on CPU than ``jnp.nonzero``, whose cumulative sum and scatter run
    over every entry: the entries are packed ``W`` to a row as the bits of one int32, the
    rows' popcounts get a cumulative sum, and each output binary-searches its row and picks
    its bit there.
    """
    n, width = flags.size, _BITS_PER_ROW
    if n == 0:
        return jnp.full(size, n, jnp.int32)
    rows = -(-n // width)
    flat = jnp.pad(flags.reshape(-1), (0, rows * width - n)).reshape(rows, width)
    bits = jnp.sum(
        flat.astype(jnp.int32) << jnp.arange(width, dtype=jnp.int32), axis=1, dtype=jnp.int32
    )
    per_row = jax.lax.population_count(bits)
    upto = jnp.cumsum(per_row, dtype=jnp.int32)
    k = jnp.arange(1, size + 1, dtype=jnp.int32)
    row = jnp.searchsorted(upto, k, side="left").astype(jnp.int32)
    r = jnp.minimum(row, rows - 1)
    need = k - (upto[r] - per_row[r])
    # the column of the need-th set bit: the smallest c with bits 0..c holding `need` set
    # bits, by bisection over the columns
    b = bits[r]
    lo, hi = jnp.zeros_like(need), jnp.full_like(need, width - 1)
    for _ in range((width - 1).bit_length()):
        mid = (lo + hi) // 2
        enough = jax.lax.population_count(b & ((2 << mid) - 1)) >= need
        lo, hi = jnp.where(enough, lo, mid + 1), jnp.where(enough, mid, hi)
    col = lo
    return jnp.where(row < rows, r * width + col, n).astype(jnp.int32)
