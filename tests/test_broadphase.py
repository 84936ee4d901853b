"""Broadphase: the hashed cell list against the O(N^2) oracle; overflow, masks, vmap, jit."""

import functools
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxballast import _broadphase
from jaxballast._broadphase import (
    _FORWARD,
    Pairs,
    _hash,
    _stencil,
    brute_force_pairs,
    cell_list_pairs,
    find_pairs,
    n_buckets,
)
from jaxballast._config import Capacity

CUTOFF = 0.005  # m
pytestmark = pytest.mark.usefixtures("strict_promotion")  # conftest.py: float64 on, strict


# --- scenes (m) -------------------------------------------------------------------------------


def _spread(rng, n):
    """Uniform in a 2 m box around a negative corner, radii 20-30 mm."""
    return rng.uniform(-1.5, 0.5, (n, 2)), rng.uniform(0.02, 0.03, n)


def _dense(rng, n):
    """Jittered square grid, spacing 50 mm, radii 20-30 mm: ~2 neighbours per grain."""
    side = int(np.ceil(np.sqrt(n)))
    ij = np.stack(np.divmod(np.arange(n), side), axis=-1)
    return 0.05 * ij - 0.4 + rng.uniform(-0.005, 0.005, (n, 2)), rng.uniform(0.02, 0.03, n)


def _clustered(rng, n):
    """A few tight Gaussian clusters: many grains per cell."""
    hubs = rng.uniform(-3.0, 3.0, (4, 2))
    return hubs[rng.integers(0, 4, n)] + rng.normal(0, 0.05, (n, 2)), rng.uniform(0.01, 0.02, n)


def _polydisperse(rng, n):
    """Log-normal radii spanning ~2 decades (a few big grains set the cell size)."""
    return rng.uniform(-0.5, 0.5, (n, 2)), np.clip(rng.lognormal(-4.5, 0.8, n), 1e-4, 0.1)


def _outliers(rng, n):
    """Dense scene plus far-away grains, some pairs among them, some beyond the 2^29 clip."""
    c, r = _dense(rng, n)
    far = np.array(
        [[1e3, -2e3], [1e3 + 0.03, -2e3], [-5e6, 7e5], [1e10, 1e10], [1e10, 1e10 + 0.01]]
    )
    k = min(n, len(far))
    c[:k] = far[:k]
    return c, r


def _coincident(rng, n):
    """Many grains on few exact points (degenerate distances 0)."""
    pts = rng.uniform(-0.2, 0.2, (max(1, n // 5), 2))
    return pts[rng.integers(0, len(pts), n)], rng.uniform(0.0, 0.01, n)


SCENES = {
    "spread": _spread,
    "dense": _dense,
    "clustered": _clustered,
    "polydisperse": _polydisperse,
    "outliers": _outliers,
    "coincident": _coincident,
}
# 20 configurations on 5 sizes (one compilation per size at the shared capacities).
CASES = [
    *[(k, 1) for k in ("spread", "coincident")],
    *[(k, 7) for k in ("dense", "clustered", "outliers")],
    *[(k, 60) for k in ("spread", "polydisperse", "coincident", "outliers")],
    *[(k, 250) for k in ("dense", "clustered", "polydisperse", "outliers", "spread")],
    *[(k, 500) for k in ("dense", "clustered", "polydisperse", "outliers", "coincident", "spread")],
]
CAPS = dict(pair_capacity=4096, cell_capacity=32)


def _scene(kind, n, seed=0):
    return SCENES[kind](np.random.default_rng(seed * 1000 + n), n)


def _valid(pairs: Pairs) -> np.ndarray:
    return np.asarray(pairs.idx)[np.asarray(pairs.mask)]


def _check_layout(pairs: Pairs):
    """Valid rows first, i < j, strictly increasing (i, j), padding (0, 0) and masked."""
    idx, mask = np.asarray(pairs.idx), np.asarray(pairs.mask)
    m = int(pairs.count)
    assert idx.dtype == np.int32 and mask.dtype == bool
    assert np.array_equal(mask, np.arange(len(mask)) < m)
    valid = idx[:m]
    assert np.all(valid[:, 0] < valid[:, 1])
    key = valid[:, 0].astype(np.int64) * (idx.max(initial=0) + 1) + valid[:, 1]
    assert np.all(np.diff(key) > 0), "pairs not sorted or repeated"
    assert np.all(idx[m:] == 0)


# --- against the oracle -----------------------------------------------------------------------


@pytest.mark.parametrize(("kind", "n"), CASES)
def test_matches_brute_force(kind, n):
    c, r = _scene(kind, n)
    pairs = cell_list_pairs(c, r, CUTOFF, **CAPS)
    assert not bool(pairs.overflow)
    _check_layout(pairs)
    np.testing.assert_array_equal(_valid(pairs), brute_force_pairs(c, r, CUTOFF))


def test_float64_on():
    assert jnp.asarray(1.0).dtype == jnp.float64  # set by conftest.py


def test_brute_force_oracle():
    c = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.75], [-10.0, -10.0]])  # binary-exact
    r = np.array([0.25, 0.125, 0.25, 1.0])
    np.testing.assert_array_equal(brute_force_pairs(c, r, 0.25), [[0, 1], [0, 2]])  # touching
    np.testing.assert_array_equal(brute_force_pairs(c, r, 0.125), [[0, 1]])
    np.testing.assert_array_equal(brute_force_pairs(c, r, 0.25, [1, 0, 1, 1]), [[0, 2]])
    assert brute_force_pairs(c, r, 0.0).shape == (0, 2)


