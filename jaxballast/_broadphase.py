"""Broadphase: a hashed uniform cell list -> fixed-capacity candidate pairs + overflow flag.

A pair of grains ``(i, j)`` is a *candidate* iff their bounding circles, grown by the skin
``cutoff``, touch:

.. math::  |c_i - c_j| \\le r_i + r_j + \\text{cutoff}.

The plane is cut into square cells of side ``h = (2 max_k r_k + cutoff)(1 + 10^{-3})``, so the
two grains of a candidate pair lie in the same or in neighbouring cells (of the 3x3 block). The
domain is unbounded (grains may fly anywhere), so the integer cell ``(cx, cy)`` is hashed into
``B`` buckets, a static power of two (:func:`n_buckets`), by the linear hash

.. math::  b(c) = (p_x c_x + p_y c_y) \\bmod B,\\qquad p_x = 73856093,\\ p_y = 19349663

(the primes of Teschner et al. 2003, "Optimized spatial hashing for collision detection of
deformable objects"; summed rather than XOR-ed). Being linear, it maps any block of cells
narrower than about ``0.3 sqrt(B)`` cells without collisions, so a compact packing sees its true
cell occupancy; collisions elsewhere only add candidates, which the distance test removes. And
the neighbour bucket ``b(c + o) = b(c) + b(o) mod B`` is a static shift, so the offsets whose
buckets coincide (only for tiny ``B``) are dropped once, on the host.

The recipe (every step has a fixed shape, so it jits with the capacities static and vmaps over
a batch of scenes):

1. cell and bucket of every grain; inactive grains go to an extra bucket ``B`` nobody visits;
2. sort grains by bucket, a table of bucket starts by ``searchsorted``;
3. for every grain ``i``, the buckets of the half stencil of *forward* cells (itself, north,
   and the three to the east), each distinct bucket once;
4. at most ``cell_capacity`` grains ``j`` of each such bucket, kept if ``j``'s cell is really a
   forward neighbour of ``i``'s (same cell: only ``i < j``) and the circles are close. A pair of
   cells is thus visited from one side only, and every pair is found exactly once;
5. compaction of the hits ``(min, max)`` into the ``pair_capacity`` buffer, sorted by ``(i, j)``.

Overflow (more pairs than the buffer holds, or a bucket fuller than ``cell_capacity``) is
flagged inside jit; the host entry point :func:`find_pairs` grows the capacity and retries
so it is never silent.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from ._config import Capacity

__all__ = ["Pairs", "cell_list_pairs", "find_pairs", "brute_force_pairs", "n_buckets"]

# Relative enlargement of the cell side, so rounding in ``floor(c / h)`` cannot put the grains of
# a pair exactly ``h`` apart two cells apart. It covers coordinates up to ~10^3 cells from the
# origin in float32 and ~10^12 cells in float64.
_CELL_MARGIN = 1e-3
# Cell coordinates are clipped to +-2^29 before the int32 cast, so their differences fit int32.
# Clipping is monotone: grains in neighbouring cells stay in neighbouring (or equal) cells;
# far-away grains merely share a cell.
_COORD_LIMIT = 2**29
_HASH_X, _HASH_Y = 73856093, 19349663
# Half stencil: the cell pair (a, a + o) is visited from a only. With -o it covers all 9 cells.
_FORWARD = ((0, 0), (0, 1), (1, -1), (1, 0), (1, 1))
_MAX_RETRIES = 8


class Pairs(eqx.Module):
    """Fixed-capacity list of candidate grain pairs. ``P`` is the pair capacity.

    **Fields:**

    - `idx`: ``(P, 2)`` int32 candidate pairs ``(i, j)`` with ``i < j``; padding rows are
      ``(0, 0)``.
    - `mask`: ``(P,)`` valid rows. Valid rows come first, sorted lexicographically by ``(i, j)``.
    - `count`: ``()`` number of pairs found. It may exceed ``P``: then the buffer overflowed and
      holds only some of them.
    - `cell_max`: ``()`` the largest bucket occupancy seen (grains of one or more cells that hash
      to one bucket). Above the cell capacity some pairs were missed and ``count`` is too low.
    - `overflow`: ``()`` ``count > P`` or ``cell_max > cell_capacity``: the list is incomplete.
    """

    idx: Int[Array, "P 2"]
    mask: Bool[Array, " P"]
    count: Int[Array, ""]
    cell_max: Int[Array, ""]
    overflow: Bool[Array, ""]


def n_buckets(n_grains: int) -> int:
    """Number ``B`` of hash buckets for ``n_grains`` grains: the next power of two >= 2N (>= 2).

    At most ``N`` cells are occupied, so the table is at most half full and a power of two makes
    the modulo a bit mask.
    """
    return 1 << max(1, (2 * n_grains - 1).bit_length())


def _cell_size(radii, cutoff, active) -> Float[Array, ""]:
    """Cell side ``h`` (m): the largest candidate distance ``2 max r + cutoff``, with a margin."""
    r_max = jnp.max(jnp.where(active, radii, 0), initial=0)
    h = (2 * r_max + cutoff) * (1 + _CELL_MARGIN)
    return jnp.maximum(h, jnp.finfo(h.dtype).tiny)


def _cell_coords(centers, h) -> Int[Array, "N 2"]:
    """Integer cell ``floor(c / h)`` of every centre, clipped to ``+-2^29`` (NaN -> cell 0)."""
    q = jnp.floor(jnp.nan_to_num(centers / h))
    return jnp.clip(q, -_COORD_LIMIT, _COORD_LIMIT).astype(jnp.int32)


def _hash(cells: Int[Array, "... 2"], buckets: int) -> Int[Array, "..."]:
    """Bucket ``(p_x c_x + p_y c_y) mod B`` of integer cells, wrapping in uint32 (``B | 2^32``)."""
    u = cells.astype(jnp.uint32)
    return ((u[..., 0] * _HASH_X + u[..., 1] * _HASH_Y) & (buckets - 1)).astype(jnp.int32)


def _stencil(buckets: int) -> np.ndarray:
    """Static bucket shifts ``b(o)`` of the forward offsets, repeats dropped: ``(K,)``, K <= 5."""
    shifts = [(_HASH_X * dx + _HASH_Y * dy) % buckets for dx, dy in _FORWARD]
    return np.array(list(dict.fromkeys(shifts)), dtype=np.int32)


def _packs(major_size: int, minor_size: int) -> bool:
    """Whether rows ``(major, minor)`` fit one uint32 key ``major * minor_size + minor``.

    Sorting or scattering one key is several times faster than two operands (XLA CPU).
    """
    return major_size * minor_size <= 2**32


def _pack(major, minor, minor_size: int) -> Int[Array, "..."]:
    return major.astype(jnp.uint32) * minor_size + minor.astype(jnp.uint32)


def _unpack(key, minor_size: int) -> tuple[Int[Array, "..."], Int[Array, "..."]]:
    return (key // minor_size).astype(jnp.int32), (key % minor_size).astype(jnp.int32)


def _sort_grains(bucket, buckets: int) -> tuple[Int[Array, " N"], Int[Array, " B+1"]]:
    """Grain order sorted by bucket, and where each bucket starts in it (``starts[B]`` = end)."""
    n = bucket.shape[0]
    grain = jnp.arange(n, dtype=jnp.int32)
    if _packs(buckets + 1, n):
        sorted_bucket, order = _unpack(jnp.sort(_pack(bucket, grain, n)), n)
    else:
        sorted_bucket, order = jax.lax.sort((bucket, grain), num_keys=2)
    starts = jnp.searchsorted(sorted_bucket, jnp.arange(buckets + 1, dtype=jnp.int32))
    return order, starts.astype(jnp.int32)


def _slots(home, starts, buckets: int, cell_capacity: int):
    """Sorted positions of up to ``C`` grains in each forward bucket of each grain.

    **Returns:** ``(pos, valid)``, both ``(N, K, C)``: index into the bucket-sorted grains.
    """
    nb = (home[:, None] + _stencil(buckets)) & (buckets - 1)
    begin = starts[nb]
    size = starts[nb + 1] - begin
    slot = jnp.arange(cell_capacity, dtype=jnp.int32)
    pos = jnp.minimum(begin[..., None] + slot, home.shape[0] - 1)
    return pos, slot < size[..., None]


def _ahead(dx, dy, i, j) -> Bool[Array, "..."]:
    """Whether ``j``'s cell is ``i``'s plus a forward offset ``(dx, dy)`` (the same cell: only
    if ``i < j``)."""
    north = (dx == 0) & (dy == 1)
    east = (dx == 1) & (jnp.abs(dy) <= 1)
    return north | east | ((dx == 0) & (dy == 0) & (i < j))


def _gather_diff(values, j) -> Array:
    """``values[j] - values[i]`` for ``(N,)`` values and ``(N, K, C)`` indices ``j``.

    One-dimensional gathers: XLA gathers of ``(N, 2)`` rows are several times slower on CPU.
    """
    return values[j] - values[:, None, None]


def _hits(centers, radii, cutoff, cells, j, valid) -> Bool[Array, "N K C"]:
    """Which candidates are visited from ``i``'s side and have ``|c_i-c_j| <= r_i+r_j+cutoff``."""
    i = jnp.arange(centers.shape[0], dtype=jnp.int32)[:, None, None]
    dx, dy = _gather_diff(centers[:, 0], j), _gather_diff(centers[:, 1], j)
    reach = radii[:, None, None] + radii[j] + cutoff
    close = (dx * dx + dy * dy <= reach * reach) & (reach >= 0)
    ahead = _ahead(_gather_diff(cells[:, 0], j), _gather_diff(cells[:, 1], j), i, j)
    return valid & close & ahead


