"""Fixed-capacity buffers: the indices of the set entries of a mask (stream compaction).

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


def nonzero(
    flags: Bool[Array, "..."] | tuple[Bool[Array, "..."], ...], size: int
) -> Int[Array, " size"]:
    """``jnp.nonzero(flags.reshape(-1), size=size, fill_value=flags.size)[0]``: the flat
    indices of the first ``size`` True entries in increasing order, padded with ``flags.size``.

    Several times faster on CPU than ``jnp.nonzero``, whose cumulative sum and scatter run
    over every entry: the entries are packed ``W`` to a row as the bits of one int32, the
    rows' popcounts get a cumulative sum, and each output binary-searches its row and picks
    its bit there.

    ``flags`` may be a tuple of masks with the same trailing shape, of at most 31 entries
    (e.g. ``(P1, 2, V)`` and ``(P2, 2, V)``): the indices are those of their concatenation
    along the first axis, without building it (each row of the trailing shape packs into one
    int32 where it lies).
    """
    if isinstance(flags, tuple):
        width = 1
        for d in flags[0].shape[1:]:
            width *= d
        if not 0 < width <= 31:
            return nonzero(jnp.concatenate([f.reshape(-1) for f in flags]), size)
        parts = [f.reshape(-1, width) for f in flags]
        n = sum(p.size for p in parts)
        bits = jnp.concatenate([_pack(p) for p in parts])
        return _select(bits, width, n, size)
    n, width = flags.size, _BITS_PER_ROW
    if n == 0:
        return jnp.full(size, n, jnp.int32)
    rows = -(-n // width)
    flat = jnp.pad(flags.reshape(-1), (0, rows * width - n)).reshape(rows, width)
    return _select(_pack(flat), width, n, size)


def _pack(flat: Bool[Array, "rows W"]) -> Int[Array, " rows"]:
    """Each row's entries as the bits of one int32 (entry c at bit c)."""
    shifts = jnp.arange(flat.shape[1], dtype=jnp.int32)
    return jnp.sum(flat.astype(jnp.int32) << shifts, axis=1, dtype=jnp.int32)


def _select(bits: Int[Array, " rows"], width: int, n: int, size: int) -> Int[Array, " size"]:
    """The flat indices ``row * width + column`` of the first ``size`` set bits of ``bits``
    in order, padded with ``n``."""
    rows = bits.shape[0]
    if rows == 0:
        return jnp.full(size, n, jnp.int32)
    per_row = jax.lax.population_count(bits)
    upto = jnp.cumsum(per_row, dtype=jnp.int32)
    k = jnp.arange(1, size + 1, dtype=jnp.int32)
    row = jnp.searchsorted(upto, k, side="left").astype(jnp.int32)
    r = jnp.minimum(row, rows - 1)
    need = k - (upto[r] - per_row[r])
    # the column of the need-th set bit: the smallest c with bits 0..c holding `need` set
    # bits, by bisection over the columns
    b = bits[r]

    def halve(_, bounds):
        lo, hi = bounds
        mid = (lo + hi) >> 1  # (lo + hi) // 2 (>= 0), in fewer operations
        enough = jax.lax.population_count(b & ((2 << mid) - 1)) >= need
        return jnp.where(enough, lo, mid + 1), jnp.where(enough, mid, hi)

    # a loop, not unrolled: XLA would copy an unrolled search into every consumer's fusion
    bounds = (jnp.zeros_like(need), jnp.full_like(need, width - 1))
    lo, _ = jax.lax.fori_loop(0, (width - 1).bit_length(), halve, bounds)
    return jnp.where(row < rows, r * width + lo, n).astype(jnp.int32)