def test_pair_exactly_at_cell_distance():
    """Grains exactly ``2 r + cutoff`` apart straddling cell boundaries are still found."""
    r, cut = 0.25, 0.125  # binary-exact: the distance test is exactly at equality
    h = 2 * r + cut
    c = np.array([[k * h, -3 * h] for k in range(-3, 4)])
    pairs = cell_list_pairs(c, np.full(7, r), cut, **CAPS)
    np.testing.assert_array_equal(_valid(pairs), [[k, k + 1] for k in range(6)])


def test_hash_is_linear():
    """``b(c + o) = b(c) + b(o) mod B``: the static neighbour shifts hold everywhere."""
    rng = np.random.default_rng(5)
    cells = np.concatenate([rng.integers(-(2**29), 2**29, (200, 2)), [[2**29, -(2**29)]]])
    for buckets in (2, 8, 1024):
        home = np.asarray(_hash(jnp.asarray(cells, jnp.int32), buckets))
        for dx, dy in ((0, 1), (1, -1), (1, 0), (1, 1), (-1, -1)):
            shifted = _hash(jnp.asarray(cells + [dx, dy], jnp.int32), buckets)
            expect = (home + (73856093 * dx + 19349663 * dy)) % buckets
            np.testing.assert_array_equal(shifted, expect)


def test_stencil_drops_colliding_buckets(monkeypatch):
    """With few buckets forward cells share a bucket; each bucket (so each pair) is seen once."""
    assert len(_stencil(1 << 16)) == 5
    for buckets in (2, 4, 8):
        shifts = _stencil(buckets).tolist()
        distinct = {(73856093 * dx + 19349663 * dy) % buckets for dx, dy in _FORWARD}
        assert sorted(shifts) == sorted(distinct)
    assert len(_stencil(2)) == 2 and len(_stencil(4)) < 5
    c = np.array([[0.0, 0.0], [0.03, 0.04]])  # N = 2: 4 buckets, neighbouring cells
    pairs = cell_list_pairs(c, np.full(2, 0.025), CUTOFF, pair_capacity=4, cell_capacity=2)
    np.testing.assert_array_equal(_valid(pairs), [[0, 1]])
    # 2 buckets for 60 grains: every cell collides with many others
    monkeypatch.setattr(_broadphase, "n_buckets", lambda n: 2)
    fn = functools.partial(cell_list_pairs.__wrapped__, pair_capacity=512, cell_capacity=60)
    c, r = _scene("clustered", 60)
    pairs = jax.jit(fn)(c, r, CUTOFF)
    assert int(pairs.cell_max) > 20 and not bool(pairs.overflow)
    _check_layout(pairs)
    np.testing.assert_array_equal(_valid(pairs), brute_force_pairs(c, r, CUTOFF))


def test_two_key_sort_fallback(monkeypatch):
    """Above ~32k grains the uint32 packed sort keys do not fit; the two-key path agrees."""
    c, r = _scene("clustered", 33)
    monkeypatch.setattr(_broadphase, "_packs", lambda *sizes: False)
    fn = functools.partial(cell_list_pairs.__wrapped__, pair_capacity=512, cell_capacity=33)
    assert str(jax.make_jaxpr(fn)(c, r, CUTOFF)).count("num_keys=2") == 2
    pairs = jax.jit(fn)(c, r, CUTOFF)
    _check_layout(pairs)
    np.testing.assert_array_equal(_valid(pairs), brute_force_pairs(c, r, CUTOFF))


def test_float32_inputs():
    c, r = _scene("dense", 250)
    c32, r32 = c.astype(np.float32), r.astype(np.float32)
    pairs = cell_list_pairs(c32, r32, CUTOFF, **CAPS)
    assert not bool(pairs.overflow)
    np.testing.assert_array_equal(_valid(pairs), brute_force_pairs(c32, r32, CUTOFF))


def test_n_buckets():
    assert [n_buckets(n) for n in (0, 1, 2, 3, 500, 512, 513)] == [2, 2, 4, 8, 1024, 1024, 2048]


# --- overflow ---------------------------------------------------------------------------------


def test_pair_overflow_flagged():
    c, r = _scene("dense", 250)
    m = len(brute_force_pairs(c, r, CUTOFF))
    short = cell_list_pairs(c, r, CUTOFF, pair_capacity=m - 1, cell_capacity=32)
    assert bool(short.overflow) and int(short.count) == m and bool(short.mask.all())
    exact = cell_list_pairs(c, r, CUTOFF, pair_capacity=m, cell_capacity=32)
    assert not bool(exact.overflow) and bool(exact.mask.all())