def _rows(hits) -> tuple[Int[Array, "N K C"], Int[Array, ""]]:
    """Row of every hit in the compacted list (the number of hits before it) and the count.

    Two levels, hits per grain then a running count inside each grain's row: a cumsum over
    ``N K C`` flat entries is several times slower.
    """
    per_grain = jnp.sum(hits, axis=(1, 2), dtype=jnp.int32)
    before = jnp.cumsum(per_grain) - per_grain
    inside = jnp.cumsum(hits.reshape(hits.shape[0], -1), axis=1, dtype=jnp.int32)
    row = before[:, None] + inside - 1
    return row.reshape(hits.shape), before[-1] + per_grain[-1]


def _fill_sorted(row, lo, hi, n: int, pair_capacity: int):
    """Write rows ``(lo, hi)`` (``row == P``: dropped) into a ``P`` buffer padded with
    ``(n, n)``, and sort it lexicographically (padding last)."""
    if not _packs(n + 1, n + 1):
        pad = jnp.full(pair_capacity, n, jnp.int32)
        lo = pad.at[row].set(lo, mode="drop", unique_indices=True)
        hi = pad.at[row].set(hi, mode="drop", unique_indices=True)
        return jax.lax.sort((lo, hi), num_keys=2)
    pad = jnp.full(pair_capacity, (n + 1) ** 2 - 1, jnp.uint32)
    key = pad.at[row].set(_pack(lo, hi, n + 1), mode="drop", unique_indices=True)
    return _unpack(jnp.sort(key), n + 1)


def _compact(hits, j, pair_capacity: int) -> tuple[Int[Array, "P 2"], Bool[Array, " P"], Int]:
    """The first ``P`` hits as ``(min, max)`` rows sorted lexicographically, padding ``(0, 0)``."""
    n = hits.shape[0]
    row, count = _rows(hits)
    row = jnp.where(hits & (row < pair_capacity), row, pair_capacity).reshape(-1)
    i = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None, None], j.shape)
    lo, hi = jnp.minimum(i, j).reshape(-1), jnp.maximum(i, j).reshape(-1)
    lo, hi = _fill_sorted(row, lo, hi, n, pair_capacity)
    mask = lo < n
    idx = jnp.where(mask[:, None], jnp.stack([lo, hi], axis=-1), 0)
    return idx, mask, count


def _no_pairs(pair_capacity: int) -> Pairs:
    """An empty pair list (a scene without grains)."""
    zero = jnp.zeros((), jnp.int32)
    return Pairs(
        idx=jnp.zeros((pair_capacity, 2), jnp.int32),
        mask=jnp.zeros(pair_capacity, bool),
        count=zero,
        cell_max=zero,
        overflow=jnp.zeros((), bool),
    )


@functools.partial(jax.jit, static_argnames=("pair_capacity", "cell_capacity"))
def cell_list_pairs(
    centers: Float[ArrayLike, "N 2"],
    radii: Float[ArrayLike, " N"],
    cutoff: Float[ArrayLike, ""],
    *,
    pair_capacity: int,
    cell_capacity: int,
    active: Bool[ArrayLike, " N"] | None = None,
) -> Pairs:
    """Candidate pairs of grains by a hashed cell list (jitted; capacities static; vmap-able).

    **Arguments:**

    - `centers`: ``(N, 2)`` centres of the bounding circles (m). Any position, any sign.
    - `radii`: ``(N,)`` bounding-circle radii (m), >= 0.
    - `cutoff`: ``()`` extra distance (m, >= 0; the skin), traced: new values do not retrace.
    - `pair_capacity`: ``P``, rows of the pair buffer (static).
    - `cell_capacity`: ``C``, grains read from one hash bucket (static).
    - `active`: ``(N,)`` optional mask of grains to include; inactive grains never pair.

    **Returns:** a :class:`Pairs` of capacity ``P`` holding every ``(i, j)``, ``i < j``, with
    ``|c_i - c_j| <= r_i + r_j + cutoff``, unless ``overflow`` is set. Cost ``O(5 N C + P log P)``.
    """
    centers = jnp.asarray(centers)
    radii = jnp.asarray(radii, dtype=centers.dtype)
    cutoff = jnp.asarray(cutoff, dtype=centers.dtype)
    n = centers.shape[0]
    if n == 0:
        return _no_pairs(pair_capacity)
    active = jnp.ones(n, bool) if active is None else jnp.asarray(active, dtype=bool)
    buckets = n_buckets(n)
    cells = _cell_coords(centers, _cell_size(radii, cutoff, active))
    home = _hash(cells, buckets)
    order, starts = _sort_grains(jnp.where(active, home, buckets), buckets)
    pos, valid = _slots(home, starts, buckets, cell_capacity)
    j = order[pos]
    hits = _hits(centers, radii, cutoff, cells, j, valid & active[:, None, None])
    idx, mask, count = _compact(hits, j, pair_capacity)
    cell_max = jnp.max(jnp.diff(starts), initial=0)
    overflow = (count > pair_capacity) | (cell_max > cell_capacity)
    return Pairs(idx=idx, mask=mask, count=count, cell_max=cell_max, overflow=overflow)