def test_cell_overflow_flagged():
    c, r = _scene("clustered", 250)
    full = cell_list_pairs(c, r, CUTOFF, **CAPS)
    need = int(full.cell_max)
    assert not bool(full.overflow) and need > 2
    short = cell_list_pairs(c, r, CUTOFF, pair_capacity=4096, cell_capacity=need - 1)
    assert bool(short.overflow) and int(short.cell_max) == need
    assert int(short.count) < int(full.count)  # pairs were missed: never trust it


def test_find_pairs_grows():
    c, r = _scene("clustered", 500)
    pairs, cap = find_pairs(c, r, CUTOFF, Capacity(pairs=1, cell=1, skin=0.002))
    assert not bool(pairs.overflow)
    assert cap.pairs >= int(pairs.count) and cap.cell >= int(pairs.cell_max) and cap.skin == 0.002
    _check_layout(pairs)
    np.testing.assert_array_equal(_valid(pairs), brute_force_pairs(c, r, CUTOFF))
    again, same = find_pairs(c, r, CUTOFF, cap)
    assert same == cap and np.array_equal(_valid(again), _valid(pairs))


# --- active mask ------------------------------------------------------------------------------


def test_active_mask():
    c, r = _scene("dense", 250)
    active = np.random.default_rng(3).random(250) < 0.6
    r[~active] = 10.0  # huge inactive grains must not matter (nor set the cell size)
    pairs = cell_list_pairs(c, r, CUTOFF, active=active, **CAPS)
    assert not bool(pairs.overflow) and int(pairs.cell_max) <= 4
    _check_layout(pairs)
    got = _valid(pairs)
    np.testing.assert_array_equal(got, brute_force_pairs(c, r, CUTOFF, active))
    assert len(got) > 50 and np.all(active[got[:, 0]] & active[got[:, 1]])


def test_all_inactive_and_empty():
    c, r = _scene("dense", 7)
    none = cell_list_pairs(c, r, CUTOFF, active=np.zeros(7, bool), **CAPS)
    assert int(none.count) == 0 and not bool(none.mask.any()) and int(none.cell_max) == 0
    assert not bool(none.overflow) and not np.any(np.asarray(none.idx))
    empty = cell_list_pairs(np.zeros((0, 2)), np.zeros(0), CUTOFF, pair_capacity=4, cell_capacity=2)
    assert int(empty.count) == 0 and empty.idx.shape == (4, 2) and not bool(empty.overflow)


# --- vmap and jit hygiene ---------------------------------------------------------------------


def _batch(n=60):
    scenes = [_scene(k, n, seed=s) for s, k in enumerate(["dense", "clustered", "spread"])]
    return np.stack([c for c, _ in scenes]), np.stack([r for _, r in scenes])


def test_vmap_equals_one_by_one():
    c, r = _batch()
    cut = np.array([0.005, 0.0, 0.02])
    active = np.random.default_rng(1).random(c.shape[:2]) < 0.9
    fn = functools.partial(cell_list_pairs, **CAPS)
    batched = jax.vmap(lambda c, r, k, a: fn(c, r, k, active=a))(c, r, cut, active)
    assert batched.idx.shape == (3, CAPS["pair_capacity"], 2)
    for s in range(3):
        one = fn(c[s], r[s], cut[s], active=active[s])
        for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(one), strict=True):
            np.testing.assert_array_equal(a[s], b)
        np.testing.assert_array_equal(_valid(one), brute_force_pairs(c[s], r[s], cut[s], active[s]))


def test_find_pairs_batch():
    c, r = _batch()
    pairs, cap = find_pairs(c, r, CUTOFF, Capacity(pairs=16, cell=2))
    assert cap.pairs > 16 and cap.cell > 2
    assert pairs.idx.shape == (3, cap.pairs, 2) and not bool(pairs.overflow.any())
    for s in range(3):
        one = jax.tree.map(lambda x, s=s: x[s], pairs)
        _check_layout(one)
        np.testing.assert_array_equal(_valid(one), brute_force_pairs(c[s], r[s], CUTOFF))


def test_no_retrace_on_new_values(caplog):
    (c1, r1), (c2, r2) = _scene("dense", 250, seed=1), _scene("spread", 250, seed=2)
    traces = []

    @jax.jit
    def counted(c, r, cut):
        traces.append(1)  # runs once per trace
        return cell_list_pairs(c, r, cut, **CAPS)

    counted(c1, r1, 0.005)
    counted(c2, r2, 0.01)
    assert len(traces) == 1

    cell_list_pairs(c1, r1, 0.005, **CAPS).count.block_until_ready()
    caplog.set_level(logging.WARNING)
    caplog.clear()
    with jax.log_compiles(True):
        second = cell_list_pairs(c2, r2, 0.01, **CAPS)
        second.count.block_until_ready()
    assert not [m for m in caplog.messages if "cell_list_pairs" in m], caplog.messages
    np.testing.assert_array_equal(_valid(second), brute_force_pairs(c2, r2, 0.01))