@functools.partial(jax.jit, static_argnames=("pair_capacity", "cell_capacity"))
def _batched_pairs(centers, radii, cutoff, active, *, pair_capacity, cell_capacity) -> Pairs:
    """:func:`cell_list_pairs` mapped over a leading batch axis of every argument."""
    fn = functools.partial(
        cell_list_pairs, pair_capacity=pair_capacity, cell_capacity=cell_capacity
    )
    return jax.vmap(lambda c, r, cut, a: fn(c, r, cut, active=a))(centers, radii, cutoff, active)


def _run(centers, radii, cutoff, active, capacity: Capacity) -> Pairs:
    """One scene ``(N, 2)`` or a batch ``(S, N, 2)`` (other arguments broadcast to the batch)."""
    caps = dict(pair_capacity=capacity.pairs, cell_capacity=capacity.cell)
    if centers.ndim == 2:
        return cell_list_pairs(centers, radii, cutoff, active=active, **caps)
    s, n = centers.shape[:2]
    active = jnp.ones((s, n), bool) if active is None else active
    radii, active = jnp.broadcast_to(radii, (s, n)), jnp.broadcast_to(active, (s, n))
    cutoff = jnp.broadcast_to(jnp.asarray(cutoff, dtype=centers.dtype), (s,))
    return _batched_pairs(centers, radii, cutoff, active, **caps)


def find_pairs(
    centers: Float[ArrayLike, "*S N 2"],
    radii: Float[ArrayLike, "*S N"],
    cutoff: Float[ArrayLike, "*S"],
    capacity: Capacity,
    *,
    active: Bool[ArrayLike, "*S N"] | None = None,
) -> tuple[Pairs, Capacity]:
    """Host entry point: :func:`cell_list_pairs`, grown and redone until nothing overflows.

    **Arguments:** as :func:`cell_list_pairs` (m), with the capacities taken from `capacity`
    (its `pairs` and `cell`). `centers` may carry a leading batch axis ``(S, N, 2)``: then one
    capacity serves every scene and `radii`, `cutoff`, `active` broadcast to the batch.

    **Returns:** ``(pairs, capacity)``: the complete pair list and the capacity that sufficed
    (``capacity`` itself when it did; reuse it for the next call to avoid recompiling).

    Raises `RuntimeError` if the list still overflows after several growths (it should not).
    """
    centers = jnp.asarray(centers)
    radii = jnp.asarray(radii, dtype=centers.dtype)
    for _ in range(_MAX_RETRIES):
        pairs = _run(centers, radii, cutoff, active, capacity)
        if not bool(jnp.any(pairs.overflow)):
            return pairs, capacity
        capacity = capacity.grown(
            pairs_needed=int(jnp.max(pairs.count)), cell_needed=int(jnp.max(pairs.cell_max))
        )
    raise RuntimeError(f"broadphase still overflows after {_MAX_RETRIES} growths: {capacity}")


def brute_force_pairs(
    centers: Float[ArrayLike, "N 2"],
    radii: Float[ArrayLike, " N"],
    cutoff: float,
    active: Bool[ArrayLike, " N"] | None = None,
) -> np.ndarray:
    """Reference ``O(N^2)`` candidate pairs in numpy: ``(M, 2)`` int rows ``(i, j)``, ``i < j``,
    sorted lexicographically, with ``|c_i - c_j| <= r_i + r_j + cutoff`` (m), both active."""
    c, r = np.asarray(centers, dtype=float), np.asarray(radii, dtype=float)
    n = c.shape[0]
    d = c[None, :, :] - c[:, None, :]
    dist2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
    reach = r[:, None] + r[None, :] + cutoff
    keep = (dist2 <= reach * reach) & (reach >= 0) & np.triu(np.ones((n, n), dtype=bool), k=1)
    if active is not None:
        a = np.asarray(active, dtype=bool)
        keep &= a[:, None] & a[None, :]
    return np.argwhere(keep)
